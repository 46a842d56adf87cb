"""The DEM engines grainforge runs and writes decks for, one module each, over a shared layer.

- `grainforge.engines.process`: find an engine, run it in a process group of its own with a log, a
  timeout and a stall watchdog; the shipped scripts and deck templates.
- `grainforge.engines.physics`: gravity, the contact `Material`, the timestep rule, contact stiffness,
  LAMMPS-style unit systems, pose files, the checks a pack passes before a deck is written.
- `grainforge.engines.options`: `SettleOptions` and `DeckOptions`, what a settle run and a deck are asked to
  do, checked when made.
- `grainforge.engines.yade`, `grainforge.engines.liggghts`, `grainforge.engines.lammps` (MPI): each
  engine's runner, ``settle``
  (bodies from start poses into a container, poses back), ``write_deck`` / ``run_deck`` / ``read_result``
  (a deck folder that runs as it is), and its checks.

`engine_module` gives the module of an engine by name; `grainforge.settle` and `grainforge.export` call
the engines only through it and through the functions every engine module has.
"""

from __future__ import annotations

import importlib

from .options import ENGINES, START, DeckOptions, SettleOptions, check_steps
from .physics import (
    GRAVITY,
    MAX_DT_FACTOR,
    Material,
    Units,
    contact_young,
    hertz_young,
    rayleigh_time,
    read_poses,
    safe_timestep,
)
from .process import (
    INSTALL,
    STALL,
    EngineRun,
    fill_template,
    find_engine,
    free_cores,
    read_engine_json,
    resource,
    run_engine,
)

__all__ = [
    "ENGINES",
    "START",
    "SettleOptions",
    "DeckOptions",
    "check_steps",
    "engine_module",
    "GRAVITY",
    "MAX_DT_FACTOR",
    "Material",
    "Units",
    "contact_young",
    "hertz_young",
    "rayleigh_time",
    "read_poses",
    "safe_timestep",
    "INSTALL",
    "STALL",
    "EngineRun",
    "fill_template",
    "find_engine",
    "free_cores",
    "read_engine_json",
    "resource",
    "run_engine",
    "run_yade",
    "run_liggghts",
    "check_yade",
    "check_liggghts",
    "yade_body_check",
    "liggghts_body_check",
    "yade_frame_errors",
    "yade_frame_report",
    "yade_threads",
    "run_lammps",
    "check_lammps",
]

_LAZY = {
    "run_yade": "yade",
    "check_yade": "yade",
    "yade_body_check": "yade",
    "yade_frame_errors": "yade",
    "yade_frame_report": "yade",
    "yade_threads": "yade",
    "run_liggghts": "liggghts",
    "check_liggghts": "liggghts",
    "liggghts_body_check": "liggghts",
    "run_lammps": "lammps",
    "check_lammps": "lammps",
}


def engine_module(name: str):
    """The module of engine ``name``: it has ``settle``, ``write_deck``, ``run_deck``, ``read_result`` and
    ``CONTACT_LAW``.

    Parameters
    ----------
    name : str
        One of `ENGINES`.

    Returns
    -------
    module
    """
    from ..errors import InputError

    if name not in ENGINES:
        raise InputError(f"engine must be one of {', '.join(ENGINES)}, got {name!r}")
    return importlib.import_module(f"{__name__}.{name}")


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
