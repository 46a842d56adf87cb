"""LIGGGHTS-PUBLIC: its runner, its settling run, its deck, its checks.

A deck (`write_deck`) holds ``templates/`` (one multisphere template per body, already turned, with the
grain's exact mass and inertia tensor), ``place.in`` (one ``insert/pack`` per body into a tiny sphere
region around its centroid: every body lands within about 1e-7 of its equivalent diameter),
``container.stl`` (ASCII), ``units.json`` and ``in.pack`` (from ``liggghts_templates/pack.in``):
``liggghts -in in.pack``. LIGGGHTS-PUBLIC has no command that sets a body's pose and refuses insertion
regions smaller than 1e-10 volume units (a 0.3 mm sphere in SI), so the deck runs in the finest LAMMPS
unit system that keeps its coordinates under `grainforge.engines.physics.MAX_COORDINATE`
(`grainforge.engines.physics.Units`: ``micro`` (um, pg, us) or ``cgs``); the conversions are written at
the top of the deck.

`settle` writes such a deck from the start poses and runs it until settled; poses are read back from
the member spheres (a Kabsch fit of each template to its atoms, which carry consecutive ids per body in
insertion order). Multisphere runs serial in LIGGGHTS-PUBLIC (``mpirun`` is for plain spheres).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from ..bodies import bounding_radii, scaled
from ..errors import EngineError, InputError
from ..geometry import kabsch, matrix_to_quat
from ..io.atomic import atomic_dir, write_text
from ..io.dem import liggghts_template_line, primes_above, read_dump_last, write_liggghts_templates
from ..io.stl import write_stl
from .options import DeckOptions, with_fields
from .physics import (
    GRAVITY,
    Units,
    check_history,
    check_pack,
    deck_folder,
    deck_timestep,
    finished_deck,
    first_calm_step,
    freefall_from_log,
    open_walls,
    settle_by_deck,
    tensor_error,
)
from .process import EngineRun, fill_template, find_engine, line_buffered, log_costs, mpi_command, run_engine

__all__ = [
    "CONTACT_LAW",
    "INSERT_BATCH",
    "run_liggghts",
    "settle",
    "write_deck",
    "run_deck",
    "read_result",
    "check_liggghts",
    "liggghts_body_check",
]

#: the normal contact law of its decks (pair_style gran model hertz),
#: the ``law`` of `grainforge.engines.physics.contact_young`
CONTACT_LAW = "hertz"

#: bodies a LIGGGHTS deck inserts per batch (templates live only for their batch: LIGGGHTS 3.8's per-run template
#: set-up grows with the cube of the templates present; docs/benchmarks.md, "The measurements behind the constants")
INSERT_BATCH = 50


def run_liggghts(deck: str | os.PathLike, *, workdir, mpi_ranks: int = 1, executable=None, **kw) -> EngineRun:
    """``liggghts -in DECK`` in ``workdir`` (under ``mpirun -np N`` when ``mpi_ranks > 1``: plain spheres only).

    Parameters
    ----------
    deck : path-like
        The deck folder.
    workdir : path-like
        The folder the run works in (its inputs, log and results).
    mpi_ranks : int
        MPI ranks (1: a plain serial run).
    executable : path-like, optional
        The ``liggghts`` to run (default: on PATH).
    **kw
        `grainforge.engines.process.run_engine` keywords.

    Returns
    -------
    EngineRun
    """
    exe = find_engine("liggghts", executable)
    cmd = line_buffered(mpi_command([exe, "-in", str(Path(deck).resolve()), "-log", "none"], int(mpi_ranks)))
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "liggghts.log"), **kw)


def settle(bodies, container, poses_init, workdir, options, *, dt: float, top: float | None = None):
    """Settle ``bodies`` from ``poses_init`` with LIGGGHTS in ``workdir`` (a deck written and run there).

    YADE's ``damping``, ``unbalanced``, ``threads`` and ``top`` do not apply (LIGGGHTS dissipates by
    restitution; multisphere runs serial).

    Parameters
    ----------
    bodies : BodySet
        As built, pack units.
    container : Container
        In pack units.
    poses_init : ndarray, shape (n, 7)
        Start poses, pack units.
    workdir : path-like
        The run's folder (the deck in ``deck/``).
    options : SettleOptions
        The material, unit, settled test, limits.
    dt : float
        Timestep, s.
    top : float, optional
        Unused (the deck's walls reach above the bodies).

    Returns
    -------
    result : dict
        ``steps``, ``settled``, ``lost``, ``history``, ``poses`` (n, 7, metres), ``costs`` (the log's timing
        breakdown, `grainforge.engines.process.log_costs`).
    run : EngineRun
        The finished process.
    """
    res, run = settle_by_deck(sys.modules[__name__], bodies, container, poses_init, workdir, options, dt=dt)
    res["costs"] = log_costs(run.log_text())
    return res, run


def _placing(um, u, insert_batch: int, v0: float, rho: float) -> list:
    """The lines of ``place.in``: every body at its exported centroid, its template's orientation, inserted
    ``insert_batch`` at a time (each batch's templates defined, inserted in one step and removed again), the
    templates of density ``rho`` in the deck's units."""
    n = len(um)
    seeds = primes_above(20_000_000, 2 * n)
    tseeds = primes_above(10_000, n)
    lines = [
        f"# grainforge: every body at its exported centroid (a region of {u.region:g} length units), template",
        f"# orientation, inserted {insert_batch} at a time: each batch's templates are defined, inserted in one",
        "# step (the run's first steps) and removed again: LIGGGHTS 3.8 re-initialises every template present at each",
        "# run, at a cost growing with the cube of their number.",
    ]
    for b0 in range(0, n, insert_batch):
        batch = range(b0, min(n, b0 + insert_batch))
        lines += [
            liggghts_template_line(um, i, density=rho, seed=tseeds[i], folder="templates", body_type=i - b0 + 1)
            for i in batch
        ]
        for i, c in zip(batch, um.centroid[b0 : b0 + len(batch)]):
            lines.append(f"region r{i} sphere {c[0]:.17g} {c[1]:.17g} {c[2]:.17g} {u.region:g} units box")
            lines.append(f"fix pd{i} all particledistribution/discrete {seeds[2 * i]} 1 tmpl{i} 1.0")
            lines.append(
                f"fix in{i} all insert/pack seed {seeds[2 * i + 1]} distributiontemplate pd{i} "
                f"insert_every once overlapcheck no all_in no orientation constant 1.0 0.0 0.0 0.0 "
                f"vel constant 0.0 0.0 {-v0 * u.velocity:.17g} region r{i} "
                f"particles_in_region 1 ntry_mc 10000"
            )
        lines.append(f"run 1  # inserts bodies {b0} to {batch[-1]}")
        lines += [f"unfix {kind}{i}" for kind in ("in", "pd", "tmpl") for i in batch]
    return lines


def write_deck(
    folder,
    bodies,
    container,
    options: DeckOptions | None = None,
    *,
    units: str = "auto",
    insert_batch: int = INSERT_BATCH,
    **fields,
) -> Path:
    """The LIGGGHTS deck folder (see the module). ``liggghts -in FOLDER/in.pack`` runs it.

    Parameters
    ----------
    folder : path-like
        Written atomically.
    bodies : BodySet
        At their final poses, pack units.
    container : Container
        In pack units.
    options : DeckOptions, optional
        The material, unit, gravity, steps, timestep, settled test (``kinetic``, ``check_every``) and ``v0``;
        default `DeckOptions()` (LIGGGHTS settles: the study is not read).
    units : {"auto", "micro", "cgs", "si"}
        The deck's unit system (`Units`; "auto" from the pack's extent).
    insert_batch : int
        Bodies inserted per step (`INSERT_BATCH`).
    **fields
        `DeckOptions` fields to replace.

    Returns
    -------
    Path
        The deck folder.
    """
    o = with_fields(DeckOptions, options, fields)
    unit, material, kinetic = o.unit, o.material, o.kinetic
    check_pack(bodies, container, unit)
    if int(insert_batch) < 1:
        raise InputError(f"insert_batch must be at least 1, got {insert_batch}")
    wall_v, wall_f = open_walls(bodies, container)
    extent = float(max(np.abs(wall_v).max(), np.abs(bodies.centers).max() + bodies.radii.max())) * unit * 3
    u = Units.for_extent(extent) if units == "auto" else Units(units)
    um = scaled(bodies, unit * u.length)
    wall_v = wall_v * unit * u.length
    rho = material.density * u.density
    young = material.young * u.pressure
    lines = _placing(um, u, int(insert_batch), float(o.v0), rho)
    n = len(um)
    si_volume = float(bodies.volume.sum()) * unit**3
    mean_d = float(2 * bodies.equivalent_radius.mean()) * unit
    step_dt = deck_timestep(bodies, material, unit, o.dt, o.dt_factor, o.unsafe_dt)  # s
    rb = float(bounding_radii(um).max())
    lo = np.minimum(wall_v.min(0), um.centers.min(0)) - 2 * rb
    hi = np.maximum(wall_v.max(0), um.centers.max(0)) + 2 * rb
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_liggghts_templates(tmp / "templates", um, density=rho, commands=False)
        write_text(tmp / "place.in", "\n".join(lines) + "\n")
        write_text(
            tmp / "units.json",
            json.dumps({"units": u.name, "length_per_m": u.length, "mass_per_kg": u.mass, "time_per_s": u.time}) + "\n",
        )
        write_stl(tmp / "container.stl", wall_v, wall_f, name="container", ascii=True)
        fill_template(
            "pack.in",
            tmp / "in.pack",
            n=n,
            young_pa=f"{material.young:.6g}",
            steps=int(o.steps),
            kinetic=float(kinetic),
            mgd=float(material.density * si_volume * GRAVITY * mean_d) * u.energy,
            units=u.name,
            conversions=u.describe(),
            region=f"{u.region:g}",
            gravity=float(o.gravity) * u.accel,
            every=int(o.check_every),
            xlo=lo[0],
            xhi=hi[0],
            ylo=lo[1],
            yhi=hi[1],
            zlo=lo[2],
            zhi=hi[2],
            skin=0.2 * float(um.radii.min()),
            young=young,
            poisson=material.poisson,
            restitution=material.restitution,
            friction=material.friction,
            dt=step_dt * u.time,
            calm_after=first_calm_step(kinetic, mean_d, step_dt),
            # LIGGGHTS checks E against 5e6 .. 1e9 in the deck's own units (its SI window)
            soft=(
                "soft_particles yes"
                if young < 5e6
                else "hard_particles yes"
                if young > 1e9
                else f"# 5e6 <= E <= 1e9 ({u.name} units): LIGGGHTS' own stiffness check stays on"
            ),
        )
    return folder


def run_deck(
    deck,
    *,
    variables: dict | None = None,
    timeout: float | None = None,
    executable=None,
    progress: tuple | None = None,
    stall: float | None = None,
):
    """``liggghts -in DECK/in.pack -var k v ...`` in DECK; an `EngineError` naming the log if it fails.

    Parameters
    ----------
    deck : path-like
        The deck folder.
    variables : dict, optional
        ``-var`` values.
    timeout : float, optional
        Seconds before the engine is stopped (an `EngineError`); none by default.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.
    progress : tuple, optional
        (total steps, description) for a progress bar read from the log.
    stall : float, optional
        Seconds without output from the engine before it is stopped as hung.

    Returns
    -------
    EngineRun
    """
    deck = deck_folder(deck, "LIGGGHTS", "in.pack")
    cmd = [find_engine("liggghts", executable), "-in", "in.pack", "-log", "none"]
    for k, v in (variables or {}).items():
        cmd += ["-var", str(k), str(v)]
    run = run_engine(
        line_buffered(cmd),
        workdir=deck,
        log_name="liggghts_deck.log",
        expect=["atoms.txt", "bodies.txt"],
        timeout=timeout,
        progress=progress,
        stall=stall,
    )
    return finished_deck(run, "LIGGGHTS", deck)


def read_result(deck, bodies, unit: float = 1.0) -> dict:
    """What a LIGGGHTS deck run left, for the exported ``bodies`` (pack units, ``unit`` metres each):
    ``poses`` (n, 7, metres: each body's centroid and turn, fitted to its member spheres; NaN for a body
    whose spheres LIGGGHTS lost), ``lost`` (their indices), ``mass`` (kg), ``inertia`` (n, 3, 3, kg m^2,
    world frame) matched to the bodies by their centres, ``steps`` and the ``history`` of the checks.

    Parameters
    ----------
    deck : path-like
        The deck folder.
    bodies : BodySet
        The DEM bodies.
    unit : float
        Metres per length unit of the pack.

    Returns
    -------
    dict
    """
    from scipy.spatial import cKDTree

    deck = Path(deck)
    u = Units(json.loads((deck / "units.json").read_text())["units"])
    si = scaled(bodies, unit)
    atoms = read_dump_last(deck / "atoms.txt", 5)
    by_id = {int(r[0]): r for r in atoms}
    counts = np.bincount(si.sphere_body, minlength=len(si))
    first = np.concatenate([[0], np.cumsum(counts)])
    poses = np.full((len(si), 7), np.nan)
    lost = []
    for i in range(len(si)):
        # one insert/pack per body, in order: body i's atoms carry ids first[i] + 1 ... in its template's order
        rows = [by_id.get(k) for k in range(first[i] + 1, first[i + 1] + 1)]
        s = si.sphere_body == i
        if any(r is None for r in rows) or not np.all(np.isfinite(np.array(rows)[:, 1:4])):
            lost.append(i)
            continue
        rows = np.array(rows)
        if not np.allclose(rows[:, 4] / u.length, si.radii[s], rtol=1e-9, atol=0):
            raise EngineError(
                f"{deck / 'atoms.txt'}: atoms {first[i] + 1}-{first[i + 1]} do not have body {i}'s "
                "radii (the insertion order is not the deck's)"
            )
        rot, t = kabsch(si.centers[s] - si.centroid[i], rows[:, 1:4] / u.length)
        poses[i, :3] = t
        poses[i, 3:] = matrix_to_quat(rot)
    ok = np.flatnonzero(np.all(np.isfinite(poses), axis=1))
    props = read_dump_last(deck / "bodies.txt", 16)
    mass, inertia = np.full(len(si), np.nan), np.full((len(si), 3, 3), np.nan)
    centre = np.full((len(si), 3), np.nan)
    if len(ok) and len(props):
        xcm = props[:, 13:16] / u.length
        _, idx = cKDTree(xcm).query(poses[ok, :3])  # LIGGGHTS' body order is its own
        for i, j in zip(ok, idx):
            r = props[j]
            axes = r[4:13].reshape(3, 3).T  # columns ex, ey, ez
            mass[i] = r[0] / u.mass
            inertia[i] = axes @ np.diag(r[1:4]) @ axes.T / u.inertia
            centre[i] = xcm[j]
    text = "\n".join(f.read_text(errors="replace") for f in deck.glob("*.log"))
    return {
        "poses": poses,
        "lost": lost,
        "mass": mass,
        "inertia": inertia,
        "body_centre": centre,
        **check_history(text),
    }


def check_liggghts(workdir, *, steps: int = 1000, dt: float = 1e-4, executable=None, mpi_ranks: int = 1) -> dict:
    """Run a one-sphere free fall in LIGGGHTS; return its result and the analytic drop's error.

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
    mpi_ranks : int
        MPI ranks (1: a plain serial run).

    Returns
    -------
    dict
    """
    workdir = Path(workdir)
    z0 = 0.5
    deck = fill_template("freefall.in", workdir / "freefall.in", dt=dt, steps=steps, z0=z0, zmax=1.0)
    run = run_liggghts(deck, workdir=workdir, executable=executable, mpi_ranks=mpi_ranks, timeout=300)
    return freefall_from_log("liggghts", z0, run, r"LIGGGHTS \(Version ([^,)]+)", steps)


def liggghts_body_check(bodies, workdir, *, density: float = 2650.0, steps: int = 10, executable=None) -> list[dict]:
    """Write ``bodies`` as LIGGGHTS multisphere templates, insert each once, step without gravity and
    dump what LIGGGHTS integrates; per body: mass and inertia tensor errors against grainforge's.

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
    executable : path-like, optional
        The engine's program instead of the one found on PATH.

    Returns
    -------
    list of dict
    """
    workdir = Path(workdir)
    write_liggghts_templates(workdir / "liggghts", bodies, density=density)
    reach = float(np.max(np.linalg.norm(bodies.centers - bodies.centroid[bodies.sphere_body], axis=1) + bodies.radii))
    half = 4.0 * reach * max(1, len(bodies)) ** (1 / 3) + 2 * reach
    deck = fill_template(
        "bodies_check.in",
        workdir / "in.check",
        templates="liggghts/templates.in",
        n=len(bodies),
        lo=-half,
        hi=half,
        radius=half - 1.5 * reach,
        dt=1e-7,
        steps=steps,
        dump="props.txt",
        skin=0.1 * float(bodies.radii.min()),
    )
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
        out.append(
            {
                "mass": r[1],
                "mass_error": abs(r[1] / (density * bodies.volume[i]) - 1.0),
                "inertia_error": tensor_error(tensor, density * bodies.inertia[i]),
            }
        )
    return out
