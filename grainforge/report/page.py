"""The report page (`write_report`): what the scene ran, every stage's error and seconds, the sections and figures."""

from __future__ import annotations

from pathlib import Path

from ..errors import MissingDependencyError
from .scan import plot_pack
from .settled import render_settled
from .stats import STAGE_ERRORS, format_value, plot_defects, plot_grains, plot_statistics
from .tradeoffs import tradeoff_section

__all__ = ["write_report", "run_warnings"]


def run_warnings(summary: dict, *, sample: bool = True) -> list[str]:
    """What a run must say, on its page first and last on the command line: a pack that did not settle, bodies
    outside, a porosity target missed, the study's flags, overlaps the check found, the segment stage's warnings.

    Parameters
    ----------
    summary : dict
        The run's summary (`grainforge.scene.run`).
    sample : bool
        Include the segment stage's warnings (the command line prints them with the sample's line).

    Returns
    -------
    list of str
        One sentence each, with the setting to look at.
    """
    out = list(summary.get("sample", {}).get("warnings", [])) if sample else []
    st = summary.get("settle", {})
    if st and not st.get("settled", True):
        out.append(
            f"the pack did NOT settle: {st.get('steps')} steps reached [settle] max_steps "
            f"({st.get('escaped', 0)} bodies outside); settled_labels.tif and the decks hold it as it was when it "
            "stopped. Raise max_steps, or soften the contacts"
        )
    if st and st.get("escaped"):
        out.append(f"{st['escaped']} bodies ended outside the container")
    if st and st.get("porosity_target") is not None and not st.get("porosity_reachable", True):
        out.append(
            f"the porosity target {st['porosity_target']:.4f} was not reached: the interior stands at "
            f"{st.get('porosity_reached', float('nan')):.4f}"
        )
    out += [f"study: {f}" for f in summary.get("study", {}).get("flags", [])]
    ck = summary.get("check", {})
    if ck and (ck.get("pairs_over_tolerance") or ck.get("walls_over_tolerance")):
        out.append(
            f"{ck.get('pairs_over_tolerance', 0)} body pairs overlap by more than the check's tolerance "
            f"([check] tolerance = {ck.get('tolerance')} of d_eq; deepest {ck.get('max_penetration_over_deq', 0.0):.3g}"
            f"), {ck.get('walls_over_tolerance', 0)} bodies reach as far through the walls; check.json lists them. "
            "Stiffer contacts ([settle] young) or more level-set surface nodes ([bodies] nodes) overlap less"
        )
    return out


def _pack_figures(sample, packs, defects, refined, tmp: Path) -> list:
    """The scan-against-pack figures of the page: (title, file, caption) of each made in ``tmp``."""
    figs: list[tuple[str, str, str]] = []
    if sample is None or sample.labels.ndim != 3 or not packs:
        return figs
    plot_statistics(sample, packs, tmp / "statistics.png")
    figs.append(
        (
            "Statistics of scan and pack",
            "statistics.png",
            "Two-point probability of the solid, lineal path of the void and chord lengths of both "
            "phases, averaged over the three axes, up to three median grain diameters."
            + (
                f" {len(packs)} realizations of the pack (the generate stage's seed and the next "
                f"ones): their range (band) and mean."
                if len(packs) > 1
                else ""
            ),
        )
    )
    plot_grains(
        sample,
        packs,
        tmp / "grains.png",
        refined=refined[0] if refined is not None else None,
        tables=(defects, refined[1] if refined is not None else None),
    )
    figs.append(
        (
            "Grain sizes and shapes",
            "grains.png",
            "The scan's distribution grains (grey) against the pack's grains away from the wall"
            + (", as generated (orange) and refined (green)." if refined is not None else "."),
        )
    )
    plot_pack(sample, packs[0], tmp / "pack.png")
    figs.append(
        (
            "Scan and pack",
            "pack.png",
            "Scan, pack and the seam cost of the pack (where patches disagreed), grains cut by a "
            "seam or the wall outlined.",
        )
    )
    if defects is not None:
        plot_defects(packs[0], defects, tmp / "error_map.png")
        figs.append(
            (
                "Error map and defective grains",
                "error_map.png",
                "The mismatch stage's defective grains by reason and its error map, before "
                "refinement." + ("" if refined else " No refine stage ran: no 'after' map."),
            )
        )
    if refined is not None:
        plot_defects(refined[0], refined[1], tmp / "error_map_after.png")
        figs.append(
            (
                "After refinement",
                "error_map_after.png",
                "The refined pack's defective grains by reason (the same tests as before).",
            )
        )
    return figs


def _settled_figure(settled, tmp: Path) -> list:
    """The settled pack in 3D, or why it was not rendered."""
    figs: list[tuple[str, str, str]] = []
    if settled is not None:
        bodies, container = settled
        try:
            render_settled(bodies, container, tmp / "settled_3d.png")
            figs.append(
                (
                    "The settled pack",
                    "settled_3d.png",
                    f"{len(bodies)} bodies as their member spheres, in the container (wireframe).",
                )
            )
        except (RuntimeError, OSError, MissingDependencyError) as exc:  # no off-screen OpenGL, or no pyvista
            figs.append(("The settled pack", "", f"not rendered: {type(exc).__name__}: {exc}"))
    return figs


