"""The study's cell: a cube of bodies cut from a settled pack's interior, and the box that holds them."""

from __future__ import annotations

import numpy as np

from ..bodies.sets import BodySet, bounding_radii
from ..errors import InputError

__all__ = ["interior_cube", "cut_cell", "cell_box", "MIN_BODIES"]

#: a study needs at least this many bodies in its cell (fewer are not a granular sample)
MIN_BODIES = 20


def _cube_fits(container, centre_xy, z0: float, side: float, top: float, margin: float) -> bool:
    """Whether the cube of ``side`` on ``z0`` about ``centre_xy`` lies inside the container shrunk by
    ``margin`` and below ``top`` (points on its faces, 5 a side)."""
    g = np.linspace(-0.5, 0.5, 5) * side
    a, b = np.meshgrid(g, g)
    a, b = a.ravel(), b.ravel()
    pts = []
    for z in np.linspace(z0, z0 + side, 5):
        pts.append(np.column_stack([centre_xy[0] + a, centre_xy[1] + b, np.full(a.size, z)]))
    return bool(np.all(container.contains(np.vstack(pts), margin=margin, top=top + margin)))


def interior_cube(bodies: BodySet, container, size="auto") -> tuple[np.ndarray, np.ndarray]:
    """The cube of a settled pack's interior a study cuts: one median grain diameter from the container's walls
    and floor and from the pack's top (the 95th percentile of the bodies' centroid heights).

    Parameters
    ----------
    bodies : BodySet
        The settled bodies (pack units).
    container : Container
        Their container.
    size : float or "auto"
        The cube's side in median grain diameters; "auto": the largest that fits.

    Returns
    -------
    lo, hi : ndarray (3,)
        The cube's corners, pack units.
    """
    d50 = float(np.median(2.0 * bodies.equivalent_radius))
    b = container.bounds
    centre = 0.5 * (b[0, :2] + b[1, :2])
    z0 = float(b[0, 2]) + d50
    top = float(np.percentile(bodies.centroid[:, 2], 95)) - d50
    hi_side = max(top - z0, 0.0)
    if hi_side <= 0 or not _cube_fits(container, centre, z0, 1e-9, top, d50):
        raise InputError(
            f"the settled pack has no interior to cut a study's cell from: its top ({top + d50:.4g}) is within two "
            f"grain diameters ({2 * d50:.4g}) of the floor; settle a taller pack"
        )
    lo_side = 0.0
    for _ in range(40):  # bisection on the side that still fits
        mid = 0.5 * (lo_side + hi_side)
        lo_side, hi_side = (mid, hi_side) if _cube_fits(container, centre, z0, mid, top, d50) else (lo_side, mid)
    side = lo_side
    if side < 2 * d50:
        raise InputError(
            f"the settled pack has no interior to cut a study's cell from: the largest cube one grain diameter from "
            f"its walls, floor and top is {side / d50:.2f} diameters across (at least 2 needed); settle a larger pack"
        )
    if size != "auto":
        want = float(size) * d50
        if want > side * (1 + 1e-9):
            raise InputError(
                f"[study] size = {size} grain diameters ({want:.4g}) does not fit the settled pack's interior: the "
                f"largest cube is {side / d50:.2f} diameters; give a smaller size or size = 'auto'"
            )
        side = want
    lo = np.array([centre[0] - 0.5 * side, centre[1] - 0.5 * side, z0])
    return lo, lo + side


def cut_cell(bodies: BodySet, lo, hi) -> BodySet:
    """The bodies whose centroids lie inside the box ``lo``-``hi``.

    Parameters
    ----------
    bodies : BodySet
        The settled bodies.
    lo, hi : array-like (3,)
        The box's corners.

    Returns
    -------
    BodySet
        The bodies inside, in their order.
    """
    c = bodies.centroid
    keep = np.flatnonzero(np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1))
    if keep.size < MIN_BODIES:
        raise InputError(
            f"the study's cell holds {keep.size} bodies, fewer than {MIN_BODIES}: a larger cell (size) or a larger "
            f"pack is needed"
        )
    return BodySet.from_bodies([bodies[int(i)] for i in keep], spacing=bodies.spacing, meta=dict(bodies.meta))


def cell_box(bodies: BodySet) -> tuple[np.ndarray, np.ndarray]:
    """The tightest box that holds every member sphere of ``bodies``: the cell walls' inner faces at the start.

    Parameters
    ----------
    bodies : BodySet
        The cell's bodies.

    Returns
    -------
    lo, hi : ndarray (3,)
    """
    if len(bodies) == 0:
        raise InputError("a study needs bodies; got none")
    lo = (bodies.centers - bodies.radii[:, None]).min(axis=0)
    hi = (bodies.centers + bodies.radii[:, None]).max(axis=0)
    reach = float(bounding_radii(bodies).max())
    if np.any(hi - lo <= 0) or not np.all(np.isfinite([lo, hi])) or reach <= 0:
        raise InputError("the study's bodies have no extent (degenerate spheres)")
    return lo, hi
