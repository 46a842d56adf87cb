"""Flow: the absolute permeability of a pore space, per axis, with the field's pore-network tools.

The pore space (a boolean image, True = void) is turned into a pore network by PoreSpy's SNOW2
(`porespy.networks.snow2`: watershed of the distance transform, pores and throats with their sizes), and
OpenPNM solves Stokes flow on it (`openpnm.algorithms.StokesFlow`, conduits of truncated cones and
cylinders, ``cones_and_cylinders``) between the two faces normal to each axis at a unit pressure drop:
k = Q mu L / (A dP). This is the method used: it reads the voxel images the scan and the generated packs
are (no clumps, no engine), it is the same for both, and its error is small against what the comparison
needs (`tests/test_flow.py`: a simple cubic array of touching spheres, 30 voxels across, gives 0.94 of
the exact value of Zick and Homsy 1982). YADE's PFV flow engine (ENGINES.md) works on clumped packs,
not on images, and is not used here.

`permeability` takes one image; `inscribed_box` crops the largest centred box inside a container mask
(a pack generated in a cylinder is void outside it: fluid would bypass the grains there);
`subvolume_spread` gives the spread of the scan's own sub-volumes, the scale any pack is judged against.
PoreSpy and OpenPNM are the ``flow`` extra (``pip install grainforge[flow]``), imported only here.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Permeability", "permeability", "inscribed_box", "scan_box", "subvolume_spread", "compare"]

log = logging.getLogger(__name__)

AXES = ("z", "y", "x")  # array axes 0, 1, 2 (porespy names them x, y, z)
METHOD = "porespy snow2 + OpenPNM StokesFlow (cones_and_cylinders)"
WATER_VISCOSITY = 1e-3  # Pa s; k does not depend on it (Q scales as 1 / mu)


@dataclass(frozen=True)
class Permeability:
    """k per axis (``spacing`` units squared: m^2 when spacing is in metres), the pore space's porosity,
    the network's pore and throat counts and the seconds spent."""

    k: dict
    porosity: float
    pores: int
    throats: int
    seconds: float
    method: str = METHOD

    def __repr__(self) -> str:
        ks = ", ".join(f"{a}={v:.3g}" for a, v in self.k.items())
        return f"Permeability({ks}; porosity {self.porosity:.3f}, {self.pores} pores, {self.seconds:.1f} s)"


def _check_pore(pore, spacing) -> tuple[np.ndarray, float]:
    pore = np.asarray(pore)
    if pore.ndim != 3:
        raise InputError(f"permeability needs a 3D pore image, got shape {pore.shape}")
    if pore.dtype != bool:
        if not np.issubdtype(pore.dtype, np.integer):
            raise InputError(f"permeability needs a boolean pore image (True = void), got dtype {pore.dtype}")
        if pore.min() < 0 or pore.max() > 1:
            raise InputError(
                "permeability needs a boolean pore image (True = void); this integer image has "
                f"values {pore.min()} .. {pore.max()} (labels? pass labels == 0)"
            )
        pore = pore.astype(bool)
    if min(pore.shape) < 8:
        raise InputError(f"permeability needs at least 8 voxels along each axis, got shape {pore.shape}")
    if not pore.any():
        raise InputError("the pore image has no void voxel: nothing can flow")
    if pore.all():
        raise InputError("the pore image has no solid voxel: permeability of an empty box is not defined")
    sp = np.broadcast_to(np.asarray(spacing, dtype=float), (3,))
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise InputError(f"spacing must be positive and finite, got {spacing!r}")
    if not np.allclose(sp, sp[0], rtol=1e-6):
        raise InputError(f"permeability needs cubic voxels (SNOW2 takes one voxel size), got spacing {tuple(sp)}")
    return pore, float(sp[0])


def _quiet():
    import porespy as ps

    ps.settings.tqdm["disable"] = True
    for name in ("openpnm", "porespy"):
        logging.getLogger(name).setLevel(logging.ERROR)


def permeability(pore, *, spacing=1.0, axes=(0, 1, 2)) -> Permeability:
    """Absolute permeability of the pore space ``pore`` (bool (z, y, x), True = void) along ``axes``.

    ``spacing`` is the voxel size (one number or three equal ones); k comes in its units squared. An axis
    along which no connected path of pores joins the two faces has k = 0.

    Parameters
    ----------
    pore : ndarray of bool, (z, y, x)
        True for void.
    spacing : float or sequence of 3 float
        Voxel size, metres.
    axes : sequence of int
        Flow directions.

    Returns
    -------
    Permeability
    """
    from .errors import require

    pore, voxel = _check_pore(pore, spacing)
    ps = require("porespy", "flow")
    op = require("openpnm", "flow")
    _quiet()
    t0 = time.perf_counter()
    snow = ps.networks.snow2(pore, voxel_size=voxel, boundary_width=3)
    pn = op.io.network_from_porespy(snow.network)
    pn["pore.diameter"] = pn["pore.equivalent_diameter"]
    pn["throat.diameter"] = pn["throat.inscribed_diameter"]
    pn.add_model(
        propname="throat.hydraulic_size_factors", model=op.models.geometry.hydraulic_size_factors.cones_and_cylinders
    )
    pn.regenerate_models()
    ks = {}
    for axis in axes:
        ks[AXES[axis]] = _axis_permeability(op, pn, pore.shape, voxel, axis)
    return Permeability(
        k=ks, porosity=float(pore.mean()), pores=int(pn.Np), throats=int(pn.Nt), seconds=time.perf_counter() - t0
    )


