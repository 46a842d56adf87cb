"""The generate stage's adapter: the grid and container of a scene, the generated pack."""

from __future__ import annotations

import contextlib
from pathlib import Path

from ...errors import SceneError
from ..table import COUNT, NONNEGATIVE, NUM, POSITIVE, SHARE, Context, Param, Stage, between, scene_path

__all__ = ["generate_grid", "generated_pack", "GENERATE_STAGE"]


def generate_grid(params, ctx: Context, ndim: int):
    """The generation grid from ``[generate]``.

    Parameters
    ----------
    params : dict
        The [generate] parameters: a ``mask`` file, or a ``shape`` with a ``container`` (and ``radius``).
    ctx : Context
        The scene's folder (a mask path is relative to it).
    ndim : int
        The scan's dimension (the grid's must match).

    Returns
    -------
    ndarray of bool
        True inside the container.
    """
    import numpy as np

    from ...generate import cylinder_mask

    if params["mask"] is not None:
        path = scene_path(params["mask"], ctx)
        if path.suffix.lower() in (".stl", ".obj", ".ply"):
            # a container mesh, in the scan's length unit: voxelised at the scan's spacing
            from ... import containers

            if ndim != 3:
                raise SceneError(f"[generate] mask {path.name}: a mesh container needs a 3D scan")
            sp = ctx.params.get("input", {}).get("spacing", 1.0)
            return containers.from_mesh(path).voxel_mask(sp)
        from ...io.images import read_image

        img = read_image(path, ndim=ndim)
        return img.data > 0
    shape = params["shape"]
    if shape is None or len(shape) != ndim or not all(isinstance(v, int) and v > 0 for v in shape):
        raise SceneError(f"[generate] shape must be {ndim} positive integers (voxels), got {shape!r}")
    if params["container"] == "box":
        return np.ones(tuple(shape), bool)
    if params["container"] == "cylinder":
        return cylinder_mask(shape, radius=params["radius"])
    raise SceneError(f"[generate] container must be 'box' or 'cylinder', got {params['container']!r}")


def generated_pack(sample, params, ctx, seed, *, store=None, info=None):
    """A pack generated from the scan's sample with the [generate] parameters, in blocks on the ``[parallel]``
    cluster when the grid is large enough for them (`grainforge.generate.blocks.plan_blocks`).

    Parameters
    ----------
    sample : Sample
        The scan's grains and their distribution.
    params : dict
        The [generate] parameters (every `GenerateOptions` field of the same name).
    ctx : Context
        The scene's folder and parameters (grid, hard data file, ``[parallel]``).
    seed : int
        The random seed (the report's extra realisations take the next ones).
    store : path-like, optional
        The blocks' zarr store (a rerun reuses its finished blocks); a temporary folder when None.
    info : dict, optional
        Filled with ``blocks`` (1: one piece) and ``workers``.

    Returns
    -------
    Pack
        The generated pack.
    """
    import tempfile
    from dataclasses import fields

    import numpy as np

    from ...cluster import check_parallel, dask_client, worker_count
    from ...generate import GenerateOptions, generate
    from ...generate.blocks import check_assembly_memory, generate_blocked, plan_blocks
    from ...generate.paste import make_problem

    info = {} if info is None else info
    shape = params["shape"]
    if params["mask"] is None and isinstance(shape, list) and all(isinstance(v, int) and v > 0 for v in shape):
        check_assembly_memory(shape)  # before the grid is made
    grid = generate_grid(params, ctx, sample.ndim)
    hard = None
    if params["hard"] is not None:
        from ...io.images import read_image

        hard = read_image(scene_path(params["hard"], ctx), ndim=sample.ndim).data.astype(np.int8)
    opts = GenerateOptions(**{f.name: params[f.name] for f in fields(GenerateOptions) if f.name in params})
    parallel = ctx.params.get("parallel") or check_parallel({})
    blocks = []
    if hard is None and parallel["block"] != "none":  # hard data: one piece
        problem = make_problem(sample, grid, opts, None, None)
        blocks = plan_blocks(grid.shape, problem.template, problem.overlap, parallel["block"])
    if not blocks:
        info.update(blocks=1, workers=1)
        return generate(sample, grid, opts, rng=seed, hard=hard, progress=ctx.progress)
    with contextlib.ExitStack() as stack:
        if store is None:
            store = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="grainforge-blocks-"))) / "store"
        client = stack.enter_context(dask_client(parallel))
        workers = 1 if client is None else len(client.scheduler_info()["workers"])
        info.update(blocks=len(blocks), workers=workers or worker_count(parallel))
        return generate_blocked(
            sample, grid, opts, blocks, seed=seed, store=store, client=client, progress=ctx.progress
        )


