"""Does a generated pack behave like the scan? The same drained triaxial on the scan's own grains and on packs
generated from it, and what the test's settings and the clumps' spheres change.

The reference: the snow scan's grains as bodies (24-sphere clumps) at their scanned positions; the cube of
``--size`` median grain diameters in the middle of the scan (the grains whose centroids lie in it); their
overlaps removed by `grainforge.settle.relax`; the triaxial of `grainforge.study` (isotropic consolidation to
100 kPa, drained compression along z to 20 % at an inertial number of 1e-3, Hertz-Mindlin, friction 0.5,
E = 2e8 Pa). The generated packs: ``--packs`` packs of the scan's size from `grainforge.generate` (seeds 1, 2,
...), each treated the same. Then, on the reference: the triaxial at half the strain rate, and the clumps of
1, 4, 8, 16 and 40 spheres. One row per run: bodies, the cell's porosity after consolidation, the peak and
critical-state friction angles, the largest dilatancy angle, E50, the largest inertial number, steps, seconds.
Each run alone: run it on an idle machine (about 30 minutes here).

With ``--subvolumes``: the same triaxial on four cubes of the scan's own grains against alternate corners of the
scan (each a d50 in from its faces; they overlap: their spread is a lower bound of the scan's own), the yardstick
of the scan-against-generated differences (benchmarks/results/mechanics_subvolumes.md and .json).

With ``--large``: ``--packs`` (default 2) generated packs of about 3000 grains (240 x 260 x 260 voxels), the cube of
``--large-size`` d50 (default 10) in the middle of each, the same triaxial in LAMMPS on 2 ranks (YADE would take
hours); beside them the scan's 5-d50 cell in LAMMPS (benchmarks/results/mechanics_large.md and .json).

With ``--engines``: the reference and ``--packs`` generated packs (default 2) each in YADE (2 threads) and in
LAMMPS (1 rank), the same bodies and the same Hertz-Mindlin law; the table puts the two side by side
(benchmarks/results/mechanics_engines.md and .json).

Run:  python benchmarks/mechanics.py [--packs 5] [--size 5] [--spheres 1 4 8 16 40] [--quick]
      [--json benchmarks/results/mechanics.json] [--markdown benchmarks/results/mechanics.md]
      [--tradeoffs benchmarks/results/tradeoffs.json] [--from-json JSON]
      python benchmarks/mechanics.py --engines [--packs 2]
      python benchmarks/mechanics.py --subvolumes
      python benchmarks/mechanics.py --large [--packs 2] [--large-size 10] [--seeds 2 --append]
(the clump sweep becomes the "study" curve of the report's error-against-run-time page, in tradeoffs.json)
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
sys.path.insert(0, str(HERE.parent))

import grainforge.data  # noqa: E402
from grainforge import containers  # noqa: E402
from grainforge.bodies import build_bodies, moved  # noqa: E402
from grainforge.generate import generate  # noqa: E402
from grainforge.sample import from_segmentation  # noqa: E402
from grainforge.segment import segment  # noqa: E402
from grainforge.settle.start import build_poses, relax  # noqa: E402
from grainforge.study import cut_cell, run_study  # noqa: E402

#: the demo's test: E 2000 times the confining stress
TEST = dict(test="triaxial", confining=1e5, strain=0.2, inertial_number=1e-3, young=2e8, friction=0.5, threads=2)
UNIT = 1e-3  # metres per voxel, as the demo
CURVES = HERE / "results" / "mechanics"  # each run's study.csv


def scan_segmentation():
    """The snow scan and its segmentation (the demo's settings): (image, Segmentation)."""
    snow = grainforge.data.snow().data
    return snow, segment(snow, threshold="otsu", denoise=3, min_size=32, h=0.5, sigma=1.0, split_by="distance")


def generated(sample, shape, seed: int):
    """A pack generated from ``sample`` in a box of ``shape`` with the demo's generation settings."""
    return generate(sample, shape, template=32, overlap=8, k=4, levels=2, rng=seed)


def cell_of(labels, size: float, spheres: int, workdir: Path, corner=None):
    """The cube of ``size`` d50 in the middle of a labelled image (or against its ``corner``: a 0/1 per axis x, y, z,
    one d50 in from the image's faces) as relaxed bodies; (bodies, relax seconds)."""
    bodies = build_bodies(labels, spacing=1.0, spheres=spheres, mesh_faces=None, progress=False)
    bodies = moved(bodies, build_poses(bodies, 1.0))
    d50 = float(np.median(2 * bodies.equivalent_radius))
    extent = np.array(labels.shape[::-1], float)
    mid = extent / 2
    if corner is not None:
        half = 0.5 * size * d50 + d50  # the cube's half side and a d50 from the image's faces
        mid = np.where(np.asarray(corner) > 0, extent - half, half)
    lo, hi = mid - 0.5 * size * d50, mid + 0.5 * size * d50
    cell = cut_cell(bodies, lo, hi)
    pad = float(d50)
    a = (cell.centers - cell.radii[:, None]).min(0) - pad
    b = (cell.centers + cell.radii[:, None]).max(0) + pad
    box = containers.box(*(b - a), origin=a)
    t = time.perf_counter()
    r = relax(cell, box, build_poses_identity(cell))
    return moved(cell, r.poses), time.perf_counter() - t


def build_poses_identity(bodies):
    poses = np.zeros((len(bodies), 7))
    poses[:, :3] = bodies.centroid
    poses[:, 3] = 1.0
    return poses


def _quantities(q: dict) -> dict:
    """A row's columns from `grainforge.study.triaxial_quantities`."""
    return {
        "phi_peak": q["friction_angle_peak"],
        "phi_critical": q["friction_angle_critical"],
        "drift": q["critical_drift"],
        "psi_max": q["dilatancy_angle"],
        "e50_mpa": q["e50"] / 1e6,
        "q_p_peak": q["stress_ratio_peak"],
    }


def triaxial(label: str, cell, workdir: Path, **over) -> dict:
    t = time.perf_counter()
    name = label.replace(" ", "_").replace(",", "")
    res = run_study(cell, workdir=workdir / name, unit=UNIT, **{**TEST, **over})
    CURVES.mkdir(parents=True, exist_ok=True)
    res.save(workdir / name)
    (CURVES / f"{name}.csv").write_bytes((workdir / name / "study.csv").read_bytes())
    q, c = res.quantities, res.curve
    shear = next(i for i, s in enumerate(c["stage"]) if s == "shear")
    row = {
        "run": label,
        "bodies": len(cell),
        "spheres": int(cell.radii.size),
        "porosity": float(c["porosity"][shear]),
        **_quantities(q),
        "inertial": q["inertial_number"],
        "steps": res.meta["steps"],
        "seconds": round(time.perf_counter() - t, 1),
        "flags": "; ".join(res.flags),
    }
    print(json.dumps(row), flush=True)
    return row


def rederive(row: dict) -> dict:
    """A run's quantities derived again from its saved curve (``results/mechanics/NAME.csv``), by this checkout's
    `grainforge.study.triaxial_quantities`."""
    import csv

    from grainforge.study import triaxial_quantities

    path = CURVES / f"{row['run'].replace(' ', '_').replace(',', '')}.csv"
    if not path.is_file():
        return row
    shear = [r for r in csv.DictReader(path.open()) if r["stage"] == "shear"]
    keys = ("axial_strain", "volumetric_strain", "sigma_x", "sigma_y", "sigma_z", "p", "q", "inertial_number")
    q = triaxial_quantities({k: np.array([float(r[k]) for r in shear]) for k in keys}, confining=TEST["confining"])
    return {**row, **_quantities(q)}


def tradeoff_curve(rows, settings) -> dict:
    """The study's curve for the report's "Error against run time" (``tradeoffs.json``'s ``stages.study``): the
    scan's triaxial per clump spheres, its errors against the finest clumps', its seconds per body."""
    sweep = {24: rows[0]}
    for r in settings:
        if r["run"].endswith(" spheres"):
            sweep[int(r["run"].split(",")[1].split()[0])] = r
    finest = sweep[max(sweep)]
    points = []
    for n, r in sorted(sweep.items()):
        points.append(
            {
                "setting": n,
                "seconds": r["seconds"],
                "cost": r["seconds"] / r["bodies"],
                "default": n == 24,
                "errors": {
                    "phi_peak_error": abs(r["phi_peak"] - finest["phi_peak"]),
                    "phi_critical_error": abs(r["phi_critical"] - finest["phi_critical"]),
                    "e50_error": abs(r["e50_mpa"] / finest["e50_mpa"] - 1.0),
                    "steps": r["steps"],
                },
            }
        )
    return {"grains": rows[0]["bodies"], "demo": 24, "knobs": [{"knob": "spheres", "default": 24, "points": points}]}


def update_tradeoffs(path: Path, curve: dict) -> None:
    """Put the study's curve into benchmarks/tradeoffs.py's JSON (its other stages left as they are)."""
    data = json.loads(path.read_text()) if path.is_file() else {"stages": {}}
    data.setdefault("stages", {})["study"] = curve
    data.setdefault("dates", {})["study"] = date.today().isoformat()
    path.write_text(json.dumps(data, indent=1))


def _table(title, rows, keys) -> str:
    out = [f"### {title}", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        out.append("| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--packs", type=int, default=5)
    ap.add_argument("--size", type=float, default=5.0)
    ap.add_argument("--spheres", type=int, nargs="*", default=[1, 4, 8, 16, 40])
    ap.add_argument("--quick", action="store_true", help="one pack, strain 0.05, no sweeps")
    ap.add_argument("--json", default=str(HERE / "results" / "mechanics.json"))
    ap.add_argument("--markdown", default=str(HERE / "results" / "mechanics.md"))
    ap.add_argument("--tradeoffs", default=str(HERE / "results" / "tradeoffs.json"), help="'' for none")
    ap.add_argument("--from-json", help="no runs: the tables and the tradeoff curve from this JSON of an earlier run")
    ap.add_argument("--engines", action="store_true", help="YADE against LAMMPS on the same cells")
    ap.add_argument("--subvolumes", action="store_true", help="the scan's corner cubes: its own spread")
    ap.add_argument("--large", action="store_true", help="3000-grain packs' larger cells in LAMMPS")
    ap.add_argument("--large-size", type=float, default=10.0)
    ap.add_argument("--seeds", type=int, nargs="*", help="with --large: these packs' seeds (default 1 to --packs)")
    ap.add_argument("--append", action="store_true", help="with --large: keep the saved rows of other seeds")
    a = ap.parse_args()
    if a.large:
        large(a)
        return
    if a.engines:
        engines(a)
        return
    if a.subvolumes:
        subvolumes(a)
        return
    if a.from_json:
        old = json.loads(Path(a.from_json).read_text())
        report([rederive(r) for r in old["rows"]], [rederive(r) for r in old["settings"]], a)
        return
    if a.quick:
        TEST["strain"] = 0.05
        a.packs, a.spheres = 1, []
    snow, seg = scan_segmentation()
    sample = from_segmentation(seg)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        ref, ref_relax = cell_of(seg.labels, a.size, 24, work)
        rows.append(triaxial("scan", ref, work))
        for seed in range(1, a.packs + 1):
            pack = generated(sample, snow.shape, seed)
            cell, _ = cell_of(pack.labels, a.size, 24, work)
            rows.append(triaxial(f"generated {seed}", cell, work))
        settings = []
        if not a.quick:
            settings.append(triaxial("scan, half the strain rate", ref, work, inertial_number=5e-4))
            for n in a.spheres:
                cell, _ = cell_of(seg.labels, a.size, n, work)
                settings.append(triaxial(f"scan, {n} spheres", cell, work))
    report(rows, settings, a)


def middle_crop(labels, size: float):
    """The labels of the grains whose voxels' centroid lies in the middle cube of ``size`` d50 (d50 from the label
    volumes), cropped to that cube and one d50 around it: bodies are built for those grains only."""
    from scipy import ndimage

    ids = np.unique(labels)
    ids = ids[ids > 0]
    vol = ndimage.sum_labels(np.ones_like(labels, np.int8), labels, ids)
    d50 = float(np.median((6.0 * vol / np.pi) ** (1.0 / 3.0)))
    cz = np.array(ndimage.center_of_mass(np.ones_like(labels, np.int8), labels, ids))  # (z, y, x)
    mid = np.array(labels.shape, float) / 2
    inside = np.all(np.abs(cz - mid) <= 0.5 * size * d50, axis=1)
    lo = np.maximum((mid - (0.5 * size + 1.5) * d50).astype(int), 0)
    hi = np.minimum((mid + (0.5 * size + 1.5) * d50).astype(int) + 1, labels.shape)
    crop = labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].copy()
    crop[~np.isin(crop, ids[inside])] = 0
    return crop, int(inside.sum()), d50


def large(a) -> None:
    """Packs of about 3000 grains, a cube of ``--large-size`` d50 from each, in LAMMPS on 2 ranks."""
    packs = a.packs if "--packs" in sys.argv else 2
    seeds = a.seeds or list(range(1, packs + 1))
    json_path = HERE / "results" / "mechanics_large.json"
    kept = json.loads(json_path.read_text())["rows"] if a.append and json_path.exists() else []
    snow, seg = scan_segmentation()
    sample = from_segmentation(seg)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if not any(r["run"] == "scan lammps" for r in kept):
            ref, _ = cell_of(seg.labels, a.size, 24, work)
            rows.append(triaxial("scan lammps", ref, work, engine="lammps", threads=2))
        for seed in seeds:
            t = time.perf_counter()
            pack = generated(sample, (240, 260, 260), seed)
            grains = int(len(np.unique(pack.labels)) - 1)
            crop, _, _ = middle_crop(pack.labels, a.large_size)
            cell, _ = cell_of(crop, a.large_size, 24, work)
            print(f"pack {seed}: {grains} grains, generated and cut in {time.perf_counter() - t:.0f} s", flush=True)
            row = triaxial(f"generated {seed} ({grains} grains) lammps", cell, work, engine="lammps", threads=2)
            rows.append({**row, "pack_grains": grains, "seed": seed})
    new = {r.get("seed", r["run"]) for r in rows}
    rows = [r for r in kept if r.get("seed", r["run"]) not in new] + rows
    rows.sort(key=lambda r: (r["run"] != "scan lammps", r.get("seed", 0)))
    cols = ["run", "bodies", "spheres", "porosity", "phi_peak", "phi_critical", "drift", "psi_max", "e50_mpa"]
    cols += ["inertial", "steps", "seconds", "flags"]
    md = [f"*Measured {date.today().isoformat()}; reproduce with `python benchmarks/mechanics.py --large`*", ""]
    md.append(_table(f"cubes of {a.large_size:g} d50 from 3000-grain packs, LAMMPS on 2 ranks", rows, cols))
    text = "\n".join(md) + "\n"
    print(text)
    (HERE / "results" / "mechanics_large.md").write_text(text)
    out = {"rows": rows, "test": TEST, "size": a.large_size}
    json_path.write_text(json.dumps(out, indent=1))


#: the corner cubes of --subvolumes: alternate corners (x, y, z), no two on one face's diagonal
CORNERS = ((0, 0, 0), (1, 1, 0), (1, 0, 1), (0, 1, 1))


def subvolumes(a) -> None:
    """The scan's corner cubes in the same triaxial as the reference: the scan's own spread."""
    snow, seg = scan_segmentation()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        ids = []
        for corner in CORNERS:
            cell, _ = cell_of(seg.labels, a.size, 24, work, corner=corner)
            ids.append(set(cell.labels.tolist()))
            rows.append(triaxial("scan corner " + "".join(map(str, corner)), cell, work))
    shared = [len(ids[i] & ids[j]) / min(len(ids[i]), len(ids[j])) for i in range(4) for j in range(i + 1, 4)]
    keys = ["phi_peak", "phi_critical", "psi_max", "e50_mpa", "porosity"]
    spread = {k: {"mean": float(np.mean([r[k] for r in rows])), "std": float(np.std([r[k] for r in rows], ddof=1))}
              for k in keys}  # fmt: skip
    cols = ["run", "bodies", "porosity", "phi_peak", "phi_critical", "drift", "psi_max", "e50_mpa", "steps", "seconds"]
    md = [f"*Measured {date.today().isoformat()}; reproduce with `python benchmarks/mechanics.py --subvolumes`*", ""]
    md.append(_table("the scan's corner cubes, the same triaxial", rows, cols))
    md += ["", f"The cubes share {min(shared):.0%} to {max(shared):.0%} of their grains pairwise.", ""]
    md += ["| quantity | mean | std |", "|---|---|---|"]
    md += [f"| {k} | {spread[k]['mean']:.4g} | {spread[k]['std']:.3g} |" for k in keys]
    text = "\n".join(md) + "\n"
    print(text)
    (HERE / "results" / "mechanics_subvolumes.md").write_text(text)
    out = {"rows": rows, "spread": spread, "shared": shared, "test": TEST}
    (HERE / "results" / "mechanics_subvolumes.json").write_text(json.dumps(out, indent=1))


def engines(a) -> None:
    """The scan's cell and generated packs' cells, each in YADE and in LAMMPS: the engines side by side."""
    packs = a.packs if "--packs" in sys.argv else 2
    snow, seg = scan_segmentation()
    sample = from_segmentation(seg)
    pairs = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cells = [("scan", cell_of(seg.labels, a.size, 24, work)[0])]
        for seed in range(1, packs + 1):
            pack = generated(sample, snow.shape, seed)
            cells.append((f"generated {seed}", cell_of(pack.labels, a.size, 24, work)[0]))
        for name, cell in cells:
            y = triaxial(f"{name} yade", cell, work, engine="yade", threads=2)
            lmp = triaxial(f"{name} lammps", cell, work, engine="lammps", threads=1)
            pairs.append((name, y, lmp))
    keys = ["porosity", "phi_peak", "phi_critical", "psi_max", "e50_mpa", "steps", "seconds"]
    md = [
        f"*Measured {date.today().isoformat()}; reproduce with `python benchmarks/mechanics.py --engines`*",
        "",
        "| cell | bodies | " + " | ".join(f"{k} YADE | {k} LAMMPS" for k in keys) + " | disagree |",
        "|---|---|" + "---|---|" * len(keys) + "---|",
    ]
    for name, y, lmp in pairs:
        off = []
        if abs(y["phi_peak"] - lmp["phi_peak"]) > 2.0:
            off.append(f"phi_peak by {lmp['phi_peak'] - y['phi_peak']:+.1f} deg")
        if abs(lmp["e50_mpa"] / y["e50_mpa"] - 1.0) > 0.15:
            off.append(f"E50 by {lmp['e50_mpa'] / y['e50_mpa'] - 1.0:+.0%}")
        cells_md = " | ".join(f"{y[k]:.4g} | {lmp[k]:.4g}" for k in keys)
        md.append(f"| {name} | {y['bodies']} | {cells_md} | {'; '.join(off) or 'no'} |")
    text = "\n".join(md) + "\n"
    print(text)
    (HERE / "results" / "mechanics_engines.md").write_text(text)
    out = [{"cell": n, "yade": y, "lammps": lmp} for n, y, lmp in pairs]
    (HERE / "results" / "mechanics_engines.json").write_text(json.dumps({"pairs": out, "test": TEST}, indent=1))


def report(rows, settings, a) -> None:
    """The tables (markdown), the JSON and the tradeoff curve of the runs."""
    gen = [r for r in rows if r["run"].startswith("generated")]
    keys = ["phi_peak", "phi_critical", "psi_max", "e50_mpa", "porosity"]

    def sd(k):
        return float(np.std([r[k] for r in gen], ddof=1)) if len(gen) > 1 else 0.0

    spread = {k: {"mean": float(np.mean([r[k] for r in gen])), "std": sd(k)} for k in keys}
    cols = ["run", "bodies", "spheres", "porosity", "phi_peak", "phi_critical", "drift", "psi_max", "e50_mpa"]
    cols += ["q_p_peak", "inertial", "steps", "seconds", "flags"]
    md = [f"*Measured {date.today().isoformat()}; reproduce with `python benchmarks/mechanics.py`*", ""]
    md.append(_table("the scan's grains and packs generated from it, the same triaxial", rows, cols))
    md += ["", "| quantity | scan | generated: mean | std | (scan - mean) / std |", "|---|---|---|---|---|"]
    for k in keys:
        s, m = rows[0][k], spread[k]
        z = (s - m["mean"]) / m["std"] if m["std"] > 0 else float("nan")
        md.append(f"| {k} | {s:.4g} | {m['mean']:.4g} | {m['std']:.3g} | {z:.2f} |")
    if settings:
        md += ["", _table("the reference's test settings and clump spheres", [rows[0], *settings], cols)]
    text = "\n".join(md) + "\n"
    print(text)
    Path(a.markdown).write_text(text)
    Path(a.json).write_text(json.dumps({"rows": rows, "settings": settings, "spread": spread, "test": TEST}, indent=1))
    if a.tradeoffs and any(r["run"].endswith(" spheres") for r in settings):
        update_tradeoffs(Path(a.tradeoffs), tradeoff_curve(rows, settings))


if __name__ == "__main__":
    main()
