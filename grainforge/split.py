"""Splitting touching grains: a marker watershed on the distance transform, seeded from the grains' cores.

A distance-transform maximum seeds its own grain only when it stands at least ``h`` voxels above the saddle
to its neighbours (h-maxima, `h_maxima`); with a grey scan the seeds come from the grains' cores (the grain
voxels clearly brighter than the threshold, `grain_cores`), which the darker partial-volume line of a
contact parts however wide the contact. ``h`` and ``sigma`` scale with the grains' half-width
(`split_scale`). Watershed regions smaller than the speck size are merged into the neighbour they share
most faces with, so no grain is smaller than ``min_size``; images above `BLOCK_VOXELS` are split block by
block.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError

__all__ = [
    "h_maxima",
    "split_grains",
    "grain_cores",
    "split_scale",
    "reopen_shared_holes",
    "H_PER_WIDTH",
    "SIGMA_PER_WIDTH",
    "CORE_LEVEL",
]


def reopen_shared_holes(labels: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """Give back to the pores each filled hole that the split shared among several grains.

    `clean` fills every pore the solid encloses, so a pore inside a grain does not split it; but a pore
    enclosed by a ring of touching grains (common in 2D, where pores rarely connect) is pore space, and the
    watershed shares it among the grains around it. A hole whose voxels went to two or more grains is made
    pore again; a hole inside one grain stays filled.

    Parameters
    ----------
    labels : ndarray of int
        The split grains (modified in place).
    holes : ndarray of bool
        The voxels filling added.

    Returns
    -------
    ndarray of int, ``labels``.
    """
    hole_lab, n = ndi.label(holes)
    if not n:
        return labels
    at = hole_lab > 0
    pairs = np.unique(np.stack([hole_lab[at], labels[at]]), axis=1)
    pairs = pairs[:, pairs[1] > 0]
    owners = np.bincount(pairs[0], minlength=n + 1)
    shared = owners >= 2
    labels[shared[hole_lab] & at] = 0
    return labels


def _merge_small(labels: np.ndarray, min_size: int) -> np.ndarray:
    """Merge regions smaller than ``min_size`` into the neighbour sharing most faces; drop isolated ones.

    Smallest first (its neighbour may itself be small), each region worked on inside its bounding box, the
    sizes and boxes kept up to date as regions merge: the cost is the small regions' boxes, not the image
    per region."""
    import heapq

    struct = ndi.generate_binary_structure(labels.ndim, 1)
    sizes = np.bincount(labels.ravel()).astype(np.int64)
    objs = ndi.find_objects(labels)
    boxes = {i + 1: [[sl.start, sl.stop] for sl in o] for i, o in enumerate(objs) if o is not None}
    heap = [(int(sizes[i]), i) for i in boxes if sizes[i] < min_size]
    heapq.heapify(heap)
    while heap:
        size, i = heapq.heappop(heap)
        if sizes[i] != size or size == 0:
            continue  # stale: the region grew or was merged away
        box = boxes[i]
        sl = tuple(slice(max(a - 1, 0), min(b + 1, n)) for (a, b), n in zip(box, labels.shape))
        crop = labels[sl]  # a view: writing it writes the labels
        region = crop == i
        ring = ndi.binary_dilation(region, struct) & ~region
        neigh = crop[ring]
        neigh = neigh[neigh > 0]
        target = int(np.bincount(neigh).argmax()) if neigh.size else 0
        crop[region] = target
        if target:
            sizes[target] += sizes[i]
            boxes[target] = [[min(a, c), max(b, d)] for (a, b), (c, d) in zip(boxes[target], box)]
            if sizes[target] < min_size:
                heapq.heappush(heap, (int(sizes[target]), target))
        sizes[i] = 0
    return labels


def h_maxima(image: np.ndarray, h: float) -> np.ndarray:
    """The h-maxima of a float64 image, full connectivity: ``skimage.morphology.h_maxima(image, h)``,
    voxel for voxel (tested), in a fraction of its time (``benchmarks/generate.py --parts split``).

    skimage computes it as a grey reconstruction by dilation of ``image - h`` under ``image`` over the
    whole image (a sort of every voxel and several copies). A voxel x is an
    h-maximum when no voxel reachable from it through voxels above
    ``image[x] - h`` rises above it; only voxels that no neighbour rises above can be, so each of those
    floods its neighbourhood above that level and stops at the first voxel higher than itself. The
    comparisons are skimage's own floating-point expressions (its ``image - h - resolution``), so the
    result is the same voxel for voxel, not only up to rounding. Other dtypes go to skimage.

    Parameters
    ----------
    image : ndarray of float64
        The image whose maxima are sought (the smoothed distance transform of the grain phase).
    h : float
        The depth a maximum must stand above its surroundings.

    Returns
    -------
    ndarray of uint8, 1 on the h-maxima (as skimage).
    """
    from skimage.morphology import h_maxima as sk_h_maxima

    image = np.asarray(image)
    if image.dtype != np.float64 or image.ndim not in (2, 3) or image.size == 0:
        return sk_h_maxima(image, h)
    if h == 0:
        raise InputError("h = 0 is ambiguous: every local maximum is an h-maximum")
    if h > np.ptp(image):
        return np.zeros(image.shape, np.uint8)
    f = np.ascontiguousarray(image)
    shifted = f - h - 2 * np.finfo(f.dtype).resolution * np.abs(f)  # skimage's shifted image, its rounding
    # a voxel that a neighbour (or itself) rises above reconstructs higher than image - h: not a maximum
    cand = np.flatnonzero((f - ndi.maximum_filter(shifted, size=3, mode="nearest")) >= h)
    out = np.zeros(f.size, np.uint8)
    shape = (1,) * (3 - f.ndim) + f.shape
    from .kernels import h_maxima_flood

    h_maxima_flood()(f.ravel(), shifted.ravel(), cand.astype(np.int64), float(h), shape, out)
    return out.reshape(f.shape)


def split_grains(
    binary: np.ndarray,
    *,
    h: float = 0.5,
    sigma: float = 1.0,
    min_size: int = 32,
    block: int | None = None,
    core: np.ndarray | None = None,
    grey: np.ndarray | None = None,
) -> np.ndarray:
    """Split touching grains by a marker watershed on the distance transform.

    Without ``core``: seeds are the h-maxima of the grain phase's (smoothed) distance transform, and the
    watershed of its negative grows them. With ``core`` (`grain_cores`: the grain voxels clearly brighter
    than the threshold, which the darker partial-volume line of a contact parts): seeds are the h-maxima of
    the core's distance transform, the core is flooded first on its distance transform, then the rest of
    the grain phase from the brightest voxels down (``grey``), so touching grains part where their contact
    is darkest, however wide the contact (long grains side by side).

    Parameters
    ----------
    binary : ndarray of bool
        The solid phase, True for grain.
    h : float
        Minimum height (voxels) of a distance-transform maximum over its surroundings to seed a grain:
        lower splits more (towards over-segmentation), higher merges more (under-segmentation).
    sigma : float
        Gaussian smoothing of the distance transform before seeding, in voxels (0 for none).
    min_size : int
        Regions with fewer voxels are merged into their largest-contact neighbour.
    block : int, optional
        Work in blocks of this many voxels a side (`_split_blockwise`); by default images over
        ``BLOCK_VOXELS`` voxels are, in blocks of ``BLOCK``.
    core : ndarray of bool, optional
        The grains' cores (within ``binary``).
    grey : ndarray, optional
        The grey values the rest of the grain phase is flooded on, with ``core``.

    Returns
    -------
    labels : ndarray of int32, 0 for void and 1..n for grains, numbered in raster order.
    """
    from skimage.segmentation import relabel_sequential

    if h <= 0 or not np.isfinite(h):
        raise InputError(f"h must be finite and positive, got {h!r}")
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"sigma (the distance transform's smoothing, voxels) must be 0 or more, got {sigma!r}")
    if (core is None) != (grey is None):
        raise InputError("split_grains: give core and grey together")
    if block is None and binary.size > BLOCK_VOXELS:
        block = BLOCK
    if block:
        return _split_blockwise(binary, h=h, sigma=sigma, min_size=min_size, block=int(block), core=core, grey=grey)
    relief, seeds = _relief_and_seeds(binary, h, sigma, core, grey)
    labels = _flood(relief, seeds, binary)
    labels = _merge_small(labels, min_size)
    labels, _, _ = relabel_sequential(labels)
    return labels.astype(np.int32)


def _relief_and_seeds(binary, h, sigma, core, grey, span=None, depth=None):
    """The relief a watershed floods (float32) and its seeds (bool), for `split_grains`: ``span`` the grain
    phase's grey range (`_grey_range`; of ``binary`` when not given), ``depth`` the distance transform of
    the seeds' source when already computed."""
    if core is not None and not core.any():
        # no core (a grain phase as dim as its threshold): the distance transform alone
        core = grey = depth = None
    source = binary if core is None else core
    edt = ndi.distance_transform_edt(source) if depth is None else depth
    if sigma:
        edt = ndi.gaussian_filter(edt, sigma)
    seeds = h_maxima(edt, h).astype(bool) & source
    if core is None:
        return (-edt).astype(np.float32), seeds
    # the core first (relief <= 0, deepest at the core's centre), then the rest from its brightest voxel down
    band = _band(grey, *(span if span is not None else _grey_range(grey, binary)))
    return np.where(core, -edt, band).astype(np.float32), seeds


