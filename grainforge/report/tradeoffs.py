"""Error against run time: the benchmark's curves (`plot_tradeoffs`), where a run sits on them (`scene_tradeoffs`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figure import pyplot, save_png
from .stats import format_value

__all__ = ["scene_tradeoffs", "plot_tradeoffs", "TRADEOFF_AXES", "TRADEOFF_LABELS"]

# ----------------------------------------------------------------------------------------------
# error against run time
# ----------------------------------------------------------------------------------------------
#: Per stage, the error and the cost the tradeoff curves plot (`benchmarks/tradeoffs.py` writes the curves):
#: (error key, error label, cost label). The cost is normalised by the stage's work so that a scene of
#: another size can be placed on the curve; ``scene_tradeoffs`` reads the same two numbers from a summary.
TRADEOFF_AXES = {
    "generate": ("s2_max_abs_error", "largest S2 difference", "seconds per million container voxels"),
    "generate_2d": ("s2_max_abs_error", "largest S2 difference", "seconds per million container pixels"),
    "refine": ("defective_after", "defective share after", "seconds per grain of the pack"),
    "bodies": ("imprecision_median", "1 - clump precision (median)", "seconds per grain"),
    "settle": ("max_penetration_over_deq", "deepest overlap / d_eq", "steps"),
    "flow": ("k_error", "|k / k(finest) - 1| or k spread (cv)", "seconds"),
    "study": ("phi_peak_error", "|peak friction angle - finest clumps'| (deg)", "seconds per body"),
}


def scene_tradeoffs(summary: dict) -> dict:
    """Where a scene's run sits on the tradeoff curves: per stage that ran, its normalised cost and its error
    (the axes of `TRADEOFF_AXES`; the flow stage gives no error against a finer method, so none is placed).

    Parameters
    ----------
    summary : dict
        A run's ``summary.json``.

    Returns
    -------
    dict
        ``{stage: {"cost": float, "error": float, "seconds": float}}`` for the stages whose figures are present.
    """

    def point(seconds, work, error):
        return {"cost": seconds / work, "error": error, "seconds": seconds}

    out = {}
    gen, pack = summary.get("generate", {}), summary.get("pack", {})
    if gen.get("container_voxels") and "s2_max_abs_error" in pack and "simulation_seconds" in gen:
        name = "generate_2d" if gen.get("ndim") == 2 else "generate"
        out[name] = point(gen["simulation_seconds"], gen["container_voxels"] / 1e6, pack["s2_max_abs_error"])
    ref = summary.get("refine", {})
    if ref.get("grains_before") and "defective_after" in ref and "refine_seconds" in ref:
        out["refine"] = point(ref["refine_seconds"], ref["grains_before"], ref["defective_after"])
    bod = summary.get("bodies", {})
    if bod.get("count") and "precision_median" in bod and "seconds" in bod:
        out["bodies"] = point(bod["seconds"], bod["count"], 1.0 - bod["precision_median"])
    st, ck = summary.get("settle", {}), summary.get("check", {})
    if "steps" in st and "max_penetration_over_deq" in ck:  # the cost is the steps themselves
        out["settle"] = {
            "cost": float(st["steps"]),
            "error": ck["max_penetration_over_deq"],
            "seconds": st.get("seconds"),
        }
    return {k: v for k, v in out.items() if all(np.isfinite(float(x)) for x in (v["cost"], v["error"]))}


#: Labels of the errors the tradeoff points hold (`benchmarks/tradeoffs.py`).
TRADEOFF_LABELS = {
    "porosity_error": "|porosity - the scan's|",
    "ks_sphericity": "KS sphericity",
    "ks_volume": "KS volume",
    "ks_circularity": "KS circularity",
    "ks_area": "KS area",
    "imprecision_p05": "1 - clump precision (5th percentile)",
    "inertia_error_p95": "inertia error (95th percentile)",
    "dem_cost": "DEM cost: spheres per grain / (r_min / r_eq)",
    "porosity_change": "|porosity - the most careful setting's|",
    "steps": "steps",
    "phi_critical_error": "|critical friction angle - finest clumps'| (deg)",
    "e50_error": "|E50 / E50(finest clumps) - 1|",
}


def tradeoff_section(summary: dict, tradeoffs, folder: Path) -> list[str]:
    """The page's "Error against run time": each stage's seconds and error, and the figure of this run on the
    benchmark's curves (``folder/tradeoffs.png``) when ``tradeoffs`` is given."""
    import json

    here = scene_tradeoffs(summary)
    if not here:
        return []
    lines = [
        "",
        "## Error against run time",
        "",
        "| stage | seconds | cost | error |",
        "|---|---|---|---|",
    ]
    for stage, p in here.items():
        _, err_label, cost_label = TRADEOFF_AXES[stage]
        lines.append(
            f"| {stage} | {format_value(p['seconds'])} | {p['cost']:.4g} {cost_label} | "
            f"{p['error']:.4g} ({err_label}) |"
        )
    curves = tradeoffs
    if curves is not None and not isinstance(curves, dict):
        curves = json.loads(Path(curves).read_text())
    # the study's curve (its clumps' spheres) is drawn without this run on it: no finer run to measure it by
    ran = [*here, *(["study"] if "study" in summary else [])]
    drawn = [s for s in ran if curves and curves.get("stages", {}).get(s, {}).get("knobs")]
    if not drawn:
        lines += ["", "No benchmark curves to place this run on: run `python benchmarks/tradeoffs.py` in a checkout."]
        return lines
    plot_tradeoffs(curves, folder / "tradeoffs.png", stages=drawn, scene=here, x="cost")
    lines += [
        "",
        "![error against run time](report/tradeoffs.png)",
        "",
        f"This run (red star) on the curves of `{curves.get('command', 'benchmarks/tradeoffs.py')}` "
        f"({curves.get('date', '?')}, {curves.get('machine', '?')}; on the bundled scan, each stage's knob swept, "
        "the default ringed). Costs are normalised by each stage's work so that a pack of another size can be "
        "placed (settle: steps, which grow with the pack's height); a machine of another speed shifts the star "
        "sideways.",
    ]
    return lines


