"""A YADE user's script: load the settled grainforge pack and run on from it.

    yade -n -x examples/yade_load_pack.py out/snow/yade_settled [STEPS]

The folder is what `make demo` writes (``settled_clumps`` output): clumps.txt (member spheres, metres
after the scene's unit), bodies.csv (each grain's exact volume, centroid and inertia tensor) and
container.stl (the walls). grainforge_yade gives every clump the grain's own mass and inertia.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), "..", "yade_scripts"))
import grainforge_yade as gy  # noqa: E402
from yade import O, utils, ymport  # noqa: E402
from yade.wrapper import (  # noqa: E402
    Bo1_Facet_Aabb,
    Bo1_Sphere_Aabb,
    ForceResetter,
    FrictMat,
    Ig2_Facet_Sphere_ScGeom,
    Ig2_Sphere_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictMat_FrictMat_FrictPhys,
    Law2_ScGeom_FrictPhys_CundallStrack,
    NewtonIntegrator,
)

folder = sys.argv[1]
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
mat = O.materials.append(FrictMat(density=2650, young=5e6, poisson=0.3, frictionAngle=0.46))
clumps = gy.add_bodies(folder, material=mat)  # one call: the whole pack
O.bodies.append(ymport.stl(os.path.join(folder, "container.stl"), material=mat, fixed=True))
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()]),
    InteractionLoop(
        [Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()],
        [Ip2_FrictMat_FrictMat_FrictPhys()],
        [Law2_ScGeom_FrictPhys_CundallStrack()],
    ),
    NewtonIntegrator(gravity=(0, 0, -9.81), damping=0.4),
]
O.dt = 0.5 * utils.PWaveTimeStep()
O.run(steps, True)
print("loaded %d clumps; after %d steps the unbalanced force is %.3g" % (len(clumps), steps, utils.unbalancedForce()))
