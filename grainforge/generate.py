"""Generate stage: pattern-based conditional simulation of a large pack from a segmented scan.

The simulation grid (a box, or a boolean mask of any shape: a cylinder, a voxelised STL) is visited
patch by patch along a path. For each patch, the voxels already simulated in its window are the
data; the masked sum of squared differences between those data and every window of the training
image is computed at once as an FFT cross-correlation; one of the best candidates is picked at
random and pasted through a minimum-error graph cut of the overlap. Whole grains come with their
neighbours and contacts, because patches are pieces of the real arrangement.

Cost per patch: one real FFT of the kernel and one inverse FFT per training-image transform at the
coarsest search level (the training image's spectra are computed once), plus a max-flow on the
overlap voxels (PyMaxflow). Memory: provisional labels (int64), solid and filled masks, the seam map
(float32) and the disagreement counts (uint8) over the grid.

Re-simulation (``resimulate=True``, the default): once the patches are pasted and the grains named, each
grain a seam crosses is searched for again, alone: a window around it is matched against the training
image with everything but the grain known (the same FFT search), and the whole training grains found
where it lies replace it if they fit among its neighbours (which stay as they are) and put back about
its solid. A seam leaves a grain half of one pattern and half of another; a whole grain of the scan is
a grain's shape. Cost: one coarse search per such grain, about a fifth of the patches' time.

Labels: each pasted training grain gets a new id; where a new grain and an old one occupy mostly the
same voxels of the overlap they are the same grain and are merged (union-find), so a grain assembled
from two patches has one label. A grain that loses part of itself to the cut without being continued
is flagged as cut by a seam; one that touches the container wall, as cut by the wall.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import fft
from scipy import ndimage as ndi

from .errors import InputError

__all__ = [
    "Pack",
    "transforms",
    "window_clear",
    "ssd_brute_force",
    "min_cut",
    "contacts",
    "contact_limit",
    "near_wall",
    "wall_flags",
    "with_labels",
    "seam_cut",
    "seam_flags",
    "fill_notches",
    "blur_order",
    "smooth_seams",
    "cylinder_mask",
    "auto_sizes",
    "GenerateOptions",
    "generate",
    "measure",
]

log = logging.getLogger(__name__)

#: an old and a new grain are the same grain when their shared overlap voxels are at least this
#: fraction of each one's overlap voxels (mutual, so a grain touching another is not merged into it)
MERGE_FRACTION = 0.5
#: a grain counts as cut by a seam when it loses at least this fraction of its overlap voxels
CUT_FRACTION = 0.1
#: cost of cutting through solid where old and new agree, against 1 for a disagreeing voxel:
#: seams then run through the pore space where they can
CUT_SOLID_COST = 0.25
#: re-simulation of the grains seams cross (`_resimulate`): the whole training grains pasted in place of a
#: grain overlap it by at least this IoU (without the fill rule below, 0.3 / 0.4 / 0.5 gave porosity 0.429 /
#: 0.419 / 0.413 and sphericity KS 0.113 / 0.128 / 0.138 on a 3000-grain pack; scan 0.407)
RESIM_IOU = 0.4
#: ... and lose at most this fraction of their voxels to neighbours or the container (neighbours stay)
RESIM_CLIP = 0.1
#: the re-simulation window holds the grain's box plus this margin (voxels) on each side, at least the template
RESIM_MARGIN = 6
#: weight of the grain's own voxels (soft solid data) in the re-simulation search; 1 for the rest
RESIM_SOFT = 0.3
#: ... and put back at least this fraction of its solid, unless the pack keeps the training image's porosity
#: (0 / 0.7 on the demo's pack: porosity 0.420 / 0.411 against the scan's 0.407, largest S2 difference 0.026 / 0.015)
RESIM_FILL = 0.7
#: ``generate(refill=True)``: the re-simulation's IoU floor and clip, no solid rule; then `fill_notches`
REFILL_IOU = 0.3
REFILL_CLIP = 0.15
#: `smooth_seams`: voxels within this distance of a seam may change (seed 1's 3000-grain pack, sigma 1.5, refined
#: with `grainforge.refine`: reach 2 / 3 gave a sphericity KS of 0.068 / 0.048 and refined permeability +10 / +12 /
#: +10 % and +11 / +15 / +11 % along z / y / x; without smoothing 0.143 and +6 / +9 / +6 %)
SMOOTH_REACH = 2.0


@dataclass(frozen=True, repr=False, eq=False)
class Pack:
    """A generated pack.

    Attributes
    ----------
    labels : ndarray of int32, grid shape
        0 void (and everything outside the mask), 1..n grains.
    mask : ndarray of bool
        The container: where the pack is.
    spacing : tuple of float
    seam : ndarray of float32
        Minimum-cut cost per voxel: nonzero where a seam passes between disagreeing patches.
    disagreement : ndarray of uint8
        How many pastes disagreed (solid against void) with what was there before, per voxel.
    seam_cut, wall_cut : ndarray of bool, shape (n,)
        Per grain (index label - 1): cut by a patch seam, touching the container wall.
    patches : int
        Patches pasted.
    resimulated : int
        Grains a seam crossed that were re-simulated as whole training grains (``generate(resimulate=True)``).
    smoothed : int
        Seam-cut grains whose seam steps were smoothed (`smooth_seams`, ``generate(smooth=...)``).
    hard_mismatch : float or None
        Fraction of hard-data voxels whose phase the simulation got wrong and that were then set to
        the hard value (None without hard data). The pack honours every hard voxel.
    table : GrainTable or None
        The grains' descriptors (`grainforge.descriptors.describe`, row i: label i + 1) when they have been
        measured: saved with the pack so later stages do not measure the same grains again. `with_labels`
        drops it.
    template, overlap : tuple of int or None
        The patch size and overlap the pack was made with (voxels per axis).
    """

    labels: np.ndarray
    mask: np.ndarray
    spacing: tuple[float, ...]
    seam: np.ndarray
    disagreement: np.ndarray
    seam_cut: np.ndarray
    wall_cut: np.ndarray
    patches: int
    hard_mismatch: float | None = None
    table: object = None
    resimulated: int = 0
    smoothed: int = 0
    template: tuple | None = None
    overlap: tuple | None = None

    @property
    def n_grains(self) -> int:
        return int(self.seam_cut.size)

    @property
    def porosity(self) -> float:
        return float(np.count_nonzero((self.labels == 0) & self.mask) / np.count_nonzero(self.mask))

    def save(self, path) -> Path:
        """Write every array and flag to one compressed .npz, atomically."""
        from .io.atomic import atomic_path

        path = Path(path)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f,
                    labels=self.labels,
                    mask=self.mask,
                    spacing=np.asarray(self.spacing),
                    seam=self.seam,
                    disagreement=self.disagreement,
                    seam_cut=self.seam_cut,
                    wall_cut=self.wall_cut,
                    patches=np.asarray(self.patches),
                    resimulated=np.asarray(self.resimulated),
                    smoothed=np.asarray(self.smoothed),
                    **(
                        {"template": np.asarray(self.template), "overlap": np.asarray(self.overlap)}
                        if self.template is not None
                        else {}
                    ),
                    hard_mismatch=np.asarray(np.nan if self.hard_mismatch is None else self.hard_mismatch),
                    **({f"table_{k}": v for k, v in self.table.columns.items()} if self.table is not None else {}),
                )
        return path

    @classmethod
    def load(cls, path) -> "Pack":
        try:
            with np.load(path, allow_pickle=False) as z:
                hm = float(z["hard_mismatch"])
                cols = {k[len("table_") :]: z[k] for k in z.files if k.startswith("table_")}
                from .descriptors import GrainTable

                return cls(
                    labels=z["labels"],
                    mask=z["mask"],
                    spacing=tuple(float(v) for v in z["spacing"]),
                    seam=z["seam"],
                    disagreement=z["disagreement"],
                    seam_cut=z["seam_cut"],
                    wall_cut=z["wall_cut"],
                    patches=int(z["patches"]),
                    hard_mismatch=None if np.isnan(hm) else hm,
                    table=GrainTable(cols) if cols else None,
                    resimulated=int(z["resimulated"]) if "resimulated" in z.files else 0,
                    smoothed=int(z["smoothed"]) if "smoothed" in z.files else 0,
                    template=tuple(int(v) for v in z["template"]) if "template" in z.files else None,
                    overlap=tuple(int(v) for v in z["overlap"]) if "overlap" in z.files else None,
                )
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a grainforge pack file ({type(exc).__name__}: {exc})") from exc

    def __repr__(self) -> str:
        return (
            f"Pack(shape={self.labels.shape}, grains={self.n_grains}, porosity={self.porosity:.4f}, "
            f"seam_cut={int(self.seam_cut.sum())}, wall_cut={int(self.wall_cut.sum())}, "
            f"patches={self.patches}, resimulated={self.resimulated}, smoothed={self.smoothed})"
        )


# ----------------------------------------------------------------------------------------------
# the training image, its transforms and their spectra
# ----------------------------------------------------------------------------------------------
def transforms(ndim: int, symmetry: str):
    """Functions (label array -> label array) for the symmetry option.

    ``"none"``: the image itself. ``"flips"``: every combination of axis flips (4 in 2D, 8 in 3D).
    ``"rotations"``: the flips, each also turned 90 degrees in the last two axes (the (y, x) plane),
    which keeps the first axis (gravity, in a deposited sample) where it is.

    Parameters
    ----------
    ndim : int
    symmetry : {"none", "flips", "rotations"}

    Returns
    -------
    list of callable
    """
    if symmetry not in ("none", "flips", "rotations"):
        raise InputError(f"symmetry must be 'none', 'flips' or 'rotations', got {symmetry!r}")
    if symmetry == "none":
        return [lambda a: a]
    out = []
    for bits in range(2**ndim):
        axes = tuple(ax for ax in range(ndim) if bits >> ax & 1)
        out.append(lambda a, axes=axes: np.flip(a, axes) if axes else a)
        if symmetry == "rotations":
            out.append(lambda a, axes=axes: np.rot90(np.flip(a, axes) if axes else a, 1, axes=(-2, -1)))
    return out


def _block_mean(a: np.ndarray, f: int) -> np.ndarray:
    """Mean over f^d blocks (the array is cropped to a multiple of f)."""
    if f == 1:
        return a.astype(np.float64)
    shape = tuple(s // f for s in a.shape)
    crop = a[tuple(slice(0, s * f) for s in shape)].astype(np.float64)
    new = []
    for s in shape:
        new += [s, f]
    return crop.reshape(new).mean(axis=tuple(range(1, 2 * a.ndim, 2)))


def window_clear(outside: np.ndarray, window) -> np.ndarray:
    """Boolean per window origin (shape: image - window + 1): True where the window holds no ``outside``
    voxel. A summed-area table, exact in integers.

    Parameters
    ----------
    outside : ndarray of bool
    window : sequence of int
        The window's shape.

    Returns
    -------
    ndarray of bool
    """
    window = tuple(int(w) for w in window)
    c = np.pad(np.asarray(outside, np.int64), [(1, 0)] * outside.ndim)
    for ax in range(outside.ndim):
        np.cumsum(c, axis=ax, out=c)
    valid = tuple(n - w + 1 for n, w in zip(outside.shape, window))
    total = np.zeros(valid, np.int64)
    import itertools

    for corner in itertools.product((0, 1), repeat=outside.ndim):
        sl = tuple(slice(w, w + v) if b else slice(0, v) for b, w, v in zip(corner, window, valid))
        total += (-1) ** (outside.ndim - sum(corner)) * c[sl]
    return total == 0


def _coarse_ok(clear: np.ndarray, factor: int, valid) -> np.ndarray:
    """Coarse origins (shape ``valid``) with at least one clear full-resolution origin among the
    ``factor``^d it is re-ranked over (`_coarse_candidates` then the re-rank)."""
    lim = np.asarray(clear.shape) - 1
    ok = np.zeros(valid, bool)
    grids = np.indices(valid)
    for off in np.ndindex(*([factor] * clear.ndim)):
        idx = tuple(np.minimum(g * factor + o, m) for g, o, m in zip(grids, off, lim))
        ok |= clear[idx]
    return ok


class _Level:
    """One search level of one training-image transform: its spectra and the valid window origins
    (``ok``: the origins whose windows lie inside the sample's region, None for all)."""

    def __init__(self, ti: np.ndarray, template: tuple[int, ...], ok: np.ndarray | None = None):
        self.shape = ti.shape
        self.template = template
        self.valid = tuple(s - t + 1 for s, t in zip(ti.shape, template))
        if min(self.valid) < 1:
            raise InputError(f"template {template} is larger than the training image {ti.shape}")
        self.size = tuple(fft.next_fast_len(s, real=True) for s in ti.shape)
        self.f_ti = fft.rfftn(ti, s=self.size)
        self.f_ti2 = fft.rfftn(ti * ti, s=self.size)
        self.ok = ok

    def for_template(self, template: tuple[int, ...], ok: np.ndarray | None = None) -> "_Level":
        """The same training image's level for another window size (the spectra are shared, not recomputed)."""
        from copy import copy

        other = copy(self)
        other.template = template
        other.valid = tuple(s - t + 1 for s, t in zip(self.shape, template))
        if min(other.valid) < 1:
            raise InputError(f"template {template} is larger than the training image {self.shape}")
        other.ok = ok
        return other

    def ssd(self, weight: np.ndarray, data: np.ndarray) -> np.ndarray:
        """Masked SSD sum_x w(x) (TI(u + x) - D(x))^2 for every valid origin u, never negative.

        The two cross-correlations (TI^2 with w, TI with w D) are combined in the frequency domain, so one
        inverse transform serves both."""
        fw = fft.rfftn(weight, s=self.size)
        fwd = fft.rfftn(weight * data, s=self.size)
        c = fft.irfftn(self.f_ti2 * np.conj(fw) - 2.0 * (self.f_ti * np.conj(fwd)), s=self.size)
        out = c[tuple(slice(0, v) for v in self.valid)]
        out += float(np.sum(weight * data * data))
        out = np.maximum(out, 0.0)
        if self.ok is not None:
            out[~self.ok] = np.inf  # windows reaching outside the sample's region are never candidates
        return out


def _coarse_candidates(levels, weight, data, factor, n_cand):
    """The ``n_cand`` best (ssd, transform, coarse origin) over every transform's coarse level, best first:
    the masked SSD of the block-mean weights and data (weights summed over each block)."""
    wc = _block_mean(weight, factor) * factor**weight.ndim
    dc = np.divide(_block_mean(weight * data, factor) * factor**weight.ndim, wc, out=np.zeros_like(wc), where=wc > 0)
    cands = []
    for j, lev in enumerate(levels):
        s = lev.ssd(wc, dc).ravel()
        take = min(n_cand, s.size)
        for b in np.argpartition(s, take - 1)[:take]:
            cands.append((s[b], j, np.unravel_index(b, lev.valid)))
    cands.sort(key=lambda c: (c[0], c[1], c[2]))
    return cands[:n_cand]


def ssd_brute_force(ti: np.ndarray, weight: np.ndarray, data: np.ndarray) -> np.ndarray:
    """The masked SSD by direct summation: the reference `_Level.ssd` is tested against.

    Parameters
    ----------
    ti : ndarray
        The training image (solid indicator).
    weight, data : ndarray
        The window's weights and data.

    Returns
    -------
    ndarray
        The SSD per window origin.
    """
    t = weight.shape
    valid = tuple(s - k + 1 for s, k in zip(ti.shape, t))
    out = np.empty(valid)
    for u in np.ndindex(*valid):
        win = ti[tuple(slice(a, a + k) for a, k in zip(u, t))].astype(float)
        out[u] = np.sum(weight * (win - data) ** 2)
    return out


# ----------------------------------------------------------------------------------------------
# the minimum-error cut
# ----------------------------------------------------------------------------------------------
def min_cut(
    region: np.ndarray, old_side: np.ndarray, new_side: np.ndarray, cost: np.ndarray, *, return_cost: bool = False
):
    """Minimum graph cut of ``region`` between voxels tied to the old content and to the new one.

    Boykov-Kolmogorov max-flow on the voxel grid (PyMaxflow), the standard solver for grid cuts.

    Parameters
    ----------
    region : ndarray of bool
        Voxels that may go either way (the overlap).
    old_side, new_side : ndarray of bool
        Region voxels that must keep the old content / take the new one (a voxel tied to both goes new).
    cost : ndarray of float
        Per-voxel error between old and new content; cutting between neighbours x and y costs
        cost[x] + cost[y] + 0.02, so among equal cuts the smallest is taken.

    return_cost : bool
        Also return the cut's cost (the maximum flow).

    Returns
    -------
    ndarray of bool: region voxels that take the new content (and the cut's cost).
    """
    import maxflow

    if not region.any():
        return (np.zeros(region.shape, bool), 0.0) if return_cost else np.zeros(region.shape, bool)
    new_only = new_side & region
    old_only = old_side & region & ~new_only
    if not old_only.any():
        return (region.copy(), 0.0) if return_cost else region.copy()
    c = np.where(region, cost + 0.01, 0.0)
    g = maxflow.Graph[float]()
    ids = g.add_grid_nodes(region.shape)
    centre = (1,) * region.ndim
    for axis in range(region.ndim):
        struct = np.zeros((3,) * region.ndim)
        nb = list(centre)
        nb[axis] = 2
        struct[tuple(nb)] = 1
        a = [slice(None)] * region.ndim
        b = [slice(None)] * region.ndim
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        w = np.zeros(region.shape)
        both = region[tuple(a)] & region[tuple(b)]
        w[tuple(a)] = np.where(both, c[tuple(a)] + c[tuple(b)], 0.0)
        g.add_grid_edges(ids, weights=w, structure=struct, symmetric=True)
    big = float(c.sum() * 2.0 + 1.0)
    g.add_grid_tedges(ids, np.where(old_only, big, 0.0), np.where(new_only, big, 0.0))
    flow = float(g.maxflow())
    take = g.get_grid_segments(ids) & region
    return (take, flow) if return_cost else take


def _overlap_cut(old_solid, new_solid, known, todo_neighbour, face, hard=None):
    """The minimum-error cut of a window's overlap (``known``) between the content there and a candidate:
    overlap voxels on the window's faces stay old (old content outside the window borders them), those
    next to the unfilled part (``todo_neighbour``) take the new; a hard voxel stays with the side that
    agrees with it. Returns (overlap voxels that take the new content, per-voxel cost, the cut's cost)."""
    cost = (old_solid != new_solid) + CUT_SOLID_COST * (old_solid | new_solid)
    old_tie, new_tie = known & face & ~todo_neighbour, todo_neighbour
    if hard is not None:
        agree_old = (hard >= 0) & known & (old_solid == (hard == 1)) & (new_solid != (hard == 1))
        agree_new = (hard >= 0) & known & (new_solid == (hard == 1)) & (old_solid != (hard == 1))
        old_tie, new_tie = (old_tie | agree_old) & ~agree_new, (new_tie & ~agree_old) | agree_new
    take_new, flow = min_cut(known, old_tie, new_tie, cost, return_cost=True)
    return take_new, cost, flow


# ----------------------------------------------------------------------------------------------
# contacts between grains
# ----------------------------------------------------------------------------------------------
def contacts(labels: np.ndarray):
    """Pairs of touching grains (a < b) and the number of voxel faces they share.

    Parameters
    ----------
    labels : ndarray of int

    Returns
    -------
    pairs : ndarray of int, (k, 2)
    faces : ndarray of int, (k,)
    """
    found = []
    for axis in range(labels.ndim):
        a = np.moveaxis(labels, axis, 0)
        x, y = a[:-1].ravel(), a[1:].ravel()
        sel = (x != y) & (x > 0) & (y > 0)
        found.append(np.stack([np.minimum(x[sel], y[sel]), np.maximum(x[sel], y[sel])], axis=1))
    allp = np.concatenate(found)
    if not len(allp):
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    pairs, counts = np.unique(allp, axis=0, return_counts=True)
    return pairs.astype(np.int64), counts


def contact_limit(labels: np.ndarray, *, quantile: float = 0.95) -> float:
    """The ``quantile`` of relative contact size between touching grains of a labelled image:
    shared faces over the smaller grain's voxel count^((d-1)/d). Grains split by a straight cut share
    a whole cross-section, wider than most real contacts (which the watershed placed at necks).

    Parameters
    ----------
    labels : ndarray of int
    quantile : float

    Returns
    -------
    float
    """
    pairs, faces = contacts(labels)
    if not len(pairs):
        return np.inf
    size = np.bincount(labels.ravel())
    rel = faces / np.minimum(size[pairs[:, 0]], size[pairs[:, 1]]) ** ((labels.ndim - 1) / labels.ndim)
    return float(np.quantile(rel, quantile))


# ----------------------------------------------------------------------------------------------
# union-find over provisional grain ids
# ----------------------------------------------------------------------------------------------
class _Grains:
    def __init__(self):
        self.parent = [0]

    def new(self, k: int) -> np.ndarray:
        start = len(self.parent)
        self.parent.extend(range(start, start + k))
        return np.arange(start, start + k)

    def find(self, i: int) -> int:
        p = self.parent
        root = i
        while p[root] != root:
            root = p[root]
        while p[i] != root:
            p[i], i = root, p[i]
        return root

    def union(self, a: int, b: int):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)

    def roots(self) -> np.ndarray:
        return np.array([self.find(i) for i in range(len(self.parent))], np.int64)


