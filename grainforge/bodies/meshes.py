"""Grain meshes and single bodies: a grain's watertight mesh, `Body` from a mask, mesh files read and checked,
a mesh's clump measured against the mesh (`mesh_clump_errors`, `body_from_mesh`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError
from ..io.images import check_spacing
from ..mesh import decimate, to_trimesh
from .clumps import Clump, clump, clump_errors, covered_voxels, distinct_members
from .fit import FIT_ITERATIONS, GREEDY_RESOLUTION, fine_grid, optimise_clump
from .mass import check_iterations, check_mask, mass_properties, mesh_name, principal_axes, tensor_to_xyz, to_xyz

__all__ = [
    "grain_body_mesh",
    "Body",
    "body_from_mask",
    "load_mesh",
    "body_from_mesh",
    "mesh_clump_errors",
    "mesh_level_set",
]

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------------------------
# DEM bodies in the engines' (x, y, z) frame: one per grain, with a mesh, a clump and exact mass
# ----------------------------------------------------------------------------------------------
#: marching cubes on the voxels, Taubin-smoothed (see descriptors.grain_mesh), then quadric decimation
MESH_FACES = 600


def grain_body_mesh(mask, *, spacing=None, faces: int = MESH_FACES, offset=(0.0, 0.0, 0.0)):
    """Watertight, outward-oriented triangle mesh of a voxel grain, in the engines' (x, y, z) frame.

    Marching cubes on the padded mask (closed by construction), Taubin smoothing without shrinkage
    (`grainforge.descriptors.grain_mesh`), quadric decimation to about ``faces`` faces.

    Parameters
    ----------
    mask : ndarray of bool, 3D, indexed (z, y, x)
        The grain's voxels.
    spacing : float or sequence of 3 float
        Voxel size per axis (z, y, x).
    faces : int
        Target face count; 0 keeps every face.
    offset : sequence of 3 float
        Physical (z, y, x) position of ``mask[0, 0, 0]``.

    Returns
    -------
    trimesh.Trimesh
    """
    from ..descriptors import grain_mesh

    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    # smoothing can fold a thin part onto itself, and merging coincident vertices can pinch a surface
    # where two voxels touch along an edge: then the raw marching-cubes surface, its vertices unmerged
    for smooth, process in ((True, True), (False, False)):
        verts, tri = grain_mesh(m, sp, smooth=smooth)
        mesh = decimate(to_trimesh(to_xyz(verts + np.asarray(offset, float)), tri, process=process), faces)
        if mesh.is_watertight and mesh.is_winding_consistent:
            return mesh
        log.debug("grain of %d voxels: %s mesh not watertight", int(m.sum()), "smoothed" if smooth else "raw")
    # voxels that pinch within one piece (parts touching along an edge, tunnels a voxel wide) give edges
    # of four faces however the surface is made: mesh the grain closed by one voxel (a 3x3x3 closing,
    # which fills those and changes nothing else of a grain wider than that), and say so
    closed = ndi.binary_closing(np.pad(m, 2), structure=np.ones((3, 3, 3), bool))
    verts, tri = grain_mesh(closed, sp, smooth=True)
    mesh = decimate(to_trimesh(to_xyz(verts - 2 * sp + np.asarray(offset, float)), tri, process=True), faces)
    if mesh.is_watertight and mesh.is_winding_consistent:
        log.warning(
            "grain of %d voxels pinches: meshed after a one-voxel closing (%d voxels)", int(m.sum()), int(closed.sum())
        )
        return mesh
    raise InputError(f"no watertight mesh for a grain of {int(m.sum())} voxels (even closed by one voxel)")


@dataclass(frozen=True, repr=False)
class Body:
    """One DEM body in the engines' (x, y, z) frame, lengths in the pack's physical units.

    Attributes
    ----------
    label : int
        The grain's label in the pack (or 1 for a single mesh).
    centers, radii : ndarray (n, 3), (n,)
        Member spheres of the clump.
    volume : float
    centroid : ndarray (3,)
    inertia : ndarray (3, 3)
        About the centroid, per unit density: of the grain itself, not of the spheres.
    vertices, faces : ndarray
        Watertight mesh (may be empty when meshes were not asked for).
    errors : dict
        `ClumpErrors` fields and mesh errors (``ls_`` ones for the level set).
    level_set : LevelSet or None
        The grain's level set (``kind = "levelset"``); its mesh is then the level set's zero surface.
    """

    label: int
    centers: np.ndarray
    radii: np.ndarray
    volume: float
    centroid: np.ndarray
    inertia: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    errors: dict
    level_set: object = None

    @property
    def equivalent_radius(self) -> float:
        return float((3.0 * self.volume / (4.0 * np.pi)) ** (1.0 / 3.0))

    @property
    def n_spheres(self) -> int:
        return int(self.radii.size)

    def mesh(self):
        """The body's mesh as a `trimesh.Trimesh`."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def principal(self):
        """Principal moments (ascending) and axes (columns, right-handed), per unit density."""
        return principal_axes(self.inertia)

    def __repr__(self) -> str:
        return (
            f"Body(label={self.label}, spheres={self.n_spheres}, volume={self.volume:.6g}, "
            f"faces={len(self.faces)}, precision={self.errors.get('precision', float('nan')):.3f})"
        )


