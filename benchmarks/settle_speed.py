"""The settle's speed in each engine on the demo's bodies: where the time goes, and what the generated start saves.

Reads a finished demo (``make demo``: its cached bodies, the refined pack they were built from and the scan),
relaxes the generated arrangement once (`grainforge.settle.relax`, timed), then settles the same bodies from
those poses in each engine given (``yade:THREADS``, ``liggghts``, ``lammps:RANKS``) with the engine's timing on,
and pours them once from a loose cloud in one engine for the steps a pour takes. One row per run: steps,
seconds, sphere-steps per second and per CPU-second (its cores), this machine's rate alone
(`grainforge doctor --rates`, when recorded), the share of the time in each part of the engine, and the
settled interior's porosity, S2 error and fabric against the generated pack (`grainforge.settle.measure_settled`).
Each run alone: run it on an idle machine.

Run:  python benchmarks/settle_speed.py [OUT] [--engines yade:2 liggghts lammps:1 lammps:2] [--pour lammps:2]
      [--body-damping 0.04 0.01] [--max-steps 150000] [--markdown benchmarks/results/settle_speed.md]
(``--body-damping``: LAMMPS on one rank again with a drag on the bodies, `DeckOptions.body_damping`.)
(OUT: the demo's output folder, ``out/snow`` by default.)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _spec(text: str) -> tuple[str, int]:
    engine, _, n = text.partition(":")
    return engine, int(n or 1)


def _shares(costs: dict) -> str:
    """The engine's parts over its loop time, largest first (three at most)."""
    sections = costs.get("sections") or {}
    total = sum(sections.values())
    if not total:
        return ""
    top = sorted(sections.items(), key=lambda kv: -kv[1])[:3]
    return ", ".join(f"{name} {seconds / total:.2f}" for name, seconds in top)


