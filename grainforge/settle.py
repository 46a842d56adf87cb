"""Settle: DEM bodies come to rest under gravity in a container, in a real engine; poses read back.

Two starts. ``"generated"``: every body where its grain is in the pack it was built from (`build_poses`),
the overlaps of neighbouring clumps (their spheres bulge past the voxels) removed by the smallest
translations (`relax`), then gravity to rest: the pack keeps the generated arrangement as far as the
clumps can hold it. ``"pour"``: the bodies in a loose cloud (`cloud`: deposited ballistically, random
order and orientation, no contact) inside the container and above it, poured in. Either start goes to
the chosen engine's ``settle`` (`grainforge.engines.yade`, `grainforge.engines.liggghts`,
`grainforge.engines.lammps`); the timestep is `grainforge.engines.physics.safe_timestep` of the smallest
member sphere. `settle_pack` measures the pack at rest as a DEM user would: the porosity of its interior
and of its wall zone (`zones`, `wall_profile`), its contacts and fabric (`contact_fabric`), beside the
same measures of the pack it was built from.

Poses: ``poses[i] = (x, y, z, qw, qx, qy, qz)`` maps body ``i`` from where `grainforge.bodies` built it
to where the engine left it: a point p of the grain goes to R(q) (p - centroid_i) + (x, y, z).
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import time
from dataclasses import dataclass, field, replace
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np

from .bodies import bounding_radii, moved
from .engines import engine_module
from .engines.options import START, SettleOptions, check_steps, with_fields
from .engines.physics import GRAVITY, Material, safe_timestep, write_poses
from .errors import InputError
from .geometry import matrix_to_quat, quat_to_matrix, random_rotations

__all__ = [
    "START",
    "SettleResult",
    "Relaxation",
    "SettledPack",
    "cloud",
    "build_poses",
    "relax",
    "check_steps",
    "settle",
    "settle_pack",
    "measure_settled",
    "settle_to_porosity",
    "reference_rate",
    "deposit",
    "PorosityTarget",
    "settle_options",
    "FRICTION_MAX",
    "voxelize",
    "settled_porosity",
    "zones",
    "zone_porosity",
    "interior_pores",
    "wall_profile",
    "contact_fabric",
    "touching_bodies",
    "grain_contacts",
    "moved",
    "Material",
    "GRAVITY",
]

log = logging.getLogger(__name__)


def cloud(bodies, container, *, gap: float = 0.05, tries: int = 24, rng=None) -> tuple[np.ndarray, float]:
    """A loose cloud: the bodies, in random order and orientation, each dropped straight down at the best
    of ``tries`` random spots of the container's footprint onto those placed before, and stopped where
    its first member sphere would touch one (a ballistic deposition of the clumps themselves, without
    rolling), ``gap`` times the smallest member radius apart. No two bodies touch; the cloud is a few
    times the settled pack's height, so the engine's pour is short. Returns (poses, top of the cloud).

    Parameters
    ----------
    bodies : BodySet
    container : Container
    gap : float
        Clearance between bodies, over the smallest member radius.
    tries : int
        Spots tried per body.
    rng : None, int or numpy.random.Generator

    Returns
    -------
    poses : ndarray, (n, 7)
        ``(x, y, z, qw, qx, qy, qz)`` per body.
    top : float
        The cloud's highest point.
    """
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
# the generated arrangement as the start
# ----------------------------------------------------------------------------------------------


def build_poses(bodies, spacing) -> np.ndarray:
    """Every body at the pose of its grain in the image it was built from, in the container's frame:
    no turn, the centroid moved by half a voxel (`grainforge.bodies` puts voxel i's centre at
    ``i * spacing``; the containers of a generation grid span ``[0, n * spacing]``).

    Parameters
    ----------
    bodies : BodySet
    spacing : float or sequence of 3 float
        The image's voxel size, (z, y, x).

    Returns
    -------
    ndarray, shape (n, 7)
        ``(x, y, z, qw, qx, qy, qz)`` per body.
    """
    sp = np.broadcast_to(np.asarray(spacing, float), (3,))[::-1]
    poses = np.zeros((len(bodies), 7))
    poses[:, :3] = bodies.centroid + 0.5 * sp
    poses[:, 3] = 1.0
    return poses


@dataclass
class Relaxation:
    """`relax`'s outcome: the ``poses``, the ``iterations`` taken, the largest body-pair penetration and wall
    reach over d_eq before and after, each body's ``displacement`` (length units) and ``turn`` (degrees), and
    how far the top of the pack rose (``rise``, length units: the highest body centroid after over before)."""

    poses: np.ndarray
    iterations: int
    initial_max_over_deq: float
    final_max_over_deq: float
    initial_wall_over_deq: float
    final_wall_over_deq: float
    displacement: np.ndarray
    seconds: float
    turn: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rise_over_deq: float = 0.0

    def summary(self) -> dict:
        """The relaxation's figures: rounds, penetration and wall reach before and after, seconds, bodies moved,
        the median turn (degrees) and the rise of the pack's top over the median d_eq."""
        return {
            "relax_rounds": self.iterations,
            "initial_penetration_over_deq": self.initial_max_over_deq,
            "relaxed_penetration_over_deq": self.final_max_over_deq,
            "initial_wall_over_deq": self.initial_wall_over_deq,
            "relaxed_wall_over_deq": self.final_wall_over_deq,
            "relax_seconds": self.seconds,
            "relax_moved_bodies": int(np.count_nonzero(self.displacement > 0)),
            "relax_turn_median_deg": float(np.median(self.turn)) if len(self.turn) else 0.0,
            "relax_rise_over_deq": self.rise_over_deq,
        }


def _candidates(pos, radii, sb, skin):
    """Sphere pairs of different bodies within ``skin`` of touching: the pair list of one minimisation."""
    from scipy.spatial import cKDTree

    ab = cKDTree(pos).query_pairs(2.0 * float(radii.max()) + skin, output_type="ndarray")
    if not len(ab):
        return np.zeros(0, int), np.zeros(0, int)
    a, b = ab[:, 0], ab[:, 1]
    keep = sb[a] != sb[b]
    a, b = a[keep], b[keep]
    gap = radii[a] + radii[b] + skin - np.linalg.norm(pos[a] - pos[b], axis=1)
    return a[gap > 0], b[gap > 0]


def _per_body(sb, values, n):
    """Sum rows of ``values`` (one per sphere, 3 columns) over each sphere's body: shape (n, 3)."""
    return np.stack([np.bincount(sb, values[:, k], minlength=n) for k in range(3)], axis=1)


