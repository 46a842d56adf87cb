"""The plan of a scene: the stages its outputs need, in order, with their cache keys (`Step`, `plan`)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import InputError
from .cache import cache_ok
from .parse import Scene
from .stages import STAGES, needed_stages, stage_needs
from .stages.input import file_digest, resolve_input
from .stages.settle import settle_porosity_target, settle_start
from .table import Context, scene_path

__all__ = ["Step", "plan"]


# ----------------------------------------------------------------------------------------------
# planning
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Step:
    stage: str
    key: str  # content hash
    workdir: Path
    cached: bool

    def __str__(self) -> str:
        return f"{self.stage:<10} {self.key[:12]}  {'cached' if self.cached else 'run'}"


def plan(scene: Scene) -> list[Step]:
    """The stages ``scene`` needs, in run order, with their content hashes and cache state.

    Parameters
    ----------
    scene : Scene
        A parsed scene.

    Returns
    -------
    list of Step
    """
    from ..region import KINDS

    ctx = Context(scene.scene_dir, params=scene.params)
    keys: dict[str, str] = {}
    steps = []
    for name in needed_stages(scene.outputs, scene.params):
        stage = STAGES[name]
        blob: dict[str, Any] = {
            "stage": name,
            "version": stage.version,
            "grainforge": __version__,
            "params": scene.params[name],
            "needs": {d: keys[d] for d in stage_needs(name, scene.outputs, scene.params)},
        }
        if name == "generate":  # the blocks shape the pack (the workers do not)
            blob["block"] = scene.params["parallel"]["block"]
        if name == "settle":
            settle_start(scene.params["settle"], scene.params)  # a bad start stops the plan, before any work
            settle_porosity_target(scene.params["settle"])
        if name == "input":
            src = resolve_input(scene.params["input"], ctx)
            if not src.exists():
                raise InputError(f"{src}: no such file or folder (from [input] path)")
            blob["content"] = file_digest(src)
        for key in ("mask", "hard", "mesh", "region"):  # files a stage reads: their contents are part of its key
            f = scene.params[name].get(key)
            if isinstance(f, str) and name in ("generate", "settle", "input") and f not in KINDS:
                fp = scene_path(f, ctx)
                blob.setdefault("files", {})[key] = file_digest(fp) if fp.exists() else "missing"
        key = hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()
        keys[name] = key
        workdir = scene.output / ".cache" / f"{name}-{key[:16]}"
        steps.append(Step(name, key, workdir, cache_ok(name, workdir)))
    return steps
