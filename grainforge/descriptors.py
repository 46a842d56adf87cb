"""Per-grain shape descriptors in physical units, and the table that holds them.

3D, per grain: volume (voxel count times voxel volume), equivalent diameter, surface area of a
marching-cubes surface smoothed by Taubin's shrink-free lambda/mu filter, Wadell sphericity,
principal lengths L >= I >= S of the ellipsoid with the grain's second moments, elongation I/L,
flatness S/I, convexity (volume over convex-hull volume, of a slightly blurred level set), centroid and the direction
of the major axis. 2D analogues: area, perimeter (smoothed marching-squares contour), circularity
4 pi A / P^2, major and minor lengths, aspect ratio minor/major, convexity (area over hull area),
centroid and orientation of the major axis.

Conventions: coordinates are (z, y, x) in physical units with voxel ``i`` centred at ``i * spacing``,
as ``skimage.measure.regionprops(..., spacing=...)``. Second moments include each voxel's own extent
(``spacing**2 / 12``), so the lengths of small grains are not biased low.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError
from .io.atomic import atomic_path
from .io.images import check_spacing

__all__ = ["GrainTable", "grain_mesh", "describe"]

log = logging.getLogger(__name__)

COLUMNS_3D = (
    "label",
    "n_voxels",
    "volume",
    "equivalent_diameter",
    "surface_area",
    "sphericity",
    "length_L",
    "length_I",
    "length_S",
    "elongation",
    "flatness",
    "convexity",
    "centroid_z",
    "centroid_y",
    "centroid_x",
    "axis_z",
    "axis_y",
    "axis_x",
    "border",
)
COLUMNS_2D = (
    "label",
    "n_voxels",
    "area",
    "equivalent_diameter",
    "perimeter",
    "circularity",
    "length_major",
    "length_minor",
    "aspect_ratio",
    "convexity",
    "centroid_y",
    "centroid_x",
    "orientation",
    "border",
)
#: Descriptors that describe shape and size (the ones distributions and samplers use).
SHAPE_3D = ("volume", "sphericity", "elongation", "flatness", "convexity")
SHAPE_2D = ("area", "circularity", "aspect_ratio", "convexity")

TAUBIN = dict(lamb=0.5, nu=0.53, iterations=50)
MAX_SMOOTH_DRIFT = 0.03
CONVEXITY_SIGMA = 1.0  # voxels of the finest axis


@dataclass(frozen=True, repr=False, eq=False)
class GrainTable:
    """Columns of per-grain values, one row per grain, as numpy arrays of equal length."""

    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        lengths = {len(v) for v in self.columns.values()}
        if len(lengths) > 1:
            raise InputError(f"table columns differ in length: {sorted(lengths)}")

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"no column {name!r}; columns are {list(self.columns)}") from None

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    @property
    def names(self) -> list[str]:
        return list(self.columns)

    @property
    def ndim(self) -> int:
        return 3 if "volume" in self.columns else 2

    def select(self, rows) -> "GrainTable":
        """Rows by boolean mask or indices."""
        return GrainTable({k: v[rows] for k, v in self.columns.items()})

    def matrix(self, names) -> np.ndarray:
        """Columns ``names`` stacked as an (n, len(names)) float array."""
        return np.column_stack([np.asarray(self[n], dtype=float) for n in names])

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write as CSV with a header row, atomically."""
        names = self.names
        with atomic_path(path) as tmp:
            with open(tmp, "w", encoding="utf-8", newline="") as f:
                f.write(",".join(names) + "\n")
                for i in range(len(self)):
                    f.write(",".join(_fmt(self.columns[n][i]) for n in names) + "\n")
        return Path(path)

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> "GrainTable":
        path = Path(path)
        try:
            with open(path, encoding="utf-8") as f:
                header = f.readline().strip().split(",")
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot be read as a grain table ({exc})") from exc
        if data.size and data.shape[1] != len(header):
            raise InputError(f"{path}: {data.shape[1]} values per row, header names {len(header)}")
        cols = {}
        for j, name in enumerate(header):
            col = data[:, j] if data.size else np.empty(0)
            if name in _INT_COLUMNS:
                col = col.astype(np.int64)
            elif name == "border":
                col = col.astype(bool)
            cols[name] = col
        return cls(cols)

    def __repr__(self) -> str:
        return f"GrainTable(rows={len(self)}, columns={self.names})"


_INT_COLUMNS = {"label", "n_voxels"}


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def _moments(coords: np.ndarray, spacing: np.ndarray):
    """Centroid, principal variances (descending) and axes (columns) of voxel centres."""
    c = coords.mean(axis=0)
    d = coords - c
    cov = d.T @ d / len(coords) + np.diag(spacing**2 / 12.0)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    evecs = evecs[:, order]
    # a sign convention so the table is reproducible: largest component of each axis positive
    signs = np.sign(evecs[np.argmax(np.abs(evecs), axis=0), np.arange(evecs.shape[1])])
    return c, evals, evecs * signs


