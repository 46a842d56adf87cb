"""Multi-sphere clumps: grainforge against clump-python (Euclidean, Ferellec-McDowell) and multisphere (MSS).

The same grains for everyone: 50 real grains of the snow scan (evenly spread over the sizes of the grains
of at least 300 voxels) plus a voxelised ellipsoid (12:8:6), a cube (20 voxels) and a needle (30:3:3).
The peers run in their own environment (``benchmarks/.venv-peers``, created on first use with pip) from
the grain's smoothed surface (CLUMP needs an STL) or its voxels (MSS). Every clump is then measured by
grainforge on the grain's voxels: precision 1 - |grain xor clump| / |grain|, Dice, r_min / r_eq. grainforge's
clump is `build_bodies`' (the greedy cover, then `optimise_clump`); the cover alone is listed beside it. Each
method's clump is first shifted by the best of 27 offsets of 0 or +-0.5 voxel, so that a peer's own
coordinate convention (voxel centres or corners) never costs it precision; grainforge gets the same search.

DEM cost per simulated second: spheres / critical timestep, and the timestep is proportional to the
smallest member radius, so cost = spheres / (r_min / r_eq) (a single sphere of r_eq costs 1).

With ``--meshes``, the mesh table instead: grains given as closed meshes (an ellipsoid 3:2:1, a cube, a rounded
tetrahedron, three bumpy grains and marching-cubes meshes of six snow grains), grainforge's `body_from_mesh`
(greedy cover, then the optimisation; and the greedy cover alone) against CLUMP (Euclidean, Ferellec-McDowell)
and multisphere (MSS) run from the same meshes, each generator under the settings of
``peers_worker.MESH_SETTINGS`` with its best per grain and count kept; every clump scored by
`grainforge.bodies.mesh_clump_errors` against the mesh itself. Writes ``results/mesh_clumps.json`` and
``results/mesh_clumps.png`` (precision against spheres, one line per generator), then times one grain of 30
spheres in-process (median of 5) and ``grainforge clump`` from the shell (median of 3).

Run:  python benchmarks/bodies.py [--quick] [--counts 10 20 30 60]
      python benchmarks/bodies.py --meshes [--quick] [--counts 5 10 20 30 60]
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


def mesh_grains(quick: bool):
    """(group, name, trimesh) of the mesh table."""
    import trimesh

    sys.path.insert(0, str(HERE.parent / "tests"))
    from scipy import ndimage as ndi

    import grainforge.data
    from grainforge.descriptors import grain_mesh
    from grainforge.mesh import decimate
    from grainforge.segment import segment

    from shapes import bumpy_grain

    ell = trimesh.creation.icosphere(3)
    ell.apply_scale((1.5, 1.0, 0.5))
    corners = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / np.sqrt(3)
    ball = trimesh.creation.icosphere(2, radius=0.25)
    tet = trimesh.Trimesh(np.concatenate([ball.vertices + c for c in corners])).convex_hull
    out = [
        ("ellipsoid 3:2:1", "ellipsoid", ell),
        ("cube", "cube", trimesh.creation.box(extents=(1.0, 1.0, 1.0))),
        ("rounded tetrahedron", "tetrahedron", tet),
    ]
    out += [("irregular", f"bumpy{k}", bumpy_grain(k)) for k in range(1 if quick else 3)]
    lab = segment(grainforge.data.snow()).labels
    sizes = np.bincount(lab.ravel())
    objs = ndi.find_objects(lab)
    big = [i for i in np.argsort(sizes[1:]) + 1 if sizes[i] >= 1000]
    for j in np.linspace(0, len(big) - 1, 2 if quick else 6):
        label = big[int(j)]
        v, f = grain_mesh(np.pad(lab[objs[label - 1]] == label, 2), (1.0, 1.0, 1.0))
        m = decimate(trimesh.Trimesh(v[:, ::-1], f), 600)  # (x, y, z), outward
        if m.volume < 0:
            m.invert()
        out.append(("irregular", f"snow{label}", m))
    return out


def mesh_table(counts, quick: bool):
    import json
    import tempfile

    from grainforge.bodies import body_from_mesh, mesh_clump_errors

    grains = mesh_grains(quick)
    per = {}  # (method, grain index, count) -> (errors, seconds)
    for k, (_, name, mesh) in enumerate(grains):
        for n in counts:
            for method, iters in (("grainforge", 50), ("grainforge greedy", 0)):
                t0 = time.perf_counter()
                b = body_from_mesh(mesh, spheres=n, iterations=iters)
                per[(method, k, n)] = (b.errors, time.perf_counter() - t0)
        print(f"grainforge: {name}", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        payload = {"counts": np.array(counts), "n_grains": len(grains)}
        for k, (_, _, mesh) in enumerate(grains):
            payload[f"verts_{k}"], payload[f"faces_{k}"] = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        np.savez(Path(tmp) / "in.npz", **payload)
        t0 = time.perf_counter()
        subprocess.run(
            [str(peers_python()), str(HERE / "peers_worker.py"), "--meshes", f"{tmp}/in.npz", f"{tmp}/out.npz"],
            check=True,
        )
        print(f"peers ran in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        res = dict(np.load(Path(tmp) / "out.npz"))
    settings = sorted({key.split("_")[0] for key in res if not key.startswith("seconds_")})
    chosen = {}
    for method in ("euclid", "fm", "mss"):
        for k, (_, _, mesh) in enumerate(grains):
            for n in counts:
                best = None
                for st in (x for x in settings if x.startswith(method + ":")):
                    a = res[f"{st}_{k}_{n}"]
                    if len(a) == 0:
                        continue
                    e = mesh_clump_errors(mesh, a[:, :3], a[:, 3])
                    if best is None or e["precision"] > best[0]["precision"]:
                        best = (e, float(res[f"seconds_{st}_{k}_{n}"]), st)
                if best is not None:
                    per[(method, k, n)] = best[:2]
                    chosen[(method, k, n)] = best[2]
    names = {
        "grainforge": "grainforge",
        "grainforge greedy": "grainforge, greedy cover only",
        "euclid": "CLUMP Euclidean",
        "fm": "CLUMP Ferellec-McDowell",
        "mss": "multisphere (MSS)",
    }
    groups = {}
    for k, (g, _, _) in enumerate(grains):
        groups.setdefault(g, []).append(k)
    rows = []
    for g, idx in groups.items():
        for n in counts:
            for method in names:
                vals = [per[(method, k, n)] for k in idx if (method, k, n) in per]
                if not vals:
                    continue

                def med(key, vals=vals):
                    return float(statistics.median(v[0][key] for v in vals))

                rows.append(
                    {
                        "grains": g,
                        "asked": n,
                        "method": names[method],
                        "n_grains": len(vals),
                        "spheres": med("spheres"),
                        "precision": med("precision"),
                        "precision_min": float(min(v[0]["precision"] for v in vals)),
                        "dice": med("dice"),
                        "volume_error": med("volume_error"),
                        "inertia_error": med("inertia_error"),
                        "hausdorff_over_deq": med("hausdorff_over_deq"),
                        "rmin_over_req": med("rmin_over_req"),
                        "seconds": float(statistics.median(v[1] for v in vals)),
                    }
                )
    print(
        "| grains | asked | method | spheres | precision (median, lowest) | Dice | volume error | inertia error | "
        "Hausdorff / d_eq | r_min / r_eq | seconds / grain |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['grains']} | {r['asked']} | {r['method']} | {r['spheres']:.0f} | {r['precision']:.3f}, "
            f"{r['precision_min']:.3f} | {r['dice']:.3f} | {r['volume_error']:.3f} | {r['inertia_error']:.3f} | "
            f"{r['hausdorff_over_deq']:.3f} | {r['rmin_over_req']:.3f} | {r['seconds']:.2f} |"
        )
    picks = {}
    for (method, _, _), st in chosen.items():
        picks.setdefault(method, {}).setdefault(st, 0)
        picks[method][st] += 1
    print(f"\npeers' settings kept (best per grain and count): {picks}")

    # one grain, 30 spheres: in-process and from the shell
    from grainforge.bodies import body_from_mesh as bfm

    grain = grains[3][2]
    bfm(grain, spheres=30)
    inproc = statistics.median(_timed(lambda: bfm(grain, spheres=30)) for _ in range(5))
    with tempfile.TemporaryDirectory() as tmp:
        stl = Path(tmp) / "grain.stl"
        grain.export(stl)
        exe = Path(sys.executable).with_name("grainforge")
        shell = statistics.median(
            _timed(
                lambda: subprocess.run(
                    [str(exe), "clump", str(stl), "--spheres", "30"], check=True, capture_output=True
                )
            )
            for _ in range(3)
        )
    print(
        f"one grain ({grains[3][1]}, {len(grain.faces)} faces), 30 spheres: in-process {inproc:.2f} s (median of 5), "
        f"grainforge clump from the shell {shell:.2f} s (median of 3)"
    )

    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / "mesh_clumps.json").write_text(
        json.dumps({"rows": rows, "one_grain_seconds": {"in_process": inproc, "shell": shell}}, indent=1)
    )
    _plot_mesh_table(rows, counts, out / "mesh_clumps.png")
    print(f"wrote {out / 'mesh_clumps.json'} and {out / 'mesh_clumps.png'}")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _plot_mesh_table(rows, counts, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(dict.fromkeys(r["grains"] for r in rows))
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.8), sharey=True)
    for ax, g in zip(np.atleast_1d(axes), groups):
        for method in dict.fromkeys(r["method"] for r in rows):
            pts = sorted((r["asked"], r["precision"]) for r in rows if r["grains"] == g and r["method"] == method)
            if pts:
                ax.plot(*zip(*pts), marker="o", label=method, lw=2.2 if method == "grainforge" else 1.2)
        ax.set_title(g)
        ax.set_xlabel("spheres asked")
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(counts, [str(c) for c in counts])
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("precision against the mesh (median)")
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="8 real grains, counts 10 and 30")
    p.add_argument("--counts", type=int, nargs="+", default=None)
    p.add_argument("--real", type=int, default=50)
    p.add_argument("--meshes", action="store_true", help="the mesh table (grains given as closed meshes)")
    args = p.parse_args(argv)
    if args.meshes:
        mesh_table(args.counts or ([10, 30] if args.quick else [5, 10, 20, 30, 60]), args.quick)
        return
    args.counts = args.counts or [10, 20, 30, 60]
    counts = [10, 30] if args.quick else args.counts
    gs = grains(8 if args.quick else args.real)

    from grainforge.bodies import clump, optimise_clump
    from grainforge.descriptors import grain_mesh

    # grainforge: the greedy cover, then the fit (build_bodies' default); the cover alone beside it
    rows = {}
    for k, (name, m) in enumerate(gs):
        for n in counts:
            t0 = time.perf_counter()
            c = clump(m, spheres=n)
            t1 = time.perf_counter()
            f = optimise_clump(c, m)
            rows[("grainforge", k, n)] = (f.centers, f.radii, time.perf_counter() - t0)
            rows[("greedy", k, n)] = (c.centers, c.radii, t1 - t0)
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
        "greedy": "greedy cover only",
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
    print("\nPrecision target -> cheapest grainforge clump, fitted (snow grains, medians):")
    print("| target | reached | spheres | r_min/r_eq | DEM cost |")
    print("|---|---|---|---|---|")
    from grainforge.bodies import clump_errors

    snow = [m for name, m in gs if name.startswith("snow")]
    for target in (0.6, 0.7, 0.8, 0.85, 0.9):
        es = [clump_errors(m, optimise_clump(clump(m, spheres=100, precision=target), m)) for m in snow]
        print(
            f"| {target:.2f} | {statistics.median(e.precision for e in es):.3f} | "
            f"{statistics.median(e.spheres for e in es):.0f} | {statistics.median(e.rmin_over_req for e in es):.3f} | "
            f"{statistics.median(e.spheres / e.rmin_over_req for e in es):.0f} |"
        )
    print(
        f"\n{np.mean([e.precision >= 0.9 for e in es]):.2f} of the grains reach 0.9 "
        "(the cover reaches it or stops at 100 spheres; then the fit)"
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
