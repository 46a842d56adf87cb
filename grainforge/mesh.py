"""Closed triangle meshes on bare arrays ``(vertices, faces)``: the surface of a voxel mask, smoothing,
area, volume and mass properties, shape descriptors, vertex normals, icospheres, rasterising into a
voxel grid, and the trimesh conversion and decimation the DEM bodies use.

Written on numpy/scipy (and compiled loops in `grainforge.kernels`) rather than trimesh objects because
``import trimesh`` also imports python-fcl, and measuring grains must not pull in the collision library;
a trimesh object per step of the refine stage's mesh evolution would also cost more than the step.
`to_trimesh` and `decimate` import trimesh when called.

Orientation: `voxel_surface` returns (z, y, x) vertices whose `signed_volume` is positive; `volume`,
`mass` and `descriptors` take outward meshes in (x, y, z) terms (trimesh's sign), which for (z, y, x)
vertices is the reversed winding (`oriented` turns the faces so `volume` is positive).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import sparse

__all__ = [
    "voxel_surface",
    "umbrella",
    "taubin",
    "cross_rows",
    "area",
    "signed_volume",
    "hull_volume",
    "Topology",
    "topology",
    "face_cross",
    "volume",
    "offset_volume",
    "oriented",
    "mass",
    "mass_numpy",
    "descriptors",
    "vertex_normals",
    "edge_lengths",
    "bounded_step",
    "icosphere",
    "rasterize",
    "winding_number",
    "distance_to_surface",
    "to_trimesh",
    "decimate",
]

log = logging.getLogger(__name__)


def voxel_surface(mask: np.ndarray, spacing) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface (level 0.5) of a 3D boolean mask, outward oriented.

    Parameters
    ----------
    mask : ndarray of bool, 3D
        The grain's voxels.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).

    Returns
    -------
    verts : ndarray (V, 3), physical (z, y, x), vertex at index ``verts / spacing`` of ``mask``.
    faces : ndarray (F, 3) of int
    """
    from skimage.measure import marching_cubes

    sp = np.asarray(spacing, dtype=float)
    padded = np.pad(mask.astype(np.float32), 1)
    verts, faces, _, _ = marching_cubes(padded, 0.5, spacing=tuple(sp), gradient_direction="ascent")
    verts = verts - sp
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1]
    return verts, faces


def umbrella(n_vertices: int, faces: np.ndarray) -> sparse.csr_matrix:
    """Row-normalised vertex adjacency W, so that ``W @ v - v`` is the umbrella Laplacian.

    Parameters
    ----------
    n_vertices : int
        Vertices the mesh is decimated to, about.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    scipy.sparse.csr_matrix
    """
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices)).tocsr()
    a.data[:] = 1.0  # duplicate edges (two faces per edge) count once
    deg = np.asarray(a.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    return sparse.diags(1.0 / deg) @ a


def taubin(verts: np.ndarray, faces: np.ndarray, *, lamb: float = 0.5, nu: float = 0.53, iterations=50):
    """Taubin's lambda/mu smoothing (1995): a shrink step then an inflate step, per iteration.

    The pair is a low-pass filter that removes voxel staircase without the shrinkage of plain
    Laplacian smoothing. Returns new vertices; ``faces`` are unchanged. ``iterations`` may be a
    sequence of counts: then the vertices after each count, from one run (the same as separate runs).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    lamb, nu : float
        The shrink and inflate factors.
    iterations : int or sequence of int
        Shrink-inflate iterations (one count per mesh, or one for all).

    Returns
    -------
    ndarray or list of ndarray
    """
    from .kernels import taubin_steps

    counts = [int(iterations)] if np.ndim(iterations) == 0 else [int(n) for n in iterations]
    w = umbrella(len(verts), faces)
    ptr, idx, dat = w.indptr.astype(np.int64), w.indices.astype(np.int64), np.asarray(w.data, np.float64)
    v = np.array(verts, dtype=np.float64, order="C", copy=True)
    out, done = {}, 0
    for n in sorted(set(counts)):
        taubin_steps()(v, ptr, idx, dat, float(lamb), float(nu), n - done)
        done = n
        out[n] = v.copy()
    return out[counts[0]] if np.ndim(iterations) == 0 else [out[n] for n in counts]


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays: np.cross's axis handling costs more than the product on
    the small meshes evolved step by step.

    Parameters
    ----------
    a, b : ndarray, (n, 3)
        The two sets of vectors, row by row.

    Returns
    -------
    ndarray, (n, 3)
    """
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def area(verts: np.ndarray, faces: np.ndarray) -> float:
    """Surface area of a triangle mesh.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    float
    """
    tri = verts[faces]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem; positive for an outward-oriented closed surface.

    Computed relative to the centroid of the vertices, so the result does not lose digits far from
    the origin. The (z, y, x) axis order flips handedness, which the sign convention absorbs.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    float
    """
    tri = verts[faces] - verts.mean(axis=0)
    return float(-np.einsum("ij,ij->i", tri[:, 0], cross_rows(tri[:, 1], tri[:, 2])).sum() / 6.0)


def hull_volume(points: np.ndarray) -> float:
    """Volume of the convex hull of 3D points (NaN when qhull finds them degenerate).

    Parameters
    ----------
    points : ndarray, (n, 3)
        The points whose convex hull is measured.

    Returns
    -------
    float
    """
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return float("nan")


class Topology:
    """What a mesh's fixed connectivity gives once: its unique edges, the vertex-face incidence that sums
    face normals onto vertices, and the umbrella operator. Built once per mesh, reused every step (the
    evolution never changes the topology)."""

    def __init__(self, n_vertices: int, faces: np.ndarray):
        from scipy import sparse

        self.faces = faces
        e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        self.edges = np.unique(e, axis=0)
        rows = faces.ravel()
        cols = np.repeat(np.arange(len(faces)), 3)
        self.incidence = sparse.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, len(faces)))
        self.umbrella = umbrella(n_vertices, faces)