def _overlap_energy(a, b, gap, walls, container, radii, h):
    """The sum of squared overlaps of sphere pairs ``a``-``b`` (past ``gap``) and of spheres ``walls`` through
    the container (past their own gap, ``walls = (indices, gaps)``), and its gradient per sphere, as a function
    of the sphere centres."""
    w, wall_gap = walls

    def energy(P):
        e = 0.0
        grad = np.zeros_like(P)
        if len(a):
            d = P[a] - P[b]
            dist = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
            over = np.maximum(radii[a] + radii[b] + gap - dist, 0.0)
            e += float(over @ over)
            g = (-2.0 * over / dist)[:, None] * d  # d energy / d P[a]
            grad += _per_body(a, g, len(P)) - _per_body(b, g, len(P))
        if len(w):
            pw, rw = P[w], radii[w] + wall_gap
            pen = container.penetration(pw, rw)
            e += float(pen @ pen)
            hit = pen > 0
            if hit.any():  # the container's penetration has no gradient of its own: central differences
                gw = np.zeros((int(hit.sum()), 3))
                for k in range(3):
                    step = np.zeros(3)
                    step[k] = h
                    gw[:, k] = (
                        container.penetration(pw[hit] + step, rw[hit]) - container.penetration(pw[hit] - step, rw[hit])
                    ) / (2 * h)
                grad[w[hit]] += 2.0 * pen[hit][:, None] * gw
        return e, grad

    return energy


def relax(bodies, container, poses, *, target: float = 0.004, max_rounds: int = 400, turns: bool = True) -> Relaxation:
    """Separate overlapping bodies by the smallest moves that do it, until no body pair penetrates more than
    ``target`` of the smaller equivalent diameter and no body reaches through the container's walls or floor
    more than ``target`` of its own.

    The moves (a translation and, with ``turns``, a small turn of each body) minimise the sum of squared
    overlaps of the member spheres of different bodies and of the spheres through the walls (each overlap
    measured past a gap of half the target), by L-BFGS (scipy) from the start poses: the minimiser walks
    downhill from the arrangement it is given, so bodies move only as far as their overlaps need and nothing is
    thrown apart (no dynamics, no velocities). The sphere pairs are listed within a skin of the smallest member
    radius; each minimisation (a round) keeps every member sphere within half the skin of where it began,
    so no pair off the list can meet, and the next round lists them again. A round turns a body by the rotation
    vector it finds (linear in the round, applied exactly after it). Turning lets neighbours slide past one
    another where translations alone push the whole column up: on the demo's bodies the pack's top rises by
    0.09 d_eq with turns and 0.86 without (docs/benchmarks.md). Written here because no packing library removes
    the overlaps of clumps of spheres inside a container.

    Parameters
    ----------
    bodies : BodySet
        As built; ``poses`` place them.
    container : Container
        The walls and floor the bodies must stay inside.
    poses : ndarray, shape (n, 7)
        Start poses (x, y, z, qw, qx, qy, qz), the pack's length unit.
    target : float
        Largest penetration left, over d_eq (the check's tolerance is 0.01).
    max_rounds : int
        Pair lists (minimisations); an `InputError` when the overlaps are not removed in this many.
    turns : bool
        Let the bodies turn as well as move (``False``: translations only, their orientations kept).

    Returns
    -------
    Relaxation
    """
    from scipy.optimize import minimize
    from scipy.spatial.transform import Rotation

    from .parallel import one_blas_thread

    t0 = time.perf_counter()
    n = len(bodies)
    sb = bodies.sphere_body
    radii = bodies.radii
    deq = 2.0 * bodies.equivalent_radius
    start_rots = np.stack([quat_to_matrix(q) for q in poses[:, 3:]])
    rots = start_rots
    local = bodies.centers - bodies.centroid[sb]
    start = np.array(poses[:, :3], float)
    skin = float(radii.min())
    h = 0.01 * float(radii.min())
    wall_gap = 0.5 * target * deq[sb]  # per sphere: the wall gap aimed at

    def worst(offsets, t):
        pos = offsets + t[sb]
        a, b = _candidates(pos, radii, sb, 0.0)
        rel = 0.0
        if len(a):
            depth = radii[a] + radii[b] - np.linalg.norm(pos[a] - pos[b], axis=1)
            rel = float(np.max(depth / np.minimum(deq[sb[a]], deq[sb[b]]), initial=0.0))
        wall = float(np.max(container.penetration(pos, radii) / deq[sb], initial=0.0))
        return rel, wall

    t = start.copy()
    offsets = np.einsum("kij,kj->ki", rots[sb], local)
    first = worst(offsets, t)
    rounds = 0
    while True:
        offsets = np.einsum("kij,kj->ki", rots[sb], local)
        now = worst(offsets, t)
        if now[0] <= target and now[1] <= target:
            break
        if rounds >= max_rounds:
            raise InputError(
                f"the bodies' overlaps at their start poses were not removed in {max_rounds} rounds (largest "
                f"penetration {now[0]:.3g} d_eq, wall {now[1]:.3g} d_eq): the start arrangement is too dense "
                "for these clumps; [settle] start = 'pour', or clumps closer to the grains (more spheres)"
            )
        rounds += 1
        pos = offsets + t[sb]
        a, b = _candidates(pos, radii, sb, skin)
        w = np.flatnonzero(container.penetration(pos, radii + skin) > 0)
        energy_of = _overlap_energy(
            a, b, 0.5 * target * np.minimum(deq[sb[a]], deq[sb[b]]), (w, wall_gap[w]), container, radii, h
        )

        def energy(x):
            move = x.reshape(n, 6)
            e, g = energy_of(offsets + np.cross(move[sb, 3:], offsets) + move[sb, :3])
            return e, np.concatenate([_per_body(sb, g, n), _per_body(sb, np.cross(offsets, g), n)], axis=1).ravel()

        # every member within half the skin of where the round began (a translation within skin / (4 sqrt 3)
        # per axis, a turn whose arc at the farthest member is as long), so no pair off the list can meet
        reach = np.zeros(n)
        np.maximum.at(reach, sb, np.linalg.norm(offsets, axis=1))
        box = skin / (4.0 * np.sqrt(3.0)) * (1.0 if turns else 2.0)
        spin = np.where(reach > 0, box / np.maximum(reach, 1e-300), 0.0) if turns else np.zeros(n)
        lo = np.concatenate([t - box, -np.repeat(spin[:, None], 3, 1)], axis=1).ravel()
        hi = np.concatenate([t + box, np.repeat(spin[:, None], 3, 1)], axis=1).ravel()
        x0 = np.concatenate([t, np.zeros((n, 3))], axis=1).ravel()
        with one_blas_thread():
            out = minimize(
                energy,
                x0,
                jac=True,
                method="L-BFGS-B",
                bounds=list(zip(lo, hi)),
                options={"maxiter": 500, "gtol": 1e-14},
            )
        move = out.x.reshape(n, 6)
        t_ref, t = t, move[:, :3].copy()
        if turns:
            rots = np.einsum("kij,kjl->kil", Rotation.from_rotvec(move[:, 3:]).as_matrix(), rots)
        log.debug(
            "relax round %d: energy %.3g, %d iterations, moved %.3g",
            rounds,
            out.fun,
            out.nit,
            float(np.max(np.linalg.norm(t - t_ref, axis=1))),
        )
    end = worst(np.einsum("kij,kj->ki", rots[sb], local), t)
    out_poses = np.array(poses, float)
    out_poses[:, :3] = t
    if turns:
        out_poses[:, 3:] = np.stack([matrix_to_quat(r) for r in rots])
    cos = np.clip((np.einsum("kij,kij->k", rots, start_rots) - 1.0) / 2.0, -1.0, 1.0)  # trace(R R0^T) = 1 + 2 cos
    return Relaxation(
        poses=out_poses,
        iterations=rounds,
        initial_max_over_deq=first[0],
        final_max_over_deq=end[0],
        initial_wall_over_deq=first[1],
        final_wall_over_deq=end[1],
        displacement=np.linalg.norm(t - start, axis=1),
        seconds=time.perf_counter() - t0,
        turn=np.degrees(np.arccos(cos)),
        rise_over_deq=float((t[:, 2].max() - start[:, 2].max()) / np.median(deq)),
    )


