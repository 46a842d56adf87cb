"""The container: a cylinder mask, the grains its wall cuts, the hard data kept."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError

__all__ = ["near_wall", "wall_flags", "cylinder_mask"]


def enforce_hard(labels: np.ndarray, hard: np.ndarray, mask: np.ndarray):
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
        The container: where the pack is.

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
        Grain labels, 0 for void.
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


def cylinder_mask(shape, *, radius: float | None = None) -> np.ndarray:
    """A cylinder along axis 0 inscribed in ``shape`` (z, y, x), or of ``radius`` voxels, centred; in 2D
    (``shape`` (y, x)) its cross-section, a disk.

    Parameters
    ----------
    shape : sequence of 2 or 3 int
        The grid, voxels (z, y, x); in 2D a disk.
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


def wall_rule(final, mask, cut, wall: str):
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
