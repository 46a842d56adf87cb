"""Command line: ``grainforge run SCENE``, ``plan SCENE``, ``report OUTPUT``, ``info IMAGE``, ``clump GRAIN``,
``doctor``."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from .errors import GrainforgeError

__all__ = ["build_parser", "Stopped", "main"]

log = logging.getLogger("grainforge")


def _cmd_run(args) -> int:
    from .scene import parse_scene, plan, run

    scene = parse_scene(args.scene, output=args.output)
    steps = plan(scene)
    print(f"plan for {args.scene} -> {scene.output}")
    for s in steps:
        print(f"  {s}")
    summary = run(scene, progress=not args.quiet)
    print(f"wrote {', '.join(summary['files'])} in {scene.output}")
    for s in steps:
        info = summary[s.stage]
        print(f"  {s.stage:<10} {info['seconds']:8.2f} s  {'(cached)' if info['cached'] else ''}")
    if "sample" in summary:
        smp = summary["sample"]
        region = smp.get("region", {})
        print(
            f"  sample: {smp['grains']} grains ({smp['border_grains']} cut by the border or the region's "
            f"boundary), solid fraction {smp['solid_fraction']:.4f} inside the region"
        )
        if region:
            print(f"  region: {region['how']}")
        for w in smp.get("warnings", []):
            print(f"  WARNING: {w}")
    from .report.page import run_warnings

    for w in run_warnings(summary, sample=False):  # the sample's warnings are printed with its line above
        print(f"WARNING: {w}", file=sys.stderr)
    return 0


def _cmd_report(args) -> int:
    from dataclasses import replace
    from pathlib import Path

    from .errors import InputError
    from .scene import parse_scene, plan, run

    out = Path(args.output).resolve()
    f = out / "summary.json"
    if not f.is_file():
        raise InputError(f"{out}: no summary.json there (not a grainforge output folder)")
    scene_path = json.loads(f.read_text()).get("scene")
    if not scene_path or not Path(scene_path).is_file():
        raise InputError(f"{f}: the scene that made it ({scene_path}) is not there to rebuild the report from")
    scene = parse_scene(scene_path, output=out)
    scene = replace(scene, outputs=tuple(dict.fromkeys(scene.outputs + ("report",))))
    stale = [s.stage for s in plan(scene) if not s.cached]
    if stale and not args.rerun:
        raise InputError(
            f"{out}: stages {', '.join(stale)} are not cached (the scene or grainforge changed since); "
            "pass --rerun to run them, or `grainforge run` the scene"
        )
    summary = run(scene, progress=not args.quiet, page=True)
    print(f"wrote {summary['report']['path']}")
    return 0


def _cmd_plan(args) -> int:
    from .scene import parse_scene, plan

    scene = parse_scene(args.scene, output=args.output)
    for s in plan(scene):
        print(s)
    return 0


def _cmd_info(args) -> int:
    import numpy as np

    from .io.images import read_image

    img = read_image(args.image, spacing=args.spacing, shape=args.shape, dtype=args.dtype, byte_order=args.byte_order)
    d = img.data
    info = {
        "source": img.source,
        "shape": list(d.shape),
        "dtype": str(d.dtype),
        "spacing": list(img.spacing),
        "min": float(d.min()),
        "max": float(d.max()),
        "mean": float(np.mean(d, dtype=np.float64)),
        "binary": img.is_binary,
    }
    from .region import find_region

    reg = find_region(d)
    info["region"] = {"kind": reg.kind, "how": reg.how, **reg.summary()}
    if not img.is_binary and d.min() < d.max():
        from .grey import thresholds

        grey = np.asarray(d, np.float64)  # uint64 and float16 grey values as run reads them
        try:
            t = thresholds(grey, threshold="auto", inside=reg.mask, source=img.source)[0]
        except GrainforgeError as exc:
            info["threshold_error"] = str(exc)
        else:
            info["threshold"] = float(t)
            info["solid_fraction"] = float(np.mean(grey[reg.mask] > t))
    print(json.dumps(info, indent=2))
    return 0


def _cmd_doctor(args) -> int:
    import tempfile

    from .engines import check_lammps, check_liggghts, check_yade
    from .parallel import available_cpus

    failed = 0
    with tempfile.TemporaryDirectory(prefix="grainforge-doctor-") as tmp:
        ranks = min(2, available_cpus())
        checks = (
            ("yade", check_yade, {}),
            ("liggghts", check_liggghts, {}),
            ("lammps", check_lammps, {"ranks": ranks}),
        )
        for name, check, kw in checks:
            try:
                r = check(f"{tmp}/{name}", **kw)
            except GrainforgeError as exc:
                print(f"{name:<9} FAILED: {exc}")
                failed += 1
                continue
            ok = r["ok"]
            failed += not ok
            print(
                f"{name:<9} {r['version']:<22} free fall over {r['t']:.3f} s: drop error "
                f"{r['drop_rel_error']:.1e} {'ok' if ok else 'WRONG'} ({r['seconds']:.1f} s)"
            )
        if getattr(args, "rates", False) and not failed:
            _measure_rates(tmp)
    return 1 if failed else 0


def _measure_rates(tmp) -> None:
    """``doctor --rates``: every engine on the reference pack (`grainforge.settle.reference_rate`) on one and on
    every CPU this process may use (LIGGGHTS: one), kept by `grainforge.engines.rates.record_rate`."""
    from .engines.process import free_cores
    from .engines.rates import record_rate
    from .parallel import available_cpus
    from .settle import reference_rate

    cpus = available_cpus()
    free = free_cores()
    if free < cpus - 0.5:
        print(
            f"warning: {cpus - free:.1f} of {cpus} cores are busy with other work: the rates measured now are not "
            "this machine's alone (run `grainforge doctor --rates` again on a quiet machine)"
        )
    print("\nrates alone on the reference pack (the snow scan's grains, 8-sphere clumps, at their places, 2 x 2 x 2):")
    for engine in ("yade", "liggghts", "lammps"):
        for n in sorted({1, cpus}) if engine != "liggghts" else [1]:
            r = reference_rate(engine, f"{tmp}/rate-{engine}-{n}", parallel=n)
            path = record_rate(engine, n, r["sphere_steps_per_second"], spheres=r["spheres"])
            print(
                f"{engine:<9} {n} {'thread' if engine == 'yade' else 'rank' if engine == 'lammps' else 'process'}"
                f"{'s' if n > 1 else ''}: {r['sphere_steps_per_second']:.3g} sphere-steps/s ({r['steps']} steps of "
                f"{r['spheres']} spheres in {r['seconds']:.1f} s, "
                f"{r['pace'].get('cpu_share', float('nan')):.0%} of its cores busy, other processes "
                f"{r['pace'].get('others_cores', float('nan')):.1f} cores)"
            )
    print(f"kept in {path}")


#: ``grainforge clump``: a clump less precise than this is said to be a poor copy of its grain
POOR_PRECISION = 0.5

#: ``grainforge clump``: the fewest voxels a grain's mask may have (3 across)
MIN_MASK_VOXELS = 27


def _one_grain_mask(src, data):
    """Raise `InputError` unless ``data`` holds one grain: one connected piece of at least `MIN_MASK_VOXELS`."""
    import numpy as np
    from scipy import ndimage as ndi

    from .errors import InputError

    solid = np.asarray(data) > 0
    n = int(ndi.label(solid, structure=np.ones((3,) * solid.ndim))[1])
    if n > 1:
        raise InputError(
            f"{src}: the mask holds {n} separate pieces, and a clump is one rigid grain: give one grain per "
            f"mask (the labels of a scan, one label at a time), or join the pieces first"
        )
    count = int(solid.sum())
    if count < MIN_MASK_VOXELS:
        raise InputError(
            f"{src}: the grain is {count} voxel(s), too few to hold its shape (at least {MIN_MASK_VOXELS}, "
            f"3 across): give the grain at a finer voxel size"
        )


def _cmd_clump(args) -> int:
    from pathlib import Path

    import numpy as np

    from .bodies import BodySet, body_from_mask, body_from_mesh
    from .errors import InputError
    from .io import dem

    src = Path(args.grain)
    if not (args.density > 0 and args.density < float("inf")):
        raise InputError(f"--density must be a positive number (kg/m^3), got {args.density}")
    if args.resolution < 8:
        raise InputError(
            f"--resolution must be at least 8 voxels across the grain's equivalent diameter (40 by "
            f"default), got {args.resolution}: coarser voxels cannot hold the clump's spheres"
        )
    if src.suffix.lower() in (".npy", ".tif", ".tiff"):
        from .io.images import is_binary, read_image

        img = read_image(src, spacing=args.spacing, ndim=3)
        _one_grain_mask(src, img.data)
        if not is_binary(img.data):
            from scipy import ndimage as ndi

            n = int(ndi.label(img.data > 0)[1])
            if n != 1 or np.count_nonzero(img.data) > 0.5 * img.data.size:
                raise InputError(
                    f"{src}: not one grain's mask (values other than 0 and 1, {n} pieces above 0): "
                    "give a binary mask of one grain (grainforge run writes each grain of a scan), "
                    "or segment the scan first"
                )
        body = body_from_mask(
            img.data > 0,
            spacing=img.spacing,
            spheres=args.spheres,
            precision=args.precision,
            min_radius=args.min_radius,
        )
    else:
        body = body_from_mesh(
            src, spheres=args.spheres, precision=args.precision, min_radius=args.min_radius, resolution=args.resolution
        )
    level = args.kind == "levelset"
    if level:
        from dataclasses import replace

        from .bodies import level_set, level_set_errors
        from .bodies.meshes import mesh_level_set

        if src.suffix.lower() in (".npy", ".tif", ".tiff"):
            ls = level_set(img.data > 0, spacing=img.spacing, grid_cells=args.grid_cells, nodes=args.nodes)
            ls_err = level_set_errors(img.data > 0, ls, spacing=img.spacing)
        else:
            ls, ls_err = mesh_level_set(src, resolution=args.resolution, grid_cells=args.grid_cells, nodes=args.nodes)
        body = replace(body, level_set=ls)
    out = Path(args.output) if args.output else src.with_name(src.stem + ("_levelset" if level else "_clump"))
    bodies = BodySet.from_bodies([body], meta={"source": str(src)})
    if level:
        dem.write_level_sets(out / "levelsets.npz", bodies)
    dem.write_yade_clumps(out / "clumps.txt", bodies)
    dem.write_body_table(out / "bodies.csv", bodies)
    liggghts = body.n_spheres >= 2  # a LIGGGHTS multisphere template needs 2 spheres
    if liggghts:
        dem.write_liggghts_templates(out / "liggghts", bodies, density=args.density)
    e = body.errors
    against = "the mesh" if "surface_error" in e else "the voxels"
    print(
        f"{src.name}: {body.n_spheres} spheres; against {against}: precision {e['precision']:.4f}, "
        f"Dice {e['dice']:.4f}, volume error {e['volume_error']:.4f}, inertia error {e['inertia_error']:.4f}, "
        f"Hausdorff/d_eq {e['hausdorff_over_deq']:.4f}; r_min/r_eq {e['rmin_over_req']:.3f}"
    )
    if "repaired" in e:
        print(f"{src.name}: repaired before clumping: {e['repaired']}")
    if e["precision"] < POOR_PRECISION:
        log.warning(
            "%s: the clump is a poor copy of the grain: only %.1f %% of its volume lies inside it (precision "
            "%.4f). The grain is thinner than its smallest sphere may be (--min-radius %.2f of the equivalent "
            "radius): give a smaller --min-radius (the timestep shrinks with it) or more --spheres",
            src.name,
            100 * e["precision"],
            e["precision"],
            args.min_radius,
        )
    if level:
        print(
            f"{src.name}: level set on a {'x'.join(map(str, ls.shape))} grid of spacing {ls.spacing:.4g}, "
            f"{ls.nodes} surface nodes; against {against}: volume error {ls_err['volume_error']:.4f}, precision "
            f"{ls_err['precision']:.4f}, Dice {ls_err['dice']:.4f}, Hausdorff/d_eq {ls_err['hausdorff_over_deq']:.4f}"
        )
    print(
        f"wrote {out}/clumps.txt (YADE), bodies.csv (exact mass properties)"
        + (", levelsets.npz (YADE's LS-DEM: grainforge_yade.add_level_sets)" if level else "")
        + (", liggghts/ (template)" if liggghts else " (no LIGGGHTS template: it needs 2 spheres or more)")
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``grainforge`` command's argument parser (its subcommands and their options).

    Returns
    -------
    argparse.ArgumentParser
    """
    p = argparse.ArgumentParser(prog="grainforge", description=__doc__)
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene file: only the stages its outputs need")
    r.add_argument("scene")
    r.add_argument("-o", "--output", help="output folder (overrides the scene's)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    pl = sub.add_parser("plan", help="say which stages a scene would run and which are cached")
    pl.add_argument("scene")
    pl.add_argument("-o", "--output")
    pl.set_defaults(func=_cmd_plan)

    rp = sub.add_parser("report", help="rebuild OUTPUT/report.md from the cached artefacts of the scene that made it")
    rp.add_argument("output")
    rp.add_argument("--rerun", action="store_true", help="run the stages that are not cached")
    rp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    rp.set_defaults(func=_cmd_report)

    i = sub.add_parser("info", help="shape, dtype, spacing and grey range of an image")
    i.add_argument("image")
    i.add_argument("--spacing", type=float, nargs="+")
    i.add_argument("--shape", type=int, nargs="+", help=".raw only, z y x")
    i.add_argument("--dtype", help=".raw only")
    i.add_argument("--byte-order", default="little", help=".raw only: little or big")
    i.set_defaults(func=_cmd_info)
    c = sub.add_parser(
        "clump", help="one grain (STL/OBJ/PLY mesh, or a .npy/.tif voxel mask) -> a multi-sphere clump (or a level set)"
    )
    c.add_argument("grain")
    c.add_argument("--spheres", type=int, default=20, help="member spheres (the most, with --precision)")
    c.add_argument("--precision", type=float, help="stop at this voxel precision")
    c.add_argument("--min-radius", type=float, default=0.3, help="smallest sphere over the equivalent radius")
    c.add_argument("--resolution", type=int, default=40, help="mesh input: voxels across the equivalent diameter")
    c.add_argument("--spacing", type=float, nargs="+", help="voxel input: voxel size")
    c.add_argument("--density", type=float, default=2650.0, help="for the LIGGGHTS template's mass")
    c.add_argument(
        "--kind",
        choices=("clump", "levelset"),
        default="clump",
        help="levelset: also the grain's level set for YADE's LS-DEM (levelsets.npz), with its errors",
    )
    c.add_argument("--grid-cells", type=float, default=16, help="level-set grid cells per equivalent diameter")
    c.add_argument("--nodes", type=int, help="level-set surface nodes (default: one per (0.037 d_eq)^2)")
    c.add_argument("-o", "--output", help="output folder (default: GRAIN_clump or GRAIN_levelset beside the grain)")
    c.set_defaults(func=_cmd_clump)
    d = sub.add_parser("doctor", help="check that YADE, LIGGGHTS and LAMMPS are installed and integrate correctly")
    d.add_argument(
        "--rates",
        action="store_true",
        help="also measure each engine's sphere-steps per second on a reference pack, alone (about 5 minutes; "
        "run it on a quiet machine: a settle then says how fast it ran against these)",
    )
    d.set_defaults(func=_cmd_doctor)
    return p


class Stopped(BaseException):
    """SIGTERM or SIGHUP: unwinds like Ctrl-C, so engines and workers are ended on the way out."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _stop(signum, frame):
    raise Stopped(signum)


def main(argv=None) -> int:
    """The ``grainforge`` command: 0 on success, 2 on a clear error, 130 on Ctrl-C, 128 + N on signal N.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status.
    """
    import signal

    args = build_parser().parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _stop)
    try:
        return args.func(args)
    except GrainforgeError as exc:
        print(f"grainforge: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written: say which, not a traceback
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"grainforge: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("grainforge: interrupted; engines and workers were stopped, finished stages stay cached", file=sys.stderr)
        return 130
    except Stopped as exc:
        name = signal.Signals(exc.signum).name
        print(
            f"grainforge: stopped by {name}; engines and workers were stopped, finished stages stay cached",
            file=sys.stderr,
        )
        return 128 + exc.signum


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
