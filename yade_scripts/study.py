"""A mechanical test of grainforge bodies in a cuboid cell of six stress-controlled walls.

Usage: yade -n -x study.py CONFIG.json   (run in the folder that holds the files CONFIG names)

CONFIG (SI units): material {young, poisson, density, friction, restitution}, consolidation_friction (the
grains' friction until the consolidation is held, null: their own), law ("hertz":
Hertz-Mindlin with Coulomb friction, ``Law2_ScGeom_MindlinPhys_Mindlin``; "linear": k_n = E r,
``Law2_ScGeom_FrictPhys_CundallStrack``), wall_friction, box [[x0, y0, z0], [x1, y1, z1]] (the walls'
inner faces at the start), test ("triaxial", "oedometer" or "isotropic"), confining (Pa), stresses (Pa,
the oedometer's or isotropic test's steps), unload (the oedometer unloads through its steps),
strain, strain_rate (1/s), dt, damping, record_every, max_steps, tolerance (relative stress error of a
held stage), unbalanced (a held stage's YADE unbalanced force), out.
The folder also holds clumps.txt and bodies.csv (see grainforge_yade), the clumps at their cell poses.

The walls are boxes moved by YADE's ``TriaxialStressController`` (stress-controlled axes: wall speed
from the stiffness of the contacts on them; strain-controlled axes: a constant strain rate). Axis 3
(z) is the axial one. A stage is held when every stress-controlled wall is within ``tolerance`` of its
target and the unbalanced force is below ``unbalanced``.

OUT (JSON): records (step, time, stage, the six walls' inner-face positions and normal forces (N, > 0
compressive), clump-clump contacts, kinetic energy, unbalanced force), stages (name, target, step at its
end, held), steps, the timestep, the clumps' total solid volume and mass, the clumps whose centre ended
outside the walls (escaped), the largest kinetic energy recorded.
"""

import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))  # __file__ is /usr/bin/yade here
import grainforge_yade as gy  # noqa: E402
from yade import O, utils  # noqa: E402
from yade.wrapper import (  # noqa: E402
    Bo1_Box_Aabb,
    Bo1_Sphere_Aabb,
    ForceResetter,
    FrictMat,
    Ig2_Box_Sphere_ScGeom,
    Ig2_Sphere_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictMat_FrictMat_FrictPhys,
    Ip2_FrictMat_FrictMat_MindlinPhys,
    Law2_ScGeom_FrictPhys_CundallStrack,
    Law2_ScGeom_MindlinPhys_Mindlin,
    NewtonIntegrator,
    PyRunner,
    TriaxialStressController,
)

cfg = json.load(open(sys.argv[1]))
m = cfg["material"]
lo, hi = [float(v) for v in cfg["box"][0]], [float(v) for v in cfg["box"][1]]
size = [h - l for l, h in zip(lo, hi)]
thick = 0.1 * min(size)
wall_mat = O.materials.append(
    FrictMat(young=m["young"], poisson=m["poisson"], density=0.0, frictionAngle=math.atan(cfg["wall_friction"]))
)
# the grains consolidate at consolidation_friction (0: a dense sample), then shear at their friction
mu_setup = cfg.get("consolidation_friction")
mu_setup = m["friction"] if mu_setup is None else float(mu_setup)
grain_mat = O.materials.append(
    FrictMat(young=m["young"], poisson=m["poisson"], density=m["density"], frictionAngle=math.atan(mu_setup))
)
# the six walls first (ids 0-5: x-, x+, y-, y+, z-, z+), each overlapping its neighbours' edges
walls = []
for axis in range(3):
    for side in (0, 1):
        centre = [0.5 * (l + h) for l, h in zip(lo, hi)]
        half = [0.5 * s + thick for s in size]
        centre[axis] = (lo[axis] - 0.5 * thick) if side == 0 else (hi[axis] + 0.5 * thick)
        half[axis] = 0.5 * thick
        walls.append(O.bodies.append(utils.box(centre, half, fixed=True, wire=True, material=wall_mat)))
