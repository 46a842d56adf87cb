"""Level-set bodies against clumps: each grain's errors, the cost to build them, and the demo's grains settled in YADE.

Reads a finished demo (``make demo``: the refined pack its bodies are built from, and the scan's sample), then
1. per grain of the demo's pack: the level set's volume error, voxel precision and Hausdorff distance over d_eq
   against the grain (`grainforge.bodies.level_set_errors`), beside its clumps of 8, 24 and 40 spheres
   (`clump_errors`), and the seconds each takes to build (one process);
2. ``examples/snow_levelset.toml`` (the demo's scan and settings, a pack generated in a box) run with the
   demo's 24-sphere clumps and with level sets, settled by YADE (2 threads) from the generated arrangement:
   steps, seconds per step, settled, the deepest overlap the check finds, and the settled interior's porosity,
   S2 error and coordination against the generated pack (the scene's summary); ``--nodes`` runs the level sets
   again with other surface node counts (what the default costs and what fewer nodes let through).
Each run alone: run it on an idle machine.

Run:  python benchmarks/levelset.py [OUT] [--grains 120] [--nodes 120] [--scene-out out/snow_levelset]
      [--markdown benchmarks/results/levelset.md]
(OUT: the demo's output folder, ``out/snow`` by default; ``--grains 0`` skips part 1, ``--no-settle`` part 2.)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
SPHERES = (8, 24, 40)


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


def scene_rows(out: Path, nodes) -> list[dict]:
    """Part 2: ``examples/snow_levelset.toml`` run with clumps, with level sets, and with level sets of each node
    count of ``nodes``, into one output folder (the stages before the bodies run once, the rest from each
    variant's cache key); a row per run from its summary."""
    from grainforge.scene import parse_scene, run

    text = (HERE.parent / "examples" / "snow_levelset.toml").read_text()
    variants = [("clumps, 24 spheres", text.replace('kind = "levelset"', 'kind = "clump"')), ("level sets", text)]
    variants += [(f"level sets, {n} nodes", text.replace("# nodes = 3000", f"nodes = {n}")) for n in nodes]
    rows = []
    with tempfile.TemporaryDirectory(prefix="gf-levelset-") as tmp:
        for name, scene_text in variants:
            path = Path(tmp) / "scene.toml"
            path.write_text(scene_text.replace('output = "../out/snow_levelset"', f'output = "{out}"'))
            summary = run(parse_scene(path), progress=True)
            s, b, c = summary["settle"], summary["bodies"], summary["check"]
            rows.append(
                {
                    "bodies": name,
                    "grains": b["count"],
                    "nodes_mean": b.get("levelset_nodes_mean"),
                    "build_seconds": b["seconds"],
                    "steps": s["steps"],
                    "settled": s["settled"],
                    "dt": s["dt"],
                    "engine_seconds": s["engine_seconds"],
                    "ms_per_step": 1e3 * s["engine_seconds"] / max(1, s["steps"]),
                    "max_penetration_over_deq": c["max_penetration_over_deq"],
                    "pairs_over_tolerance": c["pairs_over_tolerance"],
                    "porosity": s["porosity_interior"],
                    "porosity_generated": s["porosity_interior_generated"],
                    "s2": s["s2_max_abs_error"],
                    "coordination": s["coordination"],
                    "coordination_generated": s["coordination_generated"],
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="out/snow")
    p.add_argument("--grains", type=int, default=120, help="grains measured in part 1 (0: none)")
    p.add_argument("--nodes", nargs="*", type=int, default=[], help="also settle level sets of these node counts")
    p.add_argument("--no-settle", action="store_true")
    p.add_argument("--scene-out", default="out/snow_levelset", help="the example scene's output folder")
    p.add_argument("--markdown", default=str(HERE / "results" / "levelset.md"))
    args = p.parse_args(argv)

    from settle_start import _cached

    from grainforge.io.images import read_image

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
        rows = scene_rows(Path(args.scene_out).resolve(), args.nodes)
        lines = [
            f"`examples/snow_levelset.toml` ({rows[0]['grains']} grains generated in a box with the demo's settings, "
            "settled by YADE on 2 threads from the generated arrangement), with clumps and with level sets:\n",
            "| bodies | built in s | steps | settled | dt (s) | engine s | ms per step | deepest overlap / d_eq | "
            "pairs over 0.01 | porosity interior (generated) | S2 error | coordination (generated) |",
            "|" + "---|" * 12,
        ]
        for r in rows:
            lines.append(
                f"| {r['bodies']} | {r['build_seconds']:.0f} | {r['steps']} | {r['settled']} | {r['dt']:.3g} | "
                f"{r['engine_seconds']:.0f} | {r['ms_per_step']:.1f} | {r['max_penetration_over_deq']:.4f} | "
                f"{r['pairs_over_tolerance']} | {r['porosity']:.3f} ({r['porosity_generated']:.3f}) | {r['s2']:.3f} | "
                f"{r['coordination']:.2f} ({r['coordination_generated']:.2f}) |"
            )
        parts += lines
        result["settle"] = rows
    text = "\n".join(parts) + "\n"
    print("\n" + text)
    Path(args.markdown).write_text(text)
    Path(args.markdown).with_suffix(".json").write_text(json.dumps(result, default=float))


if __name__ == "__main__":
    main()