def _axis_permeability(op, pn, shape, voxel, axis) -> float:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    name = "xyz"[axis]
    inlet, outlet = pn.pores(f"{name}min"), pn.pores(f"{name}max")
    if inlet.size == 0 or outlet.size == 0:
        return 0.0
    conns = pn["throat.conns"]
    adj = coo_matrix((np.ones(len(conns)), (conns[:, 0], conns[:, 1])), shape=(pn.Np, pn.Np))
    _, comp = connected_components(adj, directed=False)
    spanning = np.intersect1d(comp[inlet], comp[outlet])
    if spanning.size == 0:
        return 0.0
    keep = np.isin(comp, spanning)
    net = pn
    if not keep.all():  # the solver needs every pore joined to a boundary: work on a copy without the rest
        net = op.network.Network(coords=pn.coords, conns=pn.conns)
        for key in ("throat.hydraulic_size_factors",):
            net[key] = pn[key]
        for key in (f"pore.{name}min", f"pore.{name}max"):
            net[key] = pn[key]
        op.topotools.trim(network=net, pores=np.flatnonzero(~keep))
        inlet, outlet = net.pores(f"{name}min"), net.pores(f"{name}max")
    phase = op.phase.Phase(network=net)
    phase["pore.viscosity"] = WATER_VISCOSITY
    phase.add_model(
        propname="throat.hydraulic_conductance", model=op.models.physics.hydraulic_conductance.generic_hydraulic
    )
    phase.regenerate_models()
    sf = op.algorithms.StokesFlow(network=net, phase=phase)
    sf.set_value_BC(pores=inlet, values=1.0)
    sf.set_value_BC(pores=outlet, values=0.0)
    sf.run()
    q = abs(float(np.ravel(sf.rate(pores=inlet, mode="group"))[0]))
    length = shape[axis] * voxel
    area = float(np.prod([shape[i] for i in range(3) if i != axis])) * voxel**2
    return q * WATER_VISCOSITY * length / area


