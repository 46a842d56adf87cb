"""Scene file -> stage plan (a DAG) -> run. The one place that wires the stages together.

A scene is a TOML file::

    output = "out/snow"                  # folder, relative to the scene file
    outputs = ["labels", "descriptors", "figure"]
    [input]
    path = "grainforge:snow"             # or a file/folder, relative to the scene file
    spacing = 1.0
    [segment]
    h = 0.5

The planner walks back from the requested outputs to the stages that make them and runs only
those, importing only what those stages need. Each stage's artefacts live in
``OUTPUT/.cache/STAGE-HASH/``, where HASH covers the stage's parameters, its code version and the
hashes of the stages it reads (the input stage hashes the file contents), so a rerun with one changed
parameter redoes only what depends on it. Every run writes ``OUTPUT/summary.json``: per stage its
wall seconds, whether it was cached, and its error metrics.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from . import __version__
from .errors import DiskFullError, InputError, SceneError
from .io.atomic import atomic_path, disk_full, write_json

__all__ = ["Param", "Stage", "Context", "Scene", "parse_scene", "Step", "plan", "run"]

log = logging.getLogger(__name__)

BUNDLED = {"grainforge:snow": "snow"}


# ----------------------------------------------------------------------------------------------
# stage definitions
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    default: Any
    types: tuple[type, ...]
    doc: str


@dataclass(frozen=True)
class Stage:
    """One stage: what it reads, its parameters, how to run it and how to load what it made."""

    name: str
    needs: tuple[str, ...]
    params: dict[str, Param]
    run: Callable  # (params, inputs: {stage: artefact}, workdir, ctx) -> (metrics, artefact)
    load: Callable | None  # (workdir, params, ctx) -> artefact, for a cached stage another one reads
    version: str = "1"  # bump when the stage's results change: the cache key includes it
    files: dict[str, str] = field(default_factory=dict)  # output name -> file name in workdir
    optional: dict[str, str] = field(default_factory=dict)  # output name -> extra stage it needs
    needs_from: Callable | None = None  # (scene params) -> extra stages chosen by parameters
    folders: tuple[str, ...] = ()  # outputs that are folders


@dataclass(frozen=True)
class Context:
    scene_dir: Path
    progress: bool = False
    params: dict = field(default_factory=dict)  # every stage's parameters (the container of 'auto' reads them)


NUM = (int, float)


def _tradeoffs_file(scene) -> Path | None:
    """The tradeoff curves the report places the run on: ``[report] tradeoffs``, or with ``"auto"`` the
    checkout's ``benchmarks/results/tradeoffs.json`` when there is one."""
    p = scene.params["report"]["tradeoffs"]
    if p == "auto":
        path = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "tradeoffs.json"
        return path if path.is_file() else None
    if not p:
        return None
    path = Path(p) if Path(p).is_absolute() else scene.scene_dir / p
    if not path.is_file():
        raise SceneError(
            f"[report] tradeoffs = {p!r}: no such file ({path}); give the JSON benchmarks/tradeoffs.py wrote, "
            "or '' for none"
        )
    return path


def _scene_path(p: str, ctx: Context) -> Path:
    """A path from the scene file: relative ones are relative to the scene's folder."""
    path = Path(p)
    return path if path.is_absolute() else (ctx.scene_dir / path)


def _resolve_input(params: dict, ctx: Context) -> Path:
    p = params["path"]
    if p in BUNDLED:
        from . import data

        return data.snow_path()
    return _scene_path(p, ctx)


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    for f in files:
        if f.is_file():
            h.update(f.name.encode())
            with open(f, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
    return h.hexdigest()


def _read_input(params: dict, ctx: Context):
    from .io.images import read_image

    raw = {k: params[k] for k in ("shape", "dtype", "byte_order", "offset", "rgb") if params.get(k) is not None}
    return read_image(_resolve_input(params, ctx), spacing=params["spacing"], ndim=params["ndim"], **raw)


def _run_input(params, inputs, workdir, ctx):
    img = _read_input(params, ctx)
    return {
        "input": {
            "shape": list(img.shape),
            "dtype": str(img.data.dtype),
            "spacing": list(img.spacing),
            "binary": img.is_binary,
        }
    }, img


def _load_input(workdir, params, ctx):
    return _read_input(params, ctx)  # the cache keeps only the content hash, not a copy of the scan


def _run_segment(params, inputs, workdir, ctx):
    from .io.images import write_tiff
    from .region import make_region
    from .sample import from_segmentation
    from .segment import check_granular, segment

    image = inputs["input"]
    region = make_region(ctx.params.get("input", {}).get("region", "all"), image.data, base=ctx.scene_dir)
    log.info("sample region: %s", region.how)
    kw = {k: v for k, v in params.items() if k not in ("include_border", "allow_few_grains", "split")}
    seg = segment(image, region=region, split_by=params["split"], **kw)
    warnings = check_granular(seg, allow_few_grains=params["allow_few_grains"], source=image.source)
    sample = from_segmentation(
        seg,
        include_border=params["include_border"],
        progress=ctx.progress,
        meta={"source": image.source, "params": params},
    )
    sample.save(workdir / "sample.npz")
    write_tiff(workdir / "labels.tif", seg.labels, spacing=seg.spacing)
    write_tiff(workdir / "binary.tif", seg.binary, spacing=seg.spacing)
    out = {
        "grains": sample.n_grains,
        "solid_fraction": sample.solid_fraction,
        "border_grains": sample.border_grains,
        "threshold": seg.threshold,
        "phases": seg.phases,
        "grain_phase": seg.grain_phase,
        "distribution_grains": int(sample.distribution_rows.sum()),
        "region": region.summary(),
        "split": seg.split,
        "denoise": seg.denoise,
    }
    if seg.trend is not None:
        out["trend"] = seg.trend.summary()
    if warnings:
        out["warnings"] = warnings
    return {"sample": out}, sample


def _load_segment(workdir, params, ctx):
    from .sample import Sample

    return Sample.load(workdir / "sample.npz")


def _grid(params, ctx: Context, ndim: int):
    """The generation grid from [generate]: a mask file, or a shape with a container."""
    import numpy as np

    from .generate import cylinder_mask

    if params["mask"] is not None:
        path = _scene_path(params["mask"], ctx)
        if path.suffix.lower() in (".stl", ".obj", ".ply"):
            # a container mesh, in the scan's length unit: voxelised at the scan's spacing
            from . import containers

            if ndim != 3:
                raise SceneError(f"[generate] mask {path.name}: a mesh container needs a 3D scan")
            sp = ctx.params.get("input", {}).get("spacing", 1.0)
            return containers.from_mesh(path).voxel_mask(sp)
        from .io.images import read_image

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


def _generated(sample, params, ctx, seed):
    """A pack generated from ``sample`` with the [generate] ``params`` and ``seed``."""
    from dataclasses import fields

    import numpy as np

    from .generate import GenerateOptions, generate

    grid = _grid(params, ctx, sample.ndim)
    hard = None
    if params["hard"] is not None:
        from .io.images import read_image

        hard = read_image(_scene_path(params["hard"], ctx), ndim=sample.ndim).data.astype(np.int8)
    opts = GenerateOptions(**{f.name: params[f.name] for f in fields(GenerateOptions) if f.name in params})
    return generate(sample, grid, opts, rng=seed, hard=hard, progress=ctx.progress)


def _run_generate(params, inputs, workdir, ctx):
    import time as _time

    from .generate import measure
    from .io.images import write_tiff

    sample = inputs["segment"]
    t0 = _time.perf_counter()
    pack = _generated(sample, params, ctx, params["seed"])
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
            "simulation_seconds": sim_seconds,
            "container_voxels": int(pack.mask.sum()),
            "ndim": int(pack.labels.ndim),
            "metrics_seconds": _time.perf_counter() - t1,
        },
    }, pack


def _load_generate(workdir, params, ctx):
    from .generate import Pack

    return Pack.load(workdir / "pack.npz")