# ----------------------------------------------------------------------------------------------
# the engine's run
# ----------------------------------------------------------------------------------------------
@dataclass
class SettleResult:
    """A settling run: the final ``poses`` (pack units; NaN for bodies the engine lost), whether it
    ``settled``, its ``steps``, engine ``seconds`` and timestep ``dt`` (s), the bodies ``escaped`` (lost or
    out of the container), the settled test's ``history``, warnings (``messages``), the engine's ``log`` and,
    where the engine's log says, where its time went (``costs``: `grainforge.engines.lammps.log_costs`)."""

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
    start: str = "pour"
    start_poses: np.ndarray | None = None  # where the dynamics began (after `relax` for "generated")
    relaxation: Relaxation | None = None
    costs: dict = field(default_factory=dict)  # where the engine's time went, when it says (LAMMPS)
    pace: dict = field(default_factory=dict)  # "threads" (YADE) or MPI "ranks" (LAMMPS), "sphere_steps_per_second"

    def summary(self) -> dict:
        """The run's figures: start, engine, settled, steps, timestep, bodies lost or escaped, seconds."""
        out = {
            "start": self.start,
            "engine": self.engine,
            "settled": bool(self.settled),
            "steps": int(self.steps),
            "dt": self.dt,
            "escaped": int(len(self.escaped)),
            "lost": int(len(self.lost)),
            "engine_seconds": self.seconds,
            "messages": self.messages,
        }
        if self.relaxation is not None:
            out.update(self.relaxation.summary())
        if self.costs:
            out["engine_costs"] = self.costs
        out.update(self.pace)
        return out


def _start(bodies, container, start: str, *, spacing, poses, rng):
    """The engine's start poses, the walls' top and the relaxation (the generated start's), or an InputError."""
    if poses is not None:
        poses0 = np.array(poses, float)
        if poses0.shape != (len(bodies), 7) or not np.all(np.isfinite(poses0)):
            raise InputError(f"poses must be ({len(bodies)}, 7) finite values, got shape {poses0.shape}")
        return poses0, float((moved(bodies, poses0).centers[:, 2] + bodies.radii).max()), None
    if start == "pour":
        poses0, top = cloud(bodies, container, rng=rng)
        return poses0, top, None
    if spacing is None:
        raise InputError("start = 'generated' needs the spacing of the image the bodies were built from")
    relaxation = relax(bodies, container, build_poses(bodies, spacing))
    poses0 = relaxation.poses
    return poses0, float((moved(bodies, poses0).centers[:, 2] + bodies.radii).max()), relaxation


def settle(
    bodies, container, *, workdir, options: SettleOptions | None = None, spacing=None, poses=None, rng=None, **fields
) -> SettleResult:
    """Settle ``bodies`` into ``container`` with a real DEM engine.

    Parameters
    ----------
    bodies : BodySet
        In the pack's length unit (``options.unit`` metres per length unit; the engine runs in SI).
    container : Container
        In the same unit.
    workdir : path-like
        The engine's folder (its deck, log and poses).
    options : SettleOptions, optional
        The engine, the start, the material, the settled test and the run's limits; default `SettleOptions()`.
        ``start = "pour"``: from a loose cloud (`cloud`) above the container; ``"generated"``: every body at its
        grain's place in the image it was built from (`build_poses`; that image's ``spacing`` needed), the
        overlaps of neighbouring clumps removed first (`relax`), then gravity to rest.
    spacing : sequence of 3 float, optional
        The voxel size of the image the bodies were built from (the generated start).
    poses : ndarray, shape (n, 7), optional
        Start from these poses instead (a pack already at rest, without overlaps); ``options.start`` names
        how they were first made.
    rng : None, int or numpy.random.Generator
        The cloud's order and orientations.
    **fields
        `SettleOptions` fields to replace (``engine="lammps"``, ``unit=1e-3``, ``material=...``, ...).

    Returns
    -------
    SettleResult
        The poses at rest; bodies the engine lost (non-finite state) get NaN poses and are listed in
        ``escaped`` with those that left the container (`SettleResult.lost` names the first kind).
    """
    o = with_fields(SettleOptions, options, fields)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    poses0, top, relaxation = _start(bodies, container, o.start, spacing=spacing, poses=poses, rng=rng)
    unit = o.unit
    r_min = float(bodies.radii.min()) * unit
    step, msg = safe_timestep(r_min, o.material, dt_factor=o.dt_factor, dt=o.dt, unsafe_dt=o.unsafe_dt)
    messages = [msg] if msg else []
    t0 = time.perf_counter()
    res, run = engine_module(o.engine).settle(bodies, container, poses0, workdir, o, dt=step, top=top)
    poses = np.asarray(res["poses"], float)
    seconds = time.perf_counter() - t0
    pace = _pace(o.engine, res, run, len(bodies.radii), seconds)
    lost = set(res.get("lost", [])) | set(np.flatnonzero(~np.all(np.isfinite(poses), axis=1)).tolist())
    poses[sorted(lost)] = np.nan
    poses[:, :3] /= unit
    with np.errstate(invalid="ignore"):
        outside = ~container.contains(np.nan_to_num(poses[:, :3], nan=np.inf), top=np.inf)
    escaped = np.array(sorted(lost | set(np.flatnonzero(outside).tolist())), int)
    write_poses(workdir / "poses.csv", poses)
    return SettleResult(
        engine=o.engine,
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
        start=o.start,
        start_poses=np.array(poses0, float),
        relaxation=relaxation,
        costs=res.get("costs", {}),
        pace=pace,
    )


