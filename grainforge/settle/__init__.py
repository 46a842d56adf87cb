"""Settle: DEM bodies come to rest under gravity in a container, in a real engine; poses read back.

Two starts. ``"generated"``: every body where its grain is in the pack it was built from (`build_poses`),
the overlaps of neighbouring clumps (their spheres bulge past the voxels) removed by the smallest
translations (`relax`), then gravity to rest: the pack keeps the generated arrangement as far as the
clumps can hold it. ``"pour"``: the bodies in a loose cloud (`cloud`: deposited ballistically, random
order and orientation, no contact) inside the container and above it, poured in. Either start goes to
the chosen engine's ``settle`` (`grainforge.engines.yade`, `grainforge.engines.liggghts`,
`grainforge.engines.lammps`); the timestep is `grainforge.engines.physics.safe_timestep` of the smallest
member sphere. `settle_pack` measures the pack at rest as a DEM user would: the porosity of its interior
and of its wall zone (`zones`, `wall_profile`), its contacts and fabric (`contact_fabric`), beside the
same measures of the pack it was built from.

Poses: ``poses[i] = (x, y, z, qw, qx, qy, qz)`` maps body ``i`` from where `grainforge.bodies` built it
to where the engine left it: a point p of the grain goes to R(q) (p - centroid_i) + (x, y, z).

The package: `start` (the cloud, the generated poses, `relax`), `run` (`settle` through the engine),
`measure` (the pack at rest as voxels, its zones, contacts and fabric: `settle_pack`), `porosity`
(`settle_to_porosity`, `deposit`), `reference` (the doctor's reference settle).
"""

from __future__ import annotations

from ..bodies import moved
from ..engines.options import START, check_steps
from ..engines.physics import GRAVITY, Material
from .measure import (
    SettledPack,
    contact_fabric,
    grain_contacts,
    interior_pores,
    measure_settled,
    settle_pack,
    settled_porosity,
    touching_bodies,
    voxelize,
    wall_profile,
    zone_porosity,
    zones,
)
from .porosity import FRICTION_MAX, PorosityTarget, deposit, settle_to_porosity
from .reference import reference_rate
from .run import SettleResult, settle, settle_options
from .start import Relaxation, build_poses, cloud, relax

__all__ = [
    "START",
    "SettleResult",
    "Relaxation",
    "SettledPack",
    "cloud",
    "build_poses",
    "relax",
    "check_steps",
    "settle",
    "settle_pack",
    "measure_settled",
    "settle_to_porosity",
    "reference_rate",
    "deposit",
    "PorosityTarget",
    "settle_options",
    "FRICTION_MAX",
    "voxelize",
    "settled_porosity",
    "zones",
    "zone_porosity",
    "interior_pores",
    "wall_profile",
    "contact_fabric",
    "touching_bodies",
    "grain_contacts",
    "moved",
    "Material",
    "GRAVITY",
]
