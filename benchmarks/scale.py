"""One pack in blocks on a Dask LocalCluster against the same pack in one piece.

The 3000-grain cylinder of the snow scan (240 x 260 x 260, the demo's template 32 and overlap 8): one piece over three
seeds (the seed-to-seed spread), and the blocked pack (4 slabs of 60 along z: two phases of two blocks) in this
process (one worker) and on a LocalCluster of two workers (as `[parallel] workers = 2` starts it), and on the two
workers with another seed. Per run: seconds, grains, porosity and S2 error, the KS distance of every shape
descriptor against the scan, the porosity within the overlap of the block faces against the rest, and the grains
ending flat at the faces (measured at the same planes in the one-piece packs: there, no face exists). Per block:
seconds, CPU seconds and the worker's peak resident memory; Dask's task stream: compute against transfer.

With ``--grains N``: one generated pack of about N grains (the 3000-grain cylinder scaled in every direction) in
blocks (``block = "auto"``) on ``--workers`` workers, then its bodies (10-sphere clumps and meshes, a pool of this
machine's cores): the seconds of both, every worker's peak resident memory, this process's, and the pack against the
scan (writes benchmarks/results/scale_large.md and .json, or ``--name``'s; about 100 000 grains: hours).

Run:  python benchmarks/scale.py [--quick]     (writes benchmarks/results/scale.md and scale.json)
      python benchmarks/scale.py --grains 100000 [--workers 2]
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _sample():
    import grainforge.data
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment

    return from_segmentation(segment(grainforge.data.snow()))


def _faces_porosity(pack, faces, overlap):
    near = np.zeros(pack.labels.shape[0], bool)
    for z in faces:
        near[max(0, z - overlap) : z + overlap] = True
    solid, m = pack.labels > 0, pack.mask
    return float(1 - solid[near][m[near]].mean()), float(1 - solid[~near][m[~near]].mean())


def _flat_ends(labels, faces, least=30):
    """Grains ending flat at the planes ``faces``: at least ``least`` voxels in the layer on one side, none in the
    layer on the other."""
    n = 0
    for z in faces:
        for a, b in ((labels[z - 1], labels[z]), (labels[z], labels[z - 1])):
            ids, counts = np.unique(a[a > 0], return_counts=True)
            n += np.setdiff1d(ids[counts >= least], b).size
    return n


def _row(name, sample, pack, seconds, faces, overlap, extra=None):
    from grainforge.metrics import pack_errors

    e = pack_errors(sample, pack)
    near, away = _faces_porosity(pack, faces, overlap)
    row = {
        "run": name,
        "seconds": seconds,
        "grains": pack.n_grains,
        "seam_cut": int(pack.seam_cut.sum()),
        "porosity_err": e["porosity"] - e["scan_porosity"],
        "s2_err": e["s2_max_abs_error"],
        **{f"ks_{k}": v for k, v in e["ks"].items()},
        "porosity_faces": near,
        "porosity_away": away,
        "flat_ends": _flat_ends(pack.labels, faces),
    }
    row.update(extra or {})
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 128 x 140 x 140 cylinder (slabs of 32)")
    ap.add_argument("--grains", type=int, help="one blocked pack of about this many grains, and its bodies")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster workers for --grains")
    ap.add_argument("--no-bodies", action="store_true", help="--grains: the pack alone, no bodies")
    ap.add_argument("--name", default="scale_large", help="--grains: the results' file name in benchmarks/results")
    args = ap.parse_args()
    if args.grains:
        return large(args)
    from distributed import get_task_stream

    from grainforge.cluster import check_parallel, dask_client
    from grainforge.generate import GenerateOptions, cylinder_mask, generate
    from grainforge.generate.blocks import generate_blocked, plan_blocks

    shape, slab = ((128, 140, 140), 32) if args.quick else ((240, 260, 260), 60)
    opts = GenerateOptions(template=32, overlap=8)
    mask = cylinder_mask(shape)
    sample = _sample()
    blocks = plan_blocks(shape, (32,) * 3, (8,) * 3, [slab, shape[1], shape[2]])
    faces = sorted({b.core[0][0] for b in blocks} - {0})
    rows, per_block = [], []
    for seed in (1, 2, 3):
        t0 = time.perf_counter()
        pack = generate(sample, mask, opts, rng=seed)
        rows.append(_row(f"one piece, seed {seed}", sample, pack, time.perf_counter() - t0, faces, 8))
        print(rows[-1], flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="grainforge-scale-"))
    try:
        info = {}
        t0 = time.perf_counter()
        alone = generate_blocked(sample, mask, opts, blocks, seed=1, store=tmp / "one", info=info)
        rows.append(_row("blocks, 1 worker (this process)", sample, alone, time.perf_counter() - t0, faces, 8))
        per_block += [
            dict(workers=1, **json.loads(p.read_text())) for p in sorted((tmp / "one" / "records").glob("*.json"))
        ]
        print(rows[-1], flush=True)
        with dask_client(check_parallel({"workers": 2})) as c:  # the cluster a scene's [parallel] workers = 2 starts
            c.run(lambda: None)
            with get_task_stream(c) as ts:
                t0 = time.perf_counter()
                two = generate_blocked(sample, mask, opts, blocks, seed=1, store=tmp / "two", client=c)
                sec = time.perf_counter() - t0
            stream = {"compute": 0.0, "transfer": 0.0, "deserialize": 0.0, "other": 0.0}
            for task in ts.data:
                for ss in task["startstops"]:
                    kind = ss["action"] if ss["action"] in stream else "other"
                    stream[kind] += ss["stop"] - ss["start"]
            rows.append(_row("blocks, 2 workers (LocalCluster)", sample, two, sec, faces, 8,
                             {"same_pack_as_1_worker": bool(np.array_equal(alone.labels, two.labels))}))  # fmt: skip
            print(rows[-1], flush=True)
            t0 = time.perf_counter()
            other = generate_blocked(sample, mask, opts, blocks, seed=2, store=tmp / "seed2", client=c)
            rows.append(_row("blocks, 2 workers, seed 2", sample, other, time.perf_counter() - t0, faces, 8))
            print(rows[-1], flush=True)
        per_block += [
            dict(workers=2, **json.loads(p.read_text())) for p in sorted((tmp / "two" / "records").glob("*.json"))
        ]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    serial = rows[0]["seconds"]
    for r in rows:
        r["speed_up"] = serial / r["seconds"]
        r["speed_up_vs_1_worker"] = rows[3]["seconds"] / r["seconds"]
    report(rows, per_block, stream, shape, slab, args)


def _central(pack):
    """The pack's central box of half its size each way (an eighth of it) as a pack of its own: its grains cut by
    the box's faces count as cut by its wall, so the shape statistics take the grains inside it whole."""
    from skimage.segmentation import relabel_sequential

    from grainforge.generate import Pack
    from grainforge.generate.cut import seam_flags
    from grainforge.generate.wall import wall_flags

    box = tuple(slice(n // 4, n // 4 + n // 2) for n in pack.labels.shape)
    labels, _, _ = relabel_sequential(pack.labels[box])
    mask, seam = pack.mask[box], pack.seam[box]
    return Pack(labels=labels, mask=mask, spacing=pack.spacing, seam=seam, disagreement=pack.disagreement[box],
                seam_cut=seam_flags(labels, seam), wall_cut=wall_flags(labels, mask), patches=0)  # fmt: skip


def large(args):
    """One blocked pack of about ``args.grains`` grains and its bodies: seconds, memory, statistics."""
    import resource

    from grainforge.bodies import build_bodies
    from grainforge.cluster import check_parallel, dask_client
    from grainforge.generate import GenerateOptions, cylinder_mask
    from grainforge.generate.blocks import generate_blocked, plan_blocks
    from grainforge.metrics import pack_errors

    f = (args.grains / 3149.0) ** (1.0 / 3.0)  # 3149 grains in 240 x 260 x 260 (this file's one-piece seed 1)
    shape = (int(round(240 * f)), int(round(260 * f)), int(round(260 * f)))
    opts = GenerateOptions(template=32, overlap=8)
    sample = _sample()
    blocks = plan_blocks(shape, (32,) * 3, (8,) * 3, "auto")
    tmp = Path(tempfile.mkdtemp(prefix="grainforge-scale-"))
    try:
        info = {}
        with dask_client(check_parallel({"workers": args.workers})) as c:
            t0 = time.perf_counter()
            pack = generate_blocked(sample, cylinder_mask(shape), opts, blocks, seed=1, store=tmp / "s", client=c,
                                    info=info, progress=True)  # fmt: skip
            gen_s = time.perf_counter() - t0
        recs = [json.loads(p.read_text()) for p in (tmp / "s" / "records").glob("*.json")]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    e = pack_errors(sample, _central(pack), progress=True)  # S2 by FFT over the whole grid would take ~60 bytes a voxel
    errors_s = time.perf_counter() - t0
    n_bodies = bodies_s = None
    if not args.no_bodies:
        t0 = time.perf_counter()
        n_bodies = len(build_bodies(pack.labels, spacing=pack.spacing, spheres=10, mesh_faces=300, progress=True))
        bodies_s = time.perf_counter() - t0
    worker_peak = {}
    for r in recs:
        worker_peak[r["pid"]] = max(worker_peak.get(r["pid"], 0.0), r["peak_rss_mb"])
    row = {
        "grid": list(shape), "blocks": len(blocks), "workers": args.workers, "grains": pack.n_grains,
        "bodies": n_bodies, "generate_s": gen_s, "statistics_s": errors_s, "bodies_s": bodies_s,
        "reused_blocks": info["reused"],
        "worker_peak_mb": sorted(worker_peak.values()),
        "this_process_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "porosity": pack.porosity, "scan_porosity": e["scan_porosity"],
        "central_eighth": {"porosity_err": e["porosity"] - e["scan_porosity"], "s2_err": e["s2_max_abs_error"],
                           "ks": e["ks"]},
    }  # fmt: skip
    date = datetime.date.today().isoformat()
    text = (
        f"*Measured {date}; reproduce with `python benchmarks/scale.py --grains {args.grains} --workers "
        f"{args.workers}{' --no-bodies' if args.no_bodies else ''}"
        f"{'' if args.name == 'scale_large' else ' --name ' + args.name}`, alone.*\n\n"
        + "\n".join(f"- {k}: {v}" for k, v in row.items())
        + "\n"
    )
    print(text)
    (HERE / "results" / f"{args.name}.md").write_text(text)
    (HERE / "results" / f"{args.name}.json").write_text(json.dumps({"date": date, **row}, indent=1, default=str))


def report(rows, per_block, stream, shape, slab, args):
    date = datetime.date.today().isoformat()
    ks_keys = [k for k in rows[0] if k.startswith("ks_")]
    head = ["run", "seconds", "speed-up (one piece / blocks on 1)", "grains", "seam-cut", "porosity err", "S2 err",
            *ks_keys, "porosity at faces / away", "flat ends at faces"]  # fmt: skip
    lines = [
        f"*Measured {date}; reproduce with `python benchmarks/scale.py{' --quick' if args.quick else ''}`, alone.* "
        f"Grid {shape[0]} x {shape[1]} x {shape[2]} (cylinder), template 32, overlap 8; blocks: slabs of {slab} "
        f"along z.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        vals = [r["run"], f"{r['seconds']:.0f}", f"{r['speed_up']:.2f} / {r['speed_up_vs_1_worker']:.2f}",
                str(r["grains"]), str(r["seam_cut"]), f"{r['porosity_err']:+.4f}", f"{r['s2_err']:.4f}",
                *(f"{r[k]:.3f}" for k in ks_keys), f"{r['porosity_faces']:.3f} / {r['porosity_away']:.3f}",
                str(r["flat_ends"])]  # fmt: skip
        lines.append("| " + " | ".join(vals) + " |")
    lines += [
        "",
        "| workers | block | phase seconds | CPU seconds | peak resident MB (worker) |",
        "|---|---|---|---|---|",
    ]
    for b in per_block:
        lines.append(
            f"| {b['workers']} | {b['index']} | {b['seconds']:.1f} | {b['cpu_seconds']:.1f} | {b['peak_rss_mb']:.0f} |"
        )
    serial = [r for r in rows if r["run"].startswith("one piece")]
    lines += [
        "",
        "Against the one-piece spread (min - max over its seeds); a blocked value at or below the max is in it:",
        "",
    ]
    for k in ["porosity_err", "s2_err", *ks_keys, "flat_ends"]:
        values = [abs(r[k]) if k == "porosity_err" else r[k] for r in rows]
        lo, hi = min(values[: len(serial)]), max(values[: len(serial)])
        blocked = values[len(serial) :]
        lines.append(f"- {k}: one piece {lo:.3f} - {hi:.3f}; blocks " + ", ".join(
            f"{v:.3f} ({'in' if v <= hi else 'OUT'})" for v in blocked))  # fmt: skip
    total = sum(stream.values())
    lines += [
        "",
        "Dask's task stream on 2 workers (seconds summed over tasks): "
        + ", ".join(f"{k} {v:.2f}" for k, v in stream.items())
        + (
            f" (transfer and deserialisation {100 * (stream['transfer'] + stream['deserialize']) / total:.2f} %)"
            if total
            else ""
        ),  # fmt: skip
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    name = "scale_quick" if args.quick else "scale"
    (HERE / "results" / f"{name}.md").write_text(text)
    (HERE / "results" / f"{name}.json").write_text(
        json.dumps({"date": date, "rows": rows, "blocks": per_block, "stream": stream}, indent=1, default=str)
    )


if __name__ == "__main__":
    main()
