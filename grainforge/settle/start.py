"""The settle's start: a loose cloud above the container (`cloud`), or the generated arrangement (`build_poses`)
with the overlaps of neighbouring clumps removed by moves and turns (`relax`)."""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..bodies import bounding_radii, moved
from ..errors import InputError
from ..geometry import matrix_to_quat, quat_to_matrix, random_rotations

__all__ = ["Relaxation", "cloud", "build_poses", "relax"]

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
        The DEM bodies.
    container : Container
        The container.
    gap : float
        Clearance between bodies, over the smallest member radius.
    tries : int
        Spots tried per body.
    rng : None, int or numpy.random.Generator
        The random draws: a seed, a generator, or None (fresh entropy).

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
        The DEM bodies.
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
    another where translations alone push the whole column up (docs/benchmarks.md, "The generated start").
    Written here because no packing library removes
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
    t0 = time.perf_counter()
    sep = _Separation(bodies, container, target)
    sb, local = sep.sb, sep.local
    start_rots = np.stack([quat_to_matrix(q) for q in poses[:, 3:]])
    rots = start_rots
    start = np.array(poses[:, :3], float)
    t = start.copy()
    first = sep.worst(np.einsum("kij,kj->ki", rots[sb], local), t)
    rounds = 0
    while True:
        offsets = np.einsum("kij,kj->ki", rots[sb], local)
        now = sep.worst(offsets, t)
        if now[0] <= target and now[1] <= target:
            break
        if rounds >= max_rounds:
            raise InputError(
                f"the bodies' overlaps at their start poses were not removed in {max_rounds} rounds (largest "
                f"penetration {now[0]:.3g} d_eq, wall {now[1]:.3g} d_eq): the start arrangement is too dense "
                "for these clumps; [settle] start = 'pour', or clumps closer to the grains (more spheres)"
            )
        rounds += 1
        t, rots = sep.round(offsets, t, rots, turns, rounds)
    end = sep.worst(np.einsum("kij,kj->ki", rots[sb], local), t)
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
        rise_over_deq=float((t[:, 2].max() - start[:, 2].max()) / np.median(sep.deq)),
    )


class _Separation:
    """What `relax`'s rounds share: the bodies' spheres in their own frames, the container, the target."""

    def __init__(self, bodies, container, target: float):
        self.n = len(bodies)
        self.sb, self.radii = bodies.sphere_body, bodies.radii
        self.deq = 2.0 * bodies.equivalent_radius
        self.local = bodies.centers - bodies.centroid[self.sb]
        self.container, self.target = container, target
        self.skin = float(self.radii.min())
        self.h = 0.01 * float(self.radii.min())
        self.wall_gap = 0.5 * target * self.deq[self.sb]  # per sphere: the wall gap aimed at

    def worst(self, offsets, t) -> tuple[float, float]:
        """The deepest penetration of two bodies and of a body through the walls, over d_eq."""
        sb, radii, deq = self.sb, self.radii, self.deq
        pos = offsets + t[sb]
        a, b = _candidates(pos, radii, sb, 0.0)
        rel = 0.0
        if len(a):
            depth = radii[a] + radii[b] - np.linalg.norm(pos[a] - pos[b], axis=1)
            rel = float(np.max(depth / np.minimum(deq[sb[a]], deq[sb[b]]), initial=0.0))
        wall = float(np.max(self.container.penetration(pos, radii) / deq[sb], initial=0.0))
        return rel, wall

    def round(self, offsets, t, rots, turns: bool, rounds: int):
        """One pair list's minimisation: the bodies' new positions and rotations."""
        from scipy.optimize import minimize
        from scipy.spatial.transform import Rotation

        from ..parallel import one_blas_thread

        n, sb, radii, deq, skin = self.n, self.sb, self.radii, self.deq, self.skin
        pos = offsets + t[sb]
        a, b = _candidates(pos, radii, sb, skin)
        w = np.flatnonzero(self.container.penetration(pos, radii + skin) > 0)
        gaps = 0.5 * self.target * np.minimum(deq[sb[a]], deq[sb[b]])
        energy_of = _overlap_energy(a, b, gaps, (w, self.wall_gap[w]), self.container, radii, self.h)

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
                energy, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                options={"maxiter": 500, "gtol": 1e-14},
            )  # fmt: skip
        move = out.x.reshape(n, 6)
        t_new = move[:, :3].copy()
        if turns:
            rots = np.einsum("kij,kjl->kil", Rotation.from_rotvec(move[:, 3:]).as_matrix(), rots)
        moved_most = float(np.max(np.linalg.norm(t_new - t, axis=1)))
        log.debug("relax round %d: energy %.3g, %d iterations, moved %.3g", rounds, out.fun, out.nit, moved_most)
        return t_new, rots


def start_poses(bodies, container, start: str, *, spacing, poses, rng):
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