def _run_report(params, inputs, workdir, ctx):
    from .report import plot_pack, plot_sample

    path = plot_sample(inputs["segment"], workdir / "sample.png", image=inputs["input"], index=params["slice"])
    out = {}
    if "generate" in inputs:
        plot_pack(inputs["segment"], inputs["generate"], workdir / "pack.png")
        # more realizations for the page's statistics band: the [generate] settings, the next seeds
        n = int(params["realizations"])
        if n > 1:
            import time as _time

            t0 = _time.perf_counter()
            gp = ctx.params["generate"]
            for i in range(1, n):
                _generated(inputs["segment"], gp, ctx, gp["seed"] + i).save(workdir / f"pack_{i}.npz")
            out = {"report": {"realizations": n, "realizations_seconds": _time.perf_counter() - t0}}
    return out, path


def _run_mismatch(params, inputs, workdir, ctx):
    from .io.images import write_tiff
    from .mismatch import find_defects

    sample, pack = inputs["segment"], inputs["generate"]
    d = find_defects(sample, pack, quantile=params["quantile"], table=pack.table)  # the generate stage's table
    d.to_csv(workdir / "defects.csv")
    d.save(workdir / "defects.npz")
    write_tiff(workdir / "error_map.tif", d.error_map)
    return {"mismatch": d.summary()}, d


def _load_mismatch(workdir, params, ctx):
    from .mismatch import Defects

    return Defects.load(workdir / "defects.npz")


def _run_refine(params, inputs, workdir, ctx):
    from .io.atomic import write_json
    from .io.images import write_tiff
    from .refine import refine_pack

    refined, after, res, summary = refine_pack(
        inputs["segment"],
        inputs["generate"],
        inputs["mismatch"],
        quantile=ctx.params["mismatch"]["quantile"],
        rng=params["seed"],
        tol=params["tolerance"],
        max_steps=params["max_steps"],
        subdivisions=params["subdivisions"],
        passes=params["passes"],
        workers=params["workers"],
        progress=ctx.progress,
    )
    refined.save(workdir / "pack.npz")
    after.save(workdir / "defects_after.npz")
    write_tiff(workdir / "refined_labels.tif", refined.labels, spacing=refined.spacing)
    write_json(workdir / "repairs.json", res.repairs)
    return {"refine": summary}, refined


def _load_refine(workdir, params, ctx):
    from .generate import Pack

    return Pack.load(workdir / "pack.npz")


def _run_flow(params, inputs, workdir, ctx):
    """Permeability per axis of the scan and of the pack (`grainforge.flow.compare`)."""
    from .flow import compare
    from .io.atomic import write_json

    source = _flow_source_name(ctx.params)
    pack = inputs[BODY_SOURCES[source]]
    out = {
        "source": source,
        **compare(inputs["segment"], pack, unit=float(params["unit"]), subvolume=params["subvolume"]),
    }
    if "settle" in inputs:  # the settled pack's interior beside the scan and the pack it was built from
        out.update(_settled_flow(inputs["settle"], out, float(params["unit"])))
    write_json(workdir / "flow.json", out)
    summary = {k: v for k, v in out.items() if k != "k_scan_subvolumes"}
    return {"flow": summary}, out


def _settled_flow(settled, compared, unit) -> dict:
    """Permeability of the settled pack's interior (`grainforge.settle.interior_pores`) against the scan's."""
    import numpy as np

    from .flow import permeability
    from .settle import interior_pores

    spacing = settled.spacing
    pore = interior_pores(settled.voxels, settled.container, spacing, settled.bodies)
    if min(pore.shape) < 8:
        return {"k_settled": None, "k_settled_rel_error": None, "settled_box": list(pore.shape)}
    k = permeability(pore, spacing=np.asarray(spacing, float) * unit)
    scan = compared["k_scan"]
    return {
        "k_settled": k.k,
        "k_settled_rel_error": {a: (k.k[a] / scan[a] - 1) if scan[a] > 0 else None for a in scan},
        "porosity_settled": k.porosity,
        "settled_box": list(pore.shape),
        "pores_settled": k.pores,
    }


def _flow_source_name(scene_params) -> str:
    """Which pack [flow] measures: 'pack' or 'refined'; 'auto' is the [bodies] source when that is a
    generated pack (the pack the scene goes on with), else the pack as generated."""
    src = scene_params["flow"]["source"]
    if src == "auto":
        src = scene_params["bodies"]["source"]
        return src if src in ("pack", "refined") else "pack"
    if src not in ("pack", "refined"):
        raise SceneError(f"[flow] source must be 'auto', 'pack' (as generated) or 'refined', got {src!r}")
    return src


def _flow_source(params):
    return (BODY_SOURCES[_flow_source_name(params)],)


def _run_bodies(params, inputs, workdir, ctx):
    from .bodies import build_bodies, write_bodies
    from .engines import yade_frame_report
    from .io.atomic import write_csv

    what = params["source"]
    labels, spacing = _labels_of(inputs, what)
    if labels.ndim != 3:
        raise SceneError(f"[bodies] DEM bodies need a 3D {what}, got a {labels.ndim}D one")
    bodies = build_bodies(
        labels,
        spacing=spacing,
        spheres=params["spheres"],
        precision=params["precision"],
        min_radius=params["min_radius"],
        mesh_faces=params["mesh_faces"],
        min_voxels=params["min_voxels"],
        iterations=params["iterations"],
        workers=params["workers"],
        progress=ctx.progress,
        meta={"source": what},
    )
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
    from .bodies import BodySet

    return BodySet.load(workdir / "bodies.npz")


BODY_SOURCES = {"pack": "generate", "refined": "refine", "scan": None}

#: output name -> (stage, file name in OUTPUT)
OUTPUTS: dict[str, tuple[str, str]] = {
    "labels": ("segment", "labels.tif"),
    "binary": ("segment", "binary.tif"),
    "descriptors": ("segment", "grains.csv"),
    "sample": ("segment", "sample.npz"),
    "figure": ("report", "sample.png"),
    "pack": ("generate", "pack_labels.tif"),
    "pack_data": ("generate", "pack.npz"),
    "seams": ("generate", "seams.tif"),
    "pack_figure": ("report", "pack.png"),
    "bodies": ("bodies", "bodies.npz"),
    "clumps": ("bodies", "yade"),
    "templates": ("bodies", "liggghts"),
    "meshes": ("bodies", "meshes"),
    "body_errors": ("bodies", "body_errors.csv"),
    "settled": ("settle", "settled.npz"),
    "settled_pack": ("settle", "settled_labels.tif"),
    "settled_figure": ("settle", "settled.png"),
    "wall_profile": ("settle", "wall_profile.png"),
    "settle_log": ("settle", "settle.log"),
    "settled_clumps": ("settle", "yade_settled"),
    "check": ("check", "check.json"),
    "flow": ("flow", "flow.json"),
    "defects": ("mismatch", "defects.csv"),
    "error_map": ("mismatch", "error_map.tif"),
    "refined_pack": ("refine", "refined_labels.tif"),
    "repairs": ("refine", "repairs.json"),
    "yade_deck": ("export", "yade_deck"),
    "liggghts_deck": ("export", "liggghts_deck"),
    "lammps_deck": ("export", "lammps_deck"),
    "vtk": ("export", "vtk"),
    "summary": ("", "summary.json"),
    "report": ("", "report.md"),  # the page, written after every stage (with report/ of its pictures)
}

#: outputs that make a scene settle (the settle stage's own, and the check of the settled pack)
SETTLE_OUTPUTS = tuple(o for o, (stage, _) in OUTPUTS.items() if stage in ("settle", "check"))


def _bodies_source(params):
    src = params["bodies"]["source"]
    if src not in BODY_SOURCES:
        raise SceneError(
            f"[bodies] source must be 'pack' (the generated pack), 'refined' (the pack after refine) "
            f"or 'scan', got {src!r}"
        )
    return (BODY_SOURCES[src],) if BODY_SOURCES[src] else ()


def _labels_of(inputs, source):
    """The labelled image the bodies were built from, and its spacing."""
    if BODY_SOURCES.get(source):
        pack = inputs[BODY_SOURCES[source]]
        return pack.labels, pack.spacing
    return inputs["segment"].labels, inputs["segment"].spacing


