"""Segmentation and descriptors on the snow scan: seconds and peak memory, with baselines.

Times are medians over repeats. Baselines run in the same process, so the ratios hold on a noisy
machine: for segmentation, one 3-voxel median filter of the same image (a fixed unit of work);
for descriptors, ``skimage.measure.regionprops_table`` on the same labels (volume, centroid,
axis lengths, solidity: less than grainforge measures, but the usual tool).

Run:  python benchmarks/segment.py [--repeats N] [--sizes 100 200]
"""

from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc

import numpy as np
from scipy import ndimage as ndi


def _timed(fn, repeats):
    """Median seconds over ``repeats`` plain runs, then the peak traced memory (MiB) of one more run
    (tracemalloc slows Python-heavy code, so it stays out of the timed runs)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return statistics.median(times), peak / 2**20, out


def tiled_snow(size: int) -> np.ndarray:
    """The snow scan mirrored into a cube of ``size`` voxels a side (grains stay whole at the seams)."""
    import grainforge.data

    base = grainforge.data.snow().data
    reps = -(-size // base.shape[0])
    tile = base
    for axis in range(3):
        parts = [tile if i % 2 == 0 else np.flip(tile, axis) for i in range(reps)]
        tile = np.concatenate(parts, axis=axis)
    return np.ascontiguousarray(tile[:size, :size, :size])


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 160])
    args = p.parse_args(argv)

    from skimage.measure import regionprops_table

    from grainforge.descriptors import describe
    from grainforge.segment import segment

    rows = []
    for size in args.sizes:
        img = tiled_snow(size)
        t_base, _, _ = _timed(lambda: ndi.median_filter(img, size=3), args.repeats)
        t_seg, m_seg, seg = _timed(lambda: segment(img), args.repeats)
        t_rp, _, _ = _timed(
            lambda: regionprops_table(
                seg.labels, properties=("area", "centroid", "axis_major_length", "axis_minor_length", "solidity")
            ),
            args.repeats,
        )
        t_desc, m_desc, table = _timed(lambda: describe(seg.labels, border=seg.border), args.repeats)
        rows.append(
            {
                "voxels": f"{size}^3",
                "grains": seg.n_grains,
                "solid_fraction": round(seg.solid_fraction, 4),
                "segment_s": t_seg,
                "segment/median_filter": t_seg / t_base,
                "segment_peak_MiB": m_seg,
                "describe_s": t_desc,
                "describe/regionprops": t_desc / t_rp,
                "describe_peak_MiB": m_desc,
                "ms_per_grain": 1000 * t_desc / max(len(table), 1),
            }
        )
    cols = list(rows[0])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return rows


if __name__ == "__main__":
    main()