def _study_lines(study: dict, figure, tmp: Path) -> list:
    """The "Mechanics" section: what the test gave, its flags, its figure (copied into the report's folder)."""
    import shutil

    lines = ["", "## Mechanics", ""]
    q, m = study["quantities"], study["meta"]
    lines.append(
        f"A {m['test']} of {m['bodies']} bodies ({m['spheres']} spheres) cut from the settled pack's interior, "
        f"in a cell of six servo-controlled walls ({m.get('engine', 'yade').upper()}, {m['law']} contacts, "
        f"E {m['young']:.3g} Pa, friction "
        f"{m['friction']:g}); {m['steps']} steps of {m['dt']:.3g} s, strain rate {m['strain_rate']:.3g} /s for an "
        f"inertial number of {m['target_inertial_number']:g}, {m['seconds']:.0f} s."
    )
    lines += ["", "| quantity | value |", "|---|---|"]
    units = {"e50": "Pa", "constrained_modulus": "Pa", "critical_drift": "deg", "dilatancy_angle": "deg"}
    units.update({k: "deg" for k in ("friction_angle_peak", "friction_angle_critical")})
    for k, v in q.items():
        if not isinstance(v, list):
            lines.append(f"| {k.replace('_', ' ')} | {format_value(v)} {units.get(k, '')} |")
    flags = study.get("flags", [])
    lines += [
        "",
        "Flags: " + ("; ".join(f"**{f}**" for f in flags) if flags else "none (quasi-static, at its target stresses)."),
    ]
    if figure is not None and Path(figure).is_file():
        shutil.copyfile(figure, tmp / "study.png")
        lines += ["", "![Mechanics](report/study.png)"]
    return lines


def _stage_lines(summary: dict) -> list:
    """The page's head, its warnings and the table of every stage's error and seconds."""
    lines = [
        f"# grainforge report: {Path(summary.get('scene') or 'scene').name}",
        "",
        f"grainforge {summary.get('grainforge')}; stages run: {', '.join(summary.get('plan', []))}.",
        "",
    ]
    warnings = run_warnings(summary)
    if warnings:
        lines += ["## Warnings", ""] + [f"- **{w}**" for w in warnings] + [""]
    region = summary.get("sample", {}).get("region")
    if region:
        lines += [f"The sample's region: {region['how']} ({region['fraction']:.1%} of the image).", ""]
    lines += [
        "## Every stage: its error and its seconds",
        "",
        "| stage | seconds | cached | error |",
        "|---|---|---|---|",
    ]
    for stage in summary.get("plan", []):
        s = summary.get(stage, {})
        errs = [
            f"{label} {format_value(summary.get(g, {}).get(k))}"
            for g, k, label in STAGE_ERRORS.get(stage, [])
            if k in summary.get(g, {})
        ]
        lines.append(f"| {stage} | {s.get('seconds', float('nan')):.1f} | {s.get('cached')} | {'; '.join(errs)} |")
    return lines


def _sample_lines(st: dict) -> list:
    """The section on the settled DEM sample (interior, wall zone, contacts, the porosity target)."""
    lines = []
    if "porosity_interior" in st:
        rows = [
            ("porosity, interior", "porosity_interior", "porosity_interior_generated"),
            ("porosity, wall zone (one d_eq)", "porosity_wall", "porosity_wall_generated"),
            ("coordination number, interior (voxel faces)", "coordination_voxel_faces", "coordination_generated"),
            ("coordination number, interior (sphere overlaps)", "coordination", None),
            ("fabric anisotropy, interior", "fabric_anisotropy", "fabric_anisotropy_generated"),
        ]
        lines += [
            "",
            "## The DEM sample",
            "",
            f"Settled from the {st.get('start', '?')} start in {st.get('steps')} steps "
            f"({'settled' if st.get('settled') else 'NOT settled'}); the interior is the largest box inside the "
            "container, one mean d_eq above the floor to one below the pack's top; contacts: grains sharing a voxel "
            "face (both packs as voxels), or bodies whose member spheres overlap (the engine's contacts).",
            "",
            "| measure | settled | as generated |",
            "|---|---|---|",
        ]

        def f(key):
            return "-" if st.get(key) is None else format_value(st.get(key))

        lines += [f"| {label} | {f(a)} | {f(b)} |" for label, a, b in rows]
        lines += [
            f"| S2 error of the interior against the scan | {f('s2_max_abs_error')} | |",
            f"| move from the generated pose / d_eq (median, p95) | {f('displacement_median_over_deq')}, "
            f"{f('displacement_p95_over_deq')} | |",
            f"| deepest overlap / d_eq (at the start, settled) | {f('initial_penetration_over_deq')}, "
            f"{f('final_penetration_over_deq')} | |",
        ]
        if st.get("porosity_target") is not None:
            lines += [
                "",
                f"Porosity target {st['porosity_target']:.4f}: the interior reached {st['porosity_reached']:.4f} "
                f"({'within' if st.get('porosity_reachable') else 'NOT within'} the tolerance) with deposition "
                f"friction {st['deposition_friction']:.3g}, the material's restored after; pours (deposition "
                "friction: interior porosity): "
                + ", ".join(f"{mu:.3g}: {q:.4f}" for mu, q in st.get("porosity_tries", [])),
            ]
    return lines


