"""Refine: repair the defective grains the mismatch stage found, without touching their neighbours.

1. **Fused grains are split** in two along their deepest waist (a watershed of the distance transform
   from the two lobes `grainforge.mismatch.lobes` finds); a lobe smaller than the scan's smallest grain is
   no grain and is trimmed (made void). **Fragments** are merged into the neighbour they share most faces
   with, or removed when they touch none.
2. **Each shape outlier is repaired on a spherical mesh.** An icosphere around the grain is shrunk onto
   it: every vertex moves along the normal with speed -phi (phi the grain's signed distance, a level-set
   step) and an umbrella-Laplacian step (rate 0.2) that keeps the sheet regular; the speed toward phi = 0
   outweighs its shrinkage except on arms under about 4 voxels across (a needle 3 voxels wide keeps 77 % of
   its volume before the offset below). The mesh moves along the
   level set's gradient, not along rays from the centroid, so grains that are not star-shaped about their
   centroid (dented, bent) fit too. Where the shrinking sheet would pass through itself (the mouth of a
   C-shaped grain), a balloon blown up from the grain's deepest point is tried; the fit is offset along
   its normals to the grain's volume. The sheet from outside is used when the voxels it holds cover the
   grain (Dice >= `FIT_DICE`), the balloon when it covers half of it (`BALLOON_DICE`: it starts a grain of
   the target's shape where the outlier was); otherwise the grain is left as it is and reported (``kept``).
   Then the mesh evolves toward target descriptors drawn from the scan's joint distribution conditioned on
   the grain's volume (`grainforge.sample.Sample.draw`; the first draw inside the scan's typical set, see
   `_target`): a volume-keeping affine step along the principal
   axes moves elongation and flatness, an umbrella-Laplacian step raises sphericity (and convexity), a
   step back toward the fitted surface (carried along by the same affine map) lowers it; the volume is
   rescaled to the grain's own at every step.
3. **Stability.** Every vertex's step is at most half the mesh's shortest edge; a step that flips a face
   (its normal turns by more than 90 degrees) is refused and the rates are halved; the volume drift per
   step is measured before the rescale and reported. Topology never changes, so the mesh stays a closed
   2-manifold; face flips are the self-intersections the check catches (not a full intersection test).
4. **Placed and written back**: the mesh is rasterised (`rasterize`: voxel centres inside it) and, while
   more than `PLACE_LOSS` of it falls on a neighbour, outside the container or off its box, stepped a voxel
   away from what it overlaps or shrunk toward its free part (`place`: a grain the wall cut becomes a whole,
   smaller grain); then written into the voxels that are void or the grain's own and inside the container,
   as its largest face-connected piece: neighbours keep every voxel, nothing leaves the mask. What placing cost
   it (the steps, the shrinking, the voxels a neighbour holds) it grows back into the void around it, to its
   voxel count (`regrow`, ``keep_volume``): else the repairs of a 3000-grain pack lose 13 % of their voxels on
   average and the pack's porosity rises by 0.005. A repair that
   would leave the grain under half its voxels is refused (the grain is kept), unless the container cut the
   grain (a slab under a flat end holds no whole grain of its volume): then the smaller whole grain stays
   when it is at least the scan's smallest grain (``shrunk``), else the piece is removed (``dropped``).
5. **Passes.** After the first, the grains a pass made or changed (split halves, grains a fragment joined,
   repaired grains) are judged again and repaired in turn; a pass's repairs run in worker processes, with
   targets drawn and results written back in order, so the pack does not depend on the number of workers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi

from . import mesh
from .errors import InputError

__all__ = ["fit_sphere_mesh", "Evolution", "evolve", "Refined", "place", "regrow", "refine", "refine_pack"]

SHAPE_TARGETS = ("sphericity", "elongation", "flatness")
MARGIN = 5  # voxels around a grain's box that its repaired shape may grow or be moved into


# ----------------------------------------------------------------------------------------------
# meshes
# ----------------------------------------------------------------------------------------------
def _fit_steps_numpy(v, topo, phi, sp, clip, smooth, steps, share, stop):
    """The fit's level-set steps in numpy: the reference `_fit_steps` (compiled) is tested against."""
    w = topo.umbrella
    for _ in range(steps):
        n, _ = mesh.vertex_normals(v, topo)
        d = ndi.map_coordinates(phi, (v / sp).T, order=1, mode="nearest")
        step = -np.clip(d, *clip)[:, None] * n + smooth * (w @ v - v)
        v = v + mesh.bounded_step(step, v, topo, share=share)
        if np.abs(d).mean() < stop:
            break
    return v


