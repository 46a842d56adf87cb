"""Naming the grains of a pasted pack: the scan's watershed, or the pasted ids merged."""

from __future__ import annotations

import numpy as np

from .cut import seam_flags
from .grains import contact_limit, contacts, one_piece_per_label
from .options import GenerateOptions
from .paste import Pasted, Problem
from .wall import enforce_hard

__all__ = []


def name_grains(problem: Problem, canvas: Pasted, opts: GenerateOptions):
    """Name the pack's grains (``opts.relabel``) and flag those a seam cut; the hard data enforced.
    Returns (labels, seam_cut per label, hard_mismatch)."""
    from skimage.segmentation import relabel_sequential

    mask, hard, labels, ndim = problem.mask, problem.hard, canvas.labels, problem.mask.ndim
    hard_mismatch = None
    if opts.relabel == "pasted":
        # grains split by a seam: two pieces from different patches whose shared face is wider than
        # any contact between two real grains of the scan are one grain cut in two
        grains = canvas.grains
        limit = contact_limit(problem.ti_labels, quantile=opts.contact_quantile)
        pairs, faces = contacts(labels)
        if len(pairs):
            size = np.bincount(labels.ravel())
            rel = faces / np.minimum(size[pairs[:, 0]], size[pairs[:, 1]]) ** ((ndim - 1) / ndim)
            patch = np.asarray(canvas.patch_of)
            for (a, b), r in zip(pairs, rel):
                if patch[a] != patch[b] and r > limit:
                    grains.union(int(a), int(b))
        roots = grains.roots()
        final, fw, _ = relabel_sequential(roots[labels])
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
        from ..split import split_grains

        solid = labels > 0
        if hard is not None:
            solid, hard_mismatch = enforce_hard(solid, hard, mask)
        final = split_grains(solid, **problem.split) if solid.any() else np.zeros(mask.shape, np.int32)
        if hard is not None:  # an isolated hard solid voxel is a speck to the watershed: put it back
            final, _ = enforce_hard(final, hard, mask)
        cut = seam_flags(final, canvas.seam)
    final, cut = one_piece_per_label(final, cut)
    return final, cut, hard_mismatch
