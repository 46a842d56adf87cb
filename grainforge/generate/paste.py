"""Pasting: the grid visited patch by patch, each matched, cut and merged with what is there."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError
from .cut import CUT_FRACTION, MERGE_FRACTION, overlap_cut
from .grains import GrainIds
from .options import GenerateOptions, auto_sizes, per_axis
from .search import SearchLevel, block_mean, coarse_candidates, coarse_ok, training_labels, transforms, window_clear
from .smooth import blend_ramp, signed_distance

__all__ = []


def _starts(n: int, t: int, step: int) -> list[int]:
    s = list(range(0, max(n - t, 0) + 1, step))
    if s[-1] != n - t:
        s.append(n - t)
    return s


@dataclass
class Problem:
    """What the steps of `generate` share: the grid, the sizes, the pattern pool and the hard data."""

    mask: np.ndarray
    spacing: tuple
    template: tuple
    overlap: tuple
    factor: int
    ti_labels: np.ndarray
    ti_porosity: float
    pool_labels: list
    pool_solid: list
    coarse: list
    pool_outside: list | None
    clear: list | None
    ti_cut: np.ndarray | None
    hard: np.ndarray | None
    split: dict
    #: a block of a blocked generation (`grainforge.generate.blocks`): the voxels its neighbours already hold,
    #: which stay as they are (the cut keeps them, the re-simulation places nothing there), and their labels
    frozen: np.ndarray | None = None
    prefill: np.ndarray | None = None


@dataclass
class Pasted:
    """The grid after the patches: provisional labels, seam costs, disagreement counts and, for
    ``relabel="pasted"``, the union-find of the provisional grains with what the cuts took from them."""

    labels: np.ndarray
    seam: np.ndarray
    disagreement: np.ndarray
    grains: GrainIds
    losses: list
    patch_of: list
    patches: int


def make_problem(training, grid, opts: GenerateOptions, hard, spacing) -> Problem:
    """Check the grid, sizes and hard data against the training image and build the pattern pool."""
    ti_labels = training_labels(training)
    ndim = ti_labels.ndim
    sp = spacing if spacing is not None else getattr(training, "spacing", None)
    from ..io.images import check_spacing

    sp = check_spacing(sp, ndim)
    if isinstance(grid, np.ndarray) and grid.dtype == bool:
        mask = grid
    else:
        shape = tuple(int(s) for s in np.atleast_1d(grid))
        if len(shape) != ndim or min(shape) < 1:
            raise InputError(f"grid must be a {ndim}D shape or a boolean mask, got {grid!r}")
        mask = np.ones(shape, bool)
    if mask.ndim != ndim:
        raise InputError(f"grid is {mask.ndim}D, the training image {ndim}D")
    if not mask.any():
        raise InputError("grid mask has no true voxel: nothing to fill")
    asked_template, asked_overlap, levels = opts.template, opts.overlap, int(opts.levels)
    if asked_template == "auto":
        asked_template = auto_sizes(training, levels=levels, grid=mask.shape)["template"]
    if asked_overlap == "auto":
        asked_overlap = tuple(max(t // 4, 1) for t in per_axis(asked_template, ndim, "template"))
    template = per_axis(asked_template, ndim, "template")
    try:
        overlap = tuple(int(x) for x in np.broadcast_to(np.asarray(asked_overlap), (ndim,)))
    except (ValueError, TypeError):
        raise InputError(f"overlap must be one number or {ndim} (one per axis), got {asked_overlap!r}") from None
    if any(o < 1 or o >= t for o, t in zip(overlap, template)):
        raise InputError(f"overlap {asked_overlap!r} must be at least 1 and smaller than the template {template}")
    if any(g < t for g, t in zip(mask.shape, template)):
        raise InputError(f"grid {mask.shape} is smaller than the template {template} along some axis")
    if any(s < t for s, t in zip(ti_labels.shape, template)):
        raise InputError(f"template {template} is larger than the training image {ti_labels.shape}")
    split = opts.split
    if split is None:
        # the scan's split as it was run: "auto" h and sigma resolved to the voxels the scan's grains gave
        meta = getattr(training, "meta", {}) or {}
        used = dict(meta.get("params", {}) or {})
        used.update({k: v for k, v in (meta.get("split") or {}).items() if k in ("h", "sigma")})
        split = {k: used[k] for k in ("h", "sigma", "min_size") if k in used and not isinstance(used[k], str)}
    factor = 2 ** (levels - 1)
    if any(t // factor < 2 for t in template):
        raise InputError(f"levels={levels} coarsens the template {template} below 2 voxels")
    if hard is not None:
        hard = np.asarray(hard)
        if hard.shape != mask.shape:
            raise InputError(f"hard data shape {hard.shape} differs from the grid {mask.shape}")
        if not np.isin(hard, (-1, 0, 1)).all():
            raise InputError("hard data must hold only -1 (unknown), 0 (void) and 1 (solid)")

    # the pattern pool: transformed training images, their spectra at the coarse level
    pool_labels = [np.ascontiguousarray(f(ti_labels)) for f in transforms(ndim, opts.symmetry)]
    pool_solid = [(lab > 0).astype(np.float64) for lab in pool_labels]
    coarse_template = tuple(t // factor for t in template)
    # the sample's region: training windows only inside it, its porosity, grains its boundary cuts
    region = getattr(training, "region", None)
    pool_outside = clear = ti_cut = None
    ti_porosity = float(np.mean(ti_labels == 0))
    if region is not None and not np.all(region):
        region = np.asarray(region, bool)
        pool_outside = [np.ascontiguousarray(~f(region)) for f in transforms(ndim, opts.symmetry)]
        clear = [window_clear(o, template) for o in pool_outside]
        if not any(c.any() for c in clear):
            raise InputError(
                f"the sample's region holds no {template} training window: a smaller template, or a larger "
                f"region ([input] region)"
            )
        ti_porosity = float(np.mean(ti_labels[region] == 0))
        table = getattr(training, "table", None)
        if table is not None:
            ti_cut = np.zeros(int(ti_labels.max()), bool)
            ti_cut[np.asarray(table["label"]) - 1] = np.asarray(table["border"], bool)
    coarse = [
        SearchLevel(
            block_mean(s, factor),
            coarse_template,
            None
            if clear is None
            else coarse_ok(clear[j], factor, tuple(a // factor - t + 1 for a, t in zip(s.shape, coarse_template))),
        )
        for j, s in enumerate(pool_solid)
    ]
    return Problem(
        mask, sp, template, overlap, factor, ti_labels, ti_porosity, pool_labels, pool_solid, coarse, pool_outside,
        clear, ti_cut, hard, split,
    )  # fmt: skip


def _origins(problem: Problem, path: str, rng) -> list:
    """The patches' corners along the path (raster, or shuffled for ``path="random"``), only those whose
    window holds some of the grid."""
    mask, template = problem.mask, problem.template
    steps = [t - o for t, o in zip(template, problem.overlap)]
    starts = [_starts(n, t, s) for n, t, s in zip(mask.shape, template, steps)]
    corners = itertools.product(*starts)
    origins = [o for o in corners if mask[tuple(slice(a, a + t) for a, t in zip(o, template))].any()]
    if path == "random":
        origins = [origins[i] for i in rng.permutation(len(origins))]
    return origins


def _window_of(position, template) -> tuple:
    return tuple(slice(a, a + t) for a, t in zip(position, template))


def _any_window(problem: Problem, rng) -> tuple[int, tuple]:
    """A training window at random (inside the sample's region when it has one): nothing to match yet."""
    template, clear = problem.template, problem.clear
    if clear is None:
        which = int(rng.integers(len(problem.pool_labels)))
        valid = tuple(s - t + 1 for s, t in zip(problem.pool_labels[which].shape, template))
        return which, tuple(int(rng.integers(v)) for v in valid)
    which = int(rng.choice([j for j, c in enumerate(clear) if c.any()]))
    spots = np.flatnonzero(clear[which])
    return which, tuple(int(v) for v in np.unravel_index(spots[int(rng.integers(spots.size))], clear[which].shape))


def _best_windows(problem: Problem, opts: GenerateOptions, weight, data) -> list:
    """The candidates to pick among: the coarse level's best, re-ranked at full resolution over the
    factor^d offsets of each, the ``k`` best (or all within ``1 + tol`` of the best), as (ssd, pool, corner)."""
    template, factor, clear = problem.template, problem.factor, problem.clear
    cands = coarse_candidates(problem.coarse, weight, data, factor, max(4 * int(opts.k), 16))
    scored = []
    for _, j, pc in cands:
        ti = problem.pool_solid[j]
        lim = tuple(s - t for s, t in zip(ti.shape, template))
        for off in np.ndindex(*([factor] * ti.ndim)):
            p = tuple(min(c * factor + o, m) for c, o, m in zip(pc, off, lim))
            if clear is not None and not clear[j][p]:
                continue
            scored.append((float(np.sum(weight * (ti[_window_of(p, template)] - data) ** 2)), j, p))
    scored = sorted(set(scored), key=lambda c: (c[0], c[1], c[2]))
    if opts.tol is not None:
        return [c for c in scored if c[0] <= (1.0 + opts.tol) * scored[0][0] + 1e-9]
    return scored[: int(opts.k)]


def _search(problem: Problem, opts: GenerateOptions, patch: dict, cut, rng):
    """The training window pasted at this patch: (pool index, corner, the cut when the choice computed it)."""
    win, known, inside = patch["win"], patch["known"], patch["inside"]
    data = patch["old_solid"].astype(np.float64)
    weight = known.astype(np.float64)
    if problem.hard is not None:
        hw = problem.hard[win]
        hk = (hw >= 0) & inside & ~known
        weight[hk] = opts.hard_weight
        data[hk] = hw[hk]
    if weight.sum() == 0 or not opts.match:
        return (*_any_window(problem, rng), None)
    among = _best_windows(problem, opts, weight, data)
    if opts.pick == "cheapest_cut" and known.any():
        cuts = [cut(j, p) for _, j, p in among]
        i = int(np.argmin([c[2] for c in cuts]))
        return among[i][1], among[i][2], cuts[i]
    _, which, pos = among[int(rng.integers(len(among)))]
    return which, pos, None


def _record_cut(canvas: Pasted, patch: dict, take_new, cost, new_solid) -> None:
    """The seam's cost on the known voxels either side of the cut, and where old and new disagree."""
    win, known = patch["win"], patch["known"]
    cut_edge = (ndi.binary_dilation(take_new) & known & ~take_new) | (ndi.binary_dilation(known & ~take_new) & take_new)
    canvas.seam[win][cut_edge] += cost[cut_edge].astype(np.float32)
    canvas.disagreement[win][known & (patch["old_solid"] != new_solid)] += 1


def _merge_across(canvas: Pasted, patch: dict, new_lab, new_solid, take) -> None:
    """``relabel="pasted"`` (or "auto"): old and new grains that occupy mostly the same overlap voxels are one grain
    (union-find); what the cut took from each grain is kept to judge it once the merges are known."""
    known, old_solid, old_lab = patch["known"], patch["old_solid"], canvas.labels[patch["win"]]
    ov = known & old_solid & new_solid
    pairs, counts = np.unique(np.stack([old_lab[ov], new_lab[ov]]), axis=1, return_counts=True)
    old_n = dict(zip(*np.unique(old_lab[known & old_solid], return_counts=True)))
    new_n = dict(zip(*np.unique(new_lab[known & new_solid], return_counts=True)))
    for (a, b), c in zip(pairs.T, counts):
        if c >= MERGE_FRACTION * max(old_n[a], new_n[b]):
            canvas.grains.union(int(a), int(b))
    lost_old = known & old_solid & take  # old voxels the new patch overwrites
    lost_new = known & new_solid & ~take & patch["inside"]  # new voxels the old content keeps
    for lost, mine, other, sizes in ((lost_old, old_lab, new_lab, old_n), (lost_new, new_lab, old_lab, new_n)):
        for g in np.unique(mine[lost]):
            here = lost & (mine == g)
            repl, cnt = np.unique(other[here], return_counts=True)
            canvas.losses.append((int(g), repl, cnt, max(3.0, CUT_FRACTION * sizes[g])))


def _write(canvas: Pasted, patch: dict, new_lab, new_solid, take, take_new, blend: float) -> None:
    """The new labels into the window: through a signed-distance blend across the seam, or as cut."""
    view, inside, old_solid = canvas.labels[patch["win"]], patch["inside"], patch["old_solid"]
    if blend > 0 and patch["known"].any() and take_new.any():
        alpha = blend_ramp(take, blend)
        alpha[patch["todo"]] = 1.0
        alpha[~inside] = 0.0
        mixed = (1.0 - alpha) * signed_distance(old_solid) + alpha * signed_distance(new_solid)
        prefer_new = alpha >= 0.5
        old_lab = view  # read whole by np.where before the window is written
        lab_b = np.where(prefer_new, np.where(new_solid, new_lab, old_lab), np.where(old_solid, old_lab, new_lab))
        lab_b[mixed >= 0] = 0
        touched = inside & (alpha > 0)
        if patch.get("frozen") is not None:
            touched &= ~patch["frozen"]
        view[touched] = lab_b[touched]
    else:
        view[take] = new_lab[take]


def _paste_one(problem: Problem, opts: GenerateOptions, canvas: Pasted, patch: dict, rng) -> None:
    """One patch: search, cut the overlap, name the new grains, write them."""
    template, hard, face = problem.template, problem.hard, patch["face"]
    known, old_solid = patch["known"], patch["old_solid"]
    hard_win = hard[patch["win"]] if hard is not None else None
    todo_neighbour = ndi.binary_dilation(patch["todo"]) & known  # the same for every candidate

    frozen = problem.frozen[patch["win"]] if problem.frozen is not None else None

    def cut(j, p):
        new_solid = problem.pool_labels[j][_window_of(p, template)] > 0
        return overlap_cut(old_solid, new_solid, known, todo_neighbour, face, hard_win, keep_old=frozen)

    which, pos, chosen = _search(problem, opts, patch, cut, rng)
    cand = problem.pool_labels[which][_window_of(pos, template)]
    new_solid = cand > 0
    if known.any():
        take_new, cost, _ = chosen if chosen is not None else cut(which, pos)
        _record_cut(canvas, patch, take_new, cost, new_solid)
    else:
        take_new = np.zeros(known.shape, bool)
    take = (take_new | patch["todo"]) & patch["inside"]
    if frozen is not None:
        take &= ~frozen
    # new ids for the candidate's grains
    cand_ids = np.unique(cand[new_solid])
    ids = canvas.grains.new(len(cand_ids))
    canvas.patch_of.extend([canvas.patches] * len(ids))
    lut = np.zeros(int(cand.max()) + 1, np.int64)
    lut[cand_ids] = ids
    new_lab = lut[cand]
    if known.any() and opts.relabel in ("pasted", "auto"):  # "auto" may name the grains as pasted
        _merge_across(canvas, patch, new_lab, new_solid, take)
    _write(canvas, patch, new_lab, new_solid, take, take_new, opts.blend)


def paste_patches(problem: Problem, opts: GenerateOptions, rng, progress: bool) -> Pasted:
    """Search and paste: visit the patches along the path; for each, find the training windows that best
    match what is already simulated (FFT, coarse to fine), pick one, paste it through the minimum-error
    cut of the overlap, blended across the seam; record the seam's cost and the disagreement."""
    mask, template = problem.mask, problem.template
    canvas = Pasted(
        labels=np.zeros(mask.shape, np.int32),  # provisional ids (int32: 4 bytes a voxel)
        seam=np.zeros(mask.shape, np.float32),
        disagreement=np.zeros(mask.shape, np.uint8),
        grains=GrainIds(),
        losses=[],  # (grain, ids that took its voxels, their counts, threshold): judged once merges are known
        patch_of=[-1],  # provisional grain id -> patch number
        patches=0,
    )
    filled = np.zeros(mask.shape, bool)
    if problem.prefill is not None:  # a block: its neighbours' grains, each a provisional grain of its own
        kept, inverse = np.unique(problem.prefill, return_inverse=True)
        new = np.asarray(canvas.grains.new(int(np.count_nonzero(kept))), np.int64)
        ids = np.concatenate([[0], new]) if kept[0] == 0 else new
        canvas.labels[...] = ids[inverse.reshape(mask.shape)]
        canvas.patch_of.extend([-2] * new.size)
        filled |= problem.frozen & mask
    # the window's faces: overlap voxels there border old content outside the window and stay old
    face = np.ones(template, bool)
    face[tuple(slice(1, -1) for _ in template)] = False
    origins = _origins(problem, opts.path, rng)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(origins), desc="generate", unit="patch")
    for origin in origins:
        win = _window_of(origin, template)
        inside = mask[win]
        todo = inside & ~filled[win]
        if bar is not None:
            bar.update()
        if not todo.any():
            continue
        patch = dict(win=win, inside=inside, known=filled[win] & inside, todo=todo, face=face)
        if problem.frozen is not None:
            patch["frozen"] = problem.frozen[win]
        patch["old_solid"] = canvas.labels[win] > 0
        _paste_one(problem, opts, canvas, patch, rng)
        filled[win] |= inside
        canvas.patches += 1
    if bar is not None:
        bar.close()
    canvas.labels[~mask] = 0
    return canvas
