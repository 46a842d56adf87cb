"""Binary STL writing from bare (vertices, faces), atomically (no trimesh import needed)."""

from __future__ import annotations

import numpy as np

from .atomic import atomic_path


def write_stl(path, vertices, faces, *, name: str = "grainforge") -> None:
    v = np.asarray(vertices, float)
    f = np.asarray(faces, int)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    rec = np.zeros(len(f), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"], rec["v"] = n, tri
    header = name.encode()[:80].ljust(80, b" ")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(np.uint32(len(f)).tobytes())
            fh.write(rec.tobytes())
