"""YADE: its runner, its settling run, its deck, its checks.

YADE runs as ``yade -jN -n -x SCRIPT ARGS`` under Debian's own Python (not this environment's), the
scripts from ``yade_scripts/``. Bodies are written as ``clumps.txt`` and ``bodies.csv`` (`grainforge.io.dem`)
and loaded by ``yade_scripts/grainforge_yade.py`` with their exact mass properties. Everything YADE gets
is in SI units.

- `settle`: ``yade_scripts/settle.py`` drops the bodies from their start poses into the container's
  facets until the unbalanced force and kinetic energy are small; every clump's frame is read back.
- `write_deck` / `run_deck` / `read_result`: a deck folder that runs as it is, ``yade -n -x DECK/run.py``:
  ``clumps.txt``, ``bodies.csv``, ``container.stl``, ``deck.json`` (material, gravity, timestep, the
  study: ``settle`` or ``compression``), the loader and ``run.py`` (``yade_scripts/deck_run.py``); the run
  writes ``poses.csv`` and ``result.json``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from ..bodies import bounding_radii, scaled
from ..errors import EngineError
from ..geometry import matrix_to_quat, quat_to_matrix
from ..io.atomic import atomic_dir
from ..io.dem import write_body_table, write_yade_clumps
from ..io.stl import write_stl
from .options import STUDIES, DeckOptions, with_fields
from .physics import (
    GRAVITY,
    check_pack,
    deck_folder,
    deck_timestep,
    freefall_result,
    level_set_stiffness,
    open_walls,
    read_poses,
    tensor_error,
    write_poses,
)
from .process import EngineRun, cap_to_cores, find_engine, free_cores, read_engine_json, resource, run_engine

__all__ = [
    "CONTACT_LAW",
    "check_level_set_container",
    "level_set_config",
    "STUDIES",
    "yade_threads",
    "run_yade",
    "settle",
    "write_deck",
    "run_deck",
    "read_result",
    "check_yade",
    "study",
    "yade_body_check",
    "yade_frame_errors",
    "yade_frame_report",
]

#: the normal contact law of its decks (k_n = E r (Law2_ScGeom_FrictPhys_CundallStrack)),
#: the ``law`` of `grainforge.engines.physics.contact_young`
CONTACT_LAW = "linear"

#: steps a settle of level-set bodies first pushes them apart without gravity, damped and quenched every 100
#: steps: the generated start removes the overlaps of the clumps, which lie inside their grains (on the demo's
#: settings it left 847 level-set pairs overlapping by more than 0.01 d_eq, the deepest 0.15 d_eq)
SEPARATE_STEPS = 2000

#: the studies a YADE deck runs


def yade_threads(threads, *, oversubscribe: bool = False) -> int:
    """OpenMP threads for a YADE run: a number as given (at most the CPUs this process may use, unless
    ``oversubscribe``: `cap_to_cores`), or ``"auto"``: `free_cores`.

    Parameters
    ----------
    threads : int or "auto"
        OpenMP threads.
    oversubscribe : bool
        Allow more threads or ranks than the CPUs this process may use.

    Returns
    -------
    int
    """
    if threads == "auto":
        return free_cores()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise EngineError(f"threads must be a whole number, at least 1, or 'auto', got {threads!r}")
    return cap_to_cores(threads, "[settle] threads", oversubscribe=oversubscribe)


def run_yade(
    script: str | os.PathLike, *args, workdir, threads=1, oversubscribe=False, executable=None, env=None, **kw
) -> EngineRun:
    """``yade -jN -n -x SCRIPT ARGS`` in ``workdir``.

    OpenMP's threads wait passively (``OMP_WAIT_POLICY=PASSIVE``, unless the environment sets it): spinning
    threads collapse when another process shares the cores.

    Parameters
    ----------
    script : path-like
        The YADE script run (``yade -x``).
    *args
        The script's arguments.
    workdir : path-like
        The folder the run works in (its inputs, log and results).
    threads : int or "auto"
        OpenMP threads (`yade_threads`).
    oversubscribe : bool
        More threads than CPUs allowed.
    executable : path-like, optional
        The ``yade`` to run (default: on PATH).
    env : dict, optional
        Environment variables added to the run's.
    **kw
        `grainforge.engines.process.run_engine` keywords (``expect``, ``timeout``, ``progress``, ``stall``,
        ``log_name``).

    Returns
    -------
    EngineRun
    """
    exe = find_engine("yade", executable)
    n = yade_threads(threads, oversubscribe=oversubscribe)
    run_env = dict(os.environ if env is None else env)
    run_env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    cmd = [exe, f"-j{n}", "-n", "-x", str(Path(script).resolve()), *map(str, args)]
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "yade.log"), env=run_env, **kw)


def settle(bodies, container, poses_init, workdir, options, *, dt: float, top: float | None = None):
    """Settle ``bodies`` from ``poses_init`` with YADE in ``workdir``.

    Parameters
    ----------
    bodies : BodySet
        As built (`grainforge.bodies`), pack units; ``poses_init`` places them.
    container : Container
        In pack units.
    poses_init : ndarray, shape (n, 7)
        Start poses, pack units.
    workdir : path-like
        The run's folder: its config, bodies, walls, log and result.
    options : SettleOptions
        The material, the settled test, damping, threads, limits (``unit`` metres per pack length unit).
    dt : float
        Timestep, s.
    top : float, optional
        Height (pack units) the walls reach; default: the container's.

    Returns
    -------
    result : dict
        ``steps``, ``settled``, ``lost`` (body indices), ``history``, ``poses`` (n, 7, metres), ``threads``.
    run : EngineRun
        The finished process (its log, seconds, CPU).
    """
    o = options
    unit = o.unit
    workdir = Path(workdir)
    si = scaled(bodies, unit)
    rim = float(container.bounds[1, 2]) if top is None else float(top)
    wall_v, wall_f = container.walls(top=rim + 0.5 * float(bounding_radii(bodies).max()))
    write_stl(workdir / "walls.stl", wall_v * unit, wall_f)
    poses_si = np.array(poses_init, float)
    poses_si[:, :3] *= unit
    write_poses(workdir / "poses_init.csv", poses_si)
    config = {
        **level_set_config(si, container, o.material, unit, workdir),
        # level sets: pushed apart without gravity first (the start removed the clumps' overlaps, not theirs)
        **({"separate_steps": SEPARATE_STEPS} if si.has_level_sets else {}),
        "material": o.material.__dict__,
        "gravity": GRAVITY,
        "dt": dt,
        "damping": o.damping,
        "max_steps": int(o.max_steps),
        "check_every": int(o.check_every),
        "unbalanced": o.unbalanced,
        "kinetic": o.kinetic,
        "mean_diameter": float(2 * si.equivalent_radius.mean()),
        "floor": float(container.bounds[0, 2] * unit),
        "poses_init": "poses_init.csv",
        "walls": "walls.stl",
        "out": "result.json",
        "v0": float(o.v0),
        "timing": bool(o.profile),
    }
    write_yade_clumps(workdir / "clumps.txt", si)
    write_body_table(workdir / "bodies.csv", si)
    (workdir / "config.json").write_text(json.dumps(config, indent=1))
    bar = (r"grainforge: step (\d+)", int(o.max_steps), "settle (yade)") if o.progress else None
    n_threads = yade_threads(o.threads, oversubscribe=o.oversubscribe)
    run = run_yade(
        resource("yade_scripts", "settle.py"),
        "config.json",
        workdir=workdir,
        threads=n_threads,
        oversubscribe=o.oversubscribe,
        expect=["result.json"],
        timeout=o.timeout,
        executable=o.executable,
        progress=bar,
        stall=o.stall,
    )
    res = read_engine_json(workdir / "result.json", run.log)
    try:
        poses = _compose(res, poses_si)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise EngineError(
            f"{workdir / 'result.json'} lacks what YADE's settle script writes ({type(exc).__name__}: "
            f"{exc}); log: {run.log}"
        ) from exc
    return {
        "steps": res["steps"],
        "settled": res["settled"],
        "lost": res.get("lost", []),
        "history": res.get("history", {}),
        "poses": poses,
        "threads": n_threads,
        "costs": _yade_costs(res, int(res["steps"])),
    }, run


def check_level_set_container(container) -> None:
    """An `EngineError` unless ``container`` is a box: YADE's level sets touch walls and boxes, not facets.

    Parameters
    ----------
    container : Container
        The container asked for.
    """
    if container.kind != "box":
        raise EngineError(
            f"level-set bodies settle in a box: YADE's level sets touch walls and boxes, not the facets a "
            f"{container.kind} container becomes; give [settle] container = [lx, ly, lz] (a box), or build clumps "
            f"([bodies] kind = 'clump') for this container"
        )


def level_set_config(bodies_si, container, material, unit: float, folder) -> dict:
    """The level-set part of a settle or deck config (empty for clumps): ``levelsets.npz`` written into
    ``folder``, the box's corners (m) and the contacts' stiffness.

    Parameters
    ----------
    bodies_si : BodySet
        In metres.
    container : Container
        In pack units (a box).
    material : Material
        The contact material.
    unit : float
        Metres per pack length unit.
    folder : path-like
        Where ``levelsets.npz`` goes.

    Returns
    -------
    dict
    """
    if not bodies_si.has_level_sets:
        return {}
    from ..io.dem import write_level_sets

    check_level_set_container(container)
    write_level_sets(Path(folder) / "levelsets.npz", bodies_si)
    return {
        "levelsets": "levelsets.npz",
        "box": (container.bounds * unit).tolist(),
        "kn": level_set_stiffness(bodies_si, material),
    }


def study(bodies, box, config: dict, workdir, *, threads="auto", timeout=None, executable=None, progress=None):
    """Run ``yade_scripts/study.py``: the bodies in a cuboid cell of six servo-controlled walls.

    Parameters
    ----------
    bodies : BodySet
        At their cell poses, in metres.
    box : tuple of ndarray (3,)
        The walls' inner faces at the start (lower and upper corners), metres.
    config : dict
        The study script's keys (see its docstring) but ``box`` and ``out``.
    workdir : path-like
        The run's folder: its config, bodies, log and result.
    threads : int or "auto"
        OpenMP threads (`yade_threads`).
    timeout : float, optional
        Seconds before the engine is stopped.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.
    progress : tuple, optional
        ``(total steps, label)`` for a progress bar over the steps.

    Returns
    -------
    result : dict
        The script's ``study.json``: ``records``, ``stages``, ``steps``, ``dt``, ``finished``, ``blown``,
        ``solid_volume``, ``mass``, ``clumps``.
    run : EngineRun
        The finished process.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    write_yade_clumps(workdir / "clumps.txt", bodies)
    write_body_table(workdir / "bodies.csv", bodies)
    cfg = dict(config, box=[[float(v) for v in box[0]], [float(v) for v in box[1]]], out="study.json")
    (workdir / "config.json").write_text(json.dumps(cfg, indent=1))
    bar = None if progress is None else (r"grainforge: step (\d+)", int(progress[0]), progress[1])
    run = run_yade(
        resource("yade_scripts", "study.py"),
        "config.json",
        workdir=workdir,
        threads=threads,
        expect=["study.json"],
        timeout=timeout,
        executable=executable,
        progress=bar,
        log_name="study.log",
    )
    return read_engine_json(workdir / "study.json", run.log), run


