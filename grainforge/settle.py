"""Settle: DEM bodies fall under gravity into a container, in a real engine; poses read back.

grainforge places the bodies in a loose cloud (`cloud`: the clumps deposited ballistically, random order
and orientation, no contact) inside the container and above it, writes the engine's inputs, runs YADE
(``yade -n -x yade_scripts/settle.py CONFIG``) or LIGGGHTS (the cloud exported as a deck by
`grainforge.export.write_liggghts_deck`, ``liggghts -in in.pack``) as a subprocess, and reads back every
body's final pose. Both engines start from the same cloud.

The timestep: the Rayleigh time of the smallest member sphere, t_R = pi r sqrt(rho / G) /
(0.1631 nu + 0.8766), G = E / (2 (1 + nu)), times ``dt_factor`` (0.2 by default; common practice is
0.1 to 0.2). A requested ``dt`` above ``MAX_DT_FACTOR`` t_R is capped, with a warning, unless
``unsafe_dt=True`` (kept for the test that shows what the cap prevents).

Poses: ``poses[i] = (x, y, z, qw, qx, qy, qz)`` maps body ``i`` from where `grainforge.bodies` built it
to where the engine left it: a point p of the grain goes to R(q) (p - centroid_i) + (x, y, z).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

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
    """Rayleigh time of a sphere of ``radius`` (metres) of ``material``."""
    g = material.young / (2.0 * (1.0 + material.poisson))
    return math.pi * radius * math.sqrt(material.density / g) / (0.1631 * material.poisson + 0.8766)


def safe_timestep(r_min: float, material: Material, *, dt_factor: float = 0.2, dt: float | None = None,
                  unsafe_dt: bool = False) -> tuple[float, str | None]:
    """The timestep to use and a message when a requested one was capped."""
    t_r = rayleigh_time(r_min, material)
    if dt is None:
        if not (0 < dt_factor <= MAX_DT_FACTOR) and not unsafe_dt:
            raise InputError(f"dt_factor {dt_factor!r} must be in (0, {MAX_DT_FACTOR}] of the Rayleigh time")
        return dt_factor * t_r, None
    if dt > MAX_DT_FACTOR * t_r and not unsafe_dt:
        msg = (f"requested dt {dt:.3g} s is {dt / t_r:.2f} of the Rayleigh time of the smallest member sphere "
               f"({t_r:.3g} s, r = {r_min:.3g} m); capped to {MAX_DT_FACTOR} t_R = {MAX_DT_FACTOR * t_r:.3g} s "
               "(a larger step lets spheres tunnel through walls and each other)")
        log.warning(msg)
        return MAX_DT_FACTOR * t_r, msg
    return float(dt), None


#: measured: the deepest body-pair overlap over d_eq at rest is about OVERLAP_COEFF * rho g H / E
#: (linear contacts of grainforge clumps; 0.0088 at E = 5 MPa, H = 0.14 m and 0.0224 at H = 0.24 m,
#: 700 and 3000 snow grains, density 2650)
OVERLAP_COEFF = 18.0


def contact_young(bodies, container, *, density: float, unit: float = 1.0, tolerance: float = 0.01,
                  safety: float = 2.0, floor: float = 1e6, law: str = "linear", poisson: float = 0.3) -> float:
    """The softest Young's modulus (Pa) that keeps the deepest overlap of the settled pack below
    ``tolerance / safety`` of d_eq: softer contacts allow a longer timestep (dt ~ 1 / sqrt(E)), but the
    weight of the pack above presses them in (overlap ~ rho g H / E). H is the expected height of the
    settled pack (the grains' volume at a solid fraction of 0.55 over the container's mean cross-section,
    at most the container's height).

    ``law`` is the engine's contact: ``"linear"`` (YADE's, k_n = E r) or ``"hertz"`` (LIGGGHTS'): the Hertz
    modulus `hertz_young` whose contacts carry the same force at that overlap (Hertz contacts are much
    softer at small overlaps: the same E in LIGGGHTS compacted the demo's YADE-settled pack by 17 % of d_eq)."""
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
    E_h = E (1 - nu^2) 3 / sqrt(2) sqrt(R / d). Scale-free: R and d in the same unit."""
    r = float(np.median(bodies.radii))
    d = float(overlap) * float(np.median(2 * bodies.equivalent_radius))
    if not (r > 0 and d > 0):
        raise ValueError(f"hertz_young needs positive sphere radii and overlap, got R={r}, d={d}")
    return float(young) * (1 - poisson**2) * 3 / np.sqrt(2) * np.sqrt(r / d)


# ----------------------------------------------------------------------------------------------
# rotations and moving bodies
# ----------------------------------------------------------------------------------------------
def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(r, float)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def random_rotations(n: int, rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng).as_matrix()


def moved(bodies, poses):
    """The bodies at ``poses`` (see the module): spheres, meshes, centroids and inertia tensors moved."""
    from dataclasses import replace

    poses = np.asarray(poses, float)
    if poses.shape != (len(bodies), 7):
        raise InputError(f"poses must be ({len(bodies)}, 7), got {poses.shape}")
    rots = np.array([quat_to_matrix(q) for q in poses[:, 3:]])
    c0 = bodies.centroid
    sb = bodies.sphere_body
    centers = np.einsum("nij,nj->ni", rots[sb], bodies.centers - c0[sb]) + poses[sb, :3]
    vb = np.repeat(np.arange(len(bodies)), np.diff(bodies.vert_start))
    verts = (np.einsum("nij,nj->ni", rots[vb], bodies.vertices - c0[vb]) + poses[vb, :3]
             if len(vb) else bodies.vertices)
    inertia = np.einsum("nij,njk,nlk->nil", rots, bodies.inertia, rots)
    return replace(bodies, centroid=poses[:, :3].copy(), centers=centers, vertices=verts, inertia=inertia)


def bounding_radii(bodies) -> np.ndarray:
    """Per body: the radius about its centroid that holds all its member spheres (and its mesh)."""
    sb = bodies.sphere_body
    reach = np.linalg.norm(bodies.centers - bodies.centroid[sb], axis=1) + bodies.radii
    out = np.zeros(len(bodies))
    np.maximum.at(out, sb, reach)
    if len(bodies.vertices):
        vb = np.repeat(np.arange(len(bodies)), np.diff(bodies.vert_start))
        np.maximum.at(out, vb, np.linalg.norm(bodies.vertices - bodies.centroid[vb], axis=1))
    return out


def cloud(bodies, container, *, gap: float = 0.05, tries: int = 24, rng=None) -> tuple[np.ndarray, float]:
    """A loose cloud: the bodies, in random order and orientation, each dropped straight down at the best
    of ``tries`` random spots of the container's footprint onto those placed before, and stopped where
    its first member sphere would touch one (a ballistic deposition of the clumps themselves, without
    rolling), ``gap`` times the smallest member radius apart. No two bodies touch; the cloud is a few
    times the settled pack's height, so the engine's pour is short. Returns (poses, top of the cloud)."""
    rng = np.random.default_rng(rng)
    n = len(bodies)
    rb = bounding_radii(bodies)
    container.check_fits(2 * rb.max(), "body (bounding sphere)", height=False)  # the cloud may rise above it
    clearance = gap * float(bodies.radii.min())
    rots = random_rotations(n, rng)
    lo, hi = container.bounds
    sb = bodies.sphere_body
    starts = np.concatenate([[0], np.cumsum(np.bincount(sb, minlength=n))])
    placed_c = np.zeros((bodies.radii.size, 3))
    placed_r = np.zeros(bodies.radii.size)
    m = 0
    poses = np.zeros((n, 7))
    top = lo[2]
    tree, tree_m = None, 0
    for i in rng.permutation(n):
        sl = slice(starts[i], starts[i + 1])
        local = (bodies.centers[sl] - bodies.centroid[i]) @ rots[i].T  # member offsets, turned
        rad = bodies.radii[sl] + clearance / 2
        xy = rng.uniform(lo[:2], hi[:2], size=(tries * 8, 2))
        z_probe = min(max(lo[2] + rb[i] * 1.002, hi[2] - rb[i] * 1.002), hi[2])
        ok = np.ones(len(xy), bool)
        for k in range(len(local)):  # every member sphere inside the footprint
            pts = np.column_stack([xy + local[k, :2], np.full(len(xy), z_probe)])
            ok &= container.contains(pts, margin=float(rad[k]) * 1.001, top=np.inf)
        xy = xy[ok][:tries]
        if not len(xy):
            raise InputError(f"no room in {container!r} for body {i} (bounding diameter {2 * rb[i]:.4g})")
        # lowest centroid height: the floor, or resting on a placed sphere (a 2D tree of the placed
        # spheres, rebuilt every dozen bodies; the ones placed since are checked directly)
        z = np.full(len(xy), lo[2]) - (local[:, 2] - rad).min()
        if m:
            if tree is None or m - tree_m > 12 * len(local):
                from scipy.spatial import cKDTree

                tree, tree_m = cKDTree(placed_c[:m, :2]), m
            sx = (xy[:, None, :] + local[None, :, :2]).reshape(-1, 2)  # every member at every try
            reach = float(rad.max() + placed_r[:m].max())
            lists = tree.query_ball_point(sx, reach)
            rows = np.repeat(np.arange(len(sx)), [len(l) for l in lists])
            cols = np.fromiter(itertools.chain.from_iterable(lists), np.intp, count=len(rows))
            recent = np.arange(tree_m, m)
            if len(recent):
                box = np.all(np.abs(placed_c[recent, None, :2] - xy[None]) <= rb[i] + reach, axis=2).any(axis=1)
                recent = recent[box]
            if len(recent):
                rows = np.concatenate([rows, np.repeat(np.arange(len(sx)), len(recent))])
                cols = np.concatenate([cols, np.tile(recent, len(sx))])
            if len(rows):
                member = rows % len(local)
                dh2 = ((sx[rows] - placed_c[cols, :2]) ** 2).sum(1)
                reach2 = (rad[member] + placed_r[cols]) ** 2
                hit = dh2 < reach2
                lift = placed_c[cols[hit], 2] + np.sqrt(reach2[hit] - dh2[hit]) - local[member[hit], 2]
                best = np.full(len(sx), -np.inf)
                np.maximum.at(best, rows[hit], lift)
                z = np.maximum(z, best.reshape(len(xy), len(local)).max(axis=1))
        k = int(np.argmin(z))
        centre = np.array([xy[k, 0], xy[k, 1], z[k]])
        placed_c[m:m + len(local)] = centre + local
        placed_r[m:m + len(local)] = rad
        m += len(local)
        poses[i, :3] = centre
        poses[i, 3:] = matrix_to_quat(rots[i])
        top = max(top, float((centre[2] + local[:, 2] + rad).max()))
    return poses, top


# ----------------------------------------------------------------------------------------------
# the engines
# ----------------------------------------------------------------------------------------------
@dataclass
class SettleResult:
    engine: str
    poses: np.ndarray
    settled: bool
    steps: int
    seconds: float
    dt: float
    escaped: np.ndarray  # indices of bodies the engine lost or that left the container
    history: dict = field(default_factory=dict)
    messages: list = field(default_factory=list)
    log: str = ""
    unit: float = 1.0
    lost: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # bodies the engine lost (non-finite)

    def summary(self) -> dict:
        return {"engine": self.engine, "settled": bool(self.settled), "steps": int(self.steps),
                "dt": self.dt, "escaped": int(len(self.escaped)), "lost": int(len(self.lost)),
                "engine_seconds": self.seconds, "messages": self.messages}


def _write_poses(path, poses):
    from .io.atomic import write_text

    lines = ["id,x,y,z,qw,qx,qy,qz"] + [f"{i}," + ",".join(f"{v:.17g}" for v in p) for i, p in enumerate(poses)]
    return write_text(path, "\n".join(lines) + "\n")


def read_poses(path) -> np.ndarray:
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return a[np.argsort(a[:, 0]), 1:]


def settle(bodies, container, *, workdir, engine: str = "yade", unit: float = 1.0, material: Material = Material(),
           damping: float = 0.4, dt_factor: float = 0.2, dt: float | None = None, unsafe_dt: bool = False,
           max_steps: int = 200000, check_every: int = 1000, unbalanced: float = 0.01, kinetic: float = 1e-5,
           threads: int = 1, v0: float = 0.0, rng=None, timeout: float | None = None,
           stall: float | None = None, executable=None, progress: bool = False) -> SettleResult:
    """Settle ``bodies`` into ``container`` with a real DEM engine.

    Parameters
    ----------
    bodies : BodySet
        In the pack's length unit; ``unit`` metres per length unit (the engine runs in SI).
    container : Container
        In the same unit.
    engine : 'yade' or 'liggghts'
    damping : float
        YADE's numerical (non-viscous) damping; LIGGGHTS uses the restitution coefficient instead.
    unbalanced, kinetic : float
        Settled when YADE's unbalanced force ratio is below ``unbalanced`` and the kinetic energy over
        (total mass x g x mean equivalent diameter) below ``kinetic``, at two checks in a row.
    max_steps : int
        A run that reaches it is reported as not settled (``settled = False``), never an error.
    v0 : float
        Initial downward speed of the cloud, m/s (a shorter pour; 0 drops it from rest).
    timeout : float, optional
        Seconds before the engine is stopped (an `EngineError`).
    stall : float, optional
        Seconds without output from the engine before it is stopped as hung (default
        `grainforge.engines.STALL`).

    Bodies the engine loses (non-finite state) get NaN poses and are listed in ``escaped`` with those
    that left the container; `SettleResult.lost` names the first kind.
    """
    from .io.dem import write_body_table, write_yade_clumps
    from .io.stl import write_stl

    if engine not in ("yade", "liggghts"):
        raise InputError(f"engine must be 'yade' or 'liggghts', got {engine!r}")
    if not (isinstance(unit, (int, float)) and math.isfinite(unit) and unit > 0):
        raise InputError(f"unit (metres per length unit) must be a positive number, got {unit!r}")
    for name, v in (("timeout", timeout), ("stall", stall)):
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"{name} must be a positive number of seconds, got {v!r}")
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    poses0, top = cloud(bodies, container, rng=rng)
    r_min = float(bodies.radii.min()) * unit
    step, msg = safe_timestep(r_min, material, dt_factor=dt_factor, dt=dt, unsafe_dt=unsafe_dt)
    messages = [msg] if msg else []
    t0 = time.perf_counter()
    if engine == "yade":
        from .engines import resource, run_yade

        # everything in metres from here
        si = _scaled(bodies, unit)
        wall_v, wall_f = container.walls(top=top + 0.5 * float(bounding_radii(bodies).max()))
        write_stl(workdir / "walls.stl", wall_v * unit, wall_f)
        poses_si = poses0.copy()
        poses_si[:, :3] *= unit
        _write_poses(workdir / "poses_init.csv", poses_si)
        config = {"material": material.__dict__, "gravity": GRAVITY, "dt": step, "damping": damping,
                  "max_steps": int(max_steps), "check_every": int(check_every), "unbalanced": unbalanced,
                  "kinetic": kinetic, "mean_diameter": float(2 * si.equivalent_radius.mean()),
                  "floor": float(container.bounds[0, 2] * unit), "poses_init": "poses_init.csv", "walls": "walls.stl",
                  "out": "result.json", "v0": float(v0)}
        write_yade_clumps(workdir / "clumps.txt", si)
        write_body_table(workdir / "bodies.csv", si)
        (workdir / "config.json").write_text(json.dumps(config, indent=1))
        bar = (r"grainforge: step (\d+)", int(max_steps), "settle (yade)") if progress else None
        run = run_yade(resource("yade_scripts", "settle.py"), "config.json", workdir=workdir, threads=threads,
                       expect=["result.json"], timeout=timeout, executable=executable, progress=bar,
                       stall=stall)
        from .engines import read_engine_json

        res = read_engine_json(workdir / "result.json", run.log)
        try:
            poses = _compose_yade(res, poses_si)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            from .errors import EngineError

            raise EngineError(f"{workdir / 'result.json'} lacks what YADE's settle script writes ({type(exc).__name__}: "
                              f"{exc}); log: {run.log}") from exc
    else:  # the cloud as a LIGGGHTS deck (grainforge.export), in the deck's own units
        from .liggghts import run_settle

        res, run = run_settle(bodies, container, poses0, unit, workdir, material=material, dt=step,
                              max_steps=max_steps, check_every=check_every, kinetic=kinetic, v0=v0,
                              unsafe_dt=unsafe_dt, timeout=timeout, executable=executable, progress=progress,
                              stall=stall)
        poses = res["poses"]
    seconds = time.perf_counter() - t0
    lost = set(res.get("lost", [])) | set(np.flatnonzero(~np.all(np.isfinite(poses), axis=1)).tolist())
    poses[sorted(lost)] = np.nan
    poses[:, :3] /= unit
    with np.errstate(invalid="ignore"):
        outside = ~container.contains(np.nan_to_num(poses[:, :3], nan=np.inf), top=np.inf)
    escaped = np.array(sorted(lost | set(np.flatnonzero(outside).tolist())), int)
    _write_poses(workdir / "poses.csv", poses)
    return SettleResult(engine=engine, poses=poses, settled=bool(res["settled"]) and not lost,
                        steps=int(res["steps"]), seconds=seconds, dt=step, escaped=escaped,
                        history=res.get("history", {}), messages=messages, log=str(run.log), unit=unit,
                        lost=np.array(sorted(lost), int))


def _scaled(bodies, unit):
    from dataclasses import replace

    return replace(bodies, centroid=bodies.centroid * unit, centers=bodies.centers * unit, radii=bodies.radii * unit,
                   vertices=bodies.vertices * unit, volume=bodies.volume * unit**3, inertia=bodies.inertia * unit**5)


def _compose_yade(res, poses_init) -> np.ndarray:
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


# ----------------------------------------------------------------------------------------------
# the settled pack as voxels, and its porosity
# ----------------------------------------------------------------------------------------------
def voxelize(labels, spacing, bodies, poses, container, *, top: float | None = None) -> np.ndarray:
    """The settled pack as a label image (z, y, x) on the container's box, voxel i centred at
    ``lower corner + (i + 0.5) * spacing``: each grain's own voxels (from ``labels``, the image its bodies
    were built from) moved to its pose by nearest-neighbour sampling. Label k + 1 is body k.
    ``top`` (default: the highest grain's top) bounds the grid from above."""
    from scipy import ndimage as ndi

    lab = np.asarray(labels)
    sp = np.broadcast_to(np.asarray(spacing, float), (3,))  # (z, y, x)
    sp_xyz = sp[::-1]
    rb = bounding_radii(bodies)
    lo = container.bounds[0].copy()
    hi = container.bounds[1].copy()
    hi[2] = float(top) if top is not None else max(hi[2], float((poses[:, 2] + rb).max()))
    n = np.maximum(np.ceil((hi - lo) / sp_xyz).astype(int), 1)  # (x, y, z) counts
    out = np.zeros(tuple(n[::-1]), np.int32)
    objects = ndi.find_objects(lab)
    for i in range(len(bodies)):
        sl = objects[int(bodies.labels[i]) - 1]
        if sl is None:
            continue
        crop = lab[sl] == bodies.labels[i]
        start = np.array([s.start for s in sl]) * sp  # physical (z, y, x) of crop[0, 0, 0]
        rot = quat_to_matrix(poses[i, 3:])
        t = poses[i, :3]
        pts = (np.argwhere(crop) * sp + start)[:, ::-1]  # the grain's voxel centres, (x, y, z)
        reach = float(np.linalg.norm(pts - bodies.centroid[i], axis=1).max() + np.linalg.norm(sp) / 2)
        a = np.maximum(np.floor((t - reach - lo) / sp_xyz).astype(int), 0)
        b = np.minimum(np.ceil((t + reach - lo) / sp_xyz).astype(int) + 1, n)
        if np.any(b <= a):
            continue
        gx, gy, gz = (lo[k] + (np.arange(a[k], b[k]) + 0.5) * sp_xyz[k] for k in range(3))
        X, Y, Z = np.meshgrid(gx, gy, gz, indexing="ij")
        p = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
        orig = (p - t) @ rot + bodies.centroid[i]  # R^T (p - t) + c, written row-wise
        idx = (orig[:, ::-1] - start) / sp
        hit = ndi.map_coordinates(crop, idx.T, order=0, mode="constant", cval=0).astype(bool)
        if not hit.any():
            continue
        hx, hy, hz = (np.arange(a[k], b[k]) for k in range(3))
        px, py, pz = np.meshgrid(hx, hy, hz, indexing="ij")  # the points' own indices, same order
        zi, yi, xi = pz.ravel()[hit], py.ravel()[hit], px.ravel()[hit]
        free = out[zi, yi, xi] == 0
        out[zi[free], yi[free], xi[free]] = i + 1
    return out


def settled_porosity(voxels, container, spacing, *, below: float) -> float:
    """1 - solid / container volume, counted in the container's voxels below height ``below``
    (measured from the floor): a cell's porosity, wall effects included."""
    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    mask = container.voxel_mask(sp)
    nz = min(mask.shape[0], voxels.shape[0], max(1, int(below / sp[0])))
    m = mask[:nz]
    v = voxels[:nz, :m.shape[1], :m.shape[2]] > 0
    return float(1.0 - np.count_nonzero(v & m) / max(1, np.count_nonzero(m)))
