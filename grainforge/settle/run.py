"""`settle`: the start, the timestep, the engine's run through `grainforge.engines.engine_module`, the poses
back (`SettleResult`), and what the run says about its pace."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np

from ..engines import engine_module
from ..engines.options import SettleOptions, with_fields
from ..engines.physics import body_timestep, check_level_set_engine, write_poses
from .start import Relaxation, start_poses

__all__ = ["SettleResult", "settle", "settle_options"]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# the engine's run
# ----------------------------------------------------------------------------------------------
@dataclass
class SettleResult:
    """A settling run: the final ``poses`` (pack units; NaN for bodies the engine lost), whether it
    ``settled``, its ``steps``, engine ``seconds`` and timestep ``dt`` (s), the bodies ``escaped`` (lost or
    out of the container), the settled test's ``history``, warnings (``messages``), the engine's ``log`` and,
    where the engine says, where its time went (``costs``: `grainforge.engines.process.log_costs`; YADE's
    with ``profile``)."""

    engine: str
    poses: np.ndarray
    settled: bool
    steps: int
    seconds: float
    dt: float
    escaped: np.ndarray  # indices of bodies the engine lost or that left the container
    history: dict = field(default_factory=dict)
    messages: list = field(default_factory=list)
    log: str = ""
    unit: float = 1.0
    lost: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # bodies the engine lost (non-finite)
    start: str = "pour"
    start_poses: np.ndarray | None = None  # where the dynamics began (after `relax` for "generated")
    relaxation: Relaxation | None = None
    costs: dict = field(default_factory=dict)  # where the engine's time went, when it says (LAMMPS)
    pace: dict = field(default_factory=dict)  # "threads" (YADE) or MPI "ranks" (LAMMPS), "sphere_steps_per_second"

    def summary(self) -> dict:
        """The run's figures: start, engine, settled, steps, timestep, bodies lost or escaped, seconds."""
        out = {
            "start": self.start,
            "engine": self.engine,
            "settled": bool(self.settled),
            "steps": int(self.steps),
            "dt": self.dt,
            "escaped": int(len(self.escaped)),
            "lost": int(len(self.lost)),
            "engine_seconds": self.seconds,
            "messages": self.messages,
        }
        if self.relaxation is not None:
            out.update(self.relaxation.summary())
        if self.costs:
            out["engine_costs"] = self.costs
        out.update(self.pace)
        return out


def settle(
    bodies, container, *, workdir, options: SettleOptions | None = None, spacing=None, poses=None, rng=None, **fields
) -> SettleResult:
    """Settle ``bodies`` into ``container`` with a real DEM engine.

    Parameters
    ----------
    bodies : BodySet
        In the pack's length unit (``options.unit`` metres per length unit; the engine runs in SI).
    container : Container
        In the same unit.
    workdir : path-like
        The engine's folder (its deck, log and poses).
    options : SettleOptions, optional
        The engine, the start, the material, the settled test and the run's limits; default `SettleOptions()`.
        ``start = "pour"``: from a loose cloud (`cloud`) above the container; ``"generated"``: every body at its
        grain's place in the image it was built from (`build_poses`; that image's ``spacing`` needed), the
        overlaps of neighbouring clumps removed first (`relax`), then gravity to rest.
    spacing : sequence of 3 float, optional
        The voxel size of the image the bodies were built from (the generated start).
    poses : ndarray, shape (n, 7), optional
        Start from these poses instead (a pack already at rest, without overlaps); ``options.start`` names
        how they were first made.
    rng : None, int or numpy.random.Generator
        The cloud's order and orientations.
    **fields
        `SettleOptions` fields to replace (``engine="lammps"``, ``unit=1e-3``, ``material=...``, ...).

    Returns
    -------
    SettleResult
        The poses at rest; bodies the engine lost (non-finite state) get NaN poses and are listed in
        ``escaped`` with those that left the container (`SettleResult.lost` names the first kind).
    """
    o = with_fields(SettleOptions, options, fields)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    check_level_set_engine(bodies, o.engine)
    poses0, top, relaxation = start_poses(bodies, container, o.start, spacing=spacing, poses=poses, rng=rng)
    unit = o.unit
    step, msg = body_timestep(bodies, o.material, unit, dt=o.dt, dt_factor=o.dt_factor, unsafe_dt=o.unsafe_dt)
    messages = [msg] if msg else []
    t0 = time.perf_counter()
    res, run = engine_module(o.engine).settle(bodies, container, poses0, workdir, o, dt=step, top=top)
    poses = np.asarray(res["poses"], float)
    seconds = time.perf_counter() - t0
    pace = _pace(o.engine, res, run, len(bodies.radii), seconds)
    lost = set(res.get("lost", [])) | set(np.flatnonzero(~np.all(np.isfinite(poses), axis=1)).tolist())
    poses[sorted(lost)] = np.nan
    poses[:, :3] /= unit
    with np.errstate(invalid="ignore"):
        outside = ~container.contains(np.nan_to_num(poses[:, :3], nan=np.inf), top=np.inf)
    escaped = np.array(sorted(lost | set(np.flatnonzero(outside).tolist())), int)
    write_poses(workdir / "poses.csv", poses)
    return SettleResult(
        engine=o.engine,
        poses=poses,
        settled=bool(res["settled"]) and not lost,
        steps=int(res["steps"]),
        seconds=seconds,
        dt=step,
        escaped=escaped,
        history=res.get("history", {}),
        messages=messages,
        log=str(run.log),
        unit=unit,
        lost=np.array(sorted(lost), int),
        start=o.start,
        start_poses=np.array(poses0, float),
        relaxation=relaxation,
        costs=res.get("costs", {}),
        pace=pace,
    )


