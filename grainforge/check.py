"""Check: no two DEM bodies inside each other, none through the container, proved with python-fcl.

Bodies are what the engines simulate: clumps of member spheres. Every member sphere is an
``fcl.Sphere`` in one ``DynamicAABBTreeCollisionManager`` (the broad phase); its self-collision runs with
a callback that records every overlapping pair and never stops early (fcl's default callback stops after
``num_max_contacts`` and drops pairs). For two spheres the penetration depth is exact:
r1 + r2 - |c1 - c2|, so a sphere wholly inside another is found with its true depth. A body pair's
penetration is the largest over its sphere pairs, reported over the smaller body's equivalent diameter.
Against the container each sphere's reach through the walls is exact for boxes and cylinders and a
point-triangle distance for meshes (`grainforge.containers.Container.penetration`).

Level-set bodies (``kind = "levelset"``) are what YADE simulates then: their bounding spheres are paired by fcl
as above, and a pair's penetration is measured as LS-DEM measures it, by the level sets' own distance: the
deepest point of each body's zero surface (its marching-cubes vertices, finer than YADE's surface nodes) inside
the other body's level set. Against the container: those vertices' reach through the walls.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CheckResult", "sphere_pairs", "check"]


@dataclass
class CheckResult:
    pairs: np.ndarray  # (k, 2) body index pairs that overlap at all
    depth: np.ndarray  # (k,) largest penetration of each pair, length units
    depth_over_deq: np.ndarray  # (k,) over the smaller equivalent diameter
    wall_over_deq: np.ndarray  # (n,) per body: reach through the container walls over its d_eq
    outside: np.ndarray  # (m,) bodies whose centroid is outside the container
    tolerance: float
    seconds: float
    candidates: int = 0  # sphere pairs the broad phase reported
    extra: dict = field(default_factory=dict)

    @property
    def pairs_over_tolerance(self) -> int:
        return int(np.count_nonzero(self.depth_over_deq > self.tolerance))

    @property
    def max_penetration_over_deq(self) -> float:
        return float(self.depth_over_deq.max()) if self.depth_over_deq.size else 0.0

    @property
    def walls_over_tolerance(self) -> int:
        return int(np.count_nonzero(self.wall_over_deq > self.tolerance))

    def summary(self) -> dict:
        """The check's figures: pairs over tolerance, deepest penetration, wall reach, outside, seconds."""
        return {
            "pairs_over_tolerance": self.pairs_over_tolerance,
            "pairs_touching": int(len(self.pairs)),
            "max_penetration_over_deq": self.max_penetration_over_deq,
            "walls_over_tolerance": self.walls_over_tolerance,
            "max_wall_penetration_over_deq": float(self.wall_over_deq.max()) if self.wall_over_deq.size else 0.0,
            "outside_container": int(len(self.outside)),
            "tolerance": self.tolerance,
            "check_seconds": self.seconds,
        }


def sphere_pairs(centers, radii, groups, *, slack: float = 0.0):
    """All pairs of spheres of different groups that overlap (fcl broad phase, exact narrow phase).

    Returns (i, j, depth) arrays with i < j sphere indices and depth = r_i + r_j - |c_i - c_j| > -slack.

    Parameters
    ----------
    centers : ndarray, (n, 3)
        Sphere centres.
    radii : ndarray, (n,)
        Sphere radii.
    groups : ndarray of int, (n,)
        The body of each sphere; spheres of one group are never paired.
    slack : float
        Pairs closer than touching by up to this gap are reported too.

    Returns
    -------
    i, j : ndarray of int
        Sphere indices, i < j.
    depth : ndarray
        r_i + r_j - |c_i - c_j| (negative for a gap within ``slack``).
    """
    import fcl

    centers = np.asarray(centers, float)
    radii = np.asarray(radii, float)
    groups = np.asarray(groups)
    objs = []
    index: dict[tuple, list[int]] = {}
    for k, (c, r) in enumerate(zip(centers, radii)):
        objs.append(fcl.CollisionObject(fcl.Sphere(float(r) + slack / 2), fcl.Transform(c)))
        # the callback gets new Python wrappers of the objects, with no way back to their geometry:
        # map back by the exact translation (doubles pass through fcl unchanged)
        index.setdefault(tuple(c), []).append(k)
    manager = fcl.DynamicAABBTreeCollisionManager()
    manager.registerObjects(objs)
    manager.setup()
    found: list[tuple[int, int]] = []
    errors: list[BaseException] = []

    def callback(o1, o2, data):
        try:
            for a in index[tuple(o1.getTranslation())]:
                for b in index[tuple(o2.getTranslation())]:
                    if a != b and groups[a] != groups[b]:
                        found.append((a, b) if a < b else (b, a))
        except BaseException as exc:  # fcl would swallow it and drop the pair: keep it for later
            errors.append(exc)
        return False  # never stop: every pair

    manager.collide(None, callback)
    if errors:
        raise RuntimeError(f"the fcl callback failed on {len(errors)} pairs") from errors[0]
    if not found:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    ij = np.array(sorted(set(found)))
    i, j = ij[:, 0], ij[:, 1]
    depth = radii[i] + radii[j] - np.linalg.norm(centers[i] - centers[j], axis=1)
    keep = depth > -slack
    return i[keep], j[keep], depth[keep]