def _grey_range(grey, binary) -> tuple[float, float]:
    """The brightest and darkest grey value of the grain phase."""
    inside = np.asarray(grey, np.float64)[binary]
    return (float(inside.max()), float(inside.min())) if inside.size else (1.0, 1.0)


def _band(grey, hi: float, lo: float) -> np.ndarray:
    """1 at the grain phase's brightest voxel (``hi``) to 2 at its darkest (``lo``), float64 (any grey
    range), for the flood."""
    g = np.asarray(grey, np.float64)
    if not hi > lo:
        return np.ones(g.shape)
    return np.clip(1.0 + (hi / 2 - g / 2) / (hi / 2 - lo / 2), 1.0, 2.0)


def _flood(relief, seeds, mask):
    from skimage.segmentation import watershed

    markers, _ = ndi.label(seeds)
    return watershed(relief, markers, mask=mask).astype(np.int32)


#: `grain_cores`: a core voxel's grey value lies this share of the way from the threshold to the grain
#: phase's median (a contact's partial-volume line lies below it)
CORE_LEVEL = 0.8
#: `split_scale`: h and sigma per voxel of the grains' half-width
H_PER_WIDTH, SIGMA_PER_WIDTH = 0.1, 0.2


def grain_cores(grey: np.ndarray, binary: np.ndarray, ts, grain_phase: int, width: float = 5.0) -> np.ndarray:
    """The grain phase's voxels clearly inside its grey range: `CORE_LEVEL` of the way from each threshold
    that bounds the phase to the phase's median, opened by the unit cross once per 5 voxels of the grains'
    half-width (noise on the core's edge would seed grains of its own) and with holes filled.

    Parameters
    ----------
    grey : ndarray
        The (denoised, flattened) scan.
    binary : ndarray of bool
        The grain phase.
    ts : list of float
        The thresholds between the phases.
    grain_phase : int
        Which phase is grain, 0 the darkest.
    width : float
        The grains' half-width, voxels (`split_scale`).

    Returns
    -------
    ndarray of bool
    """
    g = np.asarray(grey)
    med = float(np.median(g[binary])) if binary.any() else 0.0
    core = binary.copy()
    if grain_phase > 0:
        t = ts[grain_phase - 1]
        core &= g > t + CORE_LEVEL * (med - t)
    if grain_phase < len(ts):
        t = ts[grain_phase]
        core &= g < t - CORE_LEVEL * (t - med)
    core = ndi.binary_opening(core, ndi.generate_binary_structure(g.ndim, 1), iterations=max(1, round(width / 5)))
    return ndi.binary_fill_holes(core) & binary


