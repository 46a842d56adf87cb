"""A grain's spherical mesh (`fit_sphere_mesh`) and its evolution toward target descriptors (`evolve`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi

from .. import mesh
from ..errors import InputError

__all__ = ["fit_sphere_mesh", "Evolution", "evolve"]

SHAPE_TARGETS = ("sphericity", "elongation", "flatness")


# ----------------------------------------------------------------------------------------------
# meshes
# ----------------------------------------------------------------------------------------------
def _fit_steps_numpy(v, topo, phi, sp, clip, smooth, steps, share, stop):
    """The fit's level-set steps in numpy: the reference `_fit_steps` (compiled) is tested against."""
    w = topo.umbrella
    for _ in range(steps):
        n, _ = mesh.vertex_normals(v, topo)
        d = ndi.map_coordinates(phi, (v / sp).T, order=1, mode="nearest")
        step = -np.clip(d, *clip)[:, None] * n + smooth * (w @ v - v)
        v = v + mesh.bounded_step(step, v, topo, share=share)
        if np.abs(d).mean() < stop:
            break
    return v


def _fit_steps(v, topo, phi, sp, clip, smooth, steps, share, stop):
    """`_fit_steps_numpy` in one compiled loop (`grainforge.kernels.sphere_fit`)."""
    from ..kernels import sphere_fit

    v = np.array(v, np.float64, order="C")
    arrays = topo.__dict__.get("_fit_arrays")
    if arrays is None:
        inc, w = topo.incidence.tocsr(), topo.umbrella.tocsr()
        arrays = topo._fit_arrays = (
            np.ascontiguousarray(topo.faces, np.int64),
            np.ascontiguousarray(topo.edges, np.int64),
            (inc.indptr.astype(np.int64), inc.indices.astype(np.int64)),
            (w.indptr.astype(np.int64), w.indices.astype(np.int64), np.asarray(w.data, np.float64)),
        )
    rule = (float(clip[0]), float(clip[1]), float(smooth), int(steps), float(share), float(stop))
    sphere_fit()(v, *arrays, np.ascontiguousarray(phi, np.float64), np.asarray(sp, np.float64), rule)
    return v


def fit_sphere_mesh(
    mask,
    *,
    spacing=(1.0, 1.0, 1.0),
    subdivisions: int = 3,
    steps: int = 60,
    smooth: float = 0.2,
    start: str = "outside",
    numpy_steps: bool = False,
) -> tuple[np.ndarray, np.ndarray, float]:
    """An icosphere fitted onto the grain ``mask`` (bool, (z, y, x)) by level-set steps: shrunk from its
    bounding sphere (``start='outside'``) or blown up from its deepest point (``'inside'``). Coordinates in
    physical units relative to the mask's corner. Returns (vertices, faces, mean |phi| at the vertices, voxels).
    ``numpy_steps`` takes the steps in numpy instead of the compiled loop (the same steps; for tests).

    Parameters
    ----------
    mask : ndarray of bool, 3D
        The grain's voxels.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    subdivisions : int
        Of the icosphere.
    steps : int
        Level-set steps.
    smooth : float
        Umbrella-Laplacian rate.
    start : {"outside", "inside"}
        Shrink from the bounding sphere, or blow up from the deepest point.
    numpy_steps : bool
        The steps in numpy instead of the compiled loop (the same steps; for tests).

    Returns
    -------
    vertices : ndarray, (V, 3)
    faces : ndarray of int, (F, 3)
    residual : float
        Mean |phi| at the vertices, voxels.
    """
    if start not in ("outside", "inside"):
        raise ValueError(f"start must be 'outside' or 'inside', got {start!r}")

    sp = np.asarray(spacing, float)
    m = np.pad(np.asarray(mask, bool), 2)
    if not m.any():
        raise InputError("fit_sphere_mesh: the grain mask is empty")
    inner = ndi.distance_transform_edt(m, sampling=sp)
    phi = ndi.distance_transform_edt(~m, sampling=sp) - inner
    if start == "outside":
        idx = np.argwhere(m) * sp
        centre = idx.mean(0)
        radius = float(np.linalg.norm(idx - centre, axis=1).max()) + 2 * sp.max()
        clip = (-0.5 * sp.min(), 2 * sp.max())  # phi > 0 outside: move in fast, back out slowly
    else:
        centre = np.asarray(np.unravel_index(np.argmax(inner), m.shape), float) * sp
        radius = 0.7 * float(inner.max())
        clip = (-2 * sp.max(), 0.5 * sp.min())
    ico_v, ico_f = mesh.icosphere(subdivisions)
    v = centre + radius * ico_v
    f = mesh.oriented(v, ico_f)
    topo = mesh.topology(len(v), f)

    def sample(p):
        return ndi.map_coordinates(phi, (p / sp).T, order=1, mode="nearest")

    fit = _fit_steps_numpy if numpy_steps else _fit_steps
    v = fit(v, topo, phi, sp, clip, smooth, int(steps), 0.45, 0.15 * sp.min())
    resid = float(np.abs(sample(v)).mean() / sp.min())
    # the smoothing shrinks thin arms a little: offset the surface along its normals to the grain's volume
    target = float(np.asarray(mask, bool).sum() * sp.prod())
    n, _ = mesh.vertex_normals(v, topo)
    lo, hi = -1.0 * sp.min(), 2.0 * sp.max()
    volume_at = mesh.offset_volume(v, n, f)
    for _ in range(20):
        mid = (lo + hi) / 2
        vol = volume_at(mid)
        if not vol > 0 or vol > target:  # an inverted surface counts as too much, as a too large one
            hi = mid
        else:
            lo = mid
    v = v + lo * n
    return v - 2 * sp, f, resid


