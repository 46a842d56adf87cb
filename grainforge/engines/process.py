"""Engines as subprocesses: find them, run them in a process group of their own, watch their logs,
check their exit codes; the scripts and deck templates shipped with grainforge.

Every run writes its whole output to a log file in the run folder; a missing engine, a non-zero exit or
a missing output file raises `grainforge.errors.EngineError` naming the command and the log. The
engine modules (`grainforge.engines.yade`, `grainforge.engines.liggghts`, `grainforge.engines.lammps`)
build their commands on `run_engine`.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..errors import EngineError

__all__ = [
    "log_costs",
    "INSTALL",
    "STALL",
    "STALL_BEATS",
    "STALL_FLOOR",
    "EngineRun",
    "find_engine",
    "run_engine",
    "read_engine_json",
    "free_cores",
    "cap_to_cores",
    "line_buffered",
    "mpi_command",
    "resource",
    "fill_template",
]

log = logging.getLogger(__name__)

#: where each engine comes from, for the messages
INSTALL = {
    "yade": "apt-get install yade (Debian 12: YADE 2023.02a)",
    "liggghts": "apt-get install liggghts (Debian 12: LIGGGHTS-PUBLIC 3.8.0)",
    "lmp": "apt-get install lammps openmpi-bin (Debian 12: LAMMPS 20220106)",
    "mpirun": "apt-get install openmpi-bin",
}


#: `run_engine`: seconds of silence in the log after which an engine is always taken as hung
STALL = 600.0

#: once an engine has written to its log a few times, a silence this many times the longest interval
#: between its writes so far (and at least `STALL_FLOOR` seconds) is a hang
STALL_BEATS = 10.0
STALL_FLOOR = 120.0


@dataclass(frozen=True)
class EngineRun:
    """What an engine run left behind: its command, return code, log and folder, its wall ``seconds`` and the
    CPU seconds (user and system) of the engine and every process below it that it waited for
    (``cpu_seconds``; MPI ranks included), and the cores other processes kept busy meanwhile, on average
    (``others_cores``, from ``/proc/stat``)."""

    command: tuple[str, ...]
    returncode: int
    log: Path
    workdir: Path
    seconds: float
    cpu_seconds: float = float("nan")
    others_cores: float = float("nan")

    def log_text(self) -> str:
        """The engine's log as text (empty when it is not there)."""
        return self.log.read_text(errors="replace")