def plot_tradeoffs(
    curves: dict, path, *, stages=None, errors=None, scene=None, x: str = "seconds", dpi: int = 100
) -> Path:
    """Error against run time: one panel per stage and error, one line per knob, each point labelled by its
    setting, the default ringed; with ``scene``, the scene's own run as a red star.

    Parameters
    ----------
    curves : dict
        ``benchmarks/tradeoffs.py``'s JSON: ``{"stages": {stage: {"knobs": [{"knob", "default", "points":
        [{"setting", "seconds", "cost", "errors"}]}]}}}``.
    path : path-like
        The PNG.
    stages : sequence of str, optional
        The stages to draw (default: all in ``curves`` with points).
    errors : dict, optional
        ``{stage: [error key, ...]}``: a panel each (default: the stage's error of `TRADEOFF_AXES`).
    scene : dict, optional
        `scene_tradeoffs` of a run: placed on its stage's panel of the `TRADEOFF_AXES` error.
    x : {"seconds", "cost"}
        The horizontal axis: the benchmark's seconds, or the cost normalised by the stage's work.
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

    all_stages = curves.get("stages", {})
    names = [s for s in (stages or all_stages) if s in all_stages and all_stages[s].get("knobs")]
    panels = [(st, k) for st in names for k in (errors or {}).get(st, [TRADEOFF_AXES[st][0]])]
    if not panels:
        raise ValueError("no stage with tradeoff points to draw")
    cols = min(len(panels), 3)
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax, (stage, err_key) in zip(axes.flat, panels):
        primary, primary_label, cost_label = TRADEOFF_AXES[stage]
        for knob in all_stages[stage]["knobs"]:
            pts = [p for p in knob["points"] if np.isfinite(p["errors"].get(err_key, np.nan))]
            if not pts:
                continue
            xs = np.array([p[x] for p in pts], float)
            ys = np.array([p["errors"][err_key] for p in pts], float)
            order = np.argsort(xs)
            (line,) = ax.plot(xs[order], ys[order], "o-", ms=4, label=knob["knob"])
            for p, xv, yv in zip(pts, xs, ys):
                ax.annotate(str(p["setting"]), (xv, yv), textcoords="offset points", xytext=(3, 3), fontsize=7)
                if p.get("default"):
                    ax.plot([xv], [yv], "o", ms=11, mfc="none", mec=line.get_color(), mew=1.5)
        if scene and stage in scene and err_key == primary:
            s = scene[stage]
            ax.plot([s["cost"]], [s["error"]], "r*", ms=14, label="this scene")
        ax.set_title(stage, fontsize=10)
        ax.set_xlabel(cost_label if x == "cost" else "seconds (this benchmark)")
        ax.set_ylabel(primary_label if err_key == primary else TRADEOFF_LABELS.get(err_key, err_key))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("error against run time (ringed: the default)", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi)
