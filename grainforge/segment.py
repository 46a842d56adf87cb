"""Segment stage: grey or binary CT image -> binary solid phase -> one label per grain.

Pipeline: optional median denoising, a threshold (Otsu or given), filling of pores enclosed in the
solid, removal of specks, then a marker watershed on the Euclidean distance transform that splits
touching grains. One parameter, ``h``, trades over- against under-segmentation: a distance-transform
maximum seeds its own grain only when it stands at least ``h`` voxels above the saddle to its
neighbours. Watershed regions smaller than the speck size are merged into the neighbour they share
most faces with, so no grain is smaller than ``min_size``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError
from .io.images import Image, check_image, check_spacing, is_binary

log = logging.getLogger(__name__)


@dataclass(frozen=True, repr=False, eq=False)
class Segmentation:
    """Result of `segment`.

    Attributes
    ----------
    binary : ndarray of bool, shape of the image
        Solid phase after thresholding, pore filling and speck removal.
    labels : ndarray of int32, shape of the image
        0 for void, 1..n for grains.
    border : ndarray of bool, shape (n,)
        ``border[i]`` is True when grain ``i + 1`` touches a face of the image (it is cut by it).
    spacing : tuple of float
        Voxel size per axis.
    threshold : float or None
        Grey value used as threshold, None for a binary input.
    """

    binary: np.ndarray
    labels: np.ndarray
    border: np.ndarray
    spacing: tuple[float, ...]
    threshold: float | None = None

    @property
    def n_grains(self) -> int:
        return int(self.border.size)

    @property
    def solid_fraction(self) -> float:
        return float(self.binary.mean())

    def __repr__(self) -> str:
        return (
            f"Segmentation(shape={self.labels.shape}, grains={self.n_grains}, "
            f"border_grains={int(self.border.sum())}, solid_fraction={self.solid_fraction:.4f}, "
            f"threshold={self.threshold})"
        )


def _as_array_and_spacing(image, spacing):
    if isinstance(image, Image):
        data, sp, src = image.data, image.spacing, image.source
        if spacing is not None:
            sp = check_spacing(spacing, data.ndim)
    else:
        src = None
        data = check_image(image)
        sp = check_spacing(spacing, data.ndim)
    return data, sp, src


def binarize(image, *, threshold="otsu", denoise: int | None = 3, invert: bool = False, source=None):
    """Grey image -> boolean solid phase.

    Parameters
    ----------
    image : ndarray, 2D or 3D
        Grey or binary values. A binary image (bool, or only 0 and 1) is returned as it is.
    threshold : "otsu" or float
        Voxels brighter than this are solid (darker, with ``invert``).
    denoise : int or None
        Size of a median filter applied before thresholding; None or 0 for none.
    invert : bool
        Solid is the dark phase.

    Returns
    -------
    binary : ndarray of bool
    threshold : float or None
        The grey value used, None for a binary input.
    """
    where = f"{source}: " if source else ""
    data = check_image(image, source=source)
    if is_binary(data):
        b = data.astype(bool)
        return (~b if invert else b), None
    grey = ndi.median_filter(data, size=int(denoise)) if denoise else data
    if isinstance(threshold, str):
        if threshold != "otsu":
            raise InputError(f"{where}threshold must be 'otsu' or a number, got {threshold!r}")
        from skimage.filters import threshold_otsu

        if grey.min() == grey.max():
            raise InputError(f"{where}image holds a single grey value ({grey.min()}): nothing to threshold")
        t = float(threshold_otsu(grey))
    else:
        t = float(threshold)
        if not np.isfinite(t):
            raise InputError(f"{where}threshold must be finite, got {threshold!r}")
    b = grey > t
    return (~b if invert else b), t


def clean(binary: np.ndarray, *, fill_pores: bool = True, min_size: int = 32) -> np.ndarray:
    """Fill pores enclosed in the solid and drop solid specks of fewer than ``min_size`` voxels."""
    b = ndi.binary_fill_holes(binary) if fill_pores else binary.copy()
    if min_size > 1:
        lab, n = ndi.label(b)
        if n:
            sizes = np.bincount(lab.ravel())
            small = sizes < min_size
            small[0] = False
            b[small[lab]] = False
    return b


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
    voxel for voxel (tested); on the smoothed distance transform of a 3000-grain cylinder (16 million
    voxels) 4.6 s against skimage's 29 s (``benchmarks/generate.py --parts split``).

    skimage computes it as a grey reconstruction by dilation of ``image - h`` under ``image`` over the
    whole image (a sort of every voxel and several copies: 34 s of a 3000-grain pack's generation). A voxel x is an h-maximum when no voxel reachable from it through voxels above
    ``image[x] - h`` rises above it; only voxels that no neighbour rises above can be, so each of those
    floods its neighbourhood above that level and stops at the first voxel higher than itself. The
    comparisons are skimage's own floating-point expressions (its ``image - h - resolution``), so the
    result is the same voxel for voxel, not only up to rounding. Other dtypes go to skimage.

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


def split_grains(binary: np.ndarray, *, h: float = 0.5, sigma: float = 1.0, min_size: int = 32,
                 block: int | None = None) -> np.ndarray:
    """Split touching grains by a marker watershed on the distance transform.

    Parameters
    ----------
    binary : ndarray of bool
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

    Returns
    -------
    labels : ndarray of int32, 0 for void and 1..n for grains, numbered in raster order.
    """
    from skimage.segmentation import relabel_sequential, watershed

    if h <= 0 or not np.isfinite(h):
        raise InputError(f"h must be finite and positive, got {h!r}")
    if block is None and binary.size > BLOCK_VOXELS:
        block = BLOCK
    if block:
        return _split_blockwise(binary, h=h, sigma=sigma, min_size=min_size, block=int(block))
    edt = ndi.distance_transform_edt(binary)
    if sigma:
        edt = ndi.gaussian_filter(edt, sigma)
    markers, _ = ndi.label(h_maxima(edt, h) & binary)
    labels = watershed(-edt, markers, mask=binary).astype(np.int32)
    labels = _merge_small(labels, min_size)
    labels, _, _ = relabel_sequential(labels)
    return labels.astype(np.int32)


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


def _split_blockwise(binary, *, h, sigma, min_size, block):
    """`split_grains` in overlapping blocks, for images too large for whole-image h-maxima (skimage's
    reconstruction holds several float64 and int64 copies of the image): the distance transform, its
    smoothing and the h-maxima of each block with a margin of `MARGIN` voxels (a block whose distances
    reach the margin is redone with a wider one, so the distance transform is exact), the seeds labelled
    once over the whole image, then the watershed of each block from those global seeds, so a grain that
    crosses blocks keeps one label. Peak memory is the image's labels and its float32 relief plus one
    block's working set, against about 40 bytes per voxel for the whole-image path."""
    from skimage.segmentation import relabel_sequential, watershed

    binary = np.asarray(binary, bool)
    relief = np.zeros(binary.shape, np.float32)
    seeds = np.zeros(binary.shape, bool)
    for core in _blocks(binary.shape, block):
        margin = MARGIN
        while True:
            read, inner = _around(core, margin, binary.shape)
            sub = binary[read]
            edt = ndi.distance_transform_edt(sub)
            whole = all(r.start == 0 and r.stop == n for r, n in zip(read, binary.shape))
            if whole or edt[inner].max(initial=0) + 4 * sigma + 2 < margin:
                break
            margin *= 2  # a distance as deep as the margin may come from beyond it
        if sigma:
            edt = ndi.gaussian_filter(edt, sigma)
        relief[core] = edt[inner]
        seeds[core] = (h_maxima(edt, h).astype(bool) & sub)[inner]
    markers, _ = ndi.label(seeds)
    del seeds
    markers = markers.astype(np.int32)
    labels = np.zeros(binary.shape, np.int32)
    for core in _blocks(binary.shape, block):
        read, inner = _around(core, MARGIN, binary.shape)
        ws = watershed(-relief[read], markers[read], mask=binary[read])
        labels[core] = ws[inner]
    del markers, relief
    labels = _merge_small(labels, min_size)
    labels, _, _ = relabel_sequential(labels)
    return labels.astype(np.int32)


