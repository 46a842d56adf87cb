"""A chosen interior porosity by the friction during deposition: `settle_to_porosity`, one pour of its search
(`deposit`), `PorosityTarget`."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from .measure import SettledPack, measure_settled
from .run import settle, settle_options

__all__ = ["settle_to_porosity", "deposit", "PorosityTarget", "FRICTION_MAX"]

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------------------------
# a chosen porosity
# ----------------------------------------------------------------------------------------------
#: the deposition friction is searched in [0, FRICTION_MAX]
FRICTION_MAX = 1.0


def _next_friction(tries, target: float) -> float:
    """The deposition friction to pour next, from the (mu_d, interior porosity) tries that lie on both sides of
    ``target``: interpolated in the friction bracket (the highest friction that came out below the target, and
    the lowest higher one above it: a small pack's porosity is noisy, not always monotone in mu_d), kept off
    the bracket's ends, never a friction already poured."""
    lo = max((t for t in tries if t[1] < target), key=lambda t: t[0])
    higher = [t for t in tries if t[1] > target and t[0] > lo[0]]
    hi = min(higher or [t for t in tries if t[1] > target], key=lambda t: t[0])
    w = (target - lo[1]) / (hi[1] - lo[1]) if hi[1] > lo[1] and higher else 0.5
    mu = lo[0] + min(max(w, 0.1), 0.9) * (hi[0] - lo[0])
    if min(abs(mu - t[0]) for t in tries) < 1e-3 * FRICTION_MAX:
        mu = 0.5 * (lo[0] + hi[0])
    return float(mu)


def deposit(
    bodies, container, labels, spacing, friction: float, *, workdir, scan=None, check_tolerance: float = 0.01,
    **settle_args,
) -> SettledPack:  # fmt: skip
    """One try of `settle_to_porosity`: settle with the deposition friction ``friction`` in place of the
    material's, and measure the pack at rest (`measure_settled`), its friction not yet restored.

    Parameters
    ----------
    bodies, container, labels, spacing, workdir, scan, check_tolerance, **settle_args
        As in `settle_to_porosity`.
    friction : float
        The deposition friction mu_d, at least 0.

    Returns
    -------
    SettledPack
        Its measures add ``deposition_friction``.
    """
    if not (isinstance(friction, (int, float)) and math.isfinite(friction) and friction >= 0):
        raise InputError(f"the deposition friction must be a number >= 0, got {friction!r}")
    o, rest = settle_options(settle_args)
    o = replace(o, material=replace(o.material, friction=float(friction)))
    res = settle(bodies, container, workdir=workdir, options=o, spacing=spacing, **rest)
    packed = measure_settled(res, bodies, container, labels, spacing, scan=scan, tolerance=check_tolerance)
    packed.measures["deposition_friction"] = float(friction)
    return packed


@dataclass(frozen=True)
class PorosityTarget:
    """An interior porosity to reach by the deposition friction, checked when made.

    Parameters
    ----------
    porosity : float
        The interior porosity wanted, in (0, 1).
    tolerance : float
        How close the interior porosity must come, in (0, 0.5).
    max_tries : int
        New pours at most, at least 2.
    """

    porosity: float
    tolerance: float = 0.01
    max_tries: int = 6

    def __post_init__(self):
        v = self.porosity
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 < v < 1):
            raise InputError(f"porosity must be a number in (0, 1), got {v!r}")
        t = self.tolerance
        if not (isinstance(t, (int, float)) and math.isfinite(t) and 0 < t < 0.5):
            raise InputError(f"porosity_tolerance must be a positive number below 0.5, got {t!r}")
        if int(self.max_tries) < 2:
            raise InputError(f"max_tries must be at least 2, got {self.max_tries!r}")


def _search_friction(pour, tries: list, goal: PorosityTarget, friction: float) -> bool:
    """Pour until a try meets ``goal``: the material's ``friction``, then the end of [0, `FRICTION_MAX`] toward
    the target, then `_next_friction` in the bracket. ``pour(mu)`` returns the interior porosity and appends
    the try to ``tries`` (mu_d, porosity, pack). Returns whether the target lies within what the range reaches."""
    target, tolerance = goal.porosity, goal.tolerance

    def met():
        return any(abs(t[1] - target) <= tolerance for t in tries)

    n0 = len(tries)
    por = pour(float(friction))
    if met():
        return True
    end = 0.0 if target < por else FRICTION_MAX
    por_end = pour(end)
    if (target < por_end - tolerance and end == 0.0) or (target > por_end + tolerance and end > 0):
        return False
    while not met() and len(tries) - n0 < int(goal.max_tries):
        pour(_next_friction([(t[0], t[1]) for t in tries], target))
    return True


