"""Settling and the overlap check at scale: about 3000 clumped snow grains into a cylinder.

A pack generated from the snow scan in a 240 x 260 x 260 cylinder (about 3000 grains), 10-sphere clumps
and 300-face meshes, settled with YADE (2 threads) and with LIGGGHTS (serial: multisphere is serial in
LIGGGHTS-PUBLIC) into the same cylinder, 1 mm voxels (as the demo), E chosen by `contact_young` (the scene's
``young = "auto"``: the softest that keeps overlaps under 0.5 % of d_eq under the pack's weight) or ``--young``.
Each engine from each ``--starts`` (the pour, or the generated arrangement with its overlaps removed).
Reported: steps, seconds, sphere-steps per second (and per core: YADE's 2 threads, LIGGGHTS' one process,
LAMMPS' ranks), settled, escaped, the porosity of the interior and of the
wall zone beside the generated pack's, the interior's S2 error against the scan, coordination and fabric
anisotropy beside the generated pack's, the move from the generated pose (`grainforge.settle.settle_pack`;
the seconds are the engine's, the generated start's relaxation before it printed after the table);
then grainforge's check (fcl, spheres) of the
settled pack, and for the mesh bodies fcl's manager against ``trimesh.collision.CollisionManager`` on the
same meshes at the same poses, timed in the same run (the ratio is the number that holds on a noisy machine).

Run:  python benchmarks/settle.py [--quick] [--engines yade liggghts lammps:1 lammps:2] [--starts pour generated]
      [--spheres N]
(``lammps:N``: LAMMPS under ``mpirun -np N``; ``ENGINE@STEPS``: that engine stopped at STEPS, over ``--max-steps``, for
a profile of a run too long to finish; its E is `contact_young`'s Hertz modulus, as the scene gives it;
LAMMPS' rows are followed by its own timing breakdown: Pair, Neigh, Comm, ..., atoms and ghost atoms per rank.)
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _mesh_checks(final, repeats=3):
    """Seconds of every-pair mesh collision: fcl's DynamicAABBTree manager vs trimesh's manager."""
    import fcl
    import trimesh

    meshes = [final[i].mesh() for i in range(len(final))]

    def with_fcl():
        objs = []
        for m in meshes:
            bvh = fcl.BVHModel()
            bvh.beginModel(len(m.vertices), len(m.faces))
            bvh.addSubModel(np.asarray(m.vertices, float), np.asarray(m.faces, np.int32))
            bvh.endModel()
            objs.append(fcl.CollisionObject(bvh, fcl.Transform()))
        man = fcl.DynamicAABBTreeCollisionManager()
        man.registerObjects(objs)
        man.setup()
        hits = []

        def cb(o1, o2, data):
            req = fcl.CollisionRequest()
            res = fcl.CollisionResult()
            if fcl.collide(o1, o2, req, res):
                hits.append(1)
            return False

        man.collide(None, cb)
        return len(hits)

    def with_trimesh():
        cm = trimesh.collision.CollisionManager()
        for i, m in enumerate(meshes):
            cm.add_object(str(i), m)
        _, names = cm.in_collision_internal(return_names=True)
        return len(names)

    out = {}
    for name, fn in (("fcl manager", with_fcl), ("trimesh CollisionManager", with_trimesh)):
        times, n = [], 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            n = fn()
            times.append(time.perf_counter() - t0)
        out[name] = (statistics.median(times), n)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a 120 x 130 x 130 cylinder (about 400 grains)")
    p.add_argument("--engines", nargs="+", default=["yade", "liggghts"])
    p.add_argument("--max-steps", type=int, default=300000)
    p.add_argument("--young", type=float, default=None, help="Pa (default: contact_young, as young = 'auto')")
    p.add_argument("--starts", nargs="+", default=["pour"], choices=["pour", "generated"], help="[settle] start")
    p.add_argument("--spheres", type=int, default=10, help="member spheres per clump")
    args = p.parse_args(argv)

    import tempfile

    import grainforge.data
    from grainforge import containers
    from grainforge.bodies import build_bodies
    from grainforge.check import check
    from grainforge.engines import Material, contact_young, engine_module
    from grainforge.generate import cylinder_mask, generate
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment
    from grainforge.settle import settle_pack

    shape = (120, 130, 130) if args.quick else (240, 260, 260)
    sample = from_segmentation(segment(grainforge.data.snow()))
    t0 = time.perf_counter()
    pack = generate(sample, cylinder_mask(shape), rng=1)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    bodies = build_bodies(pack.labels, spacing=pack.spacing, spheres=args.spheres, mesh_faces=300)
    t_bod = time.perf_counter() - t0
    r = shape[1] / 2
    cyl = containers.cylinder(r, shape[0], centre=(r, r))
    young = args.young or contact_young(bodies, cyl, density=2650.0, unit=1e-3)
    print(
        f"pack: {len(bodies)} grains, {bodies.radii.size} spheres (generate {t_gen:.0f} s, bodies {t_bod:.0f} s); "
        f"E = {young:.3g} Pa",
        flush=True,
    )
    print(
        "\n| engine | start | grains | spheres | steps | seconds | sphere-steps/s | per core | settled | escaped | "
        "porosity interior (generated) | wall zone (generated) | S2 error interior | coordination (generated) | "
        "fabric anisotropy (generated) | move / d_eq median, p95 | pairs > 1 % | max penetration / d_eq | "
        "walls > 1 % | check s |"
    )
    print("|" + "---|" * 21)
    costs = []
    relaxations = []  # (engine, seconds of the overlap removal before it: not in the table's seconds)
    final_for_meshes = None
    for spec, start in [(e, s) for e in args.engines for s in args.starts]:
        spec, _, cap = spec.partition("@")
        engine, _, ranks = spec.partition(":")
        law = engine_module(engine).CONTACT_LAW
        e_run = args.young or contact_young(bodies, cyl, density=2650.0, unit=1e-3, law=law)
        with tempfile.TemporaryDirectory() as tmp:
            try:
                sp = settle_pack(
                    bodies,
                    cyl,
                    pack.labels,
                    pack.spacing,
                    scan=sample,
                    start=start,
                    workdir=tmp,
                    engine=engine,
                    unit=1e-3,
                    material=Material(young=e_run),
                    max_steps=int(cap) if cap else args.max_steps,
                    check_every=2500,
                    threads=2,
                    ranks=int(ranks) if ranks else None,
                    rng=1,
                    timeout=4 * 3600,
                    profile=True,
                )
            except Exception as exc:  # noqa: BLE001 - a benchmark row says what failed
                print(f"| {spec} | {start} | {len(bodies)} | failed: {str(exc).splitlines()[0][:120]} |")
                continue
        res, m, final = sp.result, sp.measures, sp.bodies
        if res.relaxation is not None:
            relaxations.append((spec, res.relaxation.seconds))
        chk = check(final, cyl)
        sps = bodies.radii.size * res.steps / res.seconds
        cores = {"yade": 2, "liggghts": 1}.get(engine) or int(ranks or 1)
        if res.costs:
            costs.append((spec, res.costs))
        move = (
            f"{m['displacement_median_over_deq']:.2f}, {m['displacement_p95_over_deq']:.2f}"
            if "displacement_median_over_deq" in m
            else ""
        )
        print(
            f"| {spec} | {start} | {len(bodies)} | {bodies.radii.size} | {res.steps} | {res.seconds:.0f} | {sps:.3g} | "
            f"{sps / cores:.3g} | "
            f"{res.settled} | {len(res.escaped)} | {m['porosity_interior']:.3f} "
            f"({m['porosity_interior_generated']:.3f}) | {m['porosity_wall']:.3f} "
            f"({m['porosity_wall_generated']:.3f}) | "
            f"{m['s2_max_abs_error']:.3f} | {m['coordination']:.2f} ({m['coordination_generated']:.2f}) | "
            f"{m['fabric_anisotropy']:.3f} ({m['fabric_anisotropy_generated']:.3f}) | {move} | "
            f"{chk.pairs_over_tolerance} | {chk.max_penetration_over_deq:.4f} | {chk.walls_over_tolerance} | "
            f"{chk.seconds:.2f} |",
            flush=True,
        )
        if final_for_meshes is None and res.settled:
            # right after the first settled pack, so a run stopped later still has it
            final_for_meshes = final
            times = _mesh_checks(final)
            (tf, nf), (tt, nt) = times["fcl manager"], times["trimesh CollisionManager"]
            print(
                f"\n{engine}'s settled pack, mesh bodies, every pair, medians of 3: fcl manager {tf:.2f} s "
                f"({nf} touching pairs), trimesh CollisionManager {tt:.2f} s ({nt}); trimesh / fcl = {tt / tf:.1f}\n",
                flush=True,
            )

    for spec, sec in relaxations:
        print(f"\n{spec}: the generated start's overlap removal (relax) took {sec:.0f} s before the engine ran")
    if costs:
        print("\nEach engine's own timing: its parts over its loop time (YADE: engine classes; LIGGGHTS, LAMMPS: log)")
        print("| run | loop s | parts |")
        print("|---|---|---|")
        for spec, c in costs:
            sec = c.get("sections") or {}
            total = sum(sec.values()) or 1.0
            parts = ", ".join(f"{k} {v / total:.2f}" for k, v in sorted(sec.items(), key=lambda kv: -kv[1])[:5])
            print(f"| {spec} | {c.get('loop_seconds', total):.0f} | {parts} |")
    lammps_costs = [(spec, c) for spec, c in costs if spec.startswith("lammps")]
    if lammps_costs:
        print("\nLAMMPS' own timing breakdown (seconds averaged over ranks, summed over the run's blocks):")
        print(
            "| run | ranks | loop s | Pair | Neigh | Comm | Modify | Other | Comm share | atoms per rank | "
            "ghosts per rank |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for spec, c in lammps_costs:
            sec = c["sections"]
            print(
                f"| {spec} | {c['ranks']} | {c['loop_seconds']:.0f} | {sec.get('Pair', 0):.0f} | "
                f"{sec.get('Neigh', 0):.0f} | {sec.get('Comm', 0):.0f} | {sec.get('Modify', 0):.0f} | "
                f"{sec.get('Other', 0):.0f} | {c['comm_share']:.3f} | {c['local_atoms']:.0f} | {c['ghost_atoms']:.0f} |"
            )


if __name__ == "__main__":
    main()
