"""Level-set bodies (LS-DEM): a grain's signed distance on a regular grid in its principal frame.

The grain is its voxels, as everywhere in grainforge. Its signed distance is measured on the voxels (scipy's
Euclidean distance transform, the surface on the voxel faces, negative inside), smoothed by a Gaussian of
``smooth`` voxels to take the voxel staircase off, and sampled by trilinear interpolation on a regular grid whose
axes are the grain's principal axes and whose origin is its centroid: the frame YADE's `LevelSet` needs (its
centre and axes must be the shape's, or YADE misplaces the body). The body's mass, centroid and inertia stay the
voxels' (`grainforge.bodies.mass_properties`): YADE's own (from the grid's cells) are replaced by them.

- `level_set`: one grain's mask -> `LevelSet` (grid, distances, frame, surface node count).
- `level_set_errors`: the level set against its grain on the grain's voxel grid: precision, Dice, volume,
  Hausdorff over the equivalent diameter (as `clump_errors` measures clumps), and the gap between surface nodes.
- `level_set_mesh`: its zero surface as a triangle mesh (marching cubes on the grid), in the grain's frame.

Why by hand: no library builds a body-frame LS-DEM grid from voxels; the distance transform, the smoothing, the
interpolation and the marching cubes are scipy's and scikit-image's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError
from ..io.images import check_spacing
from .mass import MassProperties, check_mask, mass_properties, tensor_to_xyz, to_xyz

__all__ = [
    "GRID_CELLS",
    "MAX_GRID_POINTS",
    "NODE_SPACING",
    "SMOOTH",
    "LevelSet",
    "level_set",
    "level_set_errors",
    "level_set_mesh",
    "check_grid_memory",
]

#: default grid spacing: the grain's equivalent diameter over this many cells (never coarser than a voxel)
GRID_CELLS = 16
#: default surface nodes: one per (NODE_SPACING d_eq)^2 of surface. YADE finds a contact by the nodes of one
#: body inside the other's level set and misses what lies between them: on 42 snow grains at rest (docs/benchmarks.md,
#: "Level-set bodies") nodes 0.12 d_eq apart (279 a grain) left 50 of 62 pairs overlapping by more than the
#: check's 0.01 d_eq, 0.037 apart (3000) left 3 of 45, at 4.7 times the cost per step
NODE_SPACING = 0.037
#: Gaussian smoothing of the voxels' signed distance, in voxels (0: none)
SMOOTH = 0.0
#: the most grid points one level set may have (8 bytes each in YADE, on every rank)
MAX_GRID_POINTS = 2_000_000
#: grid cells around the grain's voxels on each side
MARGIN = 2
#: sample points per grid cell and axis where the volume of the level set is counted
SUBSAMPLE = 3
#: sample points per equivalent diameter along each axis where `level_set_errors` counts its volume
VOLUME_SAMPLES = 40


@dataclass(frozen=True, repr=False)
class LevelSet:
    """A grain's signed distance on a regular grid in its principal frame, engines' (x, y, z) axis order.

    Attributes
    ----------
    phi : ndarray of float32, (nx, ny, nz)
        Signed distance at grid point (i, j, k) (negative inside), pack length units.
    origin : ndarray (3,)
        Local coordinates of grid point (0, 0, 0); the local frame's origin is the grain's centroid.
    spacing : float
        Grid spacing.
    rotation : ndarray (3, 3)
        Columns: the local axes in the pack's (x, y, z) frame (right-handed): a local point ``u`` is at
        ``centroid + rotation @ u``.
    centroid : ndarray (3,)
        The grain's centroid, (x, y, z).
    principal : ndarray (3,)
        Principal moments of inertia per unit density about the local axes (the voxels').
    volume : float
        The grain's volume (the voxels').
    nodes : int
        Surface nodes YADE places on it (``nSurfNodes``).
    """

    phi: np.ndarray
    origin: np.ndarray
    spacing: float
    rotation: np.ndarray
    centroid: np.ndarray
    principal: np.ndarray
    volume: float
    nodes: int

    @property
    def shape(self) -> tuple:
        return tuple(int(n) for n in self.phi.shape)

    @property
    def equivalent_radius(self) -> float:
        return float((3.0 * self.volume / (4.0 * np.pi)) ** (1.0 / 3.0))

    def local(self, points) -> np.ndarray:
        """Points of the pack's (x, y, z) frame in the grain's local frame."""
        return (np.asarray(points, float) - self.centroid) @ self.rotation

    def distance(self, points) -> np.ndarray:
        """The level set's signed distance at points of the pack's (x, y, z) frame (trilinear, as YADE's);
        points beyond the grid get the nearest grid value plus their distance from the grid."""
        u = self.local(points)
        idx = (u - self.origin) / self.spacing
        hi = np.asarray(self.phi.shape) - 1
        clipped = np.clip(idx, 0, hi)
        d = ndi.map_coordinates(self.phi.astype(float), clipped.T, order=1, mode="nearest")
        return d + np.linalg.norm(idx - clipped, axis=1) * self.spacing

    def __repr__(self) -> str:
        return (
            f"LevelSet(grid={'x'.join(map(str, self.shape))}, spacing={self.spacing:.4g}, nodes={self.nodes}, "
            f"volume={self.volume:.6g})"
        )


def check_grid_memory(points: int, what: str = "the grain") -> None:
    """`InputError` when one level set's grid exceeds `MAX_GRID_POINTS` (memory in YADE, 8 bytes a point).

    Parameters
    ----------
    points : int
        The grid's points.
    what : str
        The body named in the message.
    """
    if points > MAX_GRID_POINTS:
        raise InputError(
            f"{what}'s level-set grid would hold {points:,} points ({points * 8 / 2**20:.0f} MiB in YADE), more than "
            f"{MAX_GRID_POINTS:,}: give a coarser [bodies] grid_spacing (or grid_cells), or a coarser scan"
        )


def _signed_distance(mask: np.ndarray, sp: np.ndarray, pad: int, smooth: float) -> np.ndarray:
    """The voxels' signed distance (surface on the voxel faces, negative inside) on the mask padded by ``pad``."""
    m = np.pad(mask, pad)
    inside = ndi.distance_transform_edt(m, sampling=sp)
    outside = ndi.distance_transform_edt(~m, sampling=sp)
    half = 0.5 * sp.min()
    phi = np.where(m, half - inside, outside - half)
    if smooth > 0:
        phi = ndi.gaussian_filter(phi, smooth, mode="nearest")
    return phi


def _grid_spacing(m, sp, deq: float, grid_spacing, grid_cells: float) -> float:
    """The grid spacing given, checked against the grain's thickness, or the default (see `level_set`)."""
    # thickness: twice the deepest inside distance of the voxels, less a voxel (the surface on their faces)
    thickness = 2.0 * float(ndi.distance_transform_edt(np.pad(m, 1), sampling=sp).max()) - float(sp.min())
    if grid_spacing is None:
        return float(min(deq / grid_cells, sp.min(), thickness / 2.0))
    h = float(grid_spacing)
    if not (np.isfinite(h) and h > 0):
        raise InputError(f"grid_spacing must be a positive length, got {grid_spacing!r}")
    if thickness < 2.0 * h:
        raise InputError(
            f"a grain of {int(m.sum())} voxels is {thickness:.3g} thick, less than two grid cells of {h:.3g}: "
            f"the level set would lose it between grid points; give a finer [bodies] grid_spacing (at most "
            f"{thickness / 2:.3g}, or leave it out: the default fits each grain), or leave such grains out "
            f"([bodies] min_voxels)"
        )
    return h


def _sampled_grid(m, sp, mp: MassProperties, h: float, smooth: float):
    """(rotation, origin, phi): the grain's local frame and the voxels' signed distance sampled on its grid."""
    # local frame: principal axes in (x, y, z), right-handed, origin at the centroid
    rot = tensor_to_xyz(mp.axes)  # rows and columns from (z, y, x) to (x, y, z) order
    if np.linalg.det(rot) < 0:
        rot[:, 2] = -rot[:, 2]
    # the voxels' corners in the local frame bound the grid
    idx = np.argwhere(m)
    corners = np.array([[a, b, c] for a in (-0.5, 0.5) for b in (-0.5, 0.5) for c in (-0.5, 0.5)])
    hull = (idx[:, None, :] + corners[None]).reshape(-1, 3) * sp
    local = to_xyz(hull - mp.centroid) @ rot
    lo = local.min(axis=0) - MARGIN * h
    hi = local.max(axis=0) + MARGIN * h
    n = np.ceil((hi - lo) / h).astype(int) + 1
    check_grid_memory(int(np.prod(n)))
    origin = lo - 0.5 * ((n - 1) * h - (hi - lo))  # centred on the bounds
    # the voxels' signed distance, padded so that the grid's margin lies inside it
    pad = int(np.ceil((MARGIN + 2) * h / sp.min())) + 2
    phi_v = _signed_distance(m, sp, pad, smooth)
    axes = [origin[k] + h * np.arange(n[k]) for k in range(3)]
    u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    zyx = (u @ rot.T)[:, ::-1] + mp.centroid  # local -> (z, y, x) of the mask
    vox = zyx / sp + pad
    phi = ndi.map_coordinates(phi_v, vox.T, order=1, mode="nearest").reshape(tuple(n))
    return rot, origin, phi


def level_set(
    mask,
    *,
    spacing=None,
    offset=(0.0, 0.0, 0.0),
    grid_spacing: float | None = None,
    grid_cells: float = GRID_CELLS,
    nodes: int | None = None,
    smooth: float = SMOOTH,
    mass: MassProperties | None = None,
) -> LevelSet:
    """One grain's voxel mask -> `LevelSet` on a grid in its principal frame.

    Parameters
    ----------
    mask : ndarray of bool, 3D, (z, y, x)
        The grain's voxels.
    spacing : float or sequence of 3 float, optional
        Voxel size per axis (z, y, x).
    offset : sequence of 3 float
        Physical (z, y, x) position of ``mask[0, 0, 0]``.
    grid_spacing : float, optional
        Grid spacing, pack units; default: the equivalent diameter over ``grid_cells``, at most the voxel size and
        half the grain's thickness.
    grid_cells : float
        Grid cells per equivalent diameter when ``grid_spacing`` is not given.
    nodes : int, optional
        Surface nodes; default: one per (`NODE_SPACING` d_eq)^2 of the surface's area.
    smooth : float
        Gaussian smoothing of the voxels' signed distance, voxels (0: the voxel staircase kept).
    mass : MassProperties, optional
        The grain's mass properties (`mass_properties` of ``mask``), if already known.

    Returns
    -------
    LevelSet

    Raises
    ------
    InputError
        A grain thinner than two cells of the ``grid_spacing`` given (it would vanish between grid points), a grid
        larger than `MAX_GRID_POINTS`, options out of range.
    """
    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    if not (isinstance(grid_cells, (int, float)) and np.isfinite(grid_cells) and grid_cells >= 4):
        raise InputError(f"grid_cells (grid cells per equivalent diameter) must be at least 4, got {grid_cells!r}")
    if not (isinstance(smooth, (int, float)) and 0 <= smooth <= 3):
        raise InputError(f"smooth (voxels) must be in [0, 3], got {smooth!r}")
    mp = mass if mass is not None else mass_properties(m, spacing=sp)
    deq = 2.0 * mp.equivalent_radius
    h = _grid_spacing(m, sp, deq, grid_spacing, grid_cells)
    rot, origin, phi = _sampled_grid(m, sp, mp, h, smooth)
    cxyz = to_xyz(mp.centroid + np.asarray(offset, float))
    # trilinear interpolation cuts the voxels' corners (about 2 % of a grain's volume): the zero level is moved to
    # where the interpolated body holds the grain's volume exactly
    phi = (phi - _volume_level(phi, h, mp.volume)).astype(np.float32)
    if nodes is None:
        area = _surface_area(phi, h)
        nodes = int(max(27, round(area / (NODE_SPACING * deq) ** 2)))
    elif isinstance(nodes, bool) or not isinstance(nodes, (int, np.integer)) or nodes < 6:
        raise InputError(f"nodes (surface nodes per level set) must be a whole number, at least 6, got {nodes!r}")
    inertia = tensor_to_xyz(mp.inertia)
    return LevelSet(
        phi=phi,
        origin=origin,
        spacing=h,
        rotation=rot,
        centroid=cxyz,
        principal=np.einsum("ik,ij,jk->k", rot, inertia, rot),  # the moments about the local axes
        volume=float(mp.volume),
        nodes=int(nodes),
    )


def _volume_level(phi: np.ndarray, h: float, volume: float, sub: int = SUBSAMPLE) -> float:
    """The level c whose sub-level set {phi < c} of the trilinear interpolant holds ``volume``: the quantile of
    phi at ``sub``^3 points per grid cell, one at a random place in each of its sub-cells (a lattice would tie
    with a grid laid along the voxels, where the distances take few values)."""
    n = np.asarray(phi.shape)
    rng = np.random.default_rng(0)
    axes = [np.arange((k - 1) * sub) / sub for k in n]
    corner = np.stack(np.meshgrid(*axes, indexing="ij"), axis=0).reshape(3, -1)
    values = []
    for _ in range(2):  # two points per sub-cell
        pts = corner + rng.random(corner.shape) / sub
        values.append(ndi.map_coordinates(phi, pts, order=1))
    values = np.concatenate(values)
    k = int(round(2 * volume / (h / sub) ** 3))
    if not 0 < k < values.size:
        raise InputError("the level-set grid is smaller than its grain (a grid spacing or margin too small)")
    part = np.partition(values, (k - 1, k))  # the k-th smallest and the next: no full sort
    return float(0.5 * (part[k - 1] + part[k]))


def _surface_area(phi: np.ndarray, h: float) -> float:
    from skimage.measure import marching_cubes, mesh_surface_area

    verts, faces, _, _ = marching_cubes(phi, 0.0, spacing=(h, h, h))
    return float(mesh_surface_area(verts, faces))


def level_set_mesh(ls: LevelSet) -> tuple[np.ndarray, np.ndarray]:
    """The level set's zero surface (marching cubes on its grid) in the pack's (x, y, z) frame.

    Parameters
    ----------
    ls : LevelSet
        The body's level set.

    Returns
    -------
    vertices : ndarray (V, 3)
    faces : ndarray of int (F, 3)
        Outward-oriented triangles.
    """
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(ls.phi, 0.0, spacing=(ls.spacing,) * 3, gradient_direction="ascent")
    world = (verts + ls.origin) @ ls.rotation.T + ls.centroid
    return world, faces.astype(np.int64)


def _sampled_volume(ls: LevelSet, step: float) -> float:
    """The volume inside the level set, counted at the points of a lattice of ``step`` turned by a fixed random
    rotation against the level set's grid (so aligned with neither its grid nor the voxels' faces: an aligned
    count quantises the faces it shares with them), over the grid's box."""
    from ..geometry import random_rotations

    rot = random_rotations(1, np.random.default_rng(12345))[0]
    lo = ls.origin
    hi = ls.origin + (np.asarray(ls.shape) - 1) * ls.spacing
    centre = 0.5 * (lo + hi)
    reach = 0.5 * float(np.linalg.norm(hi - lo)) + step
    axis = np.arange(-reach, reach + step, step)
    held = 0
    for a in axis:  # a plane at a time: no array of every sample point
        u = np.stack(np.meshgrid([a], axis, axis, indexing="ij"), axis=-1).reshape(-1, 3) @ rot.T + centre
        u = u[np.all((u >= lo) & (u <= hi), axis=1)]
        if len(u):
            held += np.count_nonzero(ls.distance(u @ ls.rotation.T + ls.centroid) < 0)
    return held * step**3


def level_set_errors(mask, ls: LevelSet, *, spacing=None, offset=(0.0, 0.0, 0.0)) -> dict:
    """A level set against its grain, on the grain's voxel grid (a voxel is inside where phi < 0 at its centre).

    Parameters
    ----------
    mask : ndarray of bool, 3D, (z, y, x)
        The grain's voxels.
    ls : LevelSet
        Its level set.
    spacing : float or sequence of 3 float, optional
        Voxel size per axis (z, y, x).
    offset : sequence of 3 float
        Physical (z, y, x) position of ``mask[0, 0, 0]``.

    Returns
    -------
    dict
        ``precision`` (1 - |grain xor level set| / |grain|), ``dice``, ``volume_error`` (the volume inside the
        level set, counted on a turned lattice of `VOLUME_SAMPLES` points per equivalent diameter, against the
        grain's), ``hausdorff_over_deq`` (between the two sets' surface voxels),
        ``grid_points``, ``grid_spacing``, ``nodes``.
    """
    from scipy.spatial import cKDTree

    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    pad = 2
    mp_ = np.pad(m, pad)
    idx = np.indices(mp_.shape).reshape(3, -1).T
    zyx = (idx - pad) * sp + np.asarray(offset, float)
    inside = (ls.distance(to_xyz(zyx)) < 0).reshape(mp_.shape)
    n_g, n_l = np.count_nonzero(mp_), np.count_nonzero(inside)
    volume = _sampled_volume(ls, 2.0 * ls.equivalent_radius / VOLUME_SAMPLES)
    precision = 1.0 - np.count_nonzero(inside ^ mp_) / n_g
    dice = 2.0 * np.count_nonzero(inside & mp_) / (n_g + n_l)
    surf_g = np.argwhere(mp_ & ~ndi.binary_erosion(mp_)) * sp
    surf_l = np.argwhere(inside & ~ndi.binary_erosion(inside)) * sp if n_l else surf_g[:1] * np.inf
    hd = max(cKDTree(surf_l).query(surf_g)[0].max(), cKDTree(surf_g).query(surf_l)[0].max())
    return {
        "precision": float(precision),
        "dice": float(dice),
        "volume_error": float(abs(volume - ls.volume) / ls.volume),
        "hausdorff_over_deq": float(hd / (2 * ls.equivalent_radius)),
        "grid_points": int(np.prod(ls.shape)),
        "grid_spacing": float(ls.spacing),
        "nodes": int(ls.nodes),
    }
