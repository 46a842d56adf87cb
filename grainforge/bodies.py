"""Bodies stage: a grain (voxel mask and spacing) becomes DEM bodies with exact mass properties.

- `mass_properties`: volume, centroid, inertia tensor and principal axes of the grain itself (the
  voxel set, each voxel a solid box), per unit density: never the sum over overlapping spheres.
- `clump`: a multi-sphere clump by greedy cover. Candidates are spheres centred on grain voxels with
  the voxel's inscribed radius (or half a voxel more), at least ``min_radius`` times the grain's
  equivalent radius, since the smallest member sphere sets the critical timestep; each step adds the
  candidate that adds most grain voxels minus outside voxels: greedy on voxel precision.
- `clump_errors`: voxel precision 1 - |grain xor clump| / |grain|, Dice, volume and inertia errors,
  Hausdorff distance over the equivalent diameter, and DEM cost (spheres, r_min / r_eq).

Coordinates: the grain's physical (z, y, x) frame as everywhere in grainforge; the writers turn
them into the engines' (x, y, z).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError
from .io.images import check_spacing
from .mesh import decimate, to_trimesh

__all__ = [
    "MassProperties",
    "mass_properties",
    "Clump",
    "clump",
    "ClumpErrors",
    "clump_errors",
    "grain_body_mesh",
    "Body",
    "body_from_mask",
    "load_mesh",
    "body_from_mesh",
    "optimise_clump",
    "mesh_clump_errors",
    "BodySet",
    "build_bodies",
    "write_bodies",
    "moved",
    "scaled",
    "bounding_radii",
]

log = logging.getLogger(__name__)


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


def _check_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 3:
        raise InputError(f"a grain mask must be 3D, got {m.ndim}D")
    m = m.astype(bool)
    if not m.any():
        raise InputError("the grain mask is empty")
    return m


def _principal(inertia: np.ndarray):
    w, v = np.linalg.eigh(inertia)
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]
    return w, v


def mass_properties(mask, *, spacing=None) -> MassProperties:
    """Exact mass properties of a voxel grain: the union of its voxels, each a solid box.

    Parameters
    ----------
    mask : ndarray of bool, 3D
    spacing : float or sequence of 3 float

    Returns
    -------
    MassProperties (per unit density), coordinates with voxel i centred at i * spacing.
    """
    m = _check_mask(mask)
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
    w, axes = _principal(inertia)
    return MassProperties(volume=n * v, centroid=c, inertia=inertia, principal=w, axes=axes)


@dataclass(frozen=True, repr=False)
class Clump:
    """Member spheres of a clump, in the grain's physical (z, y, x) frame.

    Attributes
    ----------
    centers : ndarray (n, 3)
    radii : ndarray (n,)
    mass : MassProperties
        Of the grain itself (what the DEM engine must be given).
    """

    centers: np.ndarray
    radii: np.ndarray
    mass: MassProperties

    @property
    def n_spheres(self) -> int:
        return int(self.radii.size)

    @property
    def rmin_over_req(self) -> float:
        return float(self.radii.min() / self.mass.equivalent_radius)

    def __repr__(self) -> str:
        return (
            f"Clump(spheres={self.n_spheres}, r=[{self.radii.min():.4g}, {self.radii.max():.4g}], "
            f"rmin/req={self.rmin_over_req:.3f})"
        )


def _covered(shape, spacing, centers, radii, offset=0.0) -> np.ndarray:
    """Voxels whose centres lie strictly inside at least one sphere (radius + offset); each sphere
    only visits its bounding box."""
    sp = np.asarray(spacing, float)
    out = np.zeros(shape, bool)
    shape_a = np.asarray(shape)
    for c, r in zip(np.asarray(centers, float), np.asarray(radii, float) + offset):
        lo = np.maximum(np.floor((c - r) / sp).astype(int), 0)
        hi = np.minimum(np.ceil((c + r) / sp).astype(int) + 1, shape_a)
        if np.any(hi <= lo):
            continue
        axes = [(np.arange(a, b) * h - x) ** 2 for a, b, h, x in zip(lo, hi, sp, c)]
        d2 = axes[0][:, None, None] + axes[1][None, :, None] + axes[2][None, None, :]
        out[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] |= d2 < (r - 1e-9) ** 2  # open ball, as the greedy counts
    return out


def clump(
    mask,
    *,
    spacing=None,
    spheres: int = 20,
    precision: float | None = None,
    min_radius: float = 0.3,
    max_candidates: int = 2000,
) -> Clump:
    """A multi-sphere clump of a voxel grain.

    Parameters
    ----------
    mask : ndarray of bool, 3D
    spacing : float or sequence of 3 float
    spheres : int
        Number of member spheres (at least 1; LIGGGHTS templates need 2, and the greedy cover takes at
        least 2 when 2 or more are asked).
        With ``precision``, the most spheres allowed.
    precision : float, optional
        Stop as soon as the voxel precision reaches this value (the cheapest clump for an error).
    min_radius : float
        Smallest member radius, as a fraction of the equivalent radius (the timestep scales with it);
        lowered to the grain's largest inscribed radius when the grain is thinner than that.
    max_candidates : int
        Voxels considered as sphere centres (thinned evenly when the grain holds more).

    Returns
    -------
    Clump
    """
    from scipy import sparse
    from scipy.spatial import cKDTree

    m = _check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    if int(spheres) < 1:
        raise InputError(f"a clump needs at least 1 sphere, got {spheres!r}")
    floor = min(2, int(spheres))
    if precision is not None and not (0 < precision <= 1):
        raise InputError(f"precision must be in (0, 1], got {precision!r}")
    _check_options(min_radius=min_radius)
    mp = mass_properties(m, spacing=sp)
    padded = np.pad(m, 1)
    edt = ndi.distance_transform_edt(padded, sampling=sp)[1:-1, 1:-1, 1:-1]
    r_eq = mp.equivalent_radius
    r_floor = min(min_radius * r_eq, float(edt.max()))
    # candidate centres: every voxel that holds a sphere of at least r_floor (evenly thinned to
    # max_candidates); near the surface they fill what the medial axis alone cannot reach
    cand = np.argwhere(m & (edt >= r_floor - 1e-9))
    if len(cand) > max_candidates:
        cand = cand[np.linspace(0, len(cand) - 1, max_candidates).astype(int)]
    # each centre with a few radii: inscribed, and reaching half or one voxel past the nearest void
    # voxel centre; a sphere's worth is the grain voxels it adds minus the outside voxels it adds
    base = edt[tuple(cand.T)]
    grow = np.array([0.0, 0.5]) * sp.min()
    c_pts = np.repeat(cand * sp, len(grow), axis=0)
    c_rad = (base[:, None] + grow[None, :]).ravel()
    band = ndi.binary_dilation(m, iterations=2) & ~m
    in_pts, out_pts = np.argwhere(m) * sp, np.argwhere(band) * sp

    def incidence(points):
        tree = cKDTree(points)
        lists = tree.query_ball_point(c_pts, c_rad - 1e-9)
        rows = np.repeat(np.arange(len(lists)), [len(l) for l in lists])
        cols = np.fromiter(itertools.chain.from_iterable(lists), np.intp, count=len(rows))
        return sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(c_pts), len(points)))

    a_in, a_out = incidence(in_pts), incidence(out_pts)
    a_in_c, a_out_c = a_in.tocsc(), a_out.tocsc()
    u_in, u_out = np.ones(len(in_pts)), np.ones(len(out_pts))
    gains = np.asarray(a_in.sum(axis=1)).ravel() - np.asarray(a_out.sum(axis=1)).ravel()
    chosen: list[int] = []
    n_vox = len(in_pts)
    while len(chosen) < int(spheres):
        i = int(np.argmax(gains))
        if gains[i] <= 0 and len(chosen) >= floor:
            break
        chosen.append(i)
        new_in = a_in[i].indices[u_in[a_in[i].indices] > 0]
        new_out = a_out[i].indices[u_out[a_out[i].indices] > 0]
        u_in[new_in] = 0
        u_out[new_out] = 0
        if new_in.size:
            gains -= np.asarray(a_in_c[:, new_in].sum(axis=1)).ravel()
        if new_out.size:
            gains += np.asarray(a_out_c[:, new_out].sum(axis=1)).ravel()
        same_centre = np.arange(len(grow)) + (i // len(grow)) * len(grow)
        gains[same_centre] = -np.inf  # one sphere per centre
        if precision is not None and len(chosen) >= floor:
            if 1.0 - (u_in.sum() + (len(out_pts) - u_out.sum())) / n_vox >= precision:
                break
    centers, radii = c_pts[chosen], c_rad[chosen]
    return Clump(centers=centers, radii=radii, mass=mp)


@dataclass(frozen=True)
class ClumpErrors:
    precision: float
    dice: float
    volume_error: float
    inertia_error: float
    hausdorff_over_deq: float
    centroid_offset_over_deq: float
    spheres: int
    rmin_over_req: float


def clump_errors(mask, body: Clump, *, spacing=None) -> ClumpErrors:
    """Errors of a clump against its grain, on the grain's voxel grid (with a margin for spheres that
    stick out). Inertia error: relative Frobenius error of the clump union's inertia tensor.

    Parameters
    ----------
    mask : ndarray of bool, 3D
        The grain's voxels, (z, y, x).
    body : Clump
        Its clump, in the mask's frame.
    spacing : float or sequence of 3 float, optional

    Returns
    -------
    ClumpErrors
    """
    from scipy.spatial import cKDTree

    m = _check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    pad = int(np.ceil(max(0.0, (body.radii.max()) / sp.min()))) // 2 + 2
    mp_ = np.pad(m, pad)
    shift = pad * sp
    cov = _covered(mp_.shape, sp, body.centers + shift, body.radii)
    inter = np.count_nonzero(cov & mp_)
    n_g, n_c = np.count_nonzero(mp_), np.count_nonzero(cov)
    precision = 1.0 - np.count_nonzero(cov ^ mp_) / n_g
    dice = 2.0 * inter / (n_g + n_c)
    union_mp = mass_properties(cov, spacing=sp) if n_c else None
    vol_err = abs(n_c - n_g) / n_g
    inertia_err = (
        np.linalg.norm(union_mp.inertia - body.mass.inertia) / np.linalg.norm(body.mass.inertia) if union_mp else 1.0
    )
    # an engine that takes the clump's centre of mass from its spheres puts it here, not at the grain's
    offset = np.linalg.norm(union_mp.centroid - shift - body.mass.centroid) if union_mp else np.inf
    surf_g = np.argwhere(mp_ & ~ndi.binary_erosion(mp_)) * sp
    surf_c = np.argwhere(cov & ~ndi.binary_erosion(cov)) * sp if n_c else surf_g[:1] * np.inf
    h = max(cKDTree(surf_c).query(surf_g)[0].max(), cKDTree(surf_g).query(surf_c)[0].max())
    return ClumpErrors(
        precision=float(precision),
        dice=float(dice),
        volume_error=float(vol_err),
        inertia_error=float(inertia_err),
        hausdorff_over_deq=float(h / (2 * body.mass.equivalent_radius)),
        centroid_offset_over_deq=float(offset / (2 * body.mass.equivalent_radius)),
        spheres=body.n_spheres,
        rmin_over_req=body.rmin_over_req,
    )


# ----------------------------------------------------------------------------------------------
# DEM bodies in the engines' (x, y, z) frame: one per grain, with a mesh, a clump and exact mass
# ----------------------------------------------------------------------------------------------
#: marching cubes on the voxels, Taubin-smoothed (see descriptors.grain_mesh), then quadric decimation
MESH_FACES = 600

#: L-BFGS-B iterations per round of `optimise_clump` on every clump `build_bodies` and `body_from_mesh` make
FIT_ITERATIONS = 50


def _to_xyz(v: np.ndarray) -> np.ndarray:
    """(z, y, x) rows -> (x, y, z) rows: the same points written in the engines' axis order."""
    return np.ascontiguousarray(np.asarray(v, float)[..., ::-1])