def _yade_costs(res: dict, steps: int) -> dict:
    """Where a YADE settle's time went (with ``profile``): seconds per engine class, summed over its instances,
    in the `grainforge.engines.process.log_costs` layout; empty without timing."""
    timing = res.get("timing") or {}
    if not timing:
        return {}
    sections: dict[str, float] = {}
    for key, seconds in timing.items():
        name = key.split(":", 1)[-1]
        sections[name] = sections.get(name, 0.0) + float(seconds)
    return {"loop_seconds": sum(sections.values()), "steps": steps, "sections": sections}


def _compose(res, poses_init) -> np.ndarray:
    """Grain poses from YADE's clump frames at creation (p0, R0) and at the end (p1, R1): a grain point
    p goes to R_init (p - c) + t_init at creation, then to p1 + R1 R0^T (that - p0)."""
    out = np.zeros((len(res["clumps"]), 7))
    for c in res["clumps"]:
        i = int(c["id"])
        r0, r1 = np.array(c["R0"], float), np.array(c["R1"], float)
        p0, p1 = np.array(c["p0"], float), np.array(c["p1"], float)
        if not (np.all(np.isfinite(r1)) and np.all(np.isfinite(p1))):
            out[i] = np.nan  # lost by the engine
            continue
        r_init = quat_to_matrix(poses_init[i, 3:])
        rot = r1 @ r0.T @ r_init
        t = p1 + r1 @ r0.T @ (poses_init[i, :3] - p0)
        out[i, :3] = t
        out[i, 3:] = matrix_to_quat(rot)
    return out


