"""The settled pack as a DEM user measures it: voxels, porosity of the interior and of the wall zone, the
wall profile, contacts and fabric, beside the generated pack's (`settle_pack`, `measure_settled`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bodies import bounding_radii, moved
from ..geometry import quat_to_matrix
from .run import SettleResult, settle
from .start import build_poses

__all__ = [
    "SettledPack",
    "settle_pack",
    "measure_settled",
    "voxelize",
    "settled_porosity",
    "zones",
    "zone_porosity",
    "interior_pores",
    "wall_profile",
    "contact_fabric",
    "touching_bodies",
    "grain_contacts",
]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# the settled pack as voxels, and its porosity
# ----------------------------------------------------------------------------------------------
def voxelize(labels, spacing, bodies, poses, container, *, top: float | None = None) -> np.ndarray:
    """The settled pack as a label image (z, y, x) on the container's box, voxel i centred at
    ``lower corner + (i + 0.5) * spacing``: each grain's own voxels (from ``labels``, the image its bodies
    were built from) moved to its pose by nearest-neighbour sampling. Label k + 1 is body k.
    ``top`` (default: the highest grain's top) bounds the grid from above.

    Parameters
    ----------
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    bodies : BodySet
        As built.
    poses : ndarray, (n, 7)
        Poses (x, y, z, qw, qx, qy, qz) of the bodies, pack units.
    container : Container
        The container.
    top : float, optional
        Height the box reaches (default: the container's).

    Returns
    -------
    ndarray of int32, (z, y, x)
    """
    from scipy import ndimage as ndi

    lab = np.asarray(labels)
    sp = np.broadcast_to(np.asarray(spacing, float), (3,))  # (z, y, x)
    sp_xyz = sp[::-1]
    rb = bounding_radii(bodies)
    lo = container.bounds[0].copy()
    hi = container.bounds[1].copy()
    hi[2] = float(top) if top is not None else max(hi[2], float((poses[:, 2] + rb).max()))
    n = np.maximum(np.ceil((hi - lo) / sp_xyz).astype(int), 1)  # (x, y, z) counts
    out = np.zeros(tuple(n[::-1]), np.int32)
    objects = ndi.find_objects(lab)
    for i in range(len(bodies)):
        sl = objects[int(bodies.labels[i]) - 1]
        if sl is None:
            continue
        # padded by one empty voxel: a sample point less than half a voxel outside the grain's box still
        # rounds onto its face voxels (map_coordinates' constant mode drops points outside the array)
        crop = np.pad(lab[sl] == bodies.labels[i], 1)
        start = (np.array([s.start for s in sl]) - 1) * sp  # physical (z, y, x) of crop[0, 0, 0]
        rot = quat_to_matrix(poses[i, 3:])
        t = poses[i, :3]
        pts = (np.argwhere(crop) * sp + start)[:, ::-1]  # the grain's voxel centres, (x, y, z)
        reach = float(np.linalg.norm(pts - bodies.centroid[i], axis=1).max() + np.linalg.norm(sp) / 2)
        a = np.maximum(np.floor((t - reach - lo) / sp_xyz).astype(int), 0)
        b = np.minimum(np.ceil((t + reach - lo) / sp_xyz).astype(int) + 1, n)
        if np.any(b <= a):
            continue
        gx, gy, gz = (lo[k] + (np.arange(a[k], b[k]) + 0.5) * sp_xyz[k] for k in range(3))
        X, Y, Z = np.meshgrid(gx, gy, gz, indexing="ij")
        p = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
        orig = (p - t) @ rot + bodies.centroid[i]  # R^T (p - t) + c, written row-wise
        idx = (orig[:, ::-1] - start) / sp
        hit = ndi.map_coordinates(crop, idx.T, order=0, mode="constant", cval=0).astype(bool)
        if not hit.any():
            continue
        hx, hy, hz = (np.arange(a[k], b[k]) for k in range(3))
        px, py, pz = np.meshgrid(hx, hy, hz, indexing="ij")  # the points' own indices, same order
        zi, yi, xi = pz.ravel()[hit], py.ravel()[hit], px.ravel()[hit]
        free = out[zi, yi, xi] == 0
        out[zi[free], yi[free], xi[free]] = i + 1
    return out


def settled_porosity(voxels, container, spacing, *, below: float) -> float:
    """1 - solid / container volume, counted in the container's voxels below height ``below``
    (measured from the floor): a cell's porosity, wall effects included.

    Parameters
    ----------
    voxels : ndarray of int, (z, y, x)
        `voxelize`'s image.
    container : Container
        The container.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    below : float
        Height above the floor, length units.

    Returns
    -------
    float
    """
    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    mask = container.voxel_mask(sp)
    nz = min(mask.shape[0], voxels.shape[0], max(1, int(below / sp[0])))
    m = mask[:nz]
    v = voxels[:nz, : m.shape[1], : m.shape[2]] > 0
    return float(1.0 - np.count_nonzero(v & m) / max(1, np.count_nonzero(m)))


# ----------------------------------------------------------------------------------------------
# what the DEM user gets: zones, contacts, fabric
# ----------------------------------------------------------------------------------------------
def zones(mask, spacing, d_eq: float, z_range) -> dict:
    """The interior and the wall zone of a pack in a prismatic container, between two heights.

    Parameters
    ----------
    mask : ndarray of bool, (z, y, x)
        The container's voxels.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    d_eq : float
        The grains' mean equivalent diameter: the wall zone's thickness.
    z_range : (float, float)
        Heights above the floor (length units) the zones span.

    Returns
    -------
    dict
        ``interior`` and ``wall`` (boolean arrays of ``mask``'s shape), ``distance`` (each voxel's distance
        from the side wall, length units) and ``z`` (the slice of rows between the heights).
    """
    from scipy import ndimage as ndi

    from ..flow import inscribed_box

    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    nz = mask.shape[0]
    z0 = int(np.clip(np.ceil(z_range[0] / sp[0] - 0.5), 0, nz))
    z1 = int(np.clip(np.floor(z_range[1] / sp[0] - 0.5) + 1, z0, nz))
    section = mask[min(max((z0 + z1) // 2, 0), nz - 1)]
    dist2 = ndi.distance_transform_edt(np.pad(section, 1), sampling=sp[1:])[1:-1, 1:-1]
    distance = np.broadcast_to(dist2, mask.shape)
    rows = np.zeros(mask.shape, bool)
    rows[z0:z1] = True
    inner = np.zeros(section.shape, bool)
    if section.any():
        inner[inscribed_box(section)] = True
    return {
        "interior": rows & inner[None] & mask,
        "wall": rows & mask & (distance < d_eq),
        "distance": distance,
        "z": slice(z0, z1),
    }


def zone_porosity(solid, zone) -> float:
    """Void fraction of ``solid`` in the voxels of ``zone`` (NaN for an empty zone).

    Parameters
    ----------
    solid, zone : ndarray of bool, the same shape
        The solid, and the voxels measured.

    Returns
    -------
    float
    """
    n = np.count_nonzero(zone)
    return float(1.0 - np.count_nonzero(solid & zone) / n) if n else float("nan")


def wall_profile(solid, mask, distance, z: slice, d_eq: float, *, bins: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Porosity against distance from the side wall, in bins of ``bins`` d_eq, between the rows ``z``.

    Parameters
    ----------
    solid, mask : ndarray of bool, (z, y, x)
        The solid, and the container's inside.
    distance : ndarray of float
        Each voxel's distance from the wall (`zones`).
    z : slice
        The rows measured (away from the floor and the top).
    d_eq : float
        The mean equivalent diameter, the distance's unit.
    bins : float
        The bins' width, over d_eq.

    Returns
    -------
    centres : ndarray
        Bin centres, over d_eq.
    porosity : ndarray
        Void fraction per bin (NaN where a bin holds no voxel).
    """
    m = mask[z]
    d = (distance[z][m] / d_eq / bins).astype(int)
    s = solid[z][m]
    n = np.bincount(d)
    filled = np.bincount(d, weights=s.astype(float), minlength=n.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        por = 1.0 - filled / n
    return (np.arange(n.size) + 0.5) * bins, np.where(n > 0, por, np.nan)


def contact_fabric(pairs, centroids, members) -> tuple[float, float]:
    """Mean coordination number and fabric anisotropy of the bodies in ``members``.

    The fabric tensor F = <n n> over the contacts of those bodies, n the unit branch vector (centroid to
    centroid); the anisotropy is sqrt(3/2 F':F'), F' = F - I/3: 0 for contacts in every direction alike,
    1 for contacts all along one line.

    Parameters
    ----------
    pairs : ndarray of int, (k, 2)
        Body index pairs in contact.
    centroids : ndarray, (n, 3)
        The bodies' centroids.
    members : ndarray of bool, (n,)
        The bodies counted (those of the interior).

    Returns
    -------
    coordination : float
        Contacts per counted body (each contact with any body).
    anisotropy : float
    """
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    members = np.asarray(members, bool)
    if not members.any():
        return float("nan"), float("nan")
    counts = np.bincount(pairs.ravel(), minlength=len(members)) if len(pairs) else np.zeros(len(members))
    z = float(counts[members].mean())
    use = pairs[members[pairs[:, 0]] | members[pairs[:, 1]]] if len(pairs) else pairs
    if not len(use):
        return z, float("nan")
    n = centroids[use[:, 1]] - centroids[use[:, 0]]
    n = n / np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
    f = n.T @ n / len(n)
    dev = f - np.eye(3) * np.trace(f) / 3
    return z, float(np.sqrt(1.5 * np.sum(dev * dev)))


def touching_bodies(bodies) -> np.ndarray:
    """Body pairs whose member spheres (or level sets) overlap (a contact in the engines), as (k, 2) indices.

    Parameters
    ----------
    bodies : BodySet
        At their poses.

    Returns
    -------
    ndarray of int, (k, 2)
    """
    return _touching(bodies)[0]


def _touching(bodies) -> tuple[np.ndarray, float]:
    """`touching_bodies` and the deepest penetration over the smaller d_eq, from one pass of the broad phase
    (level-set bodies: their own distance, as `grainforge.check.check` measures them)."""
    from ..check import check, sphere_pairs

    if bodies.has_level_sets:
        c = check(bodies)
        return np.unique(np.sort(c.pairs, axis=1), axis=0).reshape(-1, 2), c.max_penetration_over_deq

    i, j, depth = sphere_pairs(bodies.centers, bodies.radii, bodies.sphere_body)
    if not len(i):
        return np.zeros((0, 2), int), 0.0
    sb = bodies.sphere_body
    deq = 2.0 * bodies.equivalent_radius
    deepest = float(np.max(depth / np.minimum(deq[sb[i]], deq[sb[j]])))
    return np.unique(np.sort(np.column_stack([sb[i], sb[j]]), axis=1), axis=0), deepest


def grain_contacts(labels, body_labels) -> np.ndarray:
    """Body pairs whose grains share a voxel face in ``labels`` (the generated pack's contacts).

    Parameters
    ----------
    labels : ndarray of int
        Grain labels, 0 for void.
    body_labels : ndarray of int
        The label of each body.

    Returns
    -------
    ndarray of int, (k, 2)
    """
    from ..generate import contacts

    pairs, _ = contacts(np.asarray(labels))
    index = np.full(int(max(np.max(labels), np.max(body_labels))) + 1, -1)
    index[np.asarray(body_labels)] = np.arange(len(body_labels))
    p = index[pairs] if len(pairs) else np.zeros((0, 2), int)
    return p[(p >= 0).all(axis=1)] if len(p) else p


@dataclass
class SettledPack:
    """The settle stage's result: the engine's run, the bodies at rest, the pack as voxels and what a DEM
    user measures on it beside the pack it started from (`settle_pack`)."""

    result: SettleResult
    bodies: object
    container: object
    voxels: np.ndarray
    spacing: tuple
    measures: dict
    profile: dict

    def summary(self) -> dict:
        """The run's summary (`SettleResult.summary`) and the measures."""
        return {**self.result.summary(), **self.measures}

    def save(self, folder) -> None:
        """Write ``settled.npz``, ``yade_settled/``, ``container.npz``, ``settled_labels.tif``, ``settle.log``,
        ``history.json`` and ``wall_profile.csv`` into ``folder``.

        Parameters
        ----------
        folder : path-like
            The folder written (replaced only when the new one is complete).
        """
        import shutil

        from ..io import dem
        from ..io.atomic import write_csv, write_json
        from ..io.images import write_tiff
        from ..io.stl import write_stl

        folder = Path(folder)
        self.bodies.save(folder / "settled.npz")
        dem.write_yade_clumps(folder / "yade_settled" / "clumps.txt", self.bodies)  # what a YADE script loads
        dem.write_body_table(folder / "yade_settled" / "bodies.csv", self.bodies)
        write_stl(folder / "yade_settled" / "container.stl", *self.container.walls())
        c = self.container
        np.savez(
            folder / "container.npz",
            kind=c.kind,
            vertices=c.vertices,
            faces=c.faces,
            size=np.asarray(c.size, float),
            origin=c.origin,
        )
        write_tiff(folder / "settled_labels.tif", self.voxels, spacing=self.spacing)
        shutil.copyfile(self.result.log, folder / "settle.log")
        write_json(folder / "history.json", self.result.history)
        write_csv(folder / "wall_profile.csv", self.profile)


def settle_pack(bodies, container, labels, spacing, *, scan=None, tolerance: float = 0.01, **options) -> SettledPack:
    """Settle ``bodies`` (`settle`) and measure the pack at rest against the one it was built from.

    Parameters
    ----------
    bodies : BodySet
        Built from ``labels``.
    container : Container
        The container.
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from (a generated pack, or the scan).
    spacing : sequence of 3 float
        Its voxel size.
    scan : Sample, optional
        The scan, for the interior's S2 error.
    tolerance : float
        The check's tolerance (a warning when the settled pack's deepest overlap exceeds it).
    **options
        Keywords of `settle` (``workdir``, ``engine``, ``start``, ...).

    Returns
    -------
    SettledPack
        Measures: ``porosity`` (the cell's, below ``porosity_below``), ``porosity_interior`` and
        ``porosity_wall`` (`zones`), ``porosity_interior_generated`` and ``porosity_wall_generated`` (the
        same on ``labels``), ``s2_max_abs_error`` (interior against the scan), ``coordination`` and
        ``fabric_anisotropy`` (`contact_fabric`) with their ``_generated`` values (the grains' voxel
        contacts), ``final_penetration_over_deq``, ``displacement_median_over_deq`` and
        ``displacement_p95_over_deq`` (from the generated arrangement; ``"generated"`` start only).
    """
    sp = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing, float), (3,)))
    res = settle(bodies, container, spacing=sp, **options)
    return measure_settled(res, bodies, container, labels, sp, scan=scan, tolerance=tolerance)


