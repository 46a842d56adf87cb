"""grainforge: large, realistic DEM packs of irregular grains from one small X-ray CT scan.

The stages are plain functions in their own modules (``grainforge.segment``,
``grainforge.descriptors``, ``grainforge.sample``, ...); ``grainforge.scene`` is the one place that
wires them into a pipeline. Importing the package loads nothing heavy: submodules are imported on
first attribute access, so ``import grainforge`` never fails for want of pyvista, fcl or a DEM engine.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_SUBMODULES = {
    "bodies",
    "check",
    "cli",
    "containers",
    "data",
    "descriptors",
    "engines",
    "errors",
    "options",
    "export",
    "flow",
    "generate",
    "geometry",
    "grey",
    "io",
    "kernels",
    "mesh",
    "metrics",
    "mismatch",
    "parallel",
    "cluster",
    "refine",
    "region",
    "report",
    "sample",
    "scene",
    "segment",
    "settle",
    "split",
    "study",
}

__all__ = sorted(_SUBMODULES | {"__version__"})


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'grainforge' has no attribute {name!r}")