def _row(label, res, packed, spheres, wall_seconds) -> dict:
    m = packed.measures
    cpu = res.pace.get("cpu_seconds") or float("nan")
    return {
        "engine": label,
        "start": res.start,
        "steps": int(res.steps),
        "settled": bool(res.settled),
        "seconds": round(wall_seconds, 1),
        "engine_seconds": round(res.seconds, 1),
        "sphere_steps_per_s": spheres * res.steps / res.seconds,
        "per_cpu_second": spheres * res.steps / cpu if cpu == cpu and cpu > 0 else float("nan"),
        "rate_vs_alone": res.pace.get("rate_vs_alone"),
        "shares": _shares(res.costs),
        "porosity": m["porosity_interior"],
        "porosity_generated": m.get("porosity_interior_generated"),
        "s2": m.get("s2_max_abs_error"),
        "fabric": m.get("fabric_anisotropy"),
        "fabric_generated": m.get("fabric_anisotropy_generated"),
        "move": m.get("displacement_median_over_deq"),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="out/snow")
    p.add_argument("--engines", nargs="+", default=["yade:2", "liggghts", "lammps:1", "lammps:2"])
    p.add_argument("--pour", default="lammps:2", help="the engine that pours once (none: '')")
    p.add_argument("--max-steps", type=int, default=150000)
    p.add_argument(
        "--body-damping",
        nargs="*",
        type=float,
        default=[],
        help="also settle in LAMMPS on one rank with a drag on the bodies of these time constants, s",
    )
    p.add_argument("--markdown", default=str(HERE / "results" / "settle_speed.md"))
    args = p.parse_args(argv)

    from settle_start import _cached

    from grainforge import containers
    from grainforge.bodies import BodySet
    from grainforge.engines import Material, contact_young, engine_module
    from grainforge.io.images import read_image
    from grainforge.sample import Sample
    from grainforge.settle import build_poses, measure_settled, relax, settle

    out = Path(args.out)
    labels = read_image(_cached(out, "refine", "refined_labels.tif")).data
    bodies = BodySet.load(_cached(out, "bodies", "bodies.npz"))
    scan = Sample.load(_cached(out, "segment", "sample.npz"))
    nz, ny, nx = labels.shape
    cyl = containers.cylinder(nx / 2.0, float(nz), centre=(nx / 2.0, nx / 2.0))
    spacing = (1.0, 1.0, 1.0)
    spheres = int(bodies.radii.size)
    t0 = time.perf_counter()
    rel = relax(bodies, cyl, build_poses(bodies, spacing))
    relax_seconds = time.perf_counter() - t0
    print(f"{len(bodies)} bodies, {spheres} spheres; relax {relax_seconds:.1f} s, rise {rel.rise_over_deq:.2f} d_eq\n")
    runs = [(spec, "generated", None) for spec in args.engines]
    runs += [("lammps:1", "generated", tau) for tau in args.body_damping]
    runs += [(args.pour, "pour", None)] if args.pour else []
    rows = []
    for spec, start, tau in runs:
        engine, n = _spec(spec)
        law = engine_module(engine).CONTACT_LAW
        young = contact_young(bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01, law=law)
        with tempfile.TemporaryDirectory(prefix="gf-settle-speed-") as tmp:
            t1 = time.perf_counter()
            res = settle(
                bodies, cyl, workdir=tmp, engine=engine, start=start, unit=1e-3, material=Material(young=young),
                max_steps=args.max_steps, check_every=2000, threads=n, ranks=n, profile=True, rng=0,
                spacing=spacing, poses=rel.poses if start == "generated" else None, body_damping=tau,
            )  # fmt: skip
            wall = time.perf_counter() - t1
        packed = measure_settled(res, bodies, cyl, labels, spacing, scan=scan)
        row = _row(spec if tau is None else f"{spec}, body drag {tau:g} s", res, packed, spheres, wall)
        rows.append(row)
        print(json.dumps(row), flush=True)
    pour = next((r for r in rows if r["start"] == "pour"), None)
    head = (
        f"{date.today().isoformat()}. `python benchmarks/settle_speed.py {' '.join(argv or sys.argv[1:])}`; the "
        f"demo's {len(bodies)} bodies ({spheres} spheres), relaxed once in {relax_seconds:.1f} s (top risen "
        f"{rel.rise_over_deq:.2f} d_eq); each run alone, the engine's timing on.\n"
    )
    lines = [
        head,
        "| engine | start | steps | of a pour | settled | seconds | sphere-steps/s | per CPU-second | against alone "
        "| time (largest parts) | porosity interior (generated) | S2 error | fabric anisotropy (generated) | "
        "move / d_eq |",
        "|" + "---|" * 14,
    ]
    for r in rows:
        share = f"{r['steps'] / pour['steps']:.2f}" if pour and r["start"] == "generated" else ""
        alone = "" if r["rate_vs_alone"] is None else f"{r['rate_vs_alone']:.2f}"
        gen = "" if r["porosity_generated"] is None else f" ({r['porosity_generated']:.3f})"
        fab = "" if r["fabric_generated"] is None else f" ({r['fabric_generated']:.3f})"
        lines.append(
            f"| {r['engine']} | {r['start']} | {r['steps']} | {share} | {r['settled']} | {r['engine_seconds']} | "
            f"{r['sphere_steps_per_s']:.3g} | {r['per_cpu_second']:.3g} | {alone} | {r['shares']} | "
            f"{r['porosity']:.3f}{gen} | {r['s2']:.3f} | {r['fabric']:.3f}{fab} | "
            f"{'' if r['move'] is None else format(r['move'], '.2f')} |"
        )
    text = "\n".join(lines) + "\n"
    print("\n" + text)
    Path(args.markdown).write_text(text)
    Path(args.markdown).with_suffix(".json").write_text(json.dumps({"relax_seconds": relax_seconds, "rows": rows}))


if __name__ == "__main__":
    main()
