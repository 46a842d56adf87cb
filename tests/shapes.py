"""Voxelised test shapes with known geometry (helpers for the tests, not fixtures)."""

from __future__ import annotations

import numpy as np


def ellipsoid(a, b, c, *, spacing=(1.0, 1.0, 1.0), rotation=None, pad=3):
    """Voxels whose centres lie inside the ellipsoid of semi-axes (a, b, c) along (z, y, x), in physical units."""
    sp = np.asarray(spacing, float)
    r = max(a, b, c)
    n = np.ceil(r / sp).astype(int) + pad
    zz, yy, xx = np.meshgrid(*(np.arange(-k, k + 1) * s for k, s in zip(n, sp)), indexing="ij")
    pts = np.stack([zz, yy, xx], axis=-1)
    if rotation is not None:
        pts = pts @ np.asarray(rotation)  # rows of rotation: the axes in (z, y, x)
    return (pts[..., 0] / a) ** 2 + (pts[..., 1] / b) ** 2 + (pts[..., 2] / c) ** 2 <= 1.0


def ball(r, *, spacing=(1.0, 1.0, 1.0)):
    return ellipsoid(r, r, r, spacing=spacing)


def box(sz, sy, sx, *, pad=3):
    out = np.zeros((sz + 2 * pad, sy + 2 * pad, sx + 2 * pad), bool)
    out[pad:pad + sz, pad:pad + sy, pad:pad + sx] = True
    return out


def disc(r, *, pad=3):
    n = int(np.ceil(r)) + pad
    y, x = np.mgrid[-n:n + 1, -n:n + 1]
    return x**2 + y**2 <= r * r


def ellipsoid_area(a, b, c):
    """Surface area of an ellipsoid, Knud Thomsen's formula (relative error below 1.1 %)."""
    p = 1.6075
    return 4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)


def ellipsoid_area_exact(a, b, c):
    """Exact surface area of an ellipsoid (Legendre's form with incomplete elliptic integrals)."""
    from scipy.special import ellipeinc, ellipkinc

    a, b, c = sorted((a, b, c), reverse=True)
    if a == c:
        return 4 * np.pi * a * a
    phi = np.arccos(c / a)
    m = (a * a * (b * b - c * c)) / (b * b * (a * a - c * c))
    s = np.sin(phi)
    return 2 * np.pi * c * c + 2 * np.pi * a * b / s * (ellipeinc(phi, m) * s * s + ellipkinc(phi, m) * np.cos(phi) ** 2)


def adjusted_rand_index(a, b) -> float:
    """Adjusted Rand index of two labellings of the same voxels (Hubert and Arabie, 1985): 1 for the same
    partition, about 0 for unrelated ones. Written out here so a test does not need scikit-learn."""
    a = np.asarray(a).ravel()
    b = np.asarray(b).ravel()
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    pairs = ia.astype(np.int64) * (ib.max() + 1) + ib
    nij = np.unique(pairs, return_counts=True)[1].astype(float)
    ai = np.bincount(ia).astype(float)
    bj = np.bincount(ib).astype(float)

    def c2(x):
        return x * (x - 1) / 2

    n = float(a.size)
    index, sa, sb = c2(nij).sum(), c2(ai).sum(), c2(bj).sum()
    expected = sa * sb / c2(n)
    top = 0.5 * (sa + sb)
    return float((index - expected) / (top - expected)) if top != expected else 1.0