def one_body_from_mask(
    label,
    mask,
    spacing,
    offset,
    *,
    spheres,
    precision,
    min_radius,
    mesh_faces,
    iterations=FIT_ITERATIONS,
    level_set=None,
) -> Body:
    """One grain's body; ``level_set``: `level_set` keywords (``grid_spacing``, ``grid_cells``, ``nodes``) to
    give it a level set too, its mesh then the level set's zero surface."""
    sp = np.asarray(spacing, float)
    off = np.asarray(offset, float)
    c = clump(mask, spacing=sp, spheres=spheres, precision=precision, min_radius=min_radius)
    c = optimise_clump(c, mask, spacing=sp, min_radius=min_radius, iterations=iterations)
    c = distinct_members(c, mask, spacing=sp)
    err = clump_errors(mask, c, spacing=sp).__dict__.copy()
    ls = None
    if level_set is not None:
        from .levelset import level_set as make_level_set
        from .levelset import level_set_errors, level_set_mesh

        ls = make_level_set(mask, spacing=sp, offset=off, mass=c.mass, **level_set)
        err.update({f"ls_{k}": v for k, v in level_set_errors(mask, ls, spacing=sp, offset=off).items()})
    if ls is not None and mesh_faces is not None:
        mesh = decimate(to_trimesh(*level_set_mesh(ls), process=True), mesh_faces)
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        err["mesh_faces"] = int(len(faces))
        err["mesh_volume_error"] = float(abs(mesh.volume - c.mass.volume) / c.mass.volume)
    elif mesh_faces is not None:
        mesh = grain_body_mesh(mask, spacing=sp, faces=mesh_faces, offset=off)
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        err["mesh_faces"] = int(len(faces))
        err["mesh_volume_error"] = float(abs(mesh.volume - c.mass.volume) / c.mass.volume)
    else:
        verts, faces = np.zeros((0, 3)), np.zeros((0, 3), int)
    return Body(
        label=int(label),
        centers=to_xyz(c.centers + off),
        radii=np.asarray(c.radii, float),
        volume=c.mass.volume,
        centroid=to_xyz(c.mass.centroid + off),
        inertia=tensor_to_xyz(c.mass.inertia),
        vertices=verts,
        faces=faces,
        errors=err,
        level_set=ls,
    )


