"""Multi-sphere clumps: grainforge against clump-python (Euclidean, Ferellec-McDowell) and multisphere (MSS).

The same grains for everyone: 50 real grains of the snow scan (evenly spread over the sizes of the grains
of at least 300 voxels) plus a voxelised ellipsoid (12:8:6), a cube (20 voxels) and a needle (30:3:3).
The peers run in their own environment (``benchmarks/.venv-peers``, created on first use with pip) from
the grain's smoothed surface (CLUMP needs an STL) or its voxels (MSS). Every clump is then measured by
grainforge on the grain's voxels: precision 1 - |grain xor clump| / |grain|, Dice, r_min / r_eq. Each
method's clump is first shifted by the best of 27 offsets of 0 or +-0.5 voxel, so that a peer's own
coordinate convention (voxel centres or corners) never costs it precision; grainforge gets the same search.

DEM cost per simulated second: spheres / critical timestep, and the timestep is proportional to the
smallest member radius, so cost = spheres / (r_min / r_eq) (a single sphere of r_eq costs 1).

Run:  python benchmarks/bodies.py [--quick] [--counts 10 20 30 60]
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PEERS_VENV = HERE / ".venv-peers"
PEERS = ["clump-python==0.3.3", "multisphere==1.1.1"]


def peers_python() -> Path:
    py = PEERS_VENV / "bin" / "python"
    if not py.exists():
        print(f"creating {PEERS_VENV} with {' '.join(PEERS)}", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(PEERS_VENV)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", *PEERS], check=True)
    return py


def grains(n_real: int):
    """(name, mask) pairs: real snow grains and three shapes."""
    sys.path.insert(0, str(HERE.parent / "tests"))
    from scipy import ndimage as ndi

    import grainforge.data
    from grainforge.segment import segment

    from shapes import box, ellipsoid

    lab = segment(grainforge.data.snow()).labels
    sizes = np.bincount(lab.ravel())
    objs = ndi.find_objects(lab)
    big = [i for i in np.argsort(sizes[1:]) + 1 if sizes[i] >= 300]
    pick = [big[int(j)] for j in np.linspace(0, len(big) - 1, min(n_real, len(big)))]
    out = [(f"snow{l}", np.pad(lab[objs[l - 1]] == l, 2)) for l in pick]
    out += [("ellipsoid", ellipsoid(12, 8, 6)), ("cube", box(20, 20, 20)), ("needle", ellipsoid(30, 3, 3))]
    return out


def best_aligned(mask, centers, radii):
    """Errors of a clump at the best of 27 half-voxel shifts (by precision)."""
    from grainforge.bodies import Clump, clump_errors, mass_properties

    mp = mass_properties(mask)
    best = None
    for d in itertools.product((-0.5, 0.0, 0.5), repeat=3):
        e = clump_errors(mask, Clump(centers + np.array(d), radii, mp))
        if best is None or e.precision > best.precision:
            best = e
    return best


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="8 real grains, counts 10 and 30")
    p.add_argument("--counts", type=int, nargs="+", default=[10, 20, 30, 60])
    p.add_argument("--real", type=int, default=50)
    args = p.parse_args(argv)
    counts = [10, 30] if args.quick else args.counts
    gs = grains(8 if args.quick else args.real)

    from grainforge.bodies import clump
    from grainforge.descriptors import grain_mesh

    # grainforge
    rows = {}
    for k, (name, m) in enumerate(gs):
        for n in counts:
            t0 = time.perf_counter()
            c = clump(m, spheres=n)
            rows[("grainforge", k, n)] = (c.centers, c.radii, time.perf_counter() - t0)
    # peers, in their own environment
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        payload = {"counts": np.array(counts), "n_grains": len(gs)}
        for k, (_, m) in enumerate(gs):
            v, f = grain_mesh(m, (1.0, 1.0, 1.0))
            payload[f"mask_{k}"], payload[f"verts_{k}"], payload[f"faces_{k}"] = m, v, f[:, ::-1]
        np.savez(Path(tmp) / "in.npz", **payload)
        t0 = time.perf_counter()
        subprocess.run(
            [str(peers_python()), str(HERE / "peers_worker.py"), str(Path(tmp) / "in.npz"), str(Path(tmp) / "out.npz")],
            check=True,
        )
        print(f"peers ran in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        res = np.load(Path(tmp) / "out.npz")
        for method in ("euclid", "fm", "mss"):
            for k in range(len(gs)):
                for n in counts:
                    a = res[f"{method}_{k}_{n}"]
                    rows[(method, k, n)] = (a[:, :3], a[:, 3], float(res[f"seconds_{method}_{k}_{n}"]))

    table = []
    names = {
        "grainforge": "grainforge",
        "euclid": "CLUMP Euclidean",
        "fm": "CLUMP Ferellec-McDowell",
        "mss": "multisphere (MSS)",
    }
    per = {}
    for (method, k, n), (c, r, sec) in rows.items():
        m = gs[k][1]
        if len(r) == 0:
            per[(method, k, n)] = None
            continue
        e = best_aligned(m, c, r)
        per[(method, k, n)] = (e, sec)
    for subset, idx in (
        ("snow", [k for k, g in enumerate(gs) if g[0].startswith("snow")]),
        ("ellipsoid", [len(gs) - 3]),
        ("cube", [len(gs) - 2]),
        ("needle", [len(gs) - 1]),
    ):
        for n in counts:
            for method in names:
                vals = [per[(method, k, n)] for k in idx if per[(method, k, n)] is not None]
                if not vals:
                    continue
                prec = statistics.median(v[0].precision for v in vals)
                dice = statistics.median(v[0].dice for v in vals)
                rmin = statistics.median(v[0].rmin_over_req for v in vals)
                spheres = statistics.median(v[0].spheres for v in vals)
                sec = statistics.median(v[1] for v in vals)
                cost = statistics.median(v[0].spheres / max(v[0].rmin_over_req, 1e-6) for v in vals)
                table.append((subset, n, names[method], spheres, prec, dice, rmin, cost, sec))
    print("| grains | asked | method | spheres | precision | Dice | r_min/r_eq | DEM cost | seconds/grain |")
    print("|---|---|---|---|---|---|---|---|---|")
    for t in table:
        print(
            f"| {t[0]} | {t[1]} | {t[2]} | {t[3]:.0f} | {t[4]:.3f} | {t[5]:.3f} | {t[6]:.3f} | {t[7]:.0f} "
            f"| {t[8]:.3f} |"
        )

    # precision against DEM cost: grainforge's precision mode gives the cheapest clump for a target
    print("\nPrecision target -> cheapest grainforge clump (snow grains, medians):")
    print("| target | reached | spheres | r_min/r_eq | DEM cost |")
    print("|---|---|---|---|---|")
    from grainforge.bodies import clump_errors

    snow = [m for name, m in gs if name.startswith("snow")]
    for target in (0.6, 0.7, 0.8, 0.85, 0.9):
        es = [clump_errors(m, clump(m, spheres=100, precision=target)) for m in snow]
        print(
            f"| {target:.2f} | {statistics.median(e.precision for e in es):.3f} | "
            f"{statistics.median(e.spheres for e in es):.0f} | {statistics.median(e.rmin_over_req for e in es):.3f} | "
            f"{statistics.median(e.spheres / e.rmin_over_req for e in es):.0f} |"
        )
    print(
        f"\n{np.mean([e.precision >= 0.9 for e in es]):.2f} of the grains reach 0.9 "
        "(a grain reaches it or stops at 100 spheres)"
    )

    # throughput: every grain of a generated pack, in parallel
    from skimage.measure import regionprops_table

    import grainforge.data
    from grainforge.bodies import build_bodies
    from grainforge.generate import generate
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment

    sample = from_segmentation(segment(grainforge.data.snow()))
    size = 120 if args.quick else 150
    pack = generate(sample, (size, size, size), rng=1)
    t0 = time.perf_counter()
    regionprops_table(pack.labels, properties=("label", "area", "centroid", "inertia_tensor"))
    base = time.perf_counter() - t0
    t0 = time.perf_counter()
    bodies = build_bodies(pack.labels, spacing=pack.spacing, workers=None)
    sec = time.perf_counter() - t0
    print(
        f"\n{len(bodies)} grains of a {size}^3 pack -> bodies (20 spheres, 600-face meshes, errors) in "
        f"{sec:.1f} s on {os.cpu_count()} CPUs: {1000 * sec / len(bodies):.1f} ms per grain, "
        f"{1000 * sec / len(bodies):.0f} s per 1000 grains; {sec / base:.0f} x regionprops_table on the same labels"
    )


if __name__ == "__main__":
    main()
