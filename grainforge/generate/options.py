"""The generate stage's options (`GenerateOptions`, checked when made) and the sizes 'auto' gives them."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .search import training_labels, transforms, window_clear

__all__ = ["auto_sizes", "GenerateOptions"]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# the simulation
# ----------------------------------------------------------------------------------------------
def per_axis(v, ndim, name):
    try:
        t = tuple(int(x) for x in np.broadcast_to(np.asarray(v), (ndim,)))
    except (ValueError, TypeError):
        raise InputError(f"{name} must be one number or {ndim} (one per axis of the {ndim}D scan), got {v!r}") from None
    if any(x < 1 for x in t):
        raise InputError(f"{name} must be positive, got {v!r}")
    return t


#: template = "auto": at least this many times the scan's d90 (the 90th percentile of its whole grains'
#: equivalent diameters): a patch holds its largest grains with their contacts
TEMPLATE_OVER_D90 = 1.5
#: ... and, where the scan allows it, this many times the d90 of the grains' lengths (the major axis of each
#: grain's inertia ellipse or ellipsoid): seams then cut few long grains (docs/benchmarks.md, "Packs from
#: tube phantoms")
TEMPLATE_OVER_LENGTH = 4.0


def auto_sizes(training, *, levels: int = 2, grid=None) -> dict:
    """Template and overlap set from the scan's grains: ``template`` the smallest multiple of 8 voxels (and of
    the coarse factor) at least `TEMPLATE_OVER_D90` times the d90 of the whole grains' equivalent
    diameters and `TEMPLATE_OVER_LENGTH` times the d90 of their lengths (the major axis of their inertia
    ellipse or ellipsoid), lowered until the training region holds at least (template / 2)^d windows of it
    (a warning when that is below the first) and to the grid; ``overlap`` a quarter of it.

    Parameters
    ----------
    training : Sample or ndarray of int
        The segmented scan: its distribution grains and region (a bare label image: its grains clear of
        the image's faces).
    levels : int
        Search levels of the generation (the template must coarsen evenly).
    grid : sequence of int, optional
        The shape of the grid to fill: the length rule never asks for more than its shortest side (the
        diameter rule stands; a grid smaller than that is the generation's error).

    Returns
    -------
    dict with ``template``, ``overlap`` (voxels), ``d90`` and ``length90`` (voxels), ``capped`` (True when
    the scan is too small for a template that holds its largest grains).
    """
    labels = training_labels(training)
    sizes = np.bincount(labels.ravel())[1:].astype(float)
    table = getattr(training, "table", None)
    if table is not None and hasattr(training, "distribution_rows"):
        keep = np.zeros(sizes.size, bool)
        keep[np.asarray(table["label"])[training.distribution_rows] - 1] = True
    else:
        from ..region import cut_flags

        keep = ~cut_flags(labels, None)
        if keep.sum() < 3:
            keep[:] = True
    from skimage.measure import regionprops

    lengths = np.array([r.axis_major_length for r in regionprops(labels) if keep[r.label - 1]])
    length90 = float(np.percentile(lengths, 90)) if lengths.size else 0.0
    sizes = sizes[keep & (sizes > 0)]
    # equivalent diameter in voxels: of the sphere (3D) or disk (2D) of the grain's voxel count
    d = (6 * sizes / np.pi) ** (1 / 3) if labels.ndim == 3 else np.sqrt(4 * sizes / np.pi)
    d90 = float(np.percentile(d, 90)) if d.size else 0.0
    step = max(8, 2 ** (int(levels) - 1) * 2)
    need = int(np.ceil(TEMPLATE_OVER_D90 * d90 / step) * step) if d90 > 0 else 32
    want = max(need, int(np.ceil(TEMPLATE_OVER_LENGTH * length90 / step) * step))
    if grid is not None:
        want = max(need, min(want, int(min(grid)) // step * step))
    region = getattr(training, "region", None)
    outside = None if region is None else ~np.asarray(region, bool)

    def fits(t):  # at least (t / 2)^d window origins inside the region: room for a choice of windows
        if any(t > n for n in labels.shape):
            return False
        if region is None:
            origins = int(np.prod([n - t + 1 for n in labels.shape]))
        else:
            origins = int(np.count_nonzero(window_clear(outside, (t,) * labels.ndim)))
        return origins >= (t / 2) ** labels.ndim

    cap = max(want, step)
    while cap > step and not fits(cap):
        cap -= step
    template = cap
    if need > cap:
        log.warning(
            "the scan is small for its grains: a template that holds its largest grains (d90 %.1f voxels) "
            "would be %d voxels, the training region allows %d; the pack may not hold grains as large as "
            "the scan's. A larger scan or region helps",
            d90,
            need,
            cap,
        )
    return {
        "template": int(template),
        "overlap": max(int(template) // 4, 1),
        "d90": d90,
        "length90": length90,
        "capped": need > cap,
    }


@dataclass(frozen=True)
class GenerateOptions:
    """The options of `generate`, checked when made (an `InputError` names a bad one).

    Attributes
    ----------
    template : int, tuple or "auto"
        Patch size, voxels per axis. About two grain diameters keeps contacts and interlocking. ``"auto"``:
        from the scan's grain sizes (`auto_sizes`).
    overlap : int, tuple or "auto"
        Overlap between consecutive patches, voxels; smaller than the template. ``"auto"``: a quarter of the
        template.
    k : int
        Pick among the ``k`` best candidates (uniformly), unless ``tol`` is given.
    tol : float, optional
        Pick among all candidates with SSD <= (1 + tol) * best (the ImageQuilting.jl rule).
    pick : {"random", "cheapest_cut"}
        Which of those candidates is pasted: one at random, or the one whose minimum-error cut through the
        overlap costs least (a cut per candidate; measured in ``benchmarks/generate.py``).
    path : {"raster", "random"}
        Order in which the patches are visited.
    levels : int
        Search levels: 1 searches every window at full resolution; L > 1 first searches a 2^(L-1) times
        coarser copy, then re-ranks the best coarse candidates at full resolution.
    symmetry : {"none", "flips", "rotations"}
        Transforms of the training image added to the pattern pool (see `transforms`).
    hard_weight : float
        Weight per voxel of the hard data in the search.
    wall : {"keep", "remove"}
        Grains cut by the container wall are kept (and flagged) or removed.
    match : bool
        False pastes uniformly random windows (still through the cut): the baseline that shows what matching
        buys.
    blend : float
        Width (voxels) over which old and new content are blended across the cut, as signed distance
        functions, so grain surfaces run on smoothly through a seam; 0 for a hard cut.
    relabel : {"auto", "pasted", "resegment"}
        How the pack's grains are named. ``"resegment"`` splits the pack's solid phase with the scan's own
        watershed (``split``), so pack and scan grains are defined alike; but the pack has no grey values, and
        where the scan's split used a darker contact line its watershed merges grains that touch over a face.
        ``"pasted"`` keeps the training grains' labels, joining pieces that coincide in an overlap or share a
        face wider than ``contact_quantile``. ``"auto"``: both, the one whose grains' shapes are closer to the
        scan's kept (largest KS over the descriptors; `grainforge.generate.relabel.name_grains_auto`); for a scan
        given as labels alone, "resegment" when its split run again on its solid gives back its grains
        (`grainforge.generate.relabel.choose_relabel`), else "pasted".
    split : dict, optional
        Keywords of `grainforge.segment.split_grains` (h, sigma, min_size); by default those the training
        Sample was segmented with, else that function's defaults.
    contact_quantile : float
        ``"pasted"`` only: two pieces from different patches that share a face wider than this quantile of
        the scan's own grain contacts (face over the smaller grain's size^(2/3)) are one.
    resimulate : bool
        After the patches: re-simulate each grain a seam crosses as whole training grains, found by the same
        FFT search on a window around it (`_resimulate`); lowers the shape KS distances for about a fifth
        more time (``benchmarks/generate.py``). False: the patches as pasted and cut.
    refill : bool
        With ``resimulate``: admit more replacements (an IoU floor of `REFILL_IOU`, clip `REFILL_CLIP`, no
        rule on the solid put back), then give the solid they free back to the grains, up to the training
        image's porosity, in their most enclosed void voxels (`fill_notches`). Shapes closer to the scan's,
        a coarser pore space (a higher permeability; ``benchmarks/validate.py``).
    smooth : float
        Last, on every grain a seam cuts: one volume-preserving smoothing step of the steps and notches the
        seam leaves, within `SMOOTH_REACH` voxels of it (`smooth_seams`, a Gaussian of ``smooth`` voxels);
        the grains keep their voxel counts, neighbours and everything away from the seams stay. 0: off.
    """

    template: object = "auto"
    overlap: object = "auto"
    k: int = 4
    tol: float | None = None
    pick: str = "random"
    path: str = "raster"
    levels: int = 2
    symmetry: str = "none"
    hard_weight: float = 100.0
    wall: str = "keep"
    match: bool = True
    blend: float = 4.0
    relabel: str = "auto"
    split: dict | None = None
    contact_quantile: float = 0.95
    resimulate: bool = True
    refill: bool = False
    smooth: float = 1.5

    def __post_init__(self):
        for name in ("template", "overlap"):
            v = getattr(self, name)
            if isinstance(v, str) and v != "auto":
                raise InputError(f"{name} must be voxels or 'auto', got {v!r}")
        if not (np.isfinite(self.blend) and self.blend >= 0):
            raise InputError(f"blend must be finite and non-negative, got {self.blend!r}")
        if not (np.isfinite(self.smooth) and self.smooth >= 0):
            raise InputError(f"smooth must be finite and non-negative, got {self.smooth!r}")
        if not (np.isfinite(self.contact_quantile) and 0 < self.contact_quantile <= 1):
            raise InputError(f"contact_quantile must be in (0, 1], got {self.contact_quantile!r}")
        if self.relabel not in ("auto", "resegment", "pasted"):
            raise InputError(f"relabel must be 'auto', 'resegment' or 'pasted', got {self.relabel!r}")
        if self.path not in ("raster", "random"):
            raise InputError(f"path must be 'raster' or 'random', got {self.path!r}")
        if self.wall not in ("keep", "remove"):
            raise InputError(f"wall must be 'keep' or 'remove', got {self.wall!r}")
        if int(self.k) < 1:
            raise InputError(f"k must be at least 1, got {self.k!r}")
        if self.pick not in ("random", "cheapest_cut"):
            raise InputError(f"pick must be 'random' or 'cheapest_cut', got {self.pick!r}")
        if self.tol is not None and not (np.isfinite(self.tol) and self.tol >= 0):
            raise InputError(f"tol must be finite and non-negative, got {self.tol!r}")
        if int(self.levels) < 1:
            raise InputError(f"levels must be at least 1, got {self.levels!r}")
        transforms(1, self.symmetry)  # names a bad symmetry
