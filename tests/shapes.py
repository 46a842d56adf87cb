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
    out[pad : pad + sz, pad : pad + sy, pad : pad + sx] = True
    return out


def disc(r, *, pad=3):
    n = int(np.ceil(r)) + pad
    y, x = np.mgrid[-n : n + 1, -n : n + 1]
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
    return 2 * np.pi * c * c + 2 * np.pi * a * b / s * (
        ellipeinc(phi, m) * s * s + ellipkinc(phi, m) * np.cos(phi) ** 2
    )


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


def cylinder_scan(grey, *, radius=44.0, centre=(61.3, 58.7), ring=3.0, pad=12, seed=0):
    """A lab-CT-like scan made from a grey scan: padded (mirrored) by ``pad`` in y and x, everything
    farther than ``radius`` from ``centre`` (y, x) replaced by a dark noisy background, with a bright noisy
    ring (a container wall) ``ring`` voxels thick just outside. Returns (uint16 image, the padded grey
    scan without background, the true disk as a boolean (y, x) mask)."""
    g = np.asarray(grey, np.float64)
    rng = np.random.default_rng(seed)
    g = np.pad(g, [(0, 0)] * (g.ndim - 2) + [(pad, pad), (pad, pad)], mode="reflect")
    yy, xx = np.indices(g.shape[-2:])
    d = np.hypot(yy - centre[0], xx - centre[1])
    inside = d <= radius
    out = np.where(inside, g, 7000 + 600 * rng.standard_normal(g.shape))
    if ring:
        out = np.where((d > radius) & (d <= radius + ring), 47000 + 600 * rng.standard_normal(g.shape), out)
    return out.astype(np.uint16), g.astype(np.uint16), inside


def three_phase_scan(solid, *, seed=3, grain=32000.0, matrix=24000.0, pore=5000.0, noise=1500.0, gap=1):
    """Grains (``solid``) at one grey level, a matrix filling the space between them at another, and pores
    (smooth random blobs in the matrix, at least ``gap`` voxels from any grain; about 17 % of the volume
    with ``gap`` 1) at a third, with Gaussian noise."""
    from scipy import ndimage as ndi

    rng = np.random.default_rng(seed)
    pores = ndi.gaussian_filter(rng.standard_normal(solid.shape), 2.5) > -0.02
    pores &= ~ndi.binary_dilation(solid, iterations=gap)
    g = np.where(solid, grain, np.where(pores, pore, matrix)) + noise * rng.standard_normal(solid.shape)
    return np.clip(g, 0, 65535).astype(np.uint16)


def bumpy_grain(seed=0, faces=250):
    """An irregular grain: an icosphere with six random low-order bumps, stretched 1.3 : 1 : 0.75."""
    import trimesh

    m = trimesh.creation.icosphere(3)
    v = np.asarray(m.vertices)
    rng = np.random.default_rng(seed)
    d = np.ones(len(v))
    for _ in range(6):
        k = rng.normal(size=3)
        d += 0.12 * np.cos(3 * v @ (k / np.linalg.norm(k)) + rng.uniform(0, 2 * np.pi))
    return trimesh.Trimesh(v * d[:, None] * [1.3, 1.0, 0.75], m.faces).simplify_quadric_decimation(face_count=faces)
