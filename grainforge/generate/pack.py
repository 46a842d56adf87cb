"""The generated pack (`Pack`): its labels, seams, flags and the grains' origins; saving and loading."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .cut import seam_flags
from .wall import wall_flags

__all__ = ["Pack", "with_labels"]


@dataclass(frozen=True, repr=False, eq=False)
class Pack:
    """A generated pack.

    Attributes
    ----------
    labels : ndarray of int32, grid shape
        0 void (and everything outside the mask), 1..n grains.
    mask : ndarray of bool
        The container: where the pack is.
    spacing : tuple of float
    seam : ndarray of float32
        Minimum-cut cost per voxel: nonzero where a seam passes between disagreeing patches.
    disagreement : ndarray of uint8
        How many pastes disagreed (solid against void) with what was there before, per voxel.
    seam_cut, wall_cut : ndarray of bool, shape (n,)
        Per grain (index label - 1): cut by a patch seam, touching the container wall.
    patches : int
        Patches pasted.
    resimulated : int
        Grains a seam crossed that were re-simulated as whole training grains (``generate(resimulate=True)``).
    smoothed : int
        Seam-cut grains whose seam steps were smoothed (`smooth_seams`, ``generate(smooth=...)``).
    hard_mismatch : float or None
        Fraction of hard-data voxels whose phase the simulation got wrong and that were then set to
        the hard value (None without hard data). The pack honours every hard voxel.
    table : GrainTable or None
        The grains' descriptors (`grainforge.descriptors.describe`, row i: label i + 1) when they have been
        measured: saved with the pack so later stages do not measure the same grains again. `with_labels`
        drops it.
    template, overlap : tuple of int or None
        The patch size and overlap the pack was made with (voxels per axis).
    relabel : str
        How its grains were named ("pasted" or "resegment"; "" when not known).
    """

    labels: np.ndarray
    mask: np.ndarray
    spacing: tuple[float, ...]
    seam: np.ndarray
    disagreement: np.ndarray
    seam_cut: np.ndarray
    wall_cut: np.ndarray
    patches: int
    hard_mismatch: float | None = None
    table: object = None
    resimulated: int = 0
    smoothed: int = 0
    template: tuple | None = None
    overlap: tuple | None = None
    relabel: str = ""

    @property
    def n_grains(self) -> int:
        return int(self.seam_cut.size)

    @property
    def porosity(self) -> float:
        return float(np.count_nonzero((self.labels == 0) & self.mask) / np.count_nonzero(self.mask))

    def save(self, path) -> Path:
        """Write every array and flag to one compressed .npz, atomically."""
        from ..io.atomic import atomic_path

        path = Path(path)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f,
                    labels=self.labels,
                    mask=self.mask,
                    spacing=np.asarray(self.spacing),
                    seam=self.seam,
                    disagreement=self.disagreement,
                    seam_cut=self.seam_cut,
                    wall_cut=self.wall_cut,
                    patches=np.asarray(self.patches),
                    resimulated=np.asarray(self.resimulated),
                    smoothed=np.asarray(self.smoothed),
                    **(
                        {"template": np.asarray(self.template), "overlap": np.asarray(self.overlap)}
                        if self.template is not None
                        else {}
                    ),
                    hard_mismatch=np.asarray(np.nan if self.hard_mismatch is None else self.hard_mismatch),
                    relabel=np.asarray(self.relabel),
                    **({f"table_{k}": v for k, v in self.table.columns.items()} if self.table is not None else {}),
                )
        return path

    @classmethod
    def load(cls, path) -> "Pack":
        try:
            with np.load(path, allow_pickle=False) as z:
                hm = float(z["hard_mismatch"])
                cols = {k[len("table_") :]: z[k] for k in z.files if k.startswith("table_")}
                from ..descriptors import GrainTable

                return cls(
                    labels=z["labels"],
                    mask=z["mask"],
                    spacing=tuple(float(v) for v in z["spacing"]),
                    seam=z["seam"],
                    disagreement=z["disagreement"],
                    seam_cut=z["seam_cut"],
                    wall_cut=z["wall_cut"],
                    patches=int(z["patches"]),
                    hard_mismatch=None if np.isnan(hm) else hm,
                    table=GrainTable(cols) if cols else None,
                    resimulated=int(z["resimulated"]) if "resimulated" in z.files else 0,
                    smoothed=int(z["smoothed"]) if "smoothed" in z.files else 0,
                    template=tuple(int(v) for v in z["template"]) if "template" in z.files else None,
                    overlap=tuple(int(v) for v in z["overlap"]) if "overlap" in z.files else None,
                    relabel=str(z["relabel"]) if "relabel" in z.files else "",
                )
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a grainforge pack file ({type(exc).__name__}: {exc})") from exc

    def __repr__(self) -> str:
        return (
            f"Pack(shape={self.labels.shape}, grains={self.n_grains}, porosity={self.porosity:.4f}, "
            f"seam_cut={int(self.seam_cut.sum())}, wall_cut={int(self.wall_cut.sum())}, "
            f"patches={self.patches}, resimulated={self.resimulated}, smoothed={self.smoothed})"
        )


def with_labels(pack, labels) -> "Pack":
    """The pack with new grain labels (same grid, mask and maps), its seam and wall flags recomputed and
    no descriptor table (it was the old grains').

    Parameters
    ----------
    pack : Pack
        The generated pack.
    labels : ndarray of int
        On the pack's grid.

    Returns
    -------
    Pack
    """
    from dataclasses import replace

    labels = np.asarray(labels, np.int32)
    return replace(
        pack, labels=labels, seam_cut=seam_flags(labels, pack.seam), wall_cut=wall_flags(labels, pack.mask), table=None
    )