_TOPOLOGIES: dict = {}


def topology(n_vertices: int, faces: np.ndarray) -> Topology:
    """The topology of an icosphere, built once per process (every grain's mesh has the same one).

    Parameters
    ----------
    n_vertices : int
        Vertices the mesh is decimated to, about.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    Topology
    """
    faces = np.ascontiguousarray(faces, np.int64)
    key = (n_vertices, faces.shape, hash(faces.tobytes()))
    topo = _TOPOLOGIES.get(key)
    if topo is None or not np.array_equal(topo.faces, faces):
        topo = _TOPOLOGIES[key] = Topology(n_vertices, faces)
    return topo


def face_cross(verts, faces):
    """The faces' unnormalised normals (b - a) x (c - a).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    ndarray, (F, 3)
    """
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return cross_rows(b - a, c - a)


def volume(verts, faces) -> float:
    """Enclosed volume, positive when the faces' normals point outward in (x, y, z) terms (trimesh's sign,
    the refine meshes' orientation): minus `signed_volume`, whose sign is the (z, y, x)
    voxel surfaces' (the same sum, compiled: `grainforge.kernels.mesh_volume`).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    float
    """
    from .kernels import mesh_volume

    return float(mesh_volume()(np.ascontiguousarray(verts, np.float64), np.ascontiguousarray(faces, np.int64)))


def offset_volume(verts, normals, faces):
    """t -> `volume` (verts + t normals, faces): a cubic in t, its four coefficients summed once over the
    faces (the same volumes up to rounding, without a pass over the mesh per value of t).

    Parameters
    ----------
    verts, normals : ndarray, (V, 3)
        The vertices and the directions they move along.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    callable
        t -> volume.
    """
    o, on = verts.mean(axis=0), normals.mean(axis=0)
    A, B, C = (verts[faces[:, i]] - o for i in range(3))
    dA, dB, dC = (normals[faces[:, i]] - on for i in range(3))

    def det(x, y, z):
        return float(np.einsum("ij,ij->", x, cross_rows(y, z)))

    c0 = det(A, B, C)
    c1 = det(dA, B, C) + det(A, dB, C) + det(A, B, dC)
    c2 = det(dA, dB, C) + det(dA, B, dC) + det(A, dB, dC)
    c3 = det(dA, dB, dC)
    return lambda t: (((c3 * t + c2) * t + c1) * t + c0) / 6.0


def oriented(verts, faces):
    """Faces turned so the surface's normals point outward (positive volume).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    ndarray of int, (F, 3)
    """
    if volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return faces


