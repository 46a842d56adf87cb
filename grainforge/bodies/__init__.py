"""Bodies stage: a grain (voxel mask and spacing) becomes DEM bodies with exact mass properties.

- `mass_properties`: volume, centroid, inertia tensor and principal axes of the grain itself (the
  voxel set, each voxel a solid box), per unit density: never the sum over overlapping spheres.
- `clump`: a multi-sphere clump by greedy cover. Candidates are spheres centred on grain voxels with
  the voxel's inscribed radius (or half a voxel more), at least ``min_radius`` times the grain's
  equivalent radius, since the smallest member sphere sets the critical timestep; each step adds the
  candidate that adds most grain voxels minus outside voxels: greedy on voxel precision.
- `clump_errors`: voxel precision 1 - |grain xor clump| / |grain|, Dice, volume and inertia errors,
  Hausdorff distance over the equivalent diameter, and DEM cost (spheres, r_min / r_eq).

Coordinates: the grain's physical (z, y, x) frame as everywhere in grainforge; the writers turn
them into the engines' (x, y, z).

The package: `mass` (mass properties), `clumps` (greedy cover, errors, `optimise_clump`), `meshes`
(grain meshes, `Body`, bodies from masks and mesh files, a mesh's clump against the mesh), `sets`
(`BodySet`, `build_bodies`, their files, moving and scaling), `levelset` (a grain's signed distance on a grid in
its principal frame, for YADE's level-set bodies, and its errors).
"""

from __future__ import annotations

from .clumps import Clump, ClumpErrors, clump, clump_errors
from .fit import FIT_ITERATIONS, GREEDY_RESOLUTION, optimise_clump
from .levelset import LevelSet, level_set, level_set_errors, level_set_mesh
from .mass import MassProperties, mass_properties
from .meshes import (
    ERROR_RESOLUTION,
    MAX_MESH_VOXELS,
    MESH_FACES,
    SELF_CROSSING,
    SMALL_HOLE_EDGES,
    SURFACE_SHARE,
    Body,
    body_from_mask,
    body_from_mesh,
    grain_body_mesh,
    load_mesh,
    mesh_clump_errors,
)
from .sets import (
    ERROR_COLUMNS,
    KINDS,
    LEVEL_SET_ENGINES,
    BodyOptions,
    BodySet,
    bounding_radii,
    build_bodies,
    moved,
    scaled,
    write_bodies,
)

__all__ = [
    "ERROR_COLUMNS",
    "KINDS",
    "LEVEL_SET_ENGINES",
    "LevelSet",
    "level_set",
    "level_set_errors",
    "level_set_mesh",
    "ERROR_RESOLUTION",
    "FIT_ITERATIONS",
    "GREEDY_RESOLUTION",
    "MAX_MESH_VOXELS",
    "MESH_FACES",
    "SELF_CROSSING",
    "SMALL_HOLE_EDGES",
    "SURFACE_SHARE",
    "BodyOptions",
    "MassProperties",
    "mass_properties",
    "Clump",
    "clump",
    "ClumpErrors",
    "clump_errors",
    "grain_body_mesh",
    "Body",
    "body_from_mask",
    "load_mesh",
    "body_from_mesh",
    "optimise_clump",
    "mesh_clump_errors",
    "BodySet",
    "build_bodies",
    "write_bodies",
    "moved",
    "scaled",
    "bounding_radii",
]
