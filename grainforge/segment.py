"""Segment stage: grey or binary CT image -> binary solid phase -> one label per grain.

Pipeline: the sample's region (`grainforge.region`: the whole image, a blank frame's inside, a
cylindrical field of view with its wall left out, a mask), optional median denoising, the intensity trend
divided out and the thresholds inside the region (`grainforge.grey`), the grain phase, filling of pores
enclosed in the grains, removal of specks, then the split of touching grains (`grainforge.split`: a
marker watershed seeded from the grains' cores and the distance transform, h and sigma scaled to the grain
size; grains in a solid matrix are separated by the matrix, which is not grain).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError
from .grey import Trend, fit_trend, thresholds
from .grey import flatten as divide_trend
from .io.images import Image, check_image, check_spacing, is_binary
from .options import with_fields
from .region import Region, cut_flags, make_region
from .split import H_PER_WIDTH, SIGMA_PER_WIDTH, grain_cores, h_maxima, reopen_shared_holes, split_grains, split_scale

__all__ = [
    "Segmentation",
    "SegmentOptions",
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
        The scan's grey values.
    denoise : int or None
        The median filter's size, voxels.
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
        The solid phase, True for grain.
    fill_pores : bool
        Fill the pores the solid encloses.
    min_size : int
        Smallest speck kept, voxels.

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


def border_flags(labels: np.ndarray, region=None) -> np.ndarray:
    """Boolean per grain (index = label - 1): True when the grain touches a face of the image, or comes
    within `grainforge.region.CUT_REACH` voxels of the region's outside when a region is given.

    Parameters
    ----------
    labels : ndarray of int
        Grain labels, 0 for void.
    region : Region or ndarray of bool, optional
        The sample's region: grains near its boundary count as cut too.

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
        The segmentation of the scan.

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
        The segmentation of the scan.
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


@dataclass(frozen=True)
class SegmentOptions:
    """How `segment` reads a scan, checked when made.

    Parameters
    ----------
    threshold : "auto", "otsu", "mixture", float or list of float
        The grain phase's threshold(s) (`binarize`): a method, or grey values (one per boundary of phases).
    denoise : int, None or "auto"
        The median filter's size (`denoised`); ``auto``: `DENOISE`, or none where the grains' half-width
        after it is under `DENOISE_MIN_WIDTH` voxels (grains a few voxels across).
    invert : bool
        The grains are the dark phase (two phases).
    phases : int
        Grey phases of the scan, 2 to 5 (grain and pore: 2; grain, matrix and pore: 3).
    grain_phase : int, optional
        Which phase is grain, 0 the darkest (default: the brightest, or the darkest with ``invert``).
    flatten : {"auto", "none", "always"}
        The scan's smooth intensity trend (`grainforge.grey.fit_trend`) is fitted and divided out before
        thresholding: ``auto`` when its grey range matters against the gaps between the phases
        (`grainforge.grey.TREND_MIN`).
    fill_pores : bool
        Fill pores the solid encloses (`clean`).
    min_size : int
        The smallest speck and the smallest grain kept after splitting, voxels.
    h, sigma : float or "auto"
        The watershed's seed depth and the smoothing of the distance transform, voxels (`split_grains`);
        ``auto``: `H_PER_WIDTH` and `SIGMA_PER_WIDTH` times the grains' half-width (`split_scale`).
    split_by : {"auto", "distance"}
        ``auto``: a grey scan's grains are seeded from their cores and part along the darkest line of each
        contact (`grain_cores`, `split_grains`); a binary one by the distance transform alone. ``distance``:
        the distance transform alone.
    """

    threshold: object = "auto"
    denoise: object = "auto"
    invert: bool = False
    phases: int = 2
    grain_phase: int | None = None
    flatten: str = "auto"
    fill_pores: bool = True
    min_size: int = 32
    h: object = "auto"
    sigma: object = "auto"
    split_by: str = "auto"

    def __post_init__(self):
        min_size = self.min_size
        if isinstance(min_size, bool) or not isinstance(min_size, (int, np.integer)) or int(min_size) < 1:
            raise InputError(f"min_size must be a whole number of voxels, at least 1, got {min_size!r}")
        _check_phases(self.threshold, self.phases, self.grain_phase, self.invert, "")
        if self.split_by not in SPLIT_BY:
            raise InputError(f"split must be one of {', '.join(SPLIT_BY)}, got {self.split_by!r}")
        for name in ("h", "sigma"):
            v = getattr(self, name)
            if isinstance(v, str) and v != "auto":
                raise InputError(f"{name} must be 'auto' or a number of voxels, got {v!r}")
            if not isinstance(v, str) and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be 'auto' or a number of voxels, at least 0, got {v!r}")
        if self.flatten not in FLATTEN:
            raise InputError(f"flatten must be one of {', '.join(FLATTEN)}, got {self.flatten!r}")


