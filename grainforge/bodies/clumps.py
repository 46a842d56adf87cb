"""Multi-sphere clumps of a grain: the greedy cover (`clump`), its errors against the voxels (`clump_errors`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError
from ..io.images import check_spacing
from .mass import MassProperties, check_clump_options, check_mask, mass_properties

__all__ = ["Clump", "clump", "distinct_members", "ClumpErrors", "clump_errors"]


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


def covered_voxels(shape, spacing, centers, radii, offset=0.0) -> np.ndarray:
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
        The grain's voxels.
    spacing : float or sequence of 3 float
        Voxel size per axis (z, y, x).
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

    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    if int(spheres) < 1:
        raise InputError(f"a clump needs at least 1 sphere, got {spheres!r}")
    floor = min(2, int(spheres))
    if precision is not None and not (0 < precision <= 1):
        raise InputError(f"precision must be in (0, 1], got {precision!r}")
    check_clump_options(min_radius=min_radius)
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


def distinct_members(body: Clump, mask, *, spacing=None) -> Clump:
    """The clump without the members that lie inside another (a copy of one, or one pushed onto it by the fit's
    bounds): they add nothing to its shape, and LAMMPS' ``fix rigid/small`` cannot build a body from atoms at one
    place. A clump left with one sphere gets a second of its radius at the grain's voxel farthest from it (every deck
    takes at least two).

    Parameters
    ----------
    body : Clump
        The clump, in the mask's frame.
    mask : ndarray of bool, 3D
        The grain's voxels.
    spacing : float or sequence of 3 float, optional
        Voxel size per axis.

    Returns
    -------
    Clump
    """
    sp = np.asarray(check_spacing(spacing, 3))
    c, r = np.asarray(body.centers, float), np.asarray(body.radii, float)
    tol = 1e-9 * float(sp.min())
    keep = []
    for i in np.argsort(-r, kind="stable"):  # the larger first: a smaller one inside it goes
        if all(np.linalg.norm(c[i] - c[j]) + r[i] > r[j] + tol for j in keep):
            keep.append(int(i))
    keep.sort()
    c, r = c[keep], r[keep]
    if len(keep) == 1:  # a second of the same radius (the clump's smallest stays), at the voxel farthest from it
        pts = np.argwhere(check_mask(mask)) * sp
        p2 = pts[int(np.argmax(np.linalg.norm(pts - c[0], axis=1)))]
        if np.linalg.norm(p2 - c[0]) <= tol:  # one voxel: beside it
            p2 = c[0] + np.array([0.0, 0.0, 0.5 * r[0]])
        c, r = np.vstack([c, p2]), np.append(r, r[0])
    return Clump(centers=c, radii=r, mass=body.mass)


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
        Voxel size per axis (z, y, x).

    Returns
    -------
    ClumpErrors
    """
    from scipy.spatial import cKDTree

    m = check_mask(mask)
    sp = np.asarray(check_spacing(spacing, 3))
    pad = int(np.ceil(max(0.0, (body.radii.max()) / sp.min()))) // 2 + 2
    mp_ = np.pad(m, pad)
    shift = pad * sp
    cov = covered_voxels(mp_.shape, sp, body.centers + shift, body.radii)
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
