"""Scans unlike the bundled snow cube, made from it: a cylindrical field of view with a wall, three phases,
grains twice the size (2D and 3D). Prints four tables and writes ``benchmarks/results/real_inputs.json``.

    python benchmarks/real_inputs.py            # about 10 minutes on 2 cores
    python benchmarks/real_inputs.py --quick    # the 2x case in 2D only
    python benchmarks/real_inputs.py --seams    # blend and smoothing in voxels or scaled, on the 2x scan
    python benchmarks/real_inputs.py --phantoms # tube phantoms with their true labels (about 6 minutes)

1. ``auto`` region on synthetic cylinders (the snow scan mirrored out, a dark noisy background, a bright
   noisy wall): centre and radius error in voxels.
2. The cylinder scan segmented with ``region = "auto"`` against the same grey scan without background
   segmented inside the true cylinder, and against ``region = "all"``: solid fraction, largest KS distance
   over the descriptors of the distribution grains.
3. A three-phase scan (grains, a matrix between them, pores in the matrix): adjusted Rand index of the
   grains found against the snow scan's, as two phases and as three.
4. The snow scan upsampled 2x (nearest neighbour): packs generated with the ``auto`` template and with the
   template fixed at the snow's 32; KS distance of size and of roundness (sphericity 3D, circularity 2D)
   between each pack's grains and its scan's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from phantoms import match_scores, tube_scan  # noqa: E402

import grainforge.data  # noqa: E402
from grainforge.generate import generate  # noqa: E402
from grainforge.metrics import ks_distance, pack_errors  # noqa: E402
from grainforge.region import find_region  # noqa: E402
from grainforge.sample import from_segmentation  # noqa: E402
from grainforge.segment import segment  # noqa: E402

from shapes import adjusted_rand_index, cylinder_scan, three_phase_scan  # noqa: E402


def table(title, head, rows):
    print(f"\n### {title}\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r) + " |")


def regions(snow):
    rows = []
    for ndim in (3, 2):
        for centre, radius in (((61.3, 58.7), 44.0), ((55.0, 64.2), 38.5), ((60.0, 60.0), 30.0)):
            for ring in (3.0, 0.0):
                g = snow if ndim == 3 else snow[50]
                img, _, _ = cylinder_scan(g, radius=radius, centre=centre, ring=ring)
                t = time.perf_counter()
                reg = find_region(img)
                s = time.perf_counter() - t
                if reg.kind == "cylinder":
                    dc = float(np.hypot(*np.subtract(reg.params["centre"], centre)))
                    dr = reg.params["radius"] - radius
                else:
                    dc = dr = float("nan")
                rows.append([ndim, radius, ring, reg.kind, dc, dr, "wall" in reg.params, s])
    table(
        "auto region on cylindrical fields of view",
        ["D", "radius", "wall thickness", "found", "centre error (vox)", "radius error (vox)", "wall found", "seconds"],
        rows,
    )
    return rows


def cylinder_segmentation(snow):
    img, clean, disk = cylinder_scan(snow)
    truth = np.broadcast_to(disk, img.shape).copy()
    ref = from_segmentation(segment(clean, region=truth))
    rows, out = [], {}
    for spec in ("auto", "all"):
        t = time.perf_counter()
        s = from_segmentation(segment(img, region=spec))
        sec = time.perf_counter() - t
        ks = {n: ks_distance(ref.values(n), s.values(n)) for n in s.shape_names}
        rows.append(
            [
                spec,
                s.n_grains,
                s.border_grains,
                s.solid_fraction,
                abs(s.solid_fraction - ref.solid_fraction),
                max(ks.values()),
                sec,
            ]
        )
        out[spec] = {"solid_fraction": s.solid_fraction, "ks": ks}
    rows.append(["(true cylinder, no background)", ref.n_grains, ref.border_grains, ref.solid_fraction, 0.0, 0.0, ""])
    table(
        "the cylinder scan against the same grains without background",
        ["region", "grains", "cut", "solid fraction", "difference", "largest KS", "seconds"],
        rows,
    )
    return out


def three_phases(snow_seg):
    img = three_phase_scan(snow_seg.binary)
    rows = []
    for phases in (2, 3):
        t = time.perf_counter()
        s = segment(img, phases=phases)
        rows.append(
            [
                phases,
                s.threshold if phases == 2 else [round(v) for v in s.threshold],
                s.n_grains,
                s.solid_fraction,
                adjusted_rand_index(s.labels, snow_seg.labels),
                time.perf_counter() - t,
            ]
        )
    table(
        "a three-phase scan (grains 32000, matrix 24000, pores 5000, noise 1500)",
        ["phases", "thresholds", "grains", "solid fraction", "ARI against the snow grains", "seconds"],
        rows,
    )
    return rows


SEEDS = (1, 2, 3)


def upsampled(snow, quick):
    rows = []
    cases = [(2, 1), (2, 2)] if quick else [(2, 1), (2, 2), (3, 1), (3, 2)]
    for ndim, f in cases:
        g = snow if ndim == 3 else snow[50]
        for ax in range(ndim):
            g = np.repeat(g, f, axis=ax)
        sample = from_segmentation(segment(g, min_size=32 * f**ndim if ndim == 3 else 8 * f**2))
        grid = (80 * f,) * 3 if ndim == 3 else (240 * f,) * 2
        size, round_ = ("volume", "sphericity") if ndim == 3 else ("area", "circularity")
        for template in ("auto", 32):
            if template == 32 and f == 1:
                continue
            got = []
            for seed in SEEDS:
                t = time.perf_counter()
                pack = generate(sample, grid, template=template, overlap="auto", rng=seed)
                sec = time.perf_counter() - t
                err = pack_errors(sample, pack)
                got.append(
                    [pack.n_grains, err["ks"][size], err["ks"][round_], err["porosity"] - err["scan_porosity"], sec]
                )
            m = np.mean(got, axis=0)
            rows.append(
                [
                    ndim,
                    f"{f}x",
                    pack.template[0],
                    int(np.sum(sample.distribution_rows)),
                    int(m[0]),
                    float(m[1]),
                    float(m[2]),
                    float(m[3]),
                    float(np.median([g[4] for g in got])),
                ]
            )
    table(
        f"grains twice the size: packs with the auto template and with 32 (means over seeds {SEEDS})",
        [
            "D",
            "scan",
            "template",
            "scan's whole grains",
            "pack grains",
            "KS size",
            "KS roundness",
            "porosity error",
            "seconds (median)",
        ],
        rows,
    )
    return rows


def seam_widths(snow):
    """The snow scan upsampled 2x: blend and seam smoothing at their defaults (voxels) and scaled with d90."""
    from grainforge.generate import auto_sizes

    g = snow
    for ax in range(3):
        g = np.repeat(g, 2, axis=ax)
    sample = from_segmentation(segment(g, min_size=256))
    d90 = auto_sizes(sample)["d90"]
    rows = []
    for blend, smooth in ((4.0, 1.5), (round(d90 / 5 * 2) / 2, round(d90 * 0.075 * 4) / 4)):
        got = []
        for seed in SEEDS:
            pack = generate(sample, (160, 160, 160), blend=blend, smooth=smooth, rng=seed)
            e = pack_errors(sample, pack)
            got.append(
                [
                    e["ks"]["volume"],
                    e["ks"]["sphericity"],
                    e["ks"]["convexity"],
                    e["porosity"] - e["scan_porosity"],
                    e["s2_max_abs_error"],
                ]
            )
        rows.append([blend, smooth, *[float(v) for v in np.mean(got, axis=0)]])
    table(
        f"seam widths on the 2x scan (d90 {d90:.1f} voxels; means over seeds {SEEDS})",
        ["blend", "smooth", "KS volume", "KS sphericity", "KS convexity", "porosity error", "S2 error"],
        rows,
    )
    return rows


#: the phantoms: (D, aspect ratio, wall grey, radial trend, tube_scan keywords)
PHANTOMS = [
    (2, 1.0, "between", 0.2, {}),
    (2, 2.0, "between", 0.2, {}),
    (2, 3.0, "between", 0.2, {}),
    (2, 4.0, "between", 0.2, {}),
    (2, 3.0, "bright", 0.2, {}),
    (2, 3.0, "dark", -0.15, {}),
    (2, 3.0, "between", 0.2, {"noise": 0.1, "blur": 1.2}),
    (2, 3.0, "between", 0.2, {"noise": 0.2, "blur": 1.0}),
    (3, 1.0, "between", 0.2, {}),
    (3, 3.0, "between", 0.2, {}),
    (3, 4.0, "dark", 0.2, {}),
]


def phantoms():
    """Tube phantoms (`tests/phantoms.py`) segmented with the defaults and by hand (the true cylinder, no
    trend correction, the distance-transform split at h = 0.5, sigma = 1: the settings that served the
    snow): grains against the truth, matched one to one (IoU >= 0.5), merged, split, region radius error,
    solid fraction error, seconds."""
    rows = []
    for ndim, aspect, wall, trend, kw in PHANTOMS:
        size = dict(size=320, semi=4) if ndim == 2 else dict(size=128, height=64, semi=4)
        ph = tube_scan(ndim=ndim, aspect=aspect, wall_grey=wall, trend=trend, **size, **kw)
        min_size = 8 if ndim == 2 else 32
        hand = {"region": ph.inside, "flatten": "none", "split_by": "distance", "h": 0.5, "sigma": 1.0}
        for name, settings in (("defaults", {"region": "auto"}), ("old settings, true region", hand)):
            t = time.perf_counter()
            seg = segment(ph.image, min_size=min_size, **settings)
            sec = time.perf_counter() - t
            m = match_scores(seg.labels, ph.labels, ph.inside)
            radius = seg.region.params.get("radius") if seg.region is not None else None
            rows.append(
                [
                    ndim,
                    aspect,
                    wall,
                    trend,
                    ",".join(f"{k}={v}" for k, v in kw.items()) or "-",
                    name,
                    m["true"],
                    m["found"],
                    m["matched"],
                    m["merged"],
                    m["split"],
                    (radius - ph.radius) if radius is not None and seg.region.kind == "cylinder" else "-",
                    seg.solid_fraction - ph.solid_fraction,
                    seg.solid_fraction - float(np.count_nonzero(ph.labels[seg.mask]) / np.count_nonzero(seg.mask)),
                    sec,
                ]
            )
    table(
        "tube phantoms: grains found against the truth (wall 6 voxels with a dark gap, blur 0.8, noise 0.04)",
        [
            "D",
            "aspect",
            "wall",
            "trend",
            "other",
            "settings",
            "true grains",
            "found",
            "matched 1:1",
            "merged",
            "split",
            "radius error (vox)",
            "solid fraction error",
            "in the found region",
            "seconds",
        ],
        rows,
    )
    # the snow at twice and half its voxel size (linear interpolation of the grey scan)
    from scipy import ndimage as ndi

    snow = grainforge.data.snow().data
    base = segment(snow)
    srows = [["1x", base.n_grains, 1.0, base.split["half_width"], base.split["h"], base.split["sigma"]]]
    for f, ms in ((2, 256), (0.5, 4)):
        s = segment(ndi.zoom(snow.astype(np.float32), f, order=1), min_size=ms)
        srows.append(
            [f"{f}x", s.n_grains, s.n_grains / base.n_grains, s.split["half_width"], s.split["h"], s.split["sigma"]]
        )
    table(
        "the snow resampled: grains against its own size (defaults, min_size scaled)",
        ["scale", "grains", "against 1x", "half-width (vox)", "h", "sigma"],
        srows,
    )
    return {"phantoms": rows, "snow_scales": srows}


#: the settings the long-grain packs are generated with: the defaults (the pack's grains named by the pasted
#: ids, the template of 4 grain lengths where the scan allows it), the scan's watershed on the binary pack
#: instead, and the template of the diameters alone (1.5 d90)
LONG_SETTINGS = (("auto", "auto"), ("resegment", "auto"), ("pasted", "diameters"))
#: the phantoms: (D, aspect, phantom keywords, pack grid, seeds)
LONG_CASES = (
    (2, 1.0, {"size": 640, "semi": 4}, (800, 800), SEEDS),
    (2, 3.0, {"size": 640, "semi": 4}, (800, 800), SEEDS),
    (3, 3.0, {"size": 192, "height": 96}, (96, 160, 160), (1, 2)),
    (3, 1.0, {"size": 192, "height": 96}, (96, 160, 160), (1,)),
)


def long_packs(cases=None):
    """Packs generated from the tube phantoms (`LONG_CASES`, or those of the indices ``cases``) with
    `LONG_SETTINGS`: KS of each shape descriptor between the pack's grains and the phantom's whole grains, the
    porosity error, the share of grains a seam cut (means over seeds; the largest KS over seeds as well)."""
    from grainforge.generate import auto_sizes

    rows = []
    for ndim, aspect, kw_ph, grid, seeds in [c for i, c in enumerate(LONG_CASES) if cases is None or i in cases]:
        ph = tube_scan(ndim=ndim, aspect=aspect, **kw_ph)
        sample = from_segmentation(segment(ph.image, region="auto", min_size=8 if ndim == 2 else 64))
        sizes = auto_sizes(sample, grid=grid)
        for relabel, template in LONG_SETTINGS:
            kw = {"relabel": relabel}
            if template == "diameters":
                step = 8
                t = max(step, int(np.ceil(1.5 * sizes["d90"] / step) * step))
                kw.update(template=t, overlap=t // 4)
            got = []
            for seed in seeds:
                t0 = time.perf_counter()
                pack = generate(sample, grid, rng=seed, **kw)
                err = pack_errors(sample, pack)
                ks = [err["ks"][n] for n in sample.shape_names]
                porosity = err["porosity"] - err["scan_porosity"]
                got.append([*ks, porosity, float(pack.seam_cut.mean()), time.perf_counter() - t0])
            m = np.mean(got, axis=0)
            worst = float(np.max(np.asarray(got)[:, : len(sample.shape_names)]))
            rows.append(
                [ndim, aspect, len(sample.values(sample.shape_names[0])),
                 pack.relabel if relabel != "auto" else f"auto: {pack.relabel}", pack.template[0],
                 "; ".join(f"{n} {v:.3f}" for n, v in zip(sample.shape_names, m)), worst, *[float(v) for v in m[-3:]]]
            )  # fmt: skip
            print(rows[-1], flush=True)
    table(
        "packs from tube phantoms (means over seeds; largest: the largest KS of any descriptor and seed)",
        ["D", "aspect", "scan's whole grains", "relabel", "template", "KS (means)", "largest KS",
         "porosity error", "seam-cut share", "seconds"],
        rows,
    )  # fmt: skip
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the 2x case in 2D only")
    ap.add_argument("--seams", action="store_true", help="only the seam widths on the 2x scan (about 5 minutes)")
    ap.add_argument("--phantoms", action="store_true", help="only the tube phantoms (about 8 minutes)")
    ap.add_argument("--long-packs", action="store_true", help="only the packs from the phantoms (about 20 minutes)")
    ap.add_argument("--cases", type=int, nargs="+", help="--long-packs: only these LONG_CASES (0, 1, ...)")
    args = ap.parse_args()
    if args.long_packs:
        cases = f" --cases {' '.join(map(str, args.cases))}" if args.cases else ""
        print(f"{date.today().isoformat()}: python benchmarks/real_inputs.py --long-packs{cases}")
        long_packs(args.cases)
        sys.exit(0)
    if args.phantoms:
        print(f"{date.today().isoformat()}: python benchmarks/real_inputs.py --phantoms")
        res = {"date": date.today().isoformat(), **phantoms(), "long_packs": long_packs()}
        out = HERE / "results" / "real_phantoms.json"
        out.write_text(json.dumps(res, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
        print(f"\nwrote {out}")
        sys.exit(0)
    if args.seams:
        print(f"{date.today().isoformat()}: python benchmarks/real_inputs.py --seams")
        seam_widths(grainforge.data.snow().data)
        sys.exit(0)
    snow = grainforge.data.snow().data
    print(f"{date.today().isoformat()}: python benchmarks/real_inputs.py{' --quick' if args.quick else ''}")
    res = {
        "date": date.today().isoformat(),
        "regions": regions(snow),
        "cylinder": cylinder_segmentation(snow),
        "three_phases": three_phases(segment(snow)),
        "upsampled": upsampled(snow, args.quick),
    }
    out = HERE / "results" / "real_inputs.json"
    out.write_text(json.dumps(res, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)) + "\n")
    print(f"\nwrote {out}")
