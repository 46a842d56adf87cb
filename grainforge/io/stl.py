"""STL writing from bare (vertices, faces), atomically (no trimesh import needed): binary for YADE
and the meshes, ASCII for LIGGGHTS, whose mesh/surface reader takes ASCII only."""

from __future__ import annotations

import numpy as np

from .atomic import atomic_path

__all__ = ["write_stl"]


def write_stl(path, vertices, faces, *, name: str = "grainforge", ascii: bool = False) -> None:
    """Write a triangle mesh as an STL file, atomically.

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    vertices : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    name : str
        The solid's name.
    ascii : bool
        Text instead of binary.
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, int)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    if ascii:
        from .atomic import write_text

        lines = [f"solid {name}"]
        for nn, t in zip(n, tri):
            lines.append(f"facet normal {nn[0]:.9g} {nn[1]:.9g} {nn[2]:.9g}\n outer loop")
            lines += [f"  vertex {x[0]:.17g} {x[1]:.17g} {x[2]:.17g}" for x in t]
            lines.append(" endloop\nendfacet")
        lines.append(f"endsolid {name}")
        write_text(path, "\n".join(lines) + "\n")
        return
    rec = np.zeros(len(f), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"], rec["v"] = n, tri
    header = name.encode()[:80].ljust(80, b" ")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(np.uint32(len(f)).tobytes())
            fh.write(rec.tobytes())
