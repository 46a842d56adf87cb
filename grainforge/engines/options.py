"""What a settle and a deck are asked to do, as frozen options checked when made.

`SettleOptions` travels from the scene (or a script) through `grainforge.settle` to an engine's ``settle``;
`DeckOptions` is what every engine's ``write_deck`` takes (`SettleOptions.deck` gives the one a settle run
writes). A bad value is an `InputError` naming the option and its range when the object is made, before any
work.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputError
from ..options import with_fields
from .physics import GRAVITY, Material

__all__ = ["ENGINES", "START", "STUDIES", "SettleOptions", "DeckOptions", "check_steps", "with_fields"]

#: the engines that settle packs and take decks
ENGINES = ("yade", "liggghts", "lammps")
#: a settle's starts: from the generated arrangement, or poured from a loose cloud
START = ("generated", "pour")
#: what a YADE deck runs
STUDIES = ("settle", "compression")


def check_steps(max_steps: int, check_every: int, where: str = "") -> None:
    """Check that the settled test can be met within ``max_steps``.

    Two calm checks in a row, ``check_every`` steps apart, need ``max_steps >= 2 * check_every``.

    Parameters
    ----------
    max_steps : int
        The run's step limit.
    check_every : int
        Steps between the settled checks.
    where : str
        A prefix for the message (the scene file).

    Raises
    ------
    InputError
        Either is not a whole number of at least 1, or two checks do not fit in the run.
    """
    for name, v in (("max_steps", max_steps), ("check_every", check_every)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{where}[settle] {name} must be a whole number of steps, at least 1, got {v!r}")
    if max_steps < 2 * check_every:
        raise InputError(
            f"{where}[settle] max_steps = {max_steps} is less than two checks of check_every = {check_every} "
            f"steps: a run settles at two calm checks in a row, so it could never be found settled; give "
            f"check_every at most {max(1, max_steps // 2)} or max_steps at least {2 * check_every}"
        )


def _positive(name: str, v, *, optional: bool = False, zero: bool = False) -> None:
    if v is None and optional:
        return
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or v < 0 or (v == 0 and not zero):
        what = "at least 0" if zero else "more than 0"
        raise InputError(f"{name} must be a finite number {what}, got {v!r}")


@dataclass(frozen=True)
class DeckOptions:
    """What an engine's deck runs: the material, the timestep, the study and its settled test.

    Parameters
    ----------
    material : Material
        The contact material (its ``young`` the engine's own law's modulus).
    unit : float
        Metres per length unit of the pack (decks run in SI or a LAMMPS unit system).
    study : {"settle", "compression"}
        YADE's study: gravity until settled, or a plate pressed down after it (LIGGGHTS and LAMMPS settle).
    gravity : float
        m/s^2, at least 0.
    steps : int
        The run's step limit.
    dt : float, optional
        A fixed timestep, s (capped at `grainforge.engines.physics.MAX_DT_FACTOR` of the Rayleigh time unless
        ``unsafe_dt``); default ``dt_factor`` of it.
    dt_factor : float
        The timestep over the Rayleigh time of the smallest member sphere, in (0, 1).
    unsafe_dt : bool
        Keep a ``dt`` above the cap.
    damping : float
        YADE's non-viscous damping, in [0, 1) (LIGGGHTS and LAMMPS dissipate by restitution).
    check_every : int
        Steps between the settled checks.
    unbalanced : float
        YADE's settled test: the unbalanced force ratio below it.
    kinetic : float
        Settled when the kinetic energy over (total mass x g x mean equivalent diameter) is below it, at two
        checks in a row.
    v0 : float
        Initial downward speed of every body, m/s, at least 0.
    strain, strain_rate : float
        The compression study's axial strain, in (0, 1), and rate (the plate's speed over the pack's height, 1/s).
    body_damping : float, optional
        LAMMPS: the bodies' velocities damped with this time constant, s (``fix rigid/small``'s Langevin
        drag at zero temperature, m / t on every body); None: none (the contacts' damping alone).
    """

    material: Material = field(default_factory=Material)
    unit: float = 1.0
    study: str = "settle"
    gravity: float = GRAVITY
    steps: int = 100000
    dt: float | None = None
    dt_factor: float = 0.2
    unsafe_dt: bool = False
    damping: float = 0.4
    check_every: int = 1000
    unbalanced: float = 0.01
    kinetic: float = 1e-5
    v0: float = 0.0
    strain: float = 0.02
    strain_rate: float = 0.5
    body_damping: float | None = None

    def __post_init__(self):
        if not isinstance(self.material, Material):
            raise InputError(f"material must be a Material, got {type(self.material).__name__}")
        _positive("unit (metres per length unit)", self.unit)
        if self.study not in STUDIES:
            raise InputError(f"study must be one of {', '.join(STUDIES)}, got {self.study!r}")
        _positive("gravity", self.gravity, zero=True)
        _positive("v0 (a downward speed, m/s)", self.v0, zero=True)
        _positive("dt", self.dt, optional=True)
        _positive("body_damping (a time, s)", self.body_damping, optional=True)
        for name in ("unbalanced", "kinetic", "strain_rate"):
            _positive(name, getattr(self, name))
        if not 0 < self.dt_factor < 1:
            raise InputError(f"dt_factor must be in (0, 1), got {self.dt_factor!r}")
        if not 0 <= self.damping < 1:
            raise InputError(f"damping must be in [0, 1), got {self.damping!r}")
        if not 0 < self.strain < 1:
            raise InputError(f"strain must be in (0, 1), got {self.strain!r}")
        for name in ("steps", "check_every"):  # a deck may run fewer steps than two checks (a short trial run)
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"{name} must be a whole number of steps, at least 1, got {v!r}")

    def summary(self) -> dict:
        """The options as plain values (the material as a dict), for a deck's config or a log."""
        return asdict(self)


@dataclass(frozen=True)
class SettleOptions:
    """How a pack is settled: the engine, its start, the material, the settled test, the run's limits.

    Parameters
    ----------
    engine : {"yade", "liggghts", "lammps"}
        The DEM engine.
    start : {"pour", "generated"}
        ``"pour"``: from a loose cloud above the container. ``"generated"``: every body at its grain's place
        in the image it was built from, the overlaps of neighbouring clumps removed first.
    unit : float
        Metres per length unit of the pack (the engine runs in SI).
    material : Material
        The contact material.
    damping : float
        YADE's non-viscous damping, in [0, 1); LIGGGHTS and LAMMPS use the restitution coefficient instead.
    dt_factor : float
        Timestep over the Rayleigh time of the smallest member sphere.
    dt : float, optional
        A fixed timestep, s (capped unless ``unsafe_dt``).
    unsafe_dt : bool
        Keep a ``dt`` above the cap.
    max_steps : int
        A run that reaches it is reported as not settled (``settled = False``), never an error.
    check_every : int
        Steps between the settled checks.
    unbalanced, kinetic : float
        Settled when YADE's unbalanced force ratio is below ``unbalanced`` and the kinetic energy over
        (total mass x g x mean equivalent diameter) below ``kinetic``, at two checks in a row.
    threads : int or "auto"
        YADE's OpenMP threads ("auto": the cores no other process keeps busy).
    ranks : int, optional
        LAMMPS' MPI ranks (default: the cores this process may use).
    oversubscribe : bool
        Keep ``threads`` and ``ranks`` above the CPUs this process may use (otherwise lowered, with a warning).
    v0 : float
        Initial downward speed of the cloud, m/s (0 drops it from rest).
    timeout : float, optional
        Seconds before the engine is stopped (an `EngineError`).
    stall : float, optional
        Seconds without output from the engine before it is stopped as hung (default
        `grainforge.engines.STALL`).
    executable : path-like, optional
        The engine's program instead of the one found on PATH.
    progress : bool
        A progress bar over the engine's steps.
    profile : bool
        YADE's per-engine timing into the result's ``costs`` (LIGGGHTS and LAMMPS always give their log's
        breakdown).
    body_damping : float, optional
        LAMMPS: a drag on the bodies with this time constant, s, while they settle (`DeckOptions`); None: none.
    """

    engine: str = "yade"
    start: str = "pour"
    unit: float = 1.0
    material: Material = field(default_factory=Material)
    damping: float = 0.4
    dt_factor: float = 0.2
    dt: float | None = None
    unsafe_dt: bool = False
    max_steps: int = 200000
    check_every: int = 1000
    unbalanced: float = 0.01
    kinetic: float = 1e-5
    threads: int | str = 1
    ranks: int | None = None
    oversubscribe: bool = False
    v0: float = 0.0
    timeout: float | None = None
    stall: float | None = None
    executable: str | None = None
    progress: bool = False
    profile: bool = False
    body_damping: float | None = None

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise InputError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.start not in START:
            raise InputError(f"start must be one of {', '.join(START)}, got {self.start!r}")
        _positive("unit (metres per length unit)", self.unit)
        for name in ("timeout", "stall"):
            _positive(f"{name} (seconds)", getattr(self, name), optional=True)
        if self.threads != "auto" and not (isinstance(self.threads, (int, np.integer)) and self.threads >= 1):
            raise InputError(f"threads must be a whole number of at least 1 or 'auto', got {self.threads!r}")
        if self.ranks is not None and not (isinstance(self.ranks, (int, np.integer)) and self.ranks >= 1):
            raise InputError(f"ranks must be a whole number of at least 1, got {self.ranks!r}")
        check_steps(self.max_steps, self.check_every)
        self.deck()  # the deck's checks: material, damping, timestep, kinetic ...

    def deck(self, dt: float | None = None) -> DeckOptions:
        """The deck options of a settle run.

        Parameters
        ----------
        dt : float, optional
            The run's timestep, s (default: these options' ``dt``, or the factor's).

        Returns
        -------
        DeckOptions
            Gravity, study 'settle', ``steps = max_steps``.
        """
        return DeckOptions(
            material=self.material,
            unit=self.unit,
            steps=self.max_steps,
            dt=self.dt if dt is None else dt,
            dt_factor=self.dt_factor,
            unsafe_dt=self.unsafe_dt,
            damping=self.damping,
            check_every=self.check_every,
            unbalanced=self.unbalanced,
            kinetic=self.kinetic,
            v0=self.v0,
            body_damping=self.body_damping,
        )