def split_scale(binary: np.ndarray) -> float:
    """The grains' typical half-width, voxels: the median over the seeds of a split, each connected seed
    once at its largest distance-transform value (local maxima of the distance to the pores: a grain's
    half-width however long the grain, and seeds a split adds along a long grain sit at it too). The
    split's h and sigma follow the estimate (`H_PER_WIDTH`, `SIGMA_PER_WIDTH`) from a half-width of 5
    voxels until it changes by less
    than 5 % (at most three splits: seeds at too small an h sit lower than a grain's half-width).

    Parameters
    ----------
    binary : ndarray of bool
        The solid phase, True for grain.

    Returns
    -------
    float
    """
    edt = ndi.distance_transform_edt(binary)
    width = 5.0  # h = 0.5, sigma = 1 voxel: the fixed values the first estimate is made at
    for _ in range(3):
        seeds, n = ndi.label(h_maxima(ndi.gaussian_filter(edt, SIGMA_PER_WIDTH * width), H_PER_WIDTH * width) & binary)
        if not n:
            break
        new = float(np.median(ndi.maximum(edt, seeds, np.arange(1, n + 1))))
        if abs(new - width) < 0.05 * width:
            return new
        width = new
    return width


#: images above this many voxels are split block by block (`split_grains`)
BLOCK_VOXELS = 2**24
BLOCK = 128
#: the margin each block reads around its core, voxels: grains and their catchment basins are smaller
MARGIN = 24


