"""LAMMPS at scale on this machine: about 34 000 clumped snow grains settled in a box, then checked.

One pack is generated from the snow scan in a ``--depth`` x 260 x 260 box (80: about 1350 grains, 1 mm voxels), its
grains clumped (10 spheres), and their overlaps at the generated poses removed (`grainforge.settle.relax`,
which keeps every body inside the box). That tile is laid ``--tiles`` x ``--tiles`` side by side in a box
``--tiles`` times as wide (the relaxed tiles do not overlap: each stays inside its own box), and the whole
bed is settled under gravity with LAMMPS under ``mpirun -np --ranks`` from those poses (the ``"generated"``
start). Then grainforge's check (python-fcl on the member spheres) of the settled pack, every pair.

Reported: grains, spheres, steps, seconds, sphere-steps per second (and per rank), settled, escaped, pairs
over 1 % of d_eq, the deepest overlap over d_eq, bodies through the walls, the check's seconds, LAMMPS'
own timing breakdown (its sections, atoms and ghost atoms per rank).

With ``--generated N``: no tiles; one pack of about N grains generated in blocks (``[parallel] block = "auto"``)
on a LocalCluster of 2 workers in a ``--depth`` x W x W box (W for N grains at the tile's grains per area), its
grains clumped, relaxed and settled the same way: a generated arrangement, not a repeated one.

Run:  python benchmarks/settle_scale.py [--tiles 5] [--depth 80] [--ranks 2] [--max-steps 100000] [--quick]
      python benchmarks/settle_scale.py --generated 30000
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace

import numpy as np


def tiled(bodies, poses, tiles: int, side: tuple[float, float]):
    """``bodies`` at ``poses``, laid ``tiles`` x ``tiles`` in x and y, ``side`` apart: the bodies and their poses."""
    from grainforge.bodies import moved

    at = moved(bodies, poses)
    shifts = [np.array([i * side[0], j * side[1], 0.0]) for i in range(tiles) for j in range(tiles)]
    n, ns, nv, nf = len(at), at.radii.size, len(at.vertices), len(at.faces)
    big = replace(
        at,
        labels=np.concatenate([at.labels + k * (at.labels.max() + 1) for k in range(len(shifts))]),
        volume=np.tile(at.volume, len(shifts)),
        centroid=np.concatenate([at.centroid + s for s in shifts]),
        inertia=np.tile(at.inertia, (len(shifts), 1, 1)),
        sphere_body=np.concatenate([at.sphere_body + k * n for k in range(len(shifts))]),
        centers=np.concatenate([at.centers + s for s in shifts]),
        radii=np.tile(at.radii, len(shifts)),
        vert_start=np.concatenate([at.vert_start[:-1] + k * nv for k in range(len(shifts))] + [[nv * len(shifts)]]),
        vertices=np.concatenate([at.vertices + s for s in shifts]),
        face_start=np.concatenate([at.face_start[:-1] + k * nf for k in range(len(shifts))] + [[nf * len(shifts)]]),
        faces=np.tile(at.faces, (len(shifts), 1)),
        errors={k: np.tile(v, len(shifts)) for k, v in at.errors.items()},
    )
    assert big.radii.size == ns * len(shifts)
    out = np.zeros((len(big), 7))
    out[:, :3] = big.centroid
    out[:, 3] = 1.0
    return big, out


def generated(sample, args):
    """One pack of about ``args.generated`` grains generated in blocks on 2 workers, clumped and relaxed: the bodies,
    their poses, the box, the seconds of generation and bodies, of the relaxation, its result, the grid."""
    import json
    import shutil
    from pathlib import Path

    from grainforge import containers
    from grainforge.bodies import build_bodies
    from grainforge.cluster import check_parallel, dask_client
    from grainforge.generate import GenerateOptions
    from grainforge.generate.blocks import generate_blocked, plan_blocks
    from grainforge.settle import build_poses, relax

    side = int(round(260 * (args.generated / 1474.0) ** 0.5))  # 1474 grains in the 80 x 260 x 260 tile
    shape = (args.depth, side, side)
    opts = GenerateOptions(template=32, overlap=8)
    blocks = plan_blocks(shape, (32,) * 3, (8,) * 3, "auto")
    tmp = Path(tempfile.mkdtemp(prefix="grainforge-settle-scale-"))
    try:
        t0 = time.perf_counter()
        with dask_client(check_parallel({"workers": 2})) as c:
            pack = generate_blocked(sample, np.ones(shape, bool), opts, blocks, seed=1, store=tmp / "s", client=c,
                                    progress=True)  # fmt: skip
        t_gen = time.perf_counter() - t0
        peaks = [json.loads(p.read_text())["peak_rss_mb"] for p in (tmp / "s" / "records").glob("*.json")]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"generated {pack} in {len(blocks)} blocks in {t_gen:.0f} s (worker peak {max(peaks):.0f} MB)", flush=True)
    t0 = time.perf_counter()
    bodies = build_bodies(pack.labels, spacing=pack.spacing, spheres=args.spheres, mesh_faces=0, progress=True)
    t_bodies = time.perf_counter() - t0
    print(f"{len(bodies)} bodies in {t_bodies:.0f} s", flush=True)
    box = containers.box(shape[2], shape[1], shape[0])
    t0 = time.perf_counter()
    rel = relax(bodies, box, build_poses(bodies, pack.spacing))
    t_relax = time.perf_counter() - t0
    big, poses = tiled(bodies, rel.poses, 1, (0.0, 0.0))  # the bodies at their relaxed poses
    return big, poses, box, t_gen + t_bodies, t_relax, rel, shape


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiles", type=int, default=5, help="tiles along x and along y")
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--depth", type=int, default=80, help="the tile's (and the bed's) height, voxels")
    p.add_argument("--max-steps", type=int, default=100000)
    p.add_argument("--spheres", type=int, default=10)
    p.add_argument("--quick", action="store_true", help="a 60 x 80 x 80 tile, 2 x 2 (a smoke run)")
    p.add_argument("--generated", type=int, help="one generated pack of about this many grains, in blocks, no tiles")
    p.add_argument("--keep", help="run the settle in this folder and keep it (the deck, LAMMPS' log)")
    args = p.parse_args(argv)

    import grainforge.data
    from grainforge import containers
    from grainforge.bodies import build_bodies
    from grainforge.check import check
    from grainforge.engines import Material, contact_young, engine_module
    from grainforge.generate import generate
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment
    from grainforge.settle import build_poses, relax, settle

    shape = (60, 80, 80) if args.quick else (args.depth, 260, 260)
    if args.quick:
        args.tiles = 2
    sample = from_segmentation(segment(grainforge.data.snow()))
    if args.generated:
        big, poses, box, t_build, t_relax, rel, shape = generated(sample, args)
        bodies, args.tiles = big, 1
    else:
        t0 = time.perf_counter()
        pack = generate(sample, shape, rng=1)
        bodies = build_bodies(pack.labels, spacing=pack.spacing, spheres=args.spheres, mesh_faces=0)
        t_build = time.perf_counter() - t0
        tile_box = containers.box(shape[2], shape[1], shape[0])
        t0 = time.perf_counter()
        rel = relax(bodies, tile_box, build_poses(bodies, pack.spacing))
        t_relax = time.perf_counter() - t0
        big, poses = tiled(bodies, rel.poses, args.tiles, (shape[2], shape[1]))
        box = containers.box(args.tiles * shape[2], args.tiles * shape[1], shape[0])
    pre = check(big, box)
    law = engine_module("lammps").CONTACT_LAW
    young = contact_young(big, box, density=2650.0, unit=1e-3, law=law)
    print(
        f"tile: {len(bodies)} grains, {bodies.radii.size} spheres, generated and clumped in {t_build:.0f} s, "
        f"overlaps removed in {t_relax:.0f} s ({rel.initial_max_over_deq:.3f} -> {rel.final_max_over_deq:.4f} d_eq); "
        f"bed: {args.tiles} x {args.tiles} tiles, {len(big)} grains, {big.radii.size} spheres, "
        f"{box.bounds[1][0]:.0f} x {box.bounds[1][1]:.0f} x {shape[0]} mm; at the start {pre.pairs_over_tolerance} "
        f"pairs over 1 %, deepest {pre.max_penetration_over_deq:.4f} d_eq; E = {young:.3g} Pa",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = args.keep or tmp
        res = settle(
            big,
            box,
            workdir=tmp,
            engine="lammps",
            unit=1e-3,
            material=Material(young=young),
            max_steps=args.max_steps,
            check_every=2500,
            ranks=args.ranks,
            start="generated",
            poses=poses,
            timeout=6 * 3600,
            progress=True,
        )
    from grainforge.bodies import moved

    final = moved(big, res.poses)
    chk = check(final, box)
    sps = big.radii.size * res.steps / res.seconds
    print(
        "\n| grains | spheres | ranks | steps | seconds | sphere-steps/s | per rank | settled | escaped | "
        "pairs > 1 % | max penetration / d_eq | walls > 1 % | check s |"
    )
    print("|" + "---|" * 13)
    print(
        f"| {len(big)} | {big.radii.size} | {args.ranks} | {res.steps} | {res.seconds:.0f} | {sps:.3g} | "
        f"{sps / args.ranks:.3g} | {res.settled} | {len(res.escaped)} | {chk.pairs_over_tolerance} | "
        f"{chk.max_penetration_over_deq:.4f} | {chk.walls_over_tolerance} | {chk.seconds:.1f} |",
        flush=True,
    )
    c = res.costs
    if c:
        sec = c["sections"]
        print("\nLAMMPS' own timing breakdown (seconds averaged over ranks):")
        print("| ranks | loop s | " + " | ".join(sec) + " | Comm share | atoms per rank | ghosts per rank |")
        print("|---|---|" + "---|" * len(sec) + "---|---|---|")
        print(
            f"| {c['ranks']} | {c['loop_seconds']:.0f} | "
            + " | ".join(f"{v:.0f}" for v in sec.values())
            + f" | {c['comm_share']:.3f} | {c['local_atoms']:.0f} | {c['ghost_atoms']:.0f} |"
        )


if __name__ == "__main__":
    main()
