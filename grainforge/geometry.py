"""Small geometry helpers on bare arrays: triangle meshes (vertices, faces): surface of a voxel mask,
Taubin smoothing, area, enclosed volume, convex-hull volume; and rotations (quaternions ``(w, x, y, z)``,
matrices, the least-squares fit of one point set to another).

Written on numpy/scipy rather than trimesh because ``import trimesh`` also imports python-fcl, and
measuring grains must not pull in the collision library (scenes that only want a descriptor table
stay light). Stages that build DEM bodies use trimesh itself.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse


def voxel_surface(mask: np.ndarray, spacing) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface (level 0.5) of a 3D boolean mask, outward oriented.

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
    """Row-normalised vertex adjacency W, so that ``W @ v - v`` is the umbrella Laplacian."""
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
    the small meshes evolved step by step."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def area(verts: np.ndarray, faces: np.ndarray) -> float:
    tri = verts[faces]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem; positive for an outward-oriented closed surface.

    Computed relative to the centroid of the vertices, so the result does not lose digits far from
    the origin. The (z, y, x) axis order flips handedness, which the sign convention absorbs.
    """
    tri = verts[faces] - verts.mean(axis=0)
    return float(-np.einsum("ij,ij->i", tri[:, 0], cross_rows(tri[:, 1], tri[:, 2])).sum() / 6.0)


def hull_volume(points: np.ndarray) -> float:
    """Volume of the convex hull of 3D points (NaN when qhull finds them degenerate)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return float("nan")


# ----------------------------------------------------------------------------------------------
# rotations
# ----------------------------------------------------------------------------------------------
def quat_to_matrix(q) -> np.ndarray:
    """The rotation matrix of the quaternion ``q = (w, x, y, z)`` (normalised here).

    Parameters
    ----------
    q : array-like, shape (4,)

    Returns
    -------
    ndarray, shape (3, 3)
    """
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r) -> np.ndarray:
    """The unit quaternion ``(w, x, y, z)`` of the rotation matrix ``r``, with ``w >= 0``.

    Parameters
    ----------
    r : array-like, shape (3, 3)

    Returns
    -------
    ndarray, shape (4,)
    """
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(r, float)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def random_rotations(n: int, rng) -> np.ndarray:
    """``n`` rotation matrices, uniform over the rotations.

    Parameters
    ----------
    n : int
    rng : numpy Generator or seed

    Returns
    -------
    ndarray, shape (n, 3, 3)
    """
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng).as_matrix()


def kabsch(a, b) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R and translation t with ``b ~ R a + t`` in the least-squares sense (Kabsch).

    Parameters
    ----------
    a, b : array-like, shape (n, 3)
        The same points before and after.

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca
