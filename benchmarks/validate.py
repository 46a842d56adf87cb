"""Validation ensemble: N realizations of a 3000-grain pack from the snow scan against the scan itself.

Per realization (a seed): generate in the 240 x 260 x 260 cylinder (defaults), then porosity, largest S2
difference, KS of every shape descriptor (grains away from the wall against the scan's); find the
defects and refine them as the demo does (`grainforge.mismatch`, `grainforge.refine`), then the KS
distances and the defective share after refinement; and permeability along z, y, x of the refined pack
(`grainforge.flow`, the largest box inside the cylinder; the pack bodies are built from). Printed: one
row per realization, then per metric the scan's value, the packs' mean and spread, the target and
whether the mean meets it; and for scale the spread of the scan's own 8 corner sub-volumes of 64^3
(porosity, k) and the KS distance between the scan's two halves (the refinement issue's KS floor).

Run:  python benchmarks/validate.py [--n 50] [--quick] [--no-refine] [--json out.json] [--jobs 2] [--tables DIR]

With ``--json``, each realization's row is written as it ends and a run started again with the same file
goes on with the seeds it lacks. With ``--jobs 2`` two realizations run at once, each measuring and refining
in one process: more realizations an hour, but the refine / generate ratio is then that of one process.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from generate import _sample, _table

SHAPES = ("volume", "sphericity", "elongation", "flatness", "convexity")


def _extents(labels):
    """Bounding-box extent (voxels per axis) of each grain, in label order."""
    from scipy import ndimage as ndi

    return np.array([[s.stop - s.start for s in sl] for sl in ndi.find_objects(labels) if sl is not None])


def _save_tables(path, tables):
    """The realization's grain tables (``gen_*``, ``ref_*`` columns, ``*_extent``), written atomically."""
    arrays = {}
    for key, (table, labels) in tables.items():
        arrays.update({f"{key}_{c}": v for c, v in table.columns.items()})
        arrays[f"{key}_extent"] = _extents(labels)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def realization(sample, shape, seed, unit, refined=True, workers=None, tables_dir=None, refill=False):
    from grainforge.flow import inscribed_box, permeability
    from grainforge.generate import cylinder_mask, generate, with_labels
    from grainforge.metrics import pack_errors
    from grainforge.mismatch import find_defects
    from grainforge.refine import refine

    t0 = time.perf_counter()
    pack = generate(sample, cylinder_mask(shape), rng=seed, refill=refill)
    t_gen = time.perf_counter() - t0
    from grainforge.descriptors import describe

    table = describe(pack.labels, spacing=pack.spacing, workers=workers)
    e = pack_errors(sample, pack, table=table)
    gen_labels = pack.labels
    row = {
        "seed": seed,
        "grains": pack.n_grains,
        "generate_s": t_gen,
        "porosity": e["porosity"],
        "s2_err": e["s2_max_abs_error"],
    }
    row.update({f"ks_{n}": e["ks"][n] for n in SHAPES})
    if refined:
        before = find_defects(sample, pack, table=table, workers=workers)
        res = refine(sample, pack, before, rng=seed, workers=workers)
        pack = with_labels(pack, res.labels)
        after = find_defects(sample, pack, workers=workers, known=(before, res.unchanged))
        row.update(
            {
                "refine_s": res.seconds,
                "refine_over_generate": res.seconds / t_gen,
                "defective_before": before.summary()["defective"],
                "defective_after": after.summary()["defective"],
                "grains_refined": int(res.labels.max()),
            }
        )
        row.update({f"ks_after_{n}": after.ks[n] for n in SHAPES})
    if tables_dir:
        keep = {"gen": (table, gen_labels)}
        if refined:
            keep["ref"] = (after.table, pack.labels)
        _save_tables(os.path.join(tables_dir, f"seed_{seed}.npz"), keep)
    box = inscribed_box(pack.mask)
    k = permeability(pack.labels[box] == 0, spacing=np.asarray(pack.spacing) * unit)
    row["flow_s"] = k.seconds
    row.update({f"k_{a}": v for a, v in k.k.items()})
    return row


