"""The report stage's adapter: the sample and pack figures."""

from __future__ import annotations

from pathlib import Path

from ...errors import SceneError
from ..table import COUNT, Param, Stage, between
from .generate import generated_pack

__all__ = ["tradeoffs_file", "REPORT_STAGE"]


def tradeoffs_file(scene) -> Path | None:
    """The tradeoff curves the report places the run on.

    Parameters
    ----------
    scene : Scene
        The parsed scene (``[report] tradeoffs``).

    Returns
    -------
    Path or None
        The JSON of benchmarks/tradeoffs.py; with 'auto' the checkout's ``benchmarks/results/tradeoffs.json`` when
        there is one; None for ''.
    """
    p = scene.params["report"]["tradeoffs"]
    if p == "auto":
        path = Path(__file__).resolve().parents[3] / "benchmarks" / "results" / "tradeoffs.json"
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


def _run_report(params, inputs, workdir, ctx):
    from ...report import plot_pack, plot_sample

    path = plot_sample(inputs["segment"], workdir / "sample.png", image=inputs["input"], index=params["slice"])
    out = {}
    if "generate" in inputs:
        plot_pack(inputs["segment"], inputs["generate"], workdir / "pack.png")
        # more realizations for the page's statistics band: the [generate] settings, the next seeds, and the
        # naming the generate stage's pack kept ("auto" judges it once: the band is one method's spread)
        n = int(params["realizations"])
        if n > 1:
            import time as _time

            t0 = _time.perf_counter()
            gp = dict(ctx.params["generate"])
            if gp["relabel"] == "auto" and inputs["generate"].relabel in ("resegment", "pasted"):
                gp["relabel"] = inputs["generate"].relabel
            for i in range(1, n):
                generated_pack(inputs["segment"], gp, ctx, gp["seed"] + i).save(workdir / f"pack_{i}.npz")
            out = {"report": {"realizations": n, "realizations_seconds": _time.perf_counter() - t0}}
    return out, path


def _check_report(params, outputs, needed, where) -> None:
    if params["report"]["realizations"] < 1:
        raise SceneError(
            f"{where}[report] realizations must be at least 1 (the generate stage's pack), "
            f"got {params['report']['realizations']!r}"
        )


REPORT_STAGE = Stage(
    "report",
    ("input", "segment"),
    {
        "slice": Param(
            None,
            (int,),
            "index of the slice shown (axis 0); the middle one by default",
            check=between(0, None, whole=True),
        ),
        "realizations": Param(
            1,
            (int,),
            "packs whose statistics the page shows as a band: the generate "
            "stage's and realizations - 1 more with the next seeds (with a pack_figure)",
            check=COUNT,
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
    check=_check_report,
)