def _fit_steps(v, topo, phi, sp, clip, smooth, steps, share, stop):
    """`_fit_steps_numpy` in one compiled loop (`grainforge.kernels.sphere_fit`)."""
    from .kernels import sphere_fit

    v = np.array(v, np.float64, order="C")
    arrays = topo.__dict__.get("_fit_arrays")
    if arrays is None:
        inc, w = topo.incidence.tocsr(), topo.umbrella.tocsr()
        arrays = topo._fit_arrays = (
            np.ascontiguousarray(topo.faces, np.int64),
            inc.indptr.astype(np.int64),
            inc.indices.astype(np.int64),
            w.indptr.astype(np.int64),
            w.indices.astype(np.int64),
            np.asarray(w.data, np.float64),
            np.ascontiguousarray(topo.edges, np.int64),
        )
    sphere_fit()(
        v,
        *arrays,
        np.ascontiguousarray(phi, np.float64),
        np.asarray(sp, np.float64),
        float(clip[0]),
        float(clip[1]),
        float(smooth),
        int(steps),
        float(share),
        float(stop),
    )
    return v


def fit_sphere_mesh(
    mask,
    *,
    spacing=(1.0, 1.0, 1.0),
    subdivisions: int = 3,
    steps: int = 60,
    smooth: float = 0.2,
    start: str = "outside",
    numpy_steps: bool = False,
) -> tuple[np.ndarray, np.ndarray, float]:
    """An icosphere fitted onto the grain ``mask`` (bool, (z, y, x)) by level-set steps: shrunk from its
    bounding sphere (``start='outside'``) or blown up from its deepest point (``'inside'``). Coordinates in
    physical units relative to the mask's corner. Returns (vertices, faces, mean |phi| at the vertices, voxels).
    ``numpy_steps`` takes the steps in numpy instead of the compiled loop (the same steps; for tests).

    Parameters
    ----------
    mask : ndarray of bool, 3D
    spacing : sequence of 3 float
    subdivisions : int
        Of the icosphere.
    steps : int
        Level-set steps.
    smooth : float
        Umbrella-Laplacian rate.
    start : {"outside", "inside"}
    numpy_steps : bool

    Returns
    -------
    vertices : ndarray, (V, 3)
    faces : ndarray of int, (F, 3)
    residual : float
        Mean |phi| at the vertices, voxels.
    """
    if start not in ("outside", "inside"):
        raise ValueError(f"start must be 'outside' or 'inside', got {start!r}")

    sp = np.asarray(spacing, float)
    m = np.pad(np.asarray(mask, bool), 2)
    if not m.any():
        raise InputError("fit_sphere_mesh: the grain mask is empty")
    inner = ndi.distance_transform_edt(m, sampling=sp)
    phi = ndi.distance_transform_edt(~m, sampling=sp) - inner
    if start == "outside":
        idx = np.argwhere(m) * sp
        centre = idx.mean(0)
        radius = float(np.linalg.norm(idx - centre, axis=1).max()) + 2 * sp.max()
        clip = (-0.5 * sp.min(), 2 * sp.max())  # phi > 0 outside: move in fast, back out slowly
    else:
        centre = np.asarray(np.unravel_index(np.argmax(inner), m.shape), float) * sp
        radius = 0.7 * float(inner.max())
        clip = (-2 * sp.max(), 0.5 * sp.min())
    ico_v, ico_f = mesh.icosphere(subdivisions)
    v = centre + radius * ico_v
    f = mesh.oriented(v, ico_f)
    topo = mesh.topology(len(v), f)

    def sample(p):
        return ndi.map_coordinates(phi, (p / sp).T, order=1, mode="nearest")

    fit = _fit_steps_numpy if numpy_steps else _fit_steps
    v = fit(v, topo, phi, sp, clip, smooth, int(steps), 0.45, 0.15 * sp.min())
    resid = float(np.abs(sample(v)).mean() / sp.min())
    # the smoothing shrinks thin arms a little: offset the surface along its normals to the grain's volume
    target = float(np.asarray(mask, bool).sum() * sp.prod())
    n, _ = mesh.vertex_normals(v, topo)
    lo, hi = -1.0 * sp.min(), 2.0 * sp.max()
    volume_at = mesh.offset_volume(v, n, f)
    for _ in range(20):
        mid = (lo + hi) / 2
        vol = volume_at(mid)
        if not vol > 0 or vol > target:  # an inverted surface counts as too much, as a too large one
            hi = mid
        else:
            lo = mid
    v = v + lo * n
    return v - 2 * sp, f, resid


