"""The refine stage's adapter: the defective grains repaired."""

from __future__ import annotations

from ...io.atomic import write_json
from ..table import COUNT, NUM, POSITIVE, Param, Stage, between

__all__ = ["REFINE_STAGE"]


def _run_refine(params, inputs, workdir, ctx):
    from ...io.images import write_tiff
    from ...refine import refine_pack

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
    from ...generate import Pack

    return Pack.load(workdir / "pack.npz")


REFINE_STAGE = Stage(
    "refine",
    ("segment", "generate", "mismatch"),
    {
        "tolerance": Param(
            0.03,
            NUM,
            "a repaired grain is done when sphericity, elongation and flatness are this close to its drawn targets",
            check=POSITIVE,
        ),
        "max_steps": Param(
            30,
            (int,),
            "evolution step limit per grain (benchmarks/refine.py: 30 gives what 300 gives, in less time)",
            check=COUNT,
        ),
        "passes": Param(
            8, (int,), "passes: each after the first repairs what the last one made or changed", check=COUNT
        ),
        "subdivisions": Param(3, (int,), "icosphere subdivisions (3: 642 vertices)", check=between(1, 5, whole=True)),
        "seed": Param(0, (int,), "the targets' draws", check=between(0, None, whole=True)),
        "workers": Param(
            None,
            (int,),
            "processes for the repairs (default: the CPUs available; the result does not depend on it)",
            check=COUNT,
        ),
    },
    _run_refine,
    _load_refine,
    version="5",
    files={"refined_pack": "refined_labels.tif", "repairs": "repairs.json"},
)
