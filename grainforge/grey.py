"""Grey values of a scan: its smooth intensity trend, and the thresholds between its phases.

Lab CT of a core or a tube is rarely flat: beam hardening and the cone beam leave a smooth trend, darker or
brighter toward the rim and along the axis, of a few to twenty per cent. `fit_trend` models it the way a
bias field is modelled in medical imaging: every phase's grey value times one smooth factor,
``grey = level[phase] * exp(B c)``, with ``B`` a low-order basis in the distance from the sample's axis
(r^2, r^4, normalised to the region's radius) and along each axis (linear; quadratic along axis 0 in 3D),
each zero at the region's centre, so the corrected scan keeps the grey values of its centre. In logarithms
the model is linear in the levels and ``c`` together, fitted by one least-squares solve on the voxels well
inside each phase (their phase's neighbours all round, so partial volume at boundaries does not pull the
fit), the phases being re-found on the corrected values and the fit made once more.

`thresholds` then separates the phases: Otsu (multi-level with more than two), the field's default, where
each of its thresholds lies in a valley of the histogram; where one does not (overlapping peaks with a
shallow valley, or a small phase beside a broad one, where Otsu's between-class variance puts a threshold
on a peak's flank), the grey values where the weighted Gaussians of a mixture fitted to the histogram
cross; and where the histogram does not show the phases at all (a mixture of one phase fewer describes it
as well, by the Bayesian information criterion), an error saying what was seen and what to give.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError

log = logging.getLogger(__name__)

__all__ = ["Trend", "fit_trend", "thresholds", "mixture", "THRESHOLD_METHODS"]

#: what ``[segment] threshold`` accepts as a word
THRESHOLD_METHODS = ("auto", "otsu", "mixture")
#: flatten = "auto" corrects a trend whose grey range over the region is at least this share of the smallest
#: gap between two phases' grey levels (a smaller one moves no voxel across a threshold that matters)
TREND_MIN = 0.1
#: ... and whose range (the factor's max - min over the region) is at most this
TREND_MAX = 0.6
#: voxels the trend is fitted on (a regular subsample above this)
FIT_VOXELS = 400_000


# ----------------------------------------------------------------------------------------------
# the trend
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trend:
    """A smooth multiplicative intensity trend, ``factor = exp(B c)``.

    Attributes
    ----------
    names : tuple of str
        The basis functions: ``r2``, ``r4`` (distance from ``centre`` over ``radius``), ``a0``, ``a1``, ...
        (the coordinate along each axis, -0.5 .. 0.5 over the image), ``a0^2``.
    coef : tuple of float
    centre : tuple of float
        The axis (y, x), voxels.
    radius : float
        The region's radius, voxels (the image's half-diagonal when it is not a cylinder).
    amplitude : float
        The factor's range over the region (max - min): 0.2 is a trend of 20 % of the grey values.
    rim : float
        The factor at the region's rim on the middle slice over the factor at the axis, minus one (negative:
        darker toward the rim).
    share : float
        The trend's grey range (amplitude times the brightest phase's level) over the smallest gap between
        two phases' levels.
    applied : bool
        Whether the scan was corrected by it.
    """

    names: tuple
    coef: tuple
    centre: tuple
    radius: float
    amplitude: float
    rim: float
    share: float = 0.0
    applied: bool = True

    def factor(self, shape, index=None) -> np.ndarray:
        """The factor on an image of ``shape`` (or on its slice ``index`` along axis 0), float32."""
        basis = _basis(shape, self.centre, self.radius, index=index)
        f = np.zeros(basis[0].shape, np.float32)
        for b, c in zip(basis, self.coef):
            f += np.float32(c) * b
        return np.exp(f)

    def summary(self) -> dict:
        """JSON-ready: amplitude, rim, applied and the fit."""
        return {
            "amplitude": float(self.amplitude),
            "rim": float(self.rim),
            "share": float(self.share),
            "applied": bool(self.applied),
            "basis": list(self.names),
            "coef": [float(c) for c in self.coef],
            "centre": [float(v) for v in self.centre],
            "radius": float(self.radius),
        }

    @classmethod
    def from_summary(cls, d: dict) -> "Trend":
        return cls(
            tuple(d["basis"]),
            tuple(d["coef"]),
            tuple(d["centre"]),
            float(d["radius"]),
            float(d["amplitude"]),
            float(d["rim"]),
            float(d["share"]),
            bool(d["applied"]),
        )


def _names(ndim):
    return ("r2", "r4") + tuple(f"a{i}" for i in range(ndim)) + (("a0^2",) if ndim == 3 else ())


def _basis(shape, centre, radius, index=None) -> list[np.ndarray]:
    """The trend's basis functions on the image (float32, each zero at the centre), in `_names` order."""
    ndim = len(shape)
    yy, xx = np.ogrid[: shape[-2], : shape[-1]]
    r2 = (((yy - centre[0]) ** 2 + (xx - centre[1]) ** 2) / radius**2).astype(np.float32)
    out = [r2, r2 * r2]
    coords = []
    for ax, n in enumerate(shape):
        c = ((np.arange(n) - (n - 1) / 2) / max(n, 1)).astype(np.float32)
        view = [1] * ndim
        view[ax] = n
        coords.append(c.reshape(view))
    if ndim == 3:
        out = [o[None] for o in out]
    out += coords
    if ndim == 3:
        out.append(coords[0] ** 2)
    full = np.broadcast_shapes(*[o.shape for o in out])
    out = [np.broadcast_to(o, full) for o in out]
    if index is not None and ndim == 3:
        out = [o[index] for o in out]
    return out


