"""The study stage's adapter: a triaxial, oedometer or isotropic test of a cube cut from the settled pack."""

from __future__ import annotations

import shutil

from ...errors import InputError, SceneError
from ...io.atomic import write_json
from ..table import COUNT, NUM, POSITIVE, Param, Stage, between

__all__ = ["STUDY_STAGE", "study_options_of"]

#: keys whose "settle" value is the [settle] material's
FROM_SETTLE = ("friction", "poisson", "density")


def study_options_of(params, scene_params):
    """The `StudyOptions` of a scene's ``[study]`` (the material's "settle" values from ``[settle]``).

    Parameters
    ----------
    params : dict
        The [study] parameters.
    scene_params : dict
        Every stage's parameters.

    Returns
    -------
    StudyOptions
    """
    from ...study import StudyOptions

    kw = dict(params)
    for k in FROM_SETTLE:
        if kw[k] == "settle":
            kw[k] = scene_params["settle"][k]
    kw["stresses"] = tuple(kw["stresses"]) if isinstance(kw["stresses"], list) else kw["stresses"]
    if kw["consolidation_friction"] == "same":
        kw["consolidation_friction"] = None
    return StudyOptions(**kw)


def _run_study(params, inputs, workdir, ctx):
    from ...study import cut_cell, interior_cube, run_study
    from ...study.figure import plot_study

    settled = inputs["settle"]
    options = study_options_of(params, ctx.params)
    lo, hi = interior_cube(settled.bodies, settled.container, options.size)
    cell = cut_cell(settled.bodies, lo, hi)
    deck = workdir / "study_deck"
    res = run_study(cell, options, workdir=deck, unit=float(ctx.params["settle"]["unit"]), progress=ctx.progress)
    if options.engine == "yade":
        # the deck runs as it is: its scripts beside its bodies (yade -n -x study.py config.json); LAMMPS'
        # is its own deck (lmp -in study.in)
        from ...engines.process import resource

        for name in ("study.py", "grainforge_yade.py"):
            shutil.copyfile(resource("yade_scripts", name), deck / name)
    res.save(workdir)
    plot_study(res, workdir / "study.png")
    write_json(workdir / "study_summary.json", res.summary())
    return {"study": res.summary()}, res


def _check_study(params, outputs, needed, where) -> None:
    """The [study] values checked when the scene is read: a bad test, stress or strain before any engine."""
    if "study" not in needed:
        return
    try:
        study_options_of(params["study"], params)
    except InputError as exc:
        raise SceneError(f"{where}{exc}") from None


STUDY_STAGE = Stage(
    "study",
    ("settle",),
    {
        "test": Param("triaxial", (str,), "'triaxial', 'oedometer' or 'isotropic'"),
        "confining": Param(1e5, NUM, "the triaxial's confining stress, Pa", check=POSITIVE),
        "stresses": Param(
            [2.5e4, 5e4, 1e5, 2e5, 4e5], (list,), "the oedometer's axial or the isotropic test's stresses, Pa"
        ),
        "unload": Param(True, (bool,), "the oedometer unloads through its stresses"),
        "strain": Param(0.2, NUM, "the triaxial's final axial strain", check=between(0, 1, lo_open=True, hi_open=True)),
        "inertial_number": Param(1e-3, NUM, "target inertial number; it sets the strain rate", check=POSITIVE),
        "law": Param("hertz", (str,), "'hertz' (Hertz-Mindlin, Coulomb friction) or 'linear' (YADE's k_n = E r)"),
        "young": Param("auto", (str, int, float), "Pa, or 'auto': 1e4 times the largest stress", check=POSITIVE),
        "poisson": Param("settle", (str, int, float), "Poisson's ratio ('settle': [settle] poisson)"),
        "friction": Param("settle", (str, int, float), "grain friction coefficient ('settle': [settle] friction)"),
        "density": Param("settle", (str, int, float), "kg/m^3 ('settle': [settle] density)", check=POSITIVE),
        "wall_friction": Param(0.0, NUM, "friction coefficient of the cell's walls", check=between(0, None)),
        "consolidation_friction": Param(
            "same",
            (str, int, float),
            "the grains' friction while they consolidate ('same': friction; 0: dense)",
            check=between(0, None),
        ),
        "damping": Param(0.2, NUM, "YADE's local damping", check=between(0, 1, hi_open=True)),
        "size": Param(
            "auto",
            (str, int, float),
            "the cube's side in median grain diameters ('auto': the largest in the interior)",
            check=between(2, None),
        ),
        "tolerance": Param(0.01, NUM, "a held stage's relative stress error", check=between(0, 1, lo_open=True)),
        "unbalanced": Param(0.01, NUM, "a held stage's unbalanced force", check=between(0, 1, lo_open=True)),
        "max_steps": Param("auto", (str, int), "step limit ('auto': four times the test's)", check=COUNT),
        "engine": Param("yade", (str,), "'yade' or 'lammps' (Hertz-Mindlin only)"),
        "threads": Param("auto", (str, int), "YADE's threads or LAMMPS' MPI ranks", check=COUNT),
        "timeout": Param(None, NUM, "seconds before the engine is stopped", check=POSITIVE),
    },
    _run_study,
    None,
    files={
        "study": "study.json",
        "study_curve": "study.csv",
        "study_figure": "study.png",
        "study_deck": "study_deck",
    },
    folders=("study_deck",),
    check=_check_study,
)
