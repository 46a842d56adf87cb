"""A start at rest without the engine: the demo's relaxed bodies brought down under gravity by minimising energy.

Reads a finished demo (``make demo``: its cached bodies), relaxes them from their build poses (`relax`, the
settle stage's generated start), then minimises the potential energy of gravity plus the engine's linear
contact springs (YADE's k_n = 2 E r_a r_b / (r_a + r_b) between member spheres, E r through the walls) over every
body's translation and turn, by L-BFGS (scipy) in rounds of one pair list each (as `relax` does). There is no
friction in an energy, so this is the frictionless way down: it prints, per round, the L-BFGS iterations, the
unbalanced force ratio (the sum of net body forces over the sum of contact forces, YADE's measure) and the
largest move over the median d_eq; at the end, the seconds and the bodies' median and 95th-percentile move from
the relaxed poses. The settle stage does not do this (docs/benchmarks.md says why).

Run:  python benchmarks/rest_minimise.py [OUT] [--rounds 40]     (OUT: ``out/snow`` by default)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from settle_start import _cached  # a finished demo's cached files


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="out/snow")
    p.add_argument("--rounds", type=int, default=40)
    p.add_argument("--unit", type=float, default=1e-3, help="metres per voxel (the demo's [settle] unit)")
    args = p.parse_args(argv)

    from scipy.optimize import minimize
    from scipy.spatial.transform import Rotation

    from grainforge import containers
    from grainforge.bodies import BodySet
    from grainforge.engines import contact_young
    from grainforge.geometry import quat_to_matrix
    from grainforge.io.images import read_image
    from grainforge.settle import build_poses, relax
    from grainforge.settle.start import _candidates, _per_body

    out = Path(args.out)
    labels = read_image(_cached(out, "refine", "refined_labels.tif")).data
    bodies = BodySet.load(_cached(out, "bodies", "bodies.npz"))
    nz, ny, nx = labels.shape
    cyl = containers.cylinder(nx / 2.0, float(nz), centre=(nx / 2.0, nx / 2.0))
    density, g = 2650.0, 9.81
    young = contact_young(bodies, cyl, density=density, unit=args.unit, tolerance=0.01, law="linear")
    kappa = young / (density * g * args.unit)  # spring over weight per voxel volume, per voxel of length
    n, sb, radii = len(bodies), bodies.sphere_body, bodies.radii
    deq = 2.0 * bodies.equivalent_radius
    rel = relax(bodies, cyl, build_poses(bodies, (1.0, 1.0, 1.0)))
    print(f"{n} bodies, E = {young:.3g} Pa; relaxed in {rel.seconds:.0f} s ({rel.iterations} rounds)\n")
    print("| round | L-BFGS iterations | unbalanced force ratio | largest move / d_eq |")
    print("|---|---|---|---|")
    t = rel.poses[:, :3].copy()
    rots = np.stack([quat_to_matrix(q) for q in rel.poses[:, 3:]])
    local = bodies.centers - bodies.centroid[sb]
    skin = float(radii.min())
    h = 0.01 * skin
    t0 = time.perf_counter()
    for k in range(args.rounds):
        offsets = np.einsum("kij,kj->ki", rots[sb], local)
        a, b = _candidates(offsets + t[sb], radii, sb, skin)
        w = np.flatnonzero(cyl.penetration(offsets + t[sb], radii + skin) > 0)
        k_ab = kappa * 2.0 * radii[a] * radii[b] / (radii[a] + radii[b])
        k_w = kappa * radii[w]
        reach = np.zeros(n)
        np.maximum.at(reach, sb, np.linalg.norm(offsets, axis=1))

        def energy(x, forces=False):
            move = x.reshape(n, 6)
            P = offsets + np.cross(move[sb, 3:], offsets) + move[sb, :3]
            grad = np.zeros_like(P)
            e = float(bodies.volume @ move[:, 2])  # gravity, in units of rho g voxel^4
            springs = 0.0
            d = P[a] - P[b]
            dist = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
            over = np.maximum(radii[a] + radii[b] - dist, 0.0)
            e += 0.5 * float(k_ab @ over**2)
            gab = (-k_ab * over / dist)[:, None] * d
            grad += _per_body(a, gab, len(P)) - _per_body(b, gab, len(P))
            springs += float(np.sum(k_ab * over))
            pen = cyl.penetration(P[w], radii[w])
            e += 0.5 * float(k_w @ pen**2)
            hit = pen > 0
            for j in range(3):
                step = np.zeros(3)
                step[j] = h
                slope = (
                    cyl.penetration(P[w][hit] + step, radii[w][hit]) - cyl.penetration(P[w][hit] - step, radii[w][hit])
                ) / (2 * h)
                grad[w[hit], j] += k_w[hit] * pen[hit] * slope
            springs += float(np.sum(k_w * pen))
            g_t = _per_body(sb, grad, n)
            g_t[:, 2] += bodies.volume
            full = np.concatenate([g_t, _per_body(sb, np.cross(offsets, grad), n)], axis=1).ravel()
            if forces:
                return float(np.sum(np.linalg.norm(g_t, axis=1))) / max(springs, 1e-300)
            return e, full

        box = skin / (4.0 * np.sqrt(3.0))
        spin = np.repeat((box / np.maximum(reach, 1e-300))[:, None], 3, 1)
        lo = np.concatenate([t - box, -spin], axis=1).ravel()
        hi = np.concatenate([t + box, spin], axis=1).ravel()
        x0 = np.concatenate([t, np.zeros((n, 3))], axis=1).ravel()
        res = minimize(energy, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)), options={"maxiter": 2000})
        move = res.x.reshape(n, 6)
        largest = float(np.max(np.linalg.norm(move[:, :3] - t, axis=1)) / np.median(deq))
        print(f"| {k + 1} | {res.nit} | {energy(res.x, forces=True):.3g} | {largest:.3f} |", flush=True)
        t = move[:, :3].copy()
        rots = np.einsum("kij,kjl->kil", Rotation.from_rotvec(move[:, 3:]).as_matrix(), rots)
    moved = np.linalg.norm(t - rel.poses[:, :3], axis=1) / deq
    print(
        f"\n{args.rounds} rounds in {time.perf_counter() - t0:.0f} s; move from the relaxed poses / d_eq: median "
        f"{np.median(moved):.3f}, 95th percentile {np.percentile(moved, 95):.3f}"
    )


if __name__ == "__main__":
    main()