def body_from_mask(
    mask,
    *,
    spacing=None,
    label: int = 1,
    offset=(0.0, 0.0, 0.0),
    spheres: int = 20,
    precision: float | None = None,
    min_radius: float = 0.3,
    mesh_faces: int | None = MESH_FACES,
    iterations: int | None = None,
) -> Body:
    """One grain's voxel mask -> `Body` (clump, mesh, exact mass properties, errors).

    ``offset`` is the physical (z, y, x) position of ``mask[0, 0, 0]``; ``mesh_faces=None`` skips the mesh.

    Parameters
    ----------
    mask : ndarray of bool, 3D
        One grain's voxels, (z, y, x).
    spacing : float or sequence of 3 float, optional
        Voxel size per axis (z, y, x).
    label : int
        The body's label.
    offset : sequence of 3 float
        Physical (z, y, x) position of ``mask[0, 0, 0]``.
    spheres : int
        Member spheres of the clump (at most).
    precision : float, optional
        Instead of ``spheres``: the fewest spheres whose union reaches this voxel precision.
    min_radius : float
        Smallest member radius over the grain's equivalent radius.
    mesh_faces : int, optional
        Target face count of the body's mesh; None for no mesh.
    iterations : int, optional
        L-BFGS-B iterations per round of `optimise_clump` fitting the greedy cover to the grain (0: the greedy
        cover alone; default `FIT_ITERATIONS`).

    Returns
    -------
    Body
    """
    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    iterations = check_iterations(FIT_ITERATIONS if iterations is None else iterations)
    return one_body_from_mask(
        label,
        m,
        sp,
        offset,
        spheres=spheres,
        precision=precision,
        min_radius=min_radius,
        mesh_faces=mesh_faces,
        iterations=iterations,
    )


def load_mesh(source):
    """A watertight triangle mesh from a file (STL, OBJ, PLY, ...) or a `trimesh.Trimesh`.

    Parameters
    ----------
    source : path-like or trimesh.Trimesh
        A grain mesh: a mesh file (STL, PLY, OBJ) or a trimesh.Trimesh.

    Returns
    -------
    trimesh.Trimesh
        Watertight, outward-oriented.

    Raises
    ------
    InputError
        Unreadable file, no triangles, not watertight (open edges named), or zero volume.
    """
    import trimesh

    if isinstance(source, trimesh.Trimesh):
        mesh, name = source.copy(), "the mesh"
    else:
        name = str(source)
        try:
            mesh = trimesh.load(source, force="mesh")
        except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
            mesh = _ply_with_plain_header(source)
            if mesh is None:
                raise InputError(f"{name}: cannot be read as a triangle mesh ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{name}: holds no triangles")
    mesh.merge_vertices()
    repaired = []
    if not mesh.is_watertight:
        open_edges = _open_edges(mesh)
        if open_edges <= SMALL_HOLE_EDGES:
            trimesh.repair.fill_holes(mesh)
            if mesh.is_watertight:
                repaired.append(f"{open_edges} open edges closed (trimesh.repair.fill_holes)")
        if not mesh.is_watertight:
            raise InputError(
                f"{name}: not watertight ({open_edges} edges not shared by exactly two faces; holes of up to "
                f"{SMALL_HOLE_EDGES} edges are closed); a grain's volume and inertia need a closed surface: "
                f"close it in a mesh tool (e.g. MeshLab's 'Close Holes')"
            )
    if not mesh.is_winding_consistent:
        mesh.fix_normals()
        repaired.append("faces turned to one winding")
    if mesh.volume < 0:
        mesh.invert()
        repaired.append("inside out: turned outward")
    if not mesh.volume > 0:
        raise InputError(f"{name}: encloses no volume")
    if repaired:
        mesh.metadata["grainforge_repaired"] = "; ".join(repaired)
        log.warning("%s: %s", name, "; ".join(repaired))
    return mesh


#: `load_mesh`: a mesh with at most this many open edges is closed by trimesh's hole filling (with a warning)
SMALL_HOLE_EDGES = 12


def _open_edges(mesh) -> int:
    from collections import Counter

    edges = Counter(map(tuple, np.sort(mesh.edges, axis=1).tolist()))
    return sum(1 for v in edges.values() if v != 2)


