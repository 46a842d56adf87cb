"""Generation from the snow scan: error against run time, with baselines measured in the same run.

Tables:
1. A sweep over template size, overlap, candidate count k and search levels on one grid, with the
   baselines of random patches (no matching) and of no re-simulation at the same template: porosity error, S2 error,
   KS of
   grain volume and sphericity (pack grains away from the wall against the scan's inner grains), seconds,
   seconds per patch over the seconds of one training-image-sized FFT pair (the method's cost floor).
2. FFT search against a brute-force SSD search on a small case: the speed-up.
3. The target run: a pack of >= 3000 grains in a cylinder, over several seeds: mean and spread.
4. Peak memory (resident set, in a subprocess) of one large grid.
5. The seeds of the final split into grains (h-maxima of the smoothed distance transform) on a
   3000-grain-sized relief: skimage's reconstruction against grainforge's flood, the same voxels.

Run:  python benchmarks/generate.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import numpy as np


def _sample():
    import grainforge.data
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment

    return from_segmentation(segment(grainforge.data.snow()))


def _errors(sample, pack):
    from grainforge.metrics import pack_errors

    e = pack_errors(sample, pack)
    return {
        "porosity_err": e["porosity"] - e["scan_porosity"],
        "s2_err": e["s2_max_abs_error"],
        "ks_volume": e["ks"]["volume"],
        "ks_sphericity": e["ks"]["sphericity"],
    }


def _fft_floor(sample, repeats=5):
    from scipy import fft

    a = (sample.labels > 0).astype(np.float64)
    size = tuple(fft.next_fast_len(s, real=True) for s in a.shape)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fft.irfftn(fft.rfftn(a, s=size), s=size)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _table(rows, cols):
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    print(flush=True)


def sweep(sample, grid, floor, configs):
    from grainforge.generate import generate

    rows = []
    for cfg in configs:
        t0 = time.perf_counter()
        pack = generate(sample, grid, rng=1, **cfg)
        sec = time.perf_counter() - t0
        row = {
            "config": " ".join(f"{k}={v}" for k, v in cfg.items()),
            "grains": pack.n_grains,
            "patches": pack.patches,
            "seconds": sec,
            "per_patch/fft": sec / pack.patches / floor,
        }
        row.update(_errors(sample, pack))
        rows.append(row)
    return rows


def brute_force_ratio():
    from grainforge.generate import ssd_brute_force
    from grainforge.generate.search import SearchLevel

    rng = np.random.default_rng(0)
    ti = (rng.random((32, 32, 32)) < 0.6).astype(float)
    t = (10, 10, 10)
    w = (rng.random(t) < 0.5).astype(float)
    d = (rng.random(t) < 0.5).astype(float)
    lev = SearchLevel(ti, t)
    t0 = time.perf_counter()
    slow = ssd_brute_force(ti, w, d)
    t_slow = time.perf_counter() - t0
    reps = []
    for _ in range(5):
        t0 = time.perf_counter()
        fast = lev.ssd(w, d)
        reps.append(time.perf_counter() - t0)
    t_fast = statistics.median(reps)
    return {
        "case": "TI 32^3, template 10^3",
        "brute_force_s": t_slow,
        "fft_s": t_fast,
        "speed_up": t_slow / t_fast,
        "max_abs_diff": float(np.abs(slow - fast).max()),
    }


def target_runs(sample, shape, seeds):
    from grainforge.generate import cylinder_mask, generate

    mask = cylinder_mask(shape)
    rows = []
    for seed in seeds:
        t0 = time.perf_counter()
        pack = generate(sample, mask, rng=seed)
        sec = time.perf_counter() - t0
        row = {"seed": seed, "grains": pack.n_grains, "seconds": sec}
        row.update(_errors(sample, pack))
        rows.append(row)
    summary = {
        "seed": "mean",
        "grains": float(np.mean([r["grains"] for r in rows])),
        "seconds": float(np.mean([r["seconds"] for r in rows])),
    }
    for key in ("porosity_err", "s2_err", "ks_volume", "ks_sphericity"):
        summary[key] = float(np.mean([r[key] for r in rows]))
    spread = {
        "seed": "std",
        "grains": float(np.std([r["grains"] for r in rows])),
        "seconds": float(np.std([r["seconds"] for r in rows])),
    }
    for key in ("porosity_err", "s2_err", "ks_volume", "ks_sphericity"):
        spread[key] = float(np.std([r[key] for r in rows]))
    return rows + [summary, spread]


def peak_memory(size: int) -> dict:
    code = (
        "import resource, time, json, numpy as np\n"
        "import grainforge.data\n"
        "from grainforge.segment import segment\n"
        "from grainforge.sample import from_segmentation\n"
        "from grainforge.generate import generate\n"
        "s = from_segmentation(segment(grainforge.data.snow()))\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        f"t = time.perf_counter(); p = generate(s, ({size}, {size}, {size}), rng=0)\n"
        "print(json.dumps({'grains': p.n_grains, 'seconds': time.perf_counter() - t,\n"
        "  'peak_MiB': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 'before_MiB': base / 1024}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["grid"] = f"{size}^3"
    return res


def split_seeds(sample, shape, repeats=3):
    """h-maxima of a 3000-grain-sized relief (the scan's solid mirrored out to ``shape``, in a cylinder): skimage's
    against grainforge's, median seconds of ``repeats`` runs each, and whether they agree voxel for voxel."""
    from scipy import ndimage as ndi
    from skimage.morphology import h_maxima as sk_h_maxima

    from grainforge.generate import cylinder_mask
    from grainforge.segment import h_maxima

    solid = sample.labels > 0
    big = np.pad(solid, [(0, max(n - s, 0)) for n, s in zip(shape, solid.shape)], mode="symmetric")
    big = big[tuple(slice(0, n) for n in shape)] & cylinder_mask(shape)  # and void outside, as a pack's
    relief = ndi.gaussian_filter(ndi.distance_transform_edt(big), 1.0)
    h_maxima(relief[:8, :8, :8].copy(), 0.5)  # compile (or load the compiled kernel) outside the timing
    rows = []
    for name, fn in (("skimage.morphology.h_maxima", sk_h_maxima), ("grainforge.segment.h_maxima", h_maxima)):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            seeds = fn(relief, 0.5)
            times.append(time.perf_counter() - t0)
        rows.append(
            {
                "method": name,
                "voxels": relief.size,
                "seeds": int(seeds.sum()),
                "seconds": statistics.median(times),
                "_seeds": seeds,
            }
        )
    same = bool(np.array_equal(rows[0].pop("_seeds"), rows[1].pop("_seeds")))
    for r in rows:
        r["ratio"] = r["seconds"] / rows[0]["seconds"]
        r["same_voxels"] = same
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small grids, one seed, no memory run")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--memory-grid", type=int, default=400)
    p.add_argument(
        "--parts",
        default="sweep,brute,target,memory,split",
        help="comma-separated: sweep, brute, target, memory, split",
    )
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))

    sample = _sample()
    floor = _fft_floor(sample)
    print(f"one training-image FFT pair ({sample.labels.shape}): {floor * 1000:.1f} ms\n")

    grid = (100, 100, 100) if args.quick else (150, 150, 150)
    configs = [
        dict(template=32, overlap=8, match=False),
        dict(template=32, overlap=8),
        dict(template=32, overlap=8, resimulate=False),
        dict(template=24, overlap=6),
        dict(template=40, overlap=8),
        dict(template=32, overlap=12),
        dict(template=32, overlap=8, k=1),
        dict(template=32, overlap=8, k=8),
        dict(template=32, overlap=8, pick="cheapest_cut"),
        dict(template=32, overlap=8, levels=1),
        dict(template=32, overlap=8, levels=3),
        dict(template=32, overlap=8, symmetry="flips"),
    ]
    if args.quick:
        configs = configs[:3]
    if "sweep" in parts:
        print(f"## sweep on a {grid} box (seed 1); first row: random patches, no matching\n")
        _table(
            sweep(sample, grid, floor, configs),
            [
                "config",
                "grains",
                "patches",
                "seconds",
                "per_patch/fft",
                "porosity_err",
                "s2_err",
                "ks_volume",
                "ks_sphericity",
            ],
        )
    if "brute" in parts:
        print("## FFT search against brute force\n")
        _table([brute_force_ratio()], ["case", "brute_force_s", "fft_s", "speed_up", "max_abs_diff"])
    if "target" in parts:
        # about 12.7 million voxels in the cylinder: 3000 grains or more
        shape = (120, 140, 140) if args.quick else (240, 260, 260)
        seeds = [1] if args.quick else list(range(1, args.seeds + 1))
        print(f"## target: cylinder in a {shape} grid, defaults, seeds {seeds}\n")
        from grainforge.metrics import ks_between_halves

        halves = ks_between_halves(sample.table, ["volume", "sphericity"], rows=sample.distribution_rows)
        print(
            f"KS between two halves of the scan: volume {halves['volume']:.3f}, sphericity {halves['sphericity']:.3f}\n"
        )
        _table(
            target_runs(sample, shape, seeds),
            ["seed", "grains", "seconds", "porosity_err", "s2_err", "ks_volume", "ks_sphericity"],
        )
    if "memory" in parts and not args.quick:
        print("## peak memory\n")
        _table([peak_memory(args.memory_grid)], ["grid", "grains", "seconds", "peak_MiB", "before_MiB"])
    if "split" in parts:
        shape = (120, 140, 140) if args.quick else (240, 260, 260)
        print(f"## seeds of the final split: h-maxima of a {shape} relief (median of 3)\n")
        _table(split_seeds(sample, shape), ["method", "voxels", "seeds", "seconds", "ratio", "same_voxels"])


if __name__ == "__main__":
    main()
