"""Scene file -> stage plan (a DAG) -> run. The one place that wires the stages together.

A scene is a TOML file::

    output = "out/snow"                  # folder, relative to the scene file
    outputs = ["labels", "descriptors", "figure"]
    [input]
    path = "grainforge:snow"             # or a file/folder, relative to the scene file
    spacing = 1.0
    [segment]
    h = 0.5

The planner walks back from the requested outputs to the stages that make them and runs only
those, importing only what those stages need. Each stage's artefacts live in
``OUTPUT/.cache/STAGE-HASH/``, where HASH covers the stage's parameters, its code version and the
hashes of the stages it reads (the input stage hashes the file contents), so a rerun with one changed
parameter redoes only what depends on it. Every run writes ``OUTPUT/summary.json``: per stage its
wall seconds, whether it was cached, and its error metrics.

The package: `table` (what a stage and a parameter are, the range checks), `outputs` (output names),
`stages` (one module per stage adapter, each owning its row), `parse`, `plan`, `cache`, `runner`.
"""

from __future__ import annotations

from .outputs import OUTPUTS, SETTLE_OUTPUTS
from .parse import Scene, parse_scene
from .plan import Step, plan
from .runner import run
from .stages import PLANNED, RANGES, STAGES, TOP_KEYS
from .stages.bodies import BODY_SOURCES
from .stages.export import EXPORT_OUTPUTS
from .stages.settle import Settled
from .table import BUNDLED, NUM, Context, Param, Stage

__all__ = [
    "SETTLE_OUTPUTS",
    "PLANNED",
    "TOP_KEYS",
    "RANGES",
    "BODY_SOURCES",
    "EXPORT_OUTPUTS",
    "Settled",
    "BUNDLED",
    "NUM",
    "STAGES",
    "OUTPUTS",
    "Param",
    "Stage",
    "Context",
    "Scene",
    "parse_scene",
    "Step",
    "plan",
    "run",
]
