"""Settle: DEM bodies fall under gravity into a container, in a real engine; poses read back.

grainforge places the bodies in a loose cloud (`cloud`: the clumps deposited ballistically, random order
and orientation, no contact) inside the container and above it, hands cloud and container to the chosen
engine's ``settle`` (`grainforge.engines.yade`, `grainforge.engines.liggghts`, `grainforge.engines.lammps`),
and reads back every body's final pose. Every engine starts from the same cloud; the timestep is
`grainforge.engines.physics.safe_timestep` of the smallest member sphere.

Poses: ``poses[i] = (x, y, z, qw, qx, qy, qz)`` maps body ``i`` from where `grainforge.bodies` built it
to where the engine left it: a point p of the grain goes to R(q) (p - centroid_i) + (x, y, z).
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bodies import bounding_radii, moved
from .engines import ENGINES, engine_module
from .engines.physics import GRAVITY, Material, safe_timestep, write_poses
from .errors import InputError
from .geometry import matrix_to_quat, quat_to_matrix, random_rotations

__all__ = ["SettleResult", "cloud", "settle", "voxelize", "settled_porosity", "moved", "Material", "GRAVITY"]

log = logging.getLogger(__name__)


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
        placed_c[m : m + len(local)] = centre + local
        placed_r[m : m + len(local)] = rad
        m += len(local)
        poses[i, :3] = centre
        poses[i, 3:] = matrix_to_quat(rots[i])
        top = max(top, float((centre[2] + local[:, 2] + rad).max()))
    return poses, top


# ----------------------------------------------------------------------------------------------
# the engine's run
# ----------------------------------------------------------------------------------------------
@dataclass
class SettleResult:
    """A settling run: the final ``poses`` (pack units; NaN for bodies the engine lost), whether it
    ``settled``, its ``steps``, engine ``seconds`` and timestep ``dt`` (s), the bodies ``escaped`` (lost or
    out of the container), the settled test's ``history``, warnings (``messages``) and the engine's ``log``."""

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
        return {
            "engine": self.engine,
            "settled": bool(self.settled),
            "steps": int(self.steps),
            "dt": self.dt,
            "escaped": int(len(self.escaped)),
            "lost": int(len(self.lost)),
            "engine_seconds": self.seconds,
            "messages": self.messages,
        }


def settle(
    bodies,
    container,
    *,
    workdir,
    engine: str = "yade",
    unit: float = 1.0,
    material: Material = Material(),
    damping: float = 0.4,
    dt_factor: float = 0.2,
    dt: float | None = None,
    unsafe_dt: bool = False,
    max_steps: int = 200000,
    check_every: int = 1000,
    unbalanced: float = 0.01,
    kinetic: float = 1e-5,
    threads: int = 1,
    ranks: int | None = None,
    v0: float = 0.0,
    rng=None,
    timeout: float | None = None,
    stall: float | None = None,
    executable=None,
    progress: bool = False,
) -> SettleResult:
    """Settle ``bodies`` into ``container`` with a real DEM engine.

    Parameters
    ----------
    bodies : BodySet
        In the pack's length unit; ``unit`` metres per length unit (the engine runs in SI).
    container : Container
        In the same unit.
    engine : 'yade', 'liggghts' or 'lammps'
    damping : float
        YADE's numerical (non-viscous) damping; LIGGGHTS and LAMMPS use the restitution coefficient instead.
    unbalanced, kinetic : float
        Settled when YADE's unbalanced force ratio is below ``unbalanced`` and the kinetic energy over
        (total mass x g x mean equivalent diameter) below ``kinetic``, at two checks in a row.
    max_steps : int
        A run that reaches it is reported as not settled (``settled = False``), never an error.
    threads : int or 'auto'
        YADE's OpenMP threads.
    ranks : int, optional
        LAMMPS' MPI ranks (default: the cores this process may use).
    v0 : float
        Initial downward speed of the cloud, m/s (a shorter pour; 0 drops it from rest; not LAMMPS).
    timeout : float, optional
        Seconds before the engine is stopped (an `EngineError`).
    stall : float, optional
        Seconds without output from the engine before it is stopped as hung (default
        `grainforge.engines.STALL`).

    Bodies the engine loses (non-finite state) get NaN poses and are listed in ``escaped`` with those
    that left the container; `SettleResult.lost` names the first kind.
    """
    if engine not in ENGINES:
        raise InputError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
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
    module = engine_module(engine)
    res, run = module.settle(
        bodies,
        container,
        poses0,
        unit,
        workdir,
        material=material,
        dt=step,
        max_steps=max_steps,
        check_every=check_every,
        kinetic=kinetic,
        unbalanced=unbalanced,
        damping=damping,
        threads=threads,
        ranks=ranks,
        v0=v0,
        top=top,
        unsafe_dt=unsafe_dt,
        timeout=timeout,
        executable=executable,
        progress=progress,
        stall=stall,
    )
    poses = np.asarray(res["poses"], float)
    seconds = time.perf_counter() - t0
    lost = set(res.get("lost", [])) | set(np.flatnonzero(~np.all(np.isfinite(poses), axis=1)).tolist())
    poses[sorted(lost)] = np.nan
    poses[:, :3] /= unit
    with np.errstate(invalid="ignore"):
        outside = ~container.contains(np.nan_to_num(poses[:, :3], nan=np.inf), top=np.inf)
    escaped = np.array(sorted(lost | set(np.flatnonzero(outside).tolist())), int)
    write_poses(workdir / "poses.csv", poses)
    return SettleResult(
        engine=engine,
        poses=poses,
        settled=bool(res["settled"]) and not lost,
        steps=int(res["steps"]),
        seconds=seconds,
        dt=step,
        escaped=escaped,
        history=res.get("history", {}),
        messages=messages,
        log=str(run.log),
        unit=unit,
        lost=np.array(sorted(lost), int),
    )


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
    v = voxels[:nz, : m.shape[1], : m.shape[2]] > 0
    return float(1.0 - np.count_nonzero(v & m) / max(1, np.count_nonzero(m)))