added = gy.add_bodies(".", material=grain_mat)
clumps = [cid for cid, _, _, _ in added]
member_of = {}
for cid, mids, _, _ in added:
    for mid in mids:
        member_of[mid] = cid
volume = sum(r["volume"] for r in gy.read_bodies("bodies.csv"))
mass = sum(O.bodies[c].state.mass for c in clumps)

if cfg["law"] == "hertz":
    phys, law = Ip2_FrictMat_FrictMat_MindlinPhys(), Law2_ScGeom_MindlinPhys_Mindlin()
else:
    phys, law = Ip2_FrictMat_FrictMat_FrictPhys(), Law2_ScGeom_FrictPhys_CundallStrack()
triax = TriaxialStressController(
    wall_left_id=walls[0],
    wall_right_id=walls[1],
    wall_bottom_id=walls[2],
    wall_top_id=walls[3],
    wall_back_id=walls[4],
    wall_front_id=walls[5],
    thickness=thick,
    internalCompaction=False,
    stressMask=7,
    max_vel=float(cfg.get("max_vel", 1.0)),
    # a new strain rate is reached within about a hundred steps (YADE's default, 0.9997, takes thousands:
    # an oedometer's lateral walls would creep on after its set-up)
    strainDamping=0.99,
)
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb()]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Box_Sphere_ScGeom()], [phys], [law]),
    triax,
    NewtonIntegrator(gravity=(0, 0, 0), damping=float(cfg["damping"])),
    PyRunner(command="print('grainforge: step %d (running)' % O.iter, flush=True)", realPeriod=10),
]
O.dt = float(cfg["dt"])
print("grainforge: %d clumps in a %.4g x %.4g x %.4g m cell, dt %.4g s" % (len(clumps), *size, O.dt), flush=True)


def faces():
    """The walls' inner faces: x-, x+, y-, y+, z-, z+."""
    out = []
    for k, w in enumerate(walls):
        axis, side = divmod(k, 2)
        p = O.bodies[w].state.pos[axis]
        out.append(p + 0.5 * thick if side == 0 else p - 0.5 * thick)
    return out


def wall_forces():
    """The normal force of the grains on each wall, N, > 0 compressive."""
    out = []
    for k, w in enumerate(walls):
        axis, side = divmod(k, 2)
        f = O.forces.f(w)[axis]
        out.append(-f if side == 0 else f)
    return out


def stresses():
    x = faces()
    f = wall_forces()
    ln = [x[1] - x[0], x[3] - x[2], x[5] - x[4]]
    area = [ln[1] * ln[2], ln[0] * ln[2], ln[0] * ln[1]]
    return [0.5 * (f[2 * a] + f[2 * a + 1]) / area[a] for a in range(3)]


def contacts():
    """Clump-clump contacts (pairs of clumps touching through any of their members)."""
    pairs = set()
    for i in O.interactions:
        if not i.isReal:
            continue
        a, b = member_of.get(i.id1), member_of.get(i.id2)
        if a is not None and b is not None and a != b:
            pairs.add((min(a, b), max(a, b)))
    return len(pairs)


records = []
stage = {"name": "start"}


def record():
    ub = utils.unbalancedForce()
    records.append(
        {
            "step": O.iter,
            "time": O.time,
            "stage": stage["name"],
            "faces": faces(),
            "forces": wall_forces(),
            "contacts": contacts(),
            "kinetic": gy.kinetic_energy(clumps),
            "unbalanced": ub if math.isfinite(ub) else None,
        }
    )


O.engines = O.engines + [PyRunner(command="record()", iterPeriod=int(cfg["record_every"]))]
stages = []
budget = int(cfg["max_steps"])


def set_friction(mu):
    """The grains' friction from now on, on the material and on every contact between two grains."""
    O.materials[grain_mat].frictionAngle = math.atan(mu)
    for i in O.interactions:
        if i.isReal and i.id1 in member_of and i.id2 in member_of:
            i.phys.tangensOfFrictionAngle = mu


def blown():
    ke = gy.kinetic_energy(clumps)
    return not math.isfinite(ke)