def _run_generate(params, inputs, workdir, ctx):
    import shutil
    import time as _time

    from ...generate import measure
    from ...io.images import write_tiff

    sample = inputs["segment"]
    t0 = _time.perf_counter()
    # the blocks' store beside the stage's folder, which is made anew on each run: a run stopped part way keeps
    # its finished blocks for the next
    store = workdir.parent / (workdir.name.removesuffix(".partial") + ".blocks")
    info = {}
    pack = generated_pack(sample, params, ctx, params["seed"], store=store, info=info)
    shutil.rmtree(store, ignore_errors=True)  # the pack holds it all
    sim_seconds = _time.perf_counter() - t0
    t1 = _time.perf_counter()
    pack, pack_summary = measure(sample, pack, progress=ctx.progress)
    pack.save(workdir / "pack.npz")
    write_tiff(workdir / "pack_labels.tif", pack.labels, spacing=pack.spacing)
    write_tiff(workdir / "seams.tif", pack.seam, spacing=pack.spacing)
    return {
        "pack": pack_summary,
        "generate": {
            "patches": pack.patches,
            "resimulated": pack.resimulated,
            "smoothed": pack.smoothed,
            "template": list(pack.template),
            "overlap": list(pack.overlap),
            "relabel": pack.relabel,
            "blocks": info["blocks"],
            "workers": info["workers"],
            "simulation_seconds": sim_seconds,
            "container_voxels": int(pack.mask.sum()),
            "ndim": int(pack.labels.ndim),
            "metrics_seconds": _time.perf_counter() - t1,
        },
    }, pack


def _load_generate(workdir, params, ctx):
    from ...generate import Pack

    return Pack.load(workdir / "pack.npz")


GENERATE_STAGE = Stage(
    "generate",
    ("segment",),
    {
        "shape": Param(None, (list,), "grid size in voxels (z, y, x)"),
        "container": Param("box", (str,), "'box' or 'cylinder' (along z, inscribed unless radius)"),
        "radius": Param(None, NUM, "cylinder radius in voxels", check=POSITIVE),
        "mask": Param(
            None, (str,), "container as a voxel mask (.npy, .tif) or a watertight mesh (.stl), instead of shape"
        ),
        "template": Param(
            "auto",
            (str, int, list),
            "patch size, voxels; 'auto': the smallest multiple of 8 at least 1.5 times the scan's d90 grain diameter",
            check=between(4, None, whole=True),
        ),
        "overlap": Param(
            "auto", (str, int, list), "overlap between patches, voxels; 'auto': a quarter of the template", check=COUNT
        ),
        "k": Param(4, (int,), "pick among the k best candidates", check=COUNT),
        "tol": Param(None, NUM, "or among all within (1 + tol) of the best", check=NONNEGATIVE),
        "pick": Param("random", (str,), "'random' among those, or 'cheapest_cut' (the cheapest seam; slower)"),
        "path": Param("raster", (str,), "'raster' or 'random'"),
        "levels": Param(2, (int,), "search levels (coarse-to-fine)", check=between(1, 4, whole=True)),
        "symmetry": Param("none", (str,), "'none', 'flips' or 'rotations' of the scan"),
        "wall": Param("keep", (str,), "grains cut by the container wall: 'keep' or 'remove'"),
        "blend": Param(
            4.0, NUM, "width (voxels) of the signed-distance blend across seams; 0: hard cut", check=NONNEGATIVE
        ),
        "relabel": Param(
            "auto", (str,), "'auto', 'pasted' (the scan's grain ids, pieces joined) or 'resegment' (its watershed)"
        ),
        "contact_quantile": Param(
            0.95,
            NUM,
            "seam pieces sharing a wider face than this quantile of the scan's contacts are one grain",
            check=SHARE,
        ),
        "resimulate": Param(True, (bool,), "re-simulate the grains seams cross as whole scan grains"),
        "refill": Param(
            False,
            (bool,),
            "re-simulate more of them and give the solid freed back to the "
            "grains' notches, to the scan's porosity (rounder grains, coarser pores)",
        ),
        "smooth": Param(
            1.5,
            NUM,
            "sigma (voxels) of the volume-preserving smoothing of seam steps on the grains seams cut; 0: off",
            check=NONNEGATIVE,
        ),
        "hard": Param(None, (str,), "hard data file on the grid: 1 solid, 0 void, -1 unknown"),
        "seed": Param(0, (int,), "random seed: same seed, same pack", check=between(0, None, whole=True)),
    },
    _run_generate,
    _load_generate,
    version="6",
    files={"pack": "pack_labels.tif", "pack_data": "pack.npz", "seams": "seams.tif"},
)