def write_deck(folder, bodies, container, options: DeckOptions | None = None, **fields) -> Path:
    """The YADE deck folder (see the module). ``yade -n -x FOLDER/run.py`` runs it.

    Parameters
    ----------
    folder : path-like
        Written atomically (a folder that exists is replaced only when the new one is complete).
    bodies : BodySet
        At their final poses, pack units.
    container : Container
        In pack units.
    options : DeckOptions, optional
        The material, unit, study (``"settle"`` or ``"compression"``), gravity, steps, timestep, damping and
        settled test; default `DeckOptions()`.
    **fields
        `DeckOptions` fields to replace (``material=``, ``unit=``, ``study=``, ...).

    Returns
    -------
    Path
        The deck folder.
    """
    o = with_fields(DeckOptions, options, fields)
    unit = o.unit
    check_pack(bodies, container, unit)
    si = scaled(bodies, unit)
    wall_v, wall_f = open_walls(bodies, container)
    cfg = {
        "study": o.study,
        "material": dict(o.material.__dict__),
        "gravity": float(o.gravity),
        "dt": deck_timestep(bodies, o.material, unit, o.dt, o.dt_factor, o.unsafe_dt),
        "damping": float(o.damping),
        "steps": int(o.steps),
        "check_every": int(o.check_every),
        "unbalanced": float(o.unbalanced),
        "kinetic": float(o.kinetic),
        "mean_diameter": float(2 * si.equivalent_radius.mean()),
        "floor": float(container.bounds[0, 2] * unit),
        "area": float(container.volume / container.height) * unit**2,
        "strain": float(o.strain),
        "strain_rate": float(o.strain_rate),
        "out": None,
    }
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        cfg.update(level_set_config(si, container, o.material, unit, tmp))
        write_yade_clumps(tmp / "clumps.txt", si)
        write_body_table(tmp / "bodies.csv", si)
        write_stl(tmp / "container.stl", wall_v * unit, wall_f)
        (tmp / "deck.json").write_text(json.dumps(cfg, indent=1) + "\n")
        shutil.copyfile(resource("yade_scripts", "grainforge_yade.py"), tmp / "grainforge_yade.py")
        shutil.copyfile(resource("yade_scripts", "deck_run.py"), tmp / "run.py")
    return folder