def _ply_with_plain_header(path):
    """A PLY file whose header lines end in bare carriage returns (some scanners' and old tools' export),
    read by trimesh after its header is rewritten with newlines (the binary body untouched); None when the
    file is no such PLY or still does not read."""
    import io

    import trimesh

    try:
        raw = Path(path).read_bytes()
    except OSError:
        return None
    if not raw.startswith(b"ply") or b"end_header" not in raw[:65536]:
        return None
    at = raw.index(b"end_header")
    rest = raw[at + len(b"end_header") :]
    body = rest[2:] if rest.startswith(b"\r\n") else rest[1:]
    lines = raw[:at].replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    try:
        mesh = trimesh.load(io.BytesIO(lines + b"end_header\n" + body), file_type="ply", force="mesh")
    except Exception:  # noqa: BLE001 - still not a PLY trimesh reads
        return None
    log.warning("%s: a PLY header with bare carriage returns, read with its line ends made newlines", path)
    return mesh


#: `body_from_mesh`: the largest voxelisation of a mesh it attempts
MAX_MESH_VOXELS = 2e7

#: `mesh_clump_errors`: voxels across the equivalent diameter of the grid errors are measured on
ERROR_RESOLUTION = 64

#: `body_from_mesh` with ``resolution="auto"``: the fit grid is refined (x 1.5, up to 80) while its own
#: error (half its voxels' diagonal over d_eq) is more than this share of the clump's Hausdorff distance
SURFACE_SHARE = 0.5

#: `body_from_mesh`: the largest relative difference between the volume the fit grid's inside voxels hold
#: and the volume the faces enclose before the mesh is taken to cross itself
SELF_CROSSING = 0.03


def _sphere_surface_points(centers, radii, spacing):
    """Points on the union of spheres' boundary: a Fibonacci lattice on each sphere (about one point per
    ``spacing``^2), without the points inside another sphere."""
    out = []
    gap = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    for i, (c, r) in enumerate(zip(centers, radii)):
        k = max(int(4 * np.pi * r * r / spacing**2), 12)
        j = np.arange(k) + 0.5
        phi = np.arccos(1 - 2 * j / k)
        theta = np.pi * (1 + 5**0.5) * j
        p = c + r * np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
        others = np.flatnonzero((gap[i] < r + radii) & (np.arange(len(radii)) != i))
        free = np.ones(k, bool)
        for o in others:
            free &= ((p - centers[o]) ** 2).sum(axis=1) >= radii[o] ** 2
        out.append(p[free])
    return np.concatenate(out)


