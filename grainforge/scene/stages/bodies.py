"""The bodies stage's adapter: DEM bodies of the pack, the refined pack or the scan."""

from __future__ import annotations

from ...errors import SceneError
from ..table import COUNT, NUM, POSITIVE, SHARE, Param, Stage, between

__all__ = ["BODY_SOURCES", "bodies_source", "labels_of", "BODIES_STAGE"]


def _bodies(labels, spacing, params, ctx, what, client):
    """The bodies of ``labels`` with the [bodies] parameters (on ``client``'s cluster when given)."""
    from ...bodies import build_bodies

    return build_bodies(
        labels,
        spacing=spacing,
        spheres=params["spheres"],
        precision=params["precision"],
        min_radius=params["min_radius"],
        mesh_faces=params["mesh_faces"],
        min_voxels=params["min_voxels"],
        iterations=params["iterations"],
        kind=params["kind"],
        grid_spacing=params["grid_spacing"],
        grid_cells=params["grid_cells"],
        nodes=params["nodes"],
        workers=params["workers"],
        progress=ctx.progress,
        meta={"source": what},
        client=client,
    )


def _run_bodies(params, inputs, workdir, ctx):
    import contextlib

    from ...bodies import write_bodies
    from ...cluster import check_parallel, dask_client
    from ...engines import yade_frame_report
    from ...io.atomic import write_csv

    what = params["source"]
    labels, spacing = labels_of(inputs, what)
    if labels.ndim != 3:
        raise SceneError(f"[bodies] DEM bodies need a 3D {what}, got a {labels.ndim}D one")
    parallel = ctx.params.get("parallel") or check_parallel({})
    remote = parallel["scheduler"] is not None or parallel["jobqueue"] is not None  # this machine: its own pool
    with dask_client(parallel) if remote else contextlib.nullcontext() as client:
        bodies = _bodies(labels, spacing, params, ctx, what, client)
    write_bodies(bodies, workdir, density=params["density"], meshes=params["mesh_faces"] is not None)
    frame_columns, frame_summary = yade_frame_report(bodies)
    write_csv(workdir / "body_errors.csv", {"label": bodies.labels, **bodies.errors, **frame_columns})
    summary = {
        **bodies.summary(),
        "source": what,
        "skipped_small": int(bodies.meta.get("skipped", 0)),
        **frame_summary,
    }
    return {"bodies": summary}, bodies


def _load_bodies(workdir, params, ctx):
    from ...bodies import BodySet

    return BodySet.load(workdir / "bodies.npz")


BODY_SOURCES = {"pack": "generate", "refined": "refine", "scan": None}


def bodies_source(params):
    """The stage whose labels ``[bodies] source`` names.

    Parameters
    ----------
    params : dict
        Every stage's parameters.

    Returns
    -------
    tuple of str
        ``('generate',)``, ``('refine',)``, or ``()`` for the scan (the segment stage every scene has).

    Raises
    ------
    SceneError
        An unknown source.
    """
    src = params["bodies"]["source"]
    if src not in BODY_SOURCES:
        raise SceneError(
            f"[bodies] source must be 'pack' (the generated pack), 'refined' (the pack after refine) "
            f"or 'scan', got {src!r}"
        )
    return (BODY_SOURCES[src],) if BODY_SOURCES[src] else ()


def labels_of(inputs, source):
    """The labelled image the bodies are built from, and its spacing.

    Parameters
    ----------
    inputs : dict
        Stage name -> its artefact, as a stage adapter receives them.
    source : str
        ``[bodies] source``: 'pack', 'refined' or 'scan'.

    Returns
    -------
    labels : ndarray of int
        The grains' labels.
    spacing : tuple of float
        Voxel size per axis (z, y, x).
    """
    if BODY_SOURCES.get(source):
        pack = inputs[BODY_SOURCES[source]]
        return pack.labels, pack.spacing
    return inputs["segment"].labels, inputs["segment"].spacing