def mass(verts, faces):
    """Volume, area, centre of mass and second-moment matrix (about the centre, unit density) of a closed
    outward mesh, summed over the tetrahedra its faces make with the vertices' mean: per tetrahedron
    (origin, a, b, c) of signed volume V, the integral of x x^T is V/20 (sum p p^T + s s^T), s = a + b + c.
    Closed forms on the bare arrays, in one compiled loop over the faces (`grainforge.kernels.mesh_mass`;
    `mass_numpy` is the same in numpy): a trimesh object per evolution step cost more than the step, and
    numpy's gathers and products on a 1280-face mesh 0.2 ms a step.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    volume, area : float
    centre : ndarray, (3,)
    second : ndarray, (3, 3)
        The second-moment matrix about the centre.
    """
    from .kernels import mesh_mass

    vol, area, o, first, second = mesh_mass()(
        np.ascontiguousarray(verts, np.float64), np.ascontiguousarray(faces, np.int64)
    )
    com = first / vol if vol != 0 else np.zeros(3)
    return float(vol), float(area), o + com, second - vol * np.outer(com, com)


def mass_numpy(verts, faces):
    """`mass` in numpy: the reference the compiled form is tested against.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.

    Returns
    -------
    tuple
        As `mass`.
    """
    o = verts.mean(axis=0)
    a, b, c = verts[faces[:, 0]] - o, verts[faces[:, 1]] - o, verts[faces[:, 2]] - o
    det = np.einsum("ij,ij->i", a, cross_rows(b, c))  # 6 V per tetrahedron
    vol = det.sum() / 6.0
    area = 0.5 * float(np.sqrt((cross_rows(b - a, c - a) ** 2).sum(axis=1)).sum())
    s = a + b + c
    first = det @ s / 24.0
    second = (
        (a * det[:, None]).T @ a + (b * det[:, None]).T @ b + (c * det[:, None]).T @ c + (s * det[:, None]).T @ s
    ) / 120.0
    com = first / vol if vol != 0 else np.zeros(3)
    return float(vol), area, o + com, second - vol * np.outer(com, com)


def descriptors(verts, faces, *, convexity: bool = True, axes: bool = False) -> dict:
    """Volume, sphericity, elongation I/L, flatness S/I and convexity of a closed outward mesh, the
    lengths from the ellipsoid with the solid's second moments (as `grainforge.descriptors`). With
    ``axes``, also its centre of mass ("centre") and principal axes ("axes", columns, longest first).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    convexity : bool
        Compute the convexity (a convex hull).
    axes : bool
        Also return the principal axes.

    Returns
    -------
    dict
    """

    vol, a, centre, moments = mass(verts, faces)
    if not (vol > 0 and a > 0):  # an inverted or collapsed surface
        return dict.fromkeys(("volume", "sphericity", "elongation", "flatness", "convexity"), float("nan"))
    w, vec = np.linalg.eigh(moments / vol)
    order = np.argsort(w)[::-1]
    big, mid, small = 2 * np.sqrt(5 * np.clip(w[order], 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):  # a collapsed axis: NaN, which evolve stops on
        out = {
            "volume": vol,
            "sphericity": float(np.pi ** (1 / 3) * (6 * vol) ** (2 / 3) / a),
            "elongation": float(mid / big),
            "flatness": float(small / mid),
            "convexity": float(vol / hull_volume(verts)) if convexity else float("nan"),
        }
    if axes:
        out.update(centre=centre, axes=vec[:, order])
    return out


def vertex_normals(verts, topo: Topology):
    """Unit vertex normals (area-weighted face normals summed) and the faces' unnormalised normals.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    topo : Topology
        The mesh's connectivity (edges, incidence, umbrella Laplacian).

    Returns
    -------
    normals : ndarray, (V, 3)
    face_normals : ndarray, (F, 3)
    """
    n = face_cross(verts, topo.faces)
    vn = topo.incidence @ n
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12), n


def edge_lengths(verts, topo: Topology):
    """Lengths of the mesh's unique edges.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    topo : Topology
        The mesh's connectivity (edges, incidence, umbrella Laplacian).

    Returns
    -------
    ndarray
    """
    e = topo.edges
    d = verts[e[:, 0]] - verts[e[:, 1]]
    return np.sqrt((d * d).sum(axis=1))