def mesh_clump_errors(mesh, centers, radii, *, resolution: int = ERROR_RESOLUTION) -> dict:
    """Errors of a clump against a closed mesh itself, not a voxelisation of it.

    Precision 1 - |mesh xor union| / |mesh| and Dice on a grid of ``resolution`` voxels across the
    equivalent diameter over the mesh's bounds (voxel centres tested against the mesh by ray parity,
    `grainforge.mesh.rasterize`, and against the spheres exactly); the union's volume, centroid and
    inertia tensor on that grid against the mesh's exact ones (relative volume error, centroid offset
    over d_eq, relative Frobenius error of the inertia); the symmetric Hausdorff distance between the
    mesh's surface and the union's boundary over d_eq, from points sampled on both about d_eq / 60 apart:
    a mesh point's distance to the union is exact outside it (to the nearest sphere), inside it the distance
    to the union's samples; the union points farthest from the mesh's samples are measured exactly to its
    triangles.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed and outward (`load_mesh`).
    centers, radii : ndarray (n, 3), (n,)
        The clump's spheres, in the mesh's frame.
    resolution : int
        Voxels across the equivalent diameter of the measuring grid.

    Returns
    -------
    dict
        The `ClumpErrors` fields.
    """
    from scipy.spatial import cKDTree

    from ..mesh import distance_to_surface

    centers, radii = np.asarray(centers, float), np.asarray(radii, float)
    volume = float(mesh.volume)
    r_eq = (3.0 * volume / (4.0 * np.pi)) ** (1.0 / 3.0)
    d_eq = 2.0 * r_eq
    pitch = d_eq / int(resolution)
    # spheres past the mesh's bounds on either side: the grid reaches them, so their outside voxels count
    overhang = max(
        0.0,
        float(((centers + radii[:, None]) - mesh.bounds[1]).max()),
        float((mesh.bounds[0] - (centers - radii[:, None])).max()),
    )
    pad = int(np.ceil(overhang / pitch))
    inside, lo = fine_grid(mesh, pitch, 0.37)
    inside = np.pad(inside, pad)
    lo = lo - pad * pitch
    cov = covered_voxels(inside.shape, (pitch,) * 3, centers - lo, radii)
    n_g, n_c = np.count_nonzero(inside), np.count_nonzero(cov)
    out = {
        "precision": float(1.0 - np.count_nonzero(cov ^ inside) / n_g),
        "dice": float(2.0 * np.count_nonzero(cov & inside) / (n_g + n_c)),
        "volume_error": float(abs(n_c * pitch**3 - volume) / volume),
    }
    if n_c:
        um = mass_properties(cov, spacing=pitch)
        inertia = np.asarray(mesh.moment_inertia, float)
        out["inertia_error"] = float(np.linalg.norm(um.inertia - inertia) / np.linalg.norm(inertia))
        out["centroid_offset_over_deq"] = float(np.linalg.norm(um.centroid + lo - mesh.center_mass) / d_eq)
    else:
        out["inertia_error"], out["centroid_offset_over_deq"] = 1.0, float("inf")
    step = d_eq / 60.0
    on_mesh = np.asarray(mesh.sample(max(int(mesh.area / step**2), 2000), seed=0), float)
    on_union = _sphere_surface_points(centers, radii, step)
    # mesh -> union: exact where the point is outside the union (the nearest sphere's surface), else
    # to the union's sampled boundary
    gap = (np.linalg.norm(on_mesh[:, None] - centers[None], axis=2) - radii[None]).min(axis=1)
    inner = gap < 0
    to_union = gap.copy()
    if inner.any():
        to_union[inner] = cKDTree(on_union).query(on_mesh[inner])[0]
    # union -> mesh: to the mesh's samples, then exactly (point to triangle) for the farthest 256
    approx = cKDTree(on_mesh).query(on_union)[0]
    far = np.argsort(approx)[-256:]
    to_mesh = distance_to_surface(np.asarray(mesh.vertices, float), np.asarray(mesh.faces), on_union[far])
    h = max(float(to_union.max()), float(to_mesh.max()))
    out["hausdorff_over_deq"] = float(h / d_eq)
    out["spheres"] = int(radii.size)
    out["rmin_over_req"] = float(radii.min() / r_eq)
    return out


def _mesh_grid(mesh, name: str, pitch: float, shift: float):
    """The mesh's inside on a grid of ``pitch`` (voxel centres shifted by ``shift`` voxels): (mask, corner,
    pitch), or an `InputError` when the grid would be too large or holds no voxel."""
    cells = float(np.prod(np.ceil(mesh.extents / pitch) + 5))
    if cells > MAX_MESH_VOXELS:
        raise InputError(
            f"{name}: voxelising this mesh at a pitch of {pitch:.3g} (its thinnest extent over 6) takes "
            f"{cells:.3g} voxels (more than {MAX_MESH_VOXELS:.0e}): a mesh this elongated needs a lower "
            f"--resolution or remeshing"
        )
    mask, lo = fine_grid(mesh, pitch, shift)
    if not mask.any():
        raise InputError(f"{name}: no voxel centre of a grid of pitch {pitch:.3g} lies inside the mesh")
    return mask, lo, pitch


