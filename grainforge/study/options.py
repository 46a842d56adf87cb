"""The study's options (`StudyOptions`, checked when made) and what 'auto' gives them."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import InputError

__all__ = ["TESTS", "LAWS", "ENGINES", "StudyOptions", "YOUNG_OVER_STRESS"]

#: the mechanical tests a study runs
TESTS = ("triaxial", "oedometer", "isotropic")
#: the contact laws: Hertz-Mindlin with Coulomb friction (the law every engine shares), YADE's linear law
LAWS = ("hertz", "linear")
#: the engines that run a study: YADE (its triaxial stress controller) and LAMMPS (servoed granular wall planes)
ENGINES = ("yade", "lammps")
#: young = "auto": this many times the test's largest stress; the Hertz stiffness number
#: kappa = (E / ((1 - nu^2) 2 p))^(2/3) is then about 300: overlaps of about 0.3 % of the diameter
YOUNG_OVER_STRESS = 1e4


def _positive(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise InputError(f"[study] {name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class StudyOptions:
    """A mechanical test of a pack in a cuboid cell of six stress-controlled walls.

    Parameters
    ----------
    test : {"triaxial", "oedometer", "isotropic"}
        ``triaxial``: isotropic consolidation to ``confining``, then drained axial compression (z) at
        constant lateral stress to ``strain``; ``oedometer``: rigid lateral walls, the axial stress through
        ``stresses`` and back (``unload``); ``isotropic``: the mean stress through ``stresses``.
    confining : float
        The triaxial's confining stress, Pa.
    stresses : tuple of float
        The oedometer's axial or the isotropic test's mean stresses, Pa, increasing.
    unload : bool
        The oedometer unloads through its stresses after the largest.
    strain : float
        The triaxial's final axial strain, in (0, 1).
    inertial_number : float
        The target inertial number I = (strain rate) d50 sqrt(density / p): it sets the strain rate.
    law : {"hertz", "linear"}
        The contact law: Hertz-Mindlin with Coulomb friction, or YADE's linear law (k_n = E r).
    young : float or "auto"
        The grains' Young's modulus, Pa; "auto": `YOUNG_OVER_STRESS` times the largest stress.
    poisson, friction, density, restitution : float
        The grains' Poisson's ratio, friction coefficient, density (kg/m^3) and restitution.
    wall_friction : float
        The friction coefficient of the cell's walls.
    consolidation_friction : float or None
        The grains' friction while they consolidate (0: as dense as they pack; None: their own ``friction``);
        the shear (or the oedometer's loading) is at ``friction``.
    damping : float
        YADE's local (non-viscous) damping of the grains' motion (LAMMPS damps through its contacts).
    size : float or "auto"
        The cell's side in median grain diameters (a cube cut from the settled pack's interior); "auto":
        the largest cube at least one diameter from the container's walls, floor and the pack's top.
    tolerance : float
        A stress-controlled stage is held when every wall is this close (relative) to its target ...
    unbalanced : float
        ... and YADE's unbalanced force is below this.
    max_steps : int or "auto"
        The step limit; "auto": four times the steps the test needs at its strain rate, plus 200 000.
    threads : int or "auto"
        The engine's threads (YADE) or MPI ranks (LAMMPS).
    timeout : float or None
        Seconds before the engine is stopped.
    engine : {"yade", "lammps"}
        The engine that runs the test: YADE (``TriaxialStressController``, local damping ``damping``) or LAMMPS
        (servoed granular wall planes, Tsuji viscous damping from ``restitution``; Hertz-Mindlin only).
    """

    test: str = "triaxial"
    confining: float = 1e5
    stresses: tuple = (2.5e4, 5e4, 1e5, 2e5, 4e5)
    unload: bool = True
    strain: float = 0.2
    inertial_number: float = 1e-3
    law: str = "hertz"
    young: float | str = "auto"
    poisson: float = 0.3
    friction: float = 0.5
    density: float = 2650.0
    restitution: float = 0.5
    wall_friction: float = 0.0
    consolidation_friction: float | None = None
    damping: float = 0.2
    size: float | str = "auto"
    tolerance: float = 0.01
    unbalanced: float = 0.01
    max_steps: int | str = "auto"
    threads: int | str = "auto"
    timeout: float | None = None
    engine: str = "yade"

    def __post_init__(self):
        if self.test not in TESTS:
            raise InputError(f"[study] test must be one of {', '.join(TESTS)}, got {self.test!r}")
        if self.law not in LAWS:
            raise InputError(f"[study] law must be one of {', '.join(LAWS)}, got {self.law!r}")
        if self.engine not in ENGINES:
            raise InputError(f"[study] engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine == "lammps" and self.law != "hertz":
            raise InputError(
                f"[study] law = {self.law!r} runs in YADE only (LAMMPS has no pair style for k_n = E r): give "
                "law = 'hertz' with engine = 'lammps'"
            )
        _positive("confining", self.confining)
        stresses = tuple(self.stresses) if isinstance(self.stresses, (list, tuple)) else None
        if not stresses:
            raise InputError(f"[study] stresses must be a list of stresses in Pa, got {self.stresses!r}")
        for s in stresses:
            _positive("stresses", s)
        if any(b <= a for a, b in zip(stresses, stresses[1:])):
            raise InputError(f"[study] stresses must increase, got {list(stresses)}")
        object.__setattr__(self, "stresses", tuple(float(s) for s in stresses))
        if isinstance(self.strain, bool) or not isinstance(self.strain, (int, float)) or not 0 < self.strain < 1:
            raise InputError(
                f"[study] strain must be in (0, 1) (an axial strain, not a percentage), got {self.strain!r}"
            )
        _positive("inertial_number", self.inertial_number)
        if self.young != "auto":
            _positive("young", self.young)
        for k in ("density",):
            _positive(k, getattr(self, k))
        if not 0 <= self.poisson < 0.5:
            raise InputError(f"[study] poisson must be in [0, 0.5), got {self.poisson!r}")
        for k in ("friction", "wall_friction"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise InputError(f"[study] {k} must be a number >= 0, got {v!r}")
        c = self.consolidation_friction
        if c is not None and (
            isinstance(c, bool) or not isinstance(c, (int, float)) or not (math.isfinite(c) and c >= 0)
        ):
            raise InputError(f"[study] consolidation_friction must be a number >= 0 or none, got {c!r}")
        if not 0 < self.restitution <= 1:
            raise InputError(f"[study] restitution must be in (0, 1], got {self.restitution!r}")
        if not 0 <= self.damping < 1:
            raise InputError(f"[study] damping must be in [0, 1), got {self.damping!r}")
        if self.size != "auto":
            _positive("size", self.size)
            if self.size < 2:
                raise InputError(f"[study] size must be at least 2 grain diameters (or 'auto'), got {self.size!r}")
        for k in ("tolerance", "unbalanced"):
            v = getattr(self, k)
            _positive(k, v)
            if v >= 1:
                raise InputError(f"[study] {k} must be below 1, got {v!r}")
        if self.max_steps != "auto" and (
            isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1
        ):
            raise InputError(f"[study] max_steps must be a whole number, at least 1, or 'auto', got {self.max_steps!r}")

    @property
    def largest_stress(self) -> float:
        """The largest stress the test reaches, Pa."""
        return float(self.confining if self.test == "triaxial" else max(self.stresses))

    def young_modulus(self) -> float:
        """The grains' Young's modulus, Pa (`YOUNG_OVER_STRESS` times the largest stress for 'auto')."""
        return float(YOUNG_OVER_STRESS * self.largest_stress if self.young == "auto" else self.young)

    def strain_rate(self, d50: float) -> float:
        """The axial strain rate (1/s) for the target inertial number at the test's largest stress.

        Parameters
        ----------
        d50 : float
            The median grain diameter, metres.

        Returns
        -------
        float
        """
        return float(self.inertial_number / d50 * math.sqrt(self.largest_stress / self.density))
