"""DEM input decks that run as they are: a YADE folder, a LIGGGHTS folder, VTK for ParaView.

Each writer takes a `grainforge.bodies.BodySet` at its final poses and a `grainforge.containers.Container`
in the pack's length unit, ``unit`` metres per length unit, and writes one folder atomically.

- **YADE** (`write_yade_deck`): ``clumps.txt`` and ``bodies.csv`` (metres; exact volume, centroid and
  inertia), ``container.stl``, ``deck.json`` (material, gravity, timestep, the study), the loader
  ``grainforge_yade.py`` and ``run.py`` (from ``yade_scripts/deck_run.py``): ``yade -n -x DECK/run.py``
  builds exactly the pack and runs the study (``settle`` or ``compression``), then writes ``poses.csv``
  and ``result.json``.
- **LIGGGHTS** (`write_liggghts_deck`): ``templates/`` (one multisphere template per body, already turned,
  with the grain's exact mass and inertia tensor), ``place.in`` (one ``insert/pack`` per body into a tiny
  sphere region around its centroid: every body lands within about 1e-7 of its equivalent diameter),
  ``container.stl`` (ASCII), ``units.json`` and ``in.pack`` (from ``liggghts_templates/pack.in``):
  ``liggghts -in in.pack``. LIGGGHTS-PUBLIC has no command that sets a body's pose and refuses insertion
  regions smaller than 1e-10 volume units (a 0.3 mm sphere in SI), so the deck runs in the finest LAMMPS
  unit system that keeps its coordinates under `MAX_COORDINATE` (`Units`: ``micro`` (um, pg, us) or
  ``cgs``); the conversions are written at the top of the deck.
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
from .settle import GRAVITY

FORMATS = ("yade", "liggghts", "vtk")
STUDIES = ("settle", "compression")
#: LAMMPS unit systems a deck may use: units per metre, per kilogram, per second
UNIT_SYSTEMS = {"micro": (1e6, 1e15, 1e6), "cgs": (1e2, 1e3, 1.0), "si": (1.0, 1.0, 1.0)}
#: the largest coordinate (in the deck's units) a LIGGGHTS deck is given: LIGGGHTS' mesh-wall contact
#: test misfires beyond (measured: micro units at 4e7 um put walls in contact 9 cm away, cgs at 8e3 cm not)
MAX_COORDINATE = 1e6
#: bodies a LIGGGHTS deck inserts per batch (templates live only for their batch: LIGGGHTS 3.8's per-run template
#: set-up grows with the cube of the templates present; measured 50: 0.8 s, 200: 10 s, 708: about 40 min at once;
#: 708 in batches of 50: 10 s with 2000 steps)
INSERT_BATCH = 50


class Units:
    """A LAMMPS unit system and the factors from SI to it."""

    def __init__(self, name: str):
        if name not in UNIT_SYSTEMS:
            raise InputError(f"units must be one of {', '.join(UNIT_SYSTEMS)}, got {name!r}")
        self.name = name
        self.length, self.mass, self.time = UNIT_SYSTEMS[name]
        self.density = self.mass / self.length**3
        self.pressure = self.mass / (self.length * self.time**2)
        self.accel = self.length / self.time**2
        self.velocity = self.length / self.time
        self.energy = self.mass * self.length**2 / self.time**2
        self.inertia = self.mass * self.length**2

    @classmethod
    def for_extent(cls, extent_m: float) -> "Units":
        """The finest system whose coordinates stay below `MAX_COORDINATE` for a pack of this extent: LIGGGHTS
        refuses insertion regions under 1e-10 volume units, so finer units place bodies closer (a region of
        1e-3 um in micro, 10 um in cgs, 0.5 mm in SI)."""
        for name in ("micro", "cgs", "si"):
            if extent_m * UNIT_SYSTEMS[name][0] < MAX_COORDINATE:
                return cls(name)
        return cls("si")

    @property
    def region(self) -> float:
        """Radius of the sphere region each body is inserted into, in these units (volume > 1e-10)."""
        return {"micro": 1e-3, "cgs": 1e-3, "si": 5e-4}[self.name]

    def describe(self) -> str:
        return {"micro": "length um (1e-6 m), mass pg (1e-15 kg), time us (1e-6 s), pressure 1e3 Pa, density "
                         "1e3 kg/m^3, acceleration 1e6 m/s^2 (g = 9.81e-6), force 1e-9 N, energy 1e-15 J",
                "cgs": "length cm, mass g, time s, pressure 0.1 Pa (dyn/cm^2), density 1e3 kg/m^3 (g/cm^3), "
                       "acceleration 0.01 m/s^2 (g = 981), force 1e-5 N (dyn), energy 1e-7 J (erg)",
                "si": "SI: m, kg, s"}[self.name]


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


def _timestep(bodies, material, unit, dt, dt_factor, unsafe_dt=False):
    from .settle import safe_timestep

    step, _ = safe_timestep(float(bodies.radii.min()) * unit, material, dt_factor=dt_factor, dt=dt,
                            unsafe_dt=unsafe_dt)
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
                        every: int = 1000, kinetic: float = 1e-5, v0: float = 0.0, unsafe_dt: bool = False,
                        units: str = "auto", insert_batch: int = INSERT_BATCH) -> Path:
    """The LIGGGHTS deck folder (see the module); returns it. ``liggghts -in FOLDER/in.pack`` runs it.
    ``insert_batch`` bodies are inserted per step (`INSERT_BATCH`)."""
    from .engines import fill_template
    from .io.atomic import atomic_dir, write_text
    from .io.dem import _primes_above, liggghts_template_line, write_liggghts_templates
    from .io.stl import write_stl
    from .settle import _scaled, bounding_radii

    _check_pack(bodies, container, unit)
    if int(insert_batch) < 1:
        raise InputError(f"insert_batch must be at least 1, got {insert_batch}")
    wall_v, wall_f = _walls(bodies, container)
    extent = float(max(np.abs(wall_v).max(), np.abs(bodies.centers).max() + bodies.radii.max())) * unit * 3
    u = Units.for_extent(extent) if units == "auto" else Units(units)
    um = _scaled(bodies, unit * u.length)
    wall_v = wall_v * unit * u.length
    rho = material.density * u.density
    young = material.young * u.pressure
    n = len(um)
    seeds = _primes_above(20_000_000, 2 * n)
    tseeds = _primes_above(10_000, n)
    lines = [f"# grainforge: every body at its exported centroid (a region of {u.region:g} length units), template",
             f"# orientation, inserted {insert_batch} at a time: each batch's templates are defined, inserted in one",
             "# step (the run's first steps) and removed again: LIGGGHTS 3.8 re-initialises every template present at each",
             "# run, at a cost growing with the cube of their number."]
    for b0 in range(0, n, int(insert_batch)):
        batch = range(b0, min(n, b0 + int(insert_batch)))
        lines += [liggghts_template_line(um, i, density=rho, seed=tseeds[i], folder="templates", body_type=i - b0 + 1)
                  for i in batch]
        for i, c in zip(batch, um.centroid[b0:b0 + len(batch)]):
            lines.append(f"region r{i} sphere {c[0]:.17g} {c[1]:.17g} {c[2]:.17g} {u.region:g} units box")
            lines.append(f"fix pd{i} all particledistribution/discrete {seeds[2 * i]} 1 tmpl{i} 1.0")
            lines.append(f"fix in{i} all insert/pack seed {seeds[2 * i + 1]} distributiontemplate pd{i} "
                         f"insert_every once overlapcheck no all_in no orientation constant 1.0 0.0 0.0 0.0 "
                         f"vel constant 0.0 0.0 {-float(v0) * u.velocity:.17g} region r{i} "
                         f"particles_in_region 1 ntry_mc 10000")
        lines.append(f"run 1  # inserts bodies {b0} to {batch[-1]}")
        lines += [f"unfix {kind}{i}" for kind in ("in", "pd", "tmpl") for i in batch]
    si_volume = float(bodies.volume.sum()) * unit**3
    mean_d = float(2 * bodies.equivalent_radius.mean()) * unit
    rb = float(bounding_radii(um).max())
    lo = np.minimum(wall_v.min(0), um.centers.min(0)) - 2 * rb
    hi = np.maximum(wall_v.max(0), um.centers.max(0)) + 2 * rb
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_liggghts_templates(tmp / "templates", um, density=rho, commands=False)
        write_text(tmp / "place.in", "\n".join(lines) + "\n")
        write_text(tmp / "units.json", json.dumps({"units": u.name, "length_per_m": u.length, "mass_per_kg": u.mass,
                                                    "time_per_s": u.time}) + "\n")
        write_stl(tmp / "container.stl", wall_v, wall_f, name="container", ascii=True)
        fill_template(
            "pack.in", tmp / "in.pack", n=n, young_pa=f"{material.young:.6g}", steps=int(steps), kinetic=float(kinetic),
            mgd=float(material.density * si_volume * GRAVITY * mean_d) * u.energy, units=u.name,
            conversions=u.describe(), region=f"{u.region:g}",
            gravity=float(gravity) * u.accel, every=int(every), xlo=lo[0], xhi=hi[0], ylo=lo[1], yhi=hi[1],
            zlo=lo[2], zhi=hi[2], skin=0.2 * float(um.radii.min()), young=young, poisson=material.poisson,
            restitution=material.restitution, friction=material.friction,
            dt=_timestep(bodies, material, unit, dt, dt_factor, unsafe_dt) * u.time,
            # LIGGGHTS checks E against 5e6 .. 1e9 in the deck's own units (its SI window)
            soft=("soft_particles yes" if young < 5e6 else "hard_particles yes" if young > 1e9
                  else f"# 5e6 <= E <= 1e9 ({u.name} units): LIGGGHTS' own stiffness check stays on"))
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


def export(bodies, container, folder, *, formats=FORMATS, material, liggghts_material=None, unit: float = 1.0,
           **study) -> dict:
    """Write the decks of ``formats`` into ``folder`` (``yade_deck/``, ``liggghts_deck/``, ``vtk/``).

    ``study`` keywords go to the YADE deck (``study``, ``steps``, ``strain``, ...) and, where they apply
    (``steps``, ``gravity``, ``dt``, ``dt_factor``), to the LIGGGHTS deck. ``liggghts_material`` (default
    ``material``) is the LIGGGHTS deck's: its Hertz contacts need a stiffer E for the same overlaps as YADE's
    linear ones (`grainforge.settle.contact_young` with ``law='hertz'``). Returns {format: folder}.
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
        out["liggghts"] = write_liggghts_deck(folder / "liggghts_deck", bodies, container,
                                              material=liggghts_material or material, unit=unit, **kw)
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


