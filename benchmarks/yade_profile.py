"""Where YADE's time goes in a settle: the demo's own settle inputs (clumps, exact mass, walls, start poses)
run for a fixed number of steps with YADE's engine timing on, with the clumps' contact-free ghost members in
the collider or left out of it, on one and two OpenMP threads. Prints a table and writes
``benchmarks/results/yade_profile.json``.

    python benchmarks/yade_profile.py [--engine-dir out/snow/.cache/settle-*/engine] [--steps 3000]

Run ``make demo`` first (or give the ``engine`` folder of any YADE settle). Each run alone on the machine;
the settled test is switched off (kinetic 0) so every run makes exactly ``--steps`` steps.
"""

from __future__ import annotations

import argparse
import glob
import json
import shutil
import tempfile
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def one(src: Path, steps: int, threads: int, ghost_bounds: bool) -> dict:
    from grainforge.engines.process import resource
    from grainforge.engines.yade import run_yade

    with tempfile.TemporaryDirectory(prefix="gf-yade-profile-") as tmp:
        work = Path(tmp) / "engine"
        shutil.copytree(src, work, ignore=shutil.ignore_patterns("result.json", "yade.log", "poses.csv"))
        cfg = json.loads((work / "config.json").read_text())
        cfg.update(max_steps=steps, check_every=steps // 2, kinetic=0.0, timing=True, ghost_bounds=ghost_bounds)
        (work / "config.json").write_text(json.dumps(cfg))
        run = run_yade(resource("yade_scripts", "settle.py"), "config.json", workdir=work, threads=threads)
        res = json.loads((work / "result.json").read_text())
    timing = res.get("timing", {})
    total = sum(timing.values()) or 1.0
    shares = {k.split(":", 1)[1]: v / total for k, v in sorted(timing.items(), key=lambda kv: -kv[1])}
    end = np.array([c["p1"] for c in res["clumps"]], float)
    return {
        "threads": threads,
        "ghost_bounds": ghost_bounds,
        "steps": res["steps"],
        "seconds": run.seconds,
        "steps_per_second": res["steps"] / run.seconds,
        "shares": shares,
        "end": end.tolist(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--engine-dir", default=None)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=1, help="runs per setting; the table gives the median")
    args = ap.parse_args(argv)
    found = [args.engine_dir] if args.engine_dir else sorted(glob.glob("out/snow/.cache/settle-*/engine"))
    if not found or not Path(found[-1], "config.json").is_file():
        raise SystemExit("no YADE settle folder: run `make demo` first, or give --engine-dir")
    src = Path(found[-1])
    n_clumps = len(json.loads((src / "result.json").read_text())["clumps"]) if (src / "result.json").exists() else None
    spheres = sum(1 for line in (src / "clumps.txt").read_text().splitlines() if line and not line.startswith("#"))
    rows = []
    for t in (1, 2):
        for g in (True, False):
            runs = [one(src, args.steps, t, g) for _ in range(args.repeat)]
            best = sorted(runs, key=lambda r: r["steps_per_second"])[len(runs) // 2]
            best["all_steps_per_second"] = [r["steps_per_second"] for r in runs]
            rows.append(best)
    d_eq = json.loads((src / "config.json").read_text())["mean_diameter"]
    base = {r["threads"]: np.array(r["end"]) for r in rows if r["ghost_bounds"]}
    print(f"YADE, {n_clumps} clumps, {spheres} member spheres (ghosts not counted), {args.steps} steps, {date.today()}")
    print(
        "| threads | ghosts in the collider | steps/s | sphere-steps/s | vs ghosts in, same threads "
        "| top engines (share of timed) | end poses vs ghosts in (max, d_eq) |"
    )
    print("|---|---|---|---|---|---|---|")
    ref = {r["threads"]: r["steps_per_second"] for r in rows if r["ghost_bounds"]}
    for r in rows:
        moved = float(np.nanmax(np.linalg.norm(np.array(r["end"]) - base[r["threads"]], axis=1))) / d_eq
        top = ", ".join(f"{k} {v:.2f}" for k, v in list(r["shares"].items())[:3])
        r["end_vs_ghosts_in_over_deq"] = moved
        print(
            f"| {r['threads']} | {'yes' if r['ghost_bounds'] else 'no'} | {r['steps_per_second']:.1f} | "
            f"{r['steps_per_second'] * spheres:.3g} | {r['steps_per_second'] / ref[r['threads']]:.2f} | {top} | "
            f"{moved:.2g} |"
        )
    for r in rows:
        r.pop("end")
    out = HERE / "results" / "yade_profile.json"
    record = {"date": str(date.today()), "steps": args.steps, "spheres": spheres, "rows": rows}
    out.write_text(json.dumps(record, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
