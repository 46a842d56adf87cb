"""A grainforge YADE deck: build exactly the exported pack and run one study on it.

    yade -n -x DECK/run.py [key=value ...]          (-jN for N OpenMP threads)

Everything the run needs is in DECK: clumps.txt (member spheres, metres), bodies.csv (each grain's exact
volume, centroid and inertia tensor), container.stl (the walls), deck.json (material, gravity, timestep
and the study), grainforge_yade.py (the loader). A deck of level-set bodies (LS-DEM) also holds
levelsets.npz (each grain's signed distance on its grid) and deck.json's "levelsets", "box" (the five walls
its bodies touch) and "kn" (the contacts' normal stiffness, N/m). ``key=value`` arguments override deck.json's top-level
keys for this run, e.g. ``steps=300 gravity=0`` or ``study=compression strain=0.05``.

Studies:
  settle       gravity on the pack, run until settled (unbalanced force and kinetic energy below the
               deck's thresholds) or ``steps``;
  compression  a rigid plate (an infinite wall) comes down onto the pack's top at ``strain_rate`` until
               ``strain``; study.csv gets the plate's axial stress against strain (oedometric in a
               cylinder or box, the container's walls laterally).

Written to DECK (or ``out=FOLDER``): result.json (steps, settled, each clump's mass, principal inertia
and frame at the start and end), poses.csv (id, x, y, z, qw, qx, qy, qz: where each exported grain's
centroid went and how it turned; the export is the identity), study.csv for the compression.
"""

import json
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(sys.argv[0]))  # __file__ is /usr/bin/yade under yade -x
sys.path.insert(0, HERE)
import grainforge_yade as gy  # noqa: E402
import numpy as np  # noqa: E402
from yade import O, utils, ymport  # noqa: E402
from yade.wrapper import (  # noqa: E402
    Bo1_Facet_Aabb,
    Bo1_Sphere_Aabb,
    Bo1_Wall_Aabb,
    ForceResetter,
    FrictMat,
    Ig2_Facet_Sphere_ScGeom,
    Ig2_Sphere_Sphere_ScGeom,
    Ig2_Wall_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictMat_FrictMat_FrictPhys,
    Law2_ScGeom_FrictPhys_CundallStrack,
    NewtonIntegrator,
)


def _value(text):
    try:
        return json.loads(text)
    except ValueError:
        return text


cfg = json.load(open(os.path.join(HERE, "deck.json")))
for arg in sys.argv[1:]:
    if "=" not in arg:
        raise SystemExit("grainforge deck: arguments are key=value (got %r)" % arg)
    k, v = arg.split("=", 1)
    if k not in cfg:
        raise SystemExit("grainforge deck: unknown key %r; keys: %s" % (k, ", ".join(sorted(cfg))))
    cfg[k] = _value(v)
out_dir = cfg.get("out") or HERE
if not os.path.isdir(out_dir):
    os.makedirs(out_dir)
m = cfg["material"]
mat = O.materials.append(
    FrictMat(young=m["young"], poisson=m["poisson"], density=m["density"], frictionAngle=math.atan(m["friction"]))
)
levelsets = cfg.get("levelsets")
if levelsets:  # level-set bodies (LS-DEM) in a box of five walls
    clumps = gy.add_level_sets(HERE, material=mat, levelsets=levelsets)
    walls = gy.box_walls(cfg["box"], mat)
    collide = gy.level_set_engines(cfg["kn"], m["poisson"])
else:
    clumps = [cid for cid, _, _, _ in gy.add_bodies(HERE, material=mat)]
    walls = O.bodies.append(ymport.stl(os.path.join(HERE, "container.stl"), material=mat, fixed=True))
    collide = [
        InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb(), Bo1_Wall_Aabb()]),
        InteractionLoop(
            [Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom(), Ig2_Wall_Sphere_ScGeom()],
            [Ip2_FrictMat_FrictMat_FrictPhys()],
            [Law2_ScGeom_FrictPhys_CundallStrack()],
        ),
    ]
frames0 = [(list(O.bodies[c].state.pos), gy.matrix(O.bodies[c].state.ori.toRotationMatrix())) for c in clumps]
O.engines = [
    ForceResetter(),
    *collide,
    NewtonIntegrator(gravity=(0, 0, -float(cfg["gravity"])), damping=cfg["damping"]),
]
O.dt = cfg["dt"]
print(
    "grainforge deck: %d %s, %d %s, study %s, dt %.4g s"
    % (
        len(clumps),
        "level-set bodies" if levelsets else "clumps",
        len(walls),
        "walls" if levelsets else "facets",
        cfg["study"],
        O.dt,
    ),
    flush=True,
)
mass = sum(O.bodies[c].state.mass for c in clumps)
scale = mass * 9.81 * cfg["mean_diameter"]


