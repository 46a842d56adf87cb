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


#: `run_engine`: seconds of silence in the log after which an engine is taken as hung
STALL = 1800.0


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
    progress: tuple | None = None,
    stall: float | None = None,
) -> EngineRun:
    """Run an engine command in ``workdir``, its stdout and stderr going to ``workdir/log_name``.

    The engine runs in a process group of its own; when grainforge stops (an error, Ctrl-C, SIGTERM or
    SIGHUP through the CLI, a timeout, a stall) the whole group is ended, so no engine process is left.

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
        error); `STALL` by default. The engines print at every settling check.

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
    t0 = time.perf_counter()
    with open(log_path, "wb") as fh:
        try:
            proc = subprocess.Popen(cmd, cwd=workdir, stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=run_env, start_new_session=True)
        except (FileNotFoundError, PermissionError) as exc:
            raise EngineError(f"cannot start {cmd[0]!r}: {exc}") from exc
        try:
            _wait(proc, log_path, t0, timeout, progress, stall)
        except _Stalled as exc:
            _end_group(proc)
            raise EngineError(f"{' '.join(cmd)} wrote nothing to its log for {stall:.0f} s and was stopped as hung "
                              f"(a larger [settle] stall allows longer silences); log: {log_path}") from exc
        except subprocess.TimeoutExpired as exc:
            _end_group(proc)
            raise EngineError(f"{' '.join(cmd)} ran past {timeout} s and was stopped; log: {log_path}") from exc
        except BaseException:
            _end_group(proc)  # Ctrl-C, a signal or an error here must not leave the engine running
            raise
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


class _Stalled(Exception):
    pass


def _end_group(proc):
    """End ``proc`` and every process of its group: SIGTERM, then SIGKILL after 5 s."""
    import signal

    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 10.0)):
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


def _wait(proc, log_path, t0, timeout, progress, stall):
    """Wait for ``proc``, polling once a second: the timeout, the log's silence (``stall``), and with
    ``progress`` a tqdm bar moved by the log."""
    import re
    import time

    bar = rx = None
    if progress is not None:
        from tqdm.auto import tqdm

        pattern, total, desc = progress
        rx = re.compile(pattern.encode())
        bar = tqdm(total=total, desc=desc, unit="step", unit_scale=True)
    size, quiet_since = -1, time.monotonic()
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
            if now != size:
                size, quiet_since = now, time.monotonic()
            elif time.monotonic() - quiet_since > stall:
                raise _Stalled()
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
        raise EngineError(f"{path} is not the result an engine run writes ({type(exc).__name__}: {exc}); "
                          f"log: {log_path}") from exc
    if not isinstance(out, dict):
        raise EngineError(f"{path} is not the result an engine run writes (a JSON object); log: {log_path}")
    return out


def free_cores(sample: float = 0.5) -> int:
    """Cores no other process keeps busy now: the CPUs available less the busy share of ``/proc/stat`` over
    ``sample`` seconds (this process waits meanwhile, so it does not count itself). At least 1.

    Returns
    -------
    int
    """
    import time

    from .parallel import available_cpus

    def times():
        with open("/proc/stat") as fh:
            v = [int(x) for x in fh.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0)
        return sum(v), idle

    cpus = available_cpus()
    try:
        t0, i0 = times()
        time.sleep(sample)
        t1, i1 = times()
    except OSError:
        return cpus
    busy = 1.0 - (i1 - i0) / max(t1 - t0, 1)
    total = os.cpu_count() or cpus
    return max(1, min(cpus, cpus - int(round(busy * total))))


def yade_threads(threads) -> int:
    """OpenMP threads for a YADE run: a number as given, or ``"auto"``: `free_cores`."""
    if threads == "auto":
        return free_cores()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise EngineError(f"threads must be a whole number, at least 1, or 'auto', got {threads!r}")
    return threads


def run_yade(script: str | os.PathLike, *args, workdir, threads=1, executable=None, env=None, **kw) -> EngineRun:
    """``yade -n -x SCRIPT ARGS`` (``-jN`` for N OpenMP threads, ``"auto"``: the cores free now); see
    `run_engine` for the keywords. OpenMP's threads wait passively (``OMP_WAIT_POLICY=PASSIVE``, unless
    the environment sets it): spinning threads collapse when another process shares the cores."""
    exe = find_engine("yade", executable)
    n = yade_threads(threads)
    run_env = dict(os.environ if env is None else env)
    run_env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    cmd = [exe, f"-j{n}", "-n", "-x", str(Path(script).resolve()), *map(str, args)]
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "yade.log"), env=run_env, **kw)


def run_liggghts(deck: str | os.PathLike, *, workdir, mpi_ranks: int = 1, executable=None, **kw) -> EngineRun:
    """``liggghts -in DECK`` (under ``mpirun -np N`` when ``mpi_ranks > 1``); see `run_engine`."""
    exe = find_engine("liggghts", executable)
    cmd = [exe, "-in", str(Path(deck).resolve()), "-log", "none"]
    if mpi_ranks > 1:
        cmd = [find_engine("mpirun"), "--allow-run-as-root", "-np", str(int(mpi_ranks)), *cmd]
    stdbuf = shutil.which("stdbuf")
    if stdbuf:  # line-buffered: an ERROR line reaches the log before MPI_ABORT kills the process
        cmd = [stdbuf, "-oL", "-eL", *cmd]
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "liggghts.log"), **kw)


# ----------------------------------------------------------------------------------------------
# scripts and templates shipped beside the package, and a check that each engine really works
# ----------------------------------------------------------------------------------------------
def resource(folder: str, name: str) -> Path:
    """Path of a file of ``yade_scripts/`` or ``liggghts_templates/``: inside the installed package (a
    wheel ships them as ``grainforge/yade_scripts``, ``grainforge/liggghts_templates``), or at the top
    of the checkout (an editable install).

    Parameters
    ----------
    folder : {"yade_scripts", "liggghts_templates"}
    name : str
        The file's name.

    Returns
    -------
    Path
    """
    here = Path(__file__).resolve().parent
    for path in (here / folder / name, here.parent / folder / name):
        if path.is_file():
            return path
    raise EngineError(f"{folder}/{name} is missing from {here} and from {here.parent}: reinstall grainforge "
                      "(pip install grainforge-*.whl, or pip install -e . from its checkout)")


def fill_template(name: str, dest: str | os.PathLike, **values) -> Path:
    """Fill ``liggghts_templates/NAME`` (``@{key}`` placeholders) and write it to ``dest`` atomically."""

    from .io.atomic import write_text

    text = resource("liggghts_templates", name).read_text()
    try:
        filled = _Template(text).substitute({k: _num(v) for k, v in values.items()})
    except KeyError as exc:
        raise EngineError(f"template {name} needs a value for {exc}") from None
    return write_text(dest, filled)


class _Template(__import__("string").Template):
    delimiter = "@"  # LIGGGHTS uses ${name} for its own variables


def _num(v) -> str:
    return repr(float(v)) if isinstance(v, float) else str(v)


GRAVITY = 9.81


def check_yade(workdir, *, steps: int = 1000, dt: float = 1e-4, executable=None) -> dict:
    """Run a one-sphere free fall in YADE; return its result and the analytic drop's error."""
    import json

    workdir = Path(workdir)
    run = run_yade(resource("yade_scripts", "freefall.py"), "freefall.json", steps, dt, workdir=workdir,
                   executable=executable, expect=["freefall.json"], timeout=300)
    res = json.loads((workdir / "freefall.json").read_text())
    return _freefall_result("yade", res["z0"], res["z"], res["t"], run, version=res["version"], steps=steps)