def find_engine(name: str, executable: str | os.PathLike | None = None) -> str:
    """Path of an engine executable: ``executable`` if given, else ``name`` on PATH.

    Parameters
    ----------
    name : str
        The name shown in messages.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.

    Returns
    -------
    str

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
    progress: tuple | None = None,
    stall: float | None = None,
) -> EngineRun:
    """Run an engine command in ``workdir``, its stdout and stderr going to ``workdir/log_name``.

    The engine runs in a process group of its own; when grainforge stops (an error, Ctrl-C, SIGTERM or
    SIGHUP through the CLI, a timeout, a stall) the whole group is ended, so no engine process is left; when
    the calling process dies without unwinding (SIGKILL, or SIGTERM in a script without handlers) the kernel
    ends the engine (`setpriv --pdeathsig`).

    Parameters
    ----------
    command : sequence of str
        The full command; ``command[0]`` must be an executable (see `find_engine`).
    expect : sequence of str
        Files (relative to ``workdir``) the run must leave; a missing one is an error.
    timeout : float, optional
        Seconds before the engine is killed (an error).
    progress : (regex, total, description), optional
        A progress bar fed by the last match of ``regex`` (one integer group, e.g. the step) in the log.
    stall : float, optional
        Seconds without a byte written to the log before the engine is taken as hung and killed (an
        error); `STALL` by default. Once the engine has written three times, a silence of `STALL_BEATS`
        times the longest interval between its writes so far (at least `STALL_FLOOR`, at most ``stall``)
        is a hang too: the settle scripts print at every check and YADE's every 10 s.
    workdir : path-like
        The folder the run works in (its inputs, log and results).
    log_name : str
        The log's file name in ``workdir``.
    env : dict, optional
        Environment variables added to this process's.

    Returns
    -------
    EngineRun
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
    stall = STALL if stall is None else float(stall)
    cpu0 = _children_cpu()
    load0 = _load_reading()
    t0 = time.perf_counter()
    with open(log_path, "wb") as fh:
        try:
            proc = subprocess.Popen(
                _with_parent_death(cmd, "KILL" if any(Path(c).name == "mpirun" for c in cmd) else "TERM"),
                cwd=workdir,
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=run_env,
                start_new_session=True,
            )
        except (FileNotFoundError, PermissionError) as exc:
            raise EngineError(f"cannot start {cmd[0]!r}: {exc}") from exc
        try:
            _wait(proc, log_path, t0, timeout, progress, stall)
        except _Stalled as exc:
            _end_group(proc)
            raise EngineError(
                f"{' '.join(cmd)} wrote nothing to its log for {exc.args[0]:.0f} s ({exc.args[1]}) and was "
                f"stopped as hung; log: {log_path}"
            ) from exc
        except subprocess.TimeoutExpired as exc:
            _end_group(proc)
            raise EngineError(f"{' '.join(cmd)} ran past {timeout} s and was stopped; log: {log_path}") from exc
        except BaseException:
            _end_group(proc)  # Ctrl-C, a signal or an error here must not leave the engine running
            raise
    seconds = time.perf_counter() - t0
    result = EngineRun(
        cmd, proc.returncode, log_path, workdir, seconds, _children_cpu() - cpu0, _others_cores(load0, seconds)
    )
    if proc.returncode != 0:
        tail = "\n".join(result.log_text().strip().splitlines()[-15:])
        raise EngineError(
            f"{' '.join(cmd)} exited with code {proc.returncode}; log: {log_path}\nlast lines of the log:\n{tail}"
        )
    missing = [f for f in expect if not (workdir / f).is_file()]
    if missing:
        raise EngineError(f"{' '.join(cmd)} finished but wrote no {', '.join(missing)}; log: {log_path}")
    return result


class _Stalled(Exception):
    pass


def _load_reading():
    """``(machine ticks, own ticks)`` now, or None where ``/proc`` cannot be read."""
    try:
        return _machine_ticks(), _own_ticks()
    except (OSError, ValueError, IndexError):
        return None


def _others_cores(before, seconds: float) -> float:
    """Cores other processes kept busy on average since the reading ``before``, over ``seconds`` (NaN when
    ``/proc`` cannot be read)."""
    after = _load_reading()
    if before is None or after is None or seconds <= 0:
        return float("nan")
    elapsed = after[0][0] - before[0][0]  # ticks of every CPU
    if elapsed <= 0:
        return float("nan")
    return _others_ticks(before, after) / elapsed * (os.cpu_count() or 1)


def _children_cpu() -> float:
    """CPU seconds (user and system) of this process's children that have ended and been waited for, and of
    theirs: the engine's share of the machine is the difference across its run."""
    import resource

    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return float(use.ru_utime + use.ru_stime)


def _with_parent_death(cmd: tuple, signal: str = "TERM") -> tuple:
    """``cmd`` under util-linux's ``setpriv --pdeathsig SIGNAL`` where there is one (Linux): the kernel sends
    the engine ``signal`` when the process that started it dies, even by SIGKILL or from a script that
    installs no signal handler, so no engine outlives its caller. ``mpirun`` gets KILL (while it starts its
    ranks it ignores TERM); its ranks get TERM from their own wrapper when it dies."""
    import shutil
    import sys

    setpriv = shutil.which("setpriv") if sys.platform.startswith("linux") else None
    return (setpriv, "--pdeathsig", signal, "--", *cmd) if setpriv else cmd