@dataclass
class Evolution:
    verts: np.ndarray
    steps: int
    converged: bool
    refused: int
    max_volume_drift: float
    history: list = field(default_factory=list)


def evolve(verts, faces, target: dict, *, tol: float = 0.03, max_steps: int = 300, rate: float = 0.3) -> Evolution:
    """Move the mesh toward ``target`` (sphericity, elongation, flatness; volume) within ``tol`` (see the
    module). ``rate`` is the Laplacian / blending rate and the affine step's exponent, halved on a refused step.

    Parameters
    ----------
    verts : ndarray, (V, 3)
    faces : ndarray of int, (F, 3)
    target : dict
        ``volume``, ``sphericity``, ``elongation``, ``flatness``.
    tol : float
    max_steps : int
    rate : float

    Returns
    -------
    Evolution
    """
    from .kernels import bounded_flip

    v = np.array(verts, float)
    f = np.ascontiguousarray(faces, np.int64)
    topo = mesh.topology(len(v), f)
    w = topo.umbrella
    rough = v.copy()  # the fitted surface, carried by the same affine maps: where roughness comes back from
    vol_t = float(target["volume"])
    refused, drift, hist = 0, 0.0, []
    r = float(rate)
    for step in range(int(max_steps)):
        d = mesh.descriptors(v, f, convexity=False, axes=True)  # convexity is no target: no hull per step
        hist.append({k: d[k] for k in ("sphericity", "elongation", "flatness", "volume")})
        if not all(np.isfinite(d[k]) and d[k] > 0 for k in ("volume",) + SHAPE_TARGETS):
            break  # a degenerate mesh (a sheet, a needle of zero width): stop, not converged
        err = {k: target[k] - d[k] for k in SHAPE_TARGETS}
        if all(abs(e) <= tol for e in err.values()):
            return Evolution(v, step, True, refused, drift, hist)
        c, axes = d["centre"], d["axes"]
        # axis scales: long axis 1, middle elong_t / elong, short (elong_t flat_t) / (elong flat); volume kept
        s = np.array(
            [
                1.0,
                target["elongation"] / d["elongation"],
                target["elongation"] * target["flatness"] / (d["elongation"] * d["flatness"]),
            ]
        )
        s = (s / np.cbrt(s.prod())) ** r
        aff = axes @ np.diag(s) @ axes.T
        new = c + (v - c) @ aff.T
        rough = c + (rough - c) @ aff.T
        if err["sphericity"] > tol:
            new = new + r * (w @ new - new)
        elif err["sphericity"] < -tol:
            new = new + r * (rough - new)
        # the step capped as `grainforge.mesh.bounded_step`; refused when a face turns over (normal by over 90 degrees)
        cand, flipped = bounded_flip()(v, np.ascontiguousarray(new), topo.edges, f, 0.5)
        if flipped:  # a face turned over: refuse, go slower
            refused += 1
            r *= 0.5
            if r < 1e-3:
                break
            continue
        vol = abs(mesh.volume(cand, f))
        drift = max(drift, abs(vol / d["volume"] - 1))
        cc = cand.mean(0)
        v = cc + (cand - cc) * np.cbrt(vol_t / vol)
    d = mesh.descriptors(v, f)
    ok = all(np.isfinite(d[k]) and abs(target[k] - d[k]) <= tol for k in SHAPE_TARGETS)
    return Evolution(v, len(hist), ok, refused, drift, hist)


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


