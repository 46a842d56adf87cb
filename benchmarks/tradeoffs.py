"""Error against run time: every stage's knob swept on the bundled snow scan, in one run.

Per stage, the knob that trades error for time, each setting run for real and measured by the stage's own
metric against the scan, its seconds timed around the stage function alone; generate and settle are random
(the pack, the pour), so their points are medians over ``--seeds`` seeds (3). The default marked on each knob
is the scene's:

- generate (a cylinder in a 100 x 120 x 120 grid): ``template`` 16 / 24 / 32 (``"auto"`` gives 32 here) / 48,
  ``levels`` 1 / 2 / 3, ``k`` 1 / 2 / 4 / 8, ``resimulate`` off / on -> porosity error, largest S2 difference,
  KS sphericity and volume;
- generate_2d (the scan's middle slice as a 2D scan, a 300 x 300 grid): ``template`` 12 / 16 / 24 / 32
  (``"auto"``) -> the same, KS of circularity and area;
- refine (the default generated pack, seed 1): ``passes`` 0 / 1 / 2 / 4 / 8 -> defective share after, KS after;
- bodies (that pack refined, every third grain; meshes as the demo's, 300 faces): ``spheres`` 5 / 8 (the
  demo's) / 10 / 20 / 30 / 60 -> 1 - precision (median, 5th percentile), inertia error (median, 95th
  percentile), seconds per grain, and the DEM cost that follows (member spheres and the smallest radius, so
  the timestep: spheres per grain / (r_min / r_eq));
- settle (YADE, the default engine; a cylinder of the scan's grains in a 60 x 80 x 80 grid, clumps of 8,
  poured from clouds of each seed): ``dt_factor`` 0.1 / 0.15 / 0.2 / 0.3 and the settled test's thresholds
  (``unbalanced``, ``kinetic``) x 10 / x 3 / x 1 / x 0.1 -> steps, seconds, deepest overlap (python-fcl),
  porosity change against the knob's most careful setting, bodies escaped;
- flow (the scan's box): the pore network on the image resampled by 0.5 / 0.75 / 1 / 1.5 against the same
  network at 2 (the finest at hand) -> |k / k(2) - 1| (mean over axes); the sub-volume side 24 / 32 / 48 / 64
  -> the spread (cv) of k over 8 sub-volumes.

Writes ``results/tradeoffs.json`` (every point: setting, seconds, the cost normalised by the stage's work,
the errors) and ``results/tradeoffs_<stage>.png`` (error against seconds, each point labelled by its setting,
the default ringed); prints one table per stage. ``--quick``: tiny grids and few settings (for the tests).

Run:  python benchmarks/tradeoffs.py [--quick] [--seeds 3] [--stages generate generate_2d refine bodies settle flow]
      [--update]  (with --stages: the other stages of the JSON kept, each with the date it was measured)
      [--out DIR]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SHAPE_KS = ("sphericity", "volume", "circularity", "area")  # 3D, then 2D descriptors
#: the errors drawn per stage, a panel each (the first is the one the report places a scene on)
PANELS = {
    "generate": ["s2_max_abs_error", "porosity_error", "ks_sphericity", "ks_volume"],
    "generate_2d": ["s2_max_abs_error", "porosity_error", "ks_circularity", "ks_area"],
    "refine": ["defective_after", "ks_sphericity", "ks_volume"],
    "bodies": ["imprecision_median", "imprecision_p05", "inertia_error_p95", "dem_cost"],
    "settle": ["max_penetration_over_deq", "porosity_change", "steps"],
    "flow": ["k_error"],
}
STAGES = ("generate", "generate_2d", "refine", "bodies", "settle", "flow")


def _point(setting, seconds, cost, errors, default):
    errors = {k: float(v) for k, v in errors.items()}
    bad = [k for k, v in errors.items() if not np.isfinite(v)]
    if bad or not np.isfinite(seconds):
        raise RuntimeError(f"setting {setting!r}: not finite: {bad or 'seconds'}")
    return {"setting": setting, "seconds": float(seconds), "cost": float(cost), "errors": errors, "default": default}


def _sweep(knobs, run):
    """``knobs``: [(name, default, settings)]; ``run(name, setting)`` -> (seconds, cost, errors). The default
    setting is run once and shared by every knob's line."""
    cache, out = {}, []
    for name, default, settings in knobs:
        pts = []
        for s in settings:
            key = "default" if s == default else (name, s)
            if key not in cache:
                cache[key] = run(name, s)
            pts.append(_point(s, *cache[key], default=s == default))
        out.append({"knob": name, "default": default, "points": pts})
    return out


