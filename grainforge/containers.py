"""Containers: a box, a cylinder, or any watertight STL; facets for the engines, a voxel mask for
generation, and the inside test the overlap check uses.

Engine frame (x, y, z), z up, the container's floor at its lowest point, lengths in the pack's units.
A container is its inner volume as a closed surface; the engines get its walls with the top opened and
the side walls carried up to the top of the cloud the grains fall from (`Container.walls`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .mesh import distance_to_surface, winding_number

__all__ = ["Container", "box", "cylinder", "from_mesh"]


@dataclass(frozen=True, repr=False)
class Container:
    """The inner volume of a container as a closed, outward-oriented triangle mesh (vertices, faces).

    Attributes
    ----------
    kind : str
        'box', 'cylinder' or 'mesh'.
    vertices, faces : ndarray
    size : tuple
        box: (lx, ly, lz); cylinder: (radius, height); mesh: its bounding-box extents.
    origin : ndarray (3,)
        box and mesh: the lower corner of the bounding box; cylinder: the centre of the floor.
    """

    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    size: tuple
    origin: np.ndarray

    def __repr__(self) -> str:
        return f"Container({self.kind}, size={tuple(round(float(s), 6) for s in self.size)})"

    @property
    def bounds(self) -> np.ndarray:
        return np.array([self.vertices.min(0), self.vertices.max(0)])

    @property
    def height(self) -> float:
        b = self.bounds
        return float(b[1, 2] - b[0, 2])

    @property
    def volume(self) -> float:
        return float(self.mesh().volume)

    def mesh(self):
        """The container's walls as a `trimesh.Trimesh`."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def inner_width(self) -> float:
        """The narrowest horizontal width (box: min(lx, ly); cylinder: the diameter; mesh: of its bounding box)."""
        if self.kind == "cylinder":
            return 2.0 * self.size[0]
        ext = self.bounds[1] - self.bounds[0]
        return float(min(ext[0], ext[1]))

    # -- what the engines and the check use -------------------------------------------------------
    def walls(self, top: float | None = None):
        """(vertices, faces) of the walls: the closed surface without its top cap, the rim carried
        straight up to ``top`` (default: the container's own top). Faces point into the container."""
        v, f = np.asarray(self.vertices, float), np.asarray(self.faces)
        zmax = v[:, 2].max()
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
        tol = 1e-9 * max(1.0, float(np.abs(v).max()))
        cap = (np.abs(tri[:, :, 2] - zmax).max(axis=1) < tol) & (n[:, 2] > 0.99)
        f = f[~cap]
        if top is not None and top > zmax + tol:
            # rim: edges used by one face only, after the cap is gone; extrude them up to ``top``
            e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
            uniq, count = np.unique(e, axis=0, return_counts=True)
            rim = {tuple(x) for x in uniq[count == 1]}
            directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
            new_v, new_f = [v], [f]
            base = len(v)
            for a, b in directed:
                if tuple(sorted((a, b))) in rim:
                    ia, ib = base, base + 1
                    new_v.append(np.array([[*v[a, :2], top], [*v[b, :2], top]]))
                    base += 2
                    new_f.append(np.array([[b, a, ia], [b, ia, ib]]))  # same winding as the face it borders
            v, f = np.concatenate(new_v), np.concatenate(new_f)
        return v, f[:, ::-1]  # inward normals: the side the grains are on

    def contains(self, points, *, margin: float = 0.0, top: float | None = None) -> np.ndarray:
        """Whether points lie inside the container (shrunk by ``margin``), up to ``top`` (default:
        the container's top; ``np.inf`` for no lid)."""
        p = np.atleast_2d(np.asarray(points, float))
        zlo, zhi = self.bounds[0, 2], self.bounds[1, 2] if top is None else top
        inside_z = (p[:, 2] >= zlo + margin) & (p[:, 2] <= zhi - margin)
        if self.kind == "box":
            lo, hi = self.bounds
            return inside_z & np.all((p[:, :2] >= lo[:2] + margin) & (p[:, :2] <= hi[:2] - margin), axis=1)
        if self.kind == "cylinder":
            r = np.hypot(p[:, 0] - self.origin[0], p[:, 1] - self.origin[1])
            return inside_z & (r <= self.size[0] - margin)
        # a mesh: winding number (the points above the top are tested against the extruded walls)
        q = p.copy()
        q[:, 2] = np.minimum(q[:, 2], self.bounds[1, 2] - 1e-9)
        inside = winding_number(self.vertices, self.faces, q) > 0.5
        if margin > 0:
            inside &= distance_to_surface(self.vertices, self.faces, q) >= margin
        return inside & inside_z

    def penetration(self, centers, radii, *, top: float | None = None) -> np.ndarray:
        """How far each sphere reaches through the walls (0 when it is inside with room to spare;
        radius + distance when its centre is outside)."""
        c = np.atleast_2d(np.asarray(centers, float))
        r = np.asarray(radii, float)
        if self.kind == "box":
            lo, hi = self.bounds
            d = np.minimum(c[:, :2] - lo[:2], hi[:2] - c[:, :2]).min(axis=1)
            d = np.minimum(d, c[:, 2] - lo[2])
        elif self.kind == "cylinder":
            d = np.minimum(
                self.size[0] - np.hypot(c[:, 0] - self.origin[0], c[:, 1] - self.origin[1]), c[:, 2] - self.origin[2]
            )
        else:
            high = max(self.bounds[1, 2], float(c[:, 2].max() + r.max())) + 1.0
            v, f = self.walls(top=high if top is None else top)
            d = distance_to_surface(v, f, c)
            d = np.where(self.contains(c, top=np.inf), d, -d)
        return np.maximum(0.0, r - d)

    def voxel_mask(self, spacing) -> np.ndarray:
        """Voxels (indexed z, y, x; voxel i centred at the lower corner + (i + 0.5) * spacing) whose centres are
        inside."""
        sp = np.broadcast_to(np.asarray(spacing, float), (3,))[::-1]  # (x, y, z) spacing
        lo, hi = self.bounds
        n = np.floor((hi - lo) / sp + 1e-9).astype(int)
        if np.any(n < 1):
            raise InputError(f"{self!r} is thinner than one voxel of {tuple(sp[::-1])}")
        axes = [lo[a] + (np.arange(n[a]) + 0.5) * sp[a] for a in range(3)]
        z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        pts = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
        return self.contains(pts).reshape(z.shape)

    def check_fits(self, diameters, what: str = "grain", *, height: bool = True) -> None:
        """A container narrower (or, with ``height``, lower) than the largest grain is an error."""
        d = float(np.max(diameters))
        w = min(self.inner_width(), self.height) if height else self.inner_width()
        if d >= w:
            raise InputError(
                f"{self!r} is smaller than the largest {what} (diameter {d:.6g} against the "
                f"container's smallest inner dimension {w:.6g})"
            )


