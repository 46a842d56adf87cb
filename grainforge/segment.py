"""Segment stage: grey or binary CT image -> binary solid phase -> one label per grain.

Pipeline: the sample's region (`grainforge.region`: the whole image, a blank frame's inside, a
cylindrical field of view, a mask), optional median denoising, thresholds inside the region (Otsu, or
multi-level Otsu for scans of more than two phases, or given), the grain phase, filling of pores enclosed
in the grains, removal of specks, then a marker watershed on the Euclidean distance transform that splits
touching grains (grains in a solid matrix are separated by the matrix, which is not grain). One parameter, ``h``,
trades over- against under-segmentation: a distance-transform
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
from .grey import Trend, fit_trend, thresholds
from .grey import flatten as divide_trend
from .io.images import Image, check_image, check_spacing, is_binary
from .region import Region, cut_flags, make_region

__all__ = [
    "Segmentation",
    "thresholds",
    "binarize",
    "clean",
    "h_maxima",
    "split_grains",
    "grain_cores",
    "split_scale",
    "reopen_shared_holes",
    "denoised",
    "border_flags",
    "problems",
    "check_granular",
    "segment",
]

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
        ``border[i]`` is True when grain ``i + 1`` touches a face of the image or comes near the region's
        boundary (it is cut by it).
    spacing : tuple of float
        Voxel size per axis.
    threshold : float, list of float or None
        Grey value used as threshold (two phases), the thresholds between phases (more), None for a
        binary input.
    region : Region or None
        The sample's part of the image (None: all of it).
    phases : int
        Phases the grey values were split into.
    grain_phase : int
        Which of them (0 the darkest) is grain.
    trend : Trend or None
        The intensity trend fitted (and divided out when ``trend.applied``); None when not fitted.
    split : dict or None
        How touching grains were split: ``h``, ``sigma`` and the grain half-width they were scaled from.
    denoise : int or None
        The median filter's size used.
    """

    binary: np.ndarray
    labels: np.ndarray
    border: np.ndarray
    spacing: tuple[float, ...]
    threshold: float | list | None = None
    region: Region | None = None
    phases: int = 2
    grain_phase: int = 1
    trend: Trend | None = None
    split: dict | None = None
    denoise: int | None = None

    @property
    def n_grains(self) -> int:
        return int(self.border.size)

    @property
    def mask(self) -> np.ndarray:
        """The region's mask (all True without a region)."""
        return self.region.mask if self.region is not None else np.ones(self.labels.shape, bool)

    @property
    def solid_fraction(self) -> float:
        """Grain voxels over the region's voxels."""
        if self.region is None:
            return float(self.binary.mean())
        m = self.region.mask
        return float(np.count_nonzero(self.binary & m) / np.count_nonzero(m))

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


def _check_phases(threshold, phases, grain_phase, invert, where):
    """The number of phases and the grain phase's index (0 the darkest), checked against ``threshold``."""
    if isinstance(threshold, (list, tuple)):
        if phases in (None, 2) and len(threshold) > 1:
            phases = len(threshold) + 1
        if not all(isinstance(t, (int, float)) and not isinstance(t, bool) and np.isfinite(t) for t in threshold):
            raise InputError(
                f"{where}threshold must be 'auto', 'otsu', 'mixture', a number, or a list of numbers, got {threshold!r}"
            )
        if len(threshold) != (phases or 2) - 1 or any(b <= a for a, b in zip(threshold, threshold[1:])):
            raise InputError(
                f"{where}thresholds {threshold!r} must be {phases - 1} increasing grey values for phases = {phases}"
            )
    phases = 2 if phases is None else phases
    if isinstance(phases, bool) or not isinstance(phases, (int, np.integer)) or not 2 <= phases <= 5:
        raise InputError(
            f"{where}phases must be an integer from 2 to 5 (grain and pore: 2; grain, matrix and "
            f"pore: 3), got {phases!r}"
        )
    if grain_phase is None:
        grain_phase = 0 if invert else phases - 1
    elif invert and phases == 2:
        raise InputError(f"{where}give invert or grain_phase, not both")
    if isinstance(grain_phase, bool) or not isinstance(grain_phase, (int, np.integer)) or not 0 <= grain_phase < phases:
        raise InputError(
            f"{where}grain_phase must be 0 (darkest) .. {phases - 1} (brightest) with phases = "
            f"{phases}, got {grain_phase!r}"
        )
    return int(phases), int(grain_phase)