def _split(labels, lab, sl, next_label, smallest: float = 0.0):
    """Split grain ``lab`` along its deepest waist. A lobe smaller than ``smallest`` voxels (the scan's
    smallest grain) is no grain: it is trimmed (made void) instead of becoming one, as a fragment would
    be merged back into the grain it came from and make it fused again. Returns (grains made, trimmed)."""
    from skimage.segmentation import watershed

    from .mismatch import lobes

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


def _absorb(labels, lab, sl):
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
    faces : ndarray of int, (F, 3)
    free : ndarray of bool
        Voxels the grain may take.
    spacing : sequence of 3 float
    loss : float
    tries : int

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


def _repair(task):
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
    """A placed grain given back the voxels its placement cost, up to ``want``: the ``free`` voxels (void or
    its own) where its indicator blurred by a Gaussian of ``sigma`` voxels is highest join it (an outward
    offset of its surface, most where it is most enclosed by itself; a stable sort: the same input, the same
    output), then its largest face-connected piece is kept. Never more than ``want`` voxels, never a voxel
    outside ``free``.

    Parameters
    ----------
    voxels, free : ndarray of bool
    want : int
        Voxel count to reach.
    sigma : float

    Returns
    -------
    ndarray of bool
    """
    from .generate import blur_order

    need = int(want) - int(np.count_nonzero(voxels))
    if need <= 0:
        return voxels
    out = voxels.copy()
    # near the grain only (blurred over 0.05): a blur through a thin neighbour is no place to grow
    out.ravel()[blur_order(voxels, free & ~voxels, sigma, floor=0.05)[:need]] = True
    return _largest_piece(out)


def _largest_piece(voxels: np.ndarray) -> np.ndarray:
    """The largest face-connected piece: a grain is one piece, as generation leaves it (pieces touching
    only along an edge or at a corner would pinch its surface mesh)."""
    pieces, n = ndi.label(voxels)
    if n < 2:
        return voxels
    return pieces == (np.argmax(np.bincount(pieces.ravel())[1:]) + 1)


class _Grid:
    """What judging a pass's grains needs of the pack's grid and does not change between passes: the voxels
    next to the wall and those on a seam through disagreeing content (what `grainforge.generate.wall_flags`
    and `seam_flags` count), and the error map."""

    def __init__(self, pack, errors):
        from .generate import near_wall

        self.wall = near_wall(pack.mask)
        self.seam = np.asarray(pack.seam) >= 1.0
        self.errors = errors

    def flags(self, labels, objs, which):
        """(seam_cut, wall_cut) per label of ``labels`` (length ``labels.max()``), computed for the grains
        ``which`` in their boxes ``objs`` as `grainforge.generate.with_labels` computes them over the grid."""
        from .generate import seam_cut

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

    from .mismatch import find_defects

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