def _pace(engine: str, res: dict, run, spheres: int, seconds: float) -> dict:
    """How fast a settle ran: its threads or ranks, sphere-steps per second, the share of those cores the
    engine's processes used (CPU over wall time), the cores other processes kept busy meanwhile (a warning
    over half a core), and its rate over this machine's alone (`rates.rate_alone`) where ``grainforge doctor
    --rates`` measured one; said in the log."""
    from .engines.rates import rate_alone

    parallel = {k: int(res[k]) for k in ("threads", "ranks") if k in res}
    n = next(iter(parallel.values()), 1)
    rate = float(res["steps"]) * spheres / max(seconds, 1e-9)
    out = {**parallel, "sphere_steps_per_second": rate}
    if math.isfinite(run.cpu_seconds) and run.seconds > 0:
        out["cpu_share"] = run.cpu_seconds / (run.seconds * n)
    alone = rate_alone(engine, n)
    said = ""
    if alone is not None:
        out["sphere_steps_per_second_alone"] = float(alone["sphere_steps_per_second"])
        out["rate_vs_alone"] = rate / out["sphere_steps_per_second_alone"]
        said = f", {out['rate_vs_alone']:.2f} of this machine's rate alone (grainforge doctor, {alone['measured']})"
    log.info(
        "settle: %d steps of %d spheres in %.1f s with %s (%s): %.3g sphere-steps per second, %s of its cores busy%s",
        int(res["steps"]),
        spheres,
        seconds,
        engine,
        ", ".join(f"{v} {k}" for k, v in parallel.items()) or "one process",
        rate,
        f"{out['cpu_share']:.0%}" if "cpu_share" in out else "an unknown share",
        said,
    )
    others = run.others_cores
    if math.isfinite(others):
        out["others_cores"] = others
        if others > 0.5:
            log.warning(
                "other processes kept %.1f cores busy on average while %s settled on %d: it ran slower than "
                "alone (a quieter machine, or fewer [settle] threads or ranks beside that work)",
                others,
                engine,
                n,
            )
    return out


@functools.lru_cache(maxsize=1)
def _reference_pack():
    """`reference_rate`'s bodies, box and start (made once a process): the snow scan's grains relaxed in a
    box of the scan, laid 2 x 2 x 2 (about 21 000 spheres: enough for threads and ranks to share work)."""
    from . import containers
    from .bodies import BodySet, build_bodies
    from .data import snow
    from .segment import segment

    labels = segment(snow()).labels
    one = build_bodies(labels, spacing=(1.0, 1.0, 1.0), spheres=8, mesh_faces=None, workers=1, iterations=0)
    nz, ny, nx = labels.shape
    poses = relax(one, containers.box(float(nx), float(ny), float(nz)), build_poses(one, (1.0, 1.0, 1.0))).poses
    tiles = [np.array([i * nx, j * ny, k * nz], float) for k in range(2) for j in range(2) for i in range(2)]
    bodies = BodySet.from_bodies(list(one) * len(tiles))
    start = np.concatenate([np.hstack([poses[:, :3] + shift, poses[:, 3:]]) for shift in tiles])
    return bodies, containers.box(2.0 * nx, 2.0 * ny, 2.0 * nz), start