def _warn_unmet(goal: PorosityTarget, reached: float, best, tries, reachable: bool, friction: float) -> None:
    """The warning of a search whose restored pack is not within the tolerance, naming why."""
    mu_d, por_d, _ = best
    if abs(por_d - goal.porosity) <= goal.tolerance:
        why = (
            f"a pour with deposition friction {mu_d:g} reached {por_d:.4f}, and restoring the material's friction "
            f"{friction:g} moved the interior to {reached:.4f} (the pack does not hold that porosity at "
            "its own friction)"
        )
    elif not reachable:
        why = "the target lies beyond what deposition frictions 0 to 1 give"
    else:
        why = f"not reached in {len(tries)} pours"
    low, high = min(tries, key=lambda t: t[1]), max(tries, key=lambda t: t[1])
    log.warning(
        "porosity target %.4f: the interior reached %.4f: %s; the pours reached %.4f (deposition friction %.3g) "
        "to %.4f (%.3g)",
        goal.porosity, reached, why, low[1], low[0], high[1], high[0],
    )  # fmt: skip


def settle_to_porosity(
    bodies, container, labels, spacing, target, *, workdir, scan=None, check_tolerance: float = 0.01, pours=None,
    **settle_args,
) -> SettledPack:  # fmt: skip
    """Settle to a chosen interior porosity by the friction during deposition.

    The bodies are settled (`settle`, from the options' ``start``) with a deposition friction mu_d in place of
    the material's, then, from where they came to rest, settled again with the material's own friction:
    a lower mu_d lets grains slide into a denser pack, a higher one holds a looser one (the densification by
    low friction during deposition of DEM sample preparation). mu_d is searched in [0, `FRICTION_MAX`]: the
    material's friction first, then the end of the range toward the target, then by interpolation between
    the two tries that bracket it in friction (the interior porosity of `measure_settled` grows with mu_d;
    where a small pack's noise breaks that, the bracket is the highest friction below the target and the lowest
    higher one above it, and no friction is poured twice), until the interior porosity is within the target's
    tolerance or its ``max_tries`` pours are done. A target beyond what mu_d = 0 or `FRICTION_MAX` reaches ends
    with a warning that names the porosity reached.

    Parameters
    ----------
    bodies : BodySet
        In the pack's length unit.
    container : Container
        In the same unit.
    labels : ndarray of int, (z, y, x)
        The image the bodies were built from.
    spacing : sequence of 3 float
        Its voxel size.
    target : float or PorosityTarget
        The interior porosity wanted, in (0, 1) (a float: tolerance 0.01, at most 6 new pours).
    workdir : path-like
        One folder per try and one for the restore run are made in it.
    scan : Sample, optional
        The scan, for the settled pack's statistics against it.
    check_tolerance : float
        The overlap check's tolerance (over the smaller equivalent diameter).
    pours : list of (float, SettledPack), optional
        Pours of the same bodies into the same container from the same start already made, each with its
        deposition friction (before the material's friction is restored): read as tries, never poured again,
        and this call's pours are appended to the list. A study of several targets shares one list, so the
        range's ends are poured once.
    **settle_args
        Keywords of `settle`: ``options`` and `SettleOptions` fields (``engine``, ``start``, ``unit``,
        ``material`` (its friction is the one restored after deposition), ``max_steps``, ...), ``rng``.

    Returns
    -------
    SettledPack
        Its measures add ``porosity_target``, ``porosity_reached`` (the interior's), ``deposition_friction``,
        ``porosity_tries`` (each try's mu_d and interior porosity) and ``porosity_reachable``.
    """
    goal = target if isinstance(target, PorosityTarget) else PorosityTarget(target)
    o, rest = settle_options(settle_args)
    workdir = Path(workdir)
    sp = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing, float), (3,)))
    shared = [] if pours is None else pours

    tries = [(float(mu), float(p.measures["porosity_interior"]), p) for mu, p in shared]  # (mu_d, porosity, pack)

    def pour(mu):
        for t in tries:
            if abs(t[0] - mu) < 1e-9:
                return t[1]
        packed = deposit(
            bodies, container, labels, sp, mu, scan=scan, check_tolerance=check_tolerance,
            workdir=workdir / f"try{len(tries)}", options=o, **rest,
        )  # fmt: skip
        por = float(packed.measures["porosity_interior"])
        log.info("deposition friction %.3g: interior porosity %.4f (target %.4f)", mu, por, goal.porosity)
        tries.append((mu, por, packed))
        shared.append((mu, packed))
        return por

    reachable = _search_friction(pour, tries, goal, o.material.friction)
    best = min(tries, key=lambda t: abs(t[1] - goal.porosity))
    packed = best[2]
    # the material's own friction back, from where the chosen try came to rest
    res = settle(bodies, container, workdir=workdir / "restore", options=o, spacing=sp, poses=packed.result.poses)
    res = replace(
        res, start=packed.result.start, start_poses=packed.result.start_poses, relaxation=packed.result.relaxation
    )
    final = measure_settled(res, bodies, container, labels, sp, scan=scan, tolerance=check_tolerance)
    reached = float(final.measures["porosity_interior"])
    if abs(reached - goal.porosity) > goal.tolerance:
        _warn_unmet(goal, reached, best, tries, reachable, o.material.friction)
    final.measures.update(
        porosity_target=float(goal.porosity),
        porosity_reached=reached,
        deposition_friction=float(best[0]),
        porosity_tries=[[float(m), float(q)] for m, q, _ in tries],
        porosity_reachable=bool(reachable and abs(reached - goal.porosity) <= goal.tolerance),
        steps_total=int(sum(t[2].result.steps for t in tries) + res.steps),
    )
    return final