def check_liggghts(workdir, *, steps: int = 1000, dt: float = 1e-4, executable=None, mpi_ranks: int = 1) -> dict:
    """Run a one-sphere free fall in LIGGGHTS; return its result and the analytic drop's error."""
    import re

    workdir = Path(workdir)
    z0 = 0.5
    deck = fill_template("freefall.in", workdir / "freefall.in", dt=dt, steps=steps, z0=z0, zmax=1.0)
    run = run_liggghts(deck, workdir=workdir, executable=executable, mpi_ranks=mpi_ranks, timeout=300)
    text = run.log_text()
    m = re.search(r"grainforge-result z=(\S+) t=(\S+)", text)
    if m is None:
        raise EngineError(f"LIGGGHTS printed no result line; log: {run.log}")
    version = re.search(r"LIGGGHTS \(Version ([^,)]+)", text)
    return _freefall_result("liggghts", z0, float(m.group(1)), float(m.group(2)), run,
                            version=version.group(1) if version else "unknown", steps=steps)


def _freefall_result(engine, z0, z, t, run: EngineRun, *, version, steps) -> dict:
    """Compare with z0 - g t^2 / 2. A leapfrog started from rest at t = -dt/2 (YADE) drops
    g dt^2 n (n + 1) / 2 in n steps, a relative offset of 1/n; velocity Verlet (LIGGGHTS) is exact.
    The tolerance allows twice that offset."""
    expected = z0 - 0.5 * GRAVITY * t * t
    drop = z0 - expected
    err = abs((z0 - z) - drop) / drop
    tol = 2.0 / steps
    return {"engine": engine, "version": version, "z": z, "z_expected": expected, "t": t, "steps": steps,
            "drop_rel_error": err, "tolerance": tol, "ok": bool(err < tol), "seconds": run.seconds,
            "log": str(run.log)}