def reference_rate(engine: str, workdir, *, parallel: int = 1, steps: int = 1000) -> dict:
    """This machine's settle rate for ``engine``: the bundled snow scan's grains as 8-sphere clumps at their
    places, their overlaps removed (`relax`), the scan's box laid 2 x 2 x 2, under gravity.

    Two runs, of a tenth of ``steps`` and of ``steps``: the rate is the sphere-steps of the difference over its
    seconds, so the engine's start-up and the files it reads and writes are not in it (a settle's own rate,
    over its whole run, is that plus its start-up). The pack is dense from the first step, as a generated
    start is, so its sphere-steps per second are those of a settle's contacts. ``grainforge doctor --rates``
    runs it for every engine and keeps the rates (`grainforge.engines.rates.record_rate`).

    Parameters
    ----------
    engine : str
        "yade", "liggghts" or "lammps".
    workdir : path-like
        The runs' folder.
    parallel : int
        YADE's threads or LAMMPS' ranks (LIGGGHTS runs one process).
    steps : int
        Steps of the longer run (neither is expected to settle).

    Returns
    -------
    dict
        ``sphere_steps_per_second``, ``spheres``, ``steps`` and ``seconds`` of the difference, and the longer
        run's ``pace``.
    """
    from .engines import contact_young

    bodies, box, start = _reference_pack()
    law = engine_module(engine).CONTACT_LAW
    young = contact_young(bodies, box, density=2650.0, unit=1e-3, law=law)
    runs = []
    for n in (max(1, steps // 10), steps):
        runs.append(
            settle(
                bodies,
                box,
                workdir=Path(workdir) / f"steps-{n}",
                engine=engine,
                unit=1e-3,
                material=Material(young=young),
                max_steps=n,
                check_every=max(1, n // 2),
                threads=parallel,
                ranks=parallel,
                poses=start,
                start="generated",
            )
        )
    short, long = runs
    d_steps, d_seconds = long.steps - short.steps, long.seconds - short.seconds
    return {
        "sphere_steps_per_second": d_steps * len(bodies.radii) / max(d_seconds, 1e-9),
        "spheres": int(len(bodies.radii)),
        "steps": int(d_steps),
        "seconds": float(d_seconds),
        "pace": long.pace,
    }


# ----------------------------------------------------------------------------------------------
# the settled pack as voxels, and its porosity
# ----------------------------------------------------------------------------------------------
def voxelize(labels, spacing, bodies, poses, container, *, top: float | None = None) -> np.ndarray:
    """The settled pack as a label image (z, y, x) on the container's box, voxel i centred at
    ``lower corner + (i + 0.5) * spacing``: each grain's own voxels (from ``labels``, the image its bodies
    were built from) moved to its pose by nearest-neighbour sampling. Label k + 1 is body k.
    ``top`` (default: the highest grain's top) bounds the grid from above.

    Parameters
    ----------
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from.
    spacing : sequence of 3 float
    bodies : BodySet
        As built.
    poses : ndarray, (n, 7)
    container : Container
    top : float, optional

    Returns
    -------
    ndarray of int32, (z, y, x)
    """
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
        # padded by one empty voxel: a sample point less than half a voxel outside the grain's box still
        # rounds onto its face voxels (map_coordinates' constant mode drops points outside the array)
        crop = np.pad(lab[sl] == bodies.labels[i], 1)
        start = (np.array([s.start for s in sl]) - 1) * sp  # physical (z, y, x) of crop[0, 0, 0]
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
    (measured from the floor): a cell's porosity, wall effects included.

    Parameters
    ----------
    voxels : ndarray of int, (z, y, x)
        `voxelize`'s image.
    container : Container
    spacing : sequence of 3 float
    below : float
        Height above the floor, length units.

    Returns
    -------
    float
    """
    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    mask = container.voxel_mask(sp)
    nz = min(mask.shape[0], voxels.shape[0], max(1, int(below / sp[0])))
    m = mask[:nz]
    v = voxels[:nz, : m.shape[1], : m.shape[2]] > 0
    return float(1.0 - np.count_nonzero(v & m) / max(1, np.count_nonzero(m)))


# ----------------------------------------------------------------------------------------------
# what the DEM user gets: zones, contacts, fabric
# ----------------------------------------------------------------------------------------------
def zones(mask, spacing, d_eq: float, z_range) -> dict:
    """The interior and the wall zone of a pack in a prismatic container, between two heights.

    Parameters
    ----------
    mask : ndarray of bool, (z, y, x)
        The container's voxels.
    spacing : sequence of 3 float
    d_eq : float
        The grains' mean equivalent diameter: the wall zone's thickness.
    z_range : (float, float)
        Heights above the floor (length units) the zones span.

    Returns
    -------
    dict
        ``interior`` and ``wall`` (boolean arrays of ``mask``'s shape), ``distance`` (each voxel's distance
        from the side wall, length units) and ``z`` (the slice of rows between the heights).
    """
    from scipy import ndimage as ndi

    from .flow import inscribed_box

    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    nz = mask.shape[0]
    z0 = int(np.clip(np.ceil(z_range[0] / sp[0] - 0.5), 0, nz))
    z1 = int(np.clip(np.floor(z_range[1] / sp[0] - 0.5) + 1, z0, nz))
    section = mask[min(max((z0 + z1) // 2, 0), nz - 1)]
    dist2 = ndi.distance_transform_edt(np.pad(section, 1), sampling=sp[1:])[1:-1, 1:-1]
    distance = np.broadcast_to(dist2, mask.shape)
    rows = np.zeros(mask.shape, bool)
    rows[z0:z1] = True
    inner = np.zeros(section.shape, bool)
    if section.any():
        inner[inscribed_box(section)] = True
    return {
        "interior": rows & inner[None] & mask,
        "wall": rows & mask & (distance < d_eq),
        "distance": distance,
        "z": slice(z0, z1),
    }


def zone_porosity(solid, zone) -> float:
    """Void fraction of ``solid`` in the voxels of ``zone`` (NaN for an empty zone).

    Parameters
    ----------
    solid, zone : ndarray of bool, the same shape

    Returns
    -------
    float
    """
    n = np.count_nonzero(zone)
    return float(1.0 - np.count_nonzero(solid & zone) / n) if n else float("nan")


def wall_profile(solid, mask, distance, z: slice, d_eq: float, *, bins: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Porosity against distance from the side wall, in bins of ``bins`` d_eq, between the rows ``z``.

    Parameters
    ----------
    solid, mask : ndarray of bool, (z, y, x)
    distance : ndarray of float
        Each voxel's distance from the wall (`zones`).
    z : slice
    d_eq : float
    bins : float

    Returns
    -------
    centres : ndarray
        Bin centres, over d_eq.
    porosity : ndarray
        Void fraction per bin (NaN where a bin holds no voxel).
    """
    m = mask[z]
    d = (distance[z][m] / d_eq / bins).astype(int)
    s = solid[z][m]
    n = np.bincount(d)
    filled = np.bincount(d, weights=s.astype(float), minlength=n.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        por = 1.0 - filled / n
    return (np.arange(n.size) + 0.5) * bins, np.where(n > 0, por, np.nan)


def contact_fabric(pairs, centroids, members) -> tuple[float, float]:
    """Mean coordination number and fabric anisotropy of the bodies in ``members``.

    The fabric tensor F = <n n> over the contacts of those bodies, n the unit branch vector (centroid to
    centroid); the anisotropy is sqrt(3/2 F':F'), F' = F - I/3: 0 for contacts in every direction alike,
    1 for contacts all along one line.

    Parameters
    ----------
    pairs : ndarray of int, (k, 2)
        Body index pairs in contact.
    centroids : ndarray, (n, 3)
    members : ndarray of bool, (n,)
        The bodies counted (those of the interior).

    Returns
    -------
    coordination : float
        Contacts per counted body (each contact with any body).
    anisotropy : float
    """
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    members = np.asarray(members, bool)
    if not members.any():
        return float("nan"), float("nan")
    counts = np.bincount(pairs.ravel(), minlength=len(members)) if len(pairs) else np.zeros(len(members))
    z = float(counts[members].mean())
    use = pairs[members[pairs[:, 0]] | members[pairs[:, 1]]] if len(pairs) else pairs
    if not len(use):
        return z, float("nan")
    n = centroids[use[:, 1]] - centroids[use[:, 0]]
    n = n / np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
    f = n.T @ n / len(n)
    dev = f - np.eye(3) * np.trace(f) / 3
    return z, float(np.sqrt(1.5 * np.sum(dev * dev)))


def touching_bodies(bodies) -> np.ndarray:
    """Body pairs whose member spheres overlap (a contact in the engines), as (k, 2) indices.

    Parameters
    ----------
    bodies : BodySet
        At their poses.

    Returns
    -------
    ndarray of int, (k, 2)
    """
    return _touching(bodies)[0]


def _touching(bodies) -> tuple[np.ndarray, float]:
    """`touching_bodies` and the deepest penetration over the smaller d_eq, from one pass of the broad phase."""
    from .check import sphere_pairs

    i, j, depth = sphere_pairs(bodies.centers, bodies.radii, bodies.sphere_body)
    if not len(i):
        return np.zeros((0, 2), int), 0.0
    sb = bodies.sphere_body
    deq = 2.0 * bodies.equivalent_radius
    deepest = float(np.max(depth / np.minimum(deq[sb[i]], deq[sb[j]])))
    return np.unique(np.sort(np.column_stack([sb[i], sb[j]]), axis=1), axis=0), deepest


def grain_contacts(labels, body_labels) -> np.ndarray:
    """Body pairs whose grains share a voxel face in ``labels`` (the generated pack's contacts).

    Parameters
    ----------
    labels : ndarray of int
    body_labels : ndarray of int
        The label of each body.

    Returns
    -------
    ndarray of int, (k, 2)
    """
    from .generate import contacts

    pairs, _ = contacts(np.asarray(labels))
    index = np.full(int(max(np.max(labels), np.max(body_labels))) + 1, -1)
    index[np.asarray(body_labels)] = np.arange(len(body_labels))
    p = index[pairs] if len(pairs) else np.zeros((0, 2), int)
    return p[(p >= 0).all(axis=1)] if len(p) else p


@dataclass
class SettledPack:
    """The settle stage's result: the engine's run, the bodies at rest, the pack as voxels and what a DEM
    user measures on it beside the pack it started from (`settle_pack`)."""

    result: SettleResult
    bodies: object
    container: object
    voxels: np.ndarray
    spacing: tuple
    measures: dict
    profile: dict

    def summary(self) -> dict:
        """The run's summary (`SettleResult.summary`) and the measures."""
        return {**self.result.summary(), **self.measures}

    def save(self, folder) -> None:
        """Write ``settled.npz``, ``yade_settled/``, ``container.npz``, ``settled_labels.tif``, ``settle.log``,
        ``history.json`` and ``wall_profile.csv`` into ``folder``.

        Parameters
        ----------
        folder : path-like
        """
        import shutil

        from .io import dem
        from .io.atomic import write_csv, write_json
        from .io.images import write_tiff
        from .io.stl import write_stl

        folder = Path(folder)
        self.bodies.save(folder / "settled.npz")
        dem.write_yade_clumps(folder / "yade_settled" / "clumps.txt", self.bodies)  # what a YADE script loads
        dem.write_body_table(folder / "yade_settled" / "bodies.csv", self.bodies)
        write_stl(folder / "yade_settled" / "container.stl", *self.container.walls())
        c = self.container
        np.savez(
            folder / "container.npz",
            kind=c.kind,
            vertices=c.vertices,
            faces=c.faces,
            size=np.asarray(c.size, float),
            origin=c.origin,
        )
        write_tiff(folder / "settled_labels.tif", self.voxels, spacing=self.spacing)
        shutil.copyfile(self.result.log, folder / "settle.log")
        write_json(folder / "history.json", self.result.history)
        write_csv(folder / "wall_profile.csv", self.profile)


def settle_pack(bodies, container, labels, spacing, *, scan=None, tolerance: float = 0.01, **options) -> SettledPack:
    """Settle ``bodies`` (`settle`) and measure the pack at rest against the one it was built from.

    Parameters
    ----------
    bodies : BodySet
        Built from ``labels``.
    container : Container
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from (a generated pack, or the scan).
    spacing : sequence of 3 float
        Its voxel size.
    scan : Sample, optional
        The scan, for the interior's S2 error.
    tolerance : float
        The check's tolerance (a warning when the settled pack's deepest overlap exceeds it).
    **options
        Keywords of `settle` (``workdir``, ``engine``, ``start``, ...).

    Returns
    -------
    SettledPack
        Measures: ``porosity`` (the cell's, below ``porosity_below``), ``porosity_interior`` and
        ``porosity_wall`` (`zones`), ``porosity_interior_generated`` and ``porosity_wall_generated`` (the
        same on ``labels``), ``s2_max_abs_error`` (interior against the scan), ``coordination`` and
        ``fabric_anisotropy`` (`contact_fabric`) with their ``_generated`` values (the grains' voxel
        contacts), ``final_penetration_over_deq``, ``displacement_median_over_deq`` and
        ``displacement_p95_over_deq`` (from the generated arrangement; ``"generated"`` start only).
    """
    sp = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing, float), (3,)))
    res = settle(bodies, container, spacing=sp, **options)
    return measure_settled(res, bodies, container, labels, sp, scan=scan, tolerance=tolerance)


def measure_settled(res: SettleResult, bodies, container, labels, spacing, *, scan=None, tolerance: float = 0.01):
    """The measures of `settle_pack` for a settling run already made.

    Parameters
    ----------
    res : SettleResult
    bodies : BodySet
        As built.
    container : Container
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from.
    spacing : sequence of 3 float
    scan : Sample, optional
    tolerance : float

    Returns
    -------
    SettledPack
    """
    from . import metrics

    sp = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing, float), (3,)))
    if len(res.lost):
        from .errors import EngineError

        raise EngineError(
            f"{res.engine} lost {len(res.lost)} of {len(bodies)} bodies (non-finite positions: the run "
            f"was unstable; a smaller dt_factor or softer contacts help); log: {res.log}"
        )
    final = moved(bodies, res.poses)
    final.meta.update({"container": repr(container)})
    vox = voxelize(labels, sp, bodies, res.poses, container)
    d_mean = float(2 * final.equivalent_radius.mean())
    floor = float(container.bounds[0, 2])
    tops = res.poses[:, 2] + final.equivalent_radius
    mask, solid, zs, level = _settled_zones(vox, container, sp, final)
    m = dict(
        grains=len(bodies),
        porosity=settled_porosity(vox, container, sp, below=max(level, sp[0])),
        porosity_below=level,
        pack_height=float(np.max(tops) - floor),
        container=repr(container),
    )
    m["porosity_interior"] = zone_porosity(solid, zs["interior"])
    m["porosity_wall"] = zone_porosity(solid, zs["wall"])
    centres, por = wall_profile(solid, mask, zs["distance"], zs["z"], d_mean)
    profile = {"distance_over_deq": centres, "porosity_settled": por}
    interior_xyz = _in_zone(final.centroid, zs["interior"], sp, container)
    pairs, deepest = _touching(final)
    m["coordination"], m["fabric_anisotropy"] = contact_fabric(pairs, final.centroid, interior_xyz)
    # the settled grains as voxels sharing a face: the contact definition of the generated pack's measure
    m["coordination_voxel_faces"], _ = contact_fabric(
        grain_contacts(vox, np.arange(1, len(bodies) + 1)), final.centroid, interior_xyz
    )
    deq = 2.0 * final.equivalent_radius
    m["final_penetration_over_deq"] = deepest
    if m["final_penetration_over_deq"] > tolerance:
        log.warning(
            "the settled pack's deepest overlap is %.3g d_eq, over the check's tolerance %.3g: stiffer contacts "
            "([settle] young) or a smaller timestep",
            m["final_penetration_over_deq"],
            tolerance,
        )
    # the pack the bodies were built from, measured the same way (its own grid: the container's box)
    lab = np.asarray(labels)
    if lab.shape == mask.shape:
        gen_solid = lab > 0
        g_top = lab.shape[0] * sp[0]
        gz = zones(mask, sp, d_mean, (d_mean, g_top - d_mean))
        m["porosity_interior_generated"] = zone_porosity(gen_solid, gz["interior"])
        m["porosity_wall_generated"] = zone_porosity(gen_solid, gz["wall"])
        profile["porosity_generated"] = wall_profile(gen_solid, mask, gz["distance"], gz["z"], d_mean)[1][
            : len(centres)
        ]
        if len(profile["porosity_generated"]) < len(centres):
            profile["porosity_generated"] = np.pad(
                profile["porosity_generated"], (0, len(centres) - len(profile["porosity_generated"])),
                constant_values=np.nan,
            )  # fmt: skip
        built = build_poses(bodies, sp)[:, :3]
        g_members = _in_zone(built, gz["interior"], sp, container)
        m["coordination_generated"], m["fabric_anisotropy_generated"] = contact_fabric(
            grain_contacts(lab, bodies.labels), built, g_members
        )
        if res.start == "generated":
            disp = np.linalg.norm(res.poses[:, :3] - built, axis=1) / deq
            m["displacement_median_over_deq"] = float(np.median(disp))
            m["displacement_p95_over_deq"] = float(np.percentile(disp, 95))
    if scan is not None and zs["interior"].any():
        box = _bounding_box(zs["interior"])
        d_med = float(np.median(scan.values("equivalent_diameter")))
        max_lag = int(np.ceil(3 * d_med / min(scan.spacing)))
        max_lag = min(max_lag, min(s.stop - s.start for s in box) - 1)
        m["s2_max_abs_error"] = metrics.s2_max_abs_error(
            scan.labels > 0,
            solid[box],
            max_lag=max_lag,
            mask_a=getattr(scan, "region", None),
            mask_b=zs["interior"][box],
        )
        m["s2_max_lag"] = max_lag
    return SettledPack(res, final, container, vox, sp, m, profile)


