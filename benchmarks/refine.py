"""Refinement of the demo's pack: error against run time over mesh resolution, step limit and passes.

The demo's pack (the snow scan, a 140 x 160 x 160 cylinder, seed 1) is generated once; the mismatch
stage finds its defective grains; then each configuration refines it. The first row is the baseline of
no refinement, measured in the same run. Columns: the defective share after, the pore share inside the
container (refine trims lobes and drops wall pieces: it changes the porosity flow sees), the KS distance of each
descriptor (pack grains away from the wall against the scan's), the share of repairs that reached their
targets, refinement seconds, seconds per repaired grain, and refinement time over the generation time.
Every configuration runs in worker processes (the CPUs available) but one, the same in one process: the
speed-up the workers give on this machine (the packs are the same, bit for bit).

Run:  python benchmarks/refine.py [--quick]
"""

from __future__ import annotations

import argparse
import time

from generate import _sample, _table


def main(argv=None):
    from grainforge.generate import cylinder_mask, generate, with_labels
    from grainforge.mismatch import find_defects
    from grainforge.refine import refine

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a 80 x 100 x 100 cylinder, two configurations")
    args = p.parse_args(argv)
    shape = (80, 100, 100) if args.quick else (140, 160, 160)
    sample = _sample()
    t0 = time.perf_counter()
    pack = generate(sample, cylinder_mask(shape), template=32, overlap=8, k=4, levels=2, rng=1)
    t_gen = time.perf_counter() - t0
    before = find_defects(sample, pack)
    print(
        f"pack: {pack.n_grains} grains in {t_gen:.1f} s; defective {before.summary()['defective']:.3f} "
        f"(shape {before.shape.sum()}, fused {before.fused.sum()}, fragments {before.fragment.sum()})\n"
    )

    def row(name, labels, seconds, repairs):
        refined = with_labels(pack, labels)
        d = find_defects(sample, refined)
        ks = d.ks
        conv = [r["converged"] for r in repairs]
        porosity = float((labels[pack.mask] == 0).mean())
        return {
            "config": name,
            "defective": d.summary()["defective"],
            "porosity": porosity,
            **{f"ks_{k}": v for k, v in ks.items()},
            "converged": sum(conv) / len(conv) if conv else 0.0,
            "seconds": seconds,
            "s_per_grain": seconds / max(len(repairs), 1),
            "over_generation": seconds / t_gen,
        }

    rows = [row("no refinement", pack.labels, 0.0, [])]
    configs = (
        [(3, 30, 1, None), (3, 30, 8, None)]
        if args.quick
        else [
            (3, 30, 1, None),
            (3, 30, 3, None),
            (3, 30, 5, None),
            (3, 30, 8, None),
            (3, 100, 8, None),
            (2, 30, 8, None),
            (4, 30, 8, None),
            (3, 30, 8, 1),
        ]
    )
    for sub, steps, passes, workers in configs:
        t0 = time.perf_counter()
        res = refine(sample, pack, before, rng=1, subdivisions=sub, max_steps=steps, passes=passes, workers=workers)
        name = f"subdivisions={sub} max_steps={steps} passes={passes}" + (" (1 process)" if workers == 1 else "")
        rows.append(row(name, res.labels, time.perf_counter() - t0, res.repairs))
    _table(
        rows,
        [
            "config",
            "defective",
            "porosity",
            "ks_volume",
            "ks_sphericity",
            "ks_elongation",
            "ks_flatness",
            "ks_convexity",
            "converged",
            "seconds",
            "s_per_grain",
            "over_generation",
        ],
    )


if __name__ == "__main__":
    main()
