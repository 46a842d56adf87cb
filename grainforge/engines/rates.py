"""This machine's settle rates alone: sphere-steps per second of each engine on a reference pack, measured by
``grainforge doctor --rates`` (`grainforge.settle.reference_rate`) and kept in the user's cache, so that a
settle can say how fast it ran against what the machine does with nothing else running.

The file is ``$XDG_CACHE_HOME/grainforge/rates.json`` (``~/.cache/grainforge/rates.json`` by default): per
engine and per thread or rank count, the rate, the reference pack's sphere count and the date measured.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

__all__ = ["rates_file", "record_rate", "rate_alone"]

log = logging.getLogger("grainforge")


def rates_file() -> Path:
    """The rates file: ``$XDG_CACHE_HOME/grainforge/rates.json``, or ``~/.cache/grainforge/rates.json``.

    Returns
    -------
    Path
    """
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "grainforge" / "rates.json"


def _read(path: Path) -> dict:
    """The rates on file, or an empty table when there is none or it cannot be read (said in the log)."""
    if not path.is_file():
        return {}
    try:
        table = json.loads(path.read_text())
        if not isinstance(table, dict):
            raise ValueError("not a table")
        return table
    except (OSError, ValueError) as exc:
        log.warning("%s cannot be read (%s): `grainforge doctor --rates` writes it again", path, exc)
        return {}


def record_rate(engine: str, parallel: int, rate: float, *, spheres: int, path=None) -> Path:
    """Keep ``rate`` as this machine's rate alone for ``engine`` on ``parallel`` threads or ranks.

    Parameters
    ----------
    engine : str
        "yade", "liggghts" or "lammps".
    parallel : int
        YADE's threads or LAMMPS' ranks the rate was measured with (1 for LIGGGHTS).
    rate : float
        Sphere-steps per second on the reference pack.
    spheres : int
        Member spheres of the reference pack.
    path : path-like, optional
        The rates file (default `rates_file`).

    Returns
    -------
    Path
        The file written.
    """
    from ..io.atomic import write_json

    path = Path(path) if path is not None else rates_file()
    table = _read(path)
    table.setdefault(engine, {})[str(int(parallel))] = {
        "sphere_steps_per_second": float(rate),
        "spheres": int(spheres),
        "measured": time.strftime("%Y-%m-%d %H:%M"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, table)
    return path


def rate_alone(engine: str, parallel: int, *, path=None) -> dict | None:
    """This machine's rate alone for ``engine`` on ``parallel`` threads or ranks, as `record_rate` kept it.

    Parameters
    ----------
    engine : str
        The engine's name: 'yade', 'liggghts' or 'lammps'.
    parallel : int
        Threads (YADE) or ranks (LAMMPS) of the run.
    path : path-like, optional
        The rates file (default `rates_file`).

    Returns
    -------
    dict or None
        ``sphere_steps_per_second``, ``spheres`` and ``measured`` (the date), or None when not measured.
    """
    entry = _read(Path(path) if path is not None else rates_file()).get(engine, {}).get(str(int(parallel)))
    if not isinstance(entry, dict) or not isinstance(entry.get("sphere_steps_per_second"), (int, float)):
        return None
    return entry