def run_deck(deck, *overrides: str, threads: int = 1, timeout: float | None = None, executable=None):
    """``yade -n -x DECK/run.py key=value ...`` in DECK; an `EngineError` naming the log if it fails.

    Parameters
    ----------
    deck : path-like
        The deck folder.
    *overrides : str
        ``key=value`` arguments of ``run.py``.
    threads : int
        OpenMP threads.
    timeout : float, optional
        Seconds before the engine is stopped (an `EngineError`); none by default.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.

    Returns
    -------
    EngineRun
    """
    deck = deck_folder(deck, "YADE", "run.py")
    return run_yade(
        deck / "run.py",
        *overrides,
        workdir=deck,
        threads=threads,
        expect=["result.json", "poses.csv"],
        timeout=timeout,
        executable=executable,
        log_name="yade_deck.log",
    )


def read_result(deck) -> dict:
    """What a YADE deck run left: ``poses`` (n, 7; metres; the exported pack is the identity), ``mass``,
    ``inertia`` (n, 3, 3, world frame, kg m^2), ``steps``, ``settled``, ``history``.

    Parameters
    ----------
    deck : path-like
        The deck folder.

    Returns
    -------
    dict
    """
    deck = Path(deck)
    res = read_engine_json(deck / "result.json", deck / "yade_deck.log")
    poses = read_poses(deck / "poses.csv")
    mass = np.array([c["mass"] for c in res["clumps"]])
    inertia = np.array([np.array(c["R1"]) @ np.diag(c["inertia"]) @ np.array(c["R1"]).T for c in res["clumps"]])
    return {
        "poses": poses,
        "mass": mass,
        "inertia": inertia,
        "steps": res["steps"],
        "settled": res["settled"],
        "history": res["history"],
    }


def check_yade(workdir, *, steps: int = 1000, dt: float = 1e-4, executable=None) -> dict:
    """Run a one-sphere free fall in YADE; return its result and the analytic drop's error.

    Parameters
    ----------
    workdir : path-like
        The folder the run works in (its inputs, log and results).
    steps : int
        Steps to run.
    dt : float
        The timestep, s.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.

    Returns
    -------
    dict
    """
    workdir = Path(workdir)
    run = run_yade(
        resource("yade_scripts", "freefall.py"),
        "freefall.json",
        steps,
        dt,
        workdir=workdir,
        executable=executable,
        expect=["freefall.json"],
        timeout=300,
    )
    res = json.loads((workdir / "freefall.json").read_text())
    return freefall_result("yade", res["z0"], res["z"], res["t"], run, version=res["version"], steps=steps)