def _settled_zones(voxels, container, spacing, final):
    """(container mask, solid on its grid, `zones`, pack level) of a settled pack: the interior from one mean
    d_eq above the floor to one below the level under which 90 % of the grains' tops lie, less one d_eq."""
    sp = tuple(float(v) for v in spacing)
    d_mean = float(2 * final.equivalent_radius.mean())
    floor = float(container.bounds[0, 2])
    tops = final.centroid[:, 2] + final.equivalent_radius
    level = float(np.percentile(tops, 90) - floor) - d_mean
    mask = container.voxel_mask(sp)
    nz = min(mask.shape[0], voxels.shape[0])
    solid = np.zeros(mask.shape, bool)
    solid[:nz] = voxels[:nz, : mask.shape[1], : mask.shape[2]] > 0
    return mask, solid, zones(mask, sp, d_mean, (d_mean, level - d_mean)), level


def interior_pores(voxels, container, spacing, bodies) -> np.ndarray:
    """The pore space of a settled pack's interior: the bounding box of the interior zone (`zones`; the
    interior of `measure_settled`), True where no grain is.

    Parameters
    ----------
    voxels : ndarray of int, (z, y, x)
        The settled pack as labels on the container's grid (`voxelize`, ``settled_labels.tif``).
    container : Container
    spacing : sequence of 3 float
    bodies : BodySet
        At their settled poses.

    Returns
    -------
    ndarray of bool
        Empty when the pack has no interior (lower than two mean d_eq).
    """
    _, solid, zs, _ = _settled_zones(np.asarray(voxels), container, spacing, bodies)
    if not zs["interior"].any():
        return np.zeros((0, 0, 0), bool)
    return ~solid[_bounding_box(zs["interior"])]


