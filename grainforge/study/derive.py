"""What a mechanical test gives: its curve from the walls (`curve`) and the quantities a geomechanics user reads
off it (`triaxial_quantities`, `compression_quantities`). Stresses and strains are positive in compression."""

from __future__ import annotations

import numpy as np

__all__ = [
    "COLUMNS",
    "QUASI_STATIC_I",
    "CRITICAL_WINDOW",
    "curve",
    "friction_angle",
    "triaxial_quantities",
    "compression_quantities",
]

#: the columns of a study's curve (study.csv), in order
COLUMNS = (
    "step",
    "time",
    "stage",
    "axial_strain",
    "volumetric_strain",
    "sigma_x",
    "sigma_y",
    "sigma_z",
    "p",
    "q",
    "porosity",
    "void_ratio",
    "coordination",
    "inertial_number",
)
#: a test is quasi-static when its inertial number stays at or below this (the field's usual bound)
QUASI_STATIC_I = 1e-3
#: the critical state: the mean over the last this much axial strain (absolute; at most a quarter of the test's)
CRITICAL_WINDOW = 0.05


def curve(records, *, solid_volume: float, bodies: int, d50: float, density: float, origin: int = 0) -> dict:
    """The test's curve from its wall records.

    Parameters
    ----------
    records : list of dict
        Per record: ``step``, ``time``, ``stage``, ``faces`` (the six walls' inner faces: x-, x+, y-, y+, z-,
        z+; metres), ``forces`` (their normal forces, N, > 0 compressive), ``contacts`` (body pairs touching).
    solid_volume : float
        The bodies' volume, m^3.
    bodies : int
        How many bodies.
    d50 : float
        Their median equivalent diameter, m (the inertial number's length).
    density : float
        kg/m^3.
    origin : int
        The record strains are measured from.

    Returns
    -------
    dict
        One array per name of `COLUMNS`.
    """
    faces = np.array([r["faces"] for r in records], float)
    forces = np.array([r["forces"] for r in records], float)
    lengths = faces[:, 1::2] - faces[:, 0::2]
    areas = np.column_stack(
        [lengths[:, 1] * lengths[:, 2], lengths[:, 0] * lengths[:, 2], lengths[:, 0] * lengths[:, 1]]
    )
    sigma = 0.5 * (forces[:, 0::2] + forces[:, 1::2]) / areas
    volume = lengths.prod(axis=1)
    p = sigma.mean(axis=1)
    sx, sy, sz = sigma.T
    q = np.sqrt(0.5 * ((sx - sy) ** 2 + (sy - sz) ** 2 + (sz - sx) ** 2))
    axial = 1.0 - lengths[:, 2] / lengths[origin, 2]
    t = np.array([r["time"] for r in records], float)
    # the axial strain rate over the interval to each record from the one before it (a stage's end is
    # recorded twice at one time: the earlier rate carries over)
    rate = np.zeros_like(t)
    for k in range(1, t.size):
        span = t[k] - t[k - 1]
        rate[k] = abs(axial[k] - axial[k - 1]) / span if span > 0 else rate[k - 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        inertial = np.where(p > 0, rate * d50 * np.sqrt(density / np.where(p > 0, p, 1.0)), np.nan)
    return {
        "step": np.array([r["step"] for r in records], int),
        "time": t,
        "stage": np.array([r["stage"] for r in records], object),
        "axial_strain": axial,
        "volumetric_strain": 1.0 - volume / volume[origin],
        "sigma_x": sx,
        "sigma_y": sy,
        "sigma_z": sz,
        "p": p,
        "q": q,
        "porosity": 1.0 - solid_volume / volume,
        "void_ratio": volume / solid_volume - 1.0,
        "coordination": 2.0 * np.array([r["contacts"] for r in records], float) / max(int(bodies), 1),
        "inertial_number": inertial,
    }


def friction_angle(sigma_1, sigma_3):
    """The mobilised friction angle, degrees: asin((s1 - s3) / (s1 + s3)) (Mohr-Coulomb, no cohesion).

    Parameters
    ----------
    sigma_1, sigma_3 : float or ndarray
        The largest and smallest principal stresses, Pa (compression positive).

    Returns
    -------
    float or ndarray
    """
    s1, s3 = np.asarray(sigma_1, float), np.asarray(sigma_3, float)
    return np.degrees(np.arcsin(np.clip((s1 - s3) / (s1 + s3), -1.0, 1.0)))


def _slope(x, y):
    """Least-squares slope of y against x (NaN with fewer than two distinct x)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2 or np.ptp(x) == 0:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def triaxial_quantities(c: dict, *, confining: float, window: float = CRITICAL_WINDOW, smooth: float = 0.01) -> dict:
    """Peak and critical-state friction angles, maximum dilatancy angle and E50 of a triaxial's shear.

    Parameters
    ----------
    c : dict
        The shear's curve (`curve`, strains from the shear's start): its rows in order.
    confining : float
        The confining stress, Pa (the lateral walls' target).
    window : float
        The critical state's window of axial strain (at most a quarter of the test's).
    smooth : float
        The dilatancy's slope is fitted over this much axial strain around each record.

    Returns
    -------
    dict
        ``friction_angle_peak`` and ``friction_angle_critical`` (degrees), ``critical_drift`` (degrees over
        the window), ``critical_window`` (the window's axial strain), ``dilatancy_angle`` (degrees, the
        largest; > 0 dilating), ``e50`` (Pa: half the peak
        deviator over the axial strain where it is first reached), ``peak_strain``, ``stress_ratio_peak``
        (q/p), ``lateral_error`` (the lateral walls' largest relative departure from ``confining``),
        ``inertial_number`` (the largest).
    """
    ea = np.asarray(c["axial_strain"], float)
    ev = np.asarray(c["volumetric_strain"], float)
    s1 = np.asarray(c["sigma_z"], float)
    s3 = 0.5 * (np.asarray(c["sigma_x"], float) + np.asarray(c["sigma_y"], float))
    phi = friction_angle(s1, s3)
    i_peak = int(np.argmax(phi))
    w = min(float(window), 0.25 * float(ea[-1] - ea[0]))
    last = ea >= ea[-1] - w
    crit = float(np.mean(phi[last]))
    drift = _slope(ea[last], phi[last]) * w
    # dilatancy: d = d(ev)/d(ea) fitted over `smooth` around each record; sin(psi) = -d / (2 - d)
    psi = []
    for k in range(ea.size):
        near = np.abs(ea - ea[k]) <= 0.5 * smooth
        if np.count_nonzero(near) < 5 or np.ptp(ea[near]) < 0.5 * smooth:
            continue  # the test's ends, or a jump: too little strain for a slope
        d = _slope(ea[near], ev[near])
        if np.isfinite(d) and d <= 1.0:  # past 1 the sides shrink as well: no angle (|sin psi| > 1)
            psi.append(np.degrees(np.arcsin(-d / (2.0 - d))))
    dq = (s1 - s3) - (s1[0] - s3[0])
    half = 0.5 * float(dq.max())
    k = int(np.argmax(dq >= half))
    if k == 0:
        e50 = float("nan")
    else:
        e_half = ea[k - 1] + (half - dq[k - 1]) * (ea[k] - ea[k - 1]) / (dq[k] - dq[k - 1])
        e50 = half / (e_half - ea[0]) if e_half > ea[0] else float("nan")
    lateral = np.concatenate([np.asarray(c["sigma_x"], float), np.asarray(c["sigma_y"], float)])
    return {
        "friction_angle_peak": float(phi[i_peak]),
        "friction_angle_critical": crit,
        "critical_drift": float(drift),
        "critical_window": float(w),
        "dilatancy_angle": float(max(psi)) if psi else float("nan"),
        "e50": float(e50),
        "peak_strain": float(ea[i_peak] - ea[0]),
        "stress_ratio_peak": float(np.max(np.asarray(c["q"]) / np.asarray(c["p"]))),
        "lateral_error": float(np.max(np.abs(lateral / confining - 1.0))),
        "inertial_number": float(np.nanmax(c["inertial_number"])) if np.isfinite(c["inertial_number"]).any() else 0.0,
    }


def compression_quantities(stress, strain, void_ratio, loading) -> dict:
    """Constrained modulus, compression and swelling indices of a stepwise compression.

    Parameters
    ----------
    stress : sequence of float
        The held stress of each step, Pa (the axial stress of an oedometer, the mean stress of an isotropic
        test).
    strain : sequence of float
        The strain along it at each step (axial or volumetric).
    void_ratio : sequence of float
        The void ratio at each step.
    loading : sequence of bool
        True for a loading step, False for an unloading one.

    Returns
    -------
    dict
        ``modulus`` (Pa, d stress / d strain per loading increment), ``constrained_modulus`` (Pa, the last
        loading increment's), ``compression_index`` (-d e / d log10 stress over the loading steps, least
        squares), ``swelling_index`` (the same over the unloading steps with the largest loading step; NaN
        without unloading).
    """
    s, eps, e = (np.asarray(v, float) for v in (stress, strain, void_ratio))
    load = np.asarray(loading, bool)
    li = np.flatnonzero(load)
    modulus = [float((s[b] - s[a]) / (eps[b] - eps[a])) for a, b in zip(li, li[1:]) if eps[b] != eps[a]]
    ui = np.flatnonzero(~load)
    swelling = float("nan")
    if ui.size:
        idx = np.concatenate([li[-1:], ui])
        swelling = -_slope(np.log10(s[idx]), e[idx])
    return {
        "modulus": modulus,
        "constrained_modulus": modulus[-1] if modulus else float("nan"),
        "compression_index": -_slope(np.log10(s[li]), e[li]),
        "swelling_index": swelling,
    }