def bounded_step(step, verts, topo: Topology, share=0.5):
    """The step, each vertex's displacement clipped to ``share`` of the shortest edge.

    Parameters
    ----------
    step, verts : ndarray, (V, 3)
        Each vertex's displacement, and the vertices.
    topo : Topology
        The mesh's connectivity (edges, incidence, umbrella Laplacian).
    share : float
        The largest displacement, over the shortest edge.

    Returns
    -------
    ndarray, (V, 3)
    """
    cap = share * float(edge_lengths(verts, topo).min())
    norm = np.sqrt((step * step).sum(axis=1))[:, None]
    return step * np.minimum(1.0, cap / np.maximum(norm, 1e-300))


_ICOSPHERES: dict = {}


def icosphere(subdivisions: int):
    """trimesh's unit icosphere (vertices, faces), built once per subdivision count.

    Parameters
    ----------
    subdivisions : int
        Icosphere subdivisions (3: 642 vertices).

    Returns
    -------
    vertices : ndarray, (V, 3)
    faces : ndarray of int, (F, 3)
    """
    if subdivisions not in _ICOSPHERES:
        import trimesh

        ico = trimesh.creation.icosphere(subdivisions=subdivisions)
        _ICOSPHERES[subdivisions] = (np.asarray(ico.vertices, float), np.asarray(ico.faces, np.int64))
    v, f = _ICOSPHERES[subdivisions]
    return v.copy(), f.copy()


