"""Every stage adapter, in the order a scene lists them: `STAGES`, and the scene's top-level keys."""

from __future__ import annotations

from ..outputs import OUTPUTS
from ..table import Stage
from .bodies import BODIES_STAGE
from .check import CHECK_STAGE
from .export import EXPORT_STAGE
from .flow import FLOW_STAGE
from .generate import GENERATE_STAGE
from .input import INPUT_STAGE
from .mismatch import MISMATCH_STAGE
from .refine import REFINE_STAGE
from .report import REPORT_STAGE
from .segment import SEGMENT_STAGE
from .settle import SETTLE_STAGE
from .study import STUDY_STAGE

__all__ = ["STAGES", "RANGES", "PLANNED", "TOP_KEYS", "stage_needs", "needed_stages"]

STAGES: dict[str, Stage] = {
    s.name: s
    for s in [
        INPUT_STAGE,
        SEGMENT_STAGE,
        GENERATE_STAGE,
        BODIES_STAGE,
        SETTLE_STAGE,
        CHECK_STAGE,
        STUDY_STAGE,
        EXPORT_STAGE,
        MISMATCH_STAGE,
        REFINE_STAGE,
        FLOW_STAGE,
        REPORT_STAGE,
    ]
}

#: the range check of every numeric scene key, (stage, key) -> check (each stage's row holds its own)
RANGES = {(s.name, k): p.check for s in STAGES.values() for k, p in s.params.items() if p.check is not None}

#: stages named by the design that later versions add; a scene naming them gets a clear error
PLANNED: tuple[str, ...] = ()

TOP_KEYS = {"output", "outputs", "parallel", *STAGES}


def stage_needs(name: str, outputs, params=None) -> tuple[str, ...]:
    """The stages stage ``name`` reads.

    Parameters
    ----------
    name : str
        A stage of `STAGES`.
    outputs : collection of str
        The scene's outputs (an optional input is read only when one of them asks for it).
    params : dict, optional
        Every stage's parameters, for needs a parameter chooses (``[bodies] source``).

    Returns
    -------
    tuple of str
        Its fixed needs, then the optional ones and the chosen ones.
    """
    stage = STAGES[name]
    extra = tuple(dep for out, dep in stage.optional.items() if out in outputs)
    if stage.needs_from is not None and params is not None:
        extra += tuple(stage.needs_from(params))
    return tuple(dict.fromkeys(stage.needs + extra))


def needed_stages(outputs, params=None) -> list[str]:
    """The stages a scene's outputs need.

    Parameters
    ----------
    outputs : collection of str
        Output names of `OUTPUTS`.
    params : dict, optional
        Every stage's parameters (needs chosen by parameters).

    Returns
    -------
    list of str
        Stage names, each after every stage it reads.
    """
    order: list[str] = []

    def visit(name):
        if name in order or not name:
            return
        for dep in stage_needs(name, outputs, params):
            visit(dep)
        order.append(name)

    for o in outputs:
        visit(OUTPUTS[o][0])
    if not order:  # a scene that asks only for the summary still reads and segments
        visit("segment")
    return order
