"""Re-simulation: each grain a seam crosses searched for again, alone, and replaced by whole training grains."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage as ndi

from .cut import seam_flags
from .grains import one_piece_per_label
from .options import GenerateOptions
from .paste import Pasted, Problem
from .search import coarse_candidates, coarse_ok, window_clear
from .smooth import fill_notches
from .wall import enforce_hard, wall_flags

__all__ = []

#: re-simulation of the grains seams cross (`_resimulate`): the whole training grains pasted in place of a
#: grain overlap it by at least this IoU (docs/benchmarks.md, "The measurements behind the constants")
RESIM_IOU = 0.4
#: ... and lose at most this fraction of their voxels to neighbours or the container (neighbours stay)
RESIM_CLIP = 0.1
#: the re-simulation window holds the grain's box plus this margin (voxels) on each side, at least the template
RESIM_MARGIN = 6
#: weight of the grain's own voxels (soft solid data) in the re-simulation search; 1 for the rest
RESIM_SOFT = 0.3
#: ... and put back at least this fraction of its solid, unless the pack keeps the training image's porosity
#: (docs/benchmarks.md, "The measurements behind the constants")
RESIM_FILL = 0.7
#: ``generate(refill=True)``: the re-simulation's IoU floor and clip, no solid rule; then `fill_notches`
REFILL_IOU = 0.3
REFILL_CLIP = 0.15


class _Pool:
    """The training grains a re-simulation may paste: per transform, each grain's box, size and whether it
    is whole (clear of the training image's faces, since a grain the scan's faces cut is not a grain's
    shape, and in one piece)."""

    def __init__(self, pool_labels, pool_solid, factor, levels, outside=None, cut=None, template=None, clear=None):
        self.labels, self.solid, self.factor = pool_labels, pool_solid, factor
        self._base = levels  # the patches' coarse levels: their spectra serve every window size
        self.outside = outside  # per transform: the voxels outside the sample's region, or None
        self.boxes = [ndi.find_objects(lab) for lab in pool_labels]
        self.sizes = [np.bincount(lab.ravel()) for lab in pool_labels]
        self.whole = []
        for lab, boxes in zip(pool_labels, self.boxes):
            w = np.zeros(len(boxes) + 1, bool)
            for i, sl in enumerate(boxes, start=1):
                w[i] = (
                    sl is not None
                    and all(s.start > 0 and s.stop < n for s, n in zip(sl, lab.shape))
                    and ndi.label(lab[sl] == i)[1] == 1
                )  # a 2D section of a grain may be in pieces
            if cut is not None:  # grains the region's boundary cuts (the sample's flags, label - 1)
                n = min(len(cut), len(w) - 1)
                w[1 : n + 1] &= ~np.asarray(cut[:n], bool)
            self.whole.append(w)
        # the patches' own window (``template``): its levels and clear origins are already at hand
        self._levels = {} if template is None else {tuple(template): levels}
        self._clear = {} if template is None or clear is None else {tuple(template): clear}

    def levels(self, window):
        """The coarse search levels for a window of this size (full-resolution voxels)."""
        if window not in self._levels:
            w = tuple(t // self.factor for t in window)
            self._levels[window] = [
                lev.for_template(
                    w,
                    None
                    if self.outside is None
                    else coarse_ok(self.clear(window)[j], self.factor, tuple(s - t + 1 for s, t in zip(lev.shape, w))),
                )
                for j, lev in enumerate(self._base)
            ]
        return self._levels[window]

    def clear(self, window):
        """Per transform, the full-resolution origins whose window of this size is inside the region
        (None without a region)."""
        if self.outside is None:
            return None
        if window not in self._clear:
            self._clear[window] = [window_clear(o, window) for o in self.outside]
        return self._clear[window]


def _window(sl, template, margin, factor, grid, pool: _Pool):
    """The re-simulation window around the box ``sl`` on a grid of shape ``grid``: (origin, size), the size
    the template or the box plus ``margin`` a side, a multiple of ``factor``; None when it does not fit the
    grid or a training image of the pool (rotations swap axes)."""
    W = tuple(int(-(-max(t, s.stop - s.start + 2 * margin) // factor) * factor) for t, s in zip(template, sl))
    if any(w > n for shape in (grid, *(lab.shape for lab in pool.labels)) for w, n in zip(W, shape)):
        return None
    o = tuple(int(np.clip((s.start + s.stop) // 2 - w // 2, 0, n - w)) for s, w, n in zip(sl, W, grid))
    return o, W


def _matches(labels, mask, pool: _Pool, o, W, R, soft, n_cand, k):
    """The ``k`` best training positions (transform, origin) for the window of size ``W`` at ``o``: every voxel
    of it known (the pack's phase) but ``R``, soft solid data of weight ``soft``; the coarse FFT search, then
    the ``n_cand`` best re-ranked at full resolution."""
    ndim = labels.ndim
    f = pool.factor
    win = tuple(slice(a, a + w) for a, w in zip(o, W))
    data = (labels[win] > 0).astype(np.float64)
    data[R] = 1.0
    weight = mask[win].astype(np.float64)
    weight[R] = soft
    coarse = coarse_candidates(pool.levels(W), weight, data, f, n_cand)
    # full resolution at the f^d offsets of the best: the SSD of a binary window is a . window + const
    a = weight * (1.0 - 2.0 * data)
    scored = set()
    span = tuple(w + f - 1 for w in W)
    subscripts = "abcdefgh"[:ndim] + "," + "abcdefgh"[:ndim] + "->"
    clear = pool.clear(W)
    for _, j, pc in coarse:
        ti = pool.solid[j]
        lim = tuple(s - w for s, w in zip(ti.shape, W))
        start = tuple(min(c * f, m) for c, m in zip(pc, lim))
        block = ti[tuple(slice(q, q + s) for q, s in zip(start, span))]
        for off in np.ndindex(*([f] * ndim)):
            p = tuple(min(q + d, m) for q, d, m in zip(start, off, lim))
            if clear is not None and not clear[j][p]:
                continue
            sub = block[tuple(slice(q - q0, q - q0 + w) for q, q0, w in zip(p, start, W))]
            scored.add((float(np.einsum(subscripts, a, sub)), j, p))  # einsum: no copy of the view
    return [(j, p) for _, j, p in sorted(scored)[: int(k)]]


@dataclass(frozen=True)
class ResimRules:
    """When a set of whole training grains replaces a grain a seam crosses (see `_resimulate`).

    Parameters
    ----------
    iou : float
        The set overlaps the grain by at least this IoU.
    max_clip : float
        None of its grains loses more than this share of its voxels to other grains or the container.
    fill : float
        It puts back at least this share of the grain's solid (unless the pack keeps its pore space anyway).
    margin : int
        Voxels on each side of the grain's box in the search window (when that is larger than the template).
    soft : float
        The weight of the grain's own voxels as solid data in the search.
    n_cand : int
        Coarse candidates re-ranked at full resolution.
    porosity : float, optional
        The pore space the pack may keep when a set puts back less than ``fill`` (the training image's when None).
    """

    iou: float = RESIM_IOU
    max_clip: float = RESIM_CLIP
    fill: float = RESIM_FILL
    margin: int = RESIM_MARGIN
    soft: float = RESIM_SOFT
    n_cand: int = 8
    porosity: float | None = None


def _candidate_set(pool: _Pool, j: int, under, n_r: int):
    """The whole training grains of transform ``j`` that would replace the grain (``under``: the training
    labels under its ``n_r`` voxels): those lying at least half inside it, or else the one overlapping it best.
    Returns (their labels, IoU with the grain), or None when one is not whole."""
    size = pool.sizes[j]
    cnt = np.bincount(under, minlength=size.size)
    cnt[0] = 0
    ids = np.flatnonzero(cnt)
    if ids.size == 0:
        return None
    sel = ids[cnt[ids] >= 0.5 * size[ids]]
    if sel.size == 0:
        sel = ids[[int(np.argmax(cnt[ids] / (size[ids] + n_r - cnt[ids])))]]
    if not pool.whole[j][sel].all():
        return None
    inter, total = int(cnt[sel].sum()), int(size[sel].sum())
    return sel, inter / (total + n_r - inter)


def _plan(labels, mask, pool: _Pool, j: int, p, o, g: int, sel, max_clip: float, weak=None):
    """Where each grain of ``sel`` (transform ``j`` at training corner ``p``, window corner ``o``) goes in the
    pack: (pack box, voxels put, training label) each, and the voxels put in all; None when one leaves the
    grid or loses more than ``max_clip`` of itself. Neighbours are never changed (the pasted grains are
    clipped, not them) but those flagged in ``weak`` (per label: fragments a seam left, smaller than any whole
    training grain), which give up their voxels."""
    lab, size = pool.labels[j], pool.sizes[j]
    plan, put_total = [], 0
    for t in sel:
        tsl = pool.boxes[j][t - 1]
        psl = tuple(slice(b.start - q + c, b.stop - q + c) for b, q, c in zip(tsl, p, o))
        if any(b.start < 0 or b.stop > n for b, n in zip(psl, labels.shape)):
            return None
        there = labels[psl]
        free = (there == 0) | (there == g)
        if weak is not None:
            free |= (there < weak.size) & weak[np.minimum(there, weak.size - 1)]
        put = (lab[tsl] == t) & free & mask[psl]
        n_put = int(np.count_nonzero(put))
        if size[t] - n_put > max_clip * size[t]:
            return None
        put_total += n_put
        plan.append((psl, put, t))
    return plan, put_total


def _best_replacement(
    labels, mask, pool: _Pool, g: int, placed, k: int, rules: ResimRules, room, weak=None, place=None
):
    """The best set of whole training grains for grain ``g`` in the window ``placed`` (origin, size): the
    highest IoU among the ``k`` best matches that pass ``rules``; ``room(n_r, put)`` says whether the pack's
    solid allows a set that puts back less than ``rules.fill``. Returns (IoU, plan, transform, shift, solid
    put back, n_r) or None."""
    o, size = placed
    R = labels[tuple(slice(a, a + w) for a, w in zip(o, size))] == g
    n_r = int(np.count_nonzero(R))
    best = None
    for j, p in _matches(labels, mask, pool, o, size, R, rules.soft, rules.n_cand, k):
        found = _candidate_set(pool, j, pool.labels[j][tuple(slice(q, q + w) for q, w in zip(p, size))][R], n_r)
        if found is None or found[1] < rules.iou or (best is not None and found[1] <= best[0]):
            continue
        planned = _plan(labels, mask if place is None else place, pool, j, p, o, g, found[0], rules.max_clip, weak)
        if planned is None:
            continue
        plan, put_total = planned
        if put_total >= rules.fill * n_r or room(n_r, put_total):
            best = (found[1], plan, j, tuple(c - q for c, q in zip(o, p)), put_total, n_r)
    return best


def _drop_specks(labels, pasted_ids, min_size: int) -> None:
    """A clipped grain may fall into pieces: its specks smaller than any training grain go to void."""
    pasted = set(pasted_ids)
    for g, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is None or g not in pasted:
            continue
        pieces, n = ndi.label(labels[sl] == g)
        if n > 1:
            sizes = np.bincount(pieces.ravel())
            small = sizes < min_size
            small[0] = False
            small[int(np.argmax(sizes[1:])) + 1] = False
            labels[sl][small[pieces]] = 0


def _resimulate(labels, mask, seam, pool: _Pool, template, k, rng, *, rules=ResimRules(), cut=None, place=None):
    """Re-simulate every grain a seam crosses or the pasting cut (``cut``, per label - 1; not touching the wall)
    as whole training grains.

    For each such grain, in random order: a window around it (the template, or the grain's box plus
    ``rules.margin`` voxels on each side if larger) is searched for in the training image like a patch (the
    coarse FFT search, then the ``rules.n_cand`` best re-ranked at full resolution), every voxel of the window
    known except the grain's own, which count as soft solid data (weight ``rules.soft``). At each of the ``k``
    best places, the whole training grains lying at least half inside the grain's voxels (or else the one
    overlapping it best: the grain is part of a training grain) are a candidate set. A set replaces the
    grain when

    - it overlaps the grain by an IoU of at least ``rules.iou``,
    - none of its grains loses more than ``rules.max_clip`` of its voxels to other grains or the container
      (neighbours are never changed: the pasted grains are clipped, not them; only fragments a seam left,
      smaller than any whole training grain and waiting for their own turn, give way), and
    - it puts back at least ``rules.fill`` of the grain's solid, unless the pack then still has no more pore
      space than ``rules.porosity`` (the training image's, by default): replacing a grain two half-grains
      fused into by one real grain leaves a hole, and holes may only spend the pack's excess solid;

    of the sets that pass, the best overlap wins. The seam map is cleared on the pasted grains' voxels.
    ``labels`` and ``seam`` are changed in place. ``place`` (default ``mask``) is where pasted grains may go; a
    grain holding a voxel of ``mask`` outside it is not re-simulated.

    Returns the labels (pieces smaller than the training image's smallest grain, split off a clipped grain,
    become void), the per-label flags of pasted grains, how many grains were replaced, and the placements
    (label, transform, training label, shift with pack index = training index + shift).
    """
    template = tuple(template)
    crossed = seam_flags(labels, seam, fraction=0.0, min_voxels=1)
    if cut is not None:
        crossed[: len(cut)] |= np.asarray(cut[: len(crossed)], bool)
    flagged = np.flatnonzero(crossed & ~wall_flags(labels, mask)) + 1
    if place is not None:  # a block: grains holding its neighbours' voxels are theirs, not re-simulated here
        theirs = np.zeros(crossed.size + 1, bool)
        theirs[np.unique(labels[mask & ~place])] = True
        flagged = flagged[~theirs[flagged]]
    boxes = ndi.find_objects(labels)
    nxt = int(labels.max()) + 1
    pasted_ids, placements = [], []  # placements: (label, transform, training grain, shift)
    replaced = 0
    min_size = min(int(s[1:][s[1:] > 0].min()) for s in pool.sizes)
    solid = [int(np.count_nonzero(labels))]
    porosity = rules.porosity if rules.porosity is not None else float(np.mean(pool.labels[0] == 0))
    solid_floor = (1.0 - porosity) * np.count_nonzero(mask)

    def room(n_r, put_total):
        return solid[0] - n_r + put_total >= solid_floor

    # the fragments a whole grain may take the place of: flagged and smaller than any whole training grain
    smallest = _smallest_whole(pool)
    weak = np.zeros(int(labels.max()) + 1, bool)
    weak[flagged] = np.bincount(labels.ravel(), minlength=weak.size)[flagged] < smallest
    for g in rng.permutation(flagged):
        sl = boxes[g - 1]
        if sl is None or not np.any(labels[sl] == g):  # gone: a whole grain took its place
            continue
        placed = _window(sl, template, rules.margin, pool.factor, labels.shape, pool)
        best = None if placed is None else _best_replacement(labels, mask, pool, g, placed, k, rules, room, weak, place)
        if best is None:
            continue
        _, plan, j, shift, put_total, n_r = best
        view = labels[sl]
        view[view == g] = 0
        solid[0] += put_total - n_r
        for i, (psl, put, t) in enumerate(plan):
            gid = g if i == 0 else nxt
            nxt += i > 0
            labels[psl][put] = gid
            seam[psl][put] = 0.0
            pasted_ids.append(gid)
            placements.append((gid, j, int(t), shift))
        replaced += 1
        weak[g] = False
    _drop_specks(labels, pasted_ids, min_size)
    flags = np.zeros(int(labels.max()) + 1, bool)
    flags[pasted_ids] = True
    return labels, flags, replaced, placements


def _smallest_whole(pool: _Pool) -> int:
    """Voxels of the training image's smallest whole grain (over the pool's transforms)."""
    return min(int(size[whole & (size > 0)].min(initial=size.max())) for size, whole in zip(pool.sizes, pool.whole))


def _drop_fragments(labels, mask, flags, pool: _Pool) -> int:
    """The pieces seams left that no whole grain replaced and that are smaller than the training image's
    smallest whole grain (not touching the container) become void: they are no grain of the material.
    ``labels`` is changed in place; ``flags`` (per label) are the seam-cut grains. Returns how many went."""
    smallest = _smallest_whole(pool)
    n = int(labels.max()) + 1
    size = np.bincount(labels.ravel(), minlength=n)
    walled = np.zeros(n, bool)
    walled[1:] = wall_flags(labels, mask)[: n - 1]
    drop = np.zeros(n, bool)
    k = min(n, flags.size)
    drop[:k] = flags[:k] & (size[:k] > 0) & (size[:k] < smallest) & ~walled[:k]
    drop[0] = False
    labels[drop[labels]] = 0
    return int(drop.sum())


def resimulate_seam_grains(problem: Problem, canvas: Pasted, opts: GenerateOptions, final, cut, rng):
    """Re-simulate the grains a seam crosses or cut as whole training grains (`_resimulate`), the fragments
    left smaller than any whole grain made void (`_drop_fragments`); with ``refill``, the freed solid back into
    the grains (`fill_notches`). Returns (labels, seam_cut, re-simulated count)."""
    from skimage.segmentation import relabel_sequential

    hard, mask = problem.hard, problem.mask
    pool = _Pool(
        problem.pool_labels, problem.pool_solid, problem.factor, problem.coarse, outside=problem.pool_outside,
        cut=problem.ti_cut, template=problem.template, clear=problem.clear,
    )  # fmt: skip
    rules = ResimRules(iou=REFILL_IOU, fill=0.0, max_clip=REFILL_CLIP) if opts.refill else ResimRules()
    rules = replace(rules, porosity=problem.ti_porosity)
    final, pasted_whole, resimulated, _ = _resimulate(
        final, mask, canvas.seam, pool, problem.template, max(int(opts.k), 8), rng, rules=rules,
        cut=cut, place=None if problem.frozen is None else mask & ~problem.frozen,
    )  # fmt: skip
    flags = np.zeros(max(pasted_whole.size, cut.size + 1), bool)  # per label, seam_cut as it was
    flags[1 : cut.size + 1] = cut
    flags[: pasted_whole.size] &= ~pasted_whole  # a whole training grain: no seam runs through it
    _drop_fragments(final, mask, flags, pool)
    if opts.refill:
        fill_notches(final, mask, problem.ti_porosity)
    if hard is not None:
        final, _ = enforce_hard(final, hard, mask)
    final, fw, _ = relabel_sequential(final)
    cut = np.zeros(int(final.max()), bool)
    new_ids = np.asarray(fw[np.arange(flags.size)])
    cut[new_ids[new_ids > 0] - 1] = flags[new_ids > 0]
    final, cut = one_piece_per_label(final, cut)
    return final, cut, resimulated