def grain_mesh(mask: np.ndarray, spacing, *, smooth: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward-oriented surface of one grain's voxel mask: marching cubes, then Taubin.

    Taubin smoothing removes the voxel staircase without shrinking the grain, but on a grain of a few
    voxels every vertex is a corner and it collapses: the most iterations of (50, 20, 5) that keep the
    enclosed volume within `MAX_SMOOTH_DRIFT` of the raw surface's are used, else none.

    Parameters
    ----------
    mask : ndarray of bool, 3D
        The grain (a crop of it is enough).
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    smooth : bool
        Taubin smoothing of the marching-cubes surface.

    Returns
    -------
    verts : ndarray (V, 3)
        Physical (z, y, x) coordinates; vertex ``v`` sits at index ``v / spacing`` of ``mask``.
    faces : ndarray (F, 3)
    """
    from .mesh import signed_volume, taubin, voxel_surface

    verts, faces = voxel_surface(mask, spacing)
    if smooth:
        raw_volume = signed_volume(verts, faces)
        counts = (TAUBIN["iterations"], 20, 5)
        for trial in taubin(verts, faces, lamb=TAUBIN["lamb"], nu=TAUBIN["nu"], iterations=counts):
            if abs(signed_volume(trial, faces) / raw_volume - 1.0) < MAX_SMOOTH_DRIFT:
                return trial, faces
    return verts, faces


def _convexity_3d(mask: np.ndarray, spacing: np.ndarray) -> float:
    """Volume over convex-hull volume of the 0.5 level set of the mask blurred by a unit Gaussian.

    A Gaussian blur of a convex body's indicator has convex level sets (both are log-concave), so a
    voxelised convex grain measures 1 up to marching-cubes error, while concavities larger than the
    blur are kept. Taubin-smoothed surfaces bend at sharp edges and read a cube as 0.96.
    """
    from skimage.measure import marching_cubes

    from .mesh import hull_volume, signed_volume

    field = ndi.gaussian_filter(np.pad(mask.astype(np.float32), 3), CONVEXITY_SIGMA / spacing * spacing.min())
    level = min(0.5, 0.5 * float(field.max()))  # a one-voxel plate blurs below 0.5
    verts, faces, _, _ = marching_cubes(field, level, spacing=tuple(spacing), gradient_direction="ascent")
    hull = hull_volume(verts)
    return min(1.0, abs(signed_volume(verts, faces)) / hull) if hull > 0 else float("nan")


def _voxel_moments(mask, offset, spacing):
    """Voxel count, size (volume or area), centroid, principal variances and axes of a grain crop."""
    sp = np.asarray(spacing)
    idx = np.argwhere(mask)
    centroid, evals, evecs = _moments((idx + offset) * sp, sp)
    return len(idx), len(idx) * float(np.prod(sp)), centroid, evals, evecs


def _describe_3d(mask, offset, spacing):
    from .mesh import area as mesh_area

    sp = np.asarray(spacing)
    n_voxels, volume, centroid, evals, evecs = _voxel_moments(mask, offset, sp)
    L, I, S = 2.0 * np.sqrt(5.0 * evals)
    verts, faces = grain_mesh(mask, sp)
    area = mesh_area(verts, faces)
    convexity = _convexity_3d(mask, sp)
    d_eq = (6.0 * volume / np.pi) ** (1.0 / 3.0)
    return {
        "n_voxels": n_voxels,
        "volume": volume,
        "equivalent_diameter": d_eq,
        "surface_area": area,
        "sphericity": np.pi ** (1.0 / 3.0) * (6.0 * volume) ** (2.0 / 3.0) / area,
        "length_L": L,
        "length_I": I,
        "length_S": S,
        "elongation": I / L if L > 0 else np.nan,
        "flatness": S / I if I > 0 else np.nan,
        "convexity": convexity,
        "centroid_z": centroid[0],
        "centroid_y": centroid[1],
        "centroid_x": centroid[2],
        "axis_z": evecs[0, 0],
        "axis_y": evecs[1, 0],
        "axis_x": evecs[2, 0],
    }


def _taubin_closed_polyline(pts: np.ndarray, lamb=0.5, nu=0.53, iterations=20) -> np.ndarray:
    """Shrink-free lambda/mu smoothing of a closed polyline (Taubin 1995); the 2D twin of the mesh filter."""
    p = pts.copy()
    for _ in range(iterations):
        for w in (lamb, -nu):
            p = p + w * (0.5 * (np.roll(p, 1, axis=0) + np.roll(p, -1, axis=0)) - p)
    return p


def _describe_2d(mask, offset, spacing):
    from scipy.spatial import ConvexHull
    from skimage.measure import find_contours

    sp = np.asarray(spacing)
    n_voxels, area, centroid, evals, evecs = _voxel_moments(mask, offset, sp)
    major, minor = 4.0 * np.sqrt(evals)
    perimeter = 0.0
    signed_area = 0.0
    points = []
    for contour in find_contours(np.pad(mask.astype(float), 1), 0.5):
        if len(contour) < 3:
            continue
        closed = contour[:-1] if np.allclose(contour[0], contour[-1]) else contour
        smooth = _taubin_closed_polyline(closed * sp)
        nxt = np.roll(smooth, -1, axis=0)
        perimeter += float(np.linalg.norm(nxt - smooth, axis=1).sum())
        # shoelace: outer boundary and holes have opposite signs, so the sum is the net area
        signed_area += 0.5 * float(np.sum(smooth[:, 0] * nxt[:, 1] - nxt[:, 0] * smooth[:, 1]))
        points.append(smooth)
    try:
        hull_area = float(ConvexHull(np.vstack(points)).volume)
    except Exception:  # qhull on a degenerate point set
        hull_area = np.nan
    convexity = min(1.0, abs(signed_area) / hull_area) if np.isfinite(hull_area) and hull_area > 0 else np.nan
    vy, vx = evecs[0, 0], evecs[1, 0]
    return {
        "n_voxels": n_voxels,
        "area": area,
        "equivalent_diameter": 2.0 * np.sqrt(area / np.pi),
        "perimeter": perimeter,
        "circularity": 4.0 * np.pi * area / perimeter**2 if perimeter > 0 else np.nan,
        "length_major": major,
        "length_minor": minor,
        "aspect_ratio": minor / major if major > 0 else np.nan,
        "convexity": convexity,
        "centroid_y": centroid[0],
        "centroid_x": centroid[1],
        "orientation": float(np.arctan2(vy, vx)),
    }


def _measure(task):
    lab, mask, offset, sp = task
    row = (_describe_3d if mask.ndim == 3 else _describe_2d)(mask, offset, sp)
    row["label"] = lab
    return row


def describe(
    labels: np.ndarray, *, spacing=None, border=None, workers: int | None = None, progress: bool = False, objects=None
) -> GrainTable:
    """Measure every labelled grain.

    Parameters
    ----------
    labels : ndarray of int, 2D or 3D
        0 for void, 1..n for grains (labels need not be sequential; missing ones are skipped).
    spacing : float or sequence of float, optional
        Voxel size per axis (default 1.0).
    border : ndarray of bool, shape (labels.max(),), optional
        Border-cut flag per label (index = label - 1), stored in the ``border`` column.
    workers : int, optional
        Processes measuring grains (default: the CPUs available, from
        `grainforge.parallel.LIGHT_TASKS_PARALLEL_FROM` grains on). The table does not depend on it.
    progress : bool
        Show a progress bar (tqdm) over the grains.
    objects : list of slices, optional
        ``scipy.ndimage.find_objects(labels)`` if already computed (a pass over the whole grid saved).

    Returns
    -------
    GrainTable
        One row per grain, columns `COLUMNS_3D` or `COLUMNS_2D`, in physical units.
    """
    labels = np.asarray(labels)
    if labels.ndim not in (2, 3):
        raise InputError(f"labels must be 2D or 3D, got {labels.ndim}D")
    if not np.issubdtype(labels.dtype, np.integer):
        raise InputError(f"labels must be an integer array, got dtype {labels.dtype}")
    sp = check_spacing(spacing, labels.ndim)
    columns = COLUMNS_3D if labels.ndim == 3 else COLUMNS_2D
    slices = ndi.find_objects(labels) if objects is None else objects
    tasks = [
        (i + 1, labels[sl] == i + 1, np.array([s.start for s in sl]), sp)
        for i, sl in enumerate(slices)
        if sl is not None
    ]
    from .parallel import LIGHT_TASKS_PARALLEL_FROM, pmap

    rows = pmap(
        _measure, tasks, workers=workers, progress=progress, desc="describe", parallel_from=LIGHT_TASKS_PARALLEL_FROM
    )
    for row in rows:
        lab = row["label"]
        row["border"] = bool(border[lab - 1]) if border is not None else False
    cols = {}
    for name in columns:
        values = [r[name] for r in rows]
        if name in _INT_COLUMNS:
            cols[name] = np.asarray(values, dtype=np.int64)
        elif name == "border":
            cols[name] = np.asarray(values, dtype=bool)
        else:
            cols[name] = np.asarray(values, dtype=float)
    return GrainTable(cols)
