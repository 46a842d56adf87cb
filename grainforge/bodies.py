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

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError
from .io.images import check_spacing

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
        return (f"MassProperties(volume={self.volume:.6g}, centroid={np.round(self.centroid, 6).tolist()}, "
                f"principal={np.round(self.principal, 6).tolist()})")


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
        return (f"Clump(spheres={self.n_spheres}, r=[{self.radii.min():.4g}, {self.radii.max():.4g}], "
                f"rmin/req={self.rmin_over_req:.3f})")


def _covered(shape, spacing, centers, radii, offset=0.0) -> np.ndarray:
    """Voxels whose centres lie strictly inside at least one sphere (radius + offset)."""
    from scipy.spatial import cKDTree

    grid = np.stack(np.meshgrid(*[np.arange(s) * h for s, h in zip(shape, spacing)], indexing="ij"), -1)
    pts = grid.reshape(-1, 3)
    out = np.zeros(len(pts), bool)
    tree = cKDTree(pts)
    for c, r in zip(centers, radii):
        idx = tree.query_ball_point(c, r + offset - 1e-9)  # open ball, as the greedy counts it
        out[idx] = True
    return out.reshape(shape)


def clump(mask, *, spacing=None, spheres: int = 20, precision: float | None = None,
          min_radius: float = 0.3, max_candidates: int = 2000) -> Clump:
    """A multi-sphere clump of a voxel grain.

    Parameters
    ----------
    mask : ndarray of bool, 3D
    spacing : float or sequence of 3 float
    spheres : int
        Number of member spheres (at least 2: LIGGGHTS templates need 2, and 1 would be a sphere).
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
    if int(spheres) < 2:
        raise InputError(f"a clump needs at least 2 spheres, got {spheres!r}")
    if precision is not None and not (0 < precision <= 1):
        raise InputError(f"precision must be in (0, 1], got {precision!r}")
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
        cols = np.fromiter((j for l in lists for j in l), int, count=len(rows))
        return sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(c_pts), len(points)))

    a_in, a_out = incidence(in_pts), incidence(out_pts)
    a_in_c, a_out_c = a_in.tocsc(), a_out.tocsc()
    u_in, u_out = np.ones(len(in_pts)), np.ones(len(out_pts))
    gains = np.asarray(a_in.sum(axis=1)).ravel() - np.asarray(a_out.sum(axis=1)).ravel()
    chosen: list[int] = []
    n_vox = len(in_pts)
    while len(chosen) < int(spheres):
        i = int(np.argmax(gains))
        if gains[i] <= 0 and len(chosen) >= 2:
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
        if precision is not None and len(chosen) >= 2:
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
    stick out). Inertia error: relative Frobenius error of the clump union's inertia tensor."""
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
    inertia_err = (np.linalg.norm(union_mp.inertia - body.mass.inertia) / np.linalg.norm(body.mass.inertia)
                   if union_mp else 1.0)
    # an engine that takes the clump's centre of mass from its spheres puts it here, not at the grain's
    offset = np.linalg.norm(union_mp.centroid - shift - body.mass.centroid) if union_mp else np.inf
    surf_g = np.argwhere(mp_ & ~ndi.binary_erosion(mp_)) * sp
    surf_c = np.argwhere(cov & ~ndi.binary_erosion(cov)) * sp if n_c else surf_g[:1] * np.inf
    h = max(cKDTree(surf_c).query(surf_g)[0].max(), cKDTree(surf_g).query(surf_c)[0].max())
    return ClumpErrors(precision=float(precision), dice=float(dice), volume_error=float(vol_err),
                       inertia_error=float(inertia_err), hausdorff_over_deq=float(h / (2 * body.mass.equivalent_radius)),
                       centroid_offset_over_deq=float(offset / (2 * body.mass.equivalent_radius)),
                       spheres=body.n_spheres, rmin_over_req=body.rmin_over_req)
