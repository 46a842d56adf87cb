"""DEM input decks that run as they are: a YADE folder, a LIGGGHTS folder, VTK for ParaView.

Each writer takes a `grainforge.bodies.BodySet` at its final poses and a `grainforge.containers.Container`
in the pack's length unit, ``unit`` metres per length unit, and writes one folder atomically.

- **YADE** (`write_yade_deck`): ``clumps.txt`` and ``bodies.csv`` (metres; exact volume, centroid and
  inertia), ``container.stl``, ``deck.json`` (material, gravity, timestep, the study), the loader
  ``grainforge_yade.py`` and ``run.py`` (from ``yade_scripts/deck_run.py``): ``yade -n -x DECK/run.py``
  builds exactly the pack and runs the study (``settle`` or ``compression``), then writes ``poses.csv``
  and ``result.json``.
- **LIGGGHTS** (`write_liggghts_deck`): ``templates/`` (one multisphere template per body, already turned,
  with the grain's exact mass and inertia tensor), ``place.in`` (one ``insert/pack`` per body into a sphere
  region of 1e-3 um around its centroid: every body lands within about 1e-7 of its equivalent diameter),
  ``container.stl`` (ASCII) and ``in.pack`` (from ``liggghts_templates/pack.in``): ``liggghts -in in.pack``.
  LIGGGHTS-PUBLIC has no command that sets a body's pose and refuses insertion regions smaller than 1e-10
  volume units (a 0.3 mm sphere in SI), so the deck runs in LAMMPS ``units micro`` (um, pg, us), where that
  floor is a 3e-4 um sphere; the conversions are written at the top of the deck.
- **VTK** (`write_vtk_deck`): ``spheres.vtp`` (points with ``radius`` and ``body``), ``meshes.vtp``,
  ``container.vtp`` (pyvista, imported only here).

`run_yade_deck` / `run_liggghts_deck` run a deck in the real engine; `read_yade_result` and
`read_liggghts_result` read back the poses, masses and inertia tensors (the round-trip tests).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from .errors import EngineError, InputError

FORMATS = ("yade", "liggghts", "vtk")
STUDIES = ("settle", "compression")
GRAVITY = 9.81
MICRO_LENGTH = 1e6  # um per metre
MICRO_PRESSURE = 1e3  # Pa per micro pressure unit (pg / (um us^2))
MICRO_DENSITY = 1e3  # kg/m^3 per pg/um^3
MICRO_ACCEL = 1e6  # m/s^2 per um/us^2
MICRO_TIME = 1e6  # us per second


def _check_pack(bodies, container, unit):
    if len(bodies) == 0:
        raise InputError("nothing to export: the body set is empty")
    if not (isinstance(unit, (int, float)) and np.isfinite(unit) and unit > 0):
        raise InputError(f"unit (metres per length unit) must be a positive number, got {unit!r}")
    if not np.all(np.isfinite(bodies.centers)) or not np.all(np.isfinite(bodies.centroid)):
        raise InputError("the bodies have non-finite positions (bodies an engine lost?): nothing exported")
    depth = container.penetration(bodies.centers, bodies.radii)
    on_wall = depth >= bodies.radii * (1 - 1e-9)
    if on_wall.any():
        nb = len(np.unique(bodies.sphere_body[on_wall]))
        raise InputError(f"{int(on_wall.sum())} member spheres of {nb} bodies have their centre on or outside the "
                         f"container's walls ({container!r}); the engines cannot resolve such a contact (the first "
                         "step gives NaN): export the settled pack ([export] source = 'settled') or a container "
                         "that holds the bodies")
    counts = np.bincount(bodies.sphere_body, minlength=len(bodies))
    if counts.min() < 2:
        raise InputError(f"body {int(np.argmin(counts))} has {int(counts.min())} member sphere(s): the decks need "
                         "at least 2 per body (LIGGGHTS templates)")


def _walls(bodies, container):
    """The container's walls, its top opened, the rim at least half a grain above the pack's top."""
    top = max(float(container.bounds[1, 2]), float((bodies.centers[:, 2] + bodies.radii).max())
              + float(bodies.equivalent_radius.max()))
    return container.walls(top=top)


def _timestep(bodies, material, unit, dt, dt_factor):
    from .settle import safe_timestep

    step, _ = safe_timestep(float(bodies.radii.min()) * unit, material, dt_factor=dt_factor, dt=dt)
    return step


def write_yade_deck(folder, bodies, container, *, material, unit: float = 1.0, study: str = "settle",
                    gravity: float = GRAVITY, steps: int = 200000, dt: float | None = None, dt_factor: float = 0.2,
                    damping: float = 0.4, check_every: int = 1000, unbalanced: float = 0.01, kinetic: float = 1e-5,
                    strain: float = 0.02, strain_rate: float = 0.5) -> Path:
    """The YADE deck folder (see the module); returns it. ``yade -n -x FOLDER/run.py`` runs it."""
    from .engines import resource
    from .io.atomic import atomic_dir
    from .io.dem import write_body_table, write_yade_clumps
    from .io.stl import write_stl
    from .settle import _scaled

    _check_pack(bodies, container, unit)
    if study not in STUDIES:
        raise InputError(f"study must be one of {', '.join(STUDIES)}, got {study!r}")
    si = _scaled(bodies, unit)
    wall_v, wall_f = _walls(bodies, container)
    cfg = {"study": study, "material": dict(material.__dict__), "gravity": float(gravity),
           "dt": _timestep(bodies, material, unit, dt, dt_factor), "damping": float(damping), "steps": int(steps),
           "check_every": int(check_every), "unbalanced": float(unbalanced), "kinetic": float(kinetic),
           "mean_diameter": float(2 * si.equivalent_radius.mean()), "floor": float(container.bounds[0, 2] * unit),
           "area": float(container.volume / container.height) * unit**2, "strain": float(strain),
           "strain_rate": float(strain_rate), "out": None}
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_yade_clumps(tmp / "clumps.txt", si)
        write_body_table(tmp / "bodies.csv", si)
        write_stl(tmp / "container.stl", wall_v * unit, wall_f)
        (tmp / "deck.json").write_text(json.dumps(cfg, indent=1) + "\n")
        shutil.copyfile(resource("yade_scripts", "grainforge_yade.py"), tmp / "grainforge_yade.py")
        shutil.copyfile(resource("yade_scripts", "deck_run.py"), tmp / "run.py")
    return folder


def write_liggghts_deck(folder, bodies, container, *, material, unit: float = 1.0, gravity: float = GRAVITY,
                        steps: int = 100000, dt: float | None = None, dt_factor: float = 0.2,
                        every: int = 1000) -> Path:
    """The LIGGGHTS deck folder (see the module); returns it. ``liggghts -in FOLDER/in.pack`` runs it."""
    from .engines import fill_template
    from .io.atomic import atomic_dir, write_text
    from .io.dem import _primes_above, write_liggghts_templates
    from .io.stl import write_stl
    from .settle import _scaled, bounding_radii

    _check_pack(bodies, container, unit)
    um = _scaled(bodies, unit * MICRO_LENGTH)
    wall_v, wall_f = _walls(bodies, container)
    wall_v = wall_v * unit * MICRO_LENGTH
    rho = material.density / MICRO_DENSITY
    young = material.young / MICRO_PRESSURE
    n = len(um)
    seeds = _primes_above(20_000_000, 2 * n)
    lines = ["# grainforge: every body at its exported centroid (a 1e-3 um region), template orientation"]
    for i, c in enumerate(um.centroid):
        lines.append(f"region r{i} sphere {c[0]:.17g} {c[1]:.17g} {c[2]:.17g} 1e-3 units box")
        lines.append(f"fix pd{i} all particledistribution/discrete {seeds[2 * i]} 1 tmpl{i} 1.0")
        lines.append(f"fix in{i} all insert/pack seed {seeds[2 * i + 1]} distributiontemplate pd{i} insert_every once "
                     f"overlapcheck no all_in no orientation constant 1.0 0.0 0.0 0.0 region r{i} "
                     f"particles_in_region 1 ntry_mc 10000")
    rb = float(bounding_radii(um).max())
    lo = np.minimum(wall_v.min(0), um.centers.min(0)) - 2 * rb
    hi = np.maximum(wall_v.max(0), um.centers.max(0)) + 2 * rb
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_liggghts_templates(tmp / "templates", um, density=rho, deck_folder="templates")
        write_text(tmp / "place.in", "\n".join(lines) + "\n")
        write_stl(tmp / "container.stl", wall_v, wall_f, name="container", ascii=True)
        fill_template(
            "pack.in", tmp / "in.pack", n=n, young_pa=f"{material.young:.6g}", steps=int(steps),
            gravity=float(gravity) / MICRO_ACCEL, every=int(every), xlo=lo[0], xhi=hi[0], ylo=lo[1], yhi=hi[1],
            zlo=lo[2], zhi=hi[2], skin=0.2 * float(um.radii.min()), young=young, poisson=material.poisson,
            restitution=material.restitution, friction=material.friction,
            dt=_timestep(bodies, material, unit, dt, dt_factor) * MICRO_TIME,
            # LIGGGHTS checks E against 5e6 .. 1e9 in the deck's own units (its SI window)
            soft=("soft_particles yes" if young < 5e6 else "hard_particles yes" if young > 1e9
                  else "# 5e6 <= E <= 1e9 (micro units): LIGGGHTS' own stiffness check stays on"))
    return folder


def write_vtk_deck(folder, bodies, container) -> Path:
    """``spheres.vtp``, ``meshes.vtp`` (when the bodies have meshes) and ``container.vtp``."""
    from .errors import require
    from .io.atomic import atomic_dir
    from .io.dem import write_vtk

    pv = require("pyvista", "render")
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_vtk(tmp, bodies)
        v, f = container.vertices, container.faces
        pv.PolyData(np.asarray(v, float), np.hstack([np.full((len(f), 1), 3), f]).ravel()).save(
            str(tmp / "container.vtp"))
    return folder


def export(bodies, container, folder, *, formats=FORMATS, material, unit: float = 1.0, **study) -> dict:
    """Write the decks of ``formats`` into ``folder`` (``yade_deck/``, ``liggghts_deck/``, ``vtk/``).

    ``study`` keywords go to the YADE deck (``study``, ``steps``, ``strain``, ...) and, where they apply
    (``steps``, ``gravity``, ``dt``, ``dt_factor``), to the LIGGGHTS deck. Returns {format: folder}.
    """
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise InputError(f"export formats must be some of {', '.join(FORMATS)}, got {list(formats)!r}")
    folder = Path(folder)
    out = {}
    if "yade" in formats:
        out["yade"] = write_yade_deck(folder / "yade_deck", bodies, container, material=material, unit=unit, **study)
    if "liggghts" in formats:
        kw = {k: v for k, v in study.items() if k in ("steps", "gravity", "dt", "dt_factor")}
        out["liggghts"] = write_liggghts_deck(folder / "liggghts_deck", bodies, container, material=material,
                                              unit=unit, **kw)
    if "vtk" in formats:
        out["vtk"] = write_vtk_deck(folder / "vtk", bodies, container)
    return out


# ----------------------------------------------------------------------------------------------
# running a deck and reading it back
# ----------------------------------------------------------------------------------------------
def run_yade_deck(deck, *overrides: str, threads: int = 1, timeout: float | None = None, executable=None):
    """``yade -n -x DECK/run.py key=value ...`` in DECK; an `EngineError` naming the log if it fails."""
    from .engines import run_yade

    deck = Path(deck)
    if not (deck / "run.py").is_file():
        raise InputError(f"{deck}: not a grainforge YADE deck (no run.py)")
    return run_yade(deck / "run.py", *overrides, workdir=deck, threads=threads, expect=["result.json", "poses.csv"],
                    timeout=timeout, executable=executable, log_name="yade_deck.log")


def run_liggghts_deck(deck, *, variables: dict | None = None, timeout: float | None = None, executable=None):
    """``liggghts -in DECK/in.pack -var k v ...`` in DECK; an `EngineError` naming the log if it fails."""
    from .engines import find_engine, run_engine

    deck = Path(deck)
    if not (deck / "in.pack").is_file():
        raise InputError(f"{deck}: not a grainforge LIGGGHTS deck (no in.pack)")
    cmd = [find_engine("liggghts", executable), "-in", "in.pack", "-log", "none"]
    for k, v in (variables or {}).items():
        cmd += ["-var", str(k), str(v)]
    stdbuf = shutil.which("stdbuf")
    if stdbuf:
        cmd = [stdbuf, "-oL", "-eL", *cmd]
    run = run_engine(cmd, workdir=deck, log_name="liggghts_deck.log", expect=["atoms.txt", "bodies.txt"],
                     timeout=timeout)
    if "grainforge-deck-done" not in run.log_text():
        raise EngineError(f"LIGGGHTS did not reach the end of {deck / 'in.pack'}; log: {run.log}")
    return run


def read_yade_result(deck) -> dict:
    """What a YADE deck run left: ``poses`` (n, 7; metres; the exported pack is the identity), ``mass``,
    ``inertia`` (n, 3, 3, world frame, kg m^2), ``steps``, ``settled``, ``history``."""
    from .settle import read_poses

    deck = Path(deck)
    res = json.loads((deck / "result.json").read_text())
    poses = read_poses(deck / "poses.csv")
    mass = np.array([c["mass"] for c in res["clumps"]])
    inertia = np.array([np.array(c["R1"]) @ np.diag(c["inertia"]) @ np.array(c["R1"]).T for c in res["clumps"]])
    return {"poses": poses, "mass": mass, "inertia": inertia, "steps": res["steps"], "settled": res["settled"],
            "history": res["history"]}


def read_liggghts_result(deck, bodies, unit: float = 1.0) -> dict:
    """What a LIGGGHTS deck run left, for the exported ``bodies`` (pack units, ``unit`` metres each):
    ``poses`` (n, 7, metres: each body's centroid and turn, fitted to its member spheres), ``mass`` (kg),
    ``inertia`` (n, 3, 3, kg m^2, world frame), matched to the bodies by their centres."""
    from scipy.spatial import cKDTree

    from .liggghts import _kabsch, _last_block
    from .settle import _scaled, matrix_to_quat

    deck = Path(deck)
    si = _scaled(bodies, unit)
    atoms = _last_block(deck / "atoms.txt", 5)
    atoms = atoms[np.argsort(atoms[:, 0])]
    if len(atoms) != si.radii.size:
        raise EngineError(f"{deck / 'atoms.txt'}: {len(atoms)} member spheres, the deck has {si.radii.size}")
    xyz = atoms[:, 1:4] / MICRO_LENGTH
    poses = np.full((len(si), 7), np.nan)
    for i in range(len(si)):
        s = si.sphere_body == i
        rot, t = _kabsch(si.centers[s] - si.centroid[i], xyz[s])
        poses[i, :3] = t
        poses[i, 3:] = matrix_to_quat(rot)
    props = _last_block(deck / "bodies.txt", 16)
    xcm = props[:, 13:16] / MICRO_LENGTH
    _, idx = cKDTree(xcm).query(poses[:, :3])  # LIGGGHTS' body order is its own
    props = props[idx]
    mass = props[:, 0] * 1e-15
    inertia = []
    for r in props:
        axes = r[4:13].reshape(3, 3).T  # columns ex, ey, ez
        inertia.append(axes @ np.diag(r[1:4]) @ axes.T * 1e-15 / MICRO_LENGTH**2)
    return {"poses": poses, "mass": mass, "inertia": np.array(inertia), "body_centre": xcm[idx]}
