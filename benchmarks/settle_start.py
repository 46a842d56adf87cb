"""The settle stage's two starts on the demo's own bodies: the pour against the generated arrangement.

Reads a finished demo (``make demo``: its cached bodies, the refined pack they were built from and the scan),
settles the same bodies in the same cylinder from each start with one engine, and prints one row per run:
steps, seconds, settled, the porosity of the interior and of the wall zone beside the generated pack's, the
interior's S2 error against the scan, coordination and fabric anisotropy, the move from the generated pose,
and python-fcl's check (`grainforge.settle.settle_pack`, `grainforge.check.check`).

With ``--porosity``: each interior porosity reached from the pour by `grainforge.settle.settle_to_porosity`;
with ``--porosity-levels``: the range the material reaches (pours at its own friction and frictionless, by
`grainforge.settle.deposit`), then a loose, a medium and a dense target at 85, 50 and 15 % of it, the two pours
shared by the three searches. A row's pours and steps count the shared ones.

With ``--relax turn translate``: the generated start's overlaps removed by moves and turns (`relax`'s default)
and by translations alone (``turns=False``), one row each, with the relaxation's seconds and how far it lifted
the pack's top.

Run:  python benchmarks/settle_start.py [OUT] [--engine yade] [--starts pour generated] [--friction 0.5 0.9]
      [--relax turn translate]
      [--porosity 0.37 0.40] [--porosity-levels] [--bodies BODIES.npz | --spheres N] [--damping 0.4]
(OUT: the demo's output folder, ``out/snow`` by default.)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def _cached(out: Path, stage: str, name: str) -> Path:
    found = sorted((out / ".cache").glob(f"{stage}-*/{name}"))
    if not found:
        raise SystemExit(f"no {stage} stage in {out}/.cache: run `make demo` first")
    return found[-1]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="out/snow")
    p.add_argument("--engine", default="yade")
    p.add_argument("--starts", nargs="*", default=["pour", "generated"], choices=["pour", "generated"])
    p.add_argument("--friction", nargs="+", type=float, default=[0.5])
    p.add_argument("--max-steps", type=int, default=150000)
    p.add_argument("--damping", type=float, default=0.4, help="YADE's numerical damping (every run)")
    p.add_argument(
        "--relax",
        nargs="+",
        default=["turn"],
        choices=["turn", "translate"],
        help="the generated start's relaxation: moves and turns (the default), translations alone, or both",
    )
    p.add_argument("--porosity", nargs="+", type=float, default=[], help="interior porosities to reach (pour start)")
    p.add_argument(
        "--porosity-levels",
        action="store_true",
        help="pour at the material's friction and frictionless (the range), then reach a loose, a medium and a "
        "dense target inside it, reusing those two pours",
    )
    p.add_argument("--bodies", default=None, help="a saved BodySet of the refined pack, not the demo's")
    p.add_argument("--spheres", type=int, default=None, help="build fitted clumps of N spheres of the refined pack")
    args = p.parse_args(argv)

    from grainforge import containers
    from grainforge.bodies import BodySet
    from grainforge.check import check
    from grainforge.engines import Material, contact_young, engine_module
    from grainforge.io.images import read_image
    from grainforge.sample import Sample
    from grainforge.settle import build_poses, relax, settle_pack, settle_to_porosity

    out = Path(args.out)
    labels = read_image(_cached(out, "refine", "refined_labels.tif")).data
    if args.spheres:
        from grainforge.bodies import build_bodies

        bodies = build_bodies(labels, spacing=(1.0, 1.0, 1.0), spheres=args.spheres, mesh_faces=None, workers=1)
    else:
        bodies = BodySet.load(args.bodies or _cached(out, "bodies", "bodies.npz"))
    scan = Sample.load(_cached(out, "segment", "sample.npz"))
    nz, ny, nx = labels.shape
    r = nx / 2.0
    cyl = containers.cylinder(r, float(nz), centre=(r, r))
    young = contact_young(
        bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01, law=engine_module(args.engine).CONTACT_LAW
    )
    print(f"{len(bodies)} bodies, {bodies.radii.size} spheres, E = {young:.3g} Pa, {args.engine}\n")
    if args.starts:
        print(
            "| start | friction | relax s | relax rise / d_eq | steps | seconds | settled | porosity interior "
            "(generated) | wall zone (generated) | S2 error interior | coordination (generated) | fabric anisotropy "
            "(generated) | move / d_eq median, p95 | pairs > 1 % | walls > 1 % |"
        )
        print("|" + "---|" * 15)
    runs = [(start, kind) for start in args.starts for kind in (args.relax if start == "generated" else [""])]
    for mu in args.friction:
        for start, kind in runs:
            t0 = time.perf_counter()
            rel = None
            if kind == "translate":  # relaxed here, handed to the settle as its start poses
                rel = relax(bodies, cyl, build_poses(bodies, (1.0, 1.0, 1.0)), turns=False)
            with tempfile.TemporaryDirectory() as tmp:
                sp = settle_pack(
                    bodies,
                    cyl,
                    labels,
                    (1.0, 1.0, 1.0),
                    scan=scan,
                    start=start,
                    workdir=tmp,
                    engine=args.engine,
                    unit=1e-3,
                    material=Material(young=young, friction=mu),
                    max_steps=args.max_steps,
                    check_every=2000,
                    threads=2,
                    damping=args.damping,
                    rng=0,
                    poses=None if rel is None else rel.poses,
                )
            m, res = sp.measures, sp.result
            rel = rel or res.relaxation
            relaxed = f"{rel.seconds:.0f} | {rel.rise_over_deq:.2f}" if rel is not None else " | "
            chk = check(sp.bodies, cyl)
            move = (
                f"{m['displacement_median_over_deq']:.2f}, {m['displacement_p95_over_deq']:.2f}"
                if "displacement_median_over_deq" in m
                else ""
            )
            print(
                f"| {start}{f' ({kind})' if kind else ''} | {mu} | {relaxed} | {res.steps} | "
                f"{time.perf_counter() - t0:.0f} | {res.settled} | "
                f"{m['porosity_interior']:.3f} ({m['porosity_interior_generated']:.3f}) | {m['porosity_wall']:.3f} "
                f"({m['porosity_wall_generated']:.3f}) | {m['s2_max_abs_error']:.3f} | {m['coordination']:.2f} "
                f"({m['coordination_generated']:.2f}) | {m['fabric_anisotropy']:.3f} "
                f"({m['fabric_anisotropy_generated']:.3f}) | {move} | {chk.pairs_over_tolerance} | "
                f"{chk.walls_over_tolerance} |",
                flush=True,
            )
    pours = []
    targets = list(args.porosity)
    if args.porosity_levels:
        from grainforge.settle import deposit

        print("\n| deposition friction | interior porosity | steps | seconds | settled |")
        print("|" + "---|" * 5)
        for mu in (args.friction[0], 0.0):
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                packed = deposit(
                    bodies, cyl, labels, (1.0, 1.0, 1.0), mu, scan=scan, workdir=tmp, engine=args.engine, unit=1e-3,
                    material=Material(young=young, friction=args.friction[0]), max_steps=args.max_steps,
                    check_every=2000, threads=2, damping=args.damping, rng=0,
                )  # fmt: skip
            pours.append((mu, packed))
            print(
                f"| {mu} | {packed.measures['porosity_interior']:.4f} | {packed.result.steps} | "
                f"{time.perf_counter() - t0:.0f} | {packed.result.settled} |",
                flush=True,
            )
        hi, lo = (float(p.measures["porosity_interior"]) for _, p in pours)
        targets += [round(lo + f * (hi - lo), 3) for f in (0.85, 0.5, 0.15)]
        print(f"\nrange {lo:.4f} to {hi:.4f}: targets (loose, medium, dense) {targets[-3:]}")
    if targets:
        print(
            "\n| target | reached | deposition friction | pours | steps in all | seconds | settled | "
            "tries (friction: porosity) |"
        )
        print("|" + "---|" * 8)
    for target in targets:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            sp = settle_to_porosity(
                bodies,
                cyl,
                labels,
                (1.0, 1.0, 1.0),
                target,
                material=Material(young=young, friction=args.friction[0]),
                scan=scan,
                workdir=tmp,
                engine=args.engine,
                unit=1e-3,
                max_steps=args.max_steps,
                check_every=2000,
                threads=2,
                damping=args.damping,
                rng=0,
                pours=pours,
            )
        m = sp.measures
        tries = ", ".join(f"{mu:.2f}: {q:.3f}" for mu, q in m["porosity_tries"])
        print(
            f"| {target} | {m['porosity_reached']:.3f} | {m['deposition_friction']:.3f} | {len(m['porosity_tries'])} | "
            f"{m['steps_total']} | {time.perf_counter() - t0:.0f} | {sp.result.settled} | {tries} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