def kinetic():
    return gy.kinetic_energy(clumps) / scale


history = {"step": [], "unbalanced": [], "kinetic": []}
settled = False
rows = []
every = max(1, int(cfg["check_every"]))
if cfg["study"] == "settle":
    calm = 0
    while O.iter < int(cfg["steps"]):
        window = min(every, int(cfg["steps"]) - O.iter)
        if levelsets:  # averaged over the window's last steps: a level set's deepest node flickers at rest
            average = min(window, 100)
            if window > average:  # (O.run(0) would not return)
                O.run(window - average, True)
            ub = gy.averaged_unbalanced(clumps, average, (0, 0, -float(cfg["gravity"])))
        else:
            O.run(window, True)
            ub = utils.unbalancedForce()  # NaN while nothing touches
        ke = kinetic()
        history["step"].append(O.iter)
        history["unbalanced"].append(ub if math.isfinite(ub) else None)
        history["kinetic"].append(ke)
        print("grainforge deck: step %d unbalanced %.3g kinetic %.3g" % (O.iter, ub, ke), flush=True)
        if not math.isfinite(ke):
            raise SystemExit("grainforge deck: the kinetic energy is not finite at step %d: the run blew up" % O.iter)
        calm = calm + 1 if (cfg["gravity"] > 0 and ub < cfg["unbalanced"] and ke < cfg["kinetic"]) else 0
        if calm >= 2:
            settled = True
            break
elif cfg["study"] == "compression":
    if levelsets:
        tops = [gy.level_set_top(c) for c in clumps]
    else:
        tops = [
            O.bodies[b].state.pos[2] + O.bodies[b].shape.radius
            for c in clumps
            for b in O.bodies[c].shape.members.keys()
            if O.bodies[b].groupMask != 0
        ]  # not the loader's contact-free ghost members
    z0 = max(tops)
    plate = O.bodies.append(utils.wall(z0, axis=2, sense=-1, material=mat))
    h0 = z0 - cfg["floor"]
    speed = float(cfg["strain_rate"]) * h0
    O.bodies[plate].state.vel = (0, 0, -speed)
    area = cfg["area"]
    print(
        "grainforge deck: plate at z %.6g m, pack height %.6g m, speed %.4g m/s, area %.6g m^2" % (z0, h0, speed, area),
        flush=True,
    )
    rows.append((0, 0.0, 0.0, 0.0))
    while True:
        O.run(every, True)
        strain = (z0 - O.bodies[plate].state.pos[2]) / h0
        stress = abs(O.forces.f(plate)[2]) / area
        rows.append((O.iter, O.time, strain, stress))
        print("grainforge deck: step %d strain %.5f stress %.6g Pa" % (O.iter, strain, stress), flush=True)
        if strain >= float(cfg["strain"]) or O.iter >= int(cfg["steps"]):
            break
    with open(os.path.join(out_dir, "study.csv"), "w") as f:
        f.write("step,time_s,strain,stress_pa\n")
        for r in rows:
            f.write("%d,%.17g,%.17g,%.17g\n" % r)
else:
    raise SystemExit("grainforge deck: study must be 'settle' or 'compression', got %r" % cfg["study"])

result = {"steps": O.iter, "settled": settled, "study": cfg["study"], "history": history, "clumps": []}
rows_b = gy.read_bodies(os.path.join(HERE, "bodies.csv"))
lines = ["id,x,y,z,qw,qx,qy,qz"]
for i, c in enumerate(clumps):
    s = O.bodies[c].state
    p0, R0 = np.array(frames0[i][0]), frames0[i][1]
    p1, R1 = np.array(s.pos), gy.matrix(s.ori.toRotationMatrix())
    rot = R1.dot(R0.T)
    t = p1 + rot.dot(np.asarray(rows_b[i]["centroid"]) - p0)  # where the exported centroid went
    result["clumps"].append(
        {
            "id": rows_b[i]["id"],
            "p0": p0.tolist(),
            "R0": R0.tolist(),
            "p1": p1.tolist(),
            "R1": R1.tolist(),
            "mass": s.mass,
            "inertia": list(s.inertia),
        }
    )
    lines.append("%d,%s" % (rows_b[i]["id"], ",".join("%.17g" % v for v in list(t) + list(gy.quaternion_of(rot)))))
with open(os.path.join(out_dir, "poses.csv"), "w") as f:
    f.write("\n".join(lines) + "\n")
with open(os.path.join(out_dir, "result.json"), "w") as f:
    json.dump(result, f)
print("grainforge deck: done at step %d (settled %s)" % (O.iter, settled), flush=True)