def yade_body_check(
    bodies, workdir, *, density: float = 2650.0, steps: int = 10, frame: str = "exact", executable=None
) -> list[dict]:
    """Write ``bodies`` for YADE, load them with ``yade_scripts/grainforge_yade.py`` and step without
    gravity; per body: YADE's mass, centre and global inertia against grainforge's (relative errors).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    workdir : path-like
        The folder the run works in (its inputs, log and results).
    density : float
        Grain density, kg/m^3.
    steps : int
        Steps to run.
    frame : {"exact", "balance", "spheres"}
        The YADE loader's frame option: ghost members ('exact'), member densities ('balance'), or neither ('spheres').
    executable : path-like, optional
        The engine's program instead of the one found on PATH.

    Returns
    -------
    list of dict
    """
    workdir = Path(workdir)
    write_yade_clumps(workdir / "clumps.txt", bodies)
    write_body_table(workdir / "bodies.csv", bodies)
    args = [workdir, "check.json", density, steps, frame]  # the loader's frame option
    run_yade(
        resource("yade_scripts", "check_bodies.py"),
        *args,
        workdir=workdir,
        executable=executable,
        expect=["check.json"],
        timeout=600,
    )
    res = json.loads((workdir / "check.json").read_text())
    out = []
    for i, c in enumerate(res["clumps"]):
        d_eq = 2.0 * float(bodies.equivalent_radius[i])
        out.append(
            {
                "mass": c["mass"],
                "mass_error": abs(c["mass"] / (density * bodies.volume[i]) - 1.0),
                "inertia_error": tensor_error(c["inertia"], density * bodies.inertia[i]),
                "centre_offset_over_deq": float(np.linalg.norm(np.array(c["pos"]) - bodies.centroid[i]) / d_eq),
                "dropped_offdiagonal": c["dropped_offdiagonal"],
                "members": c["members"],
            }
        )
    return out


def yade_frame_errors(bodies, frame: str = "exact") -> dict:
    """What YADE will integrate for each body, predicted without running it: the loader's frame option
    (``'exact'``: ghost members; ``'balance'``: member densities; ``'spheres'``: none) and YADE's sphere-sum
    frame of ``yade_scripts/grainforge_yade.py`` replayed in numpy.

    Returns arrays ``inertia_error`` (relative, Frobenius) and ``centre_offset_over_deq``.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    frame : {"exact", "balance", "spheres"}
        The YADE loader's frame option: ghost members ('exact'), member densities ('balance'), or neither ('spheres').

    Returns
    -------
    dict
        ``inertia_error`` (relative, Frobenius) and ``centre_offset_over_deq``, one per body.
    """
    import importlib.util

    spec = importlib.util.spec_from_file_location("grainforge_yade", resource("yade_scripts", "grainforge_yade.py"))
    gy = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gy)
    inertia_err, offset = [], []
    for i in range(len(bodies)):
        s = bodies.sphere_body == i
        c0, t0, v = bodies.centroid[i], bodies.inertia[i], bodies.volume[i]
        centers, radii = bodies.centers[s], bodies.radii[s]
        rho = gy.member_densities(centers, radii, c0, t0, 1.0) if frame == "balance" else np.ones(len(radii))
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
        inertia_err.append(tensor_error(kept, t0))
        offset.append(float(np.linalg.norm(d) / (2.0 * bodies.equivalent_radius[i])))
    return {"inertia_error": np.array(inertia_err), "centre_offset_over_deq": np.array(offset)}


def yade_frame_report(bodies, frame: str = "exact") -> tuple[dict, dict]:
    """`yade_frame_errors` as per-body columns and a summary (median, 95th percentile, share within 1 %).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    frame : {"exact", "balance", "spheres"}
        The YADE loader's frame option.

    Returns
    -------
    columns : dict
        ``yade_inertia_error`` and ``yade_centre_offset_over_deq``, one value per body.
    summary : dict
        ``yade_inertia_error_median``, ``yade_inertia_error_p95``, ``yade_within_1pct``.
    """
    err = yade_frame_errors(bodies, frame=frame)
    e = err["inertia_error"]
    columns = {"yade_inertia_error": e, "yade_centre_offset_over_deq": err["centre_offset_over_deq"]}
    summary = {
        "yade_inertia_error_median": float(np.median(e)) if e.size else float("nan"),
        "yade_inertia_error_p95": float(np.percentile(e, 95)) if e.size else float("nan"),
        "yade_within_1pct": float(np.mean(e < 0.01)) if e.size else float("nan"),
    }
    return columns, summary
