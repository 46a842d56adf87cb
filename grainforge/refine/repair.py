"""One grain's repair: a fused grain split at its waist, a fragment absorbed, a shape outlier evolved, placed
where it fits among its neighbours (`place`) and grown back to its voxel count (`regrow`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi

from .. import mesh
from .evolve import SHAPE_TARGETS, evolve, fit_sphere_mesh

__all__ = ["Refined", "place", "regrow"]

MARGIN = 5  # voxels around a grain's box that its repaired shape may grow or be moved into


# ----------------------------------------------------------------------------------------------
# the pack
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Refined:
    """The refined pack's labels and what was done: grains split, merged, removed, repaired (one dict per
    repaired grain: label, before, target, after, steps, converged, refused, volume drift, voxels)."""

    labels: np.ndarray
    split: int
    merged: int
    removed: int
    repairs: list
    seconds: float
    unchanged: dict = field(
        default_factory=dict
    )  # refined label -> its label in the pack, for grains left as they were
    trimmed: int = 0  # small lobes cut off fused grains (made void)
    dropped: int = 0  # pieces the container cut that no whole grain of a scan grain's size fits: removed

    def summary(self) -> dict:
        """Counts of repairs by outcome, seconds, and the evolution's stability figures."""
        reps = self.repairs
        conv = [r["converged"] for r in reps]
        return {
            "split": self.split,
            "trimmed": self.trimmed,
            "merged": self.merged,
            "removed": self.removed,
            "dropped": self.dropped,
            "repaired": len(reps),
            "converged": float(np.mean(conv)) if reps else 0.0,
            "max_volume_drift_per_step": max([r["volume_drift"] for r in reps], default=0.0),
            "refused_steps": int(sum(r["refused"] for r in reps)),
            "steps_median": float(np.median([r["steps"] for r in reps])) if reps else 0.0,
        }


def split_fused_grain(labels, lab, sl, next_label, smallest: float = 0.0):
    """Split grain ``lab`` along its deepest waist. A lobe smaller than ``smallest`` voxels (the scan's
    smallest grain) is no grain: it is trimmed (made void) instead of becoming one, as a fragment would
    be merged back into the grain it came from and make it fused again. Returns (grains made, trimmed)."""
    from skimage.segmentation import watershed

    from ..mismatch import lobes

    m = labels[sl] == lab
    markers = lobes(m)
    if markers.max() < 2:
        return 0, 0
    dt = ndi.distance_transform_edt(m)
    parts = watershed(-dt, markers, mask=m)
    sizes = np.bincount(parts.ravel(), minlength=3)
    sub = labels[sl]
    made, trimmed = 0, 0
    big = 1 if sizes[1] >= sizes[2] else 2  # the larger lobe keeps the label
    for k in (1, 2):
        if k == big:
            continue
        if sizes[k] < smallest:
            sub[parts == k] = 0
            trimmed += 1
        else:
            sub[parts == k] = next_label + made
            made += 1
    return made, trimmed


def absorb_fragment(labels, lab, sl):
    """Merge grain ``lab`` into the neighbour it shares most faces with; remove it when it touches none."""
    big = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in sl)
    sub = labels[big]
    m = sub == lab
    ring = ndi.binary_dilation(m, structure=ndi.generate_binary_structure(m.ndim, 1)) & ~m
    neigh = sub[ring]
    neigh = neigh[neigh > 0]
    if neigh.size:
        into = int(np.bincount(neigh).argmax())
        sub[m] = into
        return "merged", into
    sub[m] = 0
    return "removed", 0


#: a fit from outside is used when its voxels cover the grain this well (Dice); a sheet that passed
#: through itself falls below
FIT_DICE = 0.85
#: else the balloon from the grain's deepest point, when it covers at least this much: it is the start of
#: a new grain of the target's shape at the outlier's place, not a copy of the outlier
BALLOON_DICE = 0.5
#: a repaired grain is moved and shrunk into the free space until it loses at most this share of itself
PLACE_LOSS = 0.03
#: width (voxels) of the blur along which a placed grain grows back to its voxel count (`regrow`)
REGROW_SIGMA = 1.0


def _fits(mask, verts, faces, spacing, floor: float = FIT_DICE) -> tuple[bool, float]:
    """Whether a fit covers the grain: Dice of its voxels with the grain's >= ``floor``. Returns (used, Dice)."""
    if not mesh.volume(verts, faces) > 0:
        return False, 0.0
    got = mesh.rasterize(verts, faces, mask.shape, spacing=spacing)
    dice = 2 * np.count_nonzero(got & mask) / max(int(got.sum() + mask.sum()), 1)
    return bool(dice >= floor), float(dice)


def _shifted(a: np.ndarray, d) -> np.ndarray:
    """``a`` moved by the integer voxel offset ``d`` (what leaves the box is lost, what enters is False)."""
    out = np.zeros_like(a)
    src = tuple(slice(max(-k, 0), n - max(k, 0)) for k, n in zip(d, a.shape))
    dst = tuple(slice(max(k, 0), n - max(-k, 0)) for k, n in zip(d, a.shape))
    out[dst] = a[src]
    return out


@dataclass(frozen=True)
class _Placed:
    verts: np.ndarray
    inside: np.ndarray  # voxels the mesh holds
    kept: np.ndarray  # those free
    volume: float  # the mesh's, voxels
    lost: float  # the share of its volume not kept


def _placed(verts, inside, volume, free) -> _Placed:
    kept = inside & free
    return _Placed(verts, inside, kept, volume, float(np.clip(1.0 - kept.sum() / max(volume, 1e-9), 0.0, 1.0)))


