"""Naming the grains of a pasted pack: the scan's watershed, or the pasted ids merged."""

from __future__ import annotations

import inspect
import logging

import numpy as np
from scipy import ndimage as ndi

from ..split import split_grains
from .cut import seam_flags
from .grains import contact_limit, contacts, one_piece_per_label
from .options import GenerateOptions
from .paste import Pasted, Problem
from .wall import enforce_hard

log = logging.getLogger(__name__)

__all__ = ["RESEGMENT_SHARE", "choose_relabel", "drop_specks", "min_grain_size", "name_grains_auto", "split_share"]


#: relabel = "auto" on a scan given as labels alone (no descriptors to judge by): "resegment" when the scan's
#: own solid, split by its watershed without the grey values, gives back at least this share of its grains
#: (IoU >= 0.5), else "pasted" (docs/benchmarks.md, "Generation")
RESEGMENT_SHARE = 0.85

#: the smallest grain of a scan whose segmentation's min_size is not known (`grainforge.split.split_grains`'s)
SPLIT_MIN_SIZE = inspect.signature(split_grains).parameters["min_size"].default


def split_share(labels: np.ndarray, split: dict) -> float:
    """The share of a scan's grains its solid phase gives back when split by `split_grains` alone (no grey
    values): grains with a split grain of IoU at least 0.5.

    Parameters
    ----------
    labels : ndarray of int
        The scan's grain labels.
    split : dict
        `split_grains`'s keywords (h, sigma, min_size) the scan was split with.

    Returns
    -------
    float
        In [0, 1].
    """
    again = split_grains(labels > 0, **split)
    a, b = labels.ravel().astype(np.int64), again.ravel().astype(np.int64)
    both = (a > 0) & (b > 0)
    keys, inter = np.unique(a[both] * (int(b.max()) + 1) + b[both], return_counts=True)
    ga, gb = keys // (int(b.max()) + 1), keys % (int(b.max()) + 1)
    size_a, size_b = np.bincount(a), np.bincount(b)
    best = np.zeros(size_a.size)
    np.maximum.at(best, ga, inter / (size_a[ga] + size_b[gb] - inter))
    grains = np.flatnonzero(size_a[1:]) + 1
    return float(np.mean(best[grains] >= 0.5)) if grains.size else 1.0


def choose_relabel(problem: Problem, opts: GenerateOptions) -> str:
    """``opts.relabel``, with "auto" resolved for a scan given as labels alone: "resegment" when the scan's
    split, run again on its solid alone, gives back at least `RESEGMENT_SHARE` of its grains (a pack has no grey
    values, so only then does its watershed name grains as the scan's did), else "pasted". A scan given as a
    Sample is judged by its shapes instead (`name_grains_auto`).

    Parameters
    ----------
    problem : Problem
        The generation's set-up (the training labels and their split).
    opts : GenerateOptions
        The options.

    Returns
    -------
    str
        "pasted" or "resegment".
    """
    if opts.relabel != "auto":
        return opts.relabel
    share = split_share(problem.ti_labels, problem.split)
    chosen = "resegment" if share >= RESEGMENT_SHARE else "pasted"
    log.info("relabel auto: the scan's split on its solid alone gives back %.2f of its grains: %s", share, chosen)
    return chosen


def name_grains_auto(problem: Problem, canvas: Pasted, opts: GenerateOptions, sample):
    """``relabel = "auto"`` with the scan's Sample: the pack named both ways (`name_grains`), each judged by the
    largest KS distance between the shape descriptors of its grains away from the wall and the scan's
    distribution grains; the closer wins ("resegment" on a tie).

    Parameters
    ----------
    problem : Problem
        The generation's set-up.
    canvas : Pasted
        The pasted grid, with the pasted grains' joins recorded (`paste_patches` with relabel "auto").
    opts : GenerateOptions
        The options.
    sample : grainforge.sample.Sample
        The scan's grains and their shape distribution.

    Returns
    -------
    relabel : str
        "pasted" or "resegment".
    named : tuple
        `name_grains`' (labels, seam_cut per label, hard_mismatch) for it.
    scores : dict
        Per way, its largest KS distance.
    """
    from ..descriptors import describe
    from ..metrics import shape_ks
    from .wall import wall_flags

    named, scores = {}, {}
    for way in ("resegment", "pasted"):  # "pasted" joins canvas.grains in place: last
        named[way] = name_grains(problem, canvas, opts, way)
        labels = named[way][0]
        if not labels.any():
            scores[way] = np.inf
            continue
        table = describe(labels, spacing=problem.spacing)
        inner = ~wall_flags(labels, problem.mask)[np.asarray(table["label"]) - 1]
        scores[way] = max(shape_ks(sample, table, inner).values()) if inner.sum() > 1 else np.inf
    chosen = min(named, key=lambda w: scores[w])
    log.info(
        "relabel auto: largest shape KS against the scan %s: %s",
        ", ".join(f"{w} {scores[w]:.3f}" for w in named),
        chosen,
    )
    return chosen, named[chosen], scores