def _split_params(o: SegmentOptions, binary, t) -> dict:
    """How touching grains are split: the method, the grains' half-width, h and sigma in voxels."""
    split = {"method": "contacts" if o.split_by == "auto" and t is not None else "distance"}
    if o.h == "auto" or o.sigma == "auto":
        split["half_width"] = split_scale(binary)
    split["h"] = H_PER_WIDTH * split["half_width"] if o.h == "auto" else float(o.h)
    split["sigma"] = SIGMA_PER_WIDTH * split["half_width"] if o.sigma == "auto" else float(o.sigma)
    return split


def _grain_phase(data, size, o: SegmentOptions, reg, phases: tuple, src, hint: str):
    """The grain phase after a median filter of ``size``: (flattened grey, trend, threshold(s), solid, cleaned
    solid). ``phases``: (number of phases, the grain phase's index); an `InputError` when it is empty or full."""
    phases_n, gp = phases
    where = f"{src}: " if src else ""
    threshold, flatten = o.threshold, o.flatten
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
    return grey, trend, t, solid, clean(solid, fill_pores=o.fill_pores, min_size=int(o.min_size))


def segment(image, *, spacing=None, region="all", options: SegmentOptions | None = None, **fields) -> Segmentation:
    """Segment a grey or binary CT image into labelled grains.

    Parameters
    ----------
    image : Image or ndarray, 2D or 3D
        The scan. An `Image` carries its spacing; for a bare array give ``spacing``.
    spacing : float or sequence of float, optional
        Voxel size per axis; overrides the image's own.
    region : "all", "auto", Region, ndarray of bool, or a specification
        The sample's part of the image (`grainforge.region.make_region`): thresholds are computed there,
        nothing outside is grain, and grains near its boundary are flagged as cut.
    options : SegmentOptions, optional
        Thresholds, phases, denoising, the trend, cleaning and the split; default `SegmentOptions()`.
    **fields
        `SegmentOptions` fields to replace (``threshold="otsu"``, ``h=0.5``, ...).

    Returns
    -------
    Segmentation
        Labels, the grain phase, its thresholds, region and trend, the split's parameters.

    Raises
    ------
    InputError
        The image is empty (no solid) or full (no void) after thresholding, or has one grey value.
    """
    o = with_fields(SegmentOptions, options, fields, owner="segment")
    threshold, min_size = o.threshold, o.min_size
    data, sp, src = _as_array_and_spacing(image, spacing)
    where = f"{src}: " if src else ""
    reg = make_region(region, data)
    phases_n, gp = _check_phases(threshold, o.phases, o.grain_phase, o.invert, where)
    if not isinstance(o.sigma, str) and o.sigma > max(data.shape) / 4:
        raise InputError(
            f"{where}sigma = {o.sigma!r} voxels smooths over more than a quarter of the image ({data.shape}): "
            f"give a sigma of the order of a grain's half-width (a fifth of it by default: 'auto')"
        )
    hint = "" if phases_n == 2 else f" (grain_phase {gp} of {phases_n} phases: check phases and grain_phase)"
    if not reg.is_all:
        hint += f"; the sample's region is {reg.how}: check [input] region"

    if o.denoise == "auto":
        size = DENOISE
        grey_used, trend, t, solid, binary = _grain_phase(data, size, o, reg, (phases_n, gp), src, hint)
        if not is_binary(data) and binary.any() and split_scale(binary) < DENOISE_MIN_WIDTH:
            # grains a few voxels across: the median filter would take their details and their small ones
            size = 0
            grey_used, trend, t, solid, binary = _grain_phase(data, size, o, reg, (phases_n, gp), src, hint)
    else:
        size = o.denoise
        grey_used, trend, t, solid, binary = _grain_phase(data, size, o, reg, (phases_n, gp), src, hint)
    ts_all = None if t is None else [t] if phases_n == 2 else list(t)
    if not binary.any():
        raise InputError(f"{where}no grain of at least min_size={min_size} voxels in the image{hint}")
    split = _split_params(o, binary, t)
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
    if o.fill_pores:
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