def _container(params, scene_params, ctx: Context):
    """The settle container from [settle], or 'auto': the generation grid's container in physical units."""
    from . import containers

    kind = params["container"]
    if kind == "auto":
        g = scene_params["generate"]
        if BODY_SOURCES.get(scene_params["bodies"]["source"]) is None or g["shape"] is None:
            raise SceneError(
                "[settle] container = 'auto' takes the generation grid's container; with bodies "
                "from the scan or a mask grid, give container = 'cylinder', 'box' or 'mesh'"
            )
        sp = scene_params["input"]["spacing"]
        sp = [float(sp)] * 3 if isinstance(sp, (int, float)) else [float(v) for v in sp]
        nz, ny, nx = g["shape"]
        if g["container"] == "cylinder":
            r = (g["radius"] if g["radius"] is not None else min(ny, nx) / 2.0) * sp[2]
            return containers.cylinder(r, nz * sp[0], centre=(r, r))
        return containers.box(nx * sp[2], ny * sp[1], nz * sp[0])
    if kind == "cylinder":
        if params["radius"] is None or params["height"] is None:
            raise SceneError("[settle] container = 'cylinder' needs radius and height (the pack's length unit)")
        return containers.cylinder(params["radius"], params["height"], centre=(params["radius"], params["radius"]))
    if kind == "box":
        size = params["size"]
        if not (isinstance(size, list) and len(size) == 3):
            raise SceneError(f"[settle] container = 'box' needs size = [lx, ly, lz], got {size!r}")
        return containers.box(*[float(v) for v in size])
    if kind == "mesh":
        if params["mesh"] is None:
            raise SceneError("[settle] container = 'mesh' needs mesh = 'container.stl' (a watertight STL)")
        return containers.from_mesh(_scene_path(params["mesh"], ctx))
    raise SceneError(f"[settle] container must be 'auto', 'cylinder', 'box' or 'mesh', got {kind!r}")


def _material(params, bodies, container, scene_params, engine=None):
    """The [settle] material for ``engine`` (default the settle engine); ``young = 'auto'`` is
    `grainforge.engines.contact_young` for these bodies and that engine's contact law."""
    from .engines import Material, contact_young, engine_module

    young = params["young"]
    if young == "auto":
        tol = scene_params.get("check", {}).get("tolerance", 0.01)
        law = engine_module(engine or params["engine"]).CONTACT_LAW
        young = contact_young(
            bodies,
            container,
            density=params["density"],
            unit=params["unit"],
            tolerance=tol,
            law=law,
            poisson=params["poisson"],
        )
    elif isinstance(young, str):
        raise SceneError(f"[settle] young must be a number (Pa) or 'auto', got {young!r}")
    return Material(young=young, poisson=params["poisson"], density=params["density"], friction=params["friction"])


def _settle_start(params, scene_params) -> str:
    """[settle] start: 'pour' or 'generated' (bodies from a generated pack only); 'auto' is 'generated' for
    bodies of a generated pack settled in its own container (container = 'auto'), else 'pour'."""
    start = params["start"]
    if start not in ("generated", "pour", "auto"):
        raise SceneError(f"[settle] start must be 'auto', 'pour' or 'generated', got {start!r}")
    if start == "auto":
        generated = BODY_SOURCES.get(scene_params["bodies"]["source"]) is not None
        return "generated" if generated and params["container"] == "auto" else "pour"
    if start == "generated" and BODY_SOURCES.get(scene_params["bodies"]["source"]) is None:
        raise SceneError("[settle] start = 'generated' needs bodies from a generated pack ([bodies] source)")
    return start


def _segment_words(params) -> None:
    """[segment]'s words (threshold, flatten, split, h, sigma), checked when the scene is read."""
    from .grey import THRESHOLD_METHODS
    from .segment import FLATTEN, SPLIT_BY

    allowed = {"threshold": THRESHOLD_METHODS, "flatten": FLATTEN, "split": SPLIT_BY}
    allowed.update(h=("auto",), sigma=("auto",), denoise=("auto",))
    for key, words in allowed.items():
        v = params.get(key)
        if isinstance(v, str) and v not in words:
            more = " or a number" if key in ("threshold", "h", "sigma", "denoise") else ""
            raise SceneError(f"[segment] {key} = {v!r}: must be {' / '.join(map(repr, words))}{more}")


def _settle_porosity(params, scan=None) -> float | None:
    """[settle] porosity: None, a number, or 'scan': the porosity of ``scan`` (1 - its solid fraction in its
    region). Without ``scan`` (the plan) only the value is checked."""
    v = params["porosity"]
    if isinstance(v, str):
        if v != "scan":
            raise SceneError(f"[settle] porosity must be a number in (0, 1) or 'scan', got {v!r}")
        return None if scan is None else 1.0 - float(scan.solid_fraction)
    return v


def _run_settle(params, inputs, workdir, ctx):
    from .report import plot_settled, plot_wall_profile
    from .settle import settle_pack, settle_to_porosity

    bodies = inputs["bodies"]
    scene_params = ctx.params
    container = _container(params, scene_params, ctx)
    material = _material(params, bodies, container, scene_params)
    labels, spacing = _labels_of(inputs, scene_params["bodies"]["source"])
    tol = scene_params.get("check", {}).get("tolerance", 0.01)
    target = _settle_porosity(params, inputs["segment"])
    if target is None:
        how = dict(tolerance=tol)
    else:
        how = dict(
            target=target,
            tolerance=params["porosity_tolerance"],
            max_tries=params["porosity_tries"],
            check_tolerance=tol,
        )
    pack = (settle_pack if target is None else settle_to_porosity)(
        bodies,
        container,
        labels,
        spacing,
        scan=inputs["segment"],
        **how,
        start=_settle_start(params, scene_params),
        workdir=workdir / "engine",
        engine=params["engine"],
        unit=params["unit"],
        material=material,
        damping=params["damping"],
        dt_factor=params["dt_factor"],
        dt=params["dt"],
        max_steps=params["max_steps"],
        check_every=params["check_every"],
        unbalanced=params["unbalanced"],
        kinetic=params["kinetic"],
        threads=params["threads"],
        ranks=None if params["ranks"] == "auto" else params["ranks"],
        oversubscribe=params["oversubscribe"],
        rng=params["seed"],
        progress=ctx.progress,
        timeout=params["timeout"],
        stall=params["stall"],
    )
    pack.save(workdir)
    res = pack.result
    plot_settled(
        pack.voxels,
        container,
        pack.spacing,
        workdir / "settled.png",
        history=res.history,
        title=f"{len(bodies)} grains settled with {res.engine} from the {res.start} start ({res.steps} steps, "
        f"{'settled' if res.settled else 'NOT settled'})",
    )
    plot_wall_profile(pack.profile, workdir / "wall_profile.png")
    summary = {**pack.summary(), "young": float(material.young)}
    return {"settle": summary}, Settled(pack.bodies, container, pack.voxels, pack.spacing)


class Settled:
    """The settle stage's value: ``bodies`` at rest in their ``container``, and the settled pack as voxels
    (``voxels``, ``spacing``), read from ``settled_labels.tif`` on first use when the stage came from its cache
    (only the flow stage reads them)."""

    def __init__(self, bodies, container, voxels=None, spacing=None, *, path=None):
        self.bodies, self.container, self._voxels, self._spacing, self._path = bodies, container, voxels, spacing, path

    def _read(self):
        if self._voxels is None:
            from .io.images import read_image

            img = read_image(self._path)
            self._voxels, self._spacing = img.data, tuple(float(v) for v in img.spacing)

    @property
    def voxels(self):
        self._read()
        return self._voxels

    @property
    def spacing(self) -> tuple:
        self._read()
        return self._spacing


def _load_settle(workdir, params, ctx):
    import numpy as np

    from .bodies import BodySet
    from .containers import Container

    with np.load(workdir / "container.npz") as z:
        c = Container(str(z["kind"]), z["vertices"], z["faces"], tuple(z["size"].tolist()), z["origin"])
    return Settled(BodySet.load(workdir / "settled.npz"), c, path=workdir / "settled_labels.tif")


def _run_check(params, inputs, workdir, ctx):
    from .check import check

    res = check(inputs["settle"].bodies, inputs["settle"].container, tolerance=params["tolerance"])
    rows = {
        "pairs": res.pairs.tolist(),
        "depth_over_deq": res.depth_over_deq.tolist(),
        "outside": res.outside.tolist(),
        **res.summary(),
    }
    from .io.atomic import write_json

    write_json(workdir / "check.json", rows)
    return {"check": res.summary()}, res


EXPORT_OUTPUTS = {"yade_deck": "yade", "liggghts_deck": "liggghts", "lammps_deck": "lammps", "vtk": "vtk"}


