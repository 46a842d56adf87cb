"""Mechanical tests of a pack: triaxial, oedometer and isotropic compression in a cell of servo-controlled walls.

- `options`: `StudyOptions` (the test, its stresses, strain, inertial number, contact law, material).
- `cell`: the cube of bodies a study cuts from a settled pack's interior (`interior_cube`, `cut_cell`).
- `run`: `run_study` (the engine's run, `grainforge.engines.yade.study`) and its `StudyResult`.
- `derive`: the curve from the walls and what it gives (friction angles, dilatancy, E50, moduli, indices).
- `figure`: the curves as a picture.
"""

from .cell import MIN_BODIES, cut_cell, interior_cube
from .derive import COLUMNS, QUASI_STATIC_I, compression_quantities, curve, friction_angle, triaxial_quantities
from .options import LAWS, TESTS, YOUNG_OVER_STRESS, StudyOptions
from .run import StudyResult, run_study, study_timestep

__all__ = [
    "COLUMNS",
    "LAWS",
    "MIN_BODIES",
    "QUASI_STATIC_I",
    "TESTS",
    "YOUNG_OVER_STRESS",
    "StudyOptions",
    "StudyResult",
    "compression_quantities",
    "curve",
    "cut_cell",
    "friction_angle",
    "interior_cube",
    "run_study",
    "study_timestep",
    "triaxial_quantities",
]
