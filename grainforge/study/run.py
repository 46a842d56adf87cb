"""`run_study`: a mechanical test of a body set in the engine, its curve and what it gives (`StudyResult`)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..bodies.sets import BodySet, scaled
from ..errors import EngineError, InputError
from ..options import with_fields
from .cell import MIN_BODIES, cell_box
from .derive import COLUMNS, QUASI_STATIC_I, compression_quantities, curve, triaxial_quantities
from .options import StudyOptions

__all__ = ["StudyResult", "run_study", "study_timestep"]

log = logging.getLogger(__name__)

#: the timestep over the Rayleigh time of the smallest member sphere
DT_FACTOR = 0.2
#: records over a triaxial's shear
SHEAR_RECORDS = 200
#: young must be at least this many times the largest stress: Hertz overlaps d / D ~ (p / E*)^(2/3) stay
#: under about a tenth of the diameter
MIN_YOUNG_OVER_STRESS = 100.0
#: the critical state is reached when the friction angle moves less than this (degrees) over its window
CRITICAL_DRIFT = 1.0
#: a held stage's stress may depart this much (relative) from its target before the result is marked
STRESS_TOLERANCE = 0.02


@dataclass
class StudyResult:
    """A mechanical test's curve and what it gives.

    Attributes
    ----------
    curve : dict
        One array per name of `grainforge.study.derive.COLUMNS` (study.csv).
    quantities : dict
        Derived: friction angles, dilatancy, E50 (triaxial); constrained modulus, compression index
        (oedometer, isotropic).
    meta : dict
        The test, its stresses, the material, the timestep, strain rate, steps, seconds, bodies, the cell.
    flags : list of str
        What makes the result doubtful (not quasi-static, not at its target stress, not finished).
    """

    curve: dict
    quantities: dict
    meta: dict
    flags: list = field(default_factory=list)

    def summary(self) -> dict:
        """The summary keys (``study.*``): the test, its derived quantities, the largest inertial number.

        Returns
        -------
        dict
        """
        q = {k: v for k, v in self.quantities.items() if not isinstance(v, list)}
        return {
            "test": self.meta["test"],
            **q,
            "bodies": self.meta["bodies"],
            "steps": self.meta["steps"],
            "finished": self.meta["finished"],
            "quasi_static": self.quantities.get("inertial_number", 0.0) <= QUASI_STATIC_I,
            "flags": list(self.flags),
        }

    def save(self, folder) -> dict:
        """``study.csv`` (the curve) and ``study.json`` (quantities, meta, flags) in ``folder``.

        Parameters
        ----------
        folder : path-like
            Where the files go.

        Returns
        -------
        dict
            File kind -> path.
        """
        from ..io.atomic import write_json, write_text

        folder = Path(folder)
        n = len(self.curve["step"])

        def cell(v):
            return v if isinstance(v, str) else (str(int(v)) if isinstance(v, (int, np.integer)) else f"{v:.9g}")

        lines = [",".join(COLUMNS)] + [",".join(cell(self.curve[c][i]) for c in COLUMNS) for i in range(n)]
        write_text(folder / "study.csv", "\n".join(lines) + "\n")
        write_json(folder / "study.json", {"quantities": self.quantities, "meta": self.meta, "flags": self.flags})
        return {"csv": folder / "study.csv", "json": folder / "study.json"}


def study_timestep(bodies: BodySet, young: float, poisson: float, density: float) -> float:
    """The study's timestep, s: `DT_FACTOR` of the Rayleigh time of the smallest member sphere.

    Parameters
    ----------
    bodies : BodySet
        In metres.
    young, poisson, density : float
        The grains' Young's modulus (Pa), Poisson's ratio and density (kg/m^3).

    Returns
    -------
    float
    """
    from ..engines.physics import Material, rayleigh_time

    mat = Material(young=young, poisson=poisson, density=density)
    return DT_FACTOR * rayleigh_time(float(bodies.radii.min()), mat)


def _held_stages(o: StudyOptions) -> int:
    """The stress-controlled stages after the first: one for a triaxial, one per stress (and back) otherwise."""
    return 1 if o.test == "triaxial" else len(o.stresses) * (2 if o.test == "oedometer" and o.unload else 1)


def _shear_steps(o: StudyOptions, dt: float, rate: float) -> int:
    """The steps a triaxial's shear takes at its strain rate (0 for the other tests)."""
    return int(np.ceil(o.strain / (rate * dt))) if o.test == "triaxial" else 0


