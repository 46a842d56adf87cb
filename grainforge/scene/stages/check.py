"""The check stage's adapter: python-fcl's overlap proof of the settled pack."""

from __future__ import annotations

from ...io.atomic import write_json
from ..table import NUM, Param, Stage, between

__all__ = ["CHECK_STAGE"]


def _run_check(params, inputs, workdir, ctx):
    from ...check import check

    res = check(inputs["settle"].bodies, inputs["settle"].container, tolerance=params["tolerance"])
    rows = {
        "pairs": res.pairs.tolist(),
        "depth_over_deq": res.depth_over_deq.tolist(),
        "outside": res.outside.tolist(),
        **res.summary(),
    }

    write_json(workdir / "check.json", rows)
    return {"check": res.summary()}, res


CHECK_STAGE = Stage(
    "check",
    ("settle",),
    {
        "tolerance": Param(
            0.01, NUM, "allowed penetration over the smaller equivalent diameter", check=between(0, 1, lo_open=True)
        )
    },
    _run_check,
    None,
    files={"check": "check.json"},
)