def place(verts, faces, free, *, spacing=(1.0, 1.0, 1.0), loss: float = PLACE_LOSS, tries: int = 10):
    """Fit a repaired grain's mesh into the ``free`` voxels (void or its own, inside the container) so
    that it is whole: while more than ``loss`` of its volume falls on taken voxels (a neighbour, the wall,
    the box's edge), step it one voxel away from them (a whole-voxel step: its voxels move with it, no new
    rasterisation); when a step does not help, shrink it toward its free part by the share lost. A grain
    the container cut thus becomes a whole grain, smaller.
    Returns (vertices, voxels it holds in the free space, the share of its volume lost).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    free : ndarray of bool
        Voxels the grain may take.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    loss : float
        The share of the grain's volume it may leave on taken voxels.
    tries : int
        Steps or shrinks at most.

    Returns
    -------
    tuple
        The placed vertices, their voxels and how it was placed.
    """
    sp = np.asarray(spacing, float)

    def at(v):
        return _placed(v, mesh.rasterize(v, faces, free.shape, spacing=sp), mesh.volume(v, faces) / sp.prod(), free)

    best = at(np.asarray(verts, float))
    stepping = True
    for _ in range(int(tries)):
        if best.lost <= loss or not best.kept.any():
            break
        taken = best.inside & ~free
        if stepping and taken.any():  # step away from what it overlaps, while that helps
            away = np.argwhere(best.kept).mean(0) - np.argwhere(taken).mean(0)
            if np.abs(away).max() > 0:
                d = np.rint(away / np.abs(away).max()).astype(int)
                moved = _placed(best.verts + d * sp, _shifted(best.inside, d), best.volume, free)
                stepping = moved.lost < best.lost - 1e-3
                best = moved if stepping else best
                continue
        c = np.argwhere(best.kept).mean(0) * sp  # shrink toward the centre of its free part
        best = at(c + np.cbrt(max(1.0 - best.lost, 0.3)) * (best.verts - c))
        stepping = True
    return best.verts, best.kept, best.lost


def repair_grain(task):
    """One shape outlier: fit (from outside, else from inside), evolve toward its target, rasterise.
    Returns its record and the voxels the repaired mesh holds (None when no fit covers the grain)."""
    lab, mask, free, sp, subdivisions, target, tol, max_steps = task
    for start, floor in (("outside", FIT_DICE), ("inside", BALLOON_DICE)):
        v, f, resid = fit_sphere_mesh(mask, spacing=sp, subdivisions=subdivisions, start=start)
        before = mesh.descriptors(v, f)
        ok, dice = _fits(mask, v, f, sp, floor)
        if ok:
            break
    record = {
        "label": lab,
        "before": before,
        "target": None,
        "after": None,
        "steps": 0,
        "converged": False,
        "refused": 0,
        "volume_drift": 0.0,
        "voxels_before": int(mask.sum()),
        "voxels": int(mask.sum()),
        "kept": True,
        "fit": start,
        "fit_residual": resid,
        "fit_dice": dice,
        "placed_loss": None,
    }
    if not ok:  # neither sheet covers it (a C-shaped grain): leave the grain be
        return record, None
    ev = evolve(v, f, target, tol=tol, max_steps=max_steps)
    verts, inside, lost = place(ev.verts, f, free, spacing=sp)
    after = mesh.descriptors(verts, f)
    ok = all(np.isfinite(after[k]) and abs(target[k] - after[k]) <= tol for k in SHAPE_TARGETS)
    record.update(
        target=target,
        steps=ev.steps,
        refused=ev.refused,
        volume_drift=ev.max_volume_drift,
        after=after,
        converged=bool(ev.converged and ok),
        placed_loss=float(lost),
    )
    return record, inside


def regrow(voxels: np.ndarray, free: np.ndarray, want: int, *, sigma: float = REGROW_SIGMA) -> np.ndarray:
    """A placed grain brought to ``want`` voxels: given back the voxels its placement cost, the ``free`` voxels
    (void or its own) where its indicator blurred by a Gaussian of ``sigma`` voxels is highest join it (an
    outward offset of its surface, most where it is most enclosed by itself; a stable sort: the same input,
    the same output); a grain with more than ``want`` (a rasterised repair rounds up) loses its voxels where
    that blur is lowest. Then its largest face-connected piece is kept. Never more than ``want`` voxels, never
    a voxel outside ``free``.

    Parameters
    ----------
    voxels, free : ndarray of bool
        The placed grain, and the voxels it may grow into.
    want : int
        Voxel count to reach.
    sigma : float
        The Gaussian's width, voxels, that orders the voxels grown (most solid around first).

    Returns
    -------
    ndarray of bool
    """
    from ..generate import blur_order

    need = int(want) - int(np.count_nonzero(voxels))
    if need == 0:
        return voxels
    out = voxels.copy()
    if need < 0:  # the rasterised repair holds more than the grain: its most exposed voxels go
        out.ravel()[blur_order(voxels, voxels, sigma)[need:]] = False
        return largest_piece(out)
    # near the grain only (blurred over 0.05): a blur through a thin neighbour is no place to grow
    out.ravel()[blur_order(voxels, free & ~voxels, sigma, floor=0.05)[:need]] = True
    return largest_piece(out)


def largest_piece(voxels: np.ndarray) -> np.ndarray:
    """The largest face-connected piece: a grain is one piece, as generation leaves it (pieces touching
    only along an edge or at a corner would pinch its surface mesh)."""
    pieces, n = ndi.label(voxels)
    if n < 2:
        return voxels
    return pieces == (np.argmax(np.bincount(pieces.ravel())[1:]) + 1)
