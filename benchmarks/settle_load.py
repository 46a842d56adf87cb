"""YADE on a loaded machine: the same settle (a fixed number of steps) alone and beside one busy process at
nice 0, with two OpenMP threads spinning (OMP_WAIT_POLICY=active), two waiting passively (grainforge's
default), one thread, and threads = "auto" (the cores free when the run starts). Prints a table and writes
``benchmarks/results/settle_load.json``.

    python benchmarks/settle_load.py [--bodies out/snow/.cache/bodies-*/bodies.npz] [--steps 8000]

Without ``--bodies``: the snow scan's own grains as 8-sphere clumps. Each run is timed alone on the machine
except for the busy process; medians of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def bodies_of(path):
    from grainforge.bodies import BodySet, build_bodies

    if path:
        return BodySet.load(path)
    import grainforge.data
    from grainforge.segment import segment

    seg = segment(grainforge.data.snow())
    return build_bodies(seg.labels, spacing=seg.spacing, spheres=8, mesh_faces=None, min_voxels=8)


def one(bodies, container, steps, threads, policy):
    from grainforge.engines import Material
    from grainforge.settle import settle

    env_before = os.environ.get("OMP_WAIT_POLICY")
    if policy:
        os.environ["OMP_WAIT_POLICY"] = policy
    else:
        os.environ.pop("OMP_WAIT_POLICY", None)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            res = settle(
                bodies,
                container,
                workdir=tmp,
                engine="yade",
                unit=1e-3,
                material=Material(young=1.3e7),
                max_steps=steps,
                check_every=steps,
                threads=threads,
                rng=0,
            )
            return time.perf_counter() - t, res.steps
    finally:
        if env_before is None:
            os.environ.pop("OMP_WAIT_POLICY", None)
        else:
            os.environ["OMP_WAIT_POLICY"] = env_before


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", help="a bodies.npz (the demo's: out/snow/.cache/bodies-*/bodies.npz)")
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from grainforge import containers

    bodies = bodies_of(args.bodies)
    lo, hi = bodies.centers.min(0), bodies.centers.max(0)
    r = 0.5 * float(max(hi[0] - lo[0], hi[1] - lo[1])) + 3 * float(bodies.equivalent_radius.max())
    cup = containers.cylinder(
        r,
        float(hi[2] - lo[2]) * 1.2,
        centre=(0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])),
        bottom=float(lo[2]) - 2 * float(bodies.equivalent_radius.max()),
    )
    cases = [
        ("2 threads, active wait", 2, "ACTIVE"),
        ("2 threads, passive wait", 2, None),
        ("1 thread", 1, None),
        ('threads = "auto"', "auto", None),
    ]
    rows, out = [], []
    print(
        f"{date.today().isoformat()}: python benchmarks/settle_load.py {' '.join(sys.argv[1:])}; {len(bodies)} bodies, "
        f"{len(bodies.radii)} spheres, {args.steps} steps"
    )
    for load in ("alone", "beside a busy process"):
        busy = None
        if load != "alone":
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(1.0)
        try:
            for name, threads, policy in cases:
                secs = [one(bodies, cup, args.steps, threads, policy)[0] for _ in range(args.repeat)]
                rows.append((load, name, float(np.median(secs)), secs))
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    alone = {name: s for load, name, s, _ in rows if load == "alone"}
    base = alone["2 threads, active wait"]
    print("\n| machine | YADE | seconds (median) | / alone, same setting | / 2 threads alone, active |")
    print("|---|---|---|---|---|")
    for load, name, s, secs in rows:
        print(f"| {load} | {name} | {s:.1f} | {s / alone[name]:.2f} | {s / base:.2f} |")
        out.append({"load": load, "yade": name, "seconds": secs})
    res = HERE / "results" / "settle_load.json"
    res.write_text(
        json.dumps(
            {"date": date.today().isoformat(), "steps": args.steps, "bodies": len(bodies), "runs": out}, indent=1
        )
        + "\n"
    )
    print(f"\nwrote {res}")
