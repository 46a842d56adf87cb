"""Mismatch: where the generation went wrong. A per-voxel error map and the defective grains with reasons.

- **Error map** (float32, the pack's grid): the larger of the seam cost (the minimum cut's cost where
  patches met, over its largest value) and the share of pastes that disagreed with what was there
  (solid against void), both in [0, 1]. Zero where patches agreed.
- **Defective grains**, each with its reasons:
  - ``shape``: the grain's joint descriptors (volume, sphericity, elongation, flatness, convexity) are
    unlikely under the scan's joint distribution: its log density (`grainforge.sample.Sample.logpdf`, a
    kernel density in a transformed space that keeps the descriptors' correlations) is below the
    ``quantile`` of the scan's own grains' leave-one-out log densities. By construction about
    ``quantile`` of real grains would be flagged too: that is the test's false-alarm rate.
  - ``fused``: the grain's distance transform has a second maximum behind a waist deeper than all but
    ``quantile`` of the scan's own grains have (`waist_depth`, `waist_threshold`): two grains a seam joined.
  - ``fragment``: fewer voxels than the scan's smallest distribution grain.
  Context flags, not defects by themselves: ``seam`` (a patch seam cuts the grain) and ``wall`` (the
  container wall cuts it).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError

__all__ = [
    "Defects",
    "shape_threshold",
    "waist_depth",
    "lobes",
    "error_map",
    "fragment_size",
    "waist_threshold",
    "find_defects",
]

REASONS = ("shape", "fused", "fragment")


@dataclass(frozen=True)
class Defects:
    """Per pack grain (row i is label ``labels[i]``): the log density of its shape under the scan's
    distribution, its flags and reasons; the error map; the log-density threshold used."""

    labels: np.ndarray
    logpdf: np.ndarray
    waist: np.ndarray
    shape: np.ndarray
    fused: np.ndarray
    fragment: np.ndarray
    seam: np.ndarray
    wall: np.ndarray
    error_map: np.ndarray
    threshold: float
    waist_limit: float
    seconds: float
    ks: dict  # KS distance per shape descriptor, the pack's grains away from the wall against the scan's
    table: object = None  # the grains' GrainTable (row i: label labels[i]), reused when grains are judged again

    @property
    def defective(self) -> np.ndarray:
        return self.shape | self.fused | self.fragment

    def reasons(self, i: int) -> str:
        """Why grain ``i`` (an index into the table) is defective, joined by "+"."""
        return "+".join(r for r in REASONS if getattr(self, r)[i])

    def summary(self) -> dict:
        """Counts of defective grains by reason, and the thresholds used."""
        n = len(self.labels)
        out = {
            "grains": n,
            "defective": float(self.defective.mean()) if n else 0.0,
            "defective_count": int(self.defective.sum()),
            "threshold_logpdf": self.threshold,
            "waist_limit": self.waist_limit,
            "seam_cut": int(self.seam.sum()),
            "wall_cut": int(self.wall.sum()),
            "defective_among_seam_cut": float(self.defective[self.seam].mean()) if self.seam.any() else 0.0,
            "defective_among_uncut": float(self.defective[~self.seam & ~self.wall].mean())
            if (~self.seam & ~self.wall).any()
            else 0.0,
        }
        out.update({r: int(getattr(self, r).sum()) for r in REASONS})
        return out

    def save(self, path):
        """All of it as one .npz (atomically); `load` reads it back."""
        from dataclasses import fields

        from .io.atomic import atomic_path

        arrays = {fl.name: np.asarray(getattr(self, fl.name)) for fl in fields(self) if fl.name not in ("ks", "table")}
        if self.table is not None:
            arrays.update({f"table_{k}": v for k, v in self.table.columns.items()})
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, ks=np.asarray(json.dumps(self.ks)), **arrays)
        return path

    @classmethod
    def load(cls, path) -> "Defects":
        from dataclasses import fields

        from .descriptors import GrainTable

        with np.load(path) as z:
            kw = {fl.name: z[fl.name] for fl in fields(cls) if fl.name != "table"}
            cols = {k[len("table_") :]: z[k] for k in z.files if k.startswith("table_")}
        kw["table"] = GrainTable(cols) if cols else None
        kw["ks"] = json.loads(str(kw["ks"]))
        for name in ("threshold", "waist_limit", "seconds"):
            kw[name] = float(kw[name])
        return cls(**kw)

    def to_csv(self, path):
        """Write one row per pack grain: its label, the tests' values and its reasons."""
        from .io.atomic import write_text

        rows = ["label,logpdf,waist,defective,reasons,seam,wall"]
        for i in range(len(self.labels)):
            rows.append(
                f"{int(self.labels[i])},{self.logpdf[i]:.6g},{self.waist[i]:.4g},{int(self.defective[i])},"
                f"{self.reasons(i)},"
                f"{int(self.seam[i])},{int(self.wall[i])}"
            )
        return write_text(path, "\n".join(rows) + "\n")