class Bench:
    def __init__(self, quick: bool, seeds=(1, 2, 3)):
        import grainforge.data
        from grainforge.sample import from_segmentation
        from grainforge.segment import segment

        self.quick = quick
        self.seeds = seeds
        self.scan = grainforge.data.snow()
        self.sample = from_segmentation(segment(self.scan))
        self.pack = None  # the default generated pack (generate's default point), for refine and bodies

    # ------------------------------------------------------------------------------------------
    def _generate(self, sample, grid, **opts):
        """The pack of seed 1 and the medians over the seeds of the seconds and errors."""
        from grainforge.generate import generate, measure

        runs, first = [], None
        for seed in self.seeds:
            t0 = time.perf_counter()
            pack = generate(sample, grid, rng=seed, **opts)
            seconds = time.perf_counter() - t0
            pack, m = measure(sample, pack)
            first = first or pack
            errors = {
                "porosity_error": abs(m["porosity"] - m["scan_porosity"]),
                "s2_max_abs_error": m["s2_max_abs_error"],
                **{f"ks_{k}": m["ks"][k] for k in SHAPE_KS if k in m["ks"]},
                "grains": m["grains"],
            }
            runs.append((seconds, errors))
        seconds, errors = _medians(runs)
        return first, seconds, seconds / (first.mask.sum() / 1e6), errors

    def generate(self):
        from grainforge.generate import cylinder_mask

        grid = cylinder_mask((50, 64, 64) if self.quick else (100, 120, 120))
        base = {"template": 32, "levels": 2, "k": 4, "resimulate": True}

        def run(name, s):
            opts = dict(base, **{name: s})
            opts["overlap"] = max(2, opts["template"] // 4)
            pack, seconds, cost, errors = self._generate(self.sample, grid, **opts)
            if opts == dict(base, overlap=8):
                self.pack = pack
            return seconds, cost, errors

        if self.quick:
            knobs = [("template", 32, [24, 32])]
        else:
            knobs = [
                ("template", 32, [16, 24, 32, 48]),
                ("levels", 2, [1, 2, 3]),
                ("k", 4, [1, 2, 4, 8]),
                ("resimulate", True, [False, True]),
            ]
        return {"grid": list(grid.shape), "container_voxels": int(grid.sum()), "knobs": _sweep(knobs, run)}

    def generate_2d(self):
        from grainforge.generate import auto_sizes
        from grainforge.sample import from_segmentation
        from grainforge.segment import segment

        sample = from_segmentation(segment(self.scan.data[self.scan.data.shape[0] // 2]))
        grid = (120, 120) if self.quick else (300, 300)

        def run(name, s):
            _, seconds, cost, errors = self._generate(sample, grid, template=s, overlap=max(2, s // 4))
            return seconds, cost, errors

        settings = [24, 32] if self.quick else [12, 16, 24, 32]
        return {"grid": list(grid), "knobs": _sweep([("template", auto_sizes(sample)["template"], settings)], run)}

    # ------------------------------------------------------------------------------------------
    def _default_pack(self):
        if self.pack is None:
            self.generate()
        return self.pack

    def refine(self):
        from grainforge.mismatch import find_defects
        from grainforge.refine import refine_pack

        pack = self._default_pack()
        defects = find_defects(self.sample, pack)
        self.refined = None

        def run(name, s):
            if s == 0:
                return 0.0, 0.0, {"defective_after": defects.summary()["defective"], **_ks(defects.ks)}
            refined, after, res, summ = refine_pack(self.sample, pack, defects, passes=s, rng=1)
            if s == 8:
                self.refined = refined
            return (
                res.seconds,
                res.seconds / pack.n_grains,
                {"defective_after": summ["defective_after"], **_ks(after.ks)},
            )

        settings = [0, 1, 2] if self.quick else [0, 1, 2, 4, 8]
        return {"grains": pack.n_grains, "knobs": _sweep([("passes", 8 if not self.quick else 2, settings)], run)}

    # ------------------------------------------------------------------------------------------
    def bodies(self):
        from grainforge.bodies import build_bodies
        from grainforge.engines import Material, rayleigh_time

        pack = getattr(self, "refined", None) or self._default_pack()
        labels = pack.labels.copy()
        keep = np.zeros(labels.max() + 1, bool)
        keep[1 :: (9 if self.quick else 3)] = True
        labels[~keep[labels]] = 0

        def run(name, s):
            t0 = time.perf_counter()
            b = build_bodies(labels, spacing=pack.spacing, spheres=s, mesh_faces=300)
            seconds = time.perf_counter() - t0
            summ = b.summary()
            rmin = summ["rmin_over_req_min"]
            t_r = rayleigh_time(float(b.radii.min()) * 1e-3, Material())
            errors = {
                "imprecision_median": 1 - summ["precision_median"],
                "imprecision_p05": 1 - summ["precision_p05"],
                "inertia_error_median": float(np.median(b.errors["inertia_error"])),
                "inertia_error_p95": float(np.percentile(b.errors["inertia_error"], 95)),
                "spheres_per_grain": summ["spheres_mean"],
                "rmin_over_req": rmin,
                "dem_cost": summ["spheres_mean"] / rmin,
                "rayleigh_time_s": t_r,
            }
            return seconds, seconds / len(b), errors

        settings = [5, 10] if self.quick else [5, 8, 10, 20, 30, 60]
        grains = int(keep[1:].sum())
        default = _scene_default("bodies", "spheres") if not self.quick else 5
        import tomllib

        demo = tomllib.loads((HERE.parent / "examples" / "snow.toml").read_text())["bodies"]["spheres"]
        return {"grains": grains, "demo": demo, "knobs": _sweep([("spheres", default, settings)], run)}

    # ------------------------------------------------------------------------------------------
    def settle(self):
        from grainforge import containers
        from grainforge.bodies import build_bodies, moved
        from grainforge.check import check
        from grainforge.engines import Material, contact_young
        from grainforge.generate import cylinder_mask, generate
        from grainforge.settle import settle_pack

        shape = (40, 50, 50) if self.quick else (60, 80, 80)
        pack = generate(self.sample, cylinder_mask(shape), rng=1)
        bodies = build_bodies(pack.labels, spacing=pack.spacing, spheres=8, mesh_faces=None)
        r = shape[1] / 2
        cyl = containers.cylinder(r, shape[0], centre=(r, r))
        young = contact_young(bodies, cyl, density=2650.0, unit=1e-3)
        base = {"dt_factor": 0.2, "thresholds": 1.0}

        def run(name, s):
            seconds, errors = _medians([one(name, s, seed) for seed in self.seeds])
            return seconds, errors["steps"], errors

        def one(name, s, seed):
            o = dict(base, **{name: s})
            with tempfile.TemporaryDirectory() as tmp:
                sp = settle_pack(
                    bodies,
                    cyl,
                    pack.labels,
                    pack.spacing,
                    workdir=tmp,
                    engine="yade",
                    unit=1e-3,
                    material=Material(young=young),
                    dt_factor=o["dt_factor"],
                    unbalanced=0.01 * o["thresholds"],
                    kinetic=1e-5 * o["thresholds"],
                    max_steps=300000,
                    threads="auto",
                    rng=seed,
                )
            res = sp.result
            chk = check(moved(bodies, res.poses), cyl)
            errors = {
                "max_penetration_over_deq": chk.max_penetration_over_deq,
                "porosity": sp.measures["porosity"],
                "escaped": len(res.escaped),
                "settled": float(res.settled),
                "steps": res.steps,
            }
            return res.seconds, errors

        if self.quick:
            knobs = [("dt_factor", 0.2, [0.2, 0.3])]
        else:
            knobs = [("dt_factor", 0.2, [0.1, 0.15, 0.2, 0.3]), ("thresholds", 1.0, [10.0, 3.0, 1.0, 0.1])]
        out = _sweep(knobs, run)
        for knob in out:  # porosity change against the knob's most careful setting
            ref = knob["points"][0 if knob["knob"] == "dt_factor" else -1]["errors"]["porosity"]
            for p in knob["points"]:
                p["errors"]["porosity_change"] = abs(p["errors"]["porosity"] - ref)
        return {"grains": len(bodies), "spheres": int(bodies.radii.size), "engine": "yade", "knobs": out}

    # ------------------------------------------------------------------------------------------
    def flow(self):
        from scipy import ndimage as ndi

        from grainforge.flow import permeability, scan_box, subvolume_spread

        pore = self.sample.labels[scan_box(self.sample)] == 0
        if self.quick:
            pore = pore[:40, :40, :40]
        unit = 1e-3

        def k_at(f):
            img = pore if f == 1 else ndi.zoom(pore.astype(np.float32), f, order=1) > 0.5
            t0 = time.perf_counter()
            k = permeability(img, spacing=unit / f).k
            return time.perf_counter() - t0, k

        finest = 1.5 if self.quick else 2.0
        _, k_ref = k_at(finest)

        def run(name, s):
            if name == "resolution":
                seconds, k = k_at(s)
                err = float(np.mean([abs(k[a] / k_ref[a] - 1) for a in k_ref]))
                return seconds, seconds, {"k_error": err, "voxels": int(round(pore.size * s**3))}
            t0 = time.perf_counter()
            spread = subvolume_spread(pore, s, spacing=unit)
            seconds = time.perf_counter() - t0
            return seconds, seconds, {"k_error": float(np.mean([v["cv"] for v in spread.values()]))}

        if self.quick:
            knobs = [("resolution", 1.0, [0.5, 1.0])]
        else:
            sub = _scene_default("flow", "subvolume")
            knobs = [("resolution", 1.0, [0.5, 0.75, 1.0, 1.5]), ("subvolume", sub, [24, 32, 48, sub])]
        # two measures, not one setting of two knobs: each knob's default is its own run
        return {"box": list(pore.shape), "finest": finest, "knobs": [_sweep([k], run)[0] for k in knobs]}


def _scene_default(stage, key):
    """The scene's default of ``[stage] key``."""
    from grainforge.scene import STAGES as SCENE_STAGES

    return SCENE_STAGES[stage].params[key].default


def _medians(runs):
    """(median seconds, median of each error) over [(seconds, errors)]."""
    seconds = float(np.median([r[0] for r in runs]))
    return seconds, {k: float(np.median([r[1][k] for r in runs])) for k in runs[0][1]}


def _ks(ks):
    return {"ks_sphericity": ks["sphericity"], "ks_volume": ks["volume"]}


def _table(stage, res):
    from grainforge.report import TRADEOFF_AXES

    err_key = TRADEOFF_AXES[stage][0]
    print(f"\n### {stage}\n")
    names = sorted({k for knob in res["knobs"] for p in knob["points"] for k in p["errors"]})
    print("| knob | setting | seconds | cost | " + " | ".join(names) + " |")
    print("|---|---|---|---|" + "---|" * len(names))
    for knob in res["knobs"]:
        for p in knob["points"]:
            mark = " (default)" if p["default"] else ""
            vals = " | ".join(f"{p['errors'].get(n, float('nan')):.4g}" for n in names)
            print(f"| {knob['knob']} | {p['setting']}{mark} | {p['seconds']:.2f} | {p['cost']:.4g} | {vals} |")
    print(f"\n(plotted: {err_key} against seconds)", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny grids, two settings per stage")
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--seeds", type=int, default=3, help="seeds of generate and settle (medians over them)")
    p.add_argument("--update", action="store_true", help="keep the other stages of the JSON already in --out")
    args = p.parse_args(argv)

    from grainforge.report import plot_tradeoffs

    bench = Bench(args.quick, seeds=tuple(range(1, 1 + (1 if args.quick else args.seeds))))
    out = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()}, {len(__import__('os').sched_getaffinity(0))} cores, {platform.system()}",
        "command": "python benchmarks/tradeoffs.py" + (" --quick" if args.quick else ""),
        "scan": "grainforge:snow",
        "quick": args.quick,
        "seeds": list(bench.seeds),
        "stages": {},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    if args.update and (args.out / "tradeoffs.json").is_file():  # each stage keeps the date it was measured
        old = json.loads((args.out / "tradeoffs.json").read_text())
        out["stages"] = old["stages"]
        out["dates"] = old.get("dates", {name: old["date"] for name in old["stages"]})
    if (args.out / "tradeoffs.json").is_file():  # curves other scripts measure (mechanics.py's "study") stay
        old = json.loads((args.out / "tradeoffs.json").read_text())
        for name, curve in old.get("stages", {}).items():
            if name not in STAGES:
                out["stages"][name] = curve
                out.setdefault("dates", {})[name] = old.get("dates", {}).get(name, old.get("date"))
    for stage in [s for s in STAGES if s in args.stages]:
        out.setdefault("dates", {})[stage] = out["date"]
        t0 = time.perf_counter()
        res = getattr(bench, stage)()
        res["seconds"] = time.perf_counter() - t0
        out["stages"][stage] = res
        _table(stage, res)
        plot_tradeoffs(out, args.out / f"tradeoffs_{stage}.png", stages=[stage], errors=PANELS)
        (args.out / "tradeoffs.json").write_text(json.dumps(out, indent=1) + "\n")
    print(f"\nwrote {args.out / 'tradeoffs.json'} and {len(out['stages'])} figures", flush=True)


if __name__ == "__main__":
    main()