def _export_source(params):
    src = params["export"]["source"]
    if src not in ("settled", "bodies"):
        raise SceneError(
            f"[export] source must be 'settled' (the settled pack) or 'bodies' (the bodies where "
            f"they were built), got {src!r}"
        )
    return ("settle",) if src == "settled" else _bodies_source(params)


def _run_export(params, inputs, workdir, ctx):
    from .export import export

    sp = ctx.params["settle"]
    if params["source"] == "settled":
        bodies, container = inputs["settle"].bodies, inputs["settle"].container
    else:
        bodies = inputs["bodies"]
        container = _container(sp, ctx.params, ctx)
    material = _material(sp, bodies, container, ctx.params, engine="yade")
    hertz_material = _material(sp, bodies, container, ctx.params, engine="liggghts")
    study = {
        "study": params["study"],
        "steps": params["steps"],
        "gravity": params["gravity"],
        "dt_factor": sp["dt_factor"],
        "dt": sp["dt"],
        "strain": params["strain"],
        "strain_rate": params["strain_rate"],
    }
    written = export(
        bodies,
        container,
        workdir,
        formats=tuple(params["formats"]),
        material=material,
        hertz_material=hertz_material,
        unit=sp["unit"],
        **study,
    )
    files = sum(1 for d in written.values() for f in Path(d).rglob("*") if f.is_file())
    return {
        "export": {
            "formats": sorted(written),
            "files": files,
            "bodies": len(bodies),
            "young": float(material.young),
            "hertz_young": float(hertz_material.young),
        }
    }, written


