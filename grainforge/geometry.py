"""Rotations on bare arrays: unit quaternions ``(w, x, y, z)`` and rotation matrices, uniform random
rotations, and the least-squares rotation of one point set onto another (Kabsch)."""

from __future__ import annotations

import numpy as np

__all__ = ["quat_to_matrix", "matrix_to_quat", "random_rotations", "kabsch"]


def quat_to_matrix(q) -> np.ndarray:
    """The rotation matrix of the quaternion ``q = (w, x, y, z)`` (normalised here).

    Parameters
    ----------
    q : array-like, shape (4,)
        The quaternion (w, x, y, z).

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
        The rotation matrix.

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
        Rotations drawn.
    rng : numpy Generator or seed
        The random draws: a seed, a generator, or None (fresh entropy).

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