def _on_sample(sample, key, compute):
    """``compute()``, kept on the (frozen) sample as `Sample.density` is: a scan's thresholds
    are the same for every pack judged against it (the refine stage judges two)."""
    cache = sample.__dict__.get("_mismatch_cache")
    if cache is None:
        cache = {}
        object.__setattr__(sample, "_mismatch_cache", cache)
    if key not in cache:
        cache[key] = compute()
    return cache[key]


def shape_threshold(sample, quantile: float = 0.05) -> float:
    """The ``quantile`` of the scan's distribution grains' leave-one-out log densities (each grain under
    the kernel density of all the others): a pack grain below it is a shape outlier.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    quantile : float
        The false-alarm rate on the scan's own grains.

    Returns
    -------
    float
    """
    if not 0 < quantile < 1:
        raise InputError(f"quantile must be in (0, 1), got {quantile}")
    return _on_sample(sample, ("shape", float(quantile)), lambda: _shape_threshold(sample, quantile))


def _shape_threshold(sample, quantile):
    from scipy.stats import gaussian_kde

    names = sample.shape_names
    Y = sample.transformed()
    if len(Y) <= len(names) + 2:
        raise InputError(
            f"the scan has {len(Y)} distribution grains: too few for a density of {len(names)} descriptors"
        )
    bw = sample.density.factor  # the full sample's bandwidth factor, so the held-out density is the same estimator
    loo = np.empty(len(Y))
    for i in range(len(Y)):
        rest = np.delete(Y, i, axis=0)
        loo[i] = gaussian_kde(rest.T, bw_method=bw).logpdf(Y[i][:, None])[0]
    return float(np.quantile(loo, quantile))


def _dt(mask):
    return ndi.distance_transform_edt(np.pad(np.asarray(mask, bool), 1))


def _waist_sweep(mask):
    """(distance transform, its maximum, the sweep's depth and level; NaN level for no waist): one
    union-find sweep down the distance values (grainforge.kernels), the same level as labelling {dt > t}
    at every distinct t."""
    from .kernels import waist_sweep

    dt = _dt(mask)
    top = float(dt.max())
    if top <= 0:
        return dt, top, 0.0, float("nan")
    best, level = waist_sweep()(dt.ravel(), (1,) * (3 - dt.ndim) + dt.shape)
    return dt, top, float(best), level


def _deepest_waist(mask):
    """(waist depth, level, labelled superlevel set at that level, the two lobes' component ids)."""
    dt, top, _, level = _waist_sweep(mask)
    if np.isnan(level):
        return 0.0, None, None, None, dt
    # that one level labelled as the definition does
    st = np.ones((3,) * dt.ndim)
    lab, n = ndi.label(dt > level, structure=st)
    peaks = ndi.maximum(dt, lab, index=np.arange(1, n + 1))
    order = np.argsort(peaks)
    best = float(peaks[order[-2]] - level)
    return best / top, level, lab, (order[-1] + 1, order[-2] + 1), dt


def _deepest_waist_by_levels(mask):
    """`_deepest_waist` as defined, level by level (a labelling per distinct distance value): the
    reference the sweep is tested against."""
    dt = _dt(mask)
    top = float(dt.max())
    if top <= 0:
        return 0.0, None, None, None, dt
    st = np.ones((3,) * dt.ndim)
    best, found = 0.0, None
    for level in np.unique(dt[dt > 0])[:-1]:
        lab, n = ndi.label(dt > level, structure=st)
        if n > 1:
            peaks = ndi.maximum(dt, lab, index=np.arange(1, n + 1))
            order = np.argsort(peaks)
            if peaks[order[-2]] - level > best:
                best = float(peaks[order[-2]] - level)
                found = (level, lab, (order[-1] + 1, order[-2] + 1))
    if found is None:
        return 0.0, None, None, None, dt
    return best / top, found[0], found[1], found[2], dt


