"""The mismatch stage's adapter: the defect map of the generated pack."""

from __future__ import annotations

from ..table import NUM, Param, Stage, between

__all__ = ["MISMATCH_STAGE"]


def _run_mismatch(params, inputs, workdir, ctx):
    from ...io.images import write_tiff
    from ...mismatch import find_defects

    sample, pack = inputs["segment"], inputs["generate"]
    d = find_defects(sample, pack, quantile=params["quantile"], table=pack.table)  # the generate stage's table
    d.to_csv(workdir / "defects.csv")
    d.save(workdir / "defects.npz")
    write_tiff(workdir / "error_map.tif", d.error_map)
    return {"mismatch": d.summary()}, d


def _load_mismatch(workdir, params, ctx):
    from ...mismatch import Defects

    return Defects.load(workdir / "defects.npz")


MISMATCH_STAGE = Stage(
    "mismatch",
    ("segment", "generate"),
    {
        "quantile": Param(
            0.05,
            NUM,
            "false-alarm rate on real grains: a pack grain is a shape outlier below this "
            "quantile of the scan's own log densities, fused beyond its waist-depth quantile",
            check=between(0, 0.5, lo_open=True),
        )
    },
    _run_mismatch,
    _load_mismatch,
    version="3",
    files={"defects": "defects.csv", "error_map": "error_map.tif"},
)
