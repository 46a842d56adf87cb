"""One sphere in free fall: the smallest check that YADE runs and integrates gravity.

Usage: yade -n -x freefall.py OUT.json STEPS DT
Writes {"z0", "z", "t", "version"} to OUT.json; the caller compares z with z0 - g t^2 / 2.
"""

import json
import sys

from yade import O, config, utils
from yade.wrapper import (
    Bo1_Sphere_Aabb,
    ForceResetter,
    Ig2_Sphere_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictMat_FrictMat_FrictPhys,
    Law2_ScGeom_FrictPhys_CundallStrack,
    NewtonIntegrator,
)

out, steps, dt = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
z0 = 1.0
O.bodies.append(utils.sphere((0, 0, z0), 0.01))
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb()]),
    InteractionLoop(
        [Ig2_Sphere_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()], [Law2_ScGeom_FrictPhys_CundallStrack()]
    ),
    NewtonIntegrator(gravity=(0, 0, -9.81), damping=0.0),
]
O.dt = dt
O.run(steps, True)
with open(out, "w") as f:
    json.dump({"z0": z0, "z": O.bodies[0].state.pos[2], "t": O.time, "version": config.version}, f)
