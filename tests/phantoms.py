"""Scans made to look like lab CT of granular material in a tube, with their true labels kept.

`tube_scan` places grains (ellipsoids, or ellipses in 2D, of a chosen aspect ratio and random orientation)
in a cylinder along axis 0 by random sequential addition, grows every grain into the free space around it
so that neighbours touch over a face (as grains of a poured pack do), and renders the grey scan on a grid
twice as fine, averaged down (partial volume at every boundary). Around the sample stands a container wall
of its own grey level (a ring with a thin dark gap inside it), outside it a dark background; then a
smooth intensity trend (radial, darker or brighter toward the rim, and along axis 0), blur and noise.
The true labels, the true inside of the wall and the grey levels come back with the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi


@dataclass
class Phantom:
    """A phantom scan and its truth.

    Attributes
    ----------
    image : ndarray of uint16
    labels : ndarray of int32
        True grain labels (0 pore and outside).
    inside : ndarray of bool
        The true sample region: the inside of the wall's inner edge.
    radius : float
        The wall's inner radius, voxels.
    centre : tuple of float
        The tube's axis (y, x), voxels.
    levels : dict
        Grey levels of grain, pore, wall, background.
    aspect : float
    """

    image: np.ndarray
    labels: np.ndarray
    inside: np.ndarray
    radius: float
    centre: tuple
    levels: dict
    aspect: float

    @property
    def solid_fraction(self) -> float:
        return float(np.count_nonzero(self.labels[self.inside]) / np.count_nonzero(self.inside))


def _rotation(rng, ndim):
    if ndim == 2:
        t = rng.uniform(0, np.pi)
        return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.diag(r))


def _grain_mask(lo, hi, c, rot, a):
    grid = np.stack(np.meshgrid(*[np.arange(a0, b0) for a0, b0 in zip(lo, hi)], indexing="ij"), -1) - c
    return (((grid @ rot) / a) ** 2).sum(-1) <= 1.0


def _place(shape, centre, radius, semi, aspect, fill, rng, ndim):
    """Non-overlapping ellipsoids (semi-axes ``semi * (aspect, 1, 1)``, sizes within 20 %) inside the
    cylinder, by random sequential addition until ``fill`` of the inside is solid or tries run out.
    Returns the labels and each grain's (centre, rotation, semi-axes)."""
    labels = np.zeros(shape, np.int32)
    inside = _disk(shape, centre, radius)
    target = fill * inside.sum()
    solid = 0
    grains = []
    axes = np.array([aspect, 1.0, 1.0][:ndim]) * semi
    for _ in range(30000 if ndim == 2 else 15000):
        if solid >= target:
            break
        a = axes * rng.uniform(0.8, 1.2)
        rr = (radius - semi) * np.sqrt(rng.uniform())
        t = rng.uniform(0, 2 * np.pi)
        c = [centre[0] + rr * np.sin(t), centre[1] + rr * np.cos(t)]
        if ndim == 3:
            c = [rng.uniform(0, shape[0]), *c]
        c = np.array(c)
        if labels[tuple(np.clip(np.rint(c).astype(int), 0, np.array(shape) - 1))]:
            continue  # the centre is taken: most tries end here, cheaply
        rot = _rotation(rng, ndim)
        reach = int(np.ceil(a.max())) + 2
        lo = np.maximum(np.floor(c - reach).astype(int), 0)
        hi = np.minimum(np.ceil(c + reach).astype(int) + 1, shape)
        body = _grain_mask(lo, hi, c, rot, a)
        sl = tuple(slice(a0, b0) for a0, b0 in zip(lo, hi))
        # a voxel of free space around it, and inside the tube
        if not body.any() or (labels[sl][ndi.binary_dilation(body)] > 0).any() or not inside[sl][body].all():
            continue
        grains.append((c, rot, a))
        labels[sl][body] = len(grains)
        solid += int(body.sum())
    return labels, grains


