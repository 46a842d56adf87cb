"""`refine`: the passes over a pack (split, absorb, repair in parallel, judge again), `RefineOptions`,
`refine_pack` (the refined pack judged again)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi

from .. import mesh
from ..errors import InputError
from ..options import with_fields
from .evolve import SHAPE_TARGETS, evolve, fit_sphere_mesh
from .repair import MARGIN, Refined, absorb_fragment, largest_piece, regrow, repair_grain, split_fused_grain

__all__ = ["RefineOptions", "refine", "refine_pack"]


class _Grid:
    """What judging a pass's grains needs of the pack's grid and does not change between passes: the voxels
    next to the wall and those on a seam through disagreeing content (what `grainforge.generate.wall_flags`
    and `seam_flags` count), and the error map."""

    def __init__(self, pack, errors):
        from ..generate import near_wall

        self.wall = near_wall(pack.mask)
        self.seam = np.asarray(pack.seam) >= 1.0
        self.errors = errors

    def flags(self, labels, objs, which):
        """(seam_cut, wall_cut) per label of ``labels`` (length ``labels.max()``), computed for the grains
        ``which`` in their boxes ``objs`` as `grainforge.generate.with_labels` computes them over the grid."""
        from ..generate import seam_cut

        n = int(labels.max())
        on_seam, sizes, wall = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, bool)
        for lab in which:
            sl = objs[lab - 1]
            m = labels[sl] == lab
            on_seam[lab - 1] = np.count_nonzero(self.seam[sl] & m)
            sizes[lab - 1] = np.count_nonzero(m)
            wall[lab - 1] = (self.wall[sl] & m).any()
        return seam_cut(on_seam, sizes), wall


def _judge(sample, pack, labels, objs, which, quantile, workers, grid: _Grid):
    """The defects among grains ``which`` of ``labels`` (the others are not measured again); ``objs``
    the labels' `find_objects`. Only the grains' boxes are visited, not the grid."""
    from dataclasses import replace

    from ..mismatch import find_defects

    which = sorted(int(lab) for lab in which if lab - 1 < len(objs) and objs[lab - 1] is not None)
    only = np.zeros(labels.shape, np.int32)
    kept = [None] * len(objs)
    for lab in which:
        sl = objs[lab - 1]
        only[sl][labels[sl] == lab] = lab
        kept[lab - 1] = sl
    n = max(which, default=0)
    kept = kept[:n]
    seam_cut, wall_cut = grid.flags(only, kept, which)
    judged = replace(pack, labels=only, seam_cut=seam_cut, wall_cut=wall_cut, table=None)
    return find_defects(sample, judged, quantile=quantile, workers=workers, errors=grid.errors, objects=kept)


#: targets are drawn until one lies inside the scan's typical set (log density above the shape test's
#: threshold), at most this many times: a target in the tail would leave the repaired grain an outlier
TARGET_TRIES = 16


def _target(sample, volume: float, threshold: float, rng) -> dict:
    """Target descriptors for a grain of ``volume``: a draw from the scan's distribution conditioned on the
    volume (`grainforge.sample.Sample.draw`), the first of `TARGET_TRIES` whose log density is at least
    ``threshold`` (the last when none is)."""
    names = sample.shape_names
    drawn = sample.draw(TARGET_TRIES, size=volume, rng=rng)
    X = drawn.matrix(names)
    ok = np.flatnonzero(sample.logpdf(X) >= threshold)
    i = int(ok[0]) if ok.size else TARGET_TRIES - 1
    return {"volume": volume, **{k: float(drawn[k][i]) for k in SHAPE_TARGETS + ("convexity",)}}


def _box(labels, lab, sl):
    """The bounding box of grain ``lab``'s voxels inside ``sl`` (as `scipy.ndimage.find_objects` gives it;
    None when it has none there)."""
    m = labels[sl] == lab
    if not m.any():
        return None
    out = []
    for ax in range(m.ndim):
        hit = np.flatnonzero(m.any(axis=tuple(a for a in range(m.ndim) if a != ax)))
        out.append(slice(sl[ax].start + int(hit[0]), sl[ax].start + int(hit[-1]) + 1))
    return tuple(out)


def _union(a, b):
    if a is None or b is None:
        return a if b is None else b
    return tuple(slice(min(x.start, y.start), max(x.stop, y.stop)) for x, y in zip(a, b))


@dataclass
class _Pass:
    """What the passes of one `refine` share and change in place: the labels, their boxes (``objs``, as
    `scipy.ndimage.find_objects` gives them, kept up to date: every change is inside a known box, so the grid
    is never searched for boxes again), the counts and the records of the repairs."""

    sample: object
    pack: object
    labels: np.ndarray
    sp: np.ndarray
    objs: list
    rng: np.random.Generator
    threshold: float
    options: RefineOptions
    workers: int | None = None
    progress: bool = False
    counts: dict = field(default_factory=lambda: dict.fromkeys(("split", "trimmed", "merged", "removed", "dropped"), 0))
    repairs: list = field(default_factory=list)
    tried: set = field(default_factory=set)


def _split_fused(st: _Pass, defects, touched: set, smallest: float) -> None:
    """Split the fused grains of ``defects`` at their waists (`split_fused_grain`)."""
    labels, objs = st.labels, st.objs
    nxt = int(labels.max()) + 1
    for lab in (int(x) for x in defects.labels[defects.fused]):
        if objs[lab - 1] is None:
            continue
        sl = objs[lab - 1]
        n, cut = split_fused_grain(labels, lab, sl, nxt, smallest / st.sp.prod())
        objs[lab - 1] = _box(labels, lab, sl)
        objs.extend(_box(labels, new, sl) for new in range(nxt, nxt + n))
        if n or cut:
            touched.update([lab, *range(nxt, nxt + n)])
        nxt += n
        st.counts["split"] += int(n > 0)
        st.counts["trimmed"] += cut


def _absorb_fragments(st: _Pass, defects, touched: set) -> None:
    """Join the fragments of ``defects`` to the neighbour they share most face with, or remove them."""
    labels, objs = st.labels, st.objs
    for lab in (int(x) for x in defects.labels[defects.fragment]):
        if objs[lab - 1] is None or not (labels[objs[lab - 1]] == lab).any():
            continue
        kind, into = absorb_fragment(labels, lab, objs[lab - 1])
        if into:
            objs[into - 1] = _union(objs[into - 1], objs[lab - 1])
        objs[lab - 1] = None
        st.counts[kind] += 1
        touched.discard(lab)
        if into:
            touched.add(into)


def _repair_tasks(st: _Pass, defects):
    """One `repair_grain` task per shape outlier of ``defects`` (its mask, the free voxels around it, a drawn
    target), and the box each is written back into. Targets are drawn here, in order, so the pack does not
    depend on the number of workers."""
    labels, o = st.labels, st.options
    tasks, boxes = [], []
    for lab in (int(x) for x in defects.labels[defects.shape]):
        sl = st.objs[lab - 1] if lab - 1 < len(st.objs) else None
        if sl is None or not (labels[sl] == lab).any():
            continue
        big = tuple(slice(max(s.start - MARGIN, 0), min(s.stop + MARGIN, size)) for s, size in zip(sl, labels.shape))
        mask = labels[big] == lab
        free = ((labels[big] == 0) | mask) & st.pack.mask[big]
        target = _target(st.sample, float(mask.sum() * st.sp.prod()), st.threshold, st.rng)
        tasks.append((lab, mask, free, st.sp, o.subdivisions, target, o.tol, o.max_steps))
        boxes.append(big)
    return tasks, boxes


def _write_repair(st: _Pass, big, record, inside, at_wall: bool, smallest: float) -> bool:
    """Write one repaired grain back into its box; False when it is not written (it would lose half of
    itself to its neighbours, away from the wall)."""
    sub = st.labels[big]
    lab = record["label"]
    mask = sub == lab
    new = largest_piece(inside & ((sub == 0) | mask) & st.pack.mask[big])
    if new.sum() < 0.5 * mask.sum():  # the repaired grain would lose half of itself to its neighbours
        if not at_wall:
            record.update(after=None, converged=False)
            return False
        # a piece the container cut (a slab under a flat end): the whole grain of its shape does not fit
        # where the piece was; it stays, smaller, when it is still a grain, else the piece goes
        if new.sum() * st.sp.prod() < smallest:
            sub[mask] = 0
            st.objs[lab - 1] = None
            st.counts["dropped"] += 1
            record.update(voxels=0, kept=False, dropped=True)
            return False
        record["shrunk"] = True
    elif st.options.keep_volume:  # its voxel count back: placing it (stepped, shrunk, clipped) cost it voxels
        new = regrow(new, ((sub == 0) | mask) & st.pack.mask[big], int(mask.sum()))
    sub[mask & ~new] = 0
    sub[new] = lab
    st.objs[lab - 1] = _box(st.labels, lab, big)
    record.update(voxels=int(new.sum()), kept=False)
    return True


def _one_pass(st: _Pass, defects):
    """Split the fused grains, absorb the fragments, repair the shape outliers of ``defects`` in
    ``st.labels`` (in place). Returns the grains made or changed, and the grains whose shape was rewritten."""
    from ..mismatch import fragment_size
    from ..parallel import pmap

    del st.objs[int(st.labels.max()) :]  # as find_objects: no entries past the largest label left
    touched = set()
    smallest = fragment_size(st.sample)
    _split_fused(st, defects, touched, smallest)
    _absorb_fragments(st, defects, touched)
    # each shape outlier's repair is computed on its own mask alone (no other repair writes into a grain's
    # voxels), so the repairs run in parallel and are written back in order
    tasks, boxes = _repair_tasks(st, defects)
    wall = dict(zip((int(x) for x in defects.labels), np.asarray(defects.wall, bool)))
    reshaped = set()
    done = pmap(repair_grain, tasks, workers=st.workers, progress=st.progress, desc="refine")
    for big, (record, inside) in zip(boxes, done):
        st.repairs.append(record)
        st.tried.add(record["label"])
        if inside is not None and _write_repair(st, big, record, inside, wall[record["label"]], smallest):
            touched.add(record["label"])
            reshaped.add(record["label"])
    return touched, reshaped


def _warm(subdivisions: int, spacing) -> None:
    """Run every compiled kernel and lazy import a pass uses once, on a small cube, in this process: worker
    processes are forked from it pass after pass and inherit them, instead of each loading numba's cache,
    trimesh and the icosphere again (about a second a worker a pass on this machine)."""
    from ..descriptors import describe
    from ..mismatch import waist_depth

    cube = np.zeros((10, 10, 10), bool)
    cube[2:8, 2:8, 2:8] = True
    v, f, _ = fit_sphere_mesh(cube, spacing=spacing, subdivisions=subdivisions)
    d = mesh.descriptors(v, f)
    evolve(v, f, {"volume": d["volume"], "sphericity": 0.5, "elongation": 0.5, "flatness": 0.5}, max_steps=2)
    mesh.rasterize(v, f, cube.shape, spacing=spacing)
    describe(cube.astype(np.int32), spacing=spacing, workers=1)
    waist_depth(cube)


@dataclass(frozen=True)
class RefineOptions:
    """How `refine` repairs a pack, checked when made.

    Parameters
    ----------
    tol : float
        A repaired grain is done when its sphericity, elongation and flatness are this close to its targets.
    max_steps : int
        Evolution steps per grain.
    subdivisions : int
        Icosphere subdivisions of the grain meshes (3: 642 vertices), 1 to 5.
    passes : int
        Passes: each after the first judges again the grains the one before made or changed.
    quantile : float
        The defect test's false-alarm rate (`grainforge.mismatch.find_defects`), in (0, 0.5).
    keep_volume : bool
        A repaired grain that placing cost voxels (stepped away from a neighbour, shrunk toward its free part,
        clipped) grows back to its voxel count into the void around it (`regrow`).
    """

    tol: float = 0.03
    max_steps: int = 30
    subdivisions: int = 3
    passes: int = 8
    quantile: float = 0.05
    keep_volume: bool = True

    def __post_init__(self):
        if not (np.isfinite(self.tol) and self.tol > 0):
            raise InputError(f"refine tol must be a positive number, got {self.tol!r}")
        for name, lo, hi in (("max_steps", 1, None), ("subdivisions", 1, 5), ("passes", 1, None)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi and v > hi):
                rng = f"{lo} to {hi}" if hi else f"at least {lo}"
                raise InputError(f"refine {name} must be a whole number {rng}, got {v!r}")
        if not 0 < self.quantile < 0.5:
            raise InputError(f"refine quantile must be in (0, 0.5), got {self.quantile!r}")


def refine(
    sample, pack, defects, *, options: RefineOptions | None = None, rng=None, workers=None, progress=False, **fields
) -> Refined:
    """Repair a generated ``pack``'s ``defects`` (`grainforge.mismatch.find_defects`); see the module.

    After the first pass, the grains a pass made or changed (split halves, grains a fragment joined, repaired
    grains) are judged again and repaired in turn; a grain whose fit failed is not tried again.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their distribution (the targets are drawn from it).
    pack : Pack
        The generated pack.
    defects : Defects
        Its defects.
    options : RefineOptions, optional
        Tolerance, steps, subdivisions, passes, quantile, keep_volume; default `RefineOptions()`.
    rng : None, int or numpy.random.Generator
        The targets' draws.
    workers : int, optional
        Processes computing the repairs (None: the CPUs available); the result does not depend on it.
    progress : bool
        A progress bar over each pass's repairs.
    **fields
        `RefineOptions` fields to replace (``passes=3``, ``tol=0.05``, ...).

    Returns
    -------
    Refined
        The refined labels (relabelled 1..n) with a record of every change (a grain repaired in two passes
        has two records).
    """
    from ..mismatch import shape_threshold

    o = with_fields(RefineOptions, options, fields, owner="refine")
    t0 = time.perf_counter()
    if pack.labels.ndim != 3:
        raise InputError("refine works on 3D packs")
    labels = pack.labels.astype(np.int64, copy=True)
    st = _Pass(
        sample, pack, labels, np.asarray(pack.spacing, float), list(ndi.find_objects(labels)),
        np.random.default_rng(rng), shape_threshold(sample, o.quantile), o, workers, progress,
    )  # fmt: skip
    grid = _Grid(pack, defects.error_map) if o.passes > 1 else None
    if workers != 1 and np.count_nonzero(defects.shape) > 1:
        _warm(o.subdivisions, st.sp)
    touched, reshaped, changed = set(), set(), set()
    for n in range(int(o.passes)):
        if n:  # judge again the grains the last pass made or changed, and only those
            touched = [lab for lab in touched if lab not in st.tried or lab in reshaped]
            if not touched:
                break
            defects = _judge(sample, pack, labels, st.objs, touched, o.quantile, workers, grid)
        touched, reshaped = _one_pass(st, defects)
        changed |= touched
    counts, repairs = st.counts, st.repairs
    # relabelled 1..n in order (as skimage's relabel_sequential, by a lookup table: no sort of the grid)
    present = np.bincount(labels.ravel(), minlength=int(pack.labels.max()) + 1) > 0
    present[0] = False
    fw = np.cumsum(present)
    fw[~present] = 0
    out = fw[labels]
    original = np.flatnonzero(np.bincount(pack.labels.ravel())[1:]) + 1
    same = original[~np.isin(original, np.fromiter(changed, np.int64, len(changed)))]
    now = fw[same] if same.size else np.zeros(0, np.int64)
    unchanged = {int(a): int(b) for a, b in zip(now, same) if a > 0}
    return Refined(
        labels=out.astype(np.int32),
        split=counts["split"],
        merged=counts["merged"],
        removed=counts["removed"],
        repairs=repairs,
        seconds=time.perf_counter() - t0,
        unchanged=unchanged,
        trimmed=counts["trimmed"],
        dropped=counts["dropped"],
    )


def refine_pack(sample, pack, defects, *, quantile: float = 0.05, **options):
    """`refine` a pack, then judge it again: the refined pack, its defects and a summary against the scan.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    pack : Pack
        The generated pack.
    defects : Defects
        The pack's (`grainforge.mismatch.find_defects`).
    quantile : float
        The defect test's false-alarm rate.
    **options
        Keywords of `refine` (``rng``, ``tol``, ``max_steps``, ``subdivisions``, ``passes``, ``workers``, ...).

    Returns
    -------
    refined : Pack
    after : Defects
        The refined pack's defects (the grains refine left as they were keep their measurements).
    result : Refined
    summary : dict
        `Refined.summary` with the shape KS distances before and after, the scan's halves', whether each is met,
        and the defect counts before and after.
    """
    from ..generate import with_labels
    from ..metrics import ks_between_halves
    from ..mismatch import find_defects

    res = refine(sample, pack, defects, quantile=quantile, **options)
    refined = with_labels(pack, res.labels)
    after = find_defects(sample, refined, quantile=quantile, known=(defects, res.unchanged))
    halves = ks_between_halves(sample.table, sample.shape_names, rows=sample.distribution_rows)
    s = res.summary()
    s.update(
        {
            "ks_before": defects.ks,
            "ks_after": after.ks,
            "ks_scan_halves": halves,
            "ks_met": {k: bool(after.ks[k] < max(0.05, halves[k])) for k in after.ks},
            "seconds_per_grain": res.seconds / max(len(res.repairs), 1),
            "refine_seconds": res.seconds,
            "defective_before": defects.summary()["defective"],
            "defective_after": after.summary()["defective"],
            "grains_before": len(defects.labels),
            "grains_after": int(refined.labels.max()),
            "after": {r: int(getattr(after, r).sum()) for r in ("shape", "fused", "fragment")},
        }
    )
    return refined, after, res, s