def border_flags(labels: np.ndarray) -> np.ndarray:
    """Boolean per grain (index = label - 1): True when the grain touches a face of the image."""
    n = int(labels.max())
    flags = np.zeros(n + 1, dtype=bool)
    for axis in range(labels.ndim):
        for end in (0, -1):
            flags[np.unique(np.take(labels, end, axis=axis))] = True
    return flags[1:]


def segment(
    image,
    *,
    spacing=None,
    threshold="otsu",
    denoise: int | None = 3,
    invert: bool = False,
    fill_pores: bool = True,
    min_size: int = 32,
    h: float = 0.5,
    sigma: float = 1.0,
) -> Segmentation:
    """Segment a grey or binary CT image into labelled grains.

    Parameters
    ----------
    image : Image or ndarray, 2D or 3D
        The scan. An `Image` carries its spacing; for a bare array give ``spacing``.
    spacing : float or sequence of float, optional
        Voxel size per axis; overrides the image's own.
    threshold, denoise, invert
        See `binarize`.
    fill_pores, min_size
        See `clean`; ``min_size`` (voxels) is also the smallest grain kept after splitting.
    h, sigma
        See `split_grains`.

    Returns
    -------
    Segmentation

    Raises
    ------
    InputError
        The image is empty (no solid) or full (no void) after thresholding, or has one grey value.
    """
    data, sp, src = _as_array_and_spacing(image, spacing)
    where = f"{src}: " if src else ""
    if int(min_size) < 1:
        raise InputError(f"min_size must be at least 1 voxel, got {min_size!r}")
    binary, t = binarize(data, threshold=threshold, denoise=denoise, invert=invert, source=src)
    if not binary.any():
        raise InputError(f"{where}image is empty: no solid voxel after thresholding (threshold {t})")
    if binary.all():
        raise InputError(f"{where}image is full: every voxel is solid after thresholding (threshold {t}); "
                         "grains cannot be told apart without pore space")
    binary = clean(binary, fill_pores=fill_pores, min_size=int(min_size))
    if not binary.any():
        raise InputError(f"{where}no grain of at least min_size={min_size} voxels in the image")
    labels = split_grains(binary, h=h, sigma=sigma, min_size=int(min_size))
    binary = labels > 0
    seg = Segmentation(binary=binary, labels=labels, border=border_flags(labels), spacing=sp, threshold=t)
    log.info("segmented %s", seg)
    return seg
