"""The Sample: a segmented scan's labels, its grain table, and the joint distribution of grain shape.

The distribution is a Gaussian kernel density (``scipy.stats.gaussian_kde``) over the shape
descriptors (`grainforge.descriptors.SHAPE_3D` or ``SHAPE_2D``) in an unbounded space: log for sizes,
logit for ratios in (0, 1). Correlations between descriptors (big grains are rounder, say) are kept,
because targets are drawn jointly from it, optionally conditioned on the size of a given grain.
Grains cut by the image border or by the sample region's boundary (`grainforge.region`) are left out
of the distribution by default: their shapes are not their own.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .descriptors import SHAPE_2D, SHAPE_3D, GrainTable
from .errors import InputError
from .io.atomic import atomic_path

__all__ = ["Sample", "from_segmentation"]

log = logging.getLogger(__name__)

_EPS = 1e-4
_SIZE = {"volume", "area"}


def _forward(x: np.ndarray, names) -> np.ndarray:
    y = np.empty_like(x, dtype=float)
    for j, n in enumerate(names):
        if n in _SIZE:
            y[:, j] = np.log(x[:, j])
        else:
            p = np.clip(x[:, j], _EPS, 1 - _EPS)
            y[:, j] = np.log(p / (1 - p))
    return y


def _inverse(y: np.ndarray, names) -> np.ndarray:
    x = np.empty_like(y)
    for j, n in enumerate(names):
        x[:, j] = np.exp(y[:, j]) if n in _SIZE else 1.0 / (1.0 + np.exp(-y[:, j]))
    return x


@dataclass(frozen=True, repr=False, eq=False)
class Sample:
    """A segmented scan and what is known about its grains.

    Attributes
    ----------
    labels : ndarray of int32
        0 void, 1..n grains, (z, y, x) or (y, x).
    spacing : tuple of float
    table : GrainTable
        One row per grain, all grains (border ones included, flagged in ``table["border"]``).
    include_border : bool
        Whether border-cut grains enter the distribution.
    meta : dict
        Free-form provenance (threshold, source, parameters, region), saved with the sample.
    region : ndarray of bool or None
        The sample's part of the image (None: all of it); statistics of the scan are taken inside it.
    """

    labels: np.ndarray
    spacing: tuple[float, ...]
    table: GrainTable
    include_border: bool = False
    meta: dict = field(default_factory=dict)
    region: np.ndarray | None = None

    # -- derived --------------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return self.labels.ndim

    @property
    def shape_names(self) -> tuple[str, ...]:
        return SHAPE_3D if self.ndim == 3 else SHAPE_2D

    @property
    def n_grains(self) -> int:
        return len(self.table)

    @property
    def solid_fraction(self) -> float:
        """Grain voxels over the region's voxels."""
        if self.region is None:
            return float(np.count_nonzero(self.labels) / self.labels.size)
        return float(np.count_nonzero(self.labels[self.region]) / np.count_nonzero(self.region))

    @property
    def border_grains(self) -> int:
        return int(np.count_nonzero(self.table["border"]))

    @property
    def distribution_rows(self) -> np.ndarray:
        """Boolean mask of the rows that make the distribution (finite descriptors; border rule)."""
        X = self.table.matrix(self.shape_names)
        keep = np.all(np.isfinite(X), axis=1)
        if not self.include_border:
            inner = keep & ~self.table["border"]
            if inner.sum() > len(self.shape_names) + 1:
                keep = inner
            else:
                log.warning(
                    "only %d grains do not touch the border: the distribution uses border grains too", int(inner.sum())
                )
        return keep

    def values(self, name: str) -> np.ndarray:
        """Sorted values of one descriptor over the distribution's grains (its empirical distribution)."""
        return np.sort(np.asarray(self.table[name], dtype=float)[self.distribution_rows])

    def _kde(self):
        cached = self.__dict__.get("_kde_cache")
        if cached is None:
            from scipy.stats import gaussian_kde

            names = self.shape_names
            X = self.table.matrix(names)[self.distribution_rows]
            if len(X) <= len(names):
                raise InputError(f"the distribution needs more than {len(names)} grains, the sample has {len(X)}")
            Y = _forward(X, names)
            try:
                cached = gaussian_kde(Y.T)
            except np.linalg.LinAlgError as exc:
                raise InputError(
                    "grain descriptors are degenerate (singular covariance): too few distinct grains"
                ) from exc
            object.__setattr__(self, "_kde_cache", cached)
        return cached

    # -- the distribution -----------------------------------------------------------------
    @property
    def density(self):
        """The kernel density (`scipy.stats.gaussian_kde`) over the distribution grains' transformed
        descriptors (`transformed`)."""
        return self._kde()

    def transformed(self, values=None) -> np.ndarray:
        """Descriptor rows in the density's space: the log of sizes, the logit of shape ratios.

        Parameters
        ----------
        values : ndarray, shape (m, len(shape_names)), optional
            Default: the distribution's grains.

        Returns
        -------
        ndarray, shape (m, len(shape_names))
        """
        names = self.shape_names
        X = self.table.matrix(names)[self.distribution_rows] if values is None else np.atleast_2d(values)
        return _forward(np.asarray(X, float), names)

    def logpdf(self, values) -> np.ndarray:
        """Log density of descriptor rows under the joint distribution (transformed space).

        Parameters
        ----------
        values : GrainTable or ndarray, shape (m, len(shape_names))
            Descriptor rows.
        """
        X = values.matrix(self.shape_names) if isinstance(values, GrainTable) else np.atleast_2d(values)
        return self._kde().logpdf(_forward(np.asarray(X, float), self.shape_names).T)

    def draw(self, n: int, *, size=None, rng=None) -> GrainTable:
        """Draw ``n`` sets of target descriptors jointly from the distribution.

        Parameters
        ----------
        n : int
            Sets drawn.
        size : float or array of shape (n,), optional
            Condition on this volume (3D) or area (2D): the other descriptors are drawn from the
            kernel density's exact conditional given the size.
        rng : None, int or numpy.random.Generator
            The random draws: a seed, a generator, or None (fresh entropy).

        Returns
        -------
        GrainTable with the columns `shape_names`.
        """
        rng = np.random.default_rng(rng)
        kde = self._kde()
        names = self.shape_names
        data = kde.dataset.T  # (N, d) transformed
        cov = kde.covariance  # (d, d) kernel covariance
        d = len(names)
        if size is None:
            idx = rng.choice(len(data), size=n, p=kde.weights)
            Y = data[idx] + rng.multivariate_normal(np.zeros(d), cov, size=n)
        else:
            s = np.broadcast_to(np.asarray(size, dtype=float), (n,))
            if np.any(~np.isfinite(s) | (s <= 0)):
                raise InputError(f"size must be finite and positive, got {size!r}")
            ys = np.log(s)
            o = np.arange(1, d)  # size is column 0 of shape_names
            s_vv = cov[0, 0]
            gain = cov[o, 0] / s_vv
            cond_cov = cov[np.ix_(o, o)] - np.outer(cov[o, 0], cov[0, o]) / s_vv
            # weight each kernel by how well its size explains the requested one
            logw = -0.5 * (ys[:, None] - data[None, :, 0]) ** 2 / s_vv + np.log(kde.weights)[None, :]
            w = np.exp(logw - logw.max(axis=1, keepdims=True))
            w /= w.sum(axis=1, keepdims=True)
            idx = np.array([rng.choice(len(data), p=wi) for wi in w])
            mean = data[idx][:, o] + gain[None, :] * (ys - data[idx, 0])[:, None]
            Y = np.empty((n, d))
            Y[:, 0] = ys
            Y[:, o] = mean + rng.multivariate_normal(np.zeros(d - 1), cond_cov, size=n)
        X = _inverse(Y, names)
        if size is not None:
            X[:, 0] = np.broadcast_to(np.asarray(size, dtype=float), (n,))
        return GrainTable({name: X[:, j] for j, name in enumerate(names)})

    # -- files ----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (.npz: labels, spacing, table, meta) and the table beside it as CSV, atomically."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = {f"col_{k}": v for k, v in self.table.columns.items()}
        if self.region is not None:
            arrays["region"] = np.asarray(self.region, bool)
        meta = dict(self.meta, include_border=self.include_border, columns=self.table.names)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f, labels=self.labels, spacing=np.asarray(self.spacing), meta=np.asarray(json.dumps(meta)), **arrays
                )
        self.table.to_csv(path.with_suffix(".csv"))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Sample":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                table = GrainTable({name: z[f"col_{name}"] for name in meta.pop("columns")})
                labels = z["labels"]
                spacing = tuple(float(v) for v in z["spacing"])
                region = z["region"] if "region" in z.files else None
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a grainforge sample file ({type(exc).__name__}: {exc})") from exc
        include_border = bool(meta.pop("include_border"))
        return cls(labels=labels, spacing=spacing, table=table, include_border=include_border, meta=meta, region=region)

    def __repr__(self) -> str:
        return (
            f"Sample(shape={self.labels.shape}, spacing={self.spacing}, grains={self.n_grains}, "
            f"border_grains={self.border_grains}, solid_fraction={self.solid_fraction:.4f})"
        )


