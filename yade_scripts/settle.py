"""Settle grainforge bodies under gravity into a container of facets; write every clump's frame.

Usage: yade -n -x settle.py CONFIG.json   (run in the folder that holds the files CONFIG names)
CONFIG: material {young, poisson, density, friction}, gravity, dt, damping, max_steps, check_every,
unbalanced, kinetic, mean_diameter, poses_init (CSV id,x,y,z,qw,qx,qy,qz), walls (STL, facets), out.
The folder also holds clumps.txt and bodies.csv (see grainforge_yade). Everything is in SI units.
With "levelsets" (levelsets.npz, see grainforge_yade.add_level_sets) the bodies are YADE level sets (LS-DEM) in a
box of five walls ("box": [[x0, y0, z0], [x1, y1, z1]]; YADE's level sets touch walls and boxes, not facets), in
contact by a linear law of normal stiffness "kn" (N/m) and shear stiffness poisson * kn.
OUT (JSON): per clump its frame just after creation (p0, R0) and at the end (p1, R1); steps, settled,
the unbalanced-force and kinetic-energy history, and the ids of clumps that became non-finite (lost).
"""

import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))  # __file__ is /usr/bin/yade here
import grainforge_yade as gy  # noqa: E402
import numpy as np  # noqa: E402
from yade import O, Quaternion, utils, ymport  # noqa: E402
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
    PyRunner,
)

cfg = json.load(open(sys.argv[1]))
m = cfg["material"]
mat = O.materials.append(
    FrictMat(young=m["young"], poisson=m["poisson"], density=m["density"], frictionAngle=math.atan(m["friction"]))
)
init = np.loadtxt(cfg["poses_init"], delimiter=",", skiprows=1, ndmin=2)
poses = {int(r[0]): (r[1:4], gy.matrix(Quaternion(r[4], r[5], r[6], r[7]).toRotationMatrix())) for r in init}
levelsets = cfg.get("levelsets")
if levelsets:
    clumps = gy.add_level_sets(".", material=mat, levelsets=levelsets, poses=poses)
else:
    clumps = [cid for cid, _, _, _ in gy.add_bodies(".", material=mat, poses=poses)]
for c in clumps:
    O.bodies[c].state.vel = (0, 0, -cfg.get("v0", 0.0))
frames0 = [(list(O.bodies[c].state.pos), gy.matrix(O.bodies[c].state.ori.toRotationMatrix()).tolist()) for c in clumps]
if levelsets:
    walls = gy.box_walls(cfg["box"], mat)
    collide = gy.level_set_engines(cfg["kn"], m["poisson"])
else:
    walls = O.bodies.append(ymport.stl(cfg["walls"], material=mat, fixed=True))  # stl() returns bodies, not ids
    collide = [
        # the bounds' margin, over the smallest member radius (YADE's verletDist; its default is 0.5): the
        # collider runs again when a body could have crossed it
        InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()], verletDist=-float(cfg.get("verlet", 0.5))),
        InteractionLoop(
            [Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()],
            [Ip2_FrictMat_FrictMat_FrictPhys()],
            [Law2_ScGeom_FrictPhys_CundallStrack()],
        ),
    ]
O.engines = [
    ForceResetter(),
    *collide,
    NewtonIntegrator(gravity=(0, 0, -cfg["gravity"]), damping=cfg["damping"]),
    # a heartbeat every 10 s of wall time: grainforge's watchdog learns this rhythm and stops a run that
    # falls silent for many of its beats
    PyRunner(command="print('grainforge: step %d (running)' % O.iter, flush=True)", realPeriod=10),
]
O.dt = cfg["dt"]
for b in O.bodies:  # the clumps' ghost members touch nothing; "ghost_bounds": false leaves them out of the collider
    if b.groupMask == 0 and not cfg.get("ghost_bounds", True):
        b.bounded = False