def _blocks(shape, block):
    """The core slices of a grid of blocks."""
    import itertools

    for corner in itertools.product(*[range(0, n, block) for n in shape]):
        yield tuple(slice(c, min(c + block, n)) for c, n in zip(corner, shape))


def _around(core, margin, shape):
    """The slices that read ``core`` with ``margin`` voxels around it, and the core within them."""
    read = tuple(slice(max(c.start - margin, 0), min(c.stop + margin, n)) for c, n in zip(core, shape))
    inner = tuple(slice(c.start - r.start, c.stop - r.start) for c, r in zip(core, read))
    return read, inner


def _split_blockwise(binary, *, h, sigma, min_size, block, core=None, grey=None):
    """`split_grains` in overlapping blocks, for images too large for whole-image h-maxima (skimage's
    reconstruction holds several float64 and int64 copies of the image): the relief and seeds of each
    block with a margin of `MARGIN` voxels (a block whose distances reach the margin is redone with a wider
    one, so the distance transform is exact), the seeds labelled once over the whole image, then the
    watershed of each block from those global seeds, so a grain that crosses blocks keeps one label. Peak
    memory is the image's labels and its float32 relief plus one block's working set, against about 40
    bytes per voxel for the whole-image path."""
    from skimage.segmentation import relabel_sequential, watershed

    binary = np.asarray(binary, bool)
    source = binary if core is None else np.asarray(core, bool)
    relief = np.zeros(binary.shape, np.float32)
    seeds = np.zeros(binary.shape, bool)
    span = None if core is None else _grey_range(grey, binary)  # the whole image's, so blocks agree
    for core_sl in _blocks(binary.shape, block):
        margin = MARGIN
        while True:
            read, inner = _around(core_sl, margin, binary.shape)
            depth = ndi.distance_transform_edt(source[read])
            whole = all(r.start == 0 and r.stop == n for r, n in zip(read, binary.shape))
            if whole or depth[inner].max(initial=0) + 4 * sigma + 2 < margin:
                break
            margin *= 2  # a distance as deep as the margin may come from beyond it
        r, sd = _relief_and_seeds(
            binary[read],
            h,
            sigma,
            None if core is None else source[read],
            None if grey is None else grey[read],
            span,
            depth,
        )
        if core is not None and not source[read].any():
            r = _band(grey[read], *span)  # a block without core is flooded on the grey, as its neighbours' rims
        relief[core_sl] = r[inner]
        seeds[core_sl] = sd[inner]
    markers, _ = ndi.label(seeds)
    del seeds
    markers = markers.astype(np.int32)
    labels = np.zeros(binary.shape, np.int32)
    for core_sl in _blocks(binary.shape, block):
        read, inner = _around(core_sl, MARGIN, binary.shape)
        ws = watershed(relief[read], markers[read], mask=binary[read])
        labels[core_sl] = ws[inner]
    del markers, relief
    labels = _merge_small(labels, min_size)
    labels, _, _ = relabel_sequential(labels)
    return labels.astype(np.int32)