def check(bodies, container=None, *, tolerance: float = 0.01) -> CheckResult:
    """Every body pair and every body against the container (see the module).

    Parameters
    ----------
    bodies : BodySet
        At their final poses (`grainforge.bodies.moved`).
    container : Container, optional
        The container.
    tolerance : float
        Allowed penetration over the (smaller) equivalent diameter.

    Returns
    -------
    CheckResult
    """
    t0 = time.perf_counter()
    if bodies.has_level_sets:
        return _check_level_sets(bodies, container, tolerance, t0)
    sb = bodies.sphere_body
    i, j, depth = sphere_pairs(bodies.centers, bodies.radii, sb)
    deq = 2.0 * bodies.equivalent_radius
    if len(i):
        bi, bj = sb[i], sb[j]
        key = np.minimum(bi, bj) * len(bodies) + np.maximum(bi, bj)
        uniq, inv = np.unique(key, return_inverse=True)
        best = np.full(len(uniq), -np.inf)
        np.maximum.at(best, inv, depth)
        pairs = np.column_stack([uniq // len(bodies), uniq % len(bodies)])
        rel = best / np.minimum(deq[pairs[:, 0]], deq[pairs[:, 1]])
    else:
        pairs, best, rel = np.zeros((0, 2), int), np.zeros(0), np.zeros(0)
    wall = np.zeros(len(bodies))
    if container is not None:
        pen = container.penetration(bodies.centers, bodies.radii, top=None)
        np.maximum.at(wall, sb, pen)
        wall /= deq
    return _result(bodies, container, pairs, best, rel, wall, tolerance, t0, len(i))


def _result(bodies, container, pairs, depth, rel, wall, tolerance, t0, candidates, extra=None) -> CheckResult:
    """The `CheckResult` of either kind of body: the pairs and walls measured, the centroids outside."""
    outside = np.zeros(0, int)
    if container is not None:
        outside = np.flatnonzero(~container.contains(bodies.centroid, top=np.inf))
    return CheckResult(
        pairs=pairs,
        depth=depth,
        depth_over_deq=rel,
        wall_over_deq=wall,
        outside=outside,
        tolerance=float(tolerance),
        seconds=time.perf_counter() - t0,
        candidates=int(candidates),
        extra=dict(extra or {}),
    )


def _check_level_sets(bodies, container, tolerance: float, t0: float) -> CheckResult:
    """`check` of level-set bodies (see the module)."""
    from .bodies import bounding_radii, level_set_mesh

    n = len(bodies)
    sets = [bodies.level_set(k) for k in range(n)]
    surfaces = [level_set_mesh(ls)[0] for ls in sets]  # (x, y, z), where each body is now
    reach = np.array([np.linalg.norm(v - ls.centroid, axis=1).max() for v, ls in zip(surfaces, sets)])
    reach = np.maximum(reach, bounding_radii(bodies))
    i, j, _ = sphere_pairs(bodies.centroid, reach, np.arange(n))
    deq = 2.0 * bodies.equivalent_radius
    depth = np.array(
        [max(0.0, -float(sets[b].distance(surfaces[a]).min()), -float(sets[a].distance(surfaces[b]).min()))
         for a, b in zip(i, j)]
    )  # fmt: skip
    touching = depth > 0
    pairs = np.column_stack([i, j])[touching] if len(i) else np.zeros((0, 2), int)
    best = depth[touching] if len(i) else np.zeros(0)
    rel = best / np.minimum(deq[pairs[:, 0]], deq[pairs[:, 1]]) if len(best) else np.zeros(0)
    wall = np.zeros(n)
    if container is not None:
        for k, v in enumerate(surfaces):
            wall[k] = float(container.penetration(v, np.zeros(len(v)), top=None).max()) / deq[k]
    extra = {"measure": "level sets", "surface_points": int(sum(len(v) for v in surfaces))}
    return _result(bodies, container, pairs, best, rel, wall, tolerance, t0, len(i), extra)