def box(lx: float, ly: float, lz: float, *, origin=(0.0, 0.0, 0.0)) -> Container:
    """A box [origin, origin + (lx, ly, lz)].

    Parameters
    ----------
    lx, ly, lz : float
        Side lengths.
    origin : sequence of 3 float
        The lower corner.

    Returns
    -------
    Container
    """
    import trimesh

    size = np.array([lx, ly, lz], float)
    if not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise InputError(f"box sides must be positive, got {tuple(size)}")
    m = trimesh.creation.box(extents=size)
    m.apply_translation(size / 2 + np.asarray(origin, float))
    return Container("box", np.asarray(m.vertices), np.asarray(m.faces), tuple(size), np.asarray(origin, float))


def cylinder(radius: float, height: float, *, centre=(0.0, 0.0), bottom: float = 0.0, sections: int = 96) -> Container:
    """A vertical cylinder with its floor at ``bottom``, about (cx, cy). The facets are a regular
    ``sections``-gon circumscribed about the circle, so the facets never cut into the exact circle the
    inside test and the overlap check use.

    Parameters
    ----------
    radius, height : float
        The cylinder's inner radius and its height, in the pack's length unit.
    centre : sequence of 2 float
        The axis' (x, y).
    bottom : float
        Height of the floor.
    sections : int
        Facets of the wall.

    Returns
    -------
    Container
    """
    import trimesh

    if not (np.isfinite(radius) and np.isfinite(height) and radius > 0 and height > 0):
        raise InputError(f"cylinder radius and height must be positive, got {radius!r}, {height!r}")
    # circumscribe the polygon so its facets never cut into the exact circle the check uses
    r_poly = radius / np.cos(np.pi / sections)
    m = trimesh.creation.cylinder(radius=r_poly, height=height, sections=sections)
    m.apply_translation((centre[0], centre[1], bottom + height / 2))
    return Container(
        "cylinder",
        np.asarray(m.vertices),
        np.asarray(m.faces),
        (float(radius), float(height)),
        np.array([centre[0], centre[1], bottom], float),
    )


def from_mesh(source) -> Container:
    """Any watertight mesh (an STL file or a trimesh) as the container's inner volume.

    Parameters
    ----------
    source : path-like or trimesh.Trimesh
        A watertight mesh.

    Returns
    -------
    Container
    """
    from .bodies import load_mesh

    m = load_mesh(source)
    lo, hi = m.bounds
    return Container("mesh", np.asarray(m.vertices, float), np.asarray(m.faces), tuple(hi - lo), lo.copy())
