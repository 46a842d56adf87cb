"""Smoothing of seam steps: volume-preserving blurs of the grains seams cut, notches filled."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

__all__ = ["fill_notches", "blur_order", "smooth_seams"]

#: `smooth_seams`: voxels within this distance of a seam may change
#: (docs/benchmarks.md, "The measurements behind the constants")
SMOOTH_REACH = 2.0


def signed_distance(solid: np.ndarray) -> np.ndarray:
    """Signed distance (voxels) to the solid's surface: negative inside, +-0.5 on the boundary voxels."""
    inside = ndi.distance_transform_edt(solid)
    outside = ndi.distance_transform_edt(~solid)
    return np.where(solid, 0.5 - inside, outside - 0.5)


def blend_ramp(take: np.ndarray, width: float) -> np.ndarray:
    """Weight of the new content: 0 far on the old side of the cut, 1 far on the new side, a linear
    ramp ``width`` voxels wide across it."""
    d_new = ndi.distance_transform_edt(take)  # inside the new side: distance to the old side
    d_old = ndi.distance_transform_edt(~take)
    signed = np.where(take, d_new - 0.5, 0.5 - d_old)
    return np.clip(0.5 + signed / (2.0 * width), 0.0, 1.0)


def fill_notches(labels, mask, porosity: float, *, layers: int = 2, sigma: float = 1.5) -> int:
    """Grow the grains into the void until the pack inside ``mask`` has ``porosity``: in at most ``layers``
    layers, the void voxels face-adjacent to a grain with the most solid around them (the solid phase blurred
    by a Gaussian of ``sigma`` voxels) first: the notches a seam leaves where two patterns' surfaces miss, and
    crevices. Each filled voxel joins the grain it shares most faces with (the smallest label on a tie), so a
    grain stays one piece; grains never lose a voxel. ``labels`` is changed in place; returns the voxels filled.

    Parameters
    ----------
    labels : ndarray of int
        Changed in place.
    mask : ndarray of bool
        The container: where the pack is.
    porosity : float
        The porosity to reach.
    layers : int
        Layers of void voxels grown at most.
    sigma : float
        Gaussian of the enclosure measure, voxels.

    Returns
    -------
    int
        Voxels filled.
    """
    need = int(round((1.0 - porosity) * np.count_nonzero(mask))) - int(np.count_nonzero(labels))
    if need <= 0:
        return 0
    struct = ndi.generate_binary_structure(labels.ndim, 1)
    blurred = ndi.gaussian_filter((labels > 0).astype(np.float32), sigma).ravel()
    flat = labels.reshape(-1)
    got = 0
    for _ in range(int(layers)):
        solid = labels > 0
        idx = np.flatnonzero(mask & ~solid & ndi.binary_dilation(solid, struct))
        if got >= need or not idx.size:
            break
        take = idx[np.argsort(-blurred[idx], kind="stable")[: need - got]]
        coords = np.unravel_index(take, labels.shape)
        nb = []
        for ax in range(labels.ndim):
            for d in (-1, 1):
                c = list(coords)
                c[ax] = np.clip(c[ax] + d, 0, labels.shape[ax] - 1)
                nb.append(labels[tuple(c)])
        nb = np.stack(nb, axis=1)
        votes = ((nb[:, :, None] == nb[:, None, :]) & (nb[:, None, :] > 0)).sum(axis=1)
        key = votes.astype(np.int64) * (int(labels.max()) + 1) - nb  # most faces, then the smallest label
        key[nb == 0] = np.iinfo(np.int64).min
        flat[take] = nb[np.arange(take.size), np.argmax(key, axis=1)]
        got += int(take.size)
    return got


def blur_order(voxels: np.ndarray, candidates: np.ndarray, sigma: float, *, floor: float | None = None) -> np.ndarray:
    """Flat indices of the ``candidates`` (a boolean array of ``voxels``' shape), the highest first by the
    indicator of ``voxels`` blurred by a Gaussian of ``sigma`` voxels (zero outside the array); a stable sort,
    so the same input gives the same order. ``floor``: only the candidates blurred above it. The rule by which
    `smooth_seams` moves a grain's voxels and `grainforge.refine.regrow` grows a placed grain back.

    Parameters
    ----------
    voxels, candidates : ndarray of bool
        The solid, and the voxels to order.
    sigma : float
        The Gaussian's width, voxels.
    floor : float, optional
        Candidates blurred below it are left out.

    Returns
    -------
    ndarray of int
    """
    blurred = ndi.gaussian_filter(voxels.astype(np.float32), sigma, mode="constant").ravel()
    cand = np.flatnonzero(candidates)
    if floor is not None:
        cand = cand[blurred[cand] > floor]
    return cand[np.argsort(-blurred[cand], kind="stable")]


def smooth_seams(labels, mask, seam, grains, *, sigma: float = 1.5, reach: float = SMOOTH_REACH, fixed=None) -> int:
    """Smooth the steps and notches a seam leaves on ``grains``, each keeping its voxel count.

    For each grain (in the order given), only its voxels and the void within ``reach`` voxels of a seam
    (``seam > 0``) may change: the grain's share there is moved to the voxels of that
    zone, among its own and the void's inside ``mask``, where its indicator blurred by a Gaussian of ``sigma``
    voxels is highest (a stable sort: the same input, the same output). That is one volume-preserving step of
    mean-curvature flow: material moves from a seam's ridges into its notches. Neighbouring grains never lose
    or gain a voxel, the grain's voxels away from seams stay, voxels where ``fixed`` is True (hard data) stay,
    and a grain the step would break into pieces is left as it was. ``labels`` is changed in place; returns
    the number of grains smoothed.

    Parameters
    ----------
    labels : ndarray of int
        Changed in place.
    mask : ndarray of bool
        The container: where the pack is.
    seam : ndarray of float
        The seam cost map of the pack (where patches disagreed).
    grains : sequence of int
        The labels to smooth.
    sigma : float
        The Gaussian's width, voxels.
    reach : float
        Voxels within this distance of a seam may change.
    fixed : ndarray of bool, optional
        Voxels that keep their label (hard data).

    Returns
    -------
    int
        Grains smoothed.
    """
    if sigma <= 0 or not len(grains):
        return 0
    # the zone: within reach of a seam voxel (a dilation by the ball of that radius: the voxels a distance
    # transform would give, without its grid of floats)
    zone = seam > 0
    r = int(np.floor(reach))
    if r > 0:
        offsets = np.indices((2 * r + 1,) * labels.ndim) - r
        zone = ndi.binary_dilation(zone, structure=(offsets**2).sum(axis=0) <= float(reach) ** 2)
    zone &= mask
    if fixed is not None:
        zone &= ~fixed
    struct = ndi.generate_binary_structure(labels.ndim, 1)
    pad = int(np.ceil(3 * sigma)) + 1
    objs = ndi.find_objects(labels)
    done = 0
    for g in grains:
        sl = objs[g - 1] if g - 1 < len(objs) else None
        if sl is None:
            continue
        box = tuple(slice(max(s.start - pad, 0), min(s.stop + pad, n)) for s, n in zip(sl, labels.shape))
        sub = labels[box]
        own = sub == g
        free = zone[box] & ((sub == 0) | own)
        n = int(np.count_nonzero(own & free))
        if n == 0:
            continue
        new = own & ~free
        new.ravel()[blur_order(own, free, sigma)[:n]] = True
        if np.array_equal(new, own) or ndi.label(new, structure=struct)[1] != 1:
            continue
        sub[own & ~new] = 0
        sub[new] = g
        done += 1
    return done
