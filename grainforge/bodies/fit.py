"""A clump fitted to a grain by L-BFGS on the union of its spheres (`optimise_clump`), on a fine grid."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from ..io.images import check_spacing
from .clumps import Clump, covered_voxels
from .mass import check_mask

__all__ = ["optimise_clump"]

#: L-BFGS-B iterations per round of `optimise_clump` on every clump `build_bodies` and `body_from_mesh` make
FIT_ITERATIONS = 50

#: `body_from_mesh`: voxels across the equivalent diameter of the grid the greedy cover runs on
#: (the optimisation that follows runs on ``resolution``)
GREEDY_RESOLUTION = 20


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
        Voxel size per axis (z, y, x).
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

    from ..kernels import near_spheres, union_loss
    from ..parallel import one_blas_thread

    m = check_mask(mask)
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
        return np.count_nonzero(covered_voxels(pad.shape, sp, cl.centers - np.asarray(origin) + 3 * sp, cl.radii) ^ pad)

    return fitted if wrong(fitted) <= wrong(c) else c


def fine_grid(mesh, pitch, shift):
    """(mask, origin): the mesh's inside at the centres of a grid of ``pitch`` over its bounds (two voxels
    of margin), the grid moved by ``shift`` voxels."""
    from ..mesh import rasterize

    lo = np.asarray(mesh.bounds[0], float) - (2.0 + shift) * pitch
    shape = np.ceil((np.asarray(mesh.bounds[1], float) - lo) / pitch + 2).astype(int)
    return rasterize(np.asarray(mesh.vertices, float) - lo, mesh.faces, shape, spacing=(pitch,) * 3), lo