def _in_zone(points, zone, spacing, container) -> np.ndarray:
    """Which points (x, y, z, length units) fall in a voxel of ``zone`` (the container's voxel grid)."""
    sp = np.asarray(spacing, float)
    idx = np.floor((np.asarray(points)[:, ::-1] - container.bounds[0][::-1]) / sp).astype(int)
    ok = np.all((idx >= 0) & (idx < np.array(zone.shape)), axis=1)
    out = np.zeros(len(idx), bool)
    out[ok] = zone[tuple(idx[ok].T)]
    return out


def _bounding_box(mask) -> tuple:
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0) + 1
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


# ----------------------------------------------------------------------------------------------
# a chosen porosity
# ----------------------------------------------------------------------------------------------
#: the deposition friction is searched in [0, FRICTION_MAX]
FRICTION_MAX = 1.0


def _next_friction(tries, target: float) -> float:
    """The deposition friction to pour next, from the (mu_d, interior porosity) tries that lie on both sides of
    ``target``: interpolated in the friction bracket (the highest friction that came out below the target, and
    the lowest higher one above it: a small pack's porosity is noisy, not always monotone in mu_d), kept off
    the bracket's ends, never a friction already poured."""
    lo = max((t for t in tries if t[1] < target), key=lambda t: t[0])
    higher = [t for t in tries if t[1] > target and t[0] > lo[0]]
    hi = min(higher or [t for t in tries if t[1] > target], key=lambda t: t[0])
    w = (target - lo[1]) / (hi[1] - lo[1]) if hi[1] > lo[1] and higher else 0.5
    mu = lo[0] + min(max(w, 0.1), 0.9) * (hi[0] - lo[0])
    if min(abs(mu - t[0]) for t in tries) < 1e-3 * FRICTION_MAX:
        mu = 0.5 * (lo[0] + hi[0])
    return float(mu)


def settle_options(settle_args: dict) -> tuple[SettleOptions, dict]:
    """Split keywords of `settle` into its options and the rest.

    Parameters
    ----------
    settle_args : dict
        Keywords of `settle`: ``options``, `SettleOptions` fields, and the others (``rng``, ``poses``, ...).

    Returns
    -------
    options : SettleOptions
        ``options`` (or the defaults) with the fields given replaced, checked.
    rest : dict
        The keywords that are not options.
    """
    names = {f.name for f in dataclass_fields(SettleOptions)}
    rest = {k: v for k, v in settle_args.items() if k not in names and k != "options"}
    given = {k: v for k, v in settle_args.items() if k in names}
    return with_fields(SettleOptions, settle_args.get("options"), given), rest


def deposit(
    bodies, container, labels, spacing, friction: float, *, workdir, scan=None, check_tolerance: float = 0.01,
    **settle_args,
) -> SettledPack:  # fmt: skip
    """One try of `settle_to_porosity`: settle with the deposition friction ``friction`` in place of the
    material's, and measure the pack at rest (`measure_settled`), its friction not yet restored.

    Parameters
    ----------
    bodies, container, labels, spacing, workdir, scan, check_tolerance, **settle_args
        As in `settle_to_porosity`.
    friction : float
        The deposition friction mu_d, at least 0.

    Returns
    -------
    SettledPack
        Its measures add ``deposition_friction``.
    """
    if not (isinstance(friction, (int, float)) and math.isfinite(friction) and friction >= 0):
        raise InputError(f"the deposition friction must be a number >= 0, got {friction!r}")
    o, rest = settle_options(settle_args)
    o = replace(o, material=replace(o.material, friction=float(friction)))
    res = settle(bodies, container, workdir=workdir, options=o, spacing=spacing, **rest)
    packed = measure_settled(res, bodies, container, labels, spacing, scan=scan, tolerance=check_tolerance)
    packed.measures["deposition_friction"] = float(friction)
    return packed


@dataclass(frozen=True)
class PorosityTarget:
    """An interior porosity to reach by the deposition friction, checked when made.

    Parameters
    ----------
    porosity : float
        The interior porosity wanted, in (0, 1).
    tolerance : float
        How close the interior porosity must come, in (0, 0.5).
    max_tries : int
        New pours at most, at least 2.
    """

    porosity: float
    tolerance: float = 0.01
    max_tries: int = 6

    def __post_init__(self):
        v = self.porosity
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 < v < 1):
            raise InputError(f"porosity must be a number in (0, 1), got {v!r}")
        t = self.tolerance
        if not (isinstance(t, (int, float)) and math.isfinite(t) and 0 < t < 0.5):
            raise InputError(f"porosity_tolerance must be a positive number below 0.5, got {t!r}")
        if int(self.max_tries) < 2:
            raise InputError(f"max_tries must be at least 2, got {self.max_tries!r}")