def _measure_generated(m, profile, res, bodies, labels, sp, mask, container, centres) -> None:
    """The pack the bodies were built from, measured the same way on its own grid (the container's box):
    its interior and wall-zone porosity, wall profile, coordination and fabric, and each body's move from its
    generated pose; into ``m`` and ``profile``."""
    d_mean = float(2 * bodies.equivalent_radius.mean())
    deq = 2.0 * bodies.equivalent_radius
    lab = np.asarray(labels)
    if lab.shape != mask.shape:
        return
    gen_solid = lab > 0
    g_top = lab.shape[0] * sp[0]
    gz = zones(mask, sp, d_mean, (d_mean, g_top - d_mean))
    m["porosity_interior_generated"] = zone_porosity(gen_solid, gz["interior"])
    m["porosity_wall_generated"] = zone_porosity(gen_solid, gz["wall"])
    profile["porosity_generated"] = wall_profile(gen_solid, mask, gz["distance"], gz["z"], d_mean)[1][: len(centres)]
    if len(profile["porosity_generated"]) < len(centres):
        profile["porosity_generated"] = np.pad(
            profile["porosity_generated"], (0, len(centres) - len(profile["porosity_generated"])),
            constant_values=np.nan,
        )  # fmt: skip
    built = build_poses(bodies, sp)[:, :3]
    g_members = _in_zone(built, gz["interior"], sp, container)
    m["coordination_generated"], m["fabric_anisotropy_generated"] = contact_fabric(
        grain_contacts(lab, bodies.labels), built, g_members
    )
    if res.start == "generated":
        disp = np.linalg.norm(res.poses[:, :3] - built, axis=1) / deq
        m["displacement_median_over_deq"] = float(np.median(disp))
        m["displacement_p95_over_deq"] = float(np.percentile(disp, 95))