def _tensor_to_xyz(t: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(t, float)[::-1, ::-1])


def grain_body_mesh(mask, *, spacing=None, faces: int = MESH_FACES, offset=(0.0, 0.0, 0.0)):
    """Watertight, outward-oriented triangle mesh of a voxel grain, in the engines' (x, y, z) frame.

    Marching cubes on the padded mask (closed by construction), Taubin smoothing without shrinkage
    (`grainforge.descriptors.grain_mesh`), quadric decimation to about ``faces`` faces.

    Parameters
    ----------
    mask : ndarray of bool, 3D, indexed (z, y, x)
    spacing : float or sequence of 3 float
    faces : int
        Target face count; 0 keeps every face.
    offset : sequence of 3 float
        Physical (z, y, x) position of ``mask[0, 0, 0]``.

    Returns
    -------
    trimesh.Trimesh
    """
    from .descriptors import grain_mesh

    m = _check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    # smoothing can fold a thin part onto itself, and merging coincident vertices can pinch a surface
    # where two voxels touch along an edge: then the raw marching-cubes surface, its vertices unmerged
    for smooth, process in ((True, True), (False, False)):
        verts, tri = grain_mesh(m, sp, smooth=smooth)
        mesh = decimate(to_trimesh(_to_xyz(verts + np.asarray(offset, float)), tri, process=process), faces)
        if mesh.is_watertight and mesh.is_winding_consistent:
            return mesh
        log.debug("grain of %d voxels: %s mesh not watertight", int(m.sum()), "smoothed" if smooth else "raw")
    # voxels that pinch within one piece (parts touching along an edge, tunnels a voxel wide) give edges
    # of four faces however the surface is made: mesh the grain closed by one voxel (a 3x3x3 closing,
    # which fills those and changes nothing else of a grain wider than that), and say so
    closed = ndi.binary_closing(np.pad(m, 2), structure=np.ones((3, 3, 3), bool))
    verts, tri = grain_mesh(closed, sp, smooth=True)
    mesh = decimate(to_trimesh(_to_xyz(verts - 2 * sp + np.asarray(offset, float)), tri, process=True), faces)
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
        `ClumpErrors` fields and mesh errors.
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
        return _principal(self.inertia)

    def __repr__(self) -> str:
        return (
            f"Body(label={self.label}, spheres={self.n_spheres}, volume={self.volume:.6g}, "
            f"faces={len(self.faces)}, precision={self.errors.get('precision', float('nan')):.3f})"
        )