def denoised(data: np.ndarray, denoise, where: str = "") -> np.ndarray:
    """The scan after a median filter of size ``denoise`` (None or 0: as it is; float16 is filtered as float32).

    Parameters
    ----------
    data : ndarray
    denoise : int or None
    where : str
        The image's name and a colon, for messages.

    Returns
    -------
    ndarray
    """
    if denoise is not None and not (
        isinstance(denoise, (int, np.integer))
        and not isinstance(denoise, bool)
        and 0 <= denoise <= max(1, min(data.shape) // 2)
    ):
        raise InputError(
            f"{where}denoise (the median filter's size) must be a whole number from 0 (none) to "
            f"{max(1, min(data.shape) // 2)} for this image, got {denoise!r}"
        )
    if data.dtype == np.float16:
        data = data.astype(np.float32)
    return ndi.median_filter(data, size=int(denoise)) if denoise else data


def binarize(
    image,
    *,
    threshold="otsu",
    denoise: int | None = 3,
    invert: bool = False,
    phases: int = 2,
    grain_phase: int | None = None,
    region=None,
    trend: Trend | None = None,
    source=None,
):
    """Grey image -> boolean grain phase.

    Parameters
    ----------
    image : ndarray, 2D or 3D
        Grey or binary values. A binary image (bool, or only 0 and 1) is returned as it is.
    threshold : "auto", "otsu", "mixture", float or list of float
        Two phases: voxels brighter than this are grain (darker, with ``invert``). More: the thresholds
        between the phases. The words: `grainforge.grey.thresholds`.
    denoise : int or None
        Size of a median filter applied before thresholding; None or 0 for none.
    invert : bool
        Grain is the dark phase (two phases).
    phases : int
        Phases of the scan: 2 (grain, pore) or more (grain, matrix, pore, ...).
    grain_phase : int, optional
        Which phase is grain, 0 the darkest; the brightest by default (the darkest with ``invert``). A middle
        phase is opened by the smallest ball, which drops the one- or two-voxel shells of partial volume
        it forms at every boundary between a darker and a brighter phase.
    region : ndarray of bool, optional
        The sample's part: thresholds are computed there, and nothing outside is grain.
    trend : Trend, optional
        An intensity trend (`grainforge.grey.fit_trend`) divided out after denoising, when applied.
    source : str, optional
        The image's name, for messages.

    Returns
    -------
    binary : ndarray of bool
    threshold : float, list of float or None
        The grey value used (two phases), the thresholds (more), None for a binary input.
    """
    where = f"{source}: " if source else ""
    data = check_image(image, source=source)
    phases, grain_phase = _check_phases(threshold, phases, grain_phase, invert, where)
    inside = None if region is None else np.asarray(region, bool)
    if is_binary(data):
        if phases != 2:
            raise InputError(f"{where}a binary image has two phases, not phases = {phases}")
        b = data.astype(bool)
        b = b if grain_phase == 1 else ~b
        return (b & inside if inside is not None else b), None
    grey = denoised(data, denoise, where)
    if trend is not None:
        grey = divide_trend(grey, trend)
    ts = thresholds(grey, threshold=threshold, phases=phases, inside=inside, source=source)
    phase = np.digitize(grey, ts, right=True)  # 0 at or below the first threshold, ...
    b = phase == grain_phase
    if 0 < grain_phase < phases - 1:
        # a middle phase also lines every boundary between a darker and a brighter phase (partial volume):
        # those shells are a voxel or two thick, grains are not, so an opening by the smallest ball drops them
        b = ndi.binary_opening(b, ndi.generate_binary_structure(b.ndim, 1))
    if inside is not None:
        b &= inside
    return b, (ts[0] if phases == 2 else ts)


def clean(binary: np.ndarray, *, fill_pores: bool = True, min_size: int = 32) -> np.ndarray:
    """Fill pores enclosed in the solid and drop solid specks of fewer than ``min_size`` voxels.

    Parameters
    ----------
    binary : ndarray of bool
    fill_pores : bool
    min_size : int

    Returns
    -------
    ndarray of bool
    """
    b = ndi.binary_fill_holes(binary) if fill_pores else binary.copy()
    if min_size > 1:
        lab, n = ndi.label(b)
        if n:
            sizes = np.bincount(lab.ravel())
            small = sizes < min_size
            small[0] = False
            b[small[lab]] = False
    return b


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
    voxel for voxel (tested); on the smoothed distance transform of a 3000-grain cylinder (16 million
    voxels) 4.6 s against skimage's 29 s (``benchmarks/generate.py --parts split``).

    skimage computes it as a grey reconstruction by dilation of ``image - h`` under ``image`` over the
    whole image (a sort of every voxel and several copies: 34 s of a 3000-grain pack's generation). A voxel x is an
    h-maximum when no voxel reachable from it through voxels above
    ``image[x] - h`` rises above it; only voxels that no neighbour rises above can be, so each of those
    floods its neighbourhood above that level and stops at the first voxel higher than itself. The
    comparisons are skimage's own floating-point expressions (its ``image - h - resolution``), so the
    result is the same voxel for voxel, not only up to rounding. Other dtypes go to skimage.

    Parameters
    ----------
    image : ndarray of float64
    h : float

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


def _relief_and_seeds(binary, h, sigma, core, grey):
    """The relief a watershed floods (float32) and its seeds (bool), for `split_grains`."""
    if core is not None and not core.any():
        core = grey = None  # no core (a grain phase as dim as its threshold): the distance transform alone
    source = binary if core is None else core
    edt = ndi.distance_transform_edt(source)
    if sigma:
        edt = ndi.gaussian_filter(edt, sigma)
    seeds = h_maxima(edt, h).astype(bool) & source
    if core is None:
        return (-edt).astype(np.float32), seeds
    # the core first (relief <= 0, deepest at the core's centre), then the rest from its brightest voxel down
    band = _band(grey, binary)
    return np.where(core, -edt, band).astype(np.float32), seeds


def _band(grey, binary) -> np.ndarray:
    """1 at the grain phase's brightest voxel to 2 at its darkest (float64: any grey range), for the flood."""
    g = np.asarray(grey, np.float64)
    inside = g[binary]
    hi, lo = (float(inside.max()), float(inside.min())) if inside.size else (1.0, 1.0)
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
            binary[read], h, sigma, None if core is None else source[read], None if grey is None else grey[read]
        )
        relief[core_sl] = r[inner]
        seeds[core_sl] = sd[inner]
    if core is not None:
        # the band's relief from the whole image's grey range, so blocks agree where they meet
        relief = np.where(source, relief, _band(grey, binary)).astype(np.float32)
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


def border_flags(labels: np.ndarray, region=None) -> np.ndarray:
    """Boolean per grain (index = label - 1): True when the grain touches a face of the image, or comes
    within `grainforge.region.CUT_REACH` voxels of the region's outside when a region is given.

    Parameters
    ----------
    labels : ndarray of int
    region : Region or ndarray of bool, optional

    Returns
    -------
    ndarray of bool
    """
    return cut_flags(labels, region)


#: `segment`'s denoise = "auto": a median filter of this size, none where the grains' half-width (after it)
#: is under `DENOISE_MIN_WIDTH` voxels
DENOISE, DENOISE_MIN_WIDTH = 3, 4.0
#: `segment`'s flatten and split words
FLATTEN = ("auto", "none", "always")
SPLIT_BY = ("auto", "distance")
#: `check_granular`: fewer whole grains than this cannot make a shape distribution
MIN_WHOLE_GRAINS = 30
#: ... a grain larger than this share of the region is not a grain of a granular sample
MAX_GRAIN_SHARE = 0.25
#: ... nor a solid fraction outside these bounds
SOLID_BOUNDS = (0.02, 0.98)


def problems(seg: "Segmentation") -> list[str]:
    """What makes a segmentation unlike a granular sample (empty when nothing does).

    Looks for: one grain filling the region, a grain larger than `MAX_GRAIN_SHARE` of the region, fewer
    than `MIN_WHOLE_GRAINS` grains the boundary does not cut, a solid fraction outside `SOLID_BOUNDS`.

    Parameters
    ----------
    seg : Segmentation

    Returns
    -------
    list of str, one sentence per problem.
    """
    out = []
    region_voxels = int(np.count_nonzero(seg.mask))
    sizes = np.bincount(seg.labels.ravel())[1:]
    whole = int(np.count_nonzero(~seg.border))
    phi = seg.solid_fraction
    if seg.n_grains == 1:
        out.append(f"one grain fills the sample ({sizes[0] / region_voxels:.0%} of its voxels)")
    elif sizes.size and sizes.max() > MAX_GRAIN_SHARE * region_voxels:
        out.append(
            f"grain {int(sizes.argmax()) + 1} holds {sizes.max() / region_voxels:.0%} of the sample's voxels "
            f"(more than {MAX_GRAIN_SHARE:.0%}: not one grain of a granular sample)"
        )
    if whole < MIN_WHOLE_GRAINS:
        out.append(
            f"only {whole} of {seg.n_grains} grains are whole (not cut by the image's faces or the region's "
            f"boundary); the shape distribution needs at least {MIN_WHOLE_GRAINS}"
        )
    if not SOLID_BOUNDS[0] <= phi <= SOLID_BOUNDS[1]:
        out.append(f"the solid fraction inside the sample is {phi:.3f}")
    return out


def check_granular(seg: "Segmentation", *, allow_few_grains: bool = False, source=None) -> list[str]:
    """Raise `InputError` when `problems` finds any, naming what was found and the settings to look at.

    Parameters
    ----------
    seg : Segmentation
    allow_few_grains : bool
        Log the problems as warnings instead of raising.
    source : str, optional
        The image's name, for messages.

    Returns
    -------
    list of str, the problems (empty, or logged ones when allowed).
    """
    found = problems(seg)
    if not found:
        return found
    where = f"{source}: " if source else ""
    region = seg.region.how if seg.region is not None else "the whole image"
    msg = (
        f"{where}this does not look like a granular sample: " + "; ".join(found) + f". Found: {seg.n_grains} "
        f"grains, solid fraction {seg.solid_fraction:.3f} in the sample's region ({region}), "
        f"{seg.phases} phases, threshold {seg.threshold}. Look at [input] region (the part of the image that is "
        f"sample), [segment] phases / grain_phase (a matrix between the grains), threshold, and h (lower splits "
        f"touching grains more); or set [segment] allow_few_grains = true if this is what you want"
    )
    if allow_few_grains:
        log.warning("%s", msg)
        return found
    raise InputError(msg)


def segment(
    image,
    *,
    spacing=None,
    threshold="auto",
    denoise="auto",
    invert: bool = False,
    phases: int = 2,
    grain_phase: int | None = None,
    region="all",
    flatten: str = "auto",
    fill_pores: bool = True,
    min_size: int = 32,
    h="auto",
    sigma="auto",
    split_by: str = "auto",
) -> Segmentation:
    """Segment a grey or binary CT image into labelled grains.

    Parameters
    ----------
    image : Image or ndarray, 2D or 3D
        The scan. An `Image` carries its spacing; for a bare array give ``spacing``.
    spacing : float or sequence of float, optional
        Voxel size per axis; overrides the image's own.
    threshold, invert, phases, grain_phase
        See `binarize`.
    denoise : int, None or "auto"
        The median filter's size (`denoised`); ``auto``: `DENOISE`, or none where the grains' half-width
        after it is under `DENOISE_MIN_WIDTH` voxels (grains a few voxels across).
    region : "all", "auto", Region, ndarray of bool, or a specification
        The sample's part of the image (`grainforge.region.make_region`): thresholds are computed there,
        nothing outside is grain, and grains near its boundary are flagged as cut.
    flatten : {"auto", "none", "always"}
        The scan's smooth intensity trend (`grainforge.grey.fit_trend`) is fitted and divided out before
        thresholding: ``auto`` when its grey range matters against the gaps between the phases
        (`grainforge.grey.TREND_MIN`).
    fill_pores, min_size
        See `clean`; ``min_size`` (voxels) is also the smallest grain kept after splitting.
    h, sigma : float or "auto"
        See `split_grains`; ``auto``: `H_PER_WIDTH` and `SIGMA_PER_WIDTH` times the grains' half-width
        (`split_scale`), so the split follows the grain size (0.5 and 1 voxel on the bundled snow).
    split_by : {"auto", "distance"}
        ``auto``: a grey scan's grains are seeded from their cores and part along the darkest line of each
        contact (`grain_cores`, `split_grains`); a binary one by the distance transform alone. ``distance``:
        the distance transform alone.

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
    if isinstance(min_size, bool) or not isinstance(min_size, (int, np.integer)) or int(min_size) < 1:
        raise InputError(f"min_size must be a whole number of voxels, at least 1, got {min_size!r}")
    reg = make_region(region, data)
    phases_n, gp = _check_phases(threshold, phases, grain_phase, invert, where)
    if split_by not in SPLIT_BY:
        raise InputError(f"{where}split must be one of {', '.join(SPLIT_BY)}, got {split_by!r}")
    for name, v in (("h", h), ("sigma", sigma)):
        if isinstance(v, str) and v != "auto":
            raise InputError(f"{where}{name} must be 'auto' or a number of voxels, got {v!r}")
    if flatten not in FLATTEN:
        raise InputError(f"{where}flatten must be one of {', '.join(FLATTEN)}, got {flatten!r}")
    hint = "" if phases_n == 2 else f" (grain_phase {gp} of {phases_n} phases: check phases and grain_phase)"
    if not reg.is_all:
        hint += f"; the sample's region is {reg.how}: check [input] region"

    def phase(size):
        """The grain phase after a median filter of ``size``: (flattened grey, trend, threshold(s), solid,
        cleaned solid)."""
        grey = data if is_binary(data) else denoised(data, size, where)
        trend = None
        if flatten != "none" and not is_binary(data):
            axis = reg.params if reg.kind == "cylinder" else {}
            trend = fit_trend(
                grey,
                None if reg.is_all else reg.mask,
                phases=phases_n,
                centre=axis.get("centre"),
                radius=axis.get("radius"),
                apply=flatten,
            )
            done = "divided out" if trend.applied else "left"
            log.info("intensity trend: range %.3f over the region, %s", trend.amplitude, done)
        grey = grey if trend is None else divide_trend(grey, trend)
        solid, t = binarize(
            grey,
            threshold=threshold,
            denoise=0,
            invert=False,
            phases=phases_n,
            grain_phase=gp,
            region=None if reg.is_all else reg.mask,
            source=src,
        )
        if not solid.any():
            raise InputError(f"{where}image is empty: no solid voxel after thresholding (threshold {t}){hint}")
        if (solid | ~reg.mask).all():
            raise InputError(
                f"{where}image is full: every voxel is solid in the sample after thresholding (threshold {t}); "
                f"grains cannot be told apart without pore space{hint}"
            )
        return grey, trend, t, solid, clean(solid, fill_pores=fill_pores, min_size=int(min_size))

    if denoise == "auto":
        size = DENOISE
        grey_used, trend, t, solid, binary = phase(size)
        if not is_binary(data) and binary.any() and split_scale(binary) < DENOISE_MIN_WIDTH:
            # grains a few voxels across: the median filter would take their details and their small ones
            size = 0
            grey_used, trend, t, solid, binary = phase(size)
    else:
        size = denoise
        grey_used, trend, t, solid, binary = phase(size)
    ts_all = None if t is None else [t] if phases_n == 2 else list(t)
    if not binary.any():
        raise InputError(f"{where}no grain of at least min_size={min_size} voxels in the image{hint}")
    split = {"method": "contacts" if split_by == "auto" and t is not None else "distance"}
    if h == "auto" or sigma == "auto":
        split["half_width"] = split_scale(binary)
    split["h"] = H_PER_WIDTH * split["half_width"] if h == "auto" else float(h)
    split["sigma"] = SIGMA_PER_WIDTH * split["half_width"] if sigma == "auto" else float(sigma)
    core = None
    if split["method"] == "contacts":
        core = grain_cores(grey_used, binary, ts_all, gp, split.get("half_width", 5.0))
    labels = split_grains(
        binary,
        h=split["h"],
        sigma=split["sigma"],
        min_size=int(min_size),
        core=core,
        grey=None if core is None else grey_used,
    )
    log.info("touching grains split by %s", split)
    if fill_pores:
        labels = reopen_shared_holes(labels, binary & ~solid)
    if not labels.any():
        raise InputError(
            f"{where}no grain left after splitting the grain phase ({int(binary.sum())} voxels; h {split['h']:.3g}, "
            f"sigma {split['sigma']:.3g} voxels): give [segment] h and sigma smaller, or split = 'distance'{hint}"
        )
    binary = labels > 0
    seg = Segmentation(
        binary=binary,
        labels=labels,
        border=border_flags(labels, None if reg.is_all else reg),
        spacing=sp,
        threshold=t,
        region=None if reg.is_all else reg,
        phases=phases_n,
        grain_phase=gp,
        trend=trend,
        split=split,
        denoise=size,
    )
    log.info("segmented %s", seg)
    return seg