O.timingEnabled = bool(cfg.get("timing", False))  # per-engine seconds into result.json ("timing")
if levelsets:
    nodes = sum(len(O.bodies[c].shape.surfNodes) for c in clumps)
    print(
        "grainforge: %d level-set bodies, %d surface nodes, 5 walls, dt %.4g s" % (len(clumps), nodes, O.dt), flush=True
    )
else:
    print(
        "grainforge: %d clumps, %d facets, dt %.4g s (PWaveTimeStep %.4g s)"
        % (len(clumps), len(walls), O.dt, utils.PWaveTimeStep()),
        flush=True,
    )
mass = sum(O.bodies[c].state.mass for c in clumps)
scale = mass * cfg["gravity"] * cfg["mean_diameter"]


def kinetic():
    return gy.kinetic_energy(clumps)


if levelsets and cfg.get("separate_steps", 0):
    # the start's overlaps were removed for the clumps, which lie inside their grains: the level sets overlap
    # where the clumps do not. Pushed apart first without gravity, heavily damped, every body stopped every 100
    # steps (a quench): the stiff contacts' energy goes, not into the pack
    newton = [e for e in O.engines if type(e).__name__ == "NewtonIntegrator"][0]
    newton.gravity, newton.damping = (0, 0, 0), 0.9
    for _ in range(max(1, int(cfg["separate_steps"]) // 100)):
        O.run(100, True)
        for c in clumps:
            O.bodies[c].state.vel, O.bodies[c].state.angVel = (0, 0, 0), (0, 0, 0)
    newton.gravity, newton.damping = (0, 0, -cfg["gravity"]), cfg["damping"]
    print("grainforge: level sets pushed apart in %d steps without gravity" % O.iter, flush=True)
history = {"step": [], "unbalanced": [], "kinetic": []}
settled, calm = False, 0
while O.iter < cfg["max_steps"]:
    window = min(cfg["check_every"], cfg["max_steps"] - O.iter)  # never past max_steps
    if levelsets:  # the unbalanced force averaged over the window's last steps (see gy.averaged_unbalanced)
        average = min(window, int(cfg.get("average_steps", 100)))
        if window > average:  # (O.run(0) would not return)
            O.run(window - average, True)
        ub = gy.averaged_unbalanced(clumps, average, (0, 0, -cfg["gravity"]))
    else:
        O.run(window, True)
        ub = utils.unbalancedForce()  # NaN while nothing touches
    ke = kinetic() / scale
    history["step"].append(O.iter)
    history["unbalanced"].append(ub if math.isfinite(ub) else None)
    history["kinetic"].append(ke if math.isfinite(ke) else None)
    print("grainforge: step %d unbalanced %.3g kinetic %.3g" % (O.iter, ub, ke), flush=True)
    if not math.isfinite(ke):
        print("grainforge: kinetic energy is not finite: the run blew up", flush=True)
        break
    calm = calm + 1 if (ub < cfg["unbalanced"] and ke < cfg["kinetic"]) else 0
    if calm >= 2:
        settled = True
        break
out = {"steps": O.iter, "settled": settled, "history": history, "clumps": [], "lost": []}
for i, c in enumerate(clumps):
    s = O.bodies[c].state
    p1 = list(s.pos)
    R1 = gy.matrix(s.ori.toRotationMatrix())
    if not (all(math.isfinite(v) for v in p1) and np.all(np.isfinite(R1))):
        out["lost"].append(i)
        p1, R1 = [float("nan")] * 3, np.full((3, 3), float("nan"))
    out["clumps"].append({"id": i, "p0": frames0[i][0], "R0": frames0[i][1], "p1": p1, "R1": R1.tolist()})
if O.timingEnabled:
    out["timing"] = {"%s:%s" % (i, type(e).__name__): e.execTime * 1e-9 for i, e in enumerate(O.engines)}
with open(cfg["out"], "w") as f:
    json.dump(out, f)  # NaN is written as NaN, which Python's json reads back