def run_liggghts_deck(deck, *, variables: dict | None = None, timeout: float | None = None, executable=None,
                      progress: tuple | None = None, stall: float | None = None):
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
                     timeout=timeout, progress=progress, stall=stall)
    if "grainforge-deck-done" not in run.log_text():
        raise EngineError(f"LIGGGHTS did not reach the end of {deck / 'in.pack'}; log: {run.log}")
    return run


def read_yade_result(deck) -> dict:
    """What a YADE deck run left: ``poses`` (n, 7; metres; the exported pack is the identity), ``mass``,
    ``inertia`` (n, 3, 3, world frame, kg m^2), ``steps``, ``settled``, ``history``."""
    from .settle import read_poses

    from .engines import read_engine_json

    deck = Path(deck)
    res = read_engine_json(deck / "result.json", deck / "yade_deck.log")
    poses = read_poses(deck / "poses.csv")
    mass = np.array([c["mass"] for c in res["clumps"]])
    inertia = np.array([np.array(c["R1"]) @ np.diag(c["inertia"]) @ np.array(c["R1"]).T for c in res["clumps"]])
    return {"poses": poses, "mass": mass, "inertia": inertia, "steps": res["steps"], "settled": res["settled"],
            "history": res["history"]}


def read_liggghts_result(deck, bodies, unit: float = 1.0) -> dict:
    """What a LIGGGHTS deck run left, for the exported ``bodies`` (pack units, ``unit`` metres each):
    ``poses`` (n, 7, metres: each body's centroid and turn, fitted to its member spheres; NaN for a body
    whose spheres LIGGGHTS lost), ``lost`` (their indices), ``mass`` (kg), ``inertia`` (n, 3, 3, kg m^2,
    world frame) matched to the bodies by their centres, ``steps`` and the ``history`` of the checks."""
    import re

    from scipy.spatial import cKDTree

    from .liggghts import _kabsch, _last_block
    from .settle import _scaled, matrix_to_quat

    deck = Path(deck)
    u = Units(json.loads((deck / "units.json").read_text())["units"])
    si = _scaled(bodies, unit)
    atoms = _last_block(deck / "atoms.txt", 5)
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
            raise EngineError(f"{deck / 'atoms.txt'}: atoms {first[i] + 1}-{first[i + 1]} do not have body {i}'s "
                              "radii (the insertion order is not the deck's)")
        rot, t = _kabsch(si.centers[s] - si.centroid[i], rows[:, 1:4] / u.length)
        poses[i, :3] = t
        poses[i, 3:] = matrix_to_quat(rot)
    ok = np.flatnonzero(np.all(np.isfinite(poses), axis=1))
    props = _last_block(deck / "bodies.txt", 16)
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
    hist = [(int(a), float(b)) for a, b in re.findall(r"grainforge-check step=(\d+) kinetic=(\S+)", text)]
    return {"poses": poses, "lost": lost, "mass": mass, "inertia": inertia, "body_centre": centre,
            "steps": hist[-1][0] if hist else 0,
            "history": {"step": [h[0] for h in hist], "kinetic": [h[1] for h in hist]}}
