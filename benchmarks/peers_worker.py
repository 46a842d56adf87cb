"""Runs inside the peers' own environment (benchmarks/.venv-peers): clump-python (CLUMP: Euclidean,
Ferellec-McDowell) and multisphere (MSS) on the grains grainforge hands over; no grainforge import.

Usage: python peers_worker.py IN.npz OUT.npz
       python peers_worker.py --meshes IN.npz OUT.npz
IN holds per grain ``mask_K`` (bool, voxel units), ``verts_K``, ``faces_K`` (its smoothed surface in the
same index coordinates) and ``counts`` (sphere counts asked). OUT holds ``METHOD_K_N`` arrays of
x y z r rows (index coordinates) and ``seconds_METHOD_K_N``.
With ``--meshes`` IN holds only ``verts_K``, ``faces_K`` (a closed grain mesh, its own units) and ``counts``;
every generator runs from the mesh under each of its settings (`MESH_SETTINGS`), and OUT holds
``METHOD:SETTING_K_N`` rows in the mesh's frame and their seconds.
"""

import contextlib
import io
import os
import sys
import tempfile
import time

import numpy as np


def _load(inp):
    """(the arrays, the sphere counts asked, the number of grains) of an IN file."""
    data = np.load(inp)
    return data, [int(n) for n in data["counts"]], int(data["n_grains"])


def run(inp, outp):
    import trimesh
    from CLUMP.GenerateClump_Euclidean_3D import GenerateClump_Euclidean_3D
    from CLUMP.GenerateClump_Ferellec_McDowell import GenerateClump_Ferellec_McDowell
    from multisphere import VoxelGrid, multisphere_from_voxels

    data, counts, n_grains = _load(inp)
    out, tmp = {}, tempfile.mkdtemp()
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


#: the settings each generator runs under from a mesh (the benchmark keeps each one's best per grain and count)
MESH_SETTINGS = {
    "euclid": [{"div": 50, "overlap": 0.3}, {"div": 50, "overlap": 0.6}],
    # rstep over r_eq; rmin 0.01 r_eq, dmin 0, pmax = n / vertices of the subdivided mesh
    "fm": [{"rstep": 0.01}, {"rstep": 0.03}],
    "mss": [{"div": 50}, {"div": 80}],
}


def run_meshes(inp, outp):
    import trimesh
    from CLUMP.GenerateClump_Euclidean_3D import GenerateClump_Euclidean_3D
    from CLUMP.GenerateClump_Ferellec_McDowell import GenerateClump_Ferellec_McDowell
    from multisphere import multisphere_from_mesh

    data, counts, n_grains = _load(inp)
    out, tmp = {}, tempfile.mkdtemp()
    for k in range(n_grains):
        mesh = trimesh.Trimesh(data[f"verts_{k}"], data[f"faces_{k}"], process=False)
        stl = os.path.join(tmp, f"g{k}.stl")
        mesh.export(stl)
        aabb_centre = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2  # CLUMP Euclidean's origin
        # Ferellec-McDowell puts one sphere on each chosen surface vertex: give it a mesh of at least 2000
        # vertices (the same surface, faces split), so that a coarse mesh (a cube's 8 corners) is not its limit
        dense = mesh.copy()
        while len(dense.vertices) < 2000:
            dense = dense.subdivide()
        fm_stl = os.path.join(tmp, f"g{k}_dense.stl")
        dense.export(fm_stl)
        r_eq = (3 * mesh.volume / (4 * np.pi)) ** (1 / 3)
        for n in counts:
            for method, settings in MESH_SETTINGS.items():
                for j, st in enumerate(settings):
                    quiet = io.StringIO()
                    t0 = time.perf_counter()
                    with contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
                        if method == "euclid":
                            _, c = GenerateClump_Euclidean_3D(stl, n, 0.0, st["div"], st["overlap"])
                            pos, rad = np.asarray(c.positions, float).reshape(-1, 3) + aabb_centre, c.radii
                        elif method == "fm":
                            _, c = GenerateClump_Ferellec_McDowell(
                                fm_stl, 0.0, 0.01 * r_eq, st["rstep"] * r_eq, min(1.0, n / len(dense.vertices)), seed=5
                            )
                            pos, rad = np.asarray(c.positions, float).reshape(-1, 3), c.radii
                        else:
                            sp = multisphere_from_mesh(mesh, div=st["div"], max_spheres=n)
                            pos, rad = np.asarray(sp.centers, float).reshape(-1, 3), sp.radii
                    sec = time.perf_counter() - t0
                    out[f"{method}:{j}_{k}_{n}"] = np.column_stack([pos, np.asarray(rad, float).ravel()])
                    out[f"seconds_{method}:{j}_{k}_{n}"] = sec
        print(f"mesh {k + 1}/{n_grains}", file=sys.stderr, flush=True)
    np.savez(outp, **out)


if __name__ == "__main__":
    if sys.argv[1] == "--meshes":
        run_meshes(sys.argv[2], sys.argv[3])
    else:
        run(sys.argv[1], sys.argv[2])
