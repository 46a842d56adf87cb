"""The segment stage's adapter: labels, the grain table and the sample of the scan."""

from __future__ import annotations

import logging

from ...errors import SceneError
from ..table import COUNT, NONNEGATIVE, POSITIVE, Param, Stage, between

__all__ = ["check_segment_words", "SEGMENT_STAGE"]

log = logging.getLogger(__name__)


def _run_segment(params, inputs, workdir, ctx):
    from ...io.images import write_tiff
    from ...region import make_region
    from ...sample import from_segmentation
    from ...segment import check_granular, segment

    image = inputs["input"]
    region = make_region(ctx.params.get("input", {}).get("region", "all"), image.data, base=ctx.scene_dir)
    log.info("sample region: %s", region.how)
    kw = {k: v for k, v in params.items() if k not in ("include_border", "allow_few_grains", "split")}
    seg = segment(image, region=region, split_by=params["split"], **kw)
    warnings = check_granular(seg, allow_few_grains=params["allow_few_grains"], source=image.source)
    sample = from_segmentation(
        seg,
        include_border=params["include_border"],
        progress=ctx.progress,
        meta={"source": image.source, "params": params},
    )
    sample.save(workdir / "sample.npz")
    write_tiff(workdir / "labels.tif", seg.labels, spacing=seg.spacing)
    write_tiff(workdir / "binary.tif", seg.binary, spacing=seg.spacing)
    out = {
        "grains": sample.n_grains,
        "solid_fraction": sample.solid_fraction,
        "border_grains": sample.border_grains,
        "threshold": seg.threshold,
        "phases": seg.phases,
        "grain_phase": seg.grain_phase,
        "distribution_grains": int(sample.distribution_rows.sum()),
        "region": region.summary(),
        "split": seg.split,
        "denoise": seg.denoise,
    }
    if seg.trend is not None:
        out["trend"] = seg.trend.summary()
    if warnings:
        out["warnings"] = warnings
    return {"sample": out}, sample


def _load_segment(workdir, params, ctx):
    from ...sample import Sample

    return Sample.load(workdir / "sample.npz")


def check_segment_words(params) -> None:
    """Check ``[segment]``'s words (threshold, flatten, split, h, sigma) when the scene is read.

    Parameters
    ----------
    params : dict
        The [segment] parameters.

    Raises
    ------
    SceneError
        A word that is not one of the choices, naming them.
    """
    from ...grey import THRESHOLD_METHODS
    from ...segment import FLATTEN, SPLIT_BY

    allowed = {"threshold": THRESHOLD_METHODS, "flatten": FLATTEN, "split": SPLIT_BY}
    allowed.update(h=("auto",), sigma=("auto",), denoise=("auto",))
    for key, words in allowed.items():
        v = params.get(key)
        if isinstance(v, str) and v not in words:
            more = " or a number" if key in ("threshold", "h", "sigma", "denoise") else ""
            raise SceneError(f"[segment] {key} = {v!r}: must be {' / '.join(map(repr, words))}{more}")


def _check_segment(params, outputs, needed, where) -> None:
    check_segment_words(params["segment"])


SEGMENT_STAGE = Stage(
    "segment",
    ("input",),
    {
        "threshold": Param(
            "auto",
            (str, int, float, list),
            "'auto' (Otsu where the phases' peaks are separate, a Gaussian mixture where they overlap), "
            "'otsu', 'mixture', a grey value, or the grey values between the phases",
        ),
        "flatten": Param(
            "auto",
            (str,),
            "the scan's smooth intensity trend (radial, along the axes) divided out before thresholding: "
            "'auto' (where it matters against the gaps between the phases), 'none', 'always'",
        ),
        "denoise": Param(
            "auto",
            (str, int),
            "median filter size before thresholding, 0 for none; 'auto': 3, none for grains under 4 voxels "
            "in half-width",
            check=between(0, 25, whole=True),
        ),
        "invert": Param(False, (bool,), "solid is the dark phase (two phases)"),
        "phases": Param(
            2,
            (int,),
            "grey phases of the scan: 2 (grain, pore), 3 (grain, matrix, pore), ...",
            check=between(2, 5, whole=True),
        ),
        "grain_phase": Param(
            None,
            (int,),
            "which phase is grain, 0 the darkest (default: the brightest)",
            check=between(0, 4, whole=True),
        ),
        "allow_few_grains": Param(
            False,
            (bool,),
            "go on when the result does not look like a granular sample "
            "(one grain filling it, fewer than 30 whole grains, ...), with a warning",
        ),
        "fill_pores": Param(True, (bool,), "fill pores enclosed in the solid"),
        "min_size": Param(32, (int,), "smallest speck and grain kept, in voxels", check=COUNT),
        "h": Param(
            "auto",
            (str, int, float),
            "watershed seed depth in voxels: lower splits more, higher merges more; 'auto': a tenth of "
            "the grains' half-width",
            check=POSITIVE,
        ),
        "sigma": Param(
            "auto",
            (str, int, float),
            "smoothing of the distance transform before seeding, voxels; 'auto': a fifth of the grains' half-width",
            check=NONNEGATIVE,
        ),
        "split": Param(
            "auto",
            (str,),
            "'auto': touching grains part along the darker line of their contact (seeds from the grains' "
            "cores); 'distance': by the distance transform alone",
        ),
        "include_border": Param(False, (bool,), "let border-cut grains into the distributions"),
    },
    _run_segment,
    _load_segment,
    version="4",
    files={"labels": "labels.tif", "binary": "binary.tif", "descriptors": "sample.csv", "sample": "sample.npz"},
    check=_check_segment,
)