def _interior_s2(scan, solid, interior) -> dict:
    """The S2 error of the settled interior against the scan, up to three median grain diameters."""
    from .. import metrics

    m = {}
    box = _bounding_box(interior)
    d_med = float(np.median(scan.values("equivalent_diameter")))
    max_lag = int(np.ceil(3 * d_med / min(scan.spacing)))
    max_lag = min(max_lag, min(s.stop - s.start for s in box) - 1)
    m["s2_max_abs_error"] = metrics.s2_max_abs_error(
        scan.labels > 0,
        solid[box],
        max_lag=max_lag,
        mask_a=getattr(scan, "region", None),
        mask_b=interior[box],
    )
    m["s2_max_lag"] = max_lag
    return m


def measure_settled(res: SettleResult, bodies, container, labels, spacing, *, scan=None, tolerance: float = 0.01):
    """The measures of `settle_pack` for a settling run already made.

    Parameters
    ----------
    res : SettleResult
        The settling run.
    bodies : BodySet
        As built.
    container : Container
        The container.
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    scan : Sample, optional
        The scan, for the interior's S2 against it.
    tolerance : float
        Allowed penetration over the smaller equivalent diameter.

    Returns
    -------
    SettledPack
    """

    sp = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing, float), (3,)))
    if len(res.lost):
        from ..errors import EngineError

        raise EngineError(
            f"{res.engine} lost {len(res.lost)} of {len(bodies)} bodies (non-finite positions: the run "
            f"was unstable; a smaller dt_factor or softer contacts help); log: {res.log}"
        )
    final = moved(bodies, res.poses)
    final.meta.update({"container": repr(container)})
    vox = voxelize(labels, sp, bodies, res.poses, container)
    d_mean = float(2 * final.equivalent_radius.mean())
    floor = float(container.bounds[0, 2])
    tops = res.poses[:, 2] + final.equivalent_radius
    mask, solid, zs, level = _settled_zones(vox, container, sp, final)
    m = dict(
        grains=len(bodies),
        porosity=settled_porosity(vox, container, sp, below=max(level, sp[0])),
        porosity_below=level,
        pack_height=float(np.max(tops) - floor),
        container=repr(container),
    )
    m["porosity_interior"] = zone_porosity(solid, zs["interior"])
    m["porosity_wall"] = zone_porosity(solid, zs["wall"])
    centres, por = wall_profile(solid, mask, zs["distance"], zs["z"], d_mean)
    profile = {"distance_over_deq": centres, "porosity_settled": por}
    interior_xyz = _in_zone(final.centroid, zs["interior"], sp, container)
    pairs, deepest = _touching(final)
    m["coordination"], m["fabric_anisotropy"] = contact_fabric(pairs, final.centroid, interior_xyz)
    # the settled grains as voxels sharing a face: the contact definition of the generated pack's measure
    m["coordination_voxel_faces"], _ = contact_fabric(
        grain_contacts(vox, np.arange(1, len(bodies) + 1)), final.centroid, interior_xyz
    )
    m["final_penetration_over_deq"] = deepest
    if m["final_penetration_over_deq"] > tolerance:
        log.warning(
            "the settled pack's deepest overlap is %.3g d_eq, over the check's tolerance %.3g: stiffer contacts "
            "([settle] young) or a smaller timestep",
            m["final_penetration_over_deq"],
            tolerance,
        )
    _measure_generated(m, profile, res, bodies, labels, sp, mask, container, centres)
    if scan is not None and zs["interior"].any():
        m.update(_interior_s2(scan, solid, zs["interior"]))
    return SettledPack(res, final, container, vox, sp, m, profile)