STAGES: dict[str, Stage] = {
    s.name: s
    for s in [
        Stage(
            "input",
            (),
            {
                "path": Param(
                    None, (str,), "image file or folder, relative to the scene; 'grainforge:snow' for the bundled scan"
                ),
                "spacing": Param(1.0, (int, float, list), "voxel size per axis (z, y, x), or one number"),
                "ndim": Param(None, (int,), "expected dimension, 2 or 3"),
                "shape": Param(None, (list,), ".raw only: shape (z, y, x)"),
                "dtype": Param(None, (str,), ".raw only: numpy dtype, e.g. 'uint16'"),
                "byte_order": Param("little", (str,), ".raw only: 'little' or 'big'"),
                "offset": Param(0, (int,), ".raw only: header bytes to skip"),
                "rgb": Param("error", (str,), "an RGB TIFF: 'error', or 'luminance' to convert it to grey"),
                "region": Param(
                    "auto",
                    (str, dict),
                    "the part of the image that is sample: 'auto' (a blank frame or "
                    "a cylindrical field of view found from the image), 'all', a mask file, "
                    "{box = [[lo, hi], ...]} or {cylinder = {centre = [y, x], radius = r}} (voxels)",
                ),
            },
            _run_input,
            _load_input,
        ),
        Stage(
            "segment",
            ("input",),
            {
                "threshold": Param(
                    "auto",
                    (str, int, float, list),
                    "'auto' (Otsu where the phases' peaks are separate, a Gaussian mixture where they overlap), "
                    "'otsu', 'mixture', a grey value, or the grey values between the phases",
                ),
                "flatten": Param(
                    "auto",
                    (str,),
                    "the scan's smooth intensity trend (radial, along the axes) divided out before thresholding: "
                    "'auto' (where it matters against the gaps between the phases), 'none', 'always'",
                ),
                "denoise": Param(
                    "auto",
                    (str, int),
                    "median filter size before thresholding, 0 for none; 'auto': 3, none for grains under 4 voxels "
                    "in half-width",
                ),
                "invert": Param(False, (bool,), "solid is the dark phase (two phases)"),
                "phases": Param(2, (int,), "grey phases of the scan: 2 (grain, pore), 3 (grain, matrix, pore), ..."),
                "grain_phase": Param(None, (int,), "which phase is grain, 0 the darkest (default: the brightest)"),
                "allow_few_grains": Param(
                    False,
                    (bool,),
                    "go on when the result does not look like a granular sample "
                    "(one grain filling it, fewer than 30 whole grains, ...), with a warning",
                ),
                "fill_pores": Param(True, (bool,), "fill pores enclosed in the solid"),
                "min_size": Param(32, (int,), "smallest speck and grain kept, in voxels"),
                "h": Param(
                    "auto",
                    (str, int, float),
                    "watershed seed depth in voxels: lower splits more, higher merges more; 'auto': a tenth of "
                    "the grains' half-width",
                ),
                "sigma": Param(
                    "auto",
                    (str, int, float),
                    "smoothing of the distance transform before seeding, voxels; 'auto': a fifth of the grains' "
                    "half-width",
                ),
                "split": Param(
                    "auto",
                    (str,),
                    "'auto': touching grains part along the darker line of their contact (seeds from the grains' "
                    "cores); 'distance': by the distance transform alone",
                ),
                "include_border": Param(False, (bool,), "let border-cut grains into the distributions"),
            },
            _run_segment,
            _load_segment,
            version="4",
            files={"labels": "labels.tif", "binary": "binary.tif", "descriptors": "sample.csv", "sample": "sample.npz"},
        ),
        Stage(
            "generate",
            ("segment",),
            {
                "shape": Param(None, (list,), "grid size in voxels (z, y, x)"),
                "container": Param("box", (str,), "'box' or 'cylinder' (along z, inscribed unless radius)"),
                "radius": Param(None, NUM, "cylinder radius in voxels"),
                "mask": Param(
                    None, (str,), "container as a voxel mask (.npy, .tif) or a watertight mesh (.stl), instead of shape"
                ),
                "template": Param(
                    "auto",
                    (str, int, list),
                    "patch size, voxels; 'auto': the smallest multiple of 8 "
                    "at least 1.5 times the scan's d90 grain diameter",
                ),
                "overlap": Param(
                    "auto", (str, int, list), "overlap between patches, voxels; 'auto': a quarter of the template"
                ),
                "k": Param(4, (int,), "pick among the k best candidates"),
                "tol": Param(None, NUM, "or among all within (1 + tol) of the best"),
                "pick": Param("random", (str,), "'random' among those, or 'cheapest_cut' (the cheapest seam; slower)"),
                "path": Param("raster", (str,), "'raster' or 'random'"),
                "levels": Param(2, (int,), "search levels (coarse-to-fine)"),
                "symmetry": Param("none", (str,), "'none', 'flips' or 'rotations' of the scan"),
                "wall": Param("keep", (str,), "grains cut by the container wall: 'keep' or 'remove'"),
                "blend": Param(4.0, NUM, "width (voxels) of the signed-distance blend across seams; 0: hard cut"),
                "relabel": Param("resegment", (str,), "'resegment' (the scan's watershed) or 'pasted'"),
                "contact_quantile": Param(
                    0.95,
                    NUM,
                    "seam pieces sharing a wider face than this quantile of the scan's contacts are one grain",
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
                ),
                "hard": Param(None, (str,), "hard data file on the grid: 1 solid, 0 void, -1 unknown"),
                "seed": Param(0, (int,), "random seed: same seed, same pack"),
            },
            _run_generate,
            _load_generate,
            version="4",
            files={"pack": "pack_labels.tif", "pack_data": "pack.npz", "seams": "seams.tif"},
        ),
        Stage(
            "bodies",
            ("segment",),
            {
                "source": Param(
                    "pack",
                    (str,),
                    "'pack' (the generated pack), 'refined' (the pack after refine) or 'scan' (the scan's own grains)",
                ),
                "spheres": Param(20, (int,), "member spheres per clump (the most, with precision)"),
                "precision": Param(None, NUM, "stop each clump at this voxel precision (cheapest clump for it)"),
                "min_radius": Param(0.3, NUM, "smallest member sphere over the equivalent radius (sets the timestep)"),
                "mesh_faces": Param(600, (int,), "target faces per mesh (0: no decimation)"),
                "min_voxels": Param(8, (int,), "grains smaller than this get no body"),
                "iterations": Param(
                    50, (int,), "L-BFGS-B iterations fitting each clump to its grain after the greedy cover (0: none)"
                ),
                "density": Param(2650.0, NUM, "kg/m^3, for the LIGGGHTS templates' mass and inertia"),
                "workers": Param(None, (int,), "processes (default: the CPUs available)"),
            },
            _run_bodies,
            _load_bodies,
            needs_from=_bodies_source,
            version="2",
            files={
                "bodies": "bodies.npz",
                "clumps": "yade",
                "templates": "liggghts",
                "meshes": "meshes",
                "body_errors": "body_errors.csv",
            },
            folders=("clumps", "templates", "meshes"),
        ),
        Stage(
            "settle",
            ("bodies", "segment"),
            {
                "engine": Param("yade", (str,), "'yade', 'liggghts' or 'lammps'"),
                "container": Param("auto", (str,), "'auto' (the generation grid's), 'cylinder', 'box' or 'mesh'"),
                "radius": Param(None, NUM, "cylinder radius (the pack's length unit)"),
                "height": Param(None, NUM, "cylinder height"),
                "size": Param(None, (list,), "box [lx, ly, lz]"),
                "mesh": Param(None, (str,), "container STL (watertight; its top is opened)"),
                "unit": Param(1e-4, NUM, "metres per length unit of the pack (the engine runs in SI)"),
                "young": Param(
                    "auto",
                    (str, int, float),
                    "Young's modulus, Pa, or 'auto': the softest that keeps overlaps under half the "
                    "check's tolerance under the pack's weight (softer settles in fewer steps)",
                ),
                "poisson": Param(0.3, NUM, "Poisson's ratio"),
                "density": Param(2650.0, NUM, "kg/m^3"),
                "friction": Param(0.5, NUM, "friction coefficient"),
                "damping": Param(0.4, NUM, "YADE's numerical damping"),
                "dt_factor": Param(0.2, NUM, "timestep over the Rayleigh time of the smallest member sphere"),
                "dt": Param(None, NUM, "a fixed timestep, s (capped at 0.3 of the Rayleigh time)"),
                "max_steps": Param(200000, (int,), "step limit: reaching it reports settled = false"),
                "check_every": Param(2000, (int,), "steps between settling checks"),
                "unbalanced": Param(0.01, NUM, "settled below this unbalanced force ratio"),
                "kinetic": Param(1e-5, NUM, "and below this kinetic energy over (M g d_eq)"),
                "threads": Param(
                    "auto",
                    (int, str),
                    "YADE OpenMP threads, or 'auto': the cores no other process keeps busy when the run starts",
                ),
                "ranks": Param(
                    "auto", (int, str), "LAMMPS MPI ranks (mpirun -np), or 'auto': the cores this process may use"
                ),
                "timeout": Param(None, NUM, "seconds before the engine is stopped (an error); none by default"),
                "stall": Param(
                    600.0,
                    NUM,
                    "seconds without output from the engine before it is stopped as hung (an upper bound: a "
                    "silence of 10 times its longest interval between outputs, at least 120 s, is one too)",
                ),
                "oversubscribe": Param(
                    False, (bool,), "keep threads and ranks above the CPUs this process may use (else lowered)"
                ),
                "seed": Param(0, (int,), "orientations of the loose cloud"),
                "start": Param(
                    "auto",
                    (str,),
                    "'pour' (a loose cloud poured in), 'generated' (the bodies where their grains are in the "
                    "generated pack, overlaps removed, then gravity) or 'auto': generated when the bodies come "
                    "from a generated pack and settle into its own container (container = 'auto'), else pour",
                ),
                "porosity": Param(
                    None,
                    NUM + (str,),
                    "an interior porosity to reach, in (0, 1), or 'scan' (the segmented scan's porosity in its "
                    "region), by the friction during deposition (none: what the start gives)",
                ),
                "porosity_tolerance": Param(0.01, NUM, "how close the interior porosity must come"),
                "porosity_tries": Param(6, (int,), "pours at most in the search for the porosity"),
            },
            _run_settle,
            _load_settle,
            needs_from=_bodies_source,
            version="2",
            files={
                "settled": "settled.npz",
                "settled_pack": "settled_labels.tif",
                "settle_log": "settle.log",
                "settled_figure": "settled.png",
                "wall_profile": "wall_profile.png",
                "settled_clumps": "yade_settled",
            },
            folders=("settled_clumps",),
        ),
        Stage(
            "check",
            ("settle",),
            {"tolerance": Param(0.01, NUM, "allowed penetration over the smaller equivalent diameter")},
            _run_check,
            None,
            files={"check": "check.json"},
        ),
        Stage(
            "export",
            ("bodies",),
            {
                "formats": Param(
                    "auto",
                    (str, list),
                    "'auto' (the deck outputs the scene asks for) or a list of 'yade', 'liggghts', 'lammps', 'vtk'",
                ),
                "source": Param("settled", (str,), "'settled' (the settled pack) or 'bodies' (where they were built)"),
                "study": Param("settle", (str,), "the YADE deck's study: 'settle' or 'compression'"),
                "steps": Param(100000, (int,), "step limit of the decks' runs"),
                "gravity": Param(9.81, NUM, "m/s^2 (0 for none)"),
                "strain": Param(0.02, NUM, "compression: axial strain to reach"),
                "strain_rate": Param(0.5, NUM, "compression: plate speed over the pack height, 1/s"),
            },
            _run_export,
            None,
            needs_from=_export_source,
            version="2",
            files={
                "yade_deck": "yade_deck",
                "liggghts_deck": "liggghts_deck",
                "lammps_deck": "lammps_deck",
                "vtk": "vtk",
            },
            folders=("yade_deck", "liggghts_deck", "lammps_deck", "vtk"),
        ),
        Stage(
            "mismatch",
            ("segment", "generate"),
            {
                "quantile": Param(
                    0.05,
                    NUM,
                    "false-alarm rate on real grains: a pack grain is a shape outlier below this "
                    "quantile of the scan's own log densities, fused beyond its waist-depth quantile",
                )
            },
            _run_mismatch,
            _load_mismatch,
            version="3",
            files={"defects": "defects.csv", "error_map": "error_map.tif"},
        ),
        Stage(
            "refine",
            ("segment", "generate", "mismatch"),
            {
                "tolerance": Param(
                    0.03,
                    NUM,
                    "a repaired grain is done when sphericity, elongation and flatness are "
                    "this close to its drawn targets",
                ),
                "max_steps": Param(
                    30,
                    (int,),
                    "evolution step limit per grain (benchmarks/refine.py: 30 gives what 300 gives, in less time)",
                ),
                "passes": Param(8, (int,), "passes: each after the first repairs what the last one made or changed"),
                "subdivisions": Param(3, (int,), "icosphere subdivisions (3: 642 vertices)"),
                "seed": Param(0, (int,), "the targets' draws"),
                "workers": Param(
                    None,
                    (int,),
                    "processes for the repairs (default: the CPUs available; the result does not depend on it)",
                ),
            },
            _run_refine,
            _load_refine,
            version="5",
            files={"refined_pack": "refined_labels.tif", "repairs": "repairs.json"},
        ),
        Stage(
            "flow",
            ("segment",),
            {
                "source": Param(
                    "auto",
                    (str,),
                    "the pack measured: 'pack' (as generated), 'refined', or 'auto' "
                    "(the [bodies] source when it is one of these, else 'pack')",
                ),
                "unit": Param(
                    "settle", (str, int, float), "metres per length unit of the scan ('settle': [settle] unit)"
                ),
                "subvolume": Param(
                    64,
                    (int,),
                    "side, voxels, of the scan's 8 corner sub-volumes whose spread of k "
                    "is the scale the pack is judged against (0: none)",
                ),
            },
            _run_flow,
            None,
            # a scene that settles also gets the settled interior's permeability (never a settle for flow alone)
            optional={o: "settle" for o in SETTLE_OUTPUTS},
            needs_from=_flow_source,
            version="3",
            files={"flow": "flow.json"},
        ),
        Stage(
            "report",
            ("input", "segment"),
            {
                "slice": Param(None, (int,), "index of the slice shown (axis 0); the middle one by default"),
                "realizations": Param(
                    1,
                    (int,),
                    "packs whose statistics the page shows as a band: the generate "
                    "stage's and realizations - 1 more with the next seeds (with a pack_figure)",
                ),
                "tradeoffs": Param(
                    "auto",
                    (str,),
                    "benchmarks/tradeoffs.py's JSON, on whose curves the page places this run "
                    "('auto': the checkout's benchmarks/results/tradeoffs.json when there is one; '' for none)",
                ),
            },
            _run_report,
            None,
            version="2",
            files={"figure": "sample.png", "pack_figure": "pack.png"},
            optional={"pack_figure": "generate"},
        ),
    ]
}

