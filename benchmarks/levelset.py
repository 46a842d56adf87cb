"""Level-set bodies against clumps: each grain's errors, the cost to build them, and the demo's grains settled in YADE.

Reads a finished demo (``make demo``: the refined pack its bodies are built from, and the scan's sample), then
1. per grain of the demo's pack: the level set's volume error, voxel precision and Hausdorff distance over d_eq
   against the grain (`grainforge.bodies.level_set_errors`), beside its clumps of 8, 24 and 40 spheres
   (`clump_errors`), and the seconds each takes to build (one process);
2. the demo's grains settled in YADE (2 threads) from their generated arrangement in a box of walls that holds
   the demo's cylinder, as level sets and as the demo's 24-sphere clumps: steps, seconds per step, settled, the
   deepest overlap the check finds, and the settled interior's porosity, S2 error and coordination against the
   generated pack (`grainforge.settle.measure_settled`); ``--nodes`` settles the level sets again with other
   surface node counts (what the default costs and what fewer nodes let through).
Each run alone: run it on an idle machine.

Run:  python benchmarks/levelset.py [OUT] [--grains 120] [--nodes 100 400] [--max-steps 150000]
      [--markdown benchmarks/results/levelset.md]
(OUT: the demo's output folder, ``out/snow`` by default; ``--grains 0`` skips part 1, ``--no-settle`` part 2.)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
SPHERES = (8, 24, 40)
UNIT = 1e-3  # metres per voxel, as the demo


def grain_errors(labels, n: int, rng) -> list[dict]:
    """Part 1: ``n`` grains of ``labels`` drawn at random, each as a level set and as clumps."""
    from scipy import ndimage as ndi

    from grainforge.bodies import clump as make_clump
    from grainforge.bodies import clump_errors, level_set, level_set_errors, optimise_clump

    objects = ndi.find_objects(labels)
    ids = [i + 1 for i, sl in enumerate(objects) if sl is not None and np.count_nonzero(labels[sl] == i + 1) >= 32]
    rows = []
    for lab in rng.choice(ids, size=min(n, len(ids)), replace=False):
        mask = labels[objects[lab - 1]] == lab
        t0 = time.perf_counter()
        ls = level_set(mask, spacing=1.0)
        t_ls = time.perf_counter() - t0
        e = level_set_errors(mask, ls, spacing=1.0)
        row = {"label": int(lab), "voxels": int(mask.sum()), "ls_seconds": t_ls, "ls_nodes": ls.nodes}
        row.update({f"ls_{k}": e[k] for k in ("volume_error", "precision", "hausdorff_over_deq", "grid_points")})
        for k in SPHERES:
            t0 = time.perf_counter()
            c = optimise_clump(make_clump(mask, spacing=1.0, spheres=k, min_radius=0.3), mask, spacing=1.0)
            t_c = time.perf_counter() - t0
            ce = clump_errors(mask, c, spacing=1.0)
            row.update(
                {
                    f"c{k}_seconds": t_c,
                    f"c{k}_volume_error": ce.volume_error,
                    f"c{k}_precision": ce.precision,
                    f"c{k}_hausdorff_over_deq": ce.hausdorff_over_deq,
                }
            )
        rows.append(row)
    return rows


def error_table(rows) -> str:
    def col(key, q=50):
        return np.percentile([r[key] for r in rows], q)

    lines = [
        "| body | volume error (median / max) | precision (median / 5th pct) | Hausdorff / d_eq (median) | "
        "seconds to build (median) |",
        "|---|---|---|---|---|",
        f"| level set (grid d_eq/16, {col('ls_nodes'):.0f} nodes median) | {col('ls_volume_error'):.4f} / "
        f"{col('ls_volume_error', 100):.4f} | {col('ls_precision'):.4f} / {col('ls_precision', 5):.4f} | "
        f"{col('ls_hausdorff_over_deq'):.3f} | {col('ls_seconds'):.3f} |",
    ]
    for k in SPHERES:
        lines.append(
            f"| clump of {k} spheres | {col(f'c{k}_volume_error'):.4f} / {col(f'c{k}_volume_error', 100):.4f} | "
            f"{col(f'c{k}_precision'):.4f} / {col(f'c{k}_precision', 5):.4f} | "
            f"{col(f'c{k}_hausdorff_over_deq'):.3f} | {col(f'c{k}_seconds'):.3f} |"
        )
    return "\n".join(lines)


def settle_row(label, bodies, box, labels, scan, max_steps, tmp) -> dict:
    from grainforge.bodies import moved
    from grainforge.check import check
    from grainforge.engines import Material
    from grainforge.settle import measure_settled, settle

    spacing = (1.0, 1.0, 1.0)
    t0 = time.perf_counter()
    res = settle(
        bodies, box, workdir=tmp, engine="yade", start="generated", unit=UNIT, material=Material(young=1.3e7),
        max_steps=max_steps, check_every=2000, threads=2, spacing=spacing, progress=True,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    packed = measure_settled(res, bodies, box, labels, spacing, scan=scan)
    c = check(moved(bodies, np.nan_to_num(res.poses)), box, tolerance=0.01)
    m = packed.measures
    return {
        "bodies": label,
        "steps": int(res.steps),
        "settled": bool(res.settled),
        "seconds": round(wall, 1),
        "engine_seconds": round(res.seconds, 1),
        "ms_per_step": 1e3 * res.seconds / max(res.steps, 1),
        "relax_seconds": (res.relaxation.seconds if res.relaxation is not None else 0.0),
        "max_penetration_over_deq": c.max_penetration_over_deq,
        "pairs_over_tolerance": c.pairs_over_tolerance,
        "porosity": m["porosity_interior"],
        "porosity_generated": m.get("porosity_interior_generated"),
        "s2": m.get("s2_max_abs_error"),
        "coordination": m.get("coordination"),
        "coordination_generated": m.get("coordination_generated"),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="out/snow")
    p.add_argument("--grains", type=int, default=120, help="grains measured in part 1 (0: none)")
    p.add_argument("--nodes", nargs="*", type=int, default=[], help="also settle level sets of these node counts")
    p.add_argument("--no-settle", action="store_true")
    p.add_argument("--max-steps", type=int, default=150000)
    p.add_argument("--markdown", default=str(HERE / "results" / "levelset.md"))
    args = p.parse_args(argv)

    from settle_start import _cached

    from grainforge import containers
    from grainforge.bodies import BodySet, build_bodies
    from grainforge.io.images import read_image
    from grainforge.sample import Sample

    out = Path(args.out)
    labels = read_image(_cached(out, "refine", "refined_labels.tif")).data
    command = f"`python benchmarks/levelset.py {' '.join(argv if argv is not None else sys.argv[1:])}`"
    parts = [f"{date.today().isoformat()}. {command}; the demo's refined pack ({labels.max()} labels).\n"]
    result: dict = {}
    if args.grains:
        rows = grain_errors(labels, args.grains, np.random.default_rng(0))
        table = error_table(rows)
        print(table, flush=True)
        parts += [f"Per grain, {len(rows)} grains drawn at random (seed 0):\n", table, ""]
        result["grains"] = rows
    if not args.no_settle:
        clumps = BodySet.load(_cached(out, "bodies", "bodies.npz"))
        scan = Sample.load(_cached(out, "segment", "sample.npz"))
        t0 = time.perf_counter()
        ls = build_bodies(labels, spacing=1.0, kind="levelset", spheres=24, mesh_faces=300, min_voxels=8, progress=True)
        build_seconds = time.perf_counter() - t0
        nz, ny, nx = labels.shape
        box = containers.box(float(nx), float(ny), float(nz))  # holds the demo's cylinder, its corners free
        runs = [("clumps, 24 spheres (the demo's)", clumps), (f"level sets ({ls.ls_nodes.mean():.0f} nodes mean)", ls)]
        for n in args.nodes:
            runs.append((f"level sets ({n} nodes)", replace(ls, ls_nodes=np.full(len(ls), n))))
        rows = []
        for name, bodies in runs:
            with tempfile.TemporaryDirectory(prefix="gf-levelset-") as tmp:
                row = settle_row(name, bodies, box, labels, scan, args.max_steps, tmp)
            rows.append(row)
            print(json.dumps(row), flush=True)
        lines = [
            f"The demo's {len(ls)} grains in a {nx} x {ny} x {nz} box of walls, YADE on 2 threads from the generated "
            f"arrangement (level sets built in {build_seconds:.0f} s on {2} processes, clumps included):\n",
            "| bodies | steps | settled | seconds | ms per step | deepest overlap / d_eq | pairs over 0.01 | "
            "porosity interior (generated) | S2 error | coordination (generated) |",
            "|" + "---|" * 10,
        ]
        for r in rows:
            lines.append(
                f"| {r['bodies']} | {r['steps']} | {r['settled']} | {r['engine_seconds']} | {r['ms_per_step']:.2f} | "
                f"{r['max_penetration_over_deq']:.4f} | {r['pairs_over_tolerance']} | {r['porosity']:.3f} "
                f"({r['porosity_generated']:.3f}) | {r['s2']:.3f} | {r['coordination']:.2f} "
                f"({r['coordination_generated']:.2f}) |"
            )
        parts += lines
        result["settle"] = {"rows": rows, "build_seconds": build_seconds}
    text = "\n".join(parts) + "\n"
    print("\n" + text)
    Path(args.markdown).write_text(text)
    Path(args.markdown).with_suffix(".json").write_text(json.dumps(result, default=float))


if __name__ == "__main__":
    main()