def _flow_lines(flow) -> list:
    """The permeability section: scan, pack and the settled interior."""
    lines = []
    if flow is not None:
        which = {"refined": "refined ", "pack": "generated "}.get(flow.get("source"), "")
        lines += [
            "",
            "## Permeability",
            "",
            f"Method: {flow['method']}; voxels of {flow['unit_m']:g} m; the {which}pack's "
            f"largest box inside its container, {' x '.join(map(str, flow['pack_box']))} voxels, against the "
            f"scan's largest box inside its region, "
            f"{' x '.join(map(str, flow.get('scan_box', flow['scan_shape'])))}.",
            "",
            "| axis | k scan, m^2 | k pack, m^2 | pack / scan - 1 | spread of the scan's sub-volumes (cv) |",
            "|---|---|---|---|---|",
        ]
        for a in [a for a in ("z", "y", "x") if a in flow["k_scan"]]:
            cv = flow.get("k_scan_cv", {}).get(a)
            lines.append(
                f"| {a} | {flow['k_scan'][a]:.3g} | {flow['k_pack'][a]:.3g} | "
                f"{format_value(flow['k_rel_error'][a])} | {'' if cv is None else f'{cv:.3f}'} |"
            )
        if flow.get("k_settled"):
            k, rel = flow["k_settled"], flow["k_settled_rel_error"]
            lines += [
                "",
                f"The settled pack's interior ({' x '.join(map(str, flow['settled_box']))} voxels, porosity "
                f"{format_value(flow.get('porosity_settled'))}): k "
                + ", ".join(
                    f"{a} {k[a]:.3g} m^2 ({format_value(rel[a])} against the scan)" for a in ("z", "y", "x") if a in k
                )
                + ".",
            ]
    return lines


def write_report(
    folder,
    summary: dict,
    *,
    sample=None,
    packs=(),
    settled=None,
    flow=None,
    defects=None,
    refined=None,
    tradeoffs=None,
    study=None,
) -> Path:
    """Write ``folder/report.md`` and its pictures in ``folder/report/``: what the scene ran, every stage's
    error and seconds, statistics and grain shapes of scan and packs, the error map, permeability, the
    settled pack in 3D. Parts whose stage did not run are left out (the page says so). Returns the page.

    Parameters
    ----------
    folder : path-like
        The folder written (replaced only when the new one is complete).
    summary : dict
        The run's summary.
    sample : Sample, optional
        The scan's grains and their joint shape distribution.
    packs : sequence of Pack
        Generated packs (realisations of the same scene).
    settled : tuple, optional
        (bodies, container): the bodies at rest and their container.
    flow : dict, optional
        The flow stage's results (permeability of scan, pack and settled interior).
    defects : Defects, optional
        The generated pack's defects.
    refined : Pack, optional
        The refined pack, when the refine stage ran.
    tradeoffs : path-like or dict, optional
        ``benchmarks/tradeoffs.py``'s JSON: the section "Error against run time" places this run on its curves.
    study : tuple, optional
        (``study.json`` as a dict, the study figure's path): the section "Mechanics".

    Returns
    -------
    Path
    """
    from ..io.atomic import atomic_dir, write_text

    folder = Path(folder)
    with atomic_dir(folder / "report") as tmp:
        figs = _pack_figures(sample, packs, defects, refined, tmp) + _settled_figure(settled, tmp)
        gen = summary.get("generate", {})
        if packs and "container_voxels" not in gen:  # a generate stage cached without it: its pack says it
            gen = {**gen, "container_voxels": int(packs[0].mask.sum()), "ndim": int(packs[0].labels.ndim)}
        time_lines = tradeoff_section({**summary, "generate": gen} if gen else summary, tradeoffs, tmp)
        study_lines = _study_lines(study[0], study[1], tmp) if study is not None else []
    lines = _stage_lines(summary) + _sample_lines(summary.get("settle", {}))
    lines += _flow_lines(flow) if flow is not None else []
    lines += study_lines + time_lines
    for title, name, caption in figs:
        lines += ["", f"## {title}", ""]
        if name:
            lines.append(f"![{title}](report/{name})")
            lines.append("")
        lines.append(caption)
    return write_text(folder / "report.md", "\n".join(lines) + "\n")