def main(argv=None):
    from grainforge.flow import permeability, subvolume_spread

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=50, help="realizations (seeds 1..n)")
    p.add_argument("--quick", action="store_true", help="a 120 x 140 x 140 cylinder, 2 realizations")
    p.add_argument("--unit", type=float, default=1e-3, help="metres per voxel (the demo's 1 mm)")
    p.add_argument("--no-refine", action="store_true", help="the generated packs only (no mismatch, refine)")
    p.add_argument(
        "--refill",
        action="store_true",
        help="generate with refill=True (more re-simulated grains, pores "
        "refilled to the scan's porosity); keep its rows in a --json file of their own",
    )
    p.add_argument(
        "--json",
        help="write every row (as each realization ends) and the summary here; the seeds "
        "already in it are not run again, so a stopped run goes on where it was",
    )
    p.add_argument(
        "--jobs", type=int, default=1, help="realizations at once, in processes (each then measures in one process)"
    )
    p.add_argument(
        "--tables",
        help="a folder where each realization's grain tables (generated and refined, with "
        "bounding-box extents) are saved as seed_N.npz, to measure them again later",
    )
    args = p.parse_args(argv)
    if args.tables:
        os.makedirs(args.tables, exist_ok=True)
    shape = (120, 140, 140) if args.quick else (240, 260, 260)
    n = 2 if args.quick else args.n

    from grainforge.metrics import ks_between_halves

    sample = _sample()
    halves = ks_between_halves(sample.table, SHAPES, rows=sample.distribution_rows)
    refined = not args.no_refine
    pore = sample.labels == 0
    sp = np.asarray(sample.spacing) * args.unit
    k_scan = permeability(pore, spacing=sp)
    sub = subvolume_spread(pore, 64, spacing=sp)
    ends = [(0, n - 64) for n in pore.shape]  # the same 8 corner sub-volumes as subvolume_spread's
    sub_por = [
        float(pore[a : a + 64, b : b + 64, c : c + 64].mean()) for a in ends[0] for b in ends[1] for c in ends[2]
    ]
    print(f"scan: porosity {pore.mean():.4f}, k (m^2) " + ", ".join(f"{a} {v:.3g}" for a, v in k_scan.k.items()))
    print(
        "scan's 8 sub-volumes of 64^3: porosity std %.4f; k cv %s"
        % (np.std(sub_por, ddof=1), ", ".join(f"{a} {v['cv']:.3f}" for a, v in sub.items()))
    )
    print("KS between the scan's two halves: " + ", ".join(f"{k} {v:.3f}" for k, v in halves.items()) + "\n")

    rows = []
    if args.json and os.path.exists(args.json):
        with open(args.json) as f:
            rows = [r for r in json.load(f)["rows"] if r["seed"] <= n and ("refine_s" in r) == refined]
        print(f"{len(rows)} realizations read from {args.json}")
    todo = sorted(set(range(1, n + 1)) - {r["seed"] for r in rows})

    def done(r):
        rows.append(r)
        extra = (
            f", refine {r['refine_s']:.0f} s, defective {r['defective_before']:.3f} -> {r['defective_after']:.3f}"
            if refined
            else ""
        )
        print(
            f"seed {r['seed']}: {r['grains']} grains, generate {r['generate_s']:.0f} s{extra}, "
            f"flow {r['flow_s']:.0f} s",
            flush=True,
        )
        if args.json:
            _write(args.json, {"rows": sorted(rows, key=lambda x: x["seed"])})

    if args.jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawned, not forked: this process has run PoreSpy and OpenPNM (their threads and locks), and a
        # forked realization hung on a lock copied from them
        with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [
                pool.submit(realization, sample, shape, seed, args.unit, refined, 1, args.tables, args.refill)
                for seed in todo
            ]
            for fut in as_completed(futures):
                done(fut.result())
    else:
        for seed in todo:
            done(realization(sample, shape, seed, args.unit, refined, tables_dir=args.tables, refill=args.refill))
    rows.sort(key=lambda x: x["seed"])
    print(f"\n## {n} realizations in a {shape} cylinder\n")
    cols = ["seed", "grains", "generate_s", "flow_s", "porosity", "s2_err", "ks_volume", "ks_sphericity"]
    if refined:
        cols += ["refine_s", "defective_before", "defective_after", "ks_after_volume", "ks_after_sphericity"]
    cols += ["k_z", "k_y", "k_x"]
    _table(rows, cols)

    scan_por = float(pore.mean())
    summary = []

    def add(metric, scan, values, target, met):
        v = np.asarray(values, float)
        summary.append(
            {
                "metric": metric,
                "scan": scan,
                "packs_mean": float(v.mean()),
                "packs_std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
                "target": target,
                "met": "-" if target == "(none)" else "yes" if met(v.mean()) else "NO",
            }
        )

    add("porosity", scan_por, [r["porosity"] for r in rows], "within 0.02", lambda m: abs(m - scan_por) <= 0.02)
    add("s2_max_abs_error", 0.0, [r["s2_err"] for r in rows], "<= 0.02", lambda m: m <= 0.02)
    for name in SHAPES:
        target = "< 0.1" if name in ("volume", "sphericity") else "(none)"
        add(f"ks_{name} (generated)", 0.0, [r[f"ks_{name}"] for r in rows], target, lambda m: m < 0.1)
    if refined:
        for name in SHAPES:
            floor = max(0.05, halves[name])
            add(
                f"ks_{name} (refined)",
                0.0,
                [r[f"ks_after_{name}"] for r in rows],
                f"< {floor:.3f}",
                lambda m, floor=floor: m < floor,
            )
        add("defective share (refined)", 0.0, [r["defective_after"] for r in rows], "<= 0.01", lambda m: m <= 0.01)
        add("refine / generate seconds", 0.0, [r["refine_over_generate"] for r in rows], "<= 0.3", lambda m: m <= 0.3)
    for a in ("z", "y", "x"):
        tol = max(0.15, sub[a]["cv"])
        add(
            f"k_{a} (m^2)",
            k_scan.k[a],
            [r[f"k_{a}"] for r in rows],
            f"within {tol:.0%}",
            lambda m, a=a, tol=tol: abs(m / k_scan.k[a] - 1) <= tol,
        )
    print("\n## the ensemble against the scan\n")
    _table(summary, ["metric", "scan", "packs_mean", "packs_std", "target", "met"])
    if args.json:
        _write(
            args.json,
            {"rows": rows, "summary": summary, "scan_k": k_scan.k, "scan_subvolumes": sub, "scan_ks_halves": halves},
        )


def _write(path, data):
    """JSON, atomically (a run stopped while writing keeps the rows it had)."""
    tmp = f"{path}.partial"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


if __name__ == "__main__":
    main()
