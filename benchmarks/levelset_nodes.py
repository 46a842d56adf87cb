"""Level-set surface nodes against the overlaps YADE leaves: one corner of the example scene's pack, settled in YADE.

Reads ``examples/snow_levelset.toml``'s cached level-set bodies (run ``python benchmarks/levelset.py --grains 0``
or the scene first), keeps the grains whose centroid lies in one corner (x, y in [12, 68], z below 50 voxels),
settles them in an 80 x 80 x 110 box from their generated arrangement (YADE, 2 threads, 12 000 steps) once per
node count, and prints per run: milliseconds per step, the touching pairs, those over the check's 0.01 d_eq, the
median and deepest overlap by the level sets' own distance (`grainforge.check.check`), and the kinetic energy.

Run:  python benchmarks/levelset_nodes.py [OUT] [--nodes 279 1000 3000] [--max-steps 12000] [--damping 0.4] [--clumps]
(OUT: the scene's output folder, ``out/snow_levelset`` by default.)
"""

from __future__ import annotations

import argparse
import glob
import json
import tempfile
import time
from dataclasses import replace
from datetime import date

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="out/snow_levelset")
    p.add_argument("--nodes", nargs="+", type=int, default=[279, 1000, 3000])
    p.add_argument("--max-steps", type=int, default=12000)
    p.add_argument("--damping", type=float, nargs="+", default=[0.4], help="YADE's local damping, one run each")
    p.add_argument("--clumps", action="store_true", help="the same grains as their clumps instead (nodes: 0)")
    args = p.parse_args(argv)

    from grainforge.bodies import BodySet, moved
    from grainforge.check import check
    from grainforge.containers import box
    from grainforge.engines import Material
    from grainforge.settle import settle

    found = [BodySet.load(f) for f in glob.glob(f"{args.out}/.cache/bodies-*/bodies.npz")]
    sets = [b for b in found if b.has_level_sets]
    if not sets:
        raise SystemExit(f"no level-set bodies in {args.out}/.cache: run examples/snow_levelset.toml first")
    ls = sets[0]
    c = ls.centroid
    keep = np.flatnonzero(np.all((c >= [12, 12, 0]) & (c <= [68, 68, 50]), axis=1))
    lifted = np.column_stack([c[keep] + [0, 0, 8], np.tile([1.0, 0, 0, 0], (len(keep), 1))])
    corner = moved(BodySet.from_bodies([ls[int(i)] for i in keep], spacing=ls.spacing, meta=ls.meta), lifted)
    cont = box(80, 80, 110)
    print(f"{date.today().isoformat()}: {len(corner)} grains", flush=True)
    rows = []
    if args.clumps:  # the same grains as their clumps: no level-set arrays
        args.nodes = [0]
        corner = corner.without_level_sets()
    for n, damping in [(n, d) for n in args.nodes for d in args.damping]:
        bodies = replace(corner, ls_nodes=np.full(len(corner), n)) if n else corner
        with tempfile.TemporaryDirectory(prefix="gf-nodes-") as tmp:
            t0 = time.perf_counter()
            res = settle(
                bodies, cont, workdir=tmp, start="generated", spacing=(1, 1, 1), unit=1e-3,
                material=Material(young=1.3e7), max_steps=args.max_steps, check_every=2000, threads=2,
                damping=damping,
            )  # fmt: skip
            seconds = time.perf_counter() - t0
        ch = check(moved(bodies, np.nan_to_num(res.poses)), cont)
        rows.append(
            {
                "nodes": n,
                "damping": damping,
                "settled": res.settled,
                "steps": res.steps,
                "seconds": round(seconds),
                "ms_per_step": 1e3 * res.seconds / res.steps,
                "pairs": len(ch.pairs),
                "pairs_over": ch.pairs_over_tolerance,
                "median_overlap": float(np.median(ch.depth_over_deq)) if len(ch.pairs) else 0.0,
                "deepest": ch.max_penetration_over_deq,
                "kinetic": res.history["kinetic"][-1],
                "kinetic_history": res.history["kinetic"],
                "unbalanced_history": res.history["unbalanced"],
            }
        )
        print(json.dumps(rows[-1]), flush=True)


if __name__ == "__main__":
    main()