def _disk(shape, centre, radius):
    yy, xx = np.indices(shape[-2:])
    d = (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius**2
    return np.broadcast_to(d, shape).copy()


def tube_scan(
    *,
    ndim: int = 2,
    size: int = 240,
    height: int = 48,
    semi: float = 5.0,
    aspect: float = 3.0,
    fill: float = 0.35,
    grow: float = 1.5,
    wall: float = 6.0,
    wall_grey: str = "between",
    trend: float = 0.2,
    axial: float = 0.0,
    noise: float = 0.04,
    blur: float = 0.8,
    contact: bool = True,
    matrix: float | None = None,
    grain_grey: float = 30000.0,
    seed: int = 0,
) -> Phantom:
    """A tube of grains, scanned.

    Parameters
    ----------
    ndim : int
        2 (a slice across the tube) or 3 (``height`` slices along the tube's axis, axis 0).
    size : int
        Cross-section, voxels a side.
    semi : float
        The grains' semi-minor axis, voxels (their width is twice this).
    aspect : float
        Length over width of the grains (1: spheres or disks).
    fill : float
        Solid fraction reached by the placement, before growth.
    grow : float
        Distance (voxels) every grain grows into free space after placement, so neighbours touch.
    wall : float
        Thickness of the container wall, voxels (0: none, the sample meets the background).
    wall_grey : {"between", "bright", "dark"}
        The wall's grey level: between pore and grain, above the grains, or below the pores (above the
        background).
    trend : float
        Radial intensity trend: the grey value at the wall's inner edge falls by this share of the grain
        grey value relative to the axis (negative: rises).
    axial : float
        A gradient along axis 0 (3D) or along the y axis (2D), as a share of the grain grey value end to end.
    noise : float
        Gaussian noise, as a share of the grain-pore contrast.
    blur : float
        Gaussian blur of the scan, voxels.
    contact : bool
        Draw a half-voxel line of pore grey where two grains touch (the partial volume of a contact); without
        it touching grains are one grey body.
    matrix : float, optional
        A third phase of this grey value filling the space between the grains (mortar around aggregates),
        with pores in it at the pore grey.
    grain_grey : float
        The grains' grey value (the pores' is 9000).
    seed : int

    Returns
    -------
    Phantom
    """
    rng = np.random.default_rng(seed)
    f = 2  # the fine grid's factor: partial volume
    shape = (size, size) if ndim == 2 else (height, size, size)
    fine = tuple(n * f for n in shape)
    centre = ((size - 1) / 2, (size - 1) / 2)
    fcentre = ((fine[-2] - 1) / 2, (fine[-1] - 1) / 2)
    r_in = 0.5 * size - wall - 8  # the wall's inner edge, voxels
    _, grains = _place(shape, centre, r_in, semi, aspect, fill, rng, ndim)
    labels_f = np.zeros(fine, np.int32)
    for i, (c, rot, a) in enumerate(grains, 1):  # each grain drawn again on the fine grid
        cf = f * c + (f - 1) / 2
        reach = int(np.ceil(f * a.max())) + 2
        lo = np.maximum(np.floor(cf - reach).astype(int), 0)
        hi = np.minimum(np.ceil(cf + reach).astype(int) + 1, fine)
        body = _grain_mask(lo, hi, cf, rot, f * a)
        labels_f[tuple(slice(a0, b0) for a0, b0 in zip(lo, hi))][body] = i
    if grow:
        from skimage.segmentation import expand_labels

        labels_f = expand_labels(labels_f, distance=f * grow)
    labels_f[~_disk(fine, fcentre, f * r_in)] = 0
    grain, pore, background = float(grain_grey), 9000.0, 3000.0
    wall_level = {"between": 20000.0, "bright": 42000.0, "dark": 6000.0}[wall_grey]
    yy, xx = np.indices(fine[-2:])
    d = np.hypot(yy - fcentre[0], xx - fcentre[1]) / f
    g = np.where(labels_f > 0, grain, pore)
    if matrix is not None:
        # a matrix (mortar) between the grains, holding pores: smooth random blobs, a voxel clear of grains
        blobs = (
            ndi.gaussian_filter(rng.standard_normal(fine), 3.0 * f)
            > 0.6 * ndi.gaussian_filter(rng.standard_normal(fine), 3.0 * f).std()
        )
        blobs &= ~ndi.binary_dilation(labels_f > 0, iterations=f)
        g = np.where(labels_f > 0, grain, np.where(blobs, pore, matrix))
    if contact:
        # where two grains touch, a line of one fine voxel (half a voxel) at the pore's grey: the contact's
        # partial volume, as between two real grains pressed together
        g = np.where((labels_f > 0) & (ndi.maximum_filter(labels_f, 3) > labels_f), pore, g)
    outside = np.broadcast_to(d > r_in, fine)
    g = np.where(outside, background, g)
    if wall:
        ring = (d > r_in) & (d <= r_in + wall)
        gap = (d > r_in + wall / 3) & (d <= r_in + wall / 3 + 1.0)  # a thin dark gap inside the wall
        g = np.where(np.broadcast_to(ring & ~gap, fine), wall_level, g)
        g = np.where(np.broadcast_to(gap, fine), background, g)
    # partial volume: average the fine grid down
    g = g.reshape([s for n in shape for s in (n, f)]).mean(axis=tuple(range(1, 2 * ndim, 2)))
    labels = labels_f[tuple(slice(f // 2, None, f) for _ in shape)]
    # the trend: multiplicative in the radius (to the inner edge) and along the axis
    yy, xx = np.indices(shape[-2:])
    rr = np.clip(np.hypot(yy - centre[0], xx - centre[1]) / r_in, 0, 1.0)
    factor = 1.0 - trend * rr**2
    factor = np.broadcast_to(factor, shape)
    if axial:
        along = np.linspace(-0.5, 0.5, shape[0])
        along = along[:, None, None] if ndim == 3 else along[:, None]
        factor = factor * (1.0 + axial * along)
    g = g * factor
    if blur:
        g = ndi.gaussian_filter(g, blur)
    g = g + noise * (grain - pore) * rng.standard_normal(shape)
    image = np.clip(g, 0, 65535).astype(np.uint16)
    inside = _disk(shape, centre, r_in)
    from skimage.segmentation import relabel_sequential

    labels = relabel_sequential(labels.astype(np.int32))[0]
    return Phantom(
        image,
        labels,
        inside,
        float(r_in),
        centre,
        {"grain": grain, "pore": pore, "wall": wall_level, "background": background},
        float(aspect),
    )


def match_scores(found: np.ndarray, truth: np.ndarray, region=None) -> dict:
    """How found labels match true ones: the share of true grains matched one to one (IoU at least 0.5),
    merged (true grains whose best match holds a larger share of another true grain too) and split (true
    grains of which no found grain holds half, but two or more hold a quarter each) counts.

    Parameters
    ----------
    found, truth : ndarray of int
    region : ndarray of bool, optional
        Only true grains wholly inside are scored.

    Returns
    -------
    dict with ``true``, ``found``, ``matched`` (share), ``merged``, ``split``.
    """
    t = truth.ravel().astype(np.int64)
    s = found.ravel().astype(np.int64)
    nt, ns = int(t.max()), int(s.max())
    pair = np.bincount(t * (ns + 1) + s, minlength=(nt + 1) * (ns + 1)).reshape(nt + 1, ns + 1)
    size_t = pair.sum(1)
    size_s = pair.sum(0)
    keep = np.arange(1, nt + 1)
    if region is not None:
        outside = np.unique(truth[~np.asarray(region, bool)])
        keep = np.setdiff1d(keep, outside)
    keep = keep[size_t[keep] > 0]
    inter = pair[keep][:, 1:]
    union = size_t[keep][:, None] + size_s[None, 1:] - inter
    iou = inter / np.maximum(union, 1)
    best = iou.max(1) if ns else np.zeros(len(keep))
    matched = float(np.mean(best >= 0.5)) if len(keep) else 0.0
    # merged: the found grain holding most of this true grain holds at least a quarter of another true one
    owner = inter.argmax(1) + 1 if ns else np.zeros(len(keep), int)
    share_of_true = pair[1:, :] / np.maximum(size_t[1:, None], 1)
    merged = 0
    split = 0
    for i, gi in enumerate(keep):
        o = owner[i]
        others = share_of_true[:, o].copy()
        others[gi - 1] = 0
        if best[i] < 0.5 and others.max() >= 0.25:
            merged += 1
        parts = pair[gi, 1:] / size_t[gi]
        if best[i] < 0.5 and parts.max() < 0.5 and np.count_nonzero(parts >= 0.25) >= 2:
            split += 1
    return {"true": int(len(keep)), "found": ns, "matched": matched, "merged": merged, "split": split}
