"""The pattern search: the training image's transforms and spectra, the masked SSD of a window against every
place of the training image by FFT, coarse-to-fine."""

from __future__ import annotations

import itertools

import numpy as np
from scipy import fft

from ..errors import InputError

__all__ = ["transforms", "window_clear", "ssd_brute_force"]


# ----------------------------------------------------------------------------------------------
# the training image, its transforms and their spectra
# ----------------------------------------------------------------------------------------------
def transforms(ndim: int, symmetry: str):
    """Functions (label array -> label array) for the symmetry option.

    ``"none"``: the image itself. ``"flips"``: every combination of axis flips (4 in 2D, 8 in 3D).
    ``"rotations"``: the flips, each also turned 90 degrees in the last two axes (the (y, x) plane),
    which keeps the first axis (gravity, in a deposited sample) where it is.

    Parameters
    ----------
    ndim : int
        The image's dimension, 2 or 3.
    symmetry : {"none", "flips", "rotations"}
        The training image's transforms used: none, its flips, or its flips and axis swaps.

    Returns
    -------
    list of callable
    """
    if symmetry not in ("none", "flips", "rotations"):
        raise InputError(f"symmetry must be 'none', 'flips' or 'rotations', got {symmetry!r}")
    if symmetry == "none":
        return [lambda a: a]
    out = []
    for bits in range(2**ndim):
        axes = tuple(ax for ax in range(ndim) if bits >> ax & 1)
        out.append(lambda a, axes=axes: np.flip(a, axes) if axes else a)
        if symmetry == "rotations":
            out.append(lambda a, axes=axes: np.rot90(np.flip(a, axes) if axes else a, 1, axes=(-2, -1)))
    return out