def _one_pass(
    sample,
    pack,
    labels,
    defects,
    sp,
    counts,
    repairs,
    tried,
    rng,
    tol,
    max_steps,
    subdivisions,
    workers,
    progress,
    threshold,
    objs,
    keep_volume=True,
):
    """Split the fused grains, absorb the fragments, repair the shape outliers of ``defects`` in ``labels``
    (in place). ``objs``, the labels' `find_objects` as a list, is kept up to date in place: every change is
    inside a known box, so the grid is never searched for boxes again. Returns the grains made or changed,
    and the grains whose shape was rewritten."""
    nxt = int(labels.max()) + 1
    del objs[nxt - 1 :]  # as find_objects: no entries past the largest label left
    touched = set()
    from .mismatch import fragment_size

    smallest = fragment_size(sample)
    for lab in (int(x) for x in defects.labels[defects.fused]):
        if objs[lab - 1] is None:
            continue
        sl = objs[lab - 1]
        n, cut = _split(labels, lab, sl, nxt, smallest / sp.prod())
        objs[lab - 1] = _box(labels, lab, sl)
        objs.extend(_box(labels, new, sl) for new in range(nxt, nxt + n))
        if n or cut:
            touched.update([lab, *range(nxt, nxt + n)])
        nxt += n
        counts["split"] += int(n > 0)
        counts["trimmed"] += cut
    for lab in (int(x) for x in defects.labels[defects.fragment]):
        if objs[lab - 1] is None or not (labels[objs[lab - 1]] == lab).any():
            continue
        kind, into = _absorb(labels, lab, objs[lab - 1])
        if into:
            objs[into - 1] = _union(objs[into - 1], objs[lab - 1])
        objs[lab - 1] = None
        counts[kind] += 1
        touched.discard(lab)
        if into:
            touched.add(into)
    # each shape outlier's repair is computed on its own mask alone (no other repair writes into a grain's
    # voxels), so the repairs run in parallel; targets are drawn here in order and the results written back
    # in order, so the pack is the same for any number of workers
    tasks, boxes = [], []
    wall = dict(zip((int(x) for x in defects.labels), np.asarray(defects.wall, bool)))
    for lab in (int(x) for x in defects.labels[defects.shape]):
        sl = objs[lab - 1] if lab - 1 < len(objs) else None
        if sl is None or not (labels[sl] == lab).any():
            continue
        big = tuple(slice(max(s.start - MARGIN, 0), min(s.stop + MARGIN, size)) for s, size in zip(sl, labels.shape))
        mask = labels[big] == lab
        free = ((labels[big] == 0) | mask) & pack.mask[big]
        vol = float(mask.sum() * sp.prod())
        target = _target(sample, vol, threshold, rng)
        tasks.append((lab, mask, free, sp, subdivisions, target, tol, max_steps))
        boxes.append(big)
    from .parallel import pmap

    reshaped = set()
    for big, (record, inside) in zip(boxes, pmap(_repair, tasks, workers=workers, progress=progress, desc="refine")):
        repairs.append(record)
        tried.add(record["label"])
        if inside is None:
            continue
        sub = labels[big]
        mask = sub == record["label"]
        new = _largest_piece(inside & ((sub == 0) | mask) & pack.mask[big])
        if new.sum() < 0.5 * mask.sum():  # the repaired grain would lose half of itself to its neighbours
            if not wall[record["label"]]:
                record.update(after=None, converged=False)
                continue
            # a piece the container cut (a slab under a flat end): the whole grain of its shape does not fit
            # where the piece was; it stays, smaller, when it is still a grain, else the piece goes
            if new.sum() * sp.prod() < smallest:
                sub[mask] = 0
                objs[record["label"] - 1] = None
                counts["dropped"] += 1
                record.update(voxels=0, kept=False, dropped=True)
                continue
            record["shrunk"] = True
        elif keep_volume:  # its voxel count back: placing it (stepped, shrunk, clipped) cost it voxels
            new = regrow(new, ((sub == 0) | mask) & pack.mask[big], int(mask.sum()))
        sub[mask & ~new] = 0
        sub[new] = record["label"]
        objs[record["label"] - 1] = _box(labels, record["label"], big)
        record.update(voxels=int(new.sum()), kept=False)
        touched.add(record["label"])
        reshaped.add(record["label"])
    return touched, reshaped