def hold(name, targets, mask):
    """Servo the stress-controlled axes (``mask`` bits) to ``targets`` (Pa, compressive > 0) until held."""
    stage["name"] = name
    triax.stressMask = mask
    triax.goal1, triax.goal2, triax.goal3 = [-t for t in targets]
    held = False
    while O.iter < budget:
        O.run(min(200, budget - O.iter), True)
        if blown():
            break
        s = stresses()
        errs = [abs(s[a] - targets[a]) / max(targets[a], 1e-300) for a in range(3) if mask & (1 << a)]
        ub = utils.unbalancedForce()
        print("grainforge: step %d %s stress %.4g %.4g %.4g unbalanced %.3g" % (O.iter, name, *s, ub), flush=True)
        if max(errs) < cfg["tolerance"] and math.isfinite(ub) and ub < cfg["unbalanced"]:
            held = True
            break
    record()
    stages.append({"name": name, "target": targets, "step": O.iter, "held": held})
    return held


test = cfg["test"]
ok = True
record()  # the cell as cut: the strains' origin
if test == "triaxial":
    p0 = float(cfg["confining"])
    ok = hold("consolidate", [p0, p0, p0], 7)
    if ok and mu_setup != m["friction"]:
        set_friction(m["friction"])
        ok = hold("friction %g" % m["friction"], [p0, p0, p0], 7)
    if ok:
        stage["name"] = "shear"
        triax.stressMask = 3
        triax.goal1 = triax.goal2 = -p0
        triax.goal3 = -float(cfg["strain_rate"])
        z0 = faces()[5] - faces()[4]
        record()
        reached = False
        while O.iter < budget:
            O.run(min(int(cfg["record_every"]) * 10, budget - O.iter), True)
            if blown():
                break
            x = faces()
            eps = 1.0 - (x[5] - x[4]) / z0
            s = stresses()
            print("grainforge: step %d shear strain %.4f stress %.4g %.4g %.4g" % (O.iter, eps, *s), flush=True)
            if eps >= cfg["strain"]:
                reached = True
                break
        record()
        stages.append({"name": "shear", "target": [p0, p0, None], "step": O.iter, "held": reached})
        ok = reached
elif test == "isotropic":
    if mu_setup != m["friction"]:
        set_friction(m["friction"])
    for p in cfg["stresses"]:
        ok = hold("p=%g" % p, [p, p, p], 7)
        if not ok:
            break
elif test == "oedometer":
    p0 = float(cfg["stresses"][0])
    # the sample is set up at the first stress isotropically, then the lateral walls stop
    ok = hold("set-up", [p0, p0, p0], 7)
    if ok and mu_setup != m["friction"]:
        set_friction(m["friction"])
        ok = hold("friction %g" % m["friction"], [p0, p0, p0], 7)
    triax.strainDamping = 0.0  # the lateral walls stop at once
    path = list(cfg["stresses"])
    if cfg.get("unload", True):
        path += path[-2::-1]
    for i, s in enumerate(path):
        if not ok:
            break
        # stress-controlled z only; goal1 = goal2 = 0 are strain rates: rigid lateral walls
        ok = hold("%s %g" % ("load" if i < len(cfg["stresses"]) else "unload", s), [0.0, 0.0, s], 4)
else:
    raise SystemExit("grainforge study: unknown test %r" % test)

x = faces()
escaped = []
for i, c in enumerate(clumps):
    pos = O.bodies[c].state.pos
    if not all(math.isfinite(v) for v in pos) or any(pos[a] < x[2 * a] or pos[a] > x[2 * a + 1] for a in range(3)):
        escaped.append(i)
out = {
    "steps": O.iter,
    "escaped": escaped,
    "kinetic_max": max((r["kinetic"] for r in records), default=0.0),
    "dt": O.dt,
    "finished": bool(ok),
    "blown": blown(),
    "records": records,
    "stages": stages,
    "solid_volume": volume,
    "mass": mass,
    "clumps": len(clumps),
    "thickness": thick,
}
with open(cfg["out"], "w") as f:
    json.dump(out, f)
print("grainforge: study done, %d steps, finished %s" % (O.iter, ok), flush=True)