def inscribed_box(mask) -> tuple[slice, ...]:
    """The largest box, centred on the mask's centre and shaped like the grid, that lies wholly inside
    ``mask`` (bool): the part of a pack in a container that flow can be computed on.

    Parameters
    ----------
    mask : ndarray of bool
        The container or region whose largest inscribed box is sought.

    Returns
    -------
    tuple of slice
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise InputError("the container mask has no true voxel")
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0) + 1
    centre = (lo + hi) / 2
    half = (hi - lo) / 2

    def box(f):
        f = np.broadcast_to(np.asarray(f, float), (mask.ndim,))
        a = np.floor(centre - f * half + 0.5).astype(int)
        b = np.floor(centre + f * half + 0.5).astype(int)
        a, b = np.maximum(a, 0), np.minimum(b, mask.shape)
        return tuple(slice(int(i), int(j)) for i, j in zip(a, b))

    def largest(lo_f, hi_f, scales):
        """The largest t in [lo_f, hi_f] with the box of scales(t) inside the mask (bisection)."""
        good, bad = lo_f, hi_f
        if mask[box(scales(hi_f))].all():
            return hi_f
        for _ in range(30):
            f = (good + bad) / 2
            if mask[box(scales(f))].all():
                good = f
            else:
                bad = f
        return good

    # shrink all axes alike, then give back the full extent to each axis that can take it (a cylinder
    # keeps its height and gets a square cross-section)
    f = np.full(mask.ndim, largest(0.0, 1.0, lambda s: s))
    for d in range(mask.ndim):
        full = np.where(np.arange(mask.ndim) == d, 1.0, f)
        if mask[box(full)].all():
            f = full
    out = box(f)
    if min(s.stop - s.start for s in out) < 8:
        raise InputError("the container mask holds no box of 8 voxels a side to compute flow on")
    return out


def scan_box(sample) -> tuple[slice, ...]:
    """The part of a scan flow is computed on: the largest box inside the sample's region (`inscribed_box`),
    the whole image without one.

    Parameters
    ----------
    sample : grainforge.sample.Sample
        The scan's grains and their joint shape distribution.

    Returns
    -------
    tuple of slice
    """
    region = getattr(sample, "region", None)
    if region is None:
        return tuple(slice(0, n) for n in sample.labels.shape)
    return inscribed_box(region)


def subvolume_spread(pore, size, *, spacing=1.0, axes=(0, 1, 2), count: int = 8) -> dict:
    """Permeability of ``count`` sub-volumes of ``size`` voxels a side (the image's corners, then its
    centre), per axis: {axis: {"mean", "std", "cv", "values"}}: how much the material itself varies at that
    scale.

    Parameters
    ----------
    pore : ndarray of bool, (z, y, x)
        The pore space of the scan.
    size : int
        Sub-volume side, voxels.
    spacing : float or sequence of 3 float
        Voxel size, metres.
    axes : sequence of int
        The flow directions measured.
    count : int
        Sub-volumes measured (corners first).

    Returns
    -------
    dict
    """
    pore = np.asarray(pore)
    size = np.minimum(np.broadcast_to(np.asarray(size, int), (3,)), pore.shape)
    starts = []
    for c in range(8):
        starts.append([0 if not (c >> d) & 1 else pore.shape[d] - size[d] for d in range(3)])
    starts.append([(pore.shape[d] - size[d]) // 2 for d in range(3)])
    ks = {AXES[a]: [] for a in axes}
    for s in starts[:count] if count <= 8 else starts:
        sub = pore[tuple(slice(a, a + n) for a, n in zip(s, size))]
        p = permeability(sub, spacing=spacing, axes=axes)
        for a, v in p.k.items():
            ks[a].append(v)
    out = {}
    for a, vals in ks.items():
        v = np.asarray(vals)
        m = float(v.mean())
        out[a] = {
            "mean": m,
            "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "cv": float(v.std(ddof=1) / m) if v.size > 1 and m > 0 else 0.0,
            "values": v.tolist(),
        }
    return out


def compare(sample, pack, *, unit: float, subvolume: int = 0) -> dict:
    """Permeability per axis of the scan (the largest box inside its region) and of a pack (the largest box
    inside its container), m^2, their relative difference, and the spread of the scan's own sub-volumes.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    pack : Pack
        The generated pack.
    unit : float
        Metres per voxel-spacing unit.
    subvolume : int
        Side of the scan's sub-volumes, voxels; 0 for none. Must be smaller than the scan's box.

    Returns
    -------
    dict
        ``method``, ``unit_m``, ``k_scan``, ``k_pack``, ``k_rel_error``, ``porosity_scan``, ``porosity_pack``,
        ``pack_box``, ``scan_shape``, ``scan_box``, ``pores_scan``, ``pores_pack`` and, with sub-volumes,
        ``k_scan_subvolumes`` and ``k_scan_cv``.
    """
    if sample.labels.ndim != 3 or pack.labels.ndim != 3:
        raise InputError("[flow] permeability needs a 3D scan and pack")
    sp_scan = np.asarray(sample.spacing, float) * unit
    sp_pack = np.asarray(pack.spacing, float) * unit
    box = inscribed_box(pack.mask)
    sbox = scan_box(sample)
    scan_pore = sample.labels[sbox] == 0
    if subvolume and subvolume >= min(scan_pore.shape):
        raise InputError(
            f"[flow] subvolume = {subvolume}: the scan's box is {list(scan_pore.shape)} voxels, so its 8 "
            f"corner sub-volumes would all be the whole box (a spread of 0); give less than "
            f"{min(scan_pore.shape)} (half of it for sub-volumes that do not overlap), or 0 for none"
        )
    k_scan = permeability(scan_pore, spacing=sp_scan)
    k_pack = permeability(pack.labels[box] == 0, spacing=sp_pack)
    spread = subvolume_spread(scan_pore, subvolume, spacing=sp_scan) if subvolume else None
    rel = {a: (k_pack.k[a] / k_scan.k[a] - 1) if k_scan.k[a] > 0 else None for a in k_scan.k}
    out = {
        "method": METHOD,
        "unit_m": unit,
        "k_scan": k_scan.k,
        "k_pack": k_pack.k,
        "k_rel_error": rel,
        "porosity_scan": k_scan.porosity,
        "porosity_pack": k_pack.porosity,
        "pack_box": [s.stop - s.start for s in box],
        "scan_shape": list(sample.labels.shape),
        "scan_box": [s.stop - s.start for s in sbox],
        "pores_scan": k_scan.pores,
        "pores_pack": k_pack.pores,
    }
    if spread is not None:
        out["k_scan_subvolumes"] = {"size": int(subvolume), **spread}
        out["k_scan_cv"] = {a: v["cv"] for a, v in spread.items()}
    return out