def _pace(engine: str, res: dict, run, spheres: int, seconds: float) -> dict:
    """How fast a settle ran: its threads or ranks, sphere-steps per second, the share of those cores the
    engine's processes used (CPU over wall time), the cores other processes kept busy meanwhile (a warning
    over half a core), and its rate over this machine's alone (`rates.rate_alone`) where ``grainforge doctor
    --rates`` measured one; said in the log."""
    from ..engines.rates import rate_alone

    parallel = {k: int(res[k]) for k in ("threads", "ranks") if k in res}
    n = next(iter(parallel.values()), 1)
    rate = float(res["steps"]) * spheres / max(seconds, 1e-9)
    out = {**parallel, "sphere_steps_per_second": rate}
    if math.isfinite(run.cpu_seconds) and run.seconds > 0:
        out["cpu_seconds"] = run.cpu_seconds
        out["cpu_share"] = run.cpu_seconds / (run.seconds * n)
    alone = rate_alone(engine, n)
    said = ""
    if alone is not None:
        out["sphere_steps_per_second_alone"] = float(alone["sphere_steps_per_second"])
        out["rate_vs_alone"] = rate / out["sphere_steps_per_second_alone"]
        said = f", {out['rate_vs_alone']:.2f} of this machine's rate alone (grainforge doctor, {alone['measured']})"
    log.info(
        "settle: %d steps of %d spheres in %.1f s with %s (%s): %.3g sphere-steps per second, %s of its cores busy%s",
        int(res["steps"]),
        spheres,
        seconds,
        engine,
        ", ".join(f"{v} {k}" for k, v in parallel.items()) or "one process",
        rate,
        f"{out['cpu_share']:.0%}" if "cpu_share" in out else "an unknown share",
        said,
    )
    others = run.others_cores
    if math.isfinite(others):
        out["others_cores"] = others
        if others > 0.5:
            log.warning(
                "other processes kept %.1f cores busy on average while %s settled on %d: it ran slower than "
                "alone (a quieter machine, or fewer [settle] threads or ranks beside that work)",
                others,
                engine,
                n,
            )
    return out


def settle_options(settle_args: dict) -> tuple[SettleOptions, dict]:
    """Split keywords of `settle` into its options and the rest.

    Parameters
    ----------
    settle_args : dict
        Keywords of `settle`: ``options``, `SettleOptions` fields, and the others (``rng``, ``poses``, ...).

    Returns
    -------
    options : SettleOptions
        ``options`` (or the defaults) with the fields given replaced, checked.
    rest : dict
        The keywords that are not options.
    """
    names = {f.name for f in dataclass_fields(SettleOptions)}
    rest = {k: v for k, v in settle_args.items() if k not in names and k != "options"}
    given = {k: v for k, v in settle_args.items() if k in names}
    return with_fields(SettleOptions, settle_args.get("options"), given), rest
