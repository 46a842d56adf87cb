"""The export stage's adapter: decks for YADE, LIGGGHTS, LAMMPS and VTK."""

from __future__ import annotations

from pathlib import Path

from ...errors import SceneError
from ..table import COUNT, NONNEGATIVE, NUM, POSITIVE, Param, Stage, between
from .bodies import bodies_source
from .settle import settle_container, settle_material

__all__ = ["EXPORT_OUTPUTS", "export_needs", "EXPORT_STAGE"]

EXPORT_OUTPUTS = {"yade_deck": "yade", "liggghts_deck": "liggghts", "lammps_deck": "lammps", "vtk": "vtk"}


def export_needs(params):
    """The stage whose bodies ``[export] source`` exports.

    Parameters
    ----------
    params : dict
        Every stage's parameters.

    Returns
    -------
    tuple of str
        ``('settle',)`` for the settled pack, else the stage the bodies are built from.

    Raises
    ------
    SceneError
        A source other than 'settled' or 'bodies'.
    """
    src = params["export"]["source"]
    if src not in ("settled", "bodies"):
        raise SceneError(
            f"[export] source must be 'settled' (the settled pack) or 'bodies' (the bodies where "
            f"they were built), got {src!r}"
        )
    return ("settle",) if src == "settled" else bodies_source(params)


def _run_export(params, inputs, workdir, ctx):
    from ...export import export

    sp = ctx.params["settle"]
    if params["source"] == "settled":
        bodies, container = inputs["settle"].bodies, inputs["settle"].container
    else:
        bodies = inputs["bodies"]
        container = settle_container(sp, ctx.params, ctx)
    material = settle_material(sp, bodies, container, ctx.params, engine="yade")
    hertz_material = settle_material(sp, bodies, container, ctx.params, engine="liggghts")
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


def _check_export(params, outputs, needed, where) -> None:
    """The formats the outputs ask for ('auto': those, or YADE, LIGGGHTS and VTK), and the YADE deck's study."""
    fmts = params["export"]["formats"]
    asked = [EXPORT_OUTPUTS[o] for o in outputs if o in EXPORT_OUTPUTS]
    if fmts == "auto":
        params["export"]["formats"] = asked or ["yade", "liggghts", "vtk"]
    else:
        from ...export import FORMATS

        if isinstance(fmts, str) or not fmts or any(f not in FORMATS for f in fmts):
            raise SceneError(f"{where}[export] formats must be 'auto' or a list of {', '.join(FORMATS)}, got {fmts!r}")
        missing = [
            f"{o} (format {EXPORT_OUTPUTS[o]!r})"
            for o in outputs
            if o in EXPORT_OUTPUTS and EXPORT_OUTPUTS[o] not in fmts
        ]
        if missing:
            raise SceneError(f"{where}outputs ask for {', '.join(missing)} that [export] formats = {fmts!r} leaves out")
    if params["export"]["study"] not in ("settle", "compression"):
        raise SceneError(f"{where}[export] study must be 'settle' or 'compression', got {params['export']['study']!r}")


EXPORT_STAGE = Stage(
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
        "steps": Param(100000, (int,), "step limit of the decks' runs", check=COUNT),
        "gravity": Param(9.81, NUM, "m/s^2 (0 for none)", check=NONNEGATIVE),
        "strain": Param(
            0.02, NUM, "compression: axial strain to reach", check=between(0, 1, lo_open=True, hi_open=True)
        ),
        "strain_rate": Param(0.5, NUM, "compression: plate speed over the pack height, 1/s", check=POSITIVE),
    },
    _run_export,
    None,
    needs_from=export_needs,
    version="2",
    files={
        "yade_deck": "yade_deck",
        "liggghts_deck": "liggghts_deck",
        "lammps_deck": "lammps_deck",
        "vtk": "vtk",
    },
    folders=("yade_deck", "liggghts_deck", "lammps_deck", "vtk"),
    check=_check_export,
)