def _check_crossing(mesh, name: str, fine, pitch: float) -> None:
    """An `InputError` when the voxel centres inside the surface hold a volume far from the one its faces
    enclose (a surface that crosses itself)."""
    held = np.count_nonzero(fine) * pitch**3 / mesh.volume - 1.0
    if abs(held) > SELF_CROSSING:
        raise InputError(
            f"{name}: the voxel centres inside the surface hold {held:+.1%} of the volume its faces enclose: "
            "the surface crosses itself (or parts of it overlap); a grain needs one closed surface that does "
            "not intersect itself (repair it, e.g. with a boolean union of its parts)"
        )


def body_from_mesh(
    source,
    *,
    spheres: int = 20,
    precision: float | None = None,
    min_radius: float = 0.3,
    resolution: int | str = 40,
    iterations: int = FIT_ITERATIONS,
    label: int = 1,
) -> Body:
    """A user's grain mesh (an STL of a scanned grain, say) -> `Body`, its errors measured against the mesh.

    Mass properties are the mesh's own (exact for the polyhedron). The clump: a greedy cover (`clump`) of
    the mesh's inside at the centres of a grid of `GREEDY_RESOLUTION` voxels across the equivalent diameter,
    then `optimise_clump` on the inside at ``resolution`` voxels across (inside tests by ray parity,
    `grainforge.mesh.rasterize`: a voxel is the mesh's where its centre is). Errors (`mesh_clump_errors`)
    are the clump's against the mesh on a grid of `ERROR_RESOLUTION` voxels across; ``surface_error`` is
    the fit grid's own (half its voxels' diagonal over d_eq: its inside voxels' boundary lies that close to
    the mesh) and ``surface_share`` that over the clump's Hausdorff distance. ``resolution="auto"`` starts at
    40 and refines the fit grid (x 1.5, up to 80) while ``surface_share`` is over `SURFACE_SHARE`.

    Parameters
    ----------
    source : path-like or trimesh.Trimesh
        A watertight grain mesh.
    spheres : int
        Member spheres of the clump (at most).
    precision : float, optional
        Instead of ``spheres``: the fewest spheres whose greedy cover reaches this voxel precision.
    min_radius : float
        Smallest member radius over the grain's equivalent radius.
    resolution : int or "auto"
        Voxels across the equivalent diameter of the grid the spheres are fitted on (the grid is also
        at least 6 voxels across the mesh's thinnest extent).
    iterations : int
        L-BFGS-B iterations per round of `optimise_clump` (0: the greedy cover alone).
    label : int
        The body's label (the grain it stands for).

    Returns
    -------
    Body
    """
    mesh = load_mesh(source)
    name = mesh_name(source)
    auto = resolution == "auto"
    if not auto and (isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 8):
        raise InputError(f"resolution must be an integer of at least 8 or 'auto', got {resolution!r}")
    iterations = check_iterations(iterations)
    d_eq = 2.0 * (3.0 * mesh.volume / (4.0 * np.pi)) ** (1.0 / 3.0)
    thin = float(mesh.extents.min())

    def grid(res, shift=0.0):
        return _mesh_grid(mesh, name, min(d_eq / res, thin / 6.0), shift)

    coarse, lo_c, pitch_c = grid(GREEDY_RESOLUTION, 0.5)
    c = clump(coarse, spacing=pitch_c, spheres=spheres, precision=precision, min_radius=min_radius, max_candidates=800)
    c = Clump(centers=c.centers + lo_c, radii=c.radii, mass=c.mass)
    res = 40 if auto else int(resolution)
    while True:
        fine, lo_f, pitch_f = grid(res, 0.5)
        _check_crossing(mesh, name, fine, pitch_f)
        fitted = optimise_clump(c, fine, spacing=pitch_f, min_radius=min_radius, iterations=iterations, origin=lo_f)
        err = mesh_clump_errors(mesh, fitted.centers, fitted.radii)
        surface = 0.5 * 3**0.5 * pitch_f / d_eq  # the fit voxels' boundary lies within this of the mesh
        share = surface / max(err["hausdorff_over_deq"], 1e-9)
        if not auto or share <= SURFACE_SHARE or res >= 80:
            break
        res, c = min(int(res * 1.5), 80), fitted
    err["surface_error"] = float(surface)
    err["surface_share"] = float(share)
    err["resolution"] = int(res)
    err["voxel_pitch"] = float(pitch_f)
    err["mesh_faces"] = int(len(mesh.faces))
    err["mesh_volume_error"] = 0.0  # the body's mass properties are the mesh's own
    if mesh.metadata.get("grainforge_repaired"):
        err["repaired"] = mesh.metadata["grainforge_repaired"]
    return Body(
        label=int(label),
        centers=fitted.centers,
        radii=np.asarray(fitted.radii, float),
        volume=float(mesh.volume),
        centroid=np.asarray(mesh.center_mass, float),
        inertia=np.asarray(mesh.moment_inertia, float),
        vertices=np.asarray(mesh.vertices, float),
        faces=np.asarray(mesh.faces),
        errors=err,
    )