def _config(o: StudyOptions, dt: float, rate: float, size: float) -> dict:
    """The study script's configuration (everything but the box)."""
    shear_steps = _shear_steps(o, dt, rate)
    record_every = max(1, shear_steps // SHEAR_RECORDS) if shear_steps else 500
    max_steps = (4 * shear_steps + 200_000 + 50_000 * _held_stages(o)) if o.max_steps == "auto" else int(o.max_steps)
    return {
        "material": {
            "young": o.young_modulus(),
            "poisson": o.poisson,
            "density": o.density,
            "friction": o.friction,
            "restitution": o.restitution,
        },
        "law": o.law,
        "wall_friction": o.wall_friction,
        "consolidation_friction": o.consolidation_friction,
        "test": o.test,
        "confining": o.confining,
        "stresses": list(o.stresses),
        "unload": bool(o.unload),
        "strain": o.strain,
        "strain_rate": rate,
        "max_vel": rate * size,
        "dt": dt,
        "damping": o.damping,
        "record_every": record_every,
        "max_steps": max_steps,
        "tolerance": 0.5 * min(o.tolerance, STRESS_TOLERANCE),
        "unbalanced": o.unbalanced,
    }


def _expected_steps(o: StudyOptions, dt: float, rate: float) -> int:
    """The steps a progress bar expects: the shear's and a quarter more for the consolidation (triaxial), or
    20 000 per held stage."""
    if o.test == "triaxial":
        return int(1.25 * _shear_steps(o, dt, rate))
    return 20_000 * (_held_stages(o) + 1)


def run_study(
    bodies: BodySet,
    options: StudyOptions | None = None,
    *,
    workdir,
    unit: float = 1.0,
    progress=False,
    executable=None,
    **fields,
) -> StudyResult:
    """Run a mechanical test of ``bodies`` in a cuboid cell around them (the tightest box holding them).

    Parameters
    ----------
    bodies : BodySet
        The cell's bodies at their poses (pack units), e.g. `grainforge.study.cut_cell` of a settled pack.
    options : StudyOptions, optional
        The test; keywords of `StudyOptions` given here replace its fields.
    workdir : path-like
        The engine's folder (config, bodies, log, raw records).
    unit : float
        Metres per pack length unit.
    progress : bool
        A progress bar over the engine's steps.
    executable : path-like, optional
        The engine's program instead of the one found on PATH.
    **fields
        `StudyOptions` fields.

    Returns
    -------
    StudyResult
    """
    o = with_fields(StudyOptions, options, fields, owner="run_study")
    if len(bodies) < MIN_BODIES:
        raise InputError(f"a study needs at least {MIN_BODIES} bodies in its cell, got {len(bodies)}")
    if not (isinstance(unit, (int, float)) and np.isfinite(unit) and unit > 0):
        raise InputError(f"unit must be a positive number of metres per pack length unit, got {unit!r}")
    ratio = o.young_modulus() / o.largest_stress
    if ratio < MIN_YOUNG_OVER_STRESS:
        raise InputError(
            f"[study] young = {o.young_modulus():.3g} Pa is {ratio:.3g} times the test's largest stress "
            f"({o.largest_stress:.3g} Pa): contacts would overlap by more than a tenth of a grain; give young at "
            f"least {MIN_YOUNG_OVER_STRESS:g} times the stress ({MIN_YOUNG_OVER_STRESS * o.largest_stress:.3g} Pa) "
            f"or a lower stress"
        )
    if not np.all(np.isfinite(bodies.centers)):
        raise InputError("the study's bodies have poses that are not finite (lost by an engine): settle them again")
    si = scaled(bodies, unit)
    lo, hi = cell_box(si)
    d50 = float(np.median(2.0 * si.equivalent_radius))
    dt = study_timestep(si, o.young_modulus(), o.poisson, o.density)
    rate = o.strain_rate(d50)
    cfg = _config(o, dt, rate, float(np.min(hi - lo)))
    t0 = time.perf_counter()
    bar = (_expected_steps(o, dt, rate), f"study ({o.test}, {o.engine})") if progress else None
    if o.engine == "lammps":
        from ..engines import lammps_study

        raw, run = lammps_study.study(
            si, (lo, hi), cfg, workdir, ranks=o.threads, timeout=o.timeout, executable=executable, progress=bar
        )
    else:
        from ..engines import yade

        raw, run = yade.study(
            si, (lo, hi), cfg, workdir, threads=o.threads, timeout=o.timeout, executable=executable, progress=bar
        )
    seconds = time.perf_counter() - t0
    name = "LAMMPS" if o.engine == "lammps" else "YADE"
    if raw.get("escaped"):
        raise EngineError(
            f"{len(raw['escaped'])} of {len(si)} bodies left the {o.test}'s cell in {name} (dt {dt:.3g} s, E "
            f"{o.young_modulus():.3g} Pa): the contacts were too stiff for the timestep or the walls too fast; give "
            f"a smaller inertial_number or a softer young; log: {run.log}"
        )
    if raw.get("blown"):
        raise EngineError(
            f"the {o.test} blew up in {name} (kinetic energy not finite after {raw['steps']} steps, dt {dt:.3g} s): "
            f"lower the timestep's share or give a softer young (now {o.young_modulus():.3g} Pa); log: {run.log}"
        )
    cell = [list(map(float, lo / unit)), list(map(float, hi / unit))]
    return _result(o, raw, si, d50, dt, rate, seconds, cell, run.log)


def _result(o, raw, si, d50, dt, rate, seconds, cell, log_path) -> StudyResult:
    """The curve, the derived quantities and the flags of a finished run (``cell``: its corners, pack units)."""
    records = raw["records"]
    stages = raw["stages"]
    kw = dict(solid_volume=float(raw["solid_volume"]), bodies=len(si), d50=d50, density=o.density)
    flags = []
    if not raw["finished"]:
        flags.append(
            f"not finished: {stages[-1]['name'] if stages else 'the first stage'} not held in {raw['steps']} steps"
        )
    if o.test == "triaxial":
        start = next((i for i, r in enumerate(records) if r["stage"] == "shear"), None)
        if start is None:
            raise EngineError(
                f"the triaxial's consolidation to {o.confining:g} Pa was not held in {raw['steps']} steps (max_steps); "
                f"give more max_steps or a larger tolerance; log: {log_path}"
            )
        c = curve(records, origin=start, **kw)
        shear = {k: v[start:] for k, v in c.items()}
        quantities = triaxial_quantities(shear, confining=o.confining)
        if quantities["lateral_error"] > STRESS_TOLERANCE:
            flags.append(
                f"not at the target stress: the lateral walls departed {quantities['lateral_error']:.1%} from "
                f"{o.confining:g} Pa"
            )
        if abs(quantities["critical_drift"]) > CRITICAL_DRIFT:
            flags.append(
                f"no critical state: the friction angle still moved {quantities['critical_drift']:+.1f} degrees over "
                f"the last {quantities['critical_window']:.3g} of axial strain; give a larger strain"
            )
        if quantities["inertial_number"] > QUASI_STATIC_I:
            flags.append(
                f"not quasi-static: inertial number up to {quantities['inertial_number']:.2g} "
                f"(above {QUASI_STATIC_I:g})"
            )
    else:
        c = curve(records, origin=0, **kw)
        held = [s for s in stages if s["name"] != "set-up"]
        ends = [max(i for i, r in enumerate(records) if r["step"] == s["step"]) for s in held]
        axis = "sigma_z" if o.test == "oedometer" else "p"
        strain = "axial_strain" if o.test == "oedometer" else "volumetric_strain"
        loading = [not s["name"].startswith("unload") for s in held]
        if len(ends) >= 2:
            quantities = compression_quantities(c[axis][ends], c[strain][ends], c["void_ratio"][ends], loading)
        else:
            quantities = {"constrained_modulus": float("nan"), "compression_index": float("nan")}
        quantities["stress_error"] = float(
            max(abs(c[axis][i] / s["target"][2] - 1.0) for i, s in zip(ends, held)) if ends else float("nan")
        )
        if quantities["stress_error"] > STRESS_TOLERANCE:
            flags.append(f"not at the target stress: a step departed {quantities['stress_error']:.1%} from its target")
    if np.nanmin(c["porosity"]) < 0:
        flags.append(
            "porosity below 0: the clumps' spheres hold less than their grains' volume (the porosity is the "
            "grains'); give more spheres per clump"
        )
    meta = {
        "test": o.test,
        "engine": o.engine,
        "law": o.law,
        "confining": o.confining,
        "stresses": list(o.stresses),
        "strain": o.strain,
        "young": o.young_modulus(),
        "friction": o.friction,
        "consolidation_friction": o.consolidation_friction,
        "poisson": o.poisson,
        "density": o.density,
        "dt": dt,
        "strain_rate": rate,
        "target_inertial_number": o.inertial_number,
        "d50": d50,
        "bodies": len(si),
        "spheres": int(si.radii.size),
        "steps": int(raw["steps"]),
        "finished": bool(raw["finished"]),
        "seconds": seconds,
        "cell": cell,
        "stages": stages,
    }
    for f in flags:
        log.warning("study: %s", f)
    return StudyResult(curve=c, quantities=quantities, meta=meta, flags=flags)