def _warm(subdivisions: int, spacing) -> None:
    """Run every compiled kernel and lazy import a pass uses once, on a small cube, in this process: worker
    processes are forked from it pass after pass and inherit them, instead of each loading numba's cache,
    trimesh and the icosphere again (about a second a worker a pass on this machine)."""
    from .descriptors import describe
    from .mismatch import waist_depth

    cube = np.zeros((10, 10, 10), bool)
    cube[2:8, 2:8, 2:8] = True
    v, f, _ = fit_sphere_mesh(cube, spacing=spacing, subdivisions=subdivisions)
    d = mesh.descriptors(v, f)
    evolve(v, f, {"volume": d["volume"], "sphericity": 0.5, "elongation": 0.5, "flatness": 0.5}, max_steps=2)
    mesh.rasterize(v, f, cube.shape, spacing=spacing)
    describe(cube.astype(np.int32), spacing=spacing, workers=1)
    waist_depth(cube)


def refine(
    sample,
    pack,
    defects,
    *,
    rng=None,
    tol: float = 0.03,
    max_steps: int = 30,
    subdivisions: int = 3,
    passes: int = 8,
    quantile: float = 0.05,
    workers: int | None = None,
    progress: bool = False,
    keep_volume: bool = True,
) -> Refined:
    """Repair a generated ``pack``'s ``defects`` (`grainforge.mismatch.find_defects`); see the module.

    ``passes``: after the first, the grains a pass made or changed (split halves, grains a fragment joined,
    repaired grains) are judged again and repaired in turn; a grain whose fit failed is not tried again.
    ``workers`` processes compute the repairs (None: the CPUs available); the result does not depend on it.
    Returns the refined labels (relabelled 1..n) with a record of every change (a grain repaired in two
    passes has two records). ``quantile``: the defect test's, as `grainforge.mismatch.find_defects`.
    ``keep_volume``: a repaired grain that placing cost voxels (stepped away from a neighbour, shrunk toward its
    free part, clipped) grows back to its voxel count into the void around it (`regrow`); without it the
    repairs of a 3000-grain pack lose about 13 % of their voxels on average and the pack's porosity rises by
    0.005.

    Parameters
    ----------
    sample : Sample
    pack : Pack
    defects : Defects
    rng : None, int or numpy.random.Generator
    tol : float
    max_steps : int
        Evolution steps per grain.
    subdivisions : int
    passes : int
    quantile : float
    workers : int, optional
    progress : bool
    keep_volume : bool

    Returns
    -------
    Refined
    """
    from .mismatch import shape_threshold

    t0 = time.perf_counter()
    rng = np.random.default_rng(rng)
    if pack.labels.ndim != 3:
        raise InputError("refine works on 3D packs")
    labels = pack.labels.astype(np.int64, copy=True)
    sp = np.asarray(pack.spacing, float)
    counts = {"split": 0, "trimmed": 0, "merged": 0, "removed": 0, "dropped": 0}
    threshold = shape_threshold(sample, quantile)
    grid = _Grid(pack, defects.error_map) if passes > 1 else None
    if workers != 1 and np.count_nonzero(defects.shape) > 1:
        _warm(subdivisions, sp)
    repairs, tried, touched, reshaped, changed = [], set(), set(), set(), set()
    objs = list(ndi.find_objects(labels))  # kept up to date by the passes
    for n in range(int(passes)):
        if n:  # judge again the grains the last pass made or changed, and only those
            touched = [lab for lab in touched if lab not in tried or lab in reshaped]
            if not touched:
                break
            defects = _judge(sample, pack, labels, objs, touched, quantile, workers, grid)
        touched, reshaped = _one_pass(
            sample,
            pack,
            labels,
            defects,
            sp,
            counts,
            repairs,
            tried,
            rng,
            tol,
            max_steps,
            subdivisions,
            workers,
            progress,
            threshold,
            objs,
            keep_volume=keep_volume,
        )
        changed |= touched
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
    pack : Pack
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
    from .generate import with_labels
    from .metrics import ks_between_halves
    from .mismatch import find_defects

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