# ----------------------------------------------------------------------------------------------
# do the engines integrate the bodies grainforge wrote with the grain's own mass and inertia?
# ----------------------------------------------------------------------------------------------
def _tensor_error(a, b) -> float:
    import numpy as np

    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def yade_body_check(bodies, workdir, *, density: float = 2650.0, steps: int = 10, frame: str = "exact",
                    executable=None) -> list[dict]:
    """Write ``bodies`` for YADE, load them with ``yade_scripts/grainforge_yade.py`` and step without
    gravity; per body: YADE's mass, centre and global inertia against grainforge's (relative errors)."""
    import json

    import numpy as np

    from .io.dem import write_body_table, write_yade_clumps

    workdir = Path(workdir)
    write_yade_clumps(workdir / "clumps.txt", bodies)
    write_body_table(workdir / "bodies.csv", bodies)
    args = [workdir, "check.json", density, steps, frame]  # the loader's frame option
    run_yade(resource("yade_scripts", "check_bodies.py"), *args, workdir=workdir, executable=executable,
             expect=["check.json"], timeout=600)
    res = json.loads((workdir / "check.json").read_text())
    out = []
    for i, c in enumerate(res["clumps"]):
        d_eq = 2.0 * float(bodies.equivalent_radius[i])
        out.append({"mass": c["mass"], "mass_error": abs(c["mass"] / (density * bodies.volume[i]) - 1.0),
                    "inertia_error": _tensor_error(c["inertia"], density * bodies.inertia[i]),
                    "centre_offset_over_deq": float(np.linalg.norm(np.array(c["pos"]) - bodies.centroid[i]) / d_eq),
                    "dropped_offdiagonal": c["dropped_offdiagonal"], "members": c["members"]})
    return out


def liggghts_body_check(bodies, workdir, *, density: float = 2650.0, steps: int = 10, executable=None) -> list[dict]:
    """Write ``bodies`` as LIGGGHTS multisphere templates, insert each once, step without gravity and
    dump what LIGGGHTS integrates; per body: mass and inertia tensor errors against grainforge's."""
    import numpy as np

    from .io.dem import write_liggghts_templates

    workdir = Path(workdir)
    write_liggghts_templates(workdir / "liggghts", bodies, density=density)
    reach = float(np.max(np.linalg.norm(bodies.centers - bodies.centroid[bodies.sphere_body], axis=1)
                         + bodies.radii))
    half = 4.0 * reach * max(1, len(bodies)) ** (1 / 3) + 2 * reach
    deck = fill_template("bodies_check.in", workdir / "in.check", templates="liggghts/templates.in",
                         n=len(bodies), lo=-half, hi=half, radius=half - 1.5 * reach, dt=1e-7, steps=steps,
                         dump="props.txt", skin=0.1 * float(bodies.radii.min()))
    run = run_liggghts(deck, workdir=workdir, executable=executable, expect=["props.txt"], timeout=600)
    lines = (workdir / "props.txt").read_text().strip().splitlines()
    start = max(i for i, l in enumerate(lines) if l.startswith("ITEM: ENTRIES")) + 1
    rows = np.array([[float(v) for v in l.split()] for l in lines[start:]])
    if len(rows) != len(bodies):
        raise EngineError(f"LIGGGHTS inserted {len(rows)} of {len(bodies)} bodies; log: {run.log}")
    out = []
    for r in rows[np.argsort(rows[:, 0])]:
        i = int(r[0]) - 1  # multisphere type i + 1 is body i
        axes = r[5:14].reshape(3, 3).T  # columns ex, ey, ez
        tensor = axes @ np.diag(r[2:5]) @ axes.T
        out.append({"mass": r[1], "mass_error": abs(r[1] / (density * bodies.volume[i]) - 1.0),
                    "inertia_error": _tensor_error(tensor, density * bodies.inertia[i])})
    return out


def yade_frame_errors(bodies, frame: str = "exact") -> dict:
    """What YADE will integrate for each body, predicted without running it: the loader's frame option
    (``'exact'``: ghost members; ``'balance'``: member densities; ``'spheres'``: none) and YADE's sphere-sum
    frame of ``yade_scripts/grainforge_yade.py`` replayed in numpy.

    Returns arrays ``inertia_error`` (relative, Frobenius) and ``centre_offset_over_deq``.
    """
    import importlib.util

    import numpy as np

    spec = importlib.util.spec_from_file_location("grainforge_yade", resource("yade_scripts", "grainforge_yade.py"))
    gy = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gy)
    inertia_err, offset = [], []
    for i in range(len(bodies)):
        s = bodies.sphere_body == i
        c0, t0, v = bodies.centroid[i], bodies.inertia[i], bodies.volume[i]
        centers, radii = bodies.centers[s], bodies.radii[s]
        rho = (gy.member_densities(centers, radii, c0, t0, 1.0) if frame == "balance"
               else np.ones(len(radii)))
        if frame == "exact":
            gpos, g_r, g_rho = gy.ghost_members(centers, radii, rho, c0, t0)
            centers = np.vstack([centers, gpos])
            radii = np.concatenate([radii, np.full(len(gpos), g_r)])
            rho = np.concatenate([rho, np.full(len(gpos), g_rho)])
        c, t = gy.sphere_sum_tensor(centers, radii, rho)
        _, axes = np.linalg.eigh(t)
        d = c - c0
        about = t0 + v * (d @ d * np.eye(3) - np.outer(d, d))
        local = axes.T @ about @ axes
        kept = axes @ np.diag(np.diag(local)) @ axes.T
        inertia_err.append(_tensor_error(kept, t0))
        offset.append(float(np.linalg.norm(d) / (2.0 * bodies.equivalent_radius[i])))
    return {"inertia_error": np.array(inertia_err), "centre_offset_over_deq": np.array(offset)}