def _stat_fields(pid) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command name (index 0: the state, 1: the parent), or None
    when the process is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2 :].split()


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` now (from ``/proc``): MPI ranks sit in process groups of their own."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        fields = _stat_fields(entry.name) if entry.name.isdigit() else None
        if fields is not None:
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _end_group(proc):
    """End ``proc``, its process group and every process below it: SIGTERM, then SIGKILL after 5 s."""
    import signal

    def kill_each(pids, sig):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except (ProcessLookupError, PermissionError):
                pass

    below = _descendants(proc.pid) if Path("/proc").is_dir() else []
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 10.0)):
        kill_each(below, sig)
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
    try:  # members of the group that outlive its leader
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    kill_each(below, signal.SIGKILL)  # ranks in groups of their own that outlive mpirun


def _wait(proc, log_path, t0, timeout, progress, stall):
    """Wait for ``proc``, polling once a second: the timeout, the log's silence (``stall``, and the rhythm
    of the log's writes), and with ``progress`` a tqdm bar moved by the log."""
    import re
    import time

    bar = rx = None
    if progress is not None:
        from tqdm.auto import tqdm

        pattern, total, desc = progress
        rx = re.compile(pattern.encode())
        bar = tqdm(total=total, desc=desc, unit="step", unit_scale=True)
    size, quiet_since = -1, time.monotonic()
    writes, longest = 0, 0.0
    try:
        while True:
            try:
                proc.wait(timeout=1.0)
                break
            except subprocess.TimeoutExpired:
                if timeout is not None and time.perf_counter() - t0 > timeout:
                    raise
            try:
                now = log_path.stat().st_size
            except OSError:
                now = size
            t = time.monotonic()
            if now != size:
                if writes:
                    longest = max(longest, t - quiet_since)
                writes += 1
                size, quiet_since = now, t
            else:
                limit, why = stall, "the [settle] stall limit"
                if writes >= 3:
                    learned = max(STALL_FLOOR, STALL_BEATS * longest)
                    if learned < stall:
                        limit = learned
                        why = f"{STALL_BEATS:.0f} times the longest interval between its writes so far, {longest:.0f} s"
                if t - quiet_since > limit:
                    raise _Stalled(t - quiet_since, why)
            if bar is None:
                continue
            try:
                with open(log_path, "rb") as fh:
                    fh.seek(max(0, log_path.stat().st_size - 4096))
                    hits = rx.findall(fh.read())
            except OSError:
                hits = []
            if hits:
                bar.n = min(total, int(hits[-1]))
                bar.refresh()
    finally:
        if bar is not None:
            bar.close()


def read_engine_json(path, log_path) -> dict:
    """The JSON object an engine run wrote, or an `EngineError` that names the run's log.

    Parameters
    ----------
    path : path-like
        The result file.
    log_path : path-like
        The engine's log, for the message.

    Returns
    -------
    dict
    """
    import json

    try:
        out = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise EngineError(
            f"{path} is not the result an engine run writes ({type(exc).__name__}: {exc}); log: {log_path}"
        ) from exc
    if not isinstance(out, dict):
        raise EngineError(f"{path} is not the result an engine run writes (a JSON object); log: {log_path}")
    return out


def _own_ticks() -> int:
    """CPU clock ticks (user + system) spent by this process, every process below it (all threads) and the
    children it has waited for (``cutime``, ``cstime``: an engine that has ended)."""
    total = 0
    for pid in (os.getpid(), *_descendants(os.getpid())):
        fields = _stat_fields(pid)
        if fields is not None:
            total += int(fields[11]) + int(fields[12])  # utime, stime
            if pid == os.getpid():
                total += int(fields[13]) + int(fields[14])  # cutime, cstime
    return total


def _machine_ticks() -> tuple[int, int]:
    """``/proc/stat``'s first line: every CPU's ticks summed, and the idle ones among them."""
    with open("/proc/stat") as fh:
        v = [int(x) for x in fh.readline().split()[1:]]
    return sum(v), v[3] + (v[4] if len(v) > 4 else 0)


def _others_ticks(before, after) -> int:
    """Busy ticks of other processes between two ``(machine ticks, own ticks)`` readings."""
    (t0, i0), o0 = before
    (t1, i1), o1 = after
    return max(0, (t1 - t0) - (i1 - i0) - (o1 - o0))


def free_cores(sample: float = 0.5) -> int:
    """Cores no other process keeps busy now: the CPUs available less the busy share of ``/proc/stat`` over
    ``sample`` seconds, less what this process and its children spent meanwhile (its own BLAS or numba
    threads winding down after a relaxation are not another process's load). At least 1.

    Parameters
    ----------
    sample : float
        Seconds of ``/proc/stat`` sampled.

    Returns
    -------
    int
    """
    import time

    from ..parallel import available_cpus

    cpus = available_cpus()
    try:
        before = _machine_ticks(), _own_ticks()
        time.sleep(sample)
        after = _machine_ticks(), _own_ticks()
    except OSError:
        return cpus
    total = os.cpu_count() or cpus
    # /proc/stat's first line sums every CPU's ticks; a process's own ticks count once per CPU-tick
    busy = _others_ticks(before, after) / max(after[0][0] - before[0][0], 1)
    return max(1, min(cpus, cpus - int(round(busy * total))))


def line_buffered(command: Sequence[str]) -> list[str]:
    """``command`` under ``stdbuf -oL -eL`` where that exists: an engine's ERROR line reaches the log before
    ``MPI_Abort`` ends the process.

    Parameters
    ----------
    command : sequence of str
        The program and its arguments.

    Returns
    -------
    list of str
    """
    stdbuf = shutil.which("stdbuf")
    return [stdbuf, "-oL", "-eL", *command] if stdbuf else list(command)


def cap_to_cores(n: int, what: str, *, oversubscribe: bool = False) -> int:
    """``n`` processes or threads, lowered with a warning to the CPUs this process may use (more than one
    per core makes every one of them wait for the others), unless ``oversubscribe``.

    Parameters
    ----------
    n : int
        The processes or threads asked for.
    what : str
        What they are, for the warning (``"[settle] ranks"``).
    oversubscribe : bool
        Keep ``n`` as given.

    Returns
    -------
    int
    """
    from ..parallel import available_cpus

    cpus = available_cpus()
    if n > cpus and not oversubscribe:
        log.warning(
            "%s = %d is more than the %d CPU(s) this process may use: lowered to %d "
            "([settle] oversubscribe = true keeps it)",
            what,
            n,
            cpus,
            cpus,
        )
        return cpus
    return n


def mpi_command(command: Sequence[str], ranks: int, *, oversubscribe: bool = False) -> list[str]:
    """``command`` under ``mpirun -np RANKS`` (OpenMPI; root allowed, a slot per hardware thread), or as it
    is for one rank. More ranks than CPUs are lowered to the CPUs (`cap_to_cores`) unless ``oversubscribe``,
    which passes ``--oversubscribe``.

    Parameters
    ----------
    command : sequence of str
        The program and its arguments.
    ranks : int
        MPI processes; 1 runs the command without ``mpirun``.
    oversubscribe : bool
        Allow more threads or ranks than the CPUs this process may use.

    Returns
    -------
    list of str
    """
    if isinstance(ranks, bool) or not isinstance(ranks, int) or ranks < 1:
        raise EngineError(f"MPI ranks must be a whole number, at least 1, got {ranks!r}")
    ranks = cap_to_cores(ranks, "[settle] ranks", oversubscribe=oversubscribe)
    if ranks == 1:
        return list(command)
    # every rank under the parent-death signal too: a rank whose mpirun (or remote daemon) dies goes with it
    ranked = _with_parent_death(tuple(command))
    slots = ["--oversubscribe"] if oversubscribe else ["--use-hwthread-cpus"]
    return [find_engine("mpirun"), "--allow-run-as-root", *slots, "-np", str(ranks), *ranked]


def resource(folder: str, name: str) -> Path:
    """Path of a file of ``yade_scripts/``, ``liggghts_templates/`` or ``lammps_templates/``: inside the
    installed package (a wheel ships them as ``grainforge/yade_scripts``, ...), or at the top of the
    checkout (an editable install).

    Parameters
    ----------
    folder : {"yade_scripts", "liggghts_templates", "lammps_templates"}
        The shipped folder: 'yade_scripts', 'liggghts_templates' or 'lammps_templates'.
    name : str
        The file's name.

    Returns
    -------
    Path
    """
    here = Path(__file__).resolve().parent.parent  # the grainforge package
    for path in (here / folder / name, here.parent / folder / name):
        if path.is_file():
            return path
    raise EngineError(
        f"{folder}/{name} is missing from {here} and from {here.parent}: reinstall grainforge "
        "(pip install grainforge-*.whl, or pip install -e . from its checkout)"
    )


def fill_template(name: str, dest: str | os.PathLike, *, folder: str = "liggghts_templates", **values) -> Path:
    """Fill the deck template ``FOLDER/NAME`` (``@{key}`` placeholders) and write it to ``dest`` atomically.

    Parameters
    ----------
    name : str
        The template's file name.
    dest : path-like
        Where the filled deck goes.
    folder : {"liggghts_templates", "lammps_templates"}
        The shipped folder the template is read from.
    **values
        One value per placeholder (floats written to round-trip).

    Returns
    -------
    Path
    """
    from ..io.atomic import write_text

    text = resource(folder, name).read_text()
    try:
        filled = _Template(text).substitute({k: _num(v) for k, v in values.items()})
    except KeyError as exc:
        raise EngineError(f"template {name} needs a value for {exc}") from None
    return write_text(dest, filled)


class _Template(__import__("string").Template):
    delimiter = "@"  # LIGGGHTS uses ${name} for its own variables


def _num(v) -> str:
    return repr(float(v)) if isinstance(v, float) else str(v)


_LOOP = re.compile(r"^Loop time of ([\d.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", re.M)
_SECTION = re.compile(r"^(Pair|Neigh|Comm|Output|Modify|Other)\s*\|[^|]*\|\s*([\d.eE+-]+)\s*\|", re.M)
#: LIGGGHTS-PUBLIC 3.8 (the older LAMMPS log): ``Pair  time (%) = 0.0127 (8.14)``; its Other holds the fixes
_SECTION_OLD = re.compile(r"^(Pair|Neigh|Comm|Outpt|Other)\s+time \(%\) = ([\d.eE+-]+)", re.M)
_PER_RANK = re.compile(r"^(Nlocal|Nghost):\s+([\d.eE+-]+) ave", re.M)


def log_costs(text: str) -> dict:
    """Where a LAMMPS run's time went, from its log: every ``run`` block's loop time and MPI task timing
    breakdown, summed.

    Parameters
    ----------
    text : str
        A LAMMPS log.

    Returns
    -------
    dict
        ``loop_seconds``, ``steps``, ``ranks``, ``atoms``, ``sections`` (seconds per section: Pair, Neigh,
        Comm, Output, Modify, Other; the average over ranks), ``comm_share`` (Comm over the loop time),
        ``local_atoms`` and ``ghost_atoms`` (per rank, averaged over the ranks, of the last run that printed
        them). Empty
        when the log holds no finished run.
    """
    loops = _LOOP.findall(text)
    if not loops:
        return {}
    sections: dict[str, float] = {}
    for name, avg in _SECTION.findall(text) + _SECTION_OLD.findall(text):
        sections[name] = sections.get(name, 0.0) + float(avg)
    loop = sum(float(t) for t, *_ in loops)
    per_rank = dict(_PER_RANK.findall(text))  # the last run that printed them
    return {
        "loop_seconds": loop,
        "steps": sum(int(k) for _, _, k, _ in loops),
        "ranks": int(loops[-1][1]),
        "atoms": int(loops[-1][3]),
        "sections": sections,
        "comm_share": sections.get("Comm", 0.0) / loop if loop > 0 else float("nan"),
        "local_atoms": float(per_rank.get("Nlocal", "nan")),
        "ghost_atoms": float(per_rank.get("Nghost", "nan")),
    }