def _check_bodies(params, outputs, needed, where) -> None:
    """One-sphere bodies only where YADE takes them (LIGGGHTS' templates and LAMMPS' rigid bodies need two);
    level sets only for YADE, in a box."""
    from ...bodies import KINDS, LEVEL_SET_ENGINES

    kind = params["bodies"]["kind"]
    if kind not in KINDS:
        raise SceneError(f"{where}[bodies] kind must be one of {', '.join(map(repr, KINDS))}, got {kind!r}")
    if kind == "levelset":
        others = [o for o in ("templates", "liggghts_deck", "lammps_deck") if o in outputs]
        if "settle" in needed and params["settle"]["engine"] not in LEVEL_SET_ENGINES:
            others.append(f"[settle] engine = {params['settle']['engine']!r}")
        if "study" in needed:
            others.append("the study stage")
        if others:
            raise SceneError(
                f"{where}[bodies] kind = 'levelset' with {', '.join(others)}: only YADE takes level-set bodies "
                f"(LS-DEM; LIGGGHTS, LAMMPS and the study's cell take clumps); settle and export with YADE "
                f"([settle] engine = 'yade', outputs yade_deck), or build clumps ([bodies] kind = 'clump')"
            )
        auto_cylinder = params["settle"]["container"] == "auto" and params["generate"]["container"] == "cylinder"
        if "settle" in needed and (params["settle"]["container"] not in ("box", "auto") or auto_cylinder):
            shape = "cylinder" if auto_cylinder else params["settle"]["container"]
            raise SceneError(
                f"{where}[bodies] kind = 'levelset' with a {shape} settle container: "
                f"YADE's level sets touch walls and boxes, not facets; give [settle] container = 'box' with its size"
            )
    if params["bodies"]["spheres"] != 1:
        return
    multi = [o for o in ("templates", "liggghts_deck", "lammps_deck") if o in outputs]
    if "settle" in needed and params["settle"]["engine"] in ("liggghts", "lammps"):
        multi.append(f"[settle] engine = {params['settle']['engine']!r}")
    if multi:
        raise SceneError(
            f"{where}[bodies] spheres = 1 with {', '.join(multi)}: LIGGGHTS' multisphere templates and "
            f"LAMMPS' rigid bodies need at least 2 spheres per body; give spheres = 2 or more, or leave "
            f"them out (YADE takes one-sphere bodies)"
        )


BODIES_STAGE = Stage(
    "bodies",
    ("segment",),
    {
        "source": Param(
            "pack",
            (str,),
            "'pack' (the generated pack), 'refined' (the pack after refine) or 'scan' (the scan's own grains)",
        ),
        "spheres": Param(20, (int,), "member spheres per clump (the most, with precision)", check=COUNT),
        "precision": Param(None, NUM, "stop each clump at this voxel precision (cheapest clump for it)", check=SHARE),
        "min_radius": Param(
            0.3, NUM, "smallest member sphere over the equivalent radius (sets the timestep)", check=SHARE
        ),
        "mesh_faces": Param(
            600, (int,), "target faces per mesh (0: no decimation)", check=between(0, None, whole=True)
        ),
        "min_voxels": Param(8, (int,), "grains smaller than this get no body", check=COUNT),
        "iterations": Param(
            50,
            (int,),
            "L-BFGS-B iterations fitting each clump to its grain after the greedy cover (0: none)",
            check=between(0, None, whole=True),
        ),
        "density": Param(2650.0, NUM, "kg/m^3, for the LIGGGHTS templates' mass and inertia", check=POSITIVE),
        "kind": Param("clump", (str,), "'clump' (multi-sphere clumps) or 'levelset' (YADE's LS-DEM, and clumps)"),
        "grid_spacing": Param(
            None, NUM, "level-set grid spacing, the pack's length unit (default: d_eq / grid_cells)", check=POSITIVE
        ),
        "grid_cells": Param(16, NUM, "level-set grid cells per equivalent diameter", check=between(4, None)),
        "nodes": Param(None, (int,), "surface nodes per level set (default: one per (0.037 d_eq)^2)", check=COUNT),
        "workers": Param(None, (int,), "processes (default: the CPUs available)", check=COUNT),
    },
    _run_bodies,
    _load_bodies,
    needs_from=bodies_source,
    version="3",
    files={
        "bodies": "bodies.npz",
        "clumps": "yade",
        "templates": "liggghts",
        "meshes": "meshes",
        "body_errors": "body_errors.csv",
    },
    folders=("clumps", "templates", "meshes"),
    check=_check_bodies,
)