# ----------------------------------------------------------------------------------------------
# the simulation
# ----------------------------------------------------------------------------------------------
def _as_tuple(v, ndim, name):
    try:
        t = tuple(int(x) for x in np.broadcast_to(np.asarray(v), (ndim,)))
    except (ValueError, TypeError):
        raise InputError(f"{name} must be one number or {ndim} (one per axis of the {ndim}D scan), got {v!r}") from None
    if any(x < 1 for x in t):
        raise InputError(f"{name} must be positive, got {v!r}")
    return t


def _starts(n: int, t: int, step: int) -> list[int]:
    s = list(range(0, max(n - t, 0) + 1, step))
    if s[-1] != n - t:
        s.append(n - t)
    return s


def _training_labels(training):
    labels = getattr(training, "labels", training)
    labels = np.asarray(labels)
    if labels.dtype == bool or not np.issubdtype(labels.dtype, np.integer):
        raise InputError(f"training image must be integer grain labels (0 void), got dtype {labels.dtype}")
    if labels.ndim not in (2, 3):
        raise InputError(f"training image must be 2D or 3D, got {labels.ndim}D")
    if not (labels > 0).any():
        raise InputError("training image has no grain (every voxel is 0)")
    if (labels > 0).all():
        raise InputError("training image has no void: patches cannot be matched on the pore space")
    return labels