#: stages named by the design that later versions add; a scene naming them gets a clear error
PLANNED: tuple[str, ...] = ()

TOP_KEYS = {"output", "outputs", *STAGES}


# ----------------------------------------------------------------------------------------------
# scene parsing and validation
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    path: Path | None
    output: Path
    outputs: tuple[str, ...]
    params: dict[str, dict]  # stage -> full parameter dict (defaults filled in)

    @property
    def scene_dir(self) -> Path:
        return self.path.parent if self.path else Path.cwd()


def _between(lo, hi, *, lo_open=False, hi_open=False, whole=False):
    """A range check for `RANGES`: None when ``v`` is inside, else what it must be."""

    def check(v):
        import math

        if whole and not isinstance(v, int):
            return "a whole number"
        if not math.isfinite(v):
            return "finite"
        bad = (v <= lo if lo_open else v < lo) if lo is not None else False
        bad |= (v >= hi if hi_open else v > hi) if hi is not None else False
        if bad:
            left = "" if lo is None else ("more than " if lo_open else "at least ") + f"{lo:g}"
            right = "" if hi is None else ("less than " if hi_open else "at most ") + f"{hi:g}"
            return " and ".join(p for p in (left, right) if p)
        return None

    return check


_POS = _between(0, None, lo_open=True)
_NONNEG = _between(0, None)
_COUNT = _between(1, None, whole=True)
_SHARE = _between(0, 1, lo_open=True)
#: the range of every numeric scene key (strings such as "auto" and lists are checked where they are used)
RANGES = {
    ("input", "offset"): _between(0, None, whole=True),
    ("input", "ndim"): _between(2, 3, whole=True),
    ("segment", "denoise"): _between(0, 25, whole=True),
    ("segment", "min_size"): _COUNT,
    ("segment", "h"): _POS,
    ("segment", "sigma"): _NONNEG,
    ("segment", "phases"): _between(2, 5, whole=True),
    ("segment", "grain_phase"): _between(0, 4, whole=True),
    ("generate", "radius"): _POS,
    ("generate", "template"): _between(4, None, whole=True),
    ("generate", "overlap"): _COUNT,
    ("generate", "k"): _COUNT,
    ("generate", "tol"): _NONNEG,
    ("generate", "levels"): _between(1, 4, whole=True),
    ("generate", "blend"): _NONNEG,
    ("generate", "contact_quantile"): _SHARE,
    ("generate", "smooth"): _NONNEG,
    ("generate", "seed"): _between(0, None, whole=True),
    ("bodies", "spheres"): _COUNT,
    ("bodies", "precision"): _SHARE,
    ("bodies", "min_radius"): _SHARE,
    ("bodies", "mesh_faces"): _between(0, None, whole=True),
    ("bodies", "min_voxels"): _COUNT,
    ("bodies", "iterations"): _between(0, None, whole=True),
    ("bodies", "density"): _POS,
    ("bodies", "workers"): _COUNT,
    ("settle", "radius"): _POS,
    ("settle", "height"): _POS,
    ("settle", "unit"): _POS,
    ("settle", "young"): _POS,
    ("settle", "poisson"): _between(0, 0.5, hi_open=True),
    ("settle", "density"): _POS,
    ("settle", "friction"): _NONNEG,
    ("settle", "damping"): _between(0, 1, hi_open=True),
    ("settle", "dt_factor"): _between(0, 1, lo_open=True),
    ("settle", "dt"): _POS,
    ("settle", "max_steps"): _COUNT,
    ("settle", "check_every"): _COUNT,
    ("settle", "unbalanced"): _POS,
    ("settle", "kinetic"): _POS,
    ("settle", "threads"): _COUNT,
    ("settle", "ranks"): _COUNT,
    ("settle", "seed"): _between(0, None, whole=True),
    ("settle", "porosity"): _between(0, 1, lo_open=True, hi_open=True),
    ("settle", "porosity_tolerance"): _between(0, 0.5, lo_open=True),
    ("settle", "porosity_tries"): _between(2, None, whole=True),
    ("settle", "timeout"): _POS,
    ("settle", "stall"): _POS,
    ("check", "tolerance"): _between(0, 1, lo_open=True),
    ("export", "steps"): _COUNT,
    ("export", "gravity"): _NONNEG,
    ("export", "strain"): _between(0, 1, lo_open=True, hi_open=True),
    ("export", "strain_rate"): _POS,
    ("mismatch", "quantile"): _between(0, 0.5, lo_open=True),
    ("refine", "tolerance"): _POS,
    ("refine", "max_steps"): _COUNT,
    ("refine", "passes"): _COUNT,
    ("refine", "subdivisions"): _between(1, 5, whole=True),
    ("refine", "seed"): _between(0, None, whole=True),
    ("refine", "workers"): _COUNT,
    ("flow", "unit"): _POS,
    ("flow", "subvolume"): _between(0, None, whole=True),
    ("report", "slice"): _between(0, None, whole=True),
    ("report", "realizations"): _COUNT,
}


def _check_range(stage: str, key: str, value, spec: Param):
    check = RANGES.get((stage, key))
    if check is None or isinstance(value, (str, list, dict)) or value is None:
        return
    why = check(value)
    if why:
        raise SceneError(f"[{stage}] {key} = {value!r}: must be {why} ({spec.doc})")


def _check_type(stage: str, key: str, value, spec: Param):
    ok = isinstance(value, spec.types) and not (isinstance(value, bool) and bool not in spec.types)
    if not ok:
        names = " or ".join(t.__name__ for t in spec.types)
        raise SceneError(f"[{stage}] {key} = {value!r}: expected {names} ({spec.doc})")