def from_segmentation(seg, *, include_border: bool = False, progress: bool = False, meta=None) -> Sample:
    """Measure the grains of a `grainforge.segment.Segmentation` and make a `Sample` of them.

    Parameters
    ----------
    seg : grainforge.segment.Segmentation
        The segmentation of the scan.
    include_border : bool
        Let grains cut by the image's faces or the region's boundary into the distribution.
    progress : bool
        A progress bar over the grains.
    meta : dict, optional
        Provenance kept with the sample.

    Returns
    -------
    Sample
    """
    from .descriptors import describe

    table = describe(seg.labels, spacing=seg.spacing, border=seg.border, progress=progress)
    info = {"threshold": seg.threshold}
    if getattr(seg, "phases", 2) != 2:
        info.update(phases=seg.phases, grain_phase=seg.grain_phase)
    region = getattr(seg, "region", None)
    if region is not None:
        info["region"] = region.summary()
    trend = getattr(seg, "trend", None)
    if trend is not None:
        info["trend"] = trend.summary()
    if getattr(seg, "split", None):
        info["split"] = dict(seg.split)
    info.update(meta or {})
    return Sample(
        labels=seg.labels,
        spacing=seg.spacing,
        table=table,
        include_border=include_border,
        meta=info,
        region=None if region is None else region.mask,
    )