def name_grains(problem: Problem, canvas: Pasted, opts: GenerateOptions, relabel: str):
    """Name the pack's grains (``relabel``, "pasted" or "resegment") and flag those a seam cut; the hard data
    enforced. Returns (labels, seam_cut per label, hard_mismatch)."""
    from skimage.segmentation import relabel_sequential

    mask, hard, labels = problem.mask, problem.hard, canvas.labels
    hard_mismatch = None
    if relabel == "pasted":
        # grains split by a seam: two pieces from different patches whose shared face is wider than
        # any contact between two real grains of the scan are one grain cut in two (`_join_seam_pieces`)
        grains = canvas.grains
        _join_seam_pieces(problem, canvas, opts)
        roots = grains.roots()
        joined = roots[labels]
        # grains smaller than the scan's own smallest (its segmentation's min_size) are specks
        speck = np.bincount(joined.ravel()) < min_grain_size(problem)
        speck[0] = False
        if problem.frozen is not None:  # a block's neighbours' grains lie mostly outside its window
            speck[np.unique(joined[problem.frozen])] = False
        joined[speck[joined]] = 0
        final, fw, _ = relabel_sequential(joined)
        cut = np.zeros(int(final.max()), bool)
        for g, repl, cnt, thr in canvas.losses:
            r = roots[g]
            continued = cnt[(repl > 0) & (roots[repl] == r)].sum()
            if cnt.sum() - continued >= thr and fw[r] > 0:
                cut[fw[r] - 1] = True
        if hard is not None:
            final, hard_mismatch = enforce_hard(final, hard, mask)
    else:
        # the pack's solid phase split into grains exactly as the scan's was
        solid = labels > 0
        if hard is not None:
            solid, hard_mismatch = enforce_hard(solid, hard, mask)
        final = split_grains(solid, **problem.split) if solid.any() else np.zeros(mask.shape, np.int32)
        if hard is not None:  # an isolated hard solid voxel is a speck to the watershed: put it back
            final, _ = enforce_hard(final, hard, mask)
        cut = seam_flags(final, canvas.seam)
    final, cut = one_piece_per_label(final, cut)
    return final, cut, hard_mismatch


def _join_seam_pieces(problem: Problem, canvas: Pasted, opts: GenerateOptions) -> None:
    """Join the pieces from different patches that share a face wider than the scan's contacts (their
    ``contact_quantile``), widest first, while the joined grain is no larger than the scan's largest whole
    grain: in a sintered or dense scan, wide faces chain from grain to grain, and joined without a limit they
    make grains many times any of the scan's. ``canvas.grains`` is changed in place."""
    labels, ndim, grains = canvas.labels, canvas.labels.ndim, canvas.grains
    pairs, faces = contacts(labels)
    if not len(pairs):
        return
    limit = contact_limit(problem.ti_labels, quantile=opts.contact_quantile)
    size = np.bincount(labels.ravel(), minlength=len(grains.parent))
    rel = faces / np.minimum(size[pairs[:, 0]], size[pairs[:, 1]]) ** ((ndim - 1) / ndim)
    patch = np.asarray(canvas.patch_of)
    wide = np.flatnonzero((patch[pairs[:, 0]] != patch[pairs[:, 1]]) & (rel > limit))
    largest = _largest_whole(problem.ti_labels, problem.ti_cut)
    roots = grains.roots()
    total = np.bincount(roots, weights=size[: roots.size], minlength=roots.size)  # voxels per root
    for k in wide[np.argsort(-rel[wide], kind="stable")]:
        ra, rb = grains.find(int(pairs[k, 0])), grains.find(int(pairs[k, 1]))
        if ra == rb or total[ra] + total[rb] > largest:
            continue
        grains.union(ra, rb)
        total[grains.find(ra)] = total[ra] + total[rb]


def _largest_whole(labels: np.ndarray, cut=None) -> int:
    """Voxels of the largest grain of the scan clear of its faces and not cut by its region (``cut``, per
    label - 1); all grains when none is."""
    sizes = np.bincount(labels.ravel())[1:]
    keep = sizes > 0
    for g, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is not None and any(s.start == 0 or s.stop == n for s, n in zip(sl, labels.shape)):
            keep[g - 1] = False
    if cut is not None:
        n = min(len(cut), keep.size)
        keep[:n] &= ~np.asarray(cut[:n], bool)
    return int(sizes[keep].max() if keep.any() else sizes.max())


def drop_specks(final: np.ndarray, cut: np.ndarray, min_size: int, hard=None):
    """Make the grains smaller than ``min_size`` voxels (the scan's smallest) void and number the rest again;
    a grain holding a hard solid voxel stays.

    Parameters
    ----------
    final : ndarray of int
        The pack's grain labels.
    cut : ndarray of bool
        Per label (label - 1), the seam-cut flags.
    min_size : int
        The scan's smallest grain, voxels.
    hard : ndarray of int, optional
        The hard data (1: solid).

    Returns
    -------
    labels : ndarray of int
        Numbered 1..n.
    cut : ndarray of bool
        The flags of the grains kept.
    """
    from skimage.segmentation import relabel_sequential

    size = np.bincount(final.ravel())
    speck = size < int(min_size)
    speck[0] = False
    if hard is not None:
        speck[np.unique(final[np.asarray(hard) == 1])] = False
    if not speck.any():
        return final, cut
    final = final.copy()
    final[speck[final]] = 0
    flags = np.zeros(size.size, bool)
    flags[1 : cut.size + 1] = cut[: size.size - 1]
    final, fw, _ = relabel_sequential(final)
    kept = np.asarray(fw[np.arange(size.size)])
    out = np.zeros(int(final.max()), bool)
    out[kept[kept > 0] - 1] = flags[kept > 0]
    return final, out


def min_grain_size(problem: Problem) -> int:
    """The scan's smallest grain, voxels: its segmentation's ``min_size`` (`split_grains`'s default if unknown).

    Parameters
    ----------
    problem : Problem
        The generation's set-up.

    Returns
    -------
    int
    """
    return int(problem.split.get("min_size", SPLIT_MIN_SIZE))