def _enforce_hard(labels: np.ndarray, hard: np.ndarray, mask: np.ndarray):
    """Set the phase at every hard-data voxel: void where it says void; solid where it says solid (for
    labels, the nearest grain's label). Returns the array and the fraction of hard voxels changed."""
    hm = (hard >= 0) & mask
    if not hm.any():
        return labels, None
    wrong = float(np.mean((labels[hm] > 0) != (hard[hm] == 1)))
    if labels.dtype == bool:
        labels[hm] = hard[hm] == 1
        return labels, wrong
    labels[hm & (hard == 0)] = 0
    need = hm & (hard == 1) & (labels == 0)
    if need.any() and labels.any():
        _, ind = ndi.distance_transform_edt(labels == 0, return_indices=True)
        labels[need] = labels[tuple(i[need] for i in ind)]
    return labels, wrong


def near_wall(mask: np.ndarray) -> np.ndarray:
    """The voxels next to the outside of the mask or on the grid's faces (bool, the mask's shape).

    Parameters
    ----------
    mask : ndarray of bool

    Returns
    -------
    ndarray of bool
    """
    outside = ~np.pad(mask, 1, constant_values=False)
    return ndi.binary_dilation(outside)[tuple(slice(1, -1) for _ in range(mask.ndim))]


def wall_flags(labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per grain: True when it has a voxel `near_wall`.

    Parameters
    ----------
    labels : ndarray of int
    mask : ndarray of bool
        The container.

    Returns
    -------
    ndarray of bool
        Per label (index label - 1).
    """
    flags = np.zeros(int(labels.max()) + 1, bool)
    flags[np.unique(labels[near_wall(mask) & (labels > 0)])] = True
    return flags[1:]


def with_labels(pack, labels) -> "Pack":
    """The pack with new grain labels (same grid, mask and maps), its seam and wall flags recomputed and
    no descriptor table (it was the old grains').

    Parameters
    ----------
    pack : Pack
    labels : ndarray of int
        On the pack's grid.

    Returns
    -------
    Pack
    """
    from dataclasses import replace

    labels = np.asarray(labels, np.int32)
    return replace(
        pack, labels=labels, seam_cut=seam_flags(labels, pack.seam), wall_cut=wall_flags(labels, pack.mask), table=None
    )


def seam_cut(on_seam, sizes, *, fraction: float = 0.05, min_voxels: int = 3):
    """The seam-cut rule of `seam_flags` on counts: ``on_seam`` voxels of a grain of ``sizes`` voxels lie on
    a seam through disagreeing content, at least ``fraction`` of them and ``min_voxels``.

    Parameters
    ----------
    on_seam, sizes : ndarray of int
        Per grain: voxels on a disagreeing seam, and all its voxels.
    fraction : float
    min_voxels : int

    Returns
    -------
    ndarray of bool
    """
    on_seam = np.asarray(on_seam)
    return (on_seam >= min_voxels) & (on_seam >= fraction * np.asarray(sizes))


def seam_flags(labels: np.ndarray, seam: np.ndarray, *, fraction: float = 0.05, min_voxels: int = 3) -> np.ndarray:
    """Per grain: True when a seam through disagreeing content (cost >= 1) runs through at least
    ``fraction`` of its voxels (and ``min_voxels``). On the snow demo the median grain has 4 % of its
    voxels on such a seam: the flag marks the grains most touched, for the mismatch stage to judge.

    Parameters
    ----------
    labels : ndarray of int
    seam : ndarray of float
        The seam cost map.
    fraction : float
    min_voxels : int

    Returns
    -------
    ndarray of bool
        Per label (index label - 1).
    """
    n = int(labels.max())
    bad = (seam >= 1.0) & (labels > 0)
    counts = np.bincount(labels[bad], minlength=n + 1)[1:]
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    return seam_cut(counts, sizes, fraction=fraction, min_voxels=min_voxels)


def _sdf(solid: np.ndarray) -> np.ndarray:
    """Signed distance (voxels) to the solid's surface: negative inside, +-0.5 on the boundary voxels."""
    inside = ndi.distance_transform_edt(solid)
    outside = ndi.distance_transform_edt(~solid)
    return np.where(solid, 0.5 - inside, outside - 0.5)


def _ramp(take: np.ndarray, width: float) -> np.ndarray:
    """Weight of the new content: 0 far on the old side of the cut, 1 far on the new side, a linear
    ramp ``width`` voxels wide across it."""
    d_new = ndi.distance_transform_edt(take)  # inside the new side: distance to the old side
    d_old = ndi.distance_transform_edt(~take)
    signed = np.where(take, d_new - 0.5, 0.5 - d_old)
    return np.clip(0.5 + signed / (2.0 * width), 0.0, 1.0)


def _one_piece_per_label(labels: np.ndarray, flags: np.ndarray):
    """Give every disconnected piece of a label its own label; the pieces split off a grain (all but
    its largest) are flagged like cut grains. Returns new labels and flags."""
    out = labels.copy()
    flags = list(flags)
    nxt = int(labels.max()) + 1
    struct = ndi.generate_binary_structure(labels.ndim, 1)
    for g, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is None:
            continue
        pieces, k = ndi.label(labels[sl] == g, structure=struct)
        if k < 2:
            continue
        sizes = np.bincount(pieces.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        view = out[sl]
        flags[g - 1] = True
        for piece in range(1, k + 1):
            if piece != keep:
                view[pieces == piece] = nxt
                flags.append(True)
                nxt += 1
    return out, np.asarray(flags, bool)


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
                    else _coarse_ok(self.clear(window)[j], self.factor, tuple(s - t + 1 for s, t in zip(lev.shape, w))),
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
    coarse = _coarse_candidates(pool.levels(W), weight, data, f, n_cand)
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


def _resimulate(
    labels,
    mask,
    seam,
    pool: _Pool,
    template,
    k,
    rng,
    *,
    iou=RESIM_IOU,
    max_clip=RESIM_CLIP,
    fill=RESIM_FILL,
    margin=RESIM_MARGIN,
    soft=RESIM_SOFT,
    n_cand=8,
    porosity=None,
):
    """Re-simulate every grain a seam crosses (not touching the wall) as whole training grains.

    For each such grain, in random order: a window around it (the template, or the grain's box plus
    ``margin`` voxels on each side if larger) is searched for in the training image like a patch (the
    coarse FFT search, then the ``n_cand`` best re-ranked at full resolution), every voxel of the window
    known except the grain's own, which count as soft solid data (weight ``soft``). At each of the ``k``
    best places, the whole training grains lying at least half inside the grain's voxels (or else the one
    overlapping it best: the grain is part of a training grain) are a candidate set. A set replaces the
    grain when

    - it overlaps the grain by an IoU of at least ``iou``,
    - none of its grains loses more than ``max_clip`` of its voxels to other grains or the container
      (neighbours are never changed: the pasted grains are clipped, not them), and
    - it puts back at least ``fill`` of the grain's solid, unless the pack then still has no more pore
      space than ``porosity`` (the training image's, by default): replacing a grain two half-grains
      fused into by one real grain leaves a hole, and holes may only spend the pack's excess solid;

    of the sets that pass, the best overlap wins. The seam map is cleared on the pasted grains' voxels.
    ``labels`` and ``seam`` are changed in place.

    Returns the labels (pieces smaller than the training image's smallest grain, split off a clipped grain,
    become void), the per-label flags of pasted grains, how many grains were replaced, and the placements
    (label, transform, training label, shift with pack index = training index + shift).
    """
    f = pool.factor
    T = tuple(template)
    flagged = np.flatnonzero(seam_flags(labels, seam, fraction=0.0, min_voxels=1) & ~wall_flags(labels, mask)) + 1
    boxes = ndi.find_objects(labels)
    nxt = int(labels.max()) + 1
    pasted_ids, placements = [], []  # placements: (label, transform, training grain, shift)
    replaced = 0
    min_size = min(int(s[1:][s[1:] > 0].min()) for s in pool.sizes)
    solid = int(np.count_nonzero(labels))
    if porosity is None:
        porosity = float(np.mean(pool.labels[0] == 0))
    solid_floor = (1.0 - porosity) * np.count_nonzero(mask)
    for g in rng.permutation(flagged):
        sl = boxes[g - 1]
        placed = _window(sl, T, margin, f, labels.shape, pool)
        if placed is None:
            continue
        o, W = placed
        win = tuple(slice(a, a + w) for a, w in zip(o, W))
        lw = labels[win]
        R = lw == g
        n_r = int(np.count_nonzero(R))
        best = None  # (overlap, plan, transform, shift, solid put back)
        for j, p in _matches(labels, mask, pool, o, W, R, soft, n_cand, k):
            lab = pool.labels[j]
            under = lab[tuple(slice(q, q + w) for q, w in zip(p, W))][R]
            cnt = np.bincount(under, minlength=pool.sizes[j].size)
            cnt[0] = 0
            ids = np.flatnonzero(cnt)
            if ids.size == 0:
                continue
            size = pool.sizes[j]
            sel = ids[cnt[ids] >= 0.5 * size[ids]]
            if sel.size == 0:
                sel = ids[[int(np.argmax(cnt[ids] / (size[ids] + n_r - cnt[ids])))]]
            if not pool.whole[j][sel].all():
                continue
            inter = int(cnt[sel].sum())
            total = int(size[sel].sum())
            overlap = inter / (total + n_r - inter)
            if overlap < iou or (best is not None and overlap <= best[0]):
                continue
            plan, put_total = [], 0
            for t in sel:
                tsl = pool.boxes[j][t - 1]
                psl = tuple(slice(b.start - q + c, b.stop - q + c) for b, q, c in zip(tsl, p, o))
                if any(b.start < 0 or b.stop > n for b, n in zip(psl, labels.shape)):
                    break
                grain = lab[tsl] == t
                there = labels[psl]
                put = grain & ((there == 0) | (there == g)) & mask[psl]
                n_put = int(np.count_nonzero(put))
                if size[t] - n_put > max_clip * size[t]:
                    break
                put_total += n_put
                plan.append((psl, put, t))
            else:
                if put_total >= fill * n_r or solid - n_r + put_total >= solid_floor:
                    best = (overlap, plan, j, tuple(c - q for c, q in zip(o, p)), put_total)
        if best is None:
            continue
        _, plan, j, shift, put_total = best
        view = labels[sl]
        view[view == g] = 0
        solid += put_total - n_r
        for i, (psl, put, t) in enumerate(plan):
            gid = g if i == 0 else nxt
            nxt += i > 0
            labels[psl][put] = gid
            seam[psl][put] = 0.0
            pasted_ids.append(gid)
            placements.append((gid, j, int(t), shift))
        replaced += 1
    # a clipped grain may fall into pieces: specks smaller than any training grain go to void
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
    flags = np.zeros(int(labels.max()) + 1, bool)
    flags[pasted_ids] = True
    return labels, flags, replaced, placements


def fill_notches(labels, mask, porosity: float, *, layers: int = 2, sigma: float = 1.5) -> int:
    """Grow the grains into the void until the pack inside ``mask`` has ``porosity``: in at most ``layers``
    layers, the void voxels face-adjacent to a grain with the most solid around them (the solid phase blurred
    by a Gaussian of ``sigma`` voxels) first: the notches a seam leaves where two patterns' surfaces miss, and
    crevices. Each filled voxel joins the grain it shares most faces with (the smallest label on a tie), so a
    grain stays one piece; grains never lose a voxel. ``labels`` is changed in place; returns the voxels filled.

    Parameters
    ----------
    labels : ndarray of int
        Changed in place.
    mask : ndarray of bool
    porosity : float
        The porosity to reach.
    layers : int
    sigma : float
        Gaussian of the enclosure measure, voxels.

    Returns
    -------
    int
        Voxels filled.
    """
    need = int(round((1.0 - porosity) * np.count_nonzero(mask))) - int(np.count_nonzero(labels))
    if need <= 0:
        return 0
    struct = ndi.generate_binary_structure(labels.ndim, 1)
    blurred = ndi.gaussian_filter((labels > 0).astype(np.float32), sigma).ravel()
    flat = labels.reshape(-1)
    got = 0
    for _ in range(int(layers)):
        solid = labels > 0
        idx = np.flatnonzero(mask & ~solid & ndi.binary_dilation(solid, struct))
        if got >= need or not idx.size:
            break
        take = idx[np.argsort(-blurred[idx], kind="stable")[: need - got]]
        coords = np.unravel_index(take, labels.shape)
        nb = []
        for ax in range(labels.ndim):
            for d in (-1, 1):
                c = list(coords)
                c[ax] = np.clip(c[ax] + d, 0, labels.shape[ax] - 1)
                nb.append(labels[tuple(c)])
        nb = np.stack(nb, axis=1)
        votes = ((nb[:, :, None] == nb[:, None, :]) & (nb[:, None, :] > 0)).sum(axis=1)
        key = votes.astype(np.int64) * (int(labels.max()) + 1) - nb  # most faces, then the smallest label
        key[nb == 0] = np.iinfo(np.int64).min
        flat[take] = nb[np.arange(take.size), np.argmax(key, axis=1)]
        got += int(take.size)
    return got


def blur_order(voxels: np.ndarray, candidates: np.ndarray, sigma: float, *, floor: float | None = None) -> np.ndarray:
    """Flat indices of the ``candidates`` (a boolean array of ``voxels``' shape), the highest first by the
    indicator of ``voxels`` blurred by a Gaussian of ``sigma`` voxels (zero outside the array); a stable sort,
    so the same input gives the same order. ``floor``: only the candidates blurred above it. The rule by which
    `smooth_seams` moves a grain's voxels and `grainforge.refine.regrow` grows a placed grain back.

    Parameters
    ----------
    voxels, candidates : ndarray of bool
    sigma : float
    floor : float, optional
        Candidates blurred below it are left out.

    Returns
    -------
    ndarray of int
    """
    blurred = ndi.gaussian_filter(voxels.astype(np.float32), sigma, mode="constant").ravel()
    cand = np.flatnonzero(candidates)
    if floor is not None:
        cand = cand[blurred[cand] > floor]
    return cand[np.argsort(-blurred[cand], kind="stable")]


def smooth_seams(labels, mask, seam, grains, *, sigma: float = 1.5, reach: float = SMOOTH_REACH, fixed=None) -> int:
    """Smooth the steps and notches a seam leaves on ``grains``, each keeping its voxel count.

    For each grain (in the order given), only its voxels and the void within ``reach`` voxels of a seam
    (``seam > 0``) may change: the grain's share there is moved to the voxels of that
    zone, among its own and the void's inside ``mask``, where its indicator blurred by a Gaussian of ``sigma``
    voxels is highest (a stable sort: the same input, the same output). That is one volume-preserving step of
    mean-curvature flow: material moves from a seam's ridges into its notches. Neighbouring grains never lose
    or gain a voxel, the grain's voxels away from seams stay, voxels where ``fixed`` is True (hard data) stay,
    and a grain the step would break into pieces is left as it was. ``labels`` is changed in place; returns
    the number of grains smoothed.

    Parameters
    ----------
    labels : ndarray of int
        Changed in place.
    mask : ndarray of bool
    seam : ndarray of float
    grains : sequence of int
        The labels to smooth.
    sigma : float
    reach : float
        Voxels within this distance of a seam may change.
    fixed : ndarray of bool, optional
        Voxels that keep their label (hard data).

    Returns
    -------
    int
        Grains smoothed.
    """
    if sigma <= 0 or not len(grains):
        return 0
    # the zone: within reach of a seam voxel (a dilation by the ball of that radius: the voxels a distance
    # transform would give, without its grid of floats)
    zone = seam > 0
    r = int(np.floor(reach))
    if r > 0:
        offsets = np.indices((2 * r + 1,) * labels.ndim) - r
        zone = ndi.binary_dilation(zone, structure=(offsets**2).sum(axis=0) <= float(reach) ** 2)
    zone &= mask
    if fixed is not None:
        zone &= ~fixed
    struct = ndi.generate_binary_structure(labels.ndim, 1)
    pad = int(np.ceil(3 * sigma)) + 1
    objs = ndi.find_objects(labels)
    done = 0
    for g in grains:
        sl = objs[g - 1] if g - 1 < len(objs) else None
        if sl is None:
            continue
        box = tuple(slice(max(s.start - pad, 0), min(s.stop + pad, n)) for s, n in zip(sl, labels.shape))
        sub = labels[box]
        own = sub == g
        free = zone[box] & ((sub == 0) | own)
        n = int(np.count_nonzero(own & free))
        if n == 0:
            continue
        new = own & ~free
        new.ravel()[blur_order(own, free, sigma)[:n]] = True
        if np.array_equal(new, own) or ndi.label(new, structure=struct)[1] != 1:
            continue
        sub[own & ~new] = 0
        sub[new] = g
        done += 1
    return done


def cylinder_mask(shape, *, radius: float | None = None) -> np.ndarray:
    """A cylinder along axis 0 inscribed in ``shape`` (z, y, x), or of ``radius`` voxels, centred; in 2D
    (``shape`` (y, x)) its cross-section, a disk.

    Parameters
    ----------
    shape : sequence of 2 or 3 int
    radius : float, optional
        Voxels; the inscribed radius by default.

    Returns
    -------
    ndarray of bool
    """
    shape = tuple(int(v) for v in shape)
    if len(shape) not in (2, 3):
        raise InputError(f"a cylinder needs a 3D shape (z, y, x), or a 2D one (y, x) for a disk, got {shape}")
    ny, nx = shape[-2:]
    r = min(ny, nx) / 2.0 if radius is None else float(radius)
    if not (np.isfinite(r) and r > 0) or 2 * r > min(ny, nx) + 1e-9:
        raise InputError(f"cylinder radius {radius!r} must be positive and fit the grid {shape}")
    y = np.arange(ny) - (ny - 1) / 2.0
    x = np.arange(nx) - (nx - 1) / 2.0
    disc = y[:, None] ** 2 + x[None, :] ** 2 <= r * r
    return np.broadcast_to(disc, shape).copy()


#: template = "auto": the smallest multiple of 8 voxels at least this many times the scan's d90 (the 90th
#: percentile of its whole grains' equivalent diameters): a patch holds its largest grains with their contacts
TEMPLATE_OVER_D90 = 1.5


def auto_sizes(training, *, levels: int = 2) -> dict:
    """Template and overlap set from the scan's grains: ``template`` the smallest multiple of 8 voxels (and of
    the coarse factor) at least `TEMPLATE_OVER_D90` times the d90 of the whole grains' equivalent
    diameters, lowered until the training region holds at least (template / 2)^d windows of it;
    ``overlap`` a quarter of it.

    Parameters
    ----------
    training : Sample or ndarray of int
        The segmented scan: its distribution grains and region (a bare label image: its grains clear of
        the image's faces).
    levels : int
        Search levels of the generation (the template must coarsen evenly).

    Returns
    -------
    dict with ``template``, ``overlap`` (voxels), ``d90`` (voxels), ``capped`` (True when the scan is too
    small for a template that holds its largest grains).
    """
    labels = _training_labels(training)
    sizes = np.bincount(labels.ravel())[1:].astype(float)
    table = getattr(training, "table", None)
    if table is not None and hasattr(training, "distribution_rows"):
        keep = np.zeros(sizes.size, bool)
        keep[np.asarray(table["label"])[training.distribution_rows] - 1] = True
    else:
        from .region import cut_flags

        keep = ~cut_flags(labels, None)
        if keep.sum() < 3:
            keep[:] = True
    sizes = sizes[keep & (sizes > 0)]
    # equivalent diameter in voxels: of the sphere (3D) or disk (2D) of the grain's voxel count
    d = (6 * sizes / np.pi) ** (1 / 3) if labels.ndim == 3 else np.sqrt(4 * sizes / np.pi)
    d90 = float(np.percentile(d, 90)) if d.size else 0.0
    step = max(8, 2 ** (int(levels) - 1) * 2)
    want = int(np.ceil(TEMPLATE_OVER_D90 * d90 / step) * step) if d90 > 0 else 32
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
    if want > cap:
        log.warning(
            "the scan is small for its grains: a template that holds its largest grains (d90 %.1f voxels) "
            "would be %d voxels, the training region allows %d; the pack may not hold grains as large as "
            "the scan's. A larger scan or region helps",
            d90,
            want,
            cap,
        )
    return {"template": int(template), "overlap": max(int(template) // 4, 1), "d90": d90, "capped": want > cap}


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
    relabel : {"resegment", "pasted"}
        How the pack's grains are named. ``"resegment"`` splits the pack's solid phase with the scan's own
        watershed (``split``), so pack and scan grains are defined alike; seams through disagreeing content
        flag the grains they cross. ``"pasted"`` keeps the training grains' labels, merging pieces that
        coincide in an overlap or share a face wider than ``contact_quantile``.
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
    relabel: str = "resegment"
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
        if self.relabel not in ("resegment", "pasted"):
            raise InputError(f"relabel must be 'resegment' or 'pasted', got {self.relabel!r}")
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


@dataclass
class _Problem:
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


@dataclass
class _Pasted:
    """The grid after the patches: provisional labels, seam costs, disagreement counts and, for
    ``relabel="pasted"``, the union-find of the provisional grains with what the cuts took from them."""

    labels: np.ndarray
    seam: np.ndarray
    disagreement: np.ndarray
    grains: _Grains
    losses: list
    patch_of: list
    patches: int


def _problem(training, grid, opts: GenerateOptions, hard, spacing) -> _Problem:
    """Check the grid, sizes and hard data against the training image and build the pattern pool."""
    ti_labels = _training_labels(training)
    ndim = ti_labels.ndim
    sp = spacing if spacing is not None else getattr(training, "spacing", None)
    from .io.images import check_spacing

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
    template, overlap, levels = opts.template, opts.overlap, int(opts.levels)
    if template == "auto":
        template = auto_sizes(training, levels=levels)["template"]
    if overlap == "auto":
        overlap = tuple(max(t // 4, 1) for t in _as_tuple(template, ndim, "template"))
    T = _as_tuple(template, ndim, "template")
    try:
        O = tuple(int(x) for x in np.broadcast_to(np.asarray(overlap), (ndim,)))
    except (ValueError, TypeError):
        raise InputError(f"overlap must be one number or {ndim} (one per axis), got {overlap!r}") from None
    if any(o < 1 or o >= t for o, t in zip(O, T)):
        raise InputError(f"overlap {overlap!r} must be at least 1 and smaller than the template {T}")
    if any(g < t for g, t in zip(mask.shape, T)):
        raise InputError(f"grid {mask.shape} is smaller than the template {T} along some axis")
    if any(s < t for s, t in zip(ti_labels.shape, T)):
        raise InputError(f"template {T} is larger than the training image {ti_labels.shape}")
    split = opts.split
    if split is None:
        # the scan's split as it was run: "auto" h and sigma resolved to the voxels the scan's grains gave
        meta = getattr(training, "meta", {}) or {}
        used = dict(meta.get("params", {}) or {})
        used.update({k: v for k, v in (meta.get("split") or {}).items() if k in ("h", "sigma")})
        split = {k: used[k] for k in ("h", "sigma", "min_size") if k in used and not isinstance(used[k], str)}
    factor = 2 ** (levels - 1)
    if any(t // factor < 2 for t in T):
        raise InputError(f"levels={levels} coarsens the template {T} below 2 voxels")
    if hard is not None:
        hard = np.asarray(hard)
        if hard.shape != mask.shape:
            raise InputError(f"hard data shape {hard.shape} differs from the grid {mask.shape}")
        if not np.isin(hard, (-1, 0, 1)).all():
            raise InputError("hard data must hold only -1 (unknown), 0 (void) and 1 (solid)")

    # the pattern pool: transformed training images, their spectra at the coarse level
    pool_labels = [np.ascontiguousarray(f(ti_labels)) for f in transforms(ndim, opts.symmetry)]
    pool_solid = [(lab > 0).astype(np.float64) for lab in pool_labels]
    Tc = tuple(t // factor for t in T)
    # the sample's region: training windows only inside it, its porosity, grains its boundary cuts
    region = getattr(training, "region", None)
    pool_outside = clear = ti_cut = None
    ti_porosity = float(np.mean(ti_labels == 0))
    if region is not None and not np.all(region):
        region = np.asarray(region, bool)
        pool_outside = [np.ascontiguousarray(~f(region)) for f in transforms(ndim, opts.symmetry)]
        clear = [window_clear(o, T) for o in pool_outside]
        if not any(c.any() for c in clear):
            raise InputError(
                f"the sample's region holds no {T} training window: a smaller template, or a larger "
                f"region ([input] region)"
            )
        ti_porosity = float(np.mean(ti_labels[region] == 0))
        table = getattr(training, "table", None)
        if table is not None:
            ti_cut = np.zeros(int(ti_labels.max()), bool)
            ti_cut[np.asarray(table["label"]) - 1] = np.asarray(table["border"], bool)
    coarse = [
        _Level(
            _block_mean(s, factor),
            Tc,
            None
            if clear is None
            else _coarse_ok(clear[j], factor, tuple(a // factor - t + 1 for a, t in zip(s.shape, Tc))),
        )
        for j, s in enumerate(pool_solid)
    ]
    return _Problem(
        mask, sp, T, O, factor, ti_labels, ti_porosity, pool_labels, pool_solid, coarse, pool_outside, clear,
        ti_cut, hard, split,
    )  # fmt: skip


def _paste_patches(pb: _Problem, opts: GenerateOptions, rng, progress: bool) -> _Pasted:
    """Search and paste: visit the patches along the path; for each, find the training windows that best
    match what is already simulated (FFT, coarse to fine), pick one, paste it through the minimum-error
    cut of the overlap, blended across the seam; record the seam's cost and the disagreement."""
    mask, T, O, ndim = pb.mask, pb.template, pb.overlap, pb.mask.ndim
    hard, factor, clear = pb.hard, pb.factor, pb.clear
    pool_labels, pool_solid = pb.pool_labels, pb.pool_solid
    k, blend = int(opts.k), opts.blend
    labels = np.zeros(mask.shape, np.int32)  # provisional ids (int32: 4 bytes a voxel)
    filled = np.zeros(mask.shape, bool)
    seam = np.zeros(mask.shape, np.float32)
    disagreement = np.zeros(mask.shape, np.uint8)
    grains = _Grains()
    losses = []  # (grain, ids that took its voxels, their counts, threshold): judged once merges are known
    patch_of = [-1]  # provisional grain id -> patch number

    steps = [t - o for t, o in zip(T, O)]
    starts = [_starts(n, t, s) for n, t, s in zip(mask.shape, T, steps)]
    origins = [o for o in itertools.product(*starts) if mask[tuple(slice(a, a + t) for a, t in zip(o, T))].any()]
    # the window's faces: overlap voxels there border old content outside the window and stay old
    face = np.ones(T, bool)
    face[tuple(slice(1, -1) for _ in T)] = False
    if opts.path == "random":
        origins = [origins[i] for i in rng.permutation(len(origins))]

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(origins), desc="generate", unit="patch")
    n_cand = max(4 * k, 16)
    pasted = 0
    for origin in origins:
        win = tuple(slice(a, a + t) for a, t in zip(origin, T))
        inside = mask[win]
        known = filled[win] & inside
        todo = inside & ~filled[win]
        if bar is not None:
            bar.update()
        if not todo.any():
            continue
        chosen = None  # (take_new, cost, flow) of the candidate, when the choice computed it
        hard_win = hard[win] if hard is not None else None
        old_solid = labels[win] > 0
        todo_neighbour = ndi.binary_dilation(todo) & known  # the same for every candidate

        def cut(j, p):
            new_solid = pool_labels[j][tuple(slice(a, a + t) for a, t in zip(p, T))] > 0
            return _overlap_cut(old_solid, new_solid, known, todo_neighbour, face, hard_win)

        data = (labels[win] > 0).astype(np.float64)
        weight = known.astype(np.float64)
        if hard is not None:
            hw = hard[win]
            hk = (hw >= 0) & inside & ~known
            weight[hk] = opts.hard_weight
            data[hk] = hw[hk]
        # ---- search
        if weight.sum() == 0 or not opts.match:
            if clear is None:
                which = int(rng.integers(len(pool_labels)))
                valid = tuple(s - t + 1 for s, t in zip(pool_labels[which].shape, T))
                pos = tuple(int(rng.integers(v)) for v in valid)
            else:  # a random window inside the region
                which = int(rng.choice([j for j, c in enumerate(clear) if c.any()]))
                spots = np.flatnonzero(clear[which])
                pos = tuple(int(v) for v in np.unravel_index(spots[int(rng.integers(spots.size))], clear[which].shape))
        else:
            cands = _coarse_candidates(pb.coarse, weight, data, factor, n_cand)
            # re-rank at full resolution over the factor^d offsets of each coarse candidate
            scored = []
            for _, j, pc in cands:
                ti = pool_solid[j]
                lim = tuple(s - t for s, t in zip(ti.shape, T))
                for off in np.ndindex(*([factor] * ndim)):
                    p = tuple(min(c * factor + o, m) for c, o, m in zip(pc, off, lim))
                    if clear is not None and not clear[j][p]:
                        continue
                    w_ti = ti[tuple(slice(a, a + t) for a, t in zip(p, T))]
                    scored.append((float(np.sum(weight * (w_ti - data) ** 2)), j, p))
            scored = sorted(set(scored), key=lambda c: (c[0], c[1], c[2]))
            best = scored[0][0]
            if opts.tol is not None:
                among = [c for c in scored if c[0] <= (1.0 + opts.tol) * best + 1e-9]
            else:
                among = scored[:k]
            if opts.pick == "cheapest_cut" and known.any():
                cuts = [cut(j, p) for _, j, p in among]
                i = int(np.argmin([c[2] for c in cuts]))
                _, which, pos = among[i]
                chosen = cuts[i]
            else:
                _, which, pos = among[int(rng.integers(len(among)))]
        cand = pool_labels[which][tuple(slice(a, a + t) for a, t in zip(pos, T))]
        new_solid = cand > 0
        # ---- cut
        if known.any():
            take_new, cost, _ = chosen if chosen is not None else cut(which, pos)
            # the seam: known voxels on either side of the cut
            cut_edge = (ndi.binary_dilation(take_new) & known & ~take_new) | (
                ndi.binary_dilation(known & ~take_new) & take_new
            )
            seam[win][cut_edge] += cost[cut_edge].astype(np.float32)
            disagreement[win][known & (old_solid != new_solid)] += 1
        else:
            take_new = np.zeros(known.shape, bool)
        take = (take_new | todo) & inside
        # ---- labels: new ids for the candidate's grains, merges across the overlap
        cand_ids = np.unique(cand[new_solid])
        ids = grains.new(len(cand_ids))
        patch_of.extend([pasted] * len(ids))
        lut = np.zeros(int(cand.max()) + 1, np.int64)
        lut[cand_ids] = ids
        new_lab = lut[cand]
        old_lab = labels[win]
        if known.any() and opts.relabel == "pasted":
            ov = known & old_solid & new_solid
            pairs, counts = np.unique(np.stack([old_lab[ov], new_lab[ov]]), axis=1, return_counts=True)
            old_n = dict(zip(*np.unique(old_lab[known & old_solid], return_counts=True)))
            new_n = dict(zip(*np.unique(new_lab[known & new_solid], return_counts=True)))
            for (a, b), c in zip(pairs.T, counts):
                if c >= MERGE_FRACTION * max(old_n[a], new_n[b]):
                    grains.union(int(a), int(b))
            lost_old = known & old_solid & take  # old voxels the new patch overwrites
            lost_new = known & new_solid & ~take & inside  # new voxels the old content keeps
            for lost, mine, other, sizes in ((lost_old, old_lab, new_lab, old_n), (lost_new, new_lab, old_lab, new_n)):
                for g in np.unique(mine[lost]):
                    here = lost & (mine == g)
                    repl, cnt = np.unique(other[here], return_counts=True)
                    losses.append((int(g), repl, cnt, max(3.0, CUT_FRACTION * sizes[g])))
        view = labels[win]
        if blend > 0 and known.any() and take_new.any():
            alpha = _ramp(take, blend)
            alpha[todo] = 1.0
            alpha[~inside] = 0.0
            mixed = (1.0 - alpha) * _sdf(old_solid) + alpha * _sdf(new_solid)
            prefer_new = alpha >= 0.5
            lab_b = np.where(prefer_new, np.where(new_solid, new_lab, old_lab), np.where(old_solid, old_lab, new_lab))
            lab_b[mixed >= 0] = 0
            touched = inside & (alpha > 0)
            view[touched] = lab_b[touched]
        else:
            view[take] = new_lab[take]
        filled[win] |= inside
        pasted += 1
    if bar is not None:
        bar.close()
    labels[~mask] = 0
    return _Pasted(labels, seam, disagreement, grains, losses, patch_of, pasted)


def _relabel(pb: _Problem, pz: _Pasted, opts: GenerateOptions):
    """Name the pack's grains (``opts.relabel``) and flag those a seam cut; the hard data enforced.
    Returns (labels, seam_cut per label, hard_mismatch)."""
    from skimage.segmentation import relabel_sequential

    mask, hard, labels, ndim = pb.mask, pb.hard, pz.labels, pb.mask.ndim
    hard_mismatch = None
    if opts.relabel == "pasted":
        # grains split by a seam: two pieces from different patches whose shared face is wider than
        # any contact between two real grains of the scan are one grain cut in two
        grains = pz.grains
        limit = contact_limit(pb.ti_labels, quantile=opts.contact_quantile)
        pairs, faces = contacts(labels)
        if len(pairs):
            size = np.bincount(labels.ravel())
            rel = faces / np.minimum(size[pairs[:, 0]], size[pairs[:, 1]]) ** ((ndim - 1) / ndim)
            patch = np.asarray(pz.patch_of)
            for (a, b), r in zip(pairs, rel):
                if patch[a] != patch[b] and r > limit:
                    grains.union(int(a), int(b))
        roots = grains.roots()
        final, fw, _ = relabel_sequential(roots[labels])
        cut = np.zeros(int(final.max()), bool)
        for g, repl, cnt, thr in pz.losses:
            r = roots[g]
            continued = cnt[(repl > 0) & (roots[repl] == r)].sum()
            if cnt.sum() - continued >= thr and fw[r] > 0:
                cut[fw[r] - 1] = True
        if hard is not None:
            final, hard_mismatch = _enforce_hard(final, hard, mask)
    else:
        # the pack's solid phase split into grains exactly as the scan's was
        from .split import split_grains

        solid = labels > 0
        if hard is not None:
            solid, hard_mismatch = _enforce_hard(solid, hard, mask)
        final = split_grains(solid, **pb.split) if solid.any() else np.zeros(mask.shape, np.int32)
        if hard is not None:  # an isolated hard solid voxel is a speck to the watershed: put it back
            final, _ = _enforce_hard(final, hard, mask)
        cut = seam_flags(final, pz.seam)
    final, cut = _one_piece_per_label(final, cut)
    return final, cut, hard_mismatch


def _resimulate_seam_grains(pb: _Problem, pz: _Pasted, opts: GenerateOptions, final, cut, rng):
    """Re-simulate the grains a seam crosses as whole training grains (`_resimulate`); with ``refill``,
    the freed solid back into the grains (`fill_notches`). Returns (labels, seam_cut, re-simulated count)."""
    from skimage.segmentation import relabel_sequential

    hard, mask = pb.hard, pb.mask
    pool = _Pool(
        pb.pool_labels, pb.pool_solid, pb.factor, pb.coarse, outside=pb.pool_outside, cut=pb.ti_cut,
        template=pb.template, clear=pb.clear,
    )  # fmt: skip
    rules = dict(iou=REFILL_IOU, fill=0.0, max_clip=REFILL_CLIP) if opts.refill else {}
    final, pasted_whole, resimulated, _ = _resimulate(
        final, mask, pz.seam, pool, pb.template, max(int(opts.k), 8), rng, porosity=pb.ti_porosity, **rules
    )
    if opts.refill:
        fill_notches(final, mask, pb.ti_porosity)
    flags = np.zeros(pasted_whole.size, bool)  # per label, seam_cut as it was
    flags[1 : cut.size + 1] = cut
    flags &= ~pasted_whole  # a whole training grain: no seam runs through it
    if hard is not None:
        final, _ = _enforce_hard(final, hard, mask)
    final, fw, _ = relabel_sequential(final)
    cut = np.zeros(int(final.max()), bool)
    new_ids = np.asarray(fw[np.arange(flags.size)])
    cut[new_ids[new_ids > 0] - 1] = flags[new_ids > 0]
    final, cut = _one_piece_per_label(final, cut)
    return final, cut, resimulated


def _wall_rule(final, mask, cut, wall: str):
    """Flag the grains the container wall cuts; with ``wall="remove"`` remove them.
    Returns (labels, seam_cut, wall_cut)."""
    from skimage.segmentation import relabel_sequential

    wall_cut = wall_flags(final, mask)
    if wall == "remove" and wall_cut.any():
        drop = np.concatenate([[False], wall_cut])
        final[drop[final]] = 0
        final, _, _ = relabel_sequential(final)
        keep = ~wall_cut
        cut, wall_cut = cut[keep], np.zeros(int(keep.sum()), bool)
    return final, cut, wall_cut


def generate(
    training,
    grid,
    options: GenerateOptions | None = None,
    *,
    hard=None,
    spacing=None,
    rng=None,
    progress: bool = False,
    **kwargs,
) -> Pack:
    """Simulate a new labelled pack from a training image on a grid of any shape.

    The steps, in order: search and paste the patches (`_paste_patches`), name the grains (`_relabel`),
    re-simulate the grains seams cross (`_resimulate_seam_grains`), smooth the seams (`smooth_seams`), the
    wall rule (`_wall_rule`).

    Parameters
    ----------
    training : Sample or ndarray of int
        The segmented scan: grain labels, 0 for void. Its spacing is the pack's unless given.
    grid : tuple of int or ndarray of bool
        The grid's shape (a full box), or a boolean mask of the container (True: inside).
    options : GenerateOptions, optional
        The simulation's options; keywords of `GenerateOptions` given here override its fields.
    hard : ndarray of int8, optional
        Hard data on the grid: 1 solid, 0 void, -1 unknown. Matched with ``hard_weight`` per voxel.
    spacing : float or sequence of float, optional
        Voxel size of the pack; the training Sample's by default.
    rng : None, int or numpy.random.Generator
        Same seed, same pack, bit for bit.
    progress : bool
        A progress bar over the patches.
    **kwargs
        Fields of `GenerateOptions` (``template``, ``overlap``, ``k``, ...).

    Returns
    -------
    Pack
    """
    from dataclasses import replace

    t_start = time.perf_counter()
    opts = GenerateOptions(**kwargs) if options is None else replace(options, **kwargs)
    rng = np.random.default_rng(rng)
    pb = _problem(training, grid, opts, hard, spacing)
    pz = _paste_patches(pb, opts, rng, progress)
    final, cut, hard_mismatch = _relabel(pb, pz, opts)
    resimulated = 0
    if opts.resimulate and final.any():
        final, cut, resimulated = _resimulate_seam_grains(pb, pz, opts, final, cut, rng)
    smoothed = 0
    if opts.smooth > 0 and cut.any():
        fixed = pb.hard >= 0 if pb.hard is not None else None
        smoothed = smooth_seams(final, pb.mask, pz.seam, np.flatnonzero(cut) + 1, sigma=opts.smooth, fixed=fixed)
    final, cut, wall_cut = _wall_rule(final, pb.mask, cut, opts.wall)
    if not final.any():
        raise InputError(
            f"the pack holds no grain: its container holds {int(pb.mask.sum())} voxels and no scan grain of "
            f"at least the segmentation's min_size fits in it whole; give a larger container (grid shape "
            f"or mask)"
        )
    pack = Pack(
        labels=final.astype(np.int32),
        mask=pb.mask,
        spacing=pb.spacing,
        seam=pz.seam,
        disagreement=pz.disagreement,
        seam_cut=cut,
        wall_cut=wall_cut,
        patches=pz.patches,
        hard_mismatch=hard_mismatch,
        resimulated=resimulated,
        smoothed=smoothed,
        template=pb.template,
        overlap=pb.overlap,
    )
    log.info("generated %s in %.1f s", pack, time.perf_counter() - t_start)
    return pack


def measure(sample, pack: Pack, *, progress: bool = False) -> tuple[Pack, dict]:
    """A generated pack's grains measured and its error against the scan.

    Parameters
    ----------
    sample : Sample
        The scan the pack was generated from.
    pack : Pack
    progress : bool
        A progress bar over the pack's grains.

    Returns
    -------
    pack : Pack
        With its descriptor table (``pack.table``), which the mismatch stage reads.
    summary : dict
        `grainforge.metrics.pack_errors`, the scan's own halves' KS distances, the grains, and the grains
        cut by seams and by the wall.
    """
    from dataclasses import replace

    from . import metrics
    from .descriptors import describe

    pack = replace(pack, table=describe(pack.labels, spacing=pack.spacing, progress=progress))
    summary = {
        "grains": pack.n_grains,
        **metrics.pack_errors(sample, pack, table=pack.table),
        "ks_scan_halves": metrics.ks_between_halves(sample.table, sample.shape_names, rows=sample.distribution_rows),
        "seam_cut": int(pack.seam_cut.sum()),
        "wall_cut": int(pack.wall_cut.sum()),
        "hard_mismatch": pack.hard_mismatch,
    }
    return pack, summary
