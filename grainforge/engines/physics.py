"""What every engine shares: gravity, the contact material, the timestep rule, contact stiffness for a
pack's weight, LAMMPS-style unit systems, pose files, and the checks a pack must pass before a deck.

The timestep: the Rayleigh time of the smallest member sphere, t_R = pi r sqrt(rho / G) /
(0.1631 nu + 0.8766), G = E / (2 (1 + nu)), times ``dt_factor`` (0.2 by default; common practice is
0.1 to 0.2). A requested ``dt`` above ``MAX_DT_FACTOR`` t_R is capped, with a warning, unless
``unsafe_dt=True`` (kept for the test that shows what the cap prevents).

Poses: ``poses[i] = (x, y, z, qw, qx, qy, qz)`` maps body ``i`` from where `grainforge.bodies` built it
to where the engine left it: a point p of the grain goes to R(q) (p - centroid_i) + (x, y, z).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import EngineError, InputError

__all__ = [
    "GRAVITY",
    "MAX_DT_FACTOR",
    "Material",
    "rayleigh_time",
    "safe_timestep",
    "level_set_stiffness",
    "body_timestep",
    "check_level_set_engine",
    "OVERLAP_COEFF",
    "contact_young",
    "hertz_young",
    "MAX_COORDINATE",
    "UNIT_SYSTEMS",
    "Units",
    "write_poses",
    "read_poses",
    "check_pack",
    "open_walls",
    "deck_timestep",
    "freefall_result",
    "tensor_error",
    "check_history",
    "settled_from_start",
    "settle_by_deck",
    "freefall_from_log",
    "deck_folder",
    "finished_deck",
]

log = logging.getLogger(__name__)

GRAVITY = 9.81
MAX_DT_FACTOR = 0.3


@dataclass(frozen=True)
class Material:
    """Contact material. ``young`` in Pa, ``density`` in kg/m^3, ``friction`` the coefficient (tan of the angle)."""

    young: float = 1e7
    poisson: float = 0.3
    density: float = 2650.0
    friction: float = 0.5
    restitution: float = 0.5

    def __post_init__(self):
        for k in ("young", "density"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"material {k} must be a positive number, got {v!r}")
        if not (0 <= self.poisson < 0.5):
            raise InputError(f"material poisson must be in [0, 0.5), got {self.poisson!r}")
        if not (0 <= self.friction and math.isfinite(self.friction)):
            raise InputError(f"material friction must be >= 0, got {self.friction!r}")
        if not (0 < self.restitution <= 1):
            raise InputError(f"material restitution must be in (0, 1], got {self.restitution!r}")


def rayleigh_time(radius: float, material: Material) -> float:
    """Rayleigh time of a sphere of ``radius`` (metres) of ``material``.

    Parameters
    ----------
    radius : float
        Metres.
    material : Material
        The contact material.

    Returns
    -------
    float
        Seconds.
    """
    g = material.young / (2.0 * (1.0 + material.poisson))
    return math.pi * radius * math.sqrt(material.density / g) / (0.1631 * material.poisson + 0.8766)


def safe_timestep(
    r_min: float, material: Material, *, dt_factor: float = 0.2, dt: float | None = None, unsafe_dt: bool = False
) -> tuple[float, str | None]:
    """The timestep to use and a message when a requested one was capped.

    Parameters
    ----------
    r_min : float
        The smallest member radius, metres.
    material : Material
        The contact material.
    dt_factor : float
        Timestep over the Rayleigh time.
    dt : float, optional
        A requested timestep, s (capped).
    unsafe_dt : bool
        Take ``dt`` uncapped.

    Returns
    -------
    dt : float
    message : str or None
    """
    t_r = rayleigh_time(r_min, material)
    return _capped_timestep(
        t_r,
        dt,
        dt_factor,
        unsafe_dt,
        "the Rayleigh time",
        lambda: (
            f"requested dt {dt:.3g} s is {dt / t_r:.2f} of the Rayleigh time of the smallest member sphere "
            f"({t_r:.3g} s, r = {r_min:.3g} m); capped to {MAX_DT_FACTOR} t_R = {MAX_DT_FACTOR * t_r:.3g} s "
            "(a larger step lets spheres tunnel through walls and each other)"
        ),
    )


def _capped_timestep(t_ref: float, dt, dt_factor: float, unsafe_dt: bool, of: str, message):
    """``dt_factor * t_ref`` when no ``dt`` is asked for, else ``dt`` capped at `MAX_DT_FACTOR` ``t_ref`` (with
    ``message()`` logged) unless ``unsafe_dt``: the rule `safe_timestep` and `body_timestep` share."""
    if dt is None:
        if not (0 < dt_factor <= MAX_DT_FACTOR) and not unsafe_dt:
            raise InputError(f"dt_factor {dt_factor!r} must be in (0, {MAX_DT_FACTOR}] of {of}")
        return dt_factor * t_ref, None
    if dt > MAX_DT_FACTOR * t_ref and not unsafe_dt:
        msg = message()
        log.warning(msg)
        return MAX_DT_FACTOR * t_ref, msg
    return float(dt), None


#: the deepest body-pair overlap over d_eq at rest is about OVERLAP_COEFF * rho g H / E for linear contacts of
#: grainforge clumps (docs/benchmarks.md, "The measurements behind the constants")
OVERLAP_COEFF = 18.0


def contact_young(
    bodies,
    container,
    *,
    density: float,
    unit: float = 1.0,
    tolerance: float = 0.01,
    safety: float = 2.0,
    floor: float = 1e6,
    law: str = "linear",
    poisson: float = 0.3,
) -> float:
    """The softest Young's modulus (Pa) that keeps the deepest overlap of the settled pack below
    ``tolerance / safety`` of d_eq: softer contacts allow a longer timestep (dt ~ 1 / sqrt(E)), but the
    weight of the pack above presses them in (overlap ~ rho g H / E). H is the expected height of the
    settled pack (the grains' volume at a solid fraction of 0.55 over the container's mean cross-section,
    at most the container's height).

    ``law`` is the engine's contact (its module's ``CONTACT_LAW``): ``"linear"`` (YADE's, k_n = E r) or
    ``"hertz"`` (LIGGGHTS' and LAMMPS'): the Hertz
    modulus `hertz_young` whose contacts carry the same force at that overlap (Hertz contacts are much
    softer at small overlaps than linear ones of the same E).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    container : Container
        The container.
    density : float
        kg/m^3.
    unit : float
        Metres per length unit.
    tolerance : float
        The check's tolerance, over d_eq.
    safety : float
        The deepest overlap is kept below ``tolerance / safety`` of d_eq.
    floor : float
        The smallest modulus returned, Pa.
    law : {"linear", "hertz"}
        The engine's contact law (its module's ``CONTACT_LAW``).
    poisson : float
        Poisson's ratio.

    Returns
    -------
    float
        Pa.
    """
    if law not in ("linear", "hertz"):
        raise ValueError(f"law must be 'linear' or 'hertz', got {law!r}")
    v_grains = float(bodies.volume.sum()) * unit**3
    h_box = float(container.height) * unit
    area = float(container.volume) * unit**3 / h_box
    h = min(h_box, v_grains / (0.55 * area))
    young = max(floor, safety * OVERLAP_COEFF * density * GRAVITY * h / tolerance)
    if law == "hertz":
        young = hertz_young(young, bodies, overlap=tolerance / safety, poisson=poisson)
    return young


def hertz_young(young: float, bodies, *, overlap: float = 0.005, poisson: float = 0.3) -> float:
    """The Hertz Young's modulus whose contact of two median member spheres (radius R) carries the same
    normal force as YADE's linear contact of modulus ``young`` (k_n = E R) at an overlap of ``overlap``
    times the median d_eq: E R d = 4/3 E_h / (2 (1 - nu^2)) sqrt(R/2) d^(3/2), so
    E_h = E (1 - nu^2) 3 / sqrt(2) sqrt(R / d). Scale-free: R and d in the same unit.

    Parameters
    ----------
    young : float
        The linear contact's modulus, Pa.
    bodies : BodySet
        The DEM bodies.
    overlap : float
        The overlap, over the sphere radius, at which the two laws' forces match.
    poisson : float
        Poisson's ratio.

    Returns
    -------
    float
        Pa.
    """
    r = float(np.median(bodies.radii))
    d = float(overlap) * float(np.median(2 * bodies.equivalent_radius))
    if not (r > 0 and d > 0):
        raise ValueError(f"hertz_young needs positive sphere radii and overlap, got R={r}, d={d}")
    return float(young) * (1 - poisson**2) * 3 / np.sqrt(2) * np.sqrt(r / d)


#: the largest coordinate (in the deck's units) a LIGGGHTS deck is given: LIGGGHTS' mesh-wall contact
#: test misfires beyond (docs/benchmarks.md, "The measurements behind the constants")
MAX_COORDINATE = 1e6
#: LAMMPS unit systems a deck may use: units per metre, per kilogram, per second
UNIT_SYSTEMS = {"micro": (1e6, 1e15, 1e6), "cgs": (1e2, 1e3, 1.0), "si": (1.0, 1.0, 1.0)}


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
        """The system's units in words, for a deck's header."""
        return {
            "micro": "length um (1e-6 m), mass pg (1e-15 kg), time us (1e-6 s), pressure 1e3 Pa, density "
            "1e3 kg/m^3, acceleration 1e6 m/s^2 (g = 9.81e-6), force 1e-9 N, energy 1e-15 J",
            "cgs": "length cm, mass g, time s, pressure 0.1 Pa (dyn/cm^2), density 1e3 kg/m^3 (g/cm^3), "
            "acceleration 0.01 m/s^2 (g = 981), force 1e-5 N (dyn), energy 1e-7 J (erg)",
            "si": "SI: m, kg, s",
        }[self.name]


def write_poses(path, poses):
    """``poses.csv``: ``id,x,y,z,qw,qx,qy,qz``, one row per body, floats that round-trip.

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    poses : ndarray, (n, 7)
        Poses (x, y, z, qw, qx, qy, qz) of the bodies, pack units.

    Returns
    -------
    Path
    """
    from ..io.atomic import write_text

    lines = ["id,x,y,z,qw,qx,qy,qz"] + [f"{i}," + ",".join(f"{v:.17g}" for v in p) for i, p in enumerate(poses)]
    return write_text(path, "\n".join(lines) + "\n")


def read_poses(path) -> np.ndarray:
    """The (n, 7) poses of a ``poses.csv`` (`write_poses`), in body order.

    Parameters
    ----------
    path : path-like
        The file read.

    Returns
    -------
    ndarray, (n, 7)
    """
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return a[np.argsort(a[:, 0]), 1:]


def check_pack(bodies, container, unit):
    """An `InputError` when a deck cannot be written for these bodies: none, a non-positive unit, non-finite
    positions, member spheres centred on or outside the walls, a body of fewer than two spheres.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    container : Container
        The container.
    unit : float
        Metres per length unit of the pack.
    """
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
        raise InputError(
            f"{int(on_wall.sum())} member spheres of {nb} bodies have their centre on or outside the "
            f"container's walls ({container!r}); the engines cannot resolve such a contact (the first "
            "step gives NaN): export the settled pack ([export] source = 'settled') or a container "
            "that holds the bodies"
        )
    counts = np.bincount(bodies.sphere_body, minlength=len(bodies))
    if counts.min() < 2:
        raise InputError(
            f"body {int(np.argmin(counts))} has {int(counts.min())} member sphere(s): the decks need "
            "at least 2 per body (LIGGGHTS templates)"
        )


def open_walls(bodies, container):
    """The container's walls, its top opened, the rim at least half a grain above the pack's top.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    container : Container
        The container.

    Returns
    -------
    vertices, faces : ndarray
    """
    top = max(
        float(container.bounds[1, 2]),
        float((bodies.centers[:, 2] + bodies.radii).max()) + float(bodies.equivalent_radius.max()),
    )
    return container.walls(top=top)


def level_set_stiffness(bodies_si, material) -> float:
    """The normal stiffness (N/m) of level-set contacts: the linear law's k_n = E r for two equal spheres of the
    bodies' mean equivalent radius (a level set carries no radius for YADE to take one from).

    Parameters
    ----------
    bodies_si : BodySet
        In metres.
    material : Material
        The contact material (``young``, Pa).

    Returns
    -------
    float
    """
    return float(material.young * bodies_si.equivalent_radius.mean())


def body_timestep(bodies, material, unit: float, *, dt=None, dt_factor: float = 0.2, unsafe_dt: bool = False):
    """The timestep of a settle or a deck and a message when a requested one was capped.

    Clumps: `safe_timestep` of the smallest member sphere. Level sets: ``dt_factor`` times sqrt(m / k_n) of the
    lightest body against `level_set_stiffness` (one linear contact is stable below 2 sqrt(m / k_n); a body
    held by several contacts, turned about its centroid by a contact far from it, needs a tenth of that: 0.6
    sqrt(m / k_n) let the demo's grains gain energy at rest), capped at `MAX_DT_FACTOR` times it.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies, pack units.
    material : Material
        The contact material.
    unit : float
        Metres per pack length unit.
    dt : float, optional
        A requested timestep, s.
    dt_factor : float
        The timestep over the Rayleigh time (clumps) or over sqrt(m / k_n) (level sets).
    unsafe_dt : bool
        Keep a timestep above the stable cap.

    Returns
    -------
    dt : float
    message : str or None
    """
    if not bodies.has_level_sets:
        return safe_timestep(
            float(bodies.radii.min()) * unit, material, dt_factor=dt_factor, dt=dt, unsafe_dt=unsafe_dt
        )
    kn = level_set_stiffness(bodies, material) * unit  # the bodies in pack units: E r_eq in metres
    t_c = float(np.sqrt(material.density * float(bodies.volume.min()) * unit**3 / kn))
    return _capped_timestep(
        t_c,
        dt,
        dt_factor,
        unsafe_dt,
        "sqrt(m / k_n)",
        lambda: (
            f"requested dt {dt:.3g} s is {dt / t_c:.2f} of sqrt(m / k_n) of the lightest level-set body "
            f"({t_c:.3g} s); capped to {MAX_DT_FACTOR} of it, {MAX_DT_FACTOR * t_c:.3g} s"
        ),
    )


def check_level_set_engine(bodies, engine: str) -> None:
    """An `EngineError` when level-set bodies go to an engine that cannot take them (YADE alone can).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    engine : str
        The engine asked for.
    """
    if bodies.has_level_sets and engine != "yade":
        raise EngineError(
            f"{engine} cannot take level-set bodies: only YADE has level sets (LS-DEM); settle with "
            f"[settle] engine = 'yade', or build clumps ([bodies] kind = 'clump') for {engine}"
        )


def deck_timestep(bodies, material, unit, dt, dt_factor, unsafe_dt=False) -> float:
    """`body_timestep` of ``bodies`` (pack units, ``unit`` metres each), without its message.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    material : Material
        The contact material.
    unit : float
        Metres per length unit of the pack.
    dt : float or None
        The timestep, s.
    dt_factor : float
        The timestep over the Rayleigh time when ``dt`` is not given.
    unsafe_dt : bool
        Keep a timestep above the stable cap.

    Returns
    -------
    float
    """
    return body_timestep(bodies, material, unit, dt=dt, dt_factor=dt_factor, unsafe_dt=unsafe_dt)[0]


def freefall_result(engine, z0, z, t, run, *, version, steps) -> dict:
    """Compare with z0 - g t^2 / 2. A leapfrog started from rest at t = -dt/2 (YADE) drops
    g dt^2 n (n + 1) / 2 in n steps, a relative offset of 1/n; velocity Verlet (LIGGGHTS) is exact.
    The tolerance allows twice that offset.

    Parameters
    ----------
    engine : str
        The engine's name: 'yade', 'liggghts' or 'lammps'.
    z0, z, t : float
        Start and end height (m) and the time fallen (s).
    run : EngineRun
        The engine's finished run.
    version : str
        The engine's version as its log prints it.
    steps : int
        The steps run.

    Returns
    -------
    dict
        ``drop_rel_error``, ``tolerance``, ``ok`` and what was given.
    """
    expected = z0 - 0.5 * GRAVITY * t * t
    drop = z0 - expected
    err = abs((z0 - z) - drop) / drop
    tol = 2.0 / steps
    return {
        "engine": engine,
        "version": version,
        "z": z,
        "z_expected": expected,
        "t": t,
        "steps": steps,
        "drop_rel_error": err,
        "tolerance": tol,
        "ok": bool(err < tol),
        "seconds": run.seconds,
        "log": str(run.log),
    }


def freefall_from_log(engine: str, z0: float, run, version_pattern: str, steps: int) -> dict:
    """`freefall_result` of a free-fall deck whose log prints ``grainforge-result z=... t=...``.

    Parameters
    ----------
    engine : str
        The engine's name (for the message and the result).
    z0 : float
        The start height, m.
    run : EngineRun
        The finished run (its log is read).
    version_pattern : str
        A regular expression whose first group is the engine's version in its log.
    steps : int
        The steps run.

    Returns
    -------
    dict
        As `freefall_result`; an `EngineError` naming the log when it printed no result.
    """
    import re

    text = run.log_text()
    m = re.search(r"grainforge-result z=(\S+) t=(\S+)", text)
    if m is None:
        raise EngineError(f"{engine.upper()} printed no result line; log: {run.log}")
    version = re.search(version_pattern, text)
    z, t = float(m.group(1)), float(m.group(2))
    return freefall_result(engine, z0, z, t, run, version=version.group(1) if version else "unknown", steps=steps)


def finished_deck(run, engine: str, deck):
    """A deck run that printed its last line (``grainforge-deck-done``).

    Parameters
    ----------
    run : EngineRun
        The finished run.
    engine : str
        The engine's name as users write it, for the message.
    deck : path-like
        The deck folder (its ``in.pack`` named in the message).

    Returns
    -------
    EngineRun
        ``run``; an `EngineError` naming the log when the deck did not reach its end.
    """
    if "grainforge-deck-done" not in run.log_text():
        raise EngineError(f"{engine} did not reach the end of {Path(deck) / 'in.pack'}; log: {run.log}")
    return run


def deck_folder(deck, engine: str, entry: str) -> Path:
    """The folder of a grainforge deck, checked to hold its entry file.

    Parameters
    ----------
    deck : path-like
        The deck folder.
    engine : str
        The engine's name as users write it (YADE, LIGGGHTS, LAMMPS), for the message.
    entry : str
        The file the engine runs (``run.py``, ``in.pack``).

    Returns
    -------
    Path
        The folder; an `InputError` when the entry file is not there.
    """
    deck = Path(deck)
    if not (deck / entry).is_file():
        raise InputError(f"{deck}: not a grainforge {engine} deck (no {entry})")
    return deck


def tensor_error(a, b) -> float:
    """``|a - b| / |b|`` in the Frobenius norm.

    Parameters
    ----------
    a, b : array-like, shape (3, 3)
        The tensor and the reference it is compared with.

    Returns
    -------
    float
    """
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def check_history(text: str) -> dict:
    """The settled checks a deck printed (``grainforge-check step=N kinetic=K`` lines of its log).

    Parameters
    ----------
    text : str
        The engine's log.

    Returns
    -------
    dict
        ``steps`` (the last check's step, 0 for none) and ``history`` (``step``, ``kinetic`` lists).
    """
    import re

    hist = [(int(a), float(b)) for a, b in re.findall(r"grainforge-check step=(\d+) kinetic=(\S+)", text)]
    return {
        "steps": hist[-1][0] if hist else 0,
        "history": {"step": [h[0] for h in hist], "kinetic": [h[1] for h in hist]},
    }


def first_calm_step(kinetic: float, mean_diameter: float, dt: float) -> int:
    """The first step at which a calm check may count toward settled: a body falling freely from rest has
    gained 100 times the ``kinetic`` threshold by then (its kinetic energy over m g d grows as g t^2 / 2d), so
    bodies that start at rest do not pass the test before they have had the time to move.

    Parameters
    ----------
    kinetic : float
        The settled test's kinetic energy over (mass x g x mean equivalent diameter).
    mean_diameter : float
        The bodies' mean equivalent diameter, m.
    dt : float
        The timestep, s.

    Returns
    -------
    int
    """
    return int(math.ceil(10.0 * math.sqrt(2.0 * kinetic * mean_diameter / GRAVITY) / dt))


def settled_from_start(result: dict, poses_init, kinetic: float, calm_after: int = 0) -> dict:
    """A deck run on the bodies placed at ``poses_init`` as the settle stage's result: each body's pose from
    where `grainforge.bodies` built it (the start turn, then the engine's), NaN for the lost; settled when the
    last two checks' kinetic ratios are below ``kinetic`` and the last is at step ``calm_after`` or later (as the
    decks stop: two calm checks in a row, from `first_calm_step`).

    Parameters
    ----------
    result : dict
        An engine's ``read_result`` for the bodies at their start poses: ``poses`` (metres), ``lost``,
        ``steps``, ``history``.
    poses_init : ndarray, shape (n, 7)
        The start poses the deck placed the bodies at, pack units.
    kinetic : float
        The settled test's kinetic energy over (mass x g x mean equivalent diameter).
    calm_after : int
        The first step whose check may count (`first_calm_step`).

    Returns
    -------
    dict
        ``steps``, ``settled``, ``lost``, ``history``, ``poses`` (n, 7, metres).
    """
    from ..geometry import matrix_to_quat, quat_to_matrix

    poses = np.full((len(poses_init), 7), np.nan)
    for i in range(len(poses_init)):
        if i in result["lost"]:
            continue
        poses[i, :3] = result["poses"][i, :3]
        poses[i, 3:] = matrix_to_quat(quat_to_matrix(result["poses"][i, 3:]) @ quat_to_matrix(poses_init[i, 3:]))
    ke = result["history"]["kinetic"]
    return {
        "steps": result["steps"],
        "settled": bool(
            len(ke) >= 2
            and result["history"]["step"][-1] >= calm_after
            and all(k is not None and k < kinetic for k in ke[-2:])
        ),
        "lost": result["lost"],
        "history": result["history"],
        "poses": poses,
    }


def settle_by_deck(module, bodies, container, poses_init, workdir, options, *, dt: float, **run) -> tuple:
    """Settle by a deck: what the LIGGGHTS and LAMMPS ``settle`` share.

    The bodies are placed at ``poses_init``, the engine's deck written in ``workdir/deck`` for a settle run
    (`SettleOptions.deck`), run with a progress bar read from its checks, and read back as poses from where
    `grainforge.bodies` built each body (`settled_from_start`), no calm check counting before
    `first_calm_step`.

    Parameters
    ----------
    module : module
        The engine's module: its ``write_deck``, ``run_deck`` and ``read_result``.
    bodies : BodySet
        As built, pack units.
    container : Container
        In pack units.
    poses_init : ndarray, shape (n, 7)
        Start poses, pack units.
    workdir : path-like
        The run's folder.
    options : SettleOptions
        The settle's options (material, unit, settled test, limits, progress, timeout, stall, executable).
    dt : float
        Timestep, s.
    **run
        The engine's own ``run_deck`` keywords (LAMMPS' ``ranks``, ``oversubscribe``).

    Returns
    -------
    result : dict
        ``steps``, ``settled``, ``lost``, ``history``, ``poses`` (n, 7, metres).
    run : EngineRun
        The finished process.
    """
    from ..bodies import moved

    name = module.__name__.rpartition(".")[2]
    posed = moved(bodies, poses_init)
    deck = module.write_deck(Path(workdir) / "deck", posed, container, options.deck(dt))
    bar = (r"grainforge-check step=(\d+)", int(options.max_steps), f"settle ({name})") if options.progress else None
    done = module.run_deck(
        deck, timeout=options.timeout, executable=options.executable, progress=bar, stall=options.stall, **run
    )
    calm_after = first_calm_step(options.kinetic, float(2 * posed.equivalent_radius.mean()) * options.unit, dt)
    result = module.read_result(deck, posed, unit=options.unit)
    return settled_from_start(result, poses_init, options.kinetic, calm_after), done