def parse_scene(source: str | os.PathLike | dict, *, output: str | os.PathLike | None = None) -> Scene:
    """Read and validate a scene (a TOML file path or an already parsed dict).

    Parameters
    ----------
    source : path-like or dict
    output : path-like, optional
        Overrides the scene's ``output``.

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        Unknown top-level key, stage, parameter or output (the message names it and lists the allowed
        ones), a wrong value type, a missing input path or output folder.
    """
    if isinstance(source, dict):
        raw, path = source, None
    else:
        path = Path(source)
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SceneError(f"{path}: no such scene file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise SceneError(f"{path}: cannot be read ({exc})") from exc
        except tomllib.TOMLDecodeError as exc:
            raise SceneError(f"{path}: not valid TOML ({exc})") from exc
    where = f"{path}: " if path else ""
    for key in raw:
        if key in PLANNED:
            raise SceneError(
                f"{where}stage [{key}] is not available in grainforge {__version__}; "
                f"available stages: {', '.join(STAGES)}"
            )
        if key not in TOP_KEYS:
            raise SceneError(f"{where}unknown key or stage {key!r}; allowed: {', '.join(sorted(TOP_KEYS))}")
    outputs = raw.get("outputs", ["summary"])
    if not isinstance(outputs, list) or not all(isinstance(o, str) for o in outputs):
        raise SceneError(f"{where}outputs must be a list of names, got {outputs!r}")
    for o in outputs:
        if o not in OUTPUTS:
            raise SceneError(f"{where}unknown output {o!r}; allowed: {', '.join(OUTPUTS)}")
    params: dict[str, dict] = {}
    for name, stage in STAGES.items():
        table = raw.get(name, {})
        if not isinstance(table, dict):
            raise SceneError(f"{where}[{name}] must be a table of keys, got {table!r}")
        for key, value in table.items():
            if key not in stage.params:
                raise SceneError(f"{where}unknown key {key!r} in [{name}]; allowed: {', '.join(stage.params)}")
            _check_type(name, key, value, stage.params[key])
            _check_range(name, key, value, stage.params[key])
        params[name] = {k: table.get(k, p.default) for k, p in stage.params.items()}
    _segment_words(params["segment"])
    fmts = params["export"]["formats"]
    asked = [EXPORT_OUTPUTS[o] for o in outputs if o in EXPORT_OUTPUTS]
    if fmts == "auto":
        params["export"]["formats"] = asked or ["yade", "liggghts", "vtk"]
    else:
        from .export import FORMATS

        if isinstance(fmts, str) or not fmts or any(f not in FORMATS for f in fmts):
            raise SceneError(f"{where}[export] formats must be 'auto' or a list of {', '.join(FORMATS)}, got {fmts!r}")
        missing = [
            f"{o} (format {EXPORT_OUTPUTS[o]!r})"
            for o in outputs
            if o in EXPORT_OUTPUTS and EXPORT_OUTPUTS[o] not in fmts
        ]
        if missing:
            raise SceneError(f"{where}outputs ask for {', '.join(missing)} that [export] formats = {fmts!r} leaves out")
    if params["flow"]["unit"] == "settle":
        params["flow"]["unit"] = params["settle"]["unit"]
    elif isinstance(params["flow"]["unit"], str):
        raise SceneError(f"{where}[flow] unit must be a number (metres) or 'settle', got {params['flow']['unit']!r}")
    if params["export"]["study"] not in ("settle", "compression"):
        raise SceneError(f"{where}[export] study must be 'settle' or 'compression', got {params['export']['study']!r}")
    needed = _needed(outputs, params)
    if "settle" in needed:
        from .settle import check_steps

        check_steps(params["settle"]["max_steps"], params["settle"]["check_every"], where)
    if params["bodies"]["spheres"] == 1:
        multi = [o for o in ("templates", "liggghts_deck", "lammps_deck") if o in outputs]
        if "settle" in needed and params["settle"]["engine"] in ("liggghts", "lammps"):
            multi.append(f"[settle] engine = {params['settle']['engine']!r}")
        if multi:
            raise SceneError(
                f"{where}[bodies] spheres = 1 with {', '.join(multi)}: LIGGGHTS' multisphere templates and "
                f"LAMMPS' rigid bodies need at least 2 spheres per body; give spheres = 2 or more, or leave "
                f"them out (YADE takes one-sphere bodies)"
            )
    for key in ("threads", "ranks"):
        if isinstance(params["settle"][key], str) and params["settle"][key] != "auto":
            raise SceneError(f"{where}[settle] {key} must be a number or 'auto', got {params['settle'][key]!r}")
    if params["report"]["realizations"] < 1:
        raise SceneError(
            f"{where}[report] realizations must be at least 1 (the generate stage's pack), "
            f"got {params['report']['realizations']!r}"
        )
    if params["input"]["path"] is None:
        raise SceneError(f"{where}[input] path is required (a file, a folder, or 'grainforge:snow')")
    out = output if output is not None else raw.get("output")
    if not isinstance(out, (str, os.PathLike)):
        raise SceneError(f"{where}output (the output folder) is required, got {out!r}")
    if not str(out).strip():
        raise SceneError(
            f"{where}the output folder is an empty name ({out!r}), which would write into "
            f"{'the scene file' + chr(39) + 's folder' if path else 'the current folder'}: give a folder "
            f"(or '.' for that one)"
        )
    out = Path(out)
    if not out.is_absolute():
        out = (path.parent if path else Path.cwd()) / out
    out = out.resolve()
    scene = Scene(path=path, output=out, outputs=tuple(dict.fromkeys(outputs)), params=params)
    if "report" in scene.outputs:
        _tradeoffs_file(scene)  # a missing curves file is said now, not after the run
    return scene


# ----------------------------------------------------------------------------------------------
# planning
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Step:
    stage: str
    key: str  # content hash
    workdir: Path
    cached: bool

    def __str__(self) -> str:
        return f"{self.stage:<10} {self.key[:12]}  {'cached' if self.cached else 'run'}"


def _needs(name: str, outputs, params=None) -> tuple[str, ...]:
    """What stage ``name`` reads: its fixed needs, optional ones some output asks for, and ones a
    parameter chooses (``bodies.source``)."""
    stage = STAGES[name]
    extra = tuple(dep for out, dep in stage.optional.items() if out in outputs)
    if stage.needs_from is not None and params is not None:
        extra += tuple(stage.needs_from(params))
    return tuple(dict.fromkeys(stage.needs + extra))


def _needed(outputs, params=None) -> list[str]:
    """Stages the outputs need, in dependency order."""
    order: list[str] = []

    def visit(name):
        if name in order or not name:
            return
        for dep in _needs(name, outputs, params):
            visit(dep)
        order.append(name)

    for o in outputs:
        visit(OUTPUTS[o][0])
    if not order:  # a scene that asks only for the summary still reads and segments
        visit("segment")
    return order


def plan(scene: Scene) -> list[Step]:
    """The stages ``scene`` needs, in run order, with their content hashes and cache state.

    Parameters
    ----------
    scene : Scene

    Returns
    -------
    list of Step
    """
    from .region import KINDS

    ctx = Context(scene.scene_dir, params=scene.params)
    keys: dict[str, str] = {}
    steps = []
    for name in _needed(scene.outputs, scene.params):
        stage = STAGES[name]
        blob: dict[str, Any] = {
            "stage": name,
            "version": stage.version,
            "grainforge": __version__,
            "params": scene.params[name],
            "needs": {d: keys[d] for d in _needs(name, scene.outputs, scene.params)},
        }
        if name == "settle":
            _settle_start(scene.params["settle"], scene.params)  # a bad start stops the plan, before any work
            _settle_porosity(scene.params["settle"])
        if name == "input":
            src = _resolve_input(scene.params["input"], ctx)
            if not src.exists():
                raise InputError(f"{src}: no such file or folder (from [input] path)")
            blob["content"] = _file_digest(src)
        for key in ("mask", "hard", "mesh", "region"):  # files a stage reads: their contents are part of its key
            f = scene.params[name].get(key)
            if isinstance(f, str) and name in ("generate", "settle", "input") and f not in KINDS:
                fp = _scene_path(f, ctx)
                blob.setdefault("files", {})[key] = _file_digest(fp) if fp.exists() else "missing"
        key = hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()
        keys[name] = key
        workdir = scene.output / ".cache" / f"{name}-{key[:16]}"
        steps.append(Step(name, key, workdir, _cache_ok(name, workdir)))
    return steps


def _cache_ok(name: str, workdir: Path) -> bool:
    """Whether a stage's cached artefacts can be reused: its done.json is there and every artefact it
    records has its size and hash (a missing or changed one: a warning, and the stage runs again)."""
    from .io.guard import verify_folder

    done = workdir / "done.json"
    if not done.is_file():
        return False
    try:
        files = json.loads(done.read_text()).get("files")
    except (OSError, ValueError, AttributeError):
        files, why = None, "its done.json cannot be read"
    else:
        why = "it records no artefact hashes" if files is None else verify_folder(workdir, files)
    if why is None:
        return True
    log.warning("the cache of [%s] (%s) cannot be reused: %s; the stage runs again", name, workdir, why)
    return False


# ----------------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------------
def _copy_atomic(src: Path, dst: Path):
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _copy_tree_atomic(src: Path, dst: Path):
    from .io.atomic import atomic_dir

    with atomic_dir(dst) as tmp:
        shutil.copytree(src, tmp, dirs_exist_ok=True)


def run(scene: Scene | str | os.PathLike, *, progress: bool = False, output=None) -> dict:
    """Run the stages a scene needs (cached ones are loaded, not rerun) and write its outputs.

    One run per output folder at a time (`grainforge.io.guard.OutputLock`); before any work, outputs that
    would overwrite an input or a file grainforge did not write stop the run; a cached stage whose
    artefacts are missing or changed runs again.

    Parameters
    ----------
    scene : Scene or path-like
        A parsed scene or a scene file.
    progress : bool
        Progress bars.
    output : path-like, optional
        The output folder instead of the scene's.

    Returns
    -------
    dict
        The summary also written to ``OUTPUT/summary.json``.
    """
    from .io.guard import OutputLock

    if not isinstance(scene, Scene):
        scene = parse_scene(scene, output=output)
    with OutputLock(scene.output):
        return _run_locked(scene, progress)


def _input_files(scene: Scene) -> list[Path]:
    """Every file or folder the scene reads."""
    ctx = Context(scene.scene_dir, params=scene.params)
    out = [_resolve_input(scene.params["input"], ctx)]
    region = scene.params["input"].get("region")
    from .region import KINDS

    if isinstance(region, str) and region not in KINDS:
        out.append(_scene_path(region, ctx))
    for stage, key in (("generate", "mask"), ("generate", "hard"), ("settle", "mesh")):
        f = scene.params[stage].get(key)
        if isinstance(f, str):
            out.append(_scene_path(f, ctx))
    return out


def _destinations(scene: Scene) -> list[str]:
    """The names (relative to the output folder) a run of ``scene`` writes."""
    names = [OUTPUTS[o][1] for o in scene.outputs if OUTPUTS[o][0]]
    if "report" in scene.outputs:
        names += ["report.md", "report"]
    return names + ["summary.json"]


def _guard_outputs(scene: Scene):
    """Before any work: no output may overwrite an input, no file grainforge did not write may be replaced
    (the output folder's manifest lists what it wrote; in a deck folder such files are the deck runs'
    results, kept), and no file it wrote that the user has changed since. Returns the manifest."""
    from .io.guard import DECK_SUFFIX, Manifest, check_outputs_clear_of_inputs

    names = _destinations(scene)
    check_outputs_clear_of_inputs([scene.output / n for n in names] + [scene.output / ".cache"], _input_files(scene))
    manifest = Manifest(scene.output)

    def shown(files):
        return ", ".join(str(scene.output / f) for f in files[:5]) + (" ..." if len(files) > 5 else "")

    foreign = [f for n in names if not n.endswith(DECK_SUFFIX) for f in manifest.foreign(n)]
    if foreign:
        raise InputError(
            f"{len(foreign)} file(s) in the way of this run's outputs were not written by grainforge: "
            f"{shown(foreign)}. Move them away or give another output folder; nothing was run or replaced"
        )
    changed = [f for n in names if n != "summary.json" for f in manifest.changed(n)]
    if changed:
        raise InputError(
            f"{len(changed)} file(s) grainforge wrote have been changed since: {shown(changed)}. This run "
            f"would replace them: move (or rename) them to keep your edit, or delete them to have them "
            f"written again; nothing was run or replaced"
        )
    return manifest


def _publish(manifest, name: str, src: Path, digests: dict, folder: bool) -> bool:
    """Copy a stage's output ``src`` to output ``name`` unless it holds that already; in a deck folder the
    deck runs' results are moved to ``deck_runs/`` first (said). Returns whether anything was written."""
    from .io.guard import DECK_SUFFIX

    if manifest.holds(name, digests):
        return False
    dest = manifest.folder / name
    if folder:
        if name.endswith(DECK_SUFFIX):
            moved = manifest.move_deck_runs(name)
            if moved is not None:
                log.warning("%s changed: the results of running the earlier deck are in %s", dest, moved)
        _copy_tree_atomic(src, dest)
    else:
        _copy_atomic(src, dest)
    manifest.record(name)
    return True


def _digests(done: dict, rel: str, src: Path, folder: bool) -> dict:
    """What publishing ``src`` (``rel`` in its stage's folder) writes: ``{path under the output: [size,
    sha256]}``, from the stage's record where it has one."""
    from .io.guard import digest_file, digest_folder

    files = done.get("files") or {}
    if folder:
        out = {k[len(rel) + 1 :]: v for k, v in files.items() if k.startswith(rel + "/")}
        return out or digest_folder(src)
    return {"": files[rel] if rel in files else digest_file(src)}


def _run_locked(scene: Scene, progress: bool) -> dict:
    steps = plan(scene)
    ctx = Context(scene.scene_dir, progress=progress, params=scene.params)
    scene.output.mkdir(parents=True, exist_ok=True)
    manifest = _guard_outputs(scene)
    artefacts: dict[str, Any] = {}
    summary: dict[str, Any] = {
        "grainforge": __version__,
        "scene": str(scene.path.resolve()) if scene.path else None,
        "output": str(scene.output),
        "plan": [s.stage for s in steps],
    }
    by_name = {s.stage: s for s in steps}
    dones: dict[str, dict] = {}

    def get(name):
        if name not in artefacts:
            step = by_name[name]
            stage = STAGES[name]
            artefacts[name] = stage.load(step.workdir, scene.params[name], ctx)
        return artefacts[name]

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(steps), desc="grainforge", unit="stage")
    try:
        for step in steps:
            stage = STAGES[step.stage]
            if bar is not None:
                bar.set_postfix_str(f"{step.stage} ({'cached' if step.cached else 'running'})")
            if step.cached:
                done = json.loads((step.workdir / "done.json").read_text())
            else:
                inputs = {d: get(d) for d in _needs(step.stage, scene.outputs, scene.params)}
                tmpdir = step.workdir.with_name(step.workdir.name + ".partial")
                shutil.rmtree(tmpdir, ignore_errors=True)
                tmpdir.mkdir(parents=True)
                t0 = time.perf_counter()
                try:
                    metrics, value = stage.run(scene.params[step.stage], inputs, tmpdir, ctx)
                except DiskFullError:
                    shutil.rmtree(tmpdir, ignore_errors=True)  # the space it took back
                    raise
                except OSError as exc:
                    full = disk_full(exc, exc.filename or tmpdir)
                    if full is None:
                        raise
                    shutil.rmtree(tmpdir, ignore_errors=True)
                    raise full from exc
                seconds = time.perf_counter() - t0
                done = {
                    "stage": step.stage,
                    "key": step.key,
                    "seconds": seconds,
                    "metrics": metrics,
                    "params": scene.params[step.stage],
                    "grainforge": __version__,
                }
                from .io.guard import digest_folder

                done["files"] = digest_folder(tmpdir)
                write_json(tmpdir / "done.json", done)
                shutil.rmtree(step.workdir, ignore_errors=True)
                os.replace(tmpdir, step.workdir)  # the whole stage appears at once, or not at all
                artefacts[step.stage] = value  # in memory: a later stage need not read it back
                log.info("%s: %.2f s", step.stage, seconds)
            dones[step.stage] = done
            summary[step.stage] = {"seconds": done["seconds"], "cached": step.cached, "key": step.key[:16]}
            for group, values in done["metrics"].items():
                summary.setdefault(group, {}).update(values)
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()

    written, published = [], []
    for name in scene.outputs:
        stage_name, filename = OUTPUTS[name]
        if not stage_name:
            continue
        stage = STAGES[stage_name]
        src = by_name[stage_name].workdir / stage.files[name]
        folder = name in stage.folders
        digests = _digests(dones[stage_name], stage.files[name], src, folder)
        if _publish(manifest, filename, src, digests, folder):
            published.append(filename)
        written.append(filename + "/" if folder else filename)
    report_current = (
        all(s.cached for s in steps)
        and not published
        and all((scene.output / n).exists() and not manifest.foreign(n) for n in ("report.md", "report"))
    )
    if "report" in scene.outputs and report_current:
        written += ["report.md", "report/"]
    elif "report" in scene.outputs:
        from .report import write_report

        t0 = time.perf_counter()
        flow = None
        if "flow" in by_name:
            flow = artefacts.get("flow") or json.loads((by_name["flow"].workdir / "flow.json").read_text())
        refined = None
        if "refine" in by_name:
            from .mismatch import Defects

            refined = (get("refine"), Defects.load(by_name["refine"].workdir / "defects_after.npz"))
        packs = [get("generate")] if "generate" in by_name else []
        if packs and "report" in by_name:  # the report stage's further realizations, if it made any
            from .generate import Pack

            extra = by_name["report"].workdir
            packs += [
                Pack.load(extra / f"pack_{i}.npz")
                for i in range(1, scene.params["report"]["realizations"])
                if (extra / f"pack_{i}.npz").exists()
            ]
        page = write_report(
            scene.output,
            summary,
            tradeoffs=_tradeoffs_file(scene),
            sample=get("segment") if "segment" in by_name else None,
            packs=packs,
            settled=(get("settle").bodies, get("settle").container) if "settle" in by_name else None,
            flow=flow,
            defects=get("mismatch") if "mismatch" in by_name else None,
            refined=refined,
        )
        summary.setdefault("report", {}).update({"path": str(page), "page_seconds": time.perf_counter() - t0})
        written += ["report.md", "report/"]
        manifest.record("report.md")
        manifest.record("report")
        published += ["report.md", "report/"]
    summary["published"] = published
    summary["files"] = written + ["summary.json"]
    write_json(scene.output / "summary.json", summary)
    manifest.record("summary.json")
    manifest.save()
    return summary