def _phase_interiors(phase: np.ndarray, n: int) -> np.ndarray:
    """Voxels whose 3 x 3 (x 3) neighbourhood is all of their own phase."""
    keep = np.zeros(phase.shape, bool)
    for k in range(n):
        keep |= ndi.binary_erosion(phase == k, border_value=1)
    return keep


def fit_trend(grey, inside, *, phases: int = 2, centre=None, radius=None, apply: str = "auto") -> Trend:
    """Fit the scan's smooth intensity trend (see the module's text).

    Parameters
    ----------
    grey : ndarray
        The (denoised) scan.
    inside : ndarray of bool, optional
        The sample's region; None for all of it.
    phases : int
        Grey phases of the scan.
    centre, radius : optional
        The axis (y, x) and radius of a cylindrical region, voxels; the cross-section's centre and
        half-diagonal by default.
    apply : {"auto", "none", "always"}
        Whether the returned trend is marked applied: ``auto`` when its share is at least `TREND_MIN` and
        its amplitude at most `TREND_MAX`.

    Returns
    -------
    Trend
    """
    g = np.asarray(grey)
    shape = g.shape
    if centre is None:
        centre = ((shape[-2] - 1) / 2, (shape[-1] - 1) / 2)
    if radius is None:
        radius = 0.5 * float(np.hypot(shape[-2], shape[-1]))
    names = _names(g.ndim)
    inside = np.ones(shape, bool) if inside is None else np.asarray(inside, bool)
    values = g[inside]
    if values.size < 100 or values.min() == values.max():
        return Trend(names, (0.0,) * len(names), tuple(centre), float(radius), 0.0, 0.0, 0.0, False)
    ts = _otsu(values, phases)
    phase = np.digitize(g, ts, right=True)
    coef = np.zeros(len(names))
    level = np.zeros(phases)
    basis = _basis(shape, centre, radius)
    step = max(1, int(np.count_nonzero(inside) // FIT_VOXELS))
    for _ in range(2):
        use = inside & _phase_interiors(phase, phases)
        idx = np.flatnonzero(use)[::step]
        if idx.size < 10 * len(names):
            break
        y = np.log(np.maximum(g.ravel()[idx].astype(np.float64), 1.0))
        p = phase.ravel()[idx]
        B = np.stack([b.ravel()[idx] for b in basis], axis=1).astype(np.float64)
        # log grey = log level[phase] + B c: one linear least-squares problem in the levels and c together
        onehot = (p[:, None] == np.arange(phases)[None]).astype(np.float64)
        present = onehot.any(axis=0)
        sol, *_ = np.linalg.lstsq(np.hstack([onehot[:, present], B]), y, rcond=None)
        coef = sol[int(present.sum()) :]
        level = np.zeros(phases)
        level[present] = np.exp(sol[: int(present.sum())])
        f_all = np.exp(sum(c * b for c, b in zip(coef, basis)))
        corrected = g / f_all
        ts = _otsu(corrected[inside], phases)
        phase = np.digitize(corrected, ts, right=True)
    f_in = np.exp(sum(c * b for c, b in zip(coef, basis)))[inside]
    amplitude = float(f_in.max() - f_in.min())
    mid = shape[0] // 2 if g.ndim == 3 else None
    rim_basis = _basis(shape, centre, radius, index=mid)
    ys, xs = int(round(centre[0])), int(round(centre[1] + radius))
    xs = min(max(xs, 0), shape[-1] - 1)
    ys = min(max(ys, 0), shape[-2] - 1)
    rim = float(np.exp(sum(c * b[ys, xs] for c, b in zip(coef[:2], rim_basis[:2]))) - 1.0)
    gap = float(np.min(np.diff(np.sort(level)))) if len(level) > 1 else 0.0
    share = float(amplitude * np.max(level) / gap) if gap > 0 else 0.0
    # a fitted range past TREND_MAX is no scanner's trend but phases the fit could not tell apart (a wall or
    # background inside the region): auto leaves it, and says so
    applied = {"auto": TREND_MIN <= share and amplitude <= TREND_MAX, "none": False, "always": True}[apply]
    if apply == "auto" and amplitude > TREND_MAX:
        log.warning(
            "the grey values' fitted trend ranges over %.0f%% of their level in the region, more than a scan's "
            "trend does (%.0f%%): left as it is; check the region ([input] region) or set [segment] flatten",
            100 * amplitude,
            100 * TREND_MAX,
        )
    coef = tuple(float(c) for c in coef)
    return Trend(names, coef, tuple(float(v) for v in centre), float(radius), amplitude, rim, share, applied)


def flatten(grey, trend: Trend) -> np.ndarray:
    """The scan divided by the trend's factor (float32), or the scan itself when the trend is not applied."""
    if not trend.applied:
        return grey
    return (np.asarray(grey, np.float32) / np.maximum(trend.factor(grey.shape), np.float32(1e-6))).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# thresholds
# ----------------------------------------------------------------------------------------------
def _safe_range(values: np.ndarray):
    """Grey values Otsu can take, and the map of a threshold back to the image's values.

    Integers spanning more than 2^16 values (skimage bins an integer image per value: a uint64 image can
    ask for petabytes) and floats of extreme magnitude (Otsu's moments overflow past about 1e150) are
    mapped linearly onto [0, 1] in float64, halving before subtracting so that nothing overflows."""
    lo, hi = values.min(), values.max()
    if np.issubdtype(values.dtype, np.integer):
        extreme = int(hi) - int(lo) > 2**16
    else:
        big = max(abs(float(lo)), abs(float(hi)))
        extreme = big > 1e100 or 0 < big < 1e-100
    if not extreme:
        return values, float
    lo_h, hi_h = float(lo) / 2, float(hi) / 2
    span_h = hi_h - lo_h
    scaled = (values.astype(np.float64) / 2 - lo_h) / span_h
    return scaled, lambda t: float(2 * (lo_h + t * span_h))


def _histogram(values, bins=256):
    counts, edges = np.histogram(values, bins=bins)
    return counts, 0.5 * (edges[:-1] + edges[1:])


def _otsu(values, phases, where=""):
    """Otsu's threshold (two phases) or multi-level Otsu's (more) on ``values``."""
    values, back = _safe_range(values)
    if phases == 2:
        from skimage.filters import threshold_otsu

        return [back(float(threshold_otsu(values)))]
    from skimage.filters import threshold_multiotsu

    # a 256-bin histogram over the values' range: skimage would bin an integer image per grey value, and
    # its search grows as the bins to the power of the phases
    try:
        return [back(float(t)) for t in threshold_multiotsu(classes=phases, hist=_histogram(values))]
    except ValueError as exc:
        raise InputError(
            f"{where}the image's grey values cannot be split into {phases} phases ({exc}): give "
            f"fewer phases or the thresholds"
        ) from exc


@dataclass(frozen=True)
class Mixture:
    """A Gaussian mixture fitted to a grey histogram: per phase (darkest first) weight, mean, std."""

    weight: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    loglik: float = 0.0
    n: float = 0.0

    def bic(self) -> float:
        """Bayesian information criterion of the fit (lower is better): 3 parameters per phase less one."""
        return float((3 * len(self.mean) - 1) * np.log(max(self.n, 1.0)) - 2 * self.loglik)

    def separation(self) -> np.ndarray:
        """Ashman's D of each pair of neighbouring phases: sqrt(2) |m1 - m2| / sqrt(s1^2 + s2^2)."""
        return np.sqrt(2) * np.diff(self.mean) / np.sqrt(self.std[:-1] ** 2 + self.std[1:] ** 2)

    def crossings(self) -> list[float]:
        """Between each pair of neighbouring means, the grey value where their weighted densities are equal."""
        out = []
        for k in range(len(self.mean) - 1):
            x = np.linspace(self.mean[k], self.mean[k + 1], 2001)
            a = self.weight[k] * np.exp(-0.5 * ((x - self.mean[k]) / self.std[k]) ** 2) / self.std[k]
            b = self.weight[k + 1] * np.exp(-0.5 * ((x - self.mean[k + 1]) / self.std[k + 1]) ** 2) / self.std[k + 1]
            i = int(np.argmin(np.abs(np.log(a + 1e-300) - np.log(b + 1e-300))))
            out.append(float(x[i]))
        return out


def _em(x, counts, w, m, s, width, iterations):
    """Expectation-maximisation of a 1D Gaussian mixture on a histogram: (weights, means, stds, log-likelihood)."""
    for _ in range(iterations):
        dens = w[:, None] * np.exp(-0.5 * ((x[None] - m[:, None]) / s[:, None]) ** 2) / s[:, None]
        resp = dens / np.maximum(dens.sum(0, keepdims=True), 1e-300)
        rc = resp * counts[None]
        nk = rc.sum(1) + 1e-12
        m_new = (rc * x[None]).sum(1) / nk
        s = np.maximum(np.sqrt((rc * (x[None] - m_new[:, None]) ** 2).sum(1) / nk), width)
        w = nk / nk.sum()
        done = np.allclose(m_new, m, atol=1e-4 * width)
        m = m_new
        if done:
            break
    dens = w[:, None] * np.exp(-0.5 * ((x[None] - m[:, None]) / s[:, None]) ** 2) / (s[:, None] * np.sqrt(2 * np.pi))
    return w, m, s, float((counts * np.log(np.maximum(dens.sum(0), 1e-300))).sum())


def mixture(values, phases: int, *, iterations: int = 200) -> Mixture:
    """A ``phases``-component Gaussian mixture fitted by expectation-maximisation to the values' 256-bin
    histogram, started from multi-level Otsu's classes and from equal shares of the voxels (the better
    likelihood kept).

    Written here rather than taken from scikit-learn (not a dependency): on a 1D histogram, EM is a few
    array lines and costs 256 bins, not the voxels.

    Parameters
    ----------
    values : ndarray
        Grey values of the scan (its region).
    phases : int
        Components: one per phase.
    iterations : int
        Expectation-maximisation steps at most.

    Returns
    -------
    Mixture
    """
    v, back = _safe_range(np.asarray(values).ravel())
    counts, x = _histogram(v)
    counts = counts.astype(np.float64)
    width = x[1] - x[0] if x.size > 1 else 1.0
    best = None
    # two starts, the better likelihood kept: multi-level Otsu's classes, and equal shares of the voxels
    cdf = np.cumsum(counts) / counts.sum()
    starts = [[float(np.interp(q, cdf, x)) for q in np.arange(1, phases) / phases]]
    if phases >= 2:
        starts.insert(0, _otsu(v, phases))
    for cuts in starts:
        cls = np.digitize(x, cuts, right=True)
        w, m, sd = np.zeros(phases), np.zeros(phases), np.full(phases, width)
        for k in range(phases):
            c = counts[cls == k]
            w[k] = c.sum() + 1e-12
            m[k] = np.average(x[cls == k], weights=c + 1e-12) if c.size else cuts[min(k, len(cuts) - 1)]
            if c.size:
                sd[k] = np.sqrt(np.average((x[cls == k] - m[k]) ** 2, weights=c + 1e-12))
        fit = _em(x, counts, w / w.sum(), m, np.maximum(sd, width), width, iterations)
        if best is None or fit[3] > best[3]:
            best = fit
    w, m, s, ll = best
    order = np.argsort(m)
    n = float(counts.sum())
    if back is float:
        return Mixture(w[order], m[order], s[order], ll, n)
    scale = back(1.0) - back(0.0)
    return Mixture(w[order], np.array([back(t) for t in m[order]]), s[order] * scale, ll, n)


#: `thresholds`: Otsu's threshold is in a valley when the smoothed histogram there is within this share of
#: the way from the valley's floor to the lower of the two peaks beside it
VALLEY = 0.6


def _in_valley(values, ts) -> list[bool]:
    """Per threshold, whether it lies in a valley of the values' smoothed 256-bin histogram: between the
    highest bins on either side of it (up to the next threshold), within `VALLEY` of the way from the
    floor between them up to the lower of the two."""
    counts, x = _histogram(values)
    h = ndi.gaussian_filter1d(counts.astype(np.float64), 2.0)
    edges = [-np.inf, *ts, np.inf]
    out = []
    for k, t in enumerate(ts):
        left = (x > edges[k]) & (x < t)
        right = (x > t) & (x < edges[k + 2])
        if not left.any() or not right.any():
            out.append(False)
            continue
        il = np.flatnonzero(left)[np.argmax(h[left])]
        ir = np.flatnonzero(right)[np.argmax(h[right])]
        floor = float(h[il : ir + 1].min())
        peak = float(min(h[il], h[ir]))
        out.append(peak > floor and np.interp(t, x, h) <= floor + VALLEY * (peak - floor))
    return out


def thresholds(grey, *, threshold="auto", phases: int = 2, inside=None, source=None) -> list[float]:
    """The grey values between phases.

    Parameters
    ----------
    grey : ndarray
        Grey values.
    threshold : "auto", "otsu", "mixture", float or list of float
        ``auto``: Otsu (multi-level with more than two phases) where the phases' peaks are separate, the
        Gaussian mixture's crossings where two neighbours overlap (module text); ``otsu`` or ``mixture``
        alone; one value (two phases) or ``phases - 1`` increasing values.
    phases : int
        Phases to split into.
    inside : ndarray of bool, optional
        Only these voxels are used (the sample's region).
    source : str, optional
        The image's name, for messages.

    Returns
    -------
    list of float, ``phases - 1`` increasing grey values.

    Raises
    ------
    InputError
        A single grey value; or, with ``auto`` or ``mixture``, neighbouring phases the mixture cannot tell
        apart (the message gives the mixture's means and what to set).
    """
    where = f"{source}: " if source else ""
    if isinstance(threshold, (list, tuple)):
        return [float(t) for t in threshold]
    if not isinstance(threshold, str):
        t = float(threshold)
        if not np.isfinite(t):
            raise InputError(f"{where}threshold must be finite, got {threshold!r}")
        return [t]
    if threshold not in THRESHOLD_METHODS:
        raise InputError(
            f"{where}threshold must be one of {', '.join(THRESHOLD_METHODS)} or grey values, got {threshold!r}"
        )
    values = grey[inside] if inside is not None else grey
    values = np.asarray(values).ravel()
    if values.min() == values.max():
        raise InputError(f"{where}image holds a single grey value ({values.min()}) in the sample: nothing to threshold")
    otsu = _otsu(values, phases, where)
    if threshold == "otsu":
        return otsu
    # the mixture and the valleys on values Otsu can take (extreme ranges mapped onto [0, 1]), mapped back
    v, back = _safe_range(values)
    fwd = (lambda t: t) if back is float else (lambda t: (t - back(0.0)) / (back(1.0) - back(0.0)))
    sub = v[:: max(1, v.size // 4_000_000)]
    mix = mixture(sub, phases)
    d = mix.separation()
    log.info(
        "grey mixture: means %s, std %s, weights %s, Ashman's D %s",
        np.round(mix.mean, 1).tolist(),
        np.round(mix.std, 1).tolist(),
        np.round(mix.weight, 3).tolist(),
        np.round(d, 2).tolist(),
    )
    fewer = mixture(sub, phases - 1)
    if fewer.bic() <= mix.bic():
        raise InputError(
            f"{where}the grey values in the sample do not show {phases} phases: {phases - 1} Gaussian(s) "
            f"describe their histogram as well as {phases} (Bayesian information criterion {fewer.bic():.4g} "
            f"against {mix.bic():.4g}); the {phases}-phase fit has means {[round(back(m), 4) for m in mix.mean]} "
            f"(std {np.round(mix.std * (back(1.0) - back(0.0)), 4).tolist()}, "
            f"shares {np.round(mix.weight, 3).tolist()}, neighbours "
            f"{np.round(d, 2).tolist()} widths apart). Look at the histogram in the sample figure and give "
            f"[segment] threshold = the grey value(s) between the phases, or fewer phases; Otsu would put "
            f"them at {np.round(otsu, 4).tolist()}"
        )
    crossings = [float(back(c)) for c in mix.crossings()]
    if threshold == "mixture":
        return crossings
    # Otsu's where each of its thresholds lies in a valley of the histogram, else the mixture's crossings
    # (overlapping peaks, or a small phase beside a broad one, where Otsu's between-class variance puts a
    # threshold on a peak's flank); the thresholds of a set hang together, so one method gives them all
    return otsu if all(_in_valley(v, [fwd(t) for t in otsu])) else crossings