def mesh_level_set(source, *, resolution: int = 40, grid_cells: float | None = None, nodes: int | None = None):
    """A user's grain mesh -> its `LevelSet` (LS-DEM), and its errors against the mesh.

    The mesh's inside at the centres of a grid of ``resolution`` voxels across its equivalent diameter (at least
    6 across its thinnest extent) is the grain the level set is built from (`level_set`), with the mesh's own
    mass properties: the level set holds the mesh's volume, in the mesh's principal frame.

    Parameters
    ----------
    source : path-like or trimesh.Trimesh
        A watertight grain mesh.
    resolution : int
        Voxels across the equivalent diameter of the grid the mesh is voxelised on.
    grid_cells : float, optional
        Level-set grid cells per equivalent diameter (default `GRID_CELLS`).
    nodes : int, optional
        Surface nodes (default: `level_set`'s).

    Returns
    -------
    level_set : LevelSet
        In the mesh's frame.
    errors : dict
        `level_set_errors` against the mesh: ``volume_error`` against its exact volume, ``precision``,
        ``dice`` and ``hausdorff_over_deq`` against its inside on a grid twice as fine.
    """
    from .levelset import GRID_CELLS, level_set, level_set_errors
    from .mass import MassProperties

    mesh = load_mesh(source)
    name = mesh_name(source)
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 8:
        raise InputError(f"resolution must be an integer of at least 8, got {resolution!r}")
    d_eq = 2.0 * (3.0 * mesh.volume / (4.0 * np.pi)) ** (1.0 / 3.0)
    fine, lo, pitch = _mesh_grid(mesh, name, min(d_eq / resolution, float(mesh.extents.min()) / 6.0), 0.5)
    _check_crossing(mesh, name, fine, pitch)
    mask = fine.transpose(2, 1, 0)  # the grid is (x, y, z); grainforge's masks are (z, y, x)
    offset = np.asarray(lo, float)[::-1]
    inertia = tensor_to_xyz(np.asarray(mesh.moment_inertia, float))  # reversing both axes: (x, y, z) <-> (z, y, x)
    w, axes = principal_axes(inertia)
    mp = MassProperties(
        volume=float(mesh.volume),
        centroid=np.asarray(mesh.center_mass, float)[::-1] - offset,
        inertia=inertia,
        principal=w,
        axes=axes,
    )
    ls = level_set(
        mask, spacing=pitch, offset=offset, mass=mp, grid_cells=GRID_CELLS if grid_cells is None else grid_cells,
        nodes=nodes,
    )  # fmt: skip
    # judged on the mesh's inside at other points: a grid twice as fine
    other, lo2, fine_pitch = _mesh_grid(mesh, name, pitch / 2.0, 0.0)
    judged = level_set_errors(other.transpose(2, 1, 0), ls, spacing=fine_pitch, offset=np.asarray(lo2, float)[::-1])
    return ls, judged
