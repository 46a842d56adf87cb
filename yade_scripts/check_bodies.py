"""Load grainforge bodies with grainforge_yade, step without gravity, report what YADE integrates.

Usage: yade -n -x check_bodies.py FOLDER OUT.json DENSITY STEPS [exact|balance|spheres]
(the loader's frame option; spheres: members at the material's density, YADE's own clump frame)
Writes per clump: mass, position, the global inertia tensor, and the off-diagonal fraction dropped.
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))  # __file__ is /usr/bin/yade here
import grainforge_yade as gy  # noqa: E402
from yade import O, config  # noqa: E402
from yade.wrapper import (  # noqa: E402
    Bo1_Sphere_Aabb,
    ForceResetter,
    FrictMat,
    Ig2_Sphere_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictMat_FrictMat_FrictPhys,
    Law2_ScGeom_FrictPhys_CundallStrack,
    NewtonIntegrator,
)

folder, out, density, steps = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
mat = O.materials.append(FrictMat(density=density, young=5e7, poisson=0.3, frictionAngle=0.5))
added = gy.add_bodies(folder, material=mat, frame=sys.argv[5] if len(sys.argv) > 5 else "exact")
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb()]),
    InteractionLoop(
        [Ig2_Sphere_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()], [Law2_ScGeom_FrictPhys_CundallStrack()]
    ),
    NewtonIntegrator(gravity=(0, 0, 0), damping=0.0),
]
O.dt = 1e-6
O.run(steps, True)
res = {"version": config.version, "steps": steps, "clumps": []}
for cid, mids, offset, dropped in added:
    b = O.bodies[cid]
    res["clumps"].append(
        {
            "id": cid,
            "members": len(mids),
            "mass": b.state.mass,
            "pos": list(b.state.pos),
            "inertia": gy.global_inertia(cid).tolist(),
            "offset_at_creation": offset,
            "dropped_offdiagonal": dropped,
        }
    )
with open(out, "w") as f:
    json.dump(res, f)
