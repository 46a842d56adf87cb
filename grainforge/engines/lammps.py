"""LAMMPS: multi-sphere grains as rigid bodies, under MPI; its runner, settling run, deck and checks.

A deck (`write_deck`) holds ``data.pack`` (the member spheres, ``atom_style sphere``, each with its body as
molecule id), ``bodies.rigid`` (the ``fix rigid/small ... infile``: every body's exact mass, centre of mass
and inertia tensor), ``units.json`` and ``in.pack`` (from ``lammps_templates/pack.in``), in SI units:
``lmp -in in.pack`` or ``mpirun -np N lmp -in in.pack``. Contacts are Hertz (``pair_style granular``,
``hertz/material``, Mindlin tangential, Tsuji damping from the restitution coefficient), walls the container as a
granular wall region (box: ``block``, cylinder: ``cylinder``, the top open). LAMMPS has no region that reads an
STL, so a mesh container's walls are a layer of frozen spheres (atom type 2, never integrated) behind its
faces (`wall_spheres`): 2 to 4 A / r^2 of them for walls of area A and the smallest member radius r.

Gravity acts on the member atoms' masses, so the members' densities are set (`member_masses`) so that their
masses sum to the body's and put its centre of mass where the body's is: then gravity's force and torque on
each body are exact. The run ends with ``atoms.dump`` (every member sphere with its body, sorted by atom id:
one file whatever the number of ranks) and ``bodies.dump`` (each body's mass, principal moments and
orientation); `read_result` fits each body's pose to its members (Kabsch).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from ..bodies import bounding_radii, scaled
from ..errors import EngineError
from ..geometry import kabsch, matrix_to_quat, quat_to_matrix
from ..io.atomic import atomic_dir, write_text
from ..io.dem import read_dump_last
from ..parallel import available_cpus
from .options import DeckOptions, with_fields
from .physics import (
    GRAVITY,
    check_history,
    check_pack,
    deck_folder,
    deck_timestep,
    finished_deck,
    first_calm_step,
    freefall_from_log,
    open_walls,
    settle_by_deck,
)
from .process import (
    EngineRun,
    cap_to_cores,
    fill_template,
    find_engine,
    line_buffered,
    log_costs,
    mpi_command,
    run_engine,
)

__all__ = [
    "CONTACT_LAW",
    "member_masses",
    "run_lammps",
    "default_ranks",
    "settle",
    "write_deck",
    "run_deck",
    "read_result",
    "check_lammps",
    "log_costs",
    "wall_spheres",
    "member_atoms",
    "data_file_lines",
    "rigid_file_lines",
]

#: the normal contact law of its decks (pair_style granular hertz/material),
#: the ``law`` of `grainforge.engines.physics.contact_young`
CONTACT_LAW = "hertz"


def default_ranks() -> int:
    """MPI ranks by default: the cores this process may use.

    Returns
    -------
    int
    """
    return available_cpus()


def run_lammps(
    deck: str | os.PathLike, *, workdir, ranks: int = 1, oversubscribe=False, executable=None, variables=None, **kw
) -> EngineRun:
    """``lmp -in DECK`` in ``workdir``, under ``mpirun -np RANKS`` for more than one rank.

    Parameters
    ----------
    deck : path-like
        The deck folder.
    workdir : path-like
        The folder the run works in (its inputs, log and results).
    ranks : int
        MPI processes (at most the CPUs, unless ``oversubscribe``: `mpi_command`).
    oversubscribe : bool
        Allow more threads or ranks than the CPUs this process may use.
    executable : path-like, optional
        The ``lmp`` to run (default: on PATH).
    variables : dict, optional
        ``-var NAME VALUE`` pairs.
    **kw
        `grainforge.engines.process.run_engine` keywords.

    Returns
    -------
    EngineRun
    """
    exe = find_engine("lmp", executable)
    cmd = [exe, "-in", str(Path(deck).resolve()), "-log", "none", "-echo", "none"]
    for k, v in (variables or {}).items():
        cmd += ["-var", str(k), str(v)]
    cmd = line_buffered(mpi_command(cmd, int(ranks), oversubscribe=oversubscribe))
    return run_engine(cmd, workdir=workdir, log_name=kw.pop("log_name", "lammps.log"), **kw)


# ----------------------------------------------------------------------------------------------
# members' masses: gravity on each body exact
# ----------------------------------------------------------------------------------------------
def member_masses(centers, radii, mass: float, centroid) -> np.ndarray:
    """Member masses that sum to ``mass`` and whose centre of mass is ``centroid``, as close as possible
    (relative) to masses proportional to the members' volumes, all positive.

    m_j = m0_j (1 + a + b . (x_j - c)) with m0 the volume shares of ``mass``: four linear equations in
    (a, b); where that would leave a member almost massless, a bounded least-squares solution of the same
    equations with every member at least a share of its volume's mass (LAMMPS refuses a zero density). When the
    centroid lies outside the hull of the members' centres (a grain of two or three spheres, a grain cut
    by the scan's edge) no positive masses reach it: the closest centre of mass is returned, and the offset
    is gravity's lever arm on that body (`write_deck` reports the largest).

    Parameters
    ----------
    centers : ndarray, shape (k, 3)
        The body's member sphere centres.
    radii : ndarray, shape (k,)
        Their radii.
    mass : float
        The body's exact mass, which the members' masses sum to.
    centroid : array-like, shape (3,)
        The body's exact centre of mass, where the members' should be.

    Returns
    -------
    ndarray, shape (k,)
    """
    x = np.asarray(centers, float) - np.asarray(centroid, float)
    v = np.asarray(radii, float) ** 3
    m0 = mass * v / v.sum()
    # rows: sum m = M, sum m x = 0 (about the centroid); unknowns (a, b) of m = m0 (1 + a + b.x)
    a_mat = np.vstack([np.r_[m0.sum(), m0 @ x], np.column_stack([m0 @ x, (m0[:, None] * x).T @ x])])
    rhs = np.r_[0.0, -(m0 @ x)]
    coef = np.linalg.lstsq(a_mat, rhs, rcond=None)[0]
    m = m0 * (1.0 + coef[0] + x @ coef[1:])
    if np.all(m > 1e-3 * m0):
        return m
    from scipy.optimize import lsq_linear

    # the same four equations, lengths scaled to about 1, each member at least a share of its volume's mass
    eq = np.vstack([np.ones(len(v)), x.T / max(np.abs(x).max(), 1e-300)])
    rhs = np.r_[mass, 0.0, 0.0, 0.0]
    for floor in (1e-2, 1e-4, 1e-6):
        sol = lsq_linear(eq, rhs, bounds=(floor * m0, np.inf), method="bvls", tol=1e-14).x
        if np.abs(eq @ sol - rhs).max() < 1e-12 * mass:
            break
    return sol * (mass / sol.sum())


# ----------------------------------------------------------------------------------------------
# the deck
# ----------------------------------------------------------------------------------------------
def _wall_region(container, unit: float, top: float, contact: str) -> str:
    """The granular wall region of a box or a cylinder, its top open, and its wall fix with the ``contact``
    model; "" for a mesh container."""
    o = np.asarray(container.origin, float) * unit
    if container.kind == "box":
        lx, ly, _ = (float(s) * unit for s in container.size)
        region = (
            f"region container block {o[0]:.17g} {o[0] + lx:.17g} {o[1]:.17g} {o[1] + ly:.17g} "
            f"{o[2]:.17g} {top * unit:.17g} side in open 6 units box"
        )
    elif container.kind == "cylinder":
        r = float(container.size[0]) * unit
        region = (
            f"region container cylinder z {o[0]:.17g} {o[1]:.17g} {r:.17g} {o[2]:.17g} {top * unit:.17g} "
            "side in open 2 units box"
        )
    else:
        return ""
    return f"{region}\nfix walls grains wall/gran/region granular {contact} region container"


def wall_spheres(wall_vertices, wall_faces, radius: float) -> np.ndarray:
    """Centres of the frozen spheres that stand for a mesh container's walls in LAMMPS (no LAMMPS region
    reads an STL): the walls' faces split until no edge is longer than 1.4 ``radius``, a sphere of
    ``radius`` behind every vertex along its normal, as deep as a sphere of ``radius`` resting in the widest
    hollow between three of them sinks (0.83 ``radius``): a member sphere at least that large never crosses
    the wall surface, and stands at most 0.17 ``radius`` proud of it on a wall sphere's top.

    Parameters
    ----------
    wall_vertices, wall_faces : ndarray
        The open walls, faces towards the grains (`grainforge.containers.Container.walls`).
    radius : float
        The wall spheres' radius (the deck uses the smallest member sphere's).

    Returns
    -------
    ndarray, (k, 3)
    """
    import trimesh
    from trimesh.remesh import subdivide_to_size

    edge = 1.4 * radius
    v, f = subdivide_to_size(np.asarray(wall_vertices, float), np.asarray(wall_faces), max_edge=edge, max_iter=60)
    mesh = trimesh.Trimesh(v, f, process=True)  # merges the split faces' shared vertices
    # a sphere of ``radius`` on three wall spheres at the corners of a triangle of side ``edge``
    depth = np.sqrt(4.0 * radius**2 - edge**2 / 3.0) - radius
    return np.asarray(mesh.vertices) - np.asarray(mesh.vertex_normals) * depth


def member_atoms(si, mass, material, frozen, r_wall):
    """The data file's atoms (member spheres, type 1, densities balanced so each body's members' centre of
    mass is its centroid; wall spheres, type 2, no body) and molecules, and each body's remaining offset of the
    members' centre of mass over d_eq.

    Parameters
    ----------
    si : BodySet
        The bodies, metres.
    mass : ndarray, shape (n,)
        Each body's mass, kg.
    material : Material
        Its density is the wall spheres'.
    frozen : ndarray, shape (m, 3)
        Wall sphere centres, metres.
    r_wall : float
        Their radius, metres.

    Returns
    -------
    atoms, molecules : list of str
        The ``Atoms # sphere`` and ``Molecules`` lines.
    offset : ndarray, shape (n,)
    """
    n = len(si)
    atoms, mols = [], []
    offset = np.zeros(n)
    for i in range(n):
        s = np.flatnonzero(si.sphere_body == i)
        m = member_masses(si.centers[s], si.radii[s], mass[i], si.centroid[i])
        com = (m[:, None] * si.centers[s]).sum(0) / m.sum()
        offset[i] = np.linalg.norm(com - si.centroid[i]) / (2 * si.equivalent_radius[i])
        rho = m / (4.0 / 3.0 * np.pi * si.radii[s] ** 3)
        for j, k in enumerate(s):
            c = si.centers[k]
            atoms.append(f"{k + 1} 1 {2 * si.radii[k]:.17g} {rho[j]:.17g} {c[0]:.17g} {c[1]:.17g} {c[2]:.17g}")
            mols.append(f"{k + 1} {i + 1}")
    for j, c in enumerate(frozen, start=si.radii.size + 1):  # wall spheres: type 2, no body, never moved
        atoms.append(f"{j} 2 {2 * r_wall:.17g} {material.density:.17g} {c[0]:.17g} {c[1]:.17g} {c[2]:.17g}")
        mols.append(f"{j} 0")
    return atoms, mols, offset


def data_file_lines(si, frozen, lo, hi, atoms, mols) -> list:
    """The lines of a LAMMPS data file: the box, the atoms (sphere style) and their molecules.

    Parameters
    ----------
    si : BodySet
        The bodies, metres.
    frozen : ndarray, shape (m, 3)
        Wall sphere centres.
    lo, hi : array-like, shape (3,)
        The box's corners, metres.
    atoms, mols : list of str
        `member_atoms`' lines.

    Returns
    -------
    list of str
    """
    return [
        f"grainforge: {si.radii.size} member spheres of {len(si)} rigid bodies, {len(frozen)} wall spheres (SI units)",
        "",
        f"{si.radii.size + len(frozen)} atoms",
        "2 atom types",
        "",
        f"{lo[0]:.17g} {hi[0]:.17g} xlo xhi",
        f"{lo[1]:.17g} {hi[1]:.17g} ylo yhi",
        f"{lo[2]:.17g} {hi[2]:.17g} zlo zhi",
        "",
        "Atoms # sphere",
        "",
        *atoms,
        "",
        "Molecules",
        "",
        *mols,
    ]


def rigid_file_lines(si, mass, material, v0: float) -> list:
    """The lines of ``bodies.rigid`` (``fix rigid/small ... infile``): each body's exact mass, centroid, inertia and
    initial velocity.

    Parameters
    ----------
    si : BodySet
        The bodies, metres.
    mass : ndarray, shape (n,)
        Each body's mass, kg.
    material : Material
        Its density scales the bodies' unit-density inertia.
    v0 : float
        The bodies' downward speed, m/s.

    Returns
    -------
    list of str
        A comment, the count, one line per body.
    """
    n = len(si)
    rigid = [
        f"# grainforge: {n} bodies; id mass xcm ycm zcm ixx iyy izz ixy ixz iyz vx vy vz lx ly lz "
        "ixcm iycm izcm (SI, about the centre of mass)",
        str(n),
    ]
    for i in range(n):
        c, t = si.centroid[i], material.density * si.inertia[i]
        rigid.append(
            f"{i + 1} {mass[i]:.17g} {c[0]:.17g} {c[1]:.17g} {c[2]:.17g} {t[0, 0]:.17g} {t[1, 1]:.17g} "
            f"{t[2, 2]:.17g} {t[0, 1]:.17g} {t[0, 2]:.17g} {t[1, 2]:.17g} 0 0 {-float(v0):.17g} 0 0 0 0 0 0"
        )
    return rigid


def write_deck(folder, bodies, container, options: DeckOptions | None = None, **fields) -> Path:
    """The LAMMPS deck folder (see the module). ``lmp -in FOLDER/in.pack`` runs it, under MPI too.

    Parameters
    ----------
    folder : path-like
        Written atomically.
    bodies : BodySet
        At their final poses, pack units.
    container : Container
        A box or a cylinder (a granular wall region), or a mesh (`wall_spheres`).
    options : DeckOptions, optional
        The material (its ``young`` the Hertz modulus: `grainforge.engines.physics.contact_young` with
        ``law='hertz'``), unit, gravity, steps, timestep, settled test and ``v0`` (the centre-of-mass velocity
        of ``bodies.rigid``); default `DeckOptions()` (LAMMPS settles: the study is not read).
    **fields
        `DeckOptions` fields to replace.

    Returns
    -------
    Path
        The deck folder.
    """
    o = with_fields(DeckOptions, options, fields)
    unit, material, kinetic, v0 = o.unit, o.material, o.kinetic, o.v0
    check_pack(bodies, container, unit)
    si = scaled(bodies, unit)
    n = len(si)
    wall_v, wall_f = open_walls(bodies, container)
    top = float(wall_v[:, 2].max())
    contact = (  # the grains' contacts and the walls' (pair_coeff, wall/gran/region)
        f"hertz/material {float(material.young)} {material.restitution} {material.poisson} tangential mindlin "
        f"NULL 1.0 {material.friction} damping tsuji"
    )
    region = _wall_region(container, unit, top, contact)
    r_wall = float(si.radii.min())
    frozen = np.zeros((0, 3)) if region else wall_spheres(wall_v * unit, wall_f, r_wall)
    rb = float(bounding_radii(si).max())
    lo = np.minimum(wall_v.min(0) * unit, si.centers.min(0)) - 2 * rb
    hi = np.maximum(wall_v.max(0) * unit, si.centers.max(0)) + 2 * rb
    hi[2] += 4 * rb  # room above the rim: a body that jumps out is reported, not lost at the box
    mass = material.density * si.volume
    atoms, mols, offset = member_atoms(si, mass, material, frozen, r_wall)
    if len(frozen):
        lo = np.minimum(lo, frozen.min(0) - 2 * rb)
        hi = np.maximum(hi, frozen.max(0) + 2 * rb)
    data = data_file_lines(si, frozen, lo, hi, atoms, mols)
    rigid = rigid_file_lines(si, mass, material, v0)
    r_max = float(si.radii.max())
    skin = 0.2 * float(si.radii.min())
    mean_d = float(2 * si.equivalent_radius.mean())
    step_dt = deck_timestep(bodies, material, unit, o.dt, o.dt_factor, o.unsafe_dt)  # s
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_text(tmp / "data.pack", "\n".join(data) + "\n")
        write_text(tmp / "bodies.rigid", "\n".join(rigid) + "\n")
        write_text(
            tmp / "units.json",
            json.dumps(
                {
                    "units": "si",
                    "length_per_m": 1.0,
                    "mass_per_kg": 1.0,
                    "time_per_s": 1.0,
                    "unit_of_pack": unit,
                    # gravity's lever arm where the members' centre of mass cannot reach the body's (member_masses)
                    "gravity_offset_over_deq_max": float(offset.max()),
                    "bodies_with_gravity_offset_over_1e-6": int((offset > 1e-6).sum()),
                }
            )
            + "\n",
        )
        fill_template(
            "pack.in",
            tmp / "in.pack",
            folder="lammps_templates",
            langevin="" if o.body_damping is None else f"langevin 0.0 0.0 {float(o.body_damping):.6g} 48271",
            n=n,
            spheres=int(si.radii.size),
            young=float(material.young),
            contact=contact,
            steps=int(o.steps),
            every=int(o.check_every),
            kinetic=float(kinetic),
            gravity=float(o.gravity),
            dt=step_dt,
            calm_after=first_calm_step(kinetic, mean_d, step_dt),
            mgd=float(mass.sum() * GRAVITY * mean_d),
            skin=skin,
            ghost=2 * rb + 2 * r_max + 2 * skin,
            walls=region
            or f"# the walls: {len(frozen)} frozen spheres (atom type 2, radius {r_wall:.6g} m) in data.pack",
            wall_kind="a granular wall region, its top open"
            if region
            else f"{len(frozen)} frozen wall spheres (type 2) behind its faces, its top open",
            container=repr(container),
        )
    return folder


def run_deck(
    deck,
    *,
    ranks: int | None = None,
    oversubscribe: bool = False,
    variables: dict | None = None,
    timeout: float | None = None,
    executable=None,
    progress: tuple | None = None,
    stall: float | None = None,
) -> EngineRun:
    """``[mpirun -np RANKS] lmp -in DECK/in.pack -var k v ...`` in DECK.

    Parameters
    ----------
    deck : path-like
        The deck folder.
    ranks : int, optional
        MPI ranks (default `default_ranks`).
    oversubscribe : bool
        More ranks than CPUs allowed.
    variables : dict, optional
        Deck variables to override (``steps``, ``gravity``, ``every``, ``kinetic``).
    timeout, stall : float, optional
        Seconds before the engine is stopped, and seconds without output before it is stopped as hung.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.
    progress : (regex, total, description), optional
        A progress bar.

    Returns
    -------
    EngineRun
    """
    deck = deck_folder(deck, "LAMMPS", "in.pack")
    run = run_lammps(
        deck / "in.pack",
        workdir=deck,
        ranks=default_ranks() if ranks is None else ranks,
        oversubscribe=oversubscribe,
        executable=executable,
        variables=variables,
        log_name="lammps_deck.log",
        expect=["atoms.dump", "bodies.dump"],
        timeout=timeout,
        progress=progress,
        stall=stall,
    )
    return finished_deck(run, "LAMMPS", deck)


def read_result(deck, bodies, unit: float = 1.0) -> dict:
    """What a LAMMPS deck run left, for the exported ``bodies`` (pack units, ``unit`` metres each).

    Parameters
    ----------
    deck : path-like
        The deck folder.
    bodies : BodySet
        As exported.
    unit : float
        Metres per length unit of the pack.

    Returns
    -------
    dict
        ``poses`` (n, 7, metres; each body's centroid and turn from the exported pose, fitted to its member
        spheres; NaN for a body that lost a member), ``lost`` (their indices), ``mass`` (kg), ``inertia``
        (n, 3, 3, kg m^2, world frame), ``steps`` and the ``history`` of the settled checks.
    """
    deck = Path(deck)
    si = scaled(bodies, unit)
    atoms = read_dump_last(deck / "atoms.dump", 6)
    by_id = {int(r[0]): r for r in atoms}
    n = len(si)
    poses = np.full((n, 7), np.nan)
    lost = []
    for i in range(n):
        s = np.flatnonzero(si.sphere_body == i)
        rows = [by_id.get(int(k) + 1) for k in s]
        if any(r is None for r in rows) or not np.all(np.isfinite(np.array(rows)[:, 2:5])):
            lost.append(i)
            continue
        rows = np.array(rows)
        if not (np.all(rows[:, 1] == i + 1) and np.allclose(rows[:, 5], si.radii[s], rtol=1e-9, atol=0)):
            raise EngineError(
                f"{deck / 'atoms.dump'}: the atoms of body {i} are not the deck's; log: {deck / 'lammps_deck.log'}"
            )
        rot, t = kabsch(si.centers[s] - si.centroid[i], rows[:, 2:5])
        poses[i, :3] = t
        poses[i, 3:] = matrix_to_quat(rot)
    props = read_dump_last(deck / "bodies.dump", 12)
    mass, inertia = np.full(n, np.nan), np.full((n, 3, 3), np.nan)
    for r in props:
        i = int(r[0]) - 1
        if 0 <= i < n:
            rot = quat_to_matrix(r[8:12])
            mass[i] = r[1]
            inertia[i] = rot @ np.diag(r[5:8]) @ rot.T
    text = (deck / "lammps_deck.log").read_text(errors="replace") if (deck / "lammps_deck.log").is_file() else ""
    return {
        "poses": poses,
        "lost": lost,
        "mass": mass,
        "inertia": inertia,
        **check_history(text),
    }


# ----------------------------------------------------------------------------------------------
# settling
# ----------------------------------------------------------------------------------------------
def settle(bodies, container, poses_init, workdir, options, *, dt: float, top: float | None = None):
    """Settle ``bodies`` from ``poses_init`` with LAMMPS under MPI in ``workdir`` (a deck written and run there).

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
        The material, unit, settled test, limits, ``ranks`` and ``oversubscribe``.
    dt : float
        Timestep, s.
    top : float, optional
        Unused (the deck's walls reach above the bodies).

    Returns
    -------
    result : dict
        ``steps``, ``settled``, ``lost``, ``history``, ``poses`` (n, 7, metres), ``ranks``, ``costs``
        (`log_costs`).
    run : EngineRun
        The finished process.
    """
    nranks = default_ranks() if options.ranks is None else int(options.ranks)
    nranks = cap_to_cores(nranks, "[settle] ranks", oversubscribe=options.oversubscribe)
    here = sys.modules[__name__]
    res, run = settle_by_deck(
        here, bodies, container, poses_init, workdir, options, dt=dt, ranks=nranks, oversubscribe=options.oversubscribe
    )
    res["ranks"] = nranks
    res["costs"] = log_costs(run.log_text())
    return res, run


# ----------------------------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------------------------
def check_lammps(workdir, *, steps: int = 1000, dt: float = 1e-4, executable=None, ranks: int = 1) -> dict:
    """Run a one-sphere free fall in LAMMPS; return its result and the analytic drop's error.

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
    ranks : int
        MPI ranks.

    Returns
    -------
    dict
    """
    workdir = Path(workdir)
    z0 = 0.5
    deck = fill_template(
        "freefall.in", workdir / "freefall.in", folder="lammps_templates", dt=dt, steps=steps, z0=z0, zmax=1.0
    )
    run = run_lammps(deck, workdir=workdir, executable=executable, ranks=ranks, timeout=300)
    return freefall_from_log("lammps", z0, run, r"LAMMPS \(([^)]+)\)", steps)
