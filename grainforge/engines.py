"""DEM engines as subprocesses: find them, run them, keep their logs, check their exit codes.

YADE runs as ``yade -n -x SCRIPT ARGS`` under Debian's own Python (not this environment's), LIGGGHTS
as ``liggghts -in DECK`` (``mpirun -np N liggghts -in DECK`` for plain spheres). Every run writes
its whole output to a log file in the run folder; a missing engine, a non-zero exit or a missing
output file raises `grainforge.errors.EngineError` naming the command and the log.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from .errors import EngineError

log = logging.getLogger(__name__)

#: where each engine comes from, for the messages
INSTALL = {
    "yade": "apt-get install yade (Debian 12: YADE 2023.02a)",
    "liggghts": "apt-get install liggghts (Debian 12: LIGGGHTS-PUBLIC 3.8.0)",
    "mpirun": "apt-get install openmpi-bin",
}


@dataclass(frozen=True)
class EngineRun:
    """What an engine run left behind."""

    command: tuple[str, ...]
    returncode: int
    log: Path
    workdir: Path
    seconds: float

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


def find_engine(name: str, executable: str | os.PathLike | None = None) -> str:
    """Path of an engine executable: ``executable`` if given, else ``name`` on PATH.

    Raises
    ------
    EngineError
        Not found; the message says how to install it.
    """
    exe = str(executable) if executable else name
    found = shutil.which(exe)
    if found is None:
        how = INSTALL.get(name, f"install {name}")
        raise EngineError(f"DEM engine {exe!r} not found on PATH; install it with: {how}")
    return found


def run_engine(
    command: Sequence[str],
    *,
    workdir: str | os.PathLike,
    log_name: str = "engine.log",
    expect: Sequence[str] = (),
    timeout: float | None = None,
    env: dict | None = None,
) -> EngineRun:
    """Run an engine command in ``workdir``, its stdout and stderr going to ``workdir/log_name``.

    Parameters
    ----------
    command : sequence of str
        The full command; ``command[0]`` must be an executable (see `find_engine`).
    expect : sequence of str
        Files (relative to ``workdir``) the run must leave; a missing one is an error.
    timeout : float, optional
        Seconds before the engine is killed (an error).
    """
    import time

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / log_name
    cmd = tuple(str(c) for c in command)
    run_env = dict(os.environ if env is None else env)
    # YADE runs Debian's python3: a virtual environment's variables must not leak into it
    for var in ("PYTHONHOME", "PYTHONPATH", "VIRTUAL_ENV"):
        run_env.pop(var, None)
    log.info("running %s in %s", " ".join(cmd), workdir)
    t0 = time.perf_counter()
    with open(log_path, "wb") as fh:
        try:
            proc = subprocess.run(cmd, cwd=workdir, stdout=fh, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, timeout=timeout, env=run_env)
        except FileNotFoundError as exc:
            raise EngineError(f"cannot start {cmd[0]!r}: {exc}") from exc
        except subprocess.TimeoutExpired as exc:
            raise EngineError(f"{' '.join(cmd)} ran past {timeout} s and was stopped; log: {log_path}") from exc
    seconds = time.perf_counter() - t0
    result = EngineRun(cmd, proc.returncode, log_path, workdir, seconds)
    if proc.returncode != 0:
        tail = "\n".join(result.log_text().strip().splitlines()[-15:])
        raise EngineError(f"{' '.join(cmd)} exited with code {proc.returncode}; log: {log_path}\n"
                          f"last lines of the log:\n{tail}")
    missing = [f for f in expect if not (workdir / f).is_file()]
    if missing:
        raise EngineError(f"{' '.join(cmd)} finished but wrote no {', '.join(missing)}; log: {log_path}")
    return result


def run_yade(script: str | os.PathLike, *args, workdir, threads: int = 1, executable=None, **kw) -> EngineRun:
    """``yade -n -x SCRIPT ARGS`` (``-jN`` for N OpenMP threads); see `run_engine` for the keywords."""
    exe = find_engine("yade", executable)
    cmd = [exe, f"-j{int(threads)}", "-n", "-x", str(Path(script).resolve()), *map(str, args)]
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "yade.log"), **kw)


def run_liggghts(deck: str | os.PathLike, *, workdir, mpi_ranks: int = 1, executable=None, **kw) -> EngineRun:
    """``liggghts -in DECK`` (under ``mpirun -np N`` when ``mpi_ranks > 1``); see `run_engine`."""
    exe = find_engine("liggghts", executable)
    cmd = [exe, "-in", str(Path(deck).resolve()), "-log", "none"]
    if mpi_ranks > 1:
        cmd = [find_engine("mpirun"), "--allow-run-as-root", "-np", str(int(mpi_ranks)), *cmd]
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "liggghts.log"), **kw)
