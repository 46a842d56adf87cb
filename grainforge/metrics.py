"""Statistics that say whether two granular images are alike: porosity, two-point correlation S2,
lineal path, chord lengths, and Kolmogorov-Smirnov distances between grain descriptor distributions.

All directional statistics are along the grid axes and honour an optional mask (a container of any
shape): only pairs, segments and chords lying wholly inside the mask count. That is why they are
written here on numpy/scipy.fft instead of taken from porespy, whose estimators are radial and
assume the whole box is sample. Lags and lengths are in voxels; multiply by the spacing of the axis
for physical units.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = [
    "porosity",
    "two_point",
    "chord_lengths",
    "lineal_path",
    "ks_test",
    "ks_distance",
    "s2_max_abs_error",
    "ks_between_halves",
    "shape_ks_tests",
    "shape_ks",
    "pack_errors",
]


def _check(binary, mask):
    b = np.asarray(binary)
    if b.dtype != bool:
        b = b > 0
    if mask is None:
        m = np.ones(b.shape, bool)
    else:
        m = np.asarray(mask, bool)
        if m.shape != b.shape:
            raise InputError(f"mask shape {m.shape} differs from image shape {b.shape}")
        if not m.any():
            raise InputError("mask has no true voxel")
    return b, m


def porosity(binary, mask=None) -> float:
    """Void fraction (``binary`` False) inside ``mask``.

    Parameters
    ----------
    binary : ndarray of bool
        True for solid.
    mask : ndarray of bool, optional
        The region measured (None: the whole image).

    Returns
    -------
    float
    """
    b, m = _check(binary, mask)
    return float(np.count_nonzero(~b & m) / np.count_nonzero(m))


def two_point(binary, *, axis: int, max_lag: int, mask=None, phase: bool = True) -> np.ndarray:
    """Two-point probability S2(r) along ``axis``: both ends of a lag-r pair in ``phase``.

    Computed as a masked autocorrelation by FFT along the axis (zero padded, so no wrap-around):
    S2(r) = sum_x I(x) I(x + r) / sum_x M(x) M(x + r) with I = phase & mask.

    Parameters
    ----------
    binary : ndarray of bool
        The solid phase, True for grain.
    axis : int
        The direction of the lags.
    max_lag : int
        Voxels.
    mask : ndarray of bool, optional
        The region measured (None: the whole image).
    phase : bool
        The phase whose S2 is measured (True: solid).

    Returns
    -------
    ndarray, shape (max_lag + 1,), S2 at r = 0 .. max_lag voxels (S2(0) is the phase fraction).
    """
    from scipy import fft

    b, m = _check(binary, mask)
    n = b.shape[axis]
    max_lag = int(min(max_lag, n - 1))
    ind = ((b if phase else ~b) & m).astype(np.float64)
    size = fft.next_fast_len(n + max_lag + 1, real=True)

    def autocorr(a):
        f = fft.rfft(a, n=size, axis=axis)
        c = fft.irfft(f * np.conj(f), n=size, axis=axis)
        c = np.moveaxis(c, axis, 0)[: max_lag + 1]
        return c.reshape(max_lag + 1, -1).sum(axis=1)

    num = autocorr(ind)
    den = autocorr(m.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = np.where(den > 0.5, np.rint(num) / np.rint(den), np.nan)
    return s2


def _runs(state: np.ndarray, axis: int, edge: int):
    """Runs of equal values along ``axis`` of an int8 array, the image edge padded with ``edge``.

    Returns the value of each run, its length, and the values just before and after it.
    """
    a = np.moveaxis(state, axis, -1).reshape(-1, state.shape[axis])
    pad = np.full((a.shape[0], 1), edge, np.int8)
    p = np.concatenate([pad, a, pad], axis=1)
    li, pos = np.nonzero(p[:, 1:] != p[:, :-1])  # a boundary between padded positions pos and pos + 1
    same = li[1:] == li[:-1]  # consecutive boundaries on one line delimit one run
    starts, ends, line = pos[:-1][same], pos[1:][same], li[:-1][same]
    return p[line, starts + 1], ends - starts, p[line, starts], p[line, ends + 1]


def chord_lengths(binary, *, axis: int, phase: bool = True, mask=None) -> np.ndarray:
    """Lengths (voxels) of the chords of ``phase`` along ``axis``: runs bounded on both ends by the
    other phase inside the mask. Runs cut by the image edge or by the mask are left out.

    Parameters
    ----------
    binary : ndarray of bool
        The solid phase, True for grain.
    axis : int
        The direction of the chords.
    phase : bool
        True for the solid's chords, False for the void's.
    mask : ndarray of bool, optional
        The region measured (None: the whole image).

    Returns
    -------
    ndarray of int
    """
    b, m = _check(binary, mask)
    state = np.where(m, np.where(b == phase, 1, 0), 2).astype(np.int8)  # 2: outside the mask
    value, length, before, after = _runs(state, axis, edge=2)
    return length[(value == 1) & (before == 0) & (after == 0)]


def lineal_path(binary, *, axis: int, max_length: int, phase: bool = False, mask=None) -> np.ndarray:
    """Lineal path L(r): probability that r consecutive voxels along ``axis`` all lie in ``phase``.

    Counted from runs: a run of l voxels holds l - r + 1 segments of r voxels; the denominator is the
    same count over runs of the mask. L(1) is the phase fraction.

    Parameters
    ----------
    binary : ndarray of bool
        The solid phase, True for grain.
    axis : int
        The direction of the paths.
    max_length : int
        Voxels.
    phase : bool
        True for the solid, False for the void.
    mask : ndarray of bool, optional
        The region measured (None: the whole image).

    Returns
    -------
    ndarray, shape (max_length,), L at r = 1 .. max_length voxels.
    """
    b, m = _check(binary, mask)
    r = np.arange(1, int(max_length) + 1)

    def segments(indicator):
        values, lengths, _, _ = _runs(indicator.astype(np.int8), axis, edge=-1)
        ls = lengths[values == 1]
        counts = np.bincount(ls, minlength=r[-1] + 1).astype(np.float64)
        # number of r-segments = sum_l count(l) * max(l - r + 1, 0)
        ell = np.arange(counts.size)
        return np.array([np.sum(counts[k:] * (ell[k:] - k + 1)) for k in r])

    num = segments((b == phase) & m)
    den = segments(m)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def ks_test(a, b) -> tuple[float, float]:
    """Two-sample Kolmogorov-Smirnov statistic and its p-value (scipy's ``ks_2samp``) between two sets of
    values, NaN dropped: the p-value says whether a distance is more than the two samples' sizes explain
    (with a scan of 100 whole grains, two samples of one material differ by about 0.09 on average).

    Parameters
    ----------
    a, b : array-like
        The two sets of values.

    Returns
    -------
    statistic, pvalue : float
    """
    from scipy.stats import ks_2samp

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan")
    r = ks_2samp(a, b)
    return float(r.statistic), float(r.pvalue)


def ks_distance(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov statistic between two sets of values (NaN dropped).

    Parameters
    ----------
    a, b : array-like
        The two sets of values.

    Returns
    -------
    float
    """
    return ks_test(a, b)[0]


def s2_max_abs_error(a, b, *, max_lag: int, mask_a=None, mask_b=None, phase: bool = True) -> float:
    """Largest |S2_a(r) - S2_b(r)| over every axis and lags 0 .. max_lag.

    Parameters
    ----------
    a, b : ndarray of bool
        The two images' solid phase.
    max_lag : int
        The longest lag, voxels.
    mask_a, mask_b : ndarray of bool, optional
        Each image's region: pairs with an end outside are not counted.
    phase : bool
        True for the solid's S2, False for the void's.

    Returns
    -------
    float
    """
    worst = 0.0
    for axis in range(np.ndim(a)):
        sa = two_point(a, axis=axis, max_lag=max_lag, mask=mask_a, phase=phase)
        sb = two_point(b, axis=axis, max_lag=max_lag, mask=mask_b, phase=phase)
        k = min(len(sa), len(sb))
        worst = max(worst, float(np.nanmax(np.abs(sa[:k] - sb[:k]))))
    return worst


def ks_between_halves(table, names, *, rows=None) -> dict:
    """KS distance between the grains of the two halves of a sample, per descriptor: the scan's own
    spread, the scale against which a generated pack's KS distance is read.

    The grains are split at the median centroid along each axis in turn; the value is the mean over
    the axes.

    Parameters
    ----------
    table : GrainTable
        The per-grain shape table.
    names : sequence of str
        The descriptors.
    rows : ndarray of bool, optional
        The grains used (the distribution grains).

    Returns
    -------
    dict
        Descriptor -> KS distance.
    """
    t = table if rows is None else table.select(rows)
    axes = [k for k in ("centroid_z", "centroid_y", "centroid_x") if k in t]
    out = {}
    for name in names:
        vals = []
        for ax in axes:
            c = np.asarray(t[ax], float)
            low = c < np.median(c)
            vals.append(ks_distance(np.asarray(t[name])[low], np.asarray(t[name])[~low]))
        out[name] = float(np.nanmean(vals)) if vals else float("nan")
    return out


def shape_ks_tests(sample, table, inner) -> dict:
    """(KS distance, p-value) of each shape descriptor between a pack's grains (rows of ``table`` where
    ``inner``, those away from the wall) and the scan's distribution grains.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    table : GrainTable
        The pack's grains.
    inner : ndarray of bool
        Rows used.

    Returns
    -------
    dict
        Descriptor -> (distance, p-value).
    """
    return {name: ks_test(table[name][inner], sample.values(name)) for name in sample.shape_names}


def shape_ks(sample, table, inner) -> dict:
    """The KS distances of `shape_ks_tests`.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    table : GrainTable
        The per-grain shape table.
    inner : ndarray of bool
        The pack's grains counted (those away from the wall).

    Returns
    -------
    dict
    """
    return {name: d for name, (d, _) in shape_ks_tests(sample, table, inner).items()}


def pack_errors(sample, pack, *, progress: bool = False, table=None) -> dict:
    """A generated pack's error against its scan: porosity of both, the largest S2 difference over
    lags up to three median grain diameters, and the KS distance of each shape descriptor between
    the pack's grains away from the wall and the scan's distribution grains, with its p-value.

    Parameters
    ----------
    sample : grainforge.sample.Sample
        The scan's grains and their joint shape distribution.
    pack : grainforge.generate.Pack
        The generated pack.
    table : GrainTable, optional
        The pack's descriptors if already measured (`grainforge.descriptors.describe`).
    progress : bool
        A progress bar while measuring the pack's grains.

    Returns
    -------
    dict
        ``porosity``, ``scan_porosity``, ``s2_max_abs_error``, ``s2_max_lag``, ``ks``, ``ks_pvalue``.
    """
    from .descriptors import describe

    d_med = float(np.median(sample.values("equivalent_diameter")))
    max_lag = int(np.ceil(3 * d_med / min(sample.spacing)))
    s2 = s2_max_abs_error(
        sample.labels > 0, pack.labels > 0, max_lag=max_lag, mask_a=getattr(sample, "region", None), mask_b=pack.mask
    )
    if table is None:
        table = describe(pack.labels, spacing=pack.spacing, progress=progress)
    inner = ~pack.wall_cut[np.asarray(table["label"]) - 1]
    tests = shape_ks_tests(sample, table, inner)
    return {
        "porosity": pack.porosity,
        "scan_porosity": 1 - sample.solid_fraction,
        "s2_max_abs_error": s2,
        "s2_max_lag": max_lag,
        "ks": {k: v[0] for k, v in tests.items()},
        "ks_pvalue": {k: v[1] for k, v in tests.items()},
    }