def waist_depth(mask) -> float:
    """How deep the deepest waist of one grain (bool) is: the prominence of its distance transform's
    second peak (how far the lower of two lobes rises above the level at which they join), over the
    largest inscribed radius. 0 for one peak (a convex grain); near 1 for two balls touching at a point.

    Computed exactly on the superlevel sets {dt > t}, t over the distance transform's distinct values:
    at each level, the second-highest maximum among the set's components (full connectivity) less t.

    Parameters
    ----------
    mask : ndarray of bool
        The grain's voxels.

    Returns
    -------
    float
        Voxels.
    """
    _, top, best, level = _waist_sweep(mask)
    return 0.0 if np.isnan(level) else best / top


def lobes(mask) -> np.ndarray:
    """Markers (1, 2; 0 elsewhere, the mask's shape) of the two lobes on either side of the grain's deepest
    waist: the two highest components of the distance transform's superlevel set where they part.

    Parameters
    ----------
    mask : ndarray of bool
        The grain's voxels.

    Returns
    -------
    ndarray of int
    """
    depth, level, lab, ids, dt = _deepest_waist(mask)
    out = np.zeros(np.asarray(mask).shape, np.int32)
    if ids is None:
        return out
    inner = tuple(slice(1, -1) for _ in range(out.ndim))  # _dt pads by one voxel
    out[lab[inner] == ids[0]] = 1
    out[lab[inner] == ids[1]] = 2
    return out


def error_map(pack) -> np.ndarray:
    """The larger of the seam cost over its maximum and the disagreeing share of pastes, float32 in [0, 1].

    Parameters
    ----------
    pack : Pack
        The generated pack.

    Returns
    -------
    ndarray of float32
    """
    seam = np.asarray(pack.seam, np.float32)
    top = float(seam.max())
    seam = seam / top if top > 0 else seam
    dis = np.asarray(pack.disagreement, np.float32)
    dtop = float(dis.max())
    dis = dis / dtop if dtop > 0 else dis
    out = np.maximum(seam, dis)
    out[~pack.mask] = 0
    return out


def fragment_size(sample) -> float:
    """The scan's smallest distribution grain's volume (3D) or area (2D): a pack grain smaller is a fragment.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.

    Returns
    -------
    float
    """
    return float(sample.values("volume" if sample.ndim == 3 else "area")[0])


def waist_threshold(sample, quantile: float = 0.05) -> float:
    """The ``1 - quantile`` quantile of the scan's distribution grains' `waist_depth`: a pack grain with a
    deeper waist than all but ``quantile`` of the real grains is taken for two grains fused (real grains
    have waists too).

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    quantile : float
        The false-alarm rate on the scan's own grains.

    Returns
    -------
    float
    """

    def compute():
        labs = np.asarray(sample.table["label"])[sample.distribution_rows]
        objs = ndi.find_objects(sample.labels)
        depth = [waist_depth(sample.labels[objs[lab - 1]] == lab) for lab in labs]
        return float(np.quantile(depth, 1 - quantile))

    return _on_sample(sample, ("waist", float(quantile)), compute)