def _body_from_mask(
    label, mask, spacing, offset, *, spheres, precision, min_radius, mesh_faces, iterations=FIT_ITERATIONS, errors=True
) -> Body:
    sp = np.asarray(spacing, float)
    off = np.asarray(offset, float)
    c = clump(mask, spacing=sp, spheres=spheres, precision=precision, min_radius=min_radius)
    c = optimise_clump(c, mask, spacing=sp, min_radius=min_radius, iterations=iterations)
    err = clump_errors(mask, c, spacing=sp).__dict__.copy() if errors else {}
    if mesh_faces is not None:
        mesh = grain_body_mesh(mask, spacing=sp, faces=mesh_faces, offset=off)
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        err["mesh_faces"] = int(len(faces))
        err["mesh_volume_error"] = float(abs(mesh.volume - c.mass.volume) / c.mass.volume)
    else:
        verts, faces = np.zeros((0, 3)), np.zeros((0, 3), int)
    return Body(
        label=int(label),
        centers=_to_xyz(c.centers + off),
        radii=np.asarray(c.radii, float),
        volume=c.mass.volume,
        centroid=_to_xyz(c.mass.centroid + off),
        inertia=_tensor_to_xyz(c.mass.inertia),
        vertices=verts,
        faces=faces,
        errors=err,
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
    m = _check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    iterations = _check_iterations(FIT_ITERATIONS if iterations is None else iterations)
    return _body_from_mask(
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


def _mesh_name(source) -> str:
    return str(source) if isinstance(source, (str, Path)) else "the mesh"


#: `body_from_mesh`: the largest voxelisation of a mesh it attempts
MAX_MESH_VOXELS = 2e7

#: `body_from_mesh`: voxels across the equivalent diameter of the grid the greedy cover runs on
#: (the optimisation that follows runs on ``resolution``)
GREEDY_RESOLUTION = 20

#: `mesh_clump_errors`: voxels across the equivalent diameter of the grid errors are measured on
ERROR_RESOLUTION = 64

#: `body_from_mesh` with ``resolution="auto"``: the fit grid is refined (x 1.5, up to 80) while its own
#: error (half its voxels' diagonal over d_eq) is more than this share of the clump's Hausdorff distance
SURFACE_SHARE = 0.5

#: `body_from_mesh`: the largest relative difference between the volume the fit grid's inside voxels hold
#: and the volume the faces enclose before the mesh is taken to cross itself
SELF_CROSSING = 0.03


def optimise_clump(
    c: Clump, mask, *, spacing=None, min_radius: float = 0.3, iterations: int = 50, origin=(0.0, 0.0, 0.0)
) -> Clump:
    """Move and resize a clump's spheres to fit a grain better: L-BFGS-B on a soft voxel precision.

    The loss is the sum over sample points of (soft occupancy of the sphere union - inside)^2, the union's
    boundary blurred over a voxel and then half a voxel (two rounds of ``iterations``); the points are every
    voxel centre within 2 voxels of the grain's boundary and every second one (in each axis, weight 8)
    further in or out (as far out as a sphere reaches). Radii stay
    at or above ``min_radius`` times the grain's equivalent radius (and under the grain's largest inscribed
    radius plus a voxel), centres within the grain's box; the clump with fewer wrong voxels of the mask,
    this or the one given, is returned. The greedy
    cover that `clump` makes only picks inscribed spheres on voxel centres; this moves them off the medial
    axis and lets them bulge past the voxels where the grain's surface does (scipy's L-BFGS-B; the loss and
    its gradient are compiled, `grainforge.kernels.union_loss`).

    Parameters
    ----------
    c : Clump
        The starting clump, in the mask's frame plus ``origin``.
    mask : ndarray of bool, 3D
        The grain, voxel i centred at ``origin + i * spacing``.
    spacing : float or sequence of 3 float, optional
    min_radius : float
        Smallest member radius over the grain's equivalent radius.
    iterations : int
        L-BFGS-B iterations per round (0: the clump as it is).
    origin : sequence of 3 float
        Physical position of ``mask[0, 0, 0]``.

    Returns
    -------
    Clump
        The same number of spheres and the same mass properties.
    """
    from scipy.optimize import minimize

    from .kernels import near_spheres, union_loss
    from .parallel import one_blas_thread

    m = _check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    if int(iterations) <= 0:
        return c
    pad = np.pad(m, 3)
    dist = np.where(pad, ndi.distance_transform_edt(pad, sampling=sp), ndi.distance_transform_edt(~pad, sampling=sp))
    h = float(sp.min())
    band = dist < 2.0 * h
    sub = np.zeros(pad.shape, bool)
    sub[::2, ::2, ::2] = True
    reach = max(float(dist[pad].max()), float(c.radii.max())) + h  # the farthest a sphere reaches out
    keep = band | (sub & (pad | (dist < reach)))
    pts = (np.argwhere(keep) - 3) * sp + np.asarray(origin, float)
    y = pad[keep].astype(float)
    w = np.where(band, 1.0, 8.0)[keep]
    n = c.n_spheres
    r_low = min(min_radius * c.mass.equivalent_radius, float(c.radii.min()))
    r_high = reach
    x = np.concatenate([np.asarray(c.centers, float).ravel(), np.asarray(c.radii, float)])
    inside_pts = pts[y > 0]
    box_lo, box_hi = inside_pts.min(axis=0), inside_pts.max(axis=0)
    bounds = [(box_lo[k], box_hi[k]) for _ in range(n) for k in range(3)] + [(r_low, r_high)] * n
    x = np.clip(x, [b[0] for b in bounds], [b[1] for b in bounds])
    near, loss = near_spheres(), union_loss()
    grad = np.zeros(4 * n)
    with one_blas_thread():
        for tau in (h, 0.5 * h):
            for chunk in range(0, int(iterations), 25):  # the near lists follow the spheres every 25 steps
                ptr, idx = near(pts, x, n, 3.0 * h)

                def f(v, tau=tau, ptr=ptr, idx=idx):
                    return loss(v, pts, y, w, tau, n, ptr, idx, grad), grad.copy()

                steps = min(25, int(iterations) - chunk)
                x = minimize(f, x, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": steps}).x
    fitted = Clump(centers=x[: 3 * n].reshape(n, 3), radii=x[3 * n :], mass=c.mass)

    def wrong(cl):  # voxels of the mask the clump gets wrong, counted exactly
        return np.count_nonzero(_covered(pad.shape, sp, cl.centers - np.asarray(origin) + 3 * sp, cl.radii) ^ pad)

    return fitted if wrong(fitted) <= wrong(c) else c


def _fine_grid(mesh, pitch, shift):
    """(mask, origin): the mesh's inside at the centres of a grid of ``pitch`` over its bounds (two voxels
    of margin), the grid moved by ``shift`` voxels."""
    from .mesh import rasterize

    lo = np.asarray(mesh.bounds[0], float) - (2.0 + shift) * pitch
    shape = np.ceil((np.asarray(mesh.bounds[1], float) - lo) / pitch + 2).astype(int)
    return rasterize(np.asarray(mesh.vertices, float) - lo, mesh.faces, shape, spacing=(pitch,) * 3), lo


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

    from .mesh import distance_to_surface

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
    inside, lo = _fine_grid(mesh, pitch, 0.37)
    inside = np.pad(inside, pad)
    lo = lo - pad * pitch
    cov = _covered(inside.shape, (pitch,) * 3, centers - lo, radii)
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

    Returns
    -------
    Body
    """
    mesh = load_mesh(source)
    name = _mesh_name(source)
    auto = resolution == "auto"
    if not auto and (isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 8):
        raise InputError(f"resolution must be an integer of at least 8 or 'auto', got {resolution!r}")
    iterations = _check_iterations(iterations)
    d_eq = 2.0 * (3.0 * mesh.volume / (4.0 * np.pi)) ** (1.0 / 3.0)
    thin = float(mesh.extents.min())

    def grid(res, shift=0.0):
        pitch = min(d_eq / res, thin / 6.0)
        cells = float(np.prod(np.ceil(mesh.extents / pitch) + 5))
        if cells > MAX_MESH_VOXELS:
            raise InputError(
                f"{name}: voxelising this mesh at a pitch of {pitch:.3g} (its thinnest extent over 6) takes "
                f"{cells:.3g} voxels (more than {MAX_MESH_VOXELS:.0e}): a mesh this elongated needs a lower "
                f"--resolution or remeshing"
            )
        mask, lo = _fine_grid(mesh, pitch, shift)
        if not mask.any():
            raise InputError(f"{name}: no voxel centre of a grid of pitch {pitch:.3g} lies inside the mesh")
        return mask, lo, pitch

    coarse, lo_c, pitch_c = grid(GREEDY_RESOLUTION, 0.5)
    c = clump(coarse, spacing=pitch_c, spheres=spheres, precision=precision, min_radius=min_radius, max_candidates=800)
    c = Clump(centers=c.centers + lo_c, radii=c.radii, mass=c.mass)
    res = 40 if auto else int(resolution)
    while True:
        fine, lo_f, pitch_f = grid(res, 0.5)
        held = np.count_nonzero(fine) * pitch_f**3 / mesh.volume - 1.0
        if abs(held) > SELF_CROSSING:
            raise InputError(
                f"{name}: the voxel centres inside the surface hold {held:+.1%} of the volume its faces enclose: "
                "the surface crosses itself (or parts of it overlap); a grain needs one closed surface that does "
                "not intersect itself (repair it, e.g. with a boolean union of its parts)"
            )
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


# ----------------------------------------------------------------------------------------------
# all grains of a labelled image
# ----------------------------------------------------------------------------------------------
ERROR_COLUMNS = (
    "precision",
    "dice",
    "volume_error",
    "inertia_error",
    "hausdorff_over_deq",
    "centroid_offset_over_deq",
    "spheres",
    "rmin_over_req",
    "mesh_faces",
    "mesh_volume_error",
)


#: the arrays of a `BodySet` that `BodySet.save` writes and `BodySet.load` reads
_ARRAYS = (
    "labels",
    "volume",
    "centroid",
    "inertia",
    "sphere_body",
    "centers",
    "radii",
    "vert_start",
    "vertices",
    "face_start",
    "faces",
)


@dataclass(repr=False)
class BodySet:
    """The bodies of a pack, in the engines' (x, y, z) frame (lengths in the pack's units).

    Stored flat: sphere ``j`` belongs to body ``sphere_body[j]`` (an index into the arrays, not a label);
    mesh ``i`` is ``vertices[vert_start[i]:vert_start[i+1]]`` and ``faces[face_start[i]:face_start[i+1]]``
    (face indices local to the body's vertices).
    """

    labels: np.ndarray
    volume: np.ndarray
    centroid: np.ndarray
    inertia: np.ndarray
    sphere_body: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    vert_start: np.ndarray
    vertices: np.ndarray
    face_start: np.ndarray
    faces: np.ndarray
    errors: dict
    spacing: tuple
    meta: dict

    def __len__(self) -> int:
        return int(self.labels.size)

    def __getitem__(self, i: int) -> Body:
        s = self.sphere_body == i
        v0, v1 = self.vert_start[i], self.vert_start[i + 1]
        f0, f1 = self.face_start[i], self.face_start[i + 1]
        return Body(
            label=int(self.labels[i]),
            centers=self.centers[s],
            radii=self.radii[s],
            volume=float(self.volume[i]),
            centroid=self.centroid[i],
            inertia=self.inertia[i],
            vertices=self.vertices[v0:v1],
            faces=self.faces[f0:f1],
            errors={k: float(v[i]) for k, v in self.errors.items()},
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __repr__(self) -> str:
        return f"BodySet({len(self)} bodies, {self.radii.size} spheres, {len(self.faces)} faces)"

    @property
    def equivalent_radius(self) -> np.ndarray:
        return (3.0 * self.volume / (4.0 * np.pi)) ** (1.0 / 3.0)

    @classmethod
    def from_bodies(cls, bodies, *, spacing=(1.0, 1.0, 1.0), meta=None) -> "BodySet":
        bodies = list(bodies)
        if not bodies:
            raise InputError("no bodies: the pack holds no grains")
        nv = np.cumsum([0] + [len(b.vertices) for b in bodies])
        nf = np.cumsum([0] + [len(b.faces) for b in bodies])
        keys = [k for k in ERROR_COLUMNS if all(k in b.errors for b in bodies)]
        return cls(
            labels=np.array([b.label for b in bodies], np.int64),
            volume=np.array([b.volume for b in bodies]),
            centroid=np.array([b.centroid for b in bodies]).reshape(-1, 3),
            inertia=np.array([b.inertia for b in bodies]).reshape(-1, 3, 3),
            sphere_body=np.concatenate([np.full(b.n_spheres, i) for i, b in enumerate(bodies)]),
            centers=np.concatenate([b.centers for b in bodies]).reshape(-1, 3),
            radii=np.concatenate([b.radii for b in bodies]),
            vert_start=nv,
            vertices=np.concatenate([b.vertices for b in bodies]).reshape(-1, 3),
            face_start=nf,
            faces=np.concatenate([b.faces for b in bodies]).reshape(-1, 3).astype(np.int64),
            errors={k: np.array([b.errors[k] for b in bodies], float) for k in keys},
            spacing=tuple(float(s) for s in spacing),
            meta=dict(meta or {}),
        )

    def save(self, path) -> None:
        """One ``.npz`` (written atomically)."""
        import json

        from .io.atomic import atomic_path

        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays.update({f"error_{k}": v for k, v in self.errors.items()})
        arrays["spacing"] = np.asarray(self.spacing)
        arrays["meta"] = np.array(json.dumps(self.meta, default=str))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)

    @classmethod
    def load(cls, path) -> "BodySet":
        import json

        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        errors = {k[6:]: d.pop(k) for k in list(d) if k.startswith("error_")}
        return cls(
            **{k: d[k] for k in _ARRAYS},
            errors=errors,
            spacing=tuple(d["spacing"].tolist()),
            meta=json.loads(str(d["meta"])),
        )

    def summary(self) -> dict:
        """The summary.json ``bodies`` group."""
        prec = self.errors.get("precision", np.array([np.nan]))
        counts = np.bincount(self.sphere_body, minlength=len(self))
        rmin = np.array([self.radii[self.sphere_body == i].min() for i in range(len(self))])
        return {
            "count": len(self),
            "spheres_total": int(self.radii.size),
            "precision_median": float(np.median(prec)),
            "precision_p05": float(np.percentile(prec, 5)),
            "spheres_mean": float(counts.mean()),
            "rmin_over_req_min": float((rmin / self.equivalent_radius).min()),
            "faces_mean": float(np.diff(self.face_start).mean()),
        }


def _grain_task(args):
    label, crop, spacing, offset, kw = args
    return _body_from_mask(label, crop, spacing, offset, **kw)


def _check_iterations(iterations) -> int:
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise InputError(f"iterations must be a whole number, 0 or more (0: the greedy cover), got {iterations!r}")
    return int(iterations)


def _check_options(*, min_radius=0.3, mesh_faces=None, min_voxels=1):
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


def build_bodies(
    labels,
    *,
    spacing=None,
    spheres: int = 20,
    precision: float | None = None,
    min_radius: float = 0.3,
    mesh_faces: int | None = MESH_FACES,
    min_voxels: int = 1,
    iterations: int | None = None,
    workers: int | None = None,
    progress: bool = False,
    meta=None,
) -> BodySet:
    """Every grain of a labelled 3D image -> `BodySet`.

    Parameters
    ----------
    labels : ndarray of int, 3D (0 is void)
    spacing : float or sequence of 3 float
    spheres, precision, min_radius : see `clump`
    mesh_faces : int or None
        Target faces per mesh (0 keeps all, None makes no meshes).
    min_voxels : int
        Grains smaller than this are left out (and counted in ``meta['skipped']``).
    iterations : int, optional
        L-BFGS-B iterations per round of `optimise_clump` on each clump (0: the greedy cover alone; default
        `FIT_ITERATIONS`).
    workers : int, optional
        Processes (default: the CPUs available, at most 8); 1 runs in this process.
    progress : bool
        A progress bar over the grains.
    meta : dict, optional
        Stored with the body set (``BodySet.meta``).

    Returns
    -------
    BodySet
        One body per grain of at least ``min_voxels`` voxels, in label order.
    """
    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise InputError(f"bodies need a 3D labelled image, got {lab.ndim}D")
    if not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be integers, got dtype {lab.dtype}")
    sp = np.asarray(check_spacing(spacing, 3))
    _check_options(min_radius=min_radius, mesh_faces=mesh_faces, min_voxels=min_voxels)
    iterations = _check_iterations(FIT_ITERATIONS if iterations is None else iterations)
    objects = ndi.find_objects(lab)
    sizes = np.bincount(lab.ravel())
    kw = dict(spheres=spheres, precision=precision, min_radius=min_radius, mesh_faces=mesh_faces, iterations=iterations)
    tasks, skipped = [], 0
    for i, sl in enumerate(objects):
        if sl is None:
            continue
        if sizes[i + 1] < min_voxels:
            skipped += 1
            continue
        tasks.append((i + 1, lab[sl] == i + 1, sp, np.array([s.start for s in sl]) * sp, kw))
    if not tasks:
        raise InputError(
            "the labelled image holds no grains" + (f" of at least {min_voxels} voxels" if skipped else "")
        )
    from .parallel import pmap

    out = pmap(_grain_task, tasks, workers=workers, progress=progress, desc="bodies")
    meta = dict(
        meta or {},
        skipped=skipped,
        spheres=spheres,
        precision=precision,
        min_radius=min_radius,
        mesh_faces=mesh_faces,
        iterations=iterations,
    )
    return BodySet.from_bodies(out, spacing=sp, meta=meta)


# ----------------------------------------------------------------------------------------------
# a body set moved, scaled, bounded
# ----------------------------------------------------------------------------------------------
def write_bodies(bodies: BodySet, folder, *, density: float = 2650.0, meshes: bool = True) -> dict:
    """Write a body set's files into ``folder``: ``bodies.npz`` (`BodySet.save`), ``yade/clumps.txt`` and
    ``yade/bodies.csv`` (YADE clumps and the body table), ``liggghts/`` (multisphere templates) and, with
    ``meshes``, ``meshes/`` (one STL per body; an empty folder otherwise).

    Parameters
    ----------
    bodies : BodySet
    folder : path-like
    density : float
        kg/m^3, written into the LIGGGHTS templates.
    meshes : bool
        Write the bodies' meshes (they must have them).

    Returns
    -------
    dict
        ``{"bodies", "clumps", "templates", "meshes"}`` to the paths written.
    """
    from .io import dem

    folder = Path(folder)
    out = {"bodies": folder / "bodies.npz", "clumps": folder / "yade", "templates": folder / "liggghts"}
    bodies.save(out["bodies"])
    dem.write_yade_clumps(out["clumps"] / "clumps.txt", bodies)
    dem.write_body_table(out["clumps"] / "bodies.csv", bodies)
    dem.write_liggghts_templates(out["templates"], bodies, density=density)
    out["meshes"] = folder / "meshes"
    if meshes:
        dem.write_stl_meshes(out["meshes"], bodies)
    else:
        out["meshes"].mkdir(parents=True, exist_ok=True)
    return out


def moved(bodies: BodySet, poses) -> BodySet:
    """The bodies at ``poses``: spheres, meshes, centroids and inertia tensors moved.

    Parameters
    ----------
    bodies : BodySet
    poses : array-like, shape (n, 7)
        ``(x, y, z, qw, qx, qy, qz)`` per body: a point p of body i goes to R(q) (p - centroid_i) + (x, y, z).

    Returns
    -------
    BodySet
    """
    from dataclasses import replace

    from .geometry import quat_to_matrix

    poses = np.asarray(poses, float)
    if poses.shape != (len(bodies), 7):
        raise InputError(f"poses must be ({len(bodies)}, 7), got {poses.shape}")
    rots = np.array([quat_to_matrix(q) for q in poses[:, 3:]])
    c0 = bodies.centroid
    sb = bodies.sphere_body
    centers = np.einsum("nij,nj->ni", rots[sb], bodies.centers - c0[sb]) + poses[sb, :3]
    vb = np.repeat(np.arange(len(bodies)), np.diff(bodies.vert_start))
    verts = np.einsum("nij,nj->ni", rots[vb], bodies.vertices - c0[vb]) + poses[vb, :3] if len(vb) else bodies.vertices
    inertia = np.einsum("nij,njk,nlk->nil", rots, bodies.inertia, rots)
    return replace(bodies, centroid=poses[:, :3].copy(), centers=centers, vertices=verts, inertia=inertia)


def scaled(bodies: BodySet, unit: float) -> BodySet:
    """The bodies with every length multiplied by ``unit`` (volumes by unit^3, inertia per unit density
    by unit^5).

    Parameters
    ----------
    bodies : BodySet
    unit : float

    Returns
    -------
    BodySet
    """
    from dataclasses import replace

    return replace(
        bodies,
        centroid=bodies.centroid * unit,
        centers=bodies.centers * unit,
        radii=bodies.radii * unit,
        vertices=bodies.vertices * unit,
        volume=bodies.volume * unit**3,
        inertia=bodies.inertia * unit**5,
    )


def bounding_radii(bodies: BodySet) -> np.ndarray:
    """Per body: the radius about its centroid that holds all its member spheres (and its mesh).

    Parameters
    ----------
    bodies : BodySet

    Returns
    -------
    ndarray, shape (n,)
    """
    sb = bodies.sphere_body
    reach = np.linalg.norm(bodies.centers - bodies.centroid[sb], axis=1) + bodies.radii
    out = np.zeros(len(bodies))
    np.maximum.at(out, sb, reach)
    if len(bodies.vertices):
        vb = np.repeat(np.arange(len(bodies)), np.diff(bodies.vert_start))
        np.maximum.at(out, vb, np.linalg.norm(bodies.vertices - bodies.centroid[vb], axis=1))
    return out