def _settled_zones(voxels, container, spacing, final):
    """(container mask, solid on its grid, `zones`, pack level) of a settled pack: the interior from one mean
    d_eq above the floor to one below the level under which 90 % of the grains' tops lie, less one d_eq."""
    sp = tuple(float(v) for v in spacing)
    d_mean = float(2 * final.equivalent_radius.mean())
    floor = float(container.bounds[0, 2])
    tops = final.centroid[:, 2] + final.equivalent_radius
    level = float(np.percentile(tops, 90) - floor) - d_mean
    mask = container.voxel_mask(sp)
    nz = min(mask.shape[0], voxels.shape[0])
    solid = np.zeros(mask.shape, bool)
    solid[:nz] = voxels[:nz, : mask.shape[1], : mask.shape[2]] > 0
    return mask, solid, zones(mask, sp, d_mean, (d_mean, level - d_mean)), level


def interior_pores(voxels, container, spacing, bodies) -> np.ndarray:
    """The pore space of a settled pack's interior: the bounding box of the interior zone (`zones`; the
    interior of `measure_settled`), True where no grain is.

    Parameters
    ----------
    voxels : ndarray of int, (z, y, x)
        The settled pack as labels on the container's grid (`voxelize`, ``settled_labels.tif``).
    container : Container
        The container.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    bodies : BodySet
        At their settled poses.

    Returns
    -------
    ndarray of bool
        Empty when the pack has no interior (lower than two mean d_eq).
    """
    _, solid, zs, _ = _settled_zones(np.asarray(voxels), container, spacing, bodies)
    if not zs["interior"].any():
        return np.zeros((0, 0, 0), bool)
    return ~solid[_bounding_box(zs["interior"])]


def _in_zone(points, zone, spacing, container) -> np.ndarray:
    """Which points (x, y, z, length units) fall in a voxel of ``zone`` (the container's voxel grid)."""
    sp = np.asarray(spacing, float)
    idx = np.floor((np.asarray(points)[:, ::-1] - container.bounds[0][::-1]) / sp).astype(int)
    ok = np.all((idx >= 0) & (idx < np.array(zone.shape)), axis=1)
    out = np.zeros(len(idx), bool)
    out[ok] = zone[tuple(idx[ok].T)]
    return out


def _bounding_box(mask) -> tuple:
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0) + 1
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