def rasterize(verts, faces, shape, *, spacing=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Voxels of a box of ``shape`` (voxel i's centre at i * spacing) whose centres the closed mesh holds.

    Exact, by ray parity along axis 0: every face is intersected with the rays through the voxel-centre
    columns its (y, x) shadow covers, and a voxel is inside when an odd number of faces lies below its
    centre. The columns are moved by 1e-6 voxel so no ray runs through an edge or a vertex (the usual
    way round the parity test's degenerate case). Needs a closed surface, of either orientation; the
    cost is the faces' shadows in voxel columns, not the box's volume (scikit-image and trimesh have no
    rasteriser of a closed mesh into a given grid: trimesh's ``contains`` casts a ray per point).

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Physical (z, y, x).
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    shape : sequence of 3 int
        The voxel box, (z, y, x).
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).

    Returns
    -------
    ndarray of bool
    """
    sp = np.asarray(spacing, float)
    shape = tuple(int(s) for s in shape)
    p = np.asarray(verts, float) / sp
    tri = p[np.asarray(faces, np.int64)]  # (F, 3 corners, zyx)
    eps = np.array([1.3e-6, 0.7e-6])  # the rays' offset in (y, x), voxels
    lo = np.maximum(np.ceil(tri[:, :, 1:].min(axis=1) - eps), 0).astype(np.int64)
    hi = np.minimum(np.floor(tri[:, :, 1:].max(axis=1) - eps), np.array(shape[1:]) - 1).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)
    count = n[:, 0] * n[:, 1]
    toggles = np.zeros((shape[0] + 1,) + shape[1:], np.int32)
    if count.sum():
        which = np.repeat(np.arange(len(tri)), count)
        k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        jy = lo[which, 0] + k // n[which, 1]
        jx = lo[which, 1] + k % n[which, 1]
        t = tri[which]
        qy, qx = jy + eps[0], jx + eps[1]
        # barycentric weights of the ray's foot in the face's shadow
        ay, ax = t[:, 0, 1], t[:, 0, 2]
        by, bx = t[:, 1, 1] - ay, t[:, 1, 2] - ax
        cy, cx = t[:, 2, 1] - ay, t[:, 2, 2] - ax
        dy, dx = qy - ay, qx - ax
        det = by * cx - bx * cy
        flat = det == 0  # a face seen edge-on: no ray crosses it
        det = np.where(flat, 1.0, det)
        u = (dy * cx - dx * cy) / det
        w = (by * dx - bx * dy) / det
        hit = ~flat & (u >= 0) & (w >= 0) & (u + w <= 1)
        z = t[hit, 0, 0] + u[hit] * (t[hit, 1, 0] - t[hit, 0, 0]) + w[hit] * (t[hit, 2, 0] - t[hit, 0, 0])
        iz = np.clip(np.ceil(z), 0, shape[0]).astype(np.int64)  # the first voxel centre above the face
        np.add.at(toggles, (iz, jy[hit], jx[hit]), 1)
    return (np.cumsum(toggles[:-1], axis=0) & 1).astype(bool)


def winding_number(v, f, points, chunk: int = 2048) -> np.ndarray:
    """Generalised winding number of a closed, outward-oriented mesh at each point (1 inside, 0 outside).

    Parameters
    ----------
    v : ndarray, (V, 3)
        Vertex coordinates.
    f : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    points : ndarray, (P, 3)
        Query points.
    chunk : int
        Points per vectorised block.

    Returns
    -------
    ndarray, (P,)
    """
    tri = v[f]
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        a, b, c = (tri[None, :, k, :] - p[:, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("pij,pij->pi", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("pij,pij->pi", a, b) * lc
            + np.einsum("pij,pij->pi", b, c) * la
            + np.einsum("pij,pij->pi", c, a) * lb
        )
        out[s : s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


def distance_to_surface(v, f, points, chunk: int = 1024) -> np.ndarray:
    """Unsigned distance from points to a triangle mesh (exact point-triangle distance, brute force).

    Parameters
    ----------
    v : ndarray, (V, 3)
        Vertex coordinates.
    f : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    points : ndarray, (P, 3)
        Query points.
    chunk : int
        Points per vectorised block.

    Returns
    -------
    ndarray, (P,)
    """
    tri = v[f]
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        out[s : s + chunk] = np.sqrt(_point_triangle_d2(p, tri).min(axis=1))
    return out


def _point_triangle_d2(p, tri):
    """Squared distances (P, T) from points to triangles: the closest point on each triangle."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = (n * n).sum(1)
    ap = p[:, None, :] - a[None]
    # barycentric coordinates of the projection onto the plane
    d1 = np.einsum("ptk,tk->pt", ap, ab)
    d2 = np.einsum("ptk,tk->pt", ap, ac)
    aa, bb, abac = (ab * ab).sum(1), (ac * ac).sum(1), (ab * ac).sum(1)
    den = aa * bb - abac**2 + 1e-300
    u = (bb * d1 - abac * d2) / den
    w = (aa * d2 - abac * d1) / den
    inside = (u >= 0) & (w >= 0) & (u + w <= 1)
    plane = np.einsum("ptk,tk->pt", ap, n) ** 2 / (nn + 1e-300)
    best = np.where(inside, plane, np.inf)
    for s, e in ((a, b), (b, c), (c, a)):
        se = e - s
        t = np.clip(np.einsum("ptk,tk->pt", p[:, None, :] - s[None], se) / ((se * se).sum(1) + 1e-300), 0, 1)
        q = s[None] + t[..., None] * se[None]
        best = np.minimum(best, ((p[:, None, :] - q) ** 2).sum(2))
    return best


def to_trimesh(vertices, faces, process=True):
    """A `trimesh.Trimesh` of the arrays, inverted when its volume is negative.

    Parameters
    ----------
    vertices : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    process : bool
        trimesh's vertex merging.

    Returns
    -------
    trimesh.Trimesh
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=process, validate=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def decimate(mesh, faces: int):
    """Quadric decimation (fast-simplification) to about ``faces`` faces, kept watertight.

    The decimator now and then pinches an edge into four faces; a slightly different target count
    avoids it, so a few targets within +-20 % are tried, then a gentler aggressiveness (which may stop
    above the target), and the undecimated mesh is kept when none stays watertight and consistently wound.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed mesh.
    faces : int
        Target face count; 0 or more than the mesh has keeps it.

    Returns
    -------
    trimesh.Trimesh
    """
    import fast_simplification
    import trimesh

    if faces <= 0 or len(mesh.faces) <= faces:
        return mesh
    pts0, tri0 = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    tries = [(int(faces * f), 7) for f in (1.0, 0.97, 1.04, 0.93, 1.1, 0.87, 1.2)] + [(int(faces), 3)]
    for target, agg in tries:
        if target >= len(tri0):
            continue
        pts, tri = fast_simplification.simplify(pts0, tri0, target_count=target, agg=agg)
        small = trimesh.Trimesh(pts, tri, process=True)
        if small.is_watertight and small.is_winding_consistent and small.volume > 0:
            return small
    log.debug("decimation broke the mesh; kept at %d faces", len(mesh.faces))
    return mesh