def block_mean(a: np.ndarray, f: int) -> np.ndarray:
    """Mean over f^d blocks (the array is cropped to a multiple of f)."""
    if f == 1:
        return a.astype(np.float64)
    shape = tuple(s // f for s in a.shape)
    crop = a[tuple(slice(0, s * f) for s in shape)].astype(np.float64)
    new = []
    for s in shape:
        new += [s, f]
    return crop.reshape(new).mean(axis=tuple(range(1, 2 * a.ndim, 2)))


def window_clear(outside: np.ndarray, window) -> np.ndarray:
    """Boolean per window origin (shape: image - window + 1): True where the window holds no ``outside``
    voxel. A summed-area table, exact in integers.

    Parameters
    ----------
    outside : ndarray of bool
        True outside the training image's region.
    window : sequence of int
        The window's shape.

    Returns
    -------
    ndarray of bool
    """
    window = tuple(int(w) for w in window)
    c = np.pad(np.asarray(outside, np.int64), [(1, 0)] * outside.ndim)
    for ax in range(outside.ndim):
        np.cumsum(c, axis=ax, out=c)
    valid = tuple(n - w + 1 for n, w in zip(outside.shape, window))
    total = np.zeros(valid, np.int64)

    for corner in itertools.product((0, 1), repeat=outside.ndim):
        sl = tuple(slice(w, w + v) if b else slice(0, v) for b, w, v in zip(corner, window, valid))
        total += (-1) ** (outside.ndim - sum(corner)) * c[sl]
    return total == 0


def coarse_ok(clear: np.ndarray, factor: int, valid) -> np.ndarray:
    """Coarse origins (shape ``valid``) with at least one clear full-resolution origin among the
    ``factor``^d it is re-ranked over (`coarse_candidates` then the re-rank)."""
    lim = np.asarray(clear.shape) - 1
    ok = np.zeros(valid, bool)
    grids = np.indices(valid)
    for off in np.ndindex(*([factor] * clear.ndim)):
        idx = tuple(np.minimum(g * factor + o, m) for g, o, m in zip(grids, off, lim))
        ok |= clear[idx]
    return ok


class SearchLevel:
    """One search level of one training-image transform: its spectra and the valid window origins
    (``ok``: the origins whose windows lie inside the sample's region, None for all)."""

    def __init__(self, ti: np.ndarray, template: tuple[int, ...], ok: np.ndarray | None = None):
        self.shape = ti.shape
        self.template = template
        self.valid = tuple(s - t + 1 for s, t in zip(ti.shape, template))
        if min(self.valid) < 1:
            raise InputError(f"template {template} is larger than the training image {ti.shape}")
        self.size = tuple(fft.next_fast_len(s, real=True) for s in ti.shape)
        self.f_ti = fft.rfftn(ti, s=self.size)
        self.f_ti2 = fft.rfftn(ti * ti, s=self.size)
        self.ok = ok

    def for_template(self, template: tuple[int, ...], ok: np.ndarray | None = None) -> "SearchLevel":
        """The same training image's level for another window size (the spectra are shared, not recomputed)."""
        from copy import copy

        other = copy(self)
        other.template = template
        other.valid = tuple(s - t + 1 for s, t in zip(self.shape, template))
        if min(other.valid) < 1:
            raise InputError(f"template {template} is larger than the training image {self.shape}")
        other.ok = ok
        return other

    def ssd(self, weight: np.ndarray, data: np.ndarray) -> np.ndarray:
        """Masked SSD sum_x w(x) (TI(u + x) - D(x))^2 for every valid origin u, never negative.

        The two cross-correlations (TI^2 with w, TI with w D) are combined in the frequency domain, so one
        inverse transform serves both."""
        fw = fft.rfftn(weight, s=self.size)
        fwd = fft.rfftn(weight * data, s=self.size)
        c = fft.irfftn(self.f_ti2 * np.conj(fw) - 2.0 * (self.f_ti * np.conj(fwd)), s=self.size)
        out = c[tuple(slice(0, v) for v in self.valid)]
        out += float(np.sum(weight * data * data))
        out = np.maximum(out, 0.0)
        if self.ok is not None:
            out[~self.ok] = np.inf  # windows reaching outside the sample's region are never candidates
        return out


def coarse_candidates(levels, weight, data, factor, n_cand):
    """The ``n_cand`` best (ssd, transform, coarse origin) over every transform's coarse level, best first:
    the masked SSD of the block-mean weights and data (weights summed over each block)."""
    wc = block_mean(weight, factor) * factor**weight.ndim
    dc = np.divide(block_mean(weight * data, factor) * factor**weight.ndim, wc, out=np.zeros_like(wc), where=wc > 0)
    cands = []
    for j, lev in enumerate(levels):
        s = lev.ssd(wc, dc).ravel()
        take = min(n_cand, s.size)
        for b in np.argpartition(s, take - 1)[:take]:
            cands.append((s[b], j, np.unravel_index(b, lev.valid)))
    cands.sort(key=lambda c: (c[0], c[1], c[2]))
    return cands[:n_cand]


def ssd_brute_force(ti: np.ndarray, weight: np.ndarray, data: np.ndarray) -> np.ndarray:
    """The masked SSD by direct summation: the reference `SearchLevel.ssd` is tested against.

    Parameters
    ----------
    ti : ndarray
        The training image (solid indicator).
    weight, data : ndarray
        The window's weights and data.

    Returns
    -------
    ndarray
        The SSD per window origin.
    """
    t = weight.shape
    valid = tuple(s - k + 1 for s, k in zip(ti.shape, t))
    out = np.empty(valid)
    for u in np.ndindex(*valid):
        win = ti[tuple(slice(a, a + k) for a, k in zip(u, t))].astype(float)
        out[u] = np.sum(weight * (win - data) ** 2)
    return out


def training_labels(training):
    labels = getattr(training, "labels", training)
    labels = np.asarray(labels)
    if labels.dtype == bool or not np.issubdtype(labels.dtype, np.integer):
        raise InputError(f"training image must be integer grain labels (0 void), got dtype {labels.dtype}")
    if labels.ndim not in (2, 3):
        raise InputError(f"training image must be 2D or 3D, got {labels.ndim}D")
    if not (labels > 0).any():
        raise InputError("training image has no grain (every voxel is 0)")
    if (labels > 0).all():
        raise InputError("training image has no void: patches cannot be matched on the pore space")
    return labels