def _search_friction(pour, goal: PorosityTarget, friction: float) -> bool:
    """Pour until a try meets ``goal``: the material's ``friction``, then the end of [0, `FRICTION_MAX`] toward
    the target, then `_next_friction` in the bracket. ``pour(mu)`` returns the interior porosity and keeps
    the try in ``pour.tries``. Returns whether the target lies within what the range reaches."""
    target, tolerance = goal.porosity, goal.tolerance

    def met():
        return any(abs(t[1] - target) <= tolerance for t in pour.tries)

    n0 = len(pour.tries)
    por = pour(float(friction))
    if met():
        return True
    end = 0.0 if target < por else FRICTION_MAX
    por_end = pour(end)
    if (target < por_end - tolerance and end == 0.0) or (target > por_end + tolerance and end > 0):
        return False
    while not met() and len(pour.tries) - n0 < int(goal.max_tries):
        pour(_next_friction([(t[0], t[1]) for t in pour.tries], target))
    return True


def _warn_unmet(goal: PorosityTarget, reached: float, best, tries, reachable: bool, friction: float) -> None:
    """The warning of a search whose restored pack is not within the tolerance, naming why."""
    mu_d, por_d, _ = best
    if abs(por_d - goal.porosity) <= goal.tolerance:
        why = (
            f"a pour with deposition friction {mu_d:g} reached {por_d:.4f}, and restoring the material's friction "
            f"{friction:g} moved the interior to {reached:.4f} (the pack does not hold that porosity at "
            "its own friction)"
        )
    elif not reachable:
        why = "the target lies beyond what deposition frictions 0 to 1 give"
    else:
        why = f"not reached in {len(tries)} pours"
    low, high = min(tries, key=lambda t: t[1]), max(tries, key=lambda t: t[1])
    log.warning(
        "porosity target %.4f: the interior reached %.4f: %s; the pours reached %.4f (deposition friction %.3g) "
        "to %.4f (%.3g)",
        goal.porosity, reached, why, low[1], low[0], high[1], high[0],
    )  # fmt: skip


def settle_to_porosity(
    bodies, container, labels, spacing, target, *, workdir, scan=None, check_tolerance: float = 0.01, pours=None,
    **settle_args,
) -> SettledPack:  # fmt: skip
    """Settle to a chosen interior porosity by the friction during deposition.

    The bodies are settled (`settle`, from the options' ``start``) with a deposition friction mu_d in place of
    the material's, then, from where they came to rest, settled again with the material's own friction:
    a lower mu_d lets grains slide into a denser pack, a higher one holds a looser one (the densification by
    low friction during deposition of DEM sample preparation). mu_d is searched in [0, `FRICTION_MAX`]: the
    material's friction first, then the end of the range toward the target, then by interpolation between
    the two tries that bracket it in friction (the interior porosity of `measure_settled` grows with mu_d;
    where a small pack's noise breaks that, the bracket is the highest friction below the target and the lowest
    higher one above it, and no friction is poured twice), until the interior porosity is within the target's
    tolerance or its ``max_tries`` pours are done. A target beyond what mu_d = 0 or `FRICTION_MAX` reaches ends
    with a warning that names the porosity reached.

    Parameters
    ----------
    bodies : BodySet
        In the pack's length unit.
    container : Container
        In the same unit.
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from.
    spacing : sequence of 3 float
        Its voxel size.
    target : float or PorosityTarget
        The interior porosity wanted, in (0, 1) (a float: tolerance 0.01, at most 6 new pours).
    workdir : path-like
        One folder per try and one for the restore run are made in it.
    scan : Sample, optional
        The scan, for the settled pack's statistics against it.
    check_tolerance : float
        The overlap check's tolerance (over the smaller equivalent diameter).
    pours : list of (float, SettledPack), optional
        Pours of the same bodies into the same container from the same start already made, each with its
        deposition friction (before the material's friction is restored): read as tries, never poured again,
        and this call's pours are appended to the list. A study of several targets shares one list, so the
        range's ends are poured once.
    **settle_args
        Keywords of `settle`: ``options`` and `SettleOptions` fields (``engine``, ``start``, ``unit``,
        ``material`` (its friction is the one restored after deposition), ``max_steps``, ...), ``rng``.

    Returns
    -------
    SettledPack
        Its measures add ``porosity_target``, ``porosity_reached`` (the interior's), ``deposition_friction``,
        ``porosity_tries`` (each try's mu_d and interior porosity) and ``porosity_reachable``.
    """
    goal = target if isinstance(target, PorosityTarget) else PorosityTarget(target)
    o, rest = settle_options(settle_args)
    workdir = Path(workdir)
    sp = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing, float), (3,)))
    shared = [] if pours is None else pours

    def pour(mu):
        for t in pour.tries:
            if abs(t[0] - mu) < 1e-9:
                return t[1]
        packed = deposit(
            bodies, container, labels, sp, mu, scan=scan, check_tolerance=check_tolerance,
            workdir=workdir / f"try{len(pour.tries)}", options=o, **rest,
        )  # fmt: skip
        por = float(packed.measures["porosity_interior"])
        log.info("deposition friction %.3g: interior porosity %.4f (target %.4f)", mu, por, goal.porosity)
        pour.tries.append((mu, por, packed))
        shared.append((mu, packed))
        return por

    pour.tries = [(float(mu), float(p.measures["porosity_interior"]), p) for mu, p in shared]  # (mu_d, porosity, pack)
    reachable = _search_friction(pour, goal, o.material.friction)
    tries = pour.tries
    best = min(tries, key=lambda t: abs(t[1] - goal.porosity))
    packed = best[2]
    # the material's own friction back, from where the chosen try came to rest
    res = settle(bodies, container, workdir=workdir / "restore", options=o, spacing=sp, poses=packed.result.poses)
    res = replace(
        res, start=packed.result.start, start_poses=packed.result.start_poses, relaxation=packed.result.relaxation
    )
    final = measure_settled(res, bodies, container, labels, sp, scan=scan, tolerance=check_tolerance)
    reached = float(final.measures["porosity_interior"])
    if abs(reached - goal.porosity) > goal.tolerance:
        _warn_unmet(goal, reached, best, tries, reachable, o.material.friction)
    final.measures.update(
        porosity_target=float(goal.porosity),
        porosity_reached=reached,
        deposition_friction=float(best[0]),
        porosity_tries=[[float(m), float(q)] for m, q, _ in tries],
        porosity_reachable=bool(reachable and abs(reached - goal.porosity) <= goal.tolerance),
        steps_total=int(sum(t[2].result.steps for t in tries) + res.steps),
    )
    return final