@dataclass
class Evolution:
    verts: np.ndarray
    steps: int
    converged: bool
    refused: int
    max_volume_drift: float
    history: list = field(default_factory=list)


def evolve(verts, faces, target: dict, *, tol: float = 0.03, max_steps: int = 300, rate: float = 0.3) -> Evolution:
    """Move the mesh toward ``target`` (sphericity, elongation, flatness; volume) within ``tol`` (see the
    module). ``rate`` is the Laplacian / blending rate and the affine step's exponent, halved on a refused step.

    Parameters
    ----------
    verts : ndarray, (V, 3)
        Vertex coordinates.
    faces : ndarray of int, (F, 3)
        Triangles, as indices into the vertices.
    target : dict
        ``volume``, ``sphericity``, ``elongation``, ``flatness``.
    tol : float
        Done when sphericity, elongation and flatness are this close to the target's.
    max_steps : int
        Evolution steps at most.
    rate : float
        The step size, over the shortest edge.

    Returns
    -------
    Evolution
    """
    from ..kernels import bounded_flip

    v = np.array(verts, float)
    f = np.ascontiguousarray(faces, np.int64)
    topo = mesh.topology(len(v), f)
    w = topo.umbrella
    rough = v.copy()  # the fitted surface, carried by the same affine maps: where roughness comes back from
    vol_t = float(target["volume"])
    refused, drift, hist = 0, 0.0, []
    r = float(rate)
    for step in range(int(max_steps)):
        d = mesh.descriptors(v, f, convexity=False, axes=True)  # convexity is no target: no hull per step
        hist.append({k: d[k] for k in ("sphericity", "elongation", "flatness", "volume")})
        if not all(np.isfinite(d[k]) and d[k] > 0 for k in ("volume",) + SHAPE_TARGETS):
            break  # a degenerate mesh (a sheet, a needle of zero width): stop, not converged
        err = {k: target[k] - d[k] for k in SHAPE_TARGETS}
        if all(abs(e) <= tol for e in err.values()):
            return Evolution(v, step, True, refused, drift, hist)
        c, axes = d["centre"], d["axes"]
        # axis scales: long axis 1, middle elong_t / elong, short (elong_t flat_t) / (elong flat); volume kept
        s = np.array(
            [
                1.0,
                target["elongation"] / d["elongation"],
                target["elongation"] * target["flatness"] / (d["elongation"] * d["flatness"]),
            ]
        )
        s = (s / np.cbrt(s.prod())) ** r
        aff = axes @ np.diag(s) @ axes.T
        new = c + (v - c) @ aff.T
        rough = c + (rough - c) @ aff.T
        if err["sphericity"] > tol:
            new = new + r * (w @ new - new)
        elif err["sphericity"] < -tol:
            new = new + r * (rough - new)
        # the step capped as `grainforge.mesh.bounded_step`; refused when a face turns over (normal by over 90 degrees)
        cand, flipped = bounded_flip()(v, np.ascontiguousarray(new), topo.edges, f, 0.5)
        if flipped:  # a face turned over: refuse, go slower
            refused += 1
            r *= 0.5
            if r < 1e-3:
                break
            continue
        vol = abs(mesh.volume(cand, f))
        drift = max(drift, abs(vol / d["volume"] - 1))
        cc = cand.mean(0)
        v = cc + (cand - cc) * np.cbrt(vol_t / vol)
    d = mesh.descriptors(v, f)
    ok = all(np.isfinite(d[k]) and abs(target[k] - d[k]) <= tol for k in SHAPE_TARGETS)
    return Evolution(v, len(hist), ok, refused, drift, hist)