def find_defects(
    sample,
    pack,
    *,
    quantile: float = 0.05,
    table=None,
    workers: int | None = None,
    known=None,
    errors=None,
    objects=None,
) -> Defects:
    """The defective grains of a generated ``pack`` against the scan's ``sample`` (see the module).

    ``table`` is the pack's descriptor table if already measured (`grainforge.descriptors.describe`);
    ``workers`` processes measure the grains (None: the CPUs available; the result does not depend on it).
    ``known = (defects, same)``: an earlier judgement (with its table) and ``{label: earlier label}`` for
    grains whose voxels have not changed since (as `grainforge.refine.Refined.unchanged` gives): their
    descriptors and waists are taken from it, only the other grains are measured. The result is the same.
    ``errors``: the pack's `error_map` if already computed (it depends on the seam and disagreement maps,
    not on the labels). ``objects``: ``scipy.ndimage.find_objects(pack.labels)`` if already computed.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    pack : Pack
        The generated pack.
    quantile : float
        False-alarm rate of the shape and fusion tests on the scan's own grains.
    table : GrainTable, optional
        The pack's descriptors, if measured.
    workers : int, optional
        Processes (default: the CPUs available); the result does not depend on it.
    known : Defects, optional
        A previous result whose unchanged grains are not judged again.
    errors : ndarray, optional
        The error map, if computed.
    objects : list of slice, optional
        The grains' boxes (``scipy.ndimage.find_objects``), if known.

    Returns
    -------
    Defects
    """
    from .descriptors import describe
    from .metrics import shape_ks
    from .parallel import LIGHT_TASKS_PARALLEL_FROM, pmap

    t0 = time.perf_counter()
    if pack.labels.ndim != sample.labels.ndim:
        raise InputError(f"pack is {pack.labels.ndim}D and the scan {sample.labels.ndim}D")
    reused = {}  # row of the table -> the earlier judgement's row, for grains measured before
    if table is None and known is not None and known[0].table is not None:
        table, reused = _reuse(pack.labels, pack.spacing, known, workers)
    if table is None:
        table = describe(pack.labels, spacing=pack.spacing, workers=workers, objects=objects)
    labels = np.asarray(table["label"], np.int64)
    X = table.matrix(sample.shape_names)
    finite = np.all(np.isfinite(X), axis=1) & np.all(X[:, :1] > 0, axis=1)
    logpdf = np.full(len(labels), -np.inf)
    if finite.any():
        logpdf[finite] = sample.logpdf(X[finite])
    threshold = shape_threshold(sample, quantile)
    smallest = fragment_size(sample)
    size = np.asarray(table["volume" if sample.ndim == 3 else "area"], float)
    fragment = size < smallest * (1 - 1e-9)
    waist_limit = waist_threshold(sample, quantile)
    objs = ndi.find_objects(pack.labels) if objects is None else objects
    depth = np.zeros(len(labels))
    if reused:
        depth[list(reused)] = np.asarray(known[0].waist)[list(reused.values())]
    todo = [i for i, lab in enumerate(labels) if objs[lab - 1] is not None and not fragment[i] and i not in reused]
    masks = [pack.labels[objs[labels[i] - 1]] == labels[i] for i in todo]
    if todo:
        depth[todo] = pmap(waist_depth, masks, workers=workers, parallel_from=LIGHT_TASKS_PARALLEL_FROM)
    fused = depth > waist_limit
    shape = (logpdf < threshold) & ~fragment
    wall = np.asarray(pack.wall_cut)[labels - 1]
    return Defects(
        labels=labels,
        logpdf=logpdf,
        waist=depth,
        shape=shape,
        fused=fused,
        fragment=fragment,
        seam=np.asarray(pack.seam_cut)[labels - 1],
        wall=wall,
        error_map=error_map(pack) if errors is None else errors,
        threshold=threshold,
        waist_limit=waist_limit,
        seconds=time.perf_counter() - t0,
        ks=shape_ks(sample, table, ~wall),
        table=table,
    )


def _reuse(labels, spacing, known, workers):
    """The descriptor table of ``labels`` with the rows of unchanged grains taken from an earlier judgement
    (``known``, see `find_defects`) and the others measured. Returns (table, {row: earlier row})."""
    from .descriptors import GrainTable, describe

    before, same = known
    row_of = {int(lab): i for i, lab in enumerate(np.asarray(before.labels))}
    present = np.flatnonzero(np.bincount(labels.ravel(), minlength=1)[1:]) + 1
    old_row = np.array([row_of.get(int(same.get(int(lab), -1)), -1) for lab in present], np.int64)
    keep = np.zeros(int(labels.max()) + 1, bool)
    keep[present[old_row < 0]] = True
    fresh = describe(np.where(keep[labels], labels, 0), spacing=spacing, workers=workers)
    fresh_row = {int(lab): i for i, lab in enumerate(np.asarray(fresh["label"]))}
    cols = {}
    for name in before.table.names:
        old_vals, new_vals = np.asarray(before.table[name]), np.asarray(fresh[name])
        cols[name] = np.array(
            [old_vals[r] if r >= 0 else new_vals[fresh_row[int(lab)]] for lab, r in zip(present, old_row)],
            dtype=old_vals.dtype,
        )
    cols["label"] = present.astype(np.asarray(before.table["label"]).dtype)
    reused = {i: int(r) for i, r in enumerate(old_row) if r >= 0}
    return GrainTable(cols), reused
