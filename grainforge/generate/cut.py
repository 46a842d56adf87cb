"""The minimum-error cut of a patch's overlap (PyMaxflow), and which grains a seam cuts."""

from __future__ import annotations

import numpy as np

__all__ = ["min_cut", "seam_cut", "seam_flags"]

#: an old and a new grain are the same grain when their shared overlap voxels are at least this
#: fraction of each one's overlap voxels (mutual, so a grain touching another is not merged into it)
MERGE_FRACTION = 0.5
#: a grain counts as cut by a seam when it loses at least this fraction of its overlap voxels
CUT_FRACTION = 0.1
#: cost of cutting through solid where old and new agree, against 1 for a disagreeing voxel:
#: seams then run through the pore space where they can
CUT_SOLID_COST = 0.25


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


def overlap_cut(old_solid, new_solid, known, todo_neighbour, face, hard=None, keep_old=None):
    """The minimum-error cut of a window's overlap (``known``) between the content there and a candidate:
    overlap voxels on the window's faces stay old (old content outside the window borders them), those
    next to the unfilled part (``todo_neighbour``) take the new; a hard voxel stays with the side that
    agrees with it; ``keep_old`` voxels (a block's neighbours) stay old. Returns (overlap voxels that take the
    new content, per-voxel cost, the cut's cost)."""
    cost = (old_solid != new_solid) + CUT_SOLID_COST * (old_solid | new_solid)
    old_tie, new_tie = known & face & ~todo_neighbour, todo_neighbour
    if hard is not None:
        agree_old = (hard >= 0) & known & (old_solid == (hard == 1)) & (new_solid != (hard == 1))
        agree_new = (hard >= 0) & known & (new_solid == (hard == 1)) & (old_solid != (hard == 1))
        old_tie, new_tie = (old_tie | agree_old) & ~agree_new, (new_tie & ~agree_old) | agree_new
    if keep_old is not None:
        old_tie, new_tie = old_tie | (keep_old & known), new_tie & ~keep_old
    take_new, flow = min_cut(known, old_tie, new_tie, cost, return_cost=True)
    return take_new, cost, flow


def seam_cut(on_seam, sizes, *, fraction: float = 0.05, min_voxels: int = 3):
    """The seam-cut rule of `seam_flags` on counts: ``on_seam`` voxels of a grain of ``sizes`` voxels lie on
    a seam through disagreeing content, at least ``fraction`` of them and ``min_voxels``.

    Parameters
    ----------
    on_seam, sizes : ndarray of int
        Per grain: voxels on a disagreeing seam, and all its voxels.
    fraction : float
        A grain is cut when more than this share of its voxels lies on a seam.
    min_voxels : int
        A grain is cut only when at least this many of its voxels lie on the seam.

    Returns
    -------
    ndarray of bool
    """
    on_seam = np.asarray(on_seam)
    return (on_seam >= min_voxels) & (on_seam >= fraction * np.asarray(sizes))


def seam_flags(labels: np.ndarray, seam: np.ndarray, *, fraction: float = 0.05, min_voxels: int = 3) -> np.ndarray:
    """Per grain: True when a seam through disagreeing content (cost >= 1) runs through at least
    ``fraction`` of its voxels (and ``min_voxels``): the flag marks the grains most touched, for the mismatch
    stage to judge.

    Parameters
    ----------
    labels : ndarray of int
        Grain labels, 0 for void.
    seam : ndarray of float
        The seam cost map.
    fraction : float
        A grain is cut when more than this share of its voxels lies on a seam.
    min_voxels : int
        A grain is cut only when at least this many of its voxels lie on the seam.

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
