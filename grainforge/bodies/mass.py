"""Mass properties of a grain's voxels (each a solid box): volume, centroid, inertia and principal axes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.images import check_spacing

__all__ = ["MassProperties", "mass_properties"]


@dataclass(frozen=True, repr=False)
class MassProperties:
    """Mass properties per unit density, in the grain's physical (z, y, x) frame.

    Attributes
    ----------
    volume : float
    centroid : ndarray (3,)
    inertia : ndarray (3, 3)
        Inertia tensor about the centroid, per unit density (multiply by density for kg m^2).
    principal : ndarray (3,)
        Principal moments, ascending.
    axes : ndarray (3, 3)
        Principal axes as columns (right-handed), in the order of ``principal``.
    """

    volume: float
    centroid: np.ndarray
    inertia: np.ndarray
    principal: np.ndarray
    axes: np.ndarray

    @property
    def equivalent_radius(self) -> float:
        return float((3.0 * self.volume / (4.0 * np.pi)) ** (1.0 / 3.0))

    def __repr__(self) -> str:
        return (
            f"MassProperties(volume={self.volume:.6g}, centroid={np.round(self.centroid, 6).tolist()}, "
            f"principal={np.round(self.principal, 6).tolist()})"
        )


def check_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 3:
        raise InputError(f"a grain mask must be 3D, got {m.ndim}D")
    m = m.astype(bool)
    if not m.any():
        raise InputError("the grain mask is empty")
    return m


def principal_axes(inertia: np.ndarray):
    w, v = np.linalg.eigh(inertia)
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]
    return w, v


def mass_properties(mask, *, spacing=None) -> MassProperties:
    """Exact mass properties of a voxel grain: the union of its voxels, each a solid box.

    Parameters
    ----------
    mask : ndarray of bool, 3D
        The grain's voxels.
    spacing : float or sequence of 3 float
        Voxel size per axis (z, y, x).

    Returns
    -------
    MassProperties (per unit density), coordinates with voxel i centred at i * spacing.
    """
    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    pts = np.argwhere(m) * sp
    n = len(pts)
    v = float(np.prod(sp))
    c = pts.mean(axis=0)
    d = pts - c
    second = d.T @ d * v  # sum of v * r r^T over voxel centres
    box = v * np.diag(sp**2) / 12.0 * n  # each voxel's own second moment
    s = second + box
    inertia = np.trace(s) * np.eye(3) - s
    w, axes = principal_axes(inertia)
    return MassProperties(volume=n * v, centroid=c, inertia=inertia, principal=w, axes=axes)


def to_xyz(v: np.ndarray) -> np.ndarray:
    """(z, y, x) rows -> (x, y, z) rows: the same points written in the engines' axis order."""
    return np.ascontiguousarray(np.asarray(v, float)[..., ::-1])


def tensor_to_xyz(t: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(t, float)[::-1, ::-1])


def mesh_name(source) -> str:
    return str(source) if isinstance(source, (str, Path)) else "the mesh"


def check_iterations(iterations) -> int:
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise InputError(f"iterations must be a whole number, 0 or more (0: the greedy cover), got {iterations!r}")
    return int(iterations)


def check_clump_options(*, min_radius=0.3, mesh_faces=None, min_voxels=1):
    """`InputError` for options outside their range: a smallest sphere over the equivalent radius in
    (0, 1], a face count and a grain size that are whole and not negative."""
    if not (isinstance(min_radius, (int, float)) and np.isfinite(min_radius) and 0 < min_radius <= 1):
        raise InputError(
            f"min_radius (the smallest member sphere over the grain's equivalent radius) must be in "
            f"(0, 1], got {min_radius!r}"
        )
    if mesh_faces is not None and not (isinstance(mesh_faces, (int, np.integer)) and mesh_faces >= 0):
        raise InputError(f"mesh_faces must be a whole number of faces, 0 for no decimation, got {mesh_faces!r}")
    if not (isinstance(min_voxels, (int, np.integer)) and min_voxels >= 1):
        raise InputError(f"min_voxels must be a whole number, at least 1, got {min_voxels!r}")
