"""The flow stage's adapter: permeability of the scan and the pack (and the settled interior)."""

from __future__ import annotations

from ...errors import SceneError
from ...io.atomic import write_json
from ..outputs import SETTLE_OUTPUTS
from ..table import POSITIVE, Param, Stage, between
from .bodies import BODY_SOURCES

__all__ = ["settled_flow", "flow_source_name", "flow_needs", "FLOW_STAGE"]


def _run_flow(params, inputs, workdir, ctx):
    """Permeability per axis of the scan and of the pack (`grainforge.flow.compare`)."""
    from ...flow import compare

    source = flow_source_name(ctx.params)
    pack = inputs[BODY_SOURCES[source]]
    out = {
        "source": source,
        **compare(inputs["segment"], pack, unit=float(params["unit"]), subvolume=params["subvolume"]),
    }
    if "settle" in inputs:  # the settled pack's interior beside the scan and the pack it was built from
        out.update(settled_flow(inputs["settle"], out, float(params["unit"])))
    write_json(workdir / "flow.json", out)
    summary = {k: v for k, v in out.items() if k != "k_scan_subvolumes"}
    return {"flow": summary}, out


def settled_flow(settled, compared, unit) -> dict:
    """Permeability of the settled pack's interior against the scan's.

    Parameters
    ----------
    settled : Settled
        The settle stage's artefact (its labels at rest and container).
    compared : dict
        The flow stage's results for the scan (its permeability and sub-volume spread).
    unit : float
        Metres per length unit.

    Returns
    -------
    dict
        The settled interior's permeability and its ratio to the scan's (`grainforge.settle.interior_pores`).
    """
    import numpy as np

    from ...flow import permeability
    from ...settle import interior_pores

    spacing = settled.spacing
    pore = interior_pores(settled.voxels, settled.container, spacing, settled.bodies)
    if min(pore.shape) < 8:
        return {"k_settled": None, "k_settled_rel_error": None, "settled_box": list(pore.shape)}
    k = permeability(pore, spacing=np.asarray(spacing, float) * unit)
    scan = compared["k_scan"]
    return {
        "k_settled": k.k,
        "k_settled_rel_error": {a: (k.k[a] / scan[a] - 1) if scan[a] > 0 else None for a in scan},
        "porosity_settled": k.porosity,
        "settled_box": list(pore.shape),
        "pores_settled": k.pores,
    }


def flow_source_name(scene_params) -> str:
    """Which pack ``[flow]`` measures.

    Parameters
    ----------
    scene_params : dict
        Every stage's parameters.

    Returns
    -------
    str
        'pack' or 'refined'; 'auto' is the [bodies] source when that is a generated pack (the pack the scene goes
        on with), else the pack as generated.
    """
    src = scene_params["flow"]["source"]
    if src == "auto":
        src = scene_params["bodies"]["source"]
        return src if src in ("pack", "refined") else "pack"
    if src not in ("pack", "refined"):
        raise SceneError(f"[flow] source must be 'auto', 'pack' (as generated) or 'refined', got {src!r}")
    return src


def flow_needs(params):
    """The stage whose pack ``[flow]`` measures.

    Parameters
    ----------
    params : dict
        Every stage's parameters.

    Returns
    -------
    tuple of str
        ``('generate',)`` or ``('refine',)``.
    """
    return (BODY_SOURCES[flow_source_name(params)],)


def _check_flow(params, outputs, needed, where) -> None:
    """[flow] unit: a number, or 'settle' (resolved to the [settle] unit)."""
    if params["flow"]["unit"] == "settle":
        params["flow"]["unit"] = params["settle"]["unit"]
    elif isinstance(params["flow"]["unit"], str):
        raise SceneError(f"{where}[flow] unit must be a number (metres) or 'settle', got {params['flow']['unit']!r}")


FLOW_STAGE = Stage(
    "flow",
    ("segment",),
    {
        "source": Param(
            "auto",
            (str,),
            "the pack measured: 'pack' (as generated), 'refined', or 'auto' "
            "(the [bodies] source when it is one of these, else 'pack')",
        ),
        "unit": Param(
            "settle", (str, int, float), "metres per length unit of the scan ('settle': [settle] unit)", check=POSITIVE
        ),
        "subvolume": Param(
            64,
            (int,),
            "side, voxels, of the scan's 8 corner sub-volumes whose spread of k "
            "is the scale the pack is judged against (0: none)",
            check=between(0, None, whole=True),
        ),
    },
    _run_flow,
    None,
    # a scene that settles also gets the settled interior's permeability (never a settle for flow alone)
    optional={o: "settle" for o in SETTLE_OUTPUTS},
    needs_from=flow_needs,
    version="3",
    files={"flow": "flow.json"},
    check=_check_flow,
)
