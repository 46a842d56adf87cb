"""Runs inside the peers' own environment (benchmarks/.venv-peers): clump-python (CLUMP: Euclidean,
Ferellec-McDowell) and multisphere (MSS) on the grains grainforge hands over; no grainforge import.

Usage: python peers_worker.py IN.npz OUT.npz
IN holds per grain ``mask_K`` (bool, voxel units), ``verts_K``, ``faces_K`` (its smoothed surface in the
same index coordinates) and ``counts`` (sphere counts asked). OUT holds ``METHOD_K_N`` arrays of
x y z r rows (index coordinates) and ``seconds_METHOD_K_N``.
"""

import contextlib
import io
import os
import sys
import tempfile
import time

import numpy as np


def run(inp, outp):
    import trimesh
    from CLUMP.GenerateClump_Euclidean_3D import GenerateClump_Euclidean_3D
    from CLUMP.GenerateClump_Ferellec_McDowell import GenerateClump_Ferellec_McDowell
    from multisphere import VoxelGrid, multisphere_from_voxels

    data = np.load(inp)
    counts = [int(n) for n in data["counts"]]
    n_grains = int(data["n_grains"])
    out = {}
    tmp = tempfile.mkdtemp()
    for k in range(n_grains):
        mask = data[f"mask_{k}"]
        mesh = trimesh.Trimesh(data[f"verts_{k}"], data[f"faces_{k}"], process=False)
        stl = os.path.join(tmp, f"g{k}.stl")
        mesh.export(stl)
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        aabb_centre = (lo + hi) / 2
        r_eq = (3 * mask.sum() / (4 * np.pi)) ** (1 / 3)
        for n in counts:
            quiet = io.StringIO()
            # Euclidean: voxel size half of the scan's (div twice the shortest extent), overlap 0.5 (its examples)
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(quiet):
                _, c = GenerateClump_Euclidean_3D(stl, n, 0.0, max(10, int(2 * (hi - lo).min())), 0.5)
            sec = time.perf_counter() - t0
            pos = np.asarray(c.positions, float).reshape(-1, 3) + aabb_centre
            out[f"euclid_{k}_{n}"] = np.column_stack([pos, np.asarray(c.radii, float).ravel()])
            out[f"seconds_euclid_{k}_{n}"] = sec
            # Ferellec-McDowell: one sphere per chosen surface vertex, pmax = n / vertices; rmin small
            # and rstep a tenth of a voxel (its examples use a fine step)
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(quiet):
                _, c = GenerateClump_Ferellec_McDowell(stl, 0.0, 0.01 * r_eq, 0.1, n / len(mesh.vertices), seed=5)
            sec = time.perf_counter() - t0
            out[f"fm_{k}_{n}"] = np.column_stack(
                [np.asarray(c.positions, float).reshape(-1, 3), np.asarray(c.radii, float).ravel()]
            )
            out[f"seconds_fm_{k}_{n}"] = sec
            # MSS from the voxels directly
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(quiet):
                sp = multisphere_from_voxels(VoxelGrid(mask.astype(bool), voxel_size=1.0), max_spheres=n)
            sec = time.perf_counter() - t0
            out[f"mss_{k}_{n}"] = np.column_stack(
                [np.asarray(sp.centers, float).reshape(-1, 3), np.asarray(sp.radii, float).ravel()]
            )
            out[f"seconds_mss_{k}_{n}"] = sec
        print(f"grain {k + 1}/{n_grains}", file=sys.stderr, flush=True)
    np.savez(outp, **out)


if __name__ == "__main__":
    run(sys.argv[1], sys.argv[2])
