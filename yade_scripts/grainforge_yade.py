"""Load grainforge bodies into a YADE scene: ``import grainforge_yade as gy; gy.add_bodies(FOLDER)``.

Runs under YADE's own Python (Debian's python3 with its numpy; nothing from grainforge's environment).
FOLDER holds what grainforge writes for YADE:

- ``clumps.txt``: ``x y z r id`` per member sphere, one clump's lines consecutive;
- ``bodies.csv``: per clump ``id,label,volume,cx,cy,cz,Ixx,Iyy,Izz,Ixy,Ixz,Iyz``: the grain's exact volume,
  centroid and inertia tensor about the centroid, per unit density, in the same frame.

YADE computes a clump's centre and frame from its member spheres (volume times the member's material
density, overlaps counted twice), not from the grain, and keeps a diagonal inertia in that frame.
`add_bodies` makes that computation land on the grain's own centre of mass and principal axes exactly:
it adds to each clump six contact-free "ghost" members (``groupMask = 0``: they touch nothing, not even
facets or walls; radius the largest member's, one shared density) placed by `ghost_members` so that the
sums have the grain's centre and the grain's axes. Then it overwrites the clump's mass and inertia with
the grain's exact values in the frame YADE picked, which is now the grain's: nothing is dropped.
Ghosts lie up to a few equivalent radii from the grain's centre; skip members with ``groupMask == 0``
when you measure the spheres (their tops, a porosity). ``frame='balance'`` (member densities, no extra
members, close for most grains) and ``frame='spheres'`` (YADE's own frame) are kept for comparison.
Member densities only enter YADE's clump sums and ``utils.PWaveTimeStep``; contacts do not use density.

Level-set bodies (grainforge ``kind = "levelset"``): ``levelsets.npz`` beside ``bodies.csv``, loaded by
`add_level_sets` as YADE ``LevelSet`` bodies (its LS-DEM) with the grains' exact mass and inertia.

Usage in a YADE script::

    import sys; sys.path.insert(0, "/path/to/grainforge/yade_scripts")
    import grainforge_yade as gy
    mat = O.materials.append(FrictMat(density=2650, young=5e7, poisson=0.3, frictionAngle=0.5))
    ids = gy.add_bodies("out/snow/yade", material=mat)
"""

import os

import numpy as np

try:  # the balancing arithmetic below also runs outside YADE (grainforge's tests use it)
    from yade import O, Vector3, utils
except ImportError:  # pragma: no cover - outside YADE
    O = Vector3 = utils = None

COLUMNS = ("id", "label", "volume", "cx", "cy", "cz", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")


def read_clumps(path):
    """{clump id: array (n, 4) of x y z r}, in file order."""
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[1] != 5:
        raise ValueError("%s: expected 5 columns (x y z r id), got %d" % (path, data.shape[1]))
    out = {}
    for row in data:
        out.setdefault(int(row[4]), []).append(row[:4])
    return {k: np.array(v) for k, v in out.items()}


def read_bodies(path):
    """Rows of ``bodies.csv`` as dicts with the volume, the centroid and the 3x3 inertia tensor."""
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    if tuple(header) != COLUMNS:
        raise ValueError("%s: header %s, expected %s" % (path, ",".join(header), ",".join(COLUMNS)))
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    rows = []
    for r in data:
        d = dict(zip(COLUMNS, r))
        t = np.array([[d["Ixx"], d["Ixy"], d["Ixz"]], [d["Ixy"], d["Iyy"], d["Iyz"]], [d["Ixz"], d["Iyz"], d["Izz"]]])
        rows.append(
            {
                "id": int(d["id"]),
                "label": int(d["label"]),
                "volume": d["volume"],
                "centroid": np.array([d["cx"], d["cy"], d["cz"]]),
                "inertia": t,
            }
        )
    return rows


def matrix(m3):
    """A YADE Matrix3 as a numpy array."""
    return np.array([[m3[i, j] for j in range(3)] for i in range(3)])


def quaternion_of(rot):
    """(w, x, y, z) of a 3x3 rotation matrix, w >= 0 (Shepperd's method: stable for every angle)."""
    r = np.asarray(rot, float)
    tr = np.trace(r)
    k = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
    if k == 0:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        a = 0.5 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[m, m])
        v = [0.0, 0.0, 0.0]
        v[i] = a
        v[j] = (r[j, i] + r[i, j]) / (4 * a)
        v[m] = (r[m, i] + r[i, m]) / (4 * a)
        q = [(r[m, j] - r[j, m]) / (4 * a)] + v
    q = np.array(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def set_exact_mass(clump_id, volume, centroid, inertia, density):
    """Give clump ``clump_id`` the grain's mass and inertia (per unit density values times ``density``),
    rotated into the clump's frame (moved by parallel axes to the clump's centre first).

    Returns (centre offset, relative size of the off-diagonal part YADE's diagonal inertia drops).
    """
    b = O.bodies[clump_id]
    pos = np.array(b.state.pos)
    d = pos - np.asarray(centroid)
    about_pos = np.asarray(inertia) + volume * (d.dot(d) * np.eye(3) - np.outer(d, d))  # parallel axes
    R = matrix(b.state.ori.toRotationMatrix())  # body frame -> global
    local = density * R.T.dot(about_pos).dot(R)
    b.state.mass = density * volume
    b.state.inertia = Vector3(local[0, 0], local[1, 1], local[2, 2])
    off = local - np.diag(np.diag(local))
    return float(np.linalg.norm(d)), float(np.linalg.norm(off) / np.linalg.norm(local))


#: member densities relative to the material's, and the step between shared materials
DENSITY_BOUNDS = (0.05, 20.0)
DENSITY_STEP = 0.005
RATIO_WEIGHT = 0.01


def sphere_sum_tensor(centers, radii, densities):
    """Centre and inertia tensor YADE's ``appendClumped(..., discretization=0)`` computes from member
    spheres: each a solid ball of its material's density, overlaps counted twice."""
    centers, radii = np.asarray(centers, float), np.asarray(radii, float)
    m = np.asarray(densities, float) * 4.0 / 3.0 * np.pi * radii**3
    c = (m[:, None] * centers).sum(0) / m.sum()
    d = centers - c
    t = (0.4 * m * radii**2).sum() * np.eye(3)
    t += (m[:, None, None] * ((d * d).sum(1)[:, None, None] * np.eye(3) - d[:, :, None] * d[:, None, :])).sum(0)
    return c, t


def member_densities(centers, radii, centroid, inertia, density):
    """Densities per member sphere that put the members' centre of mass on ``centroid`` and their
    principal axes and moment ratios on those of ``inertia`` (bounded least squares,
    `scipy.optimize.lsq_linear`): the centre and off-diagonal rows first, the moment ratios (which keep
    YADE's eigen-solver from picking arbitrary axes when two moments are close) with a smaller weight."""
    from scipy.optimize import lsq_linear

    centers, radii = np.asarray(centers, float), np.asarray(radii, float)
    vol = 4.0 / 3.0 * np.pi * radii**3
    lam, axes = np.linalg.eigh(np.asarray(inertia))
    d = (centers - np.asarray(centroid)).dot(axes)  # member offsets in the grain's principal frame
    scale = max(float(np.abs(d).max()), float(radii.max()))
    d, r = d / scale, radii / scale
    share = vol / vol.sum()  # weight of each member at the material's density
    # per unit weight, member i adds diag_a = 0.4 r^2 + |d|^2 - d_a^2 to the moment about axis a
    diag = 0.4 * r[:, None] ** 2 + (d * d).sum(1)[:, None] - d * d
    target = lam / lam.sum()
    ratio_rows = [diag[:, a] - target[a] * diag.sum(1) for a in range(3)]  # diag_a / trace = target_a
    rows = [d[:, 0], d[:, 1], d[:, 2], d[:, 0] * d[:, 1], d[:, 0] * d[:, 2], d[:, 1] * d[:, 2]]
    weights = [1.0] * 6 + [RATIO_WEIGHT] * 3 + [1.0]
    a = np.array(rows + ratio_rows + [np.ones(len(radii))]) * np.array(weights)[:, None]
    b = np.zeros(len(a))
    b[-1] = 1.0
    lo, hi = DENSITY_BOUNDS
    w = lsq_linear(a, b, bounds=(lo * share, hi * share), method="bvls").x
    rel = w / share
    step = np.log1p(DENSITY_STEP)
    rel = np.exp(np.round(np.log(rel) / step) * step)  # shared materials: a 0.5 % grid of densities
    return density * rel


#: ghost members: groupMask 0 (they touch nothing), radius the largest member's, total mass this share
GHOST_MASS = 0.5


def ghost_members(centers, radii, densities, centroid, inertia, step=DENSITY_STEP):
    """Six contact-free member spheres that complete a clump so that YADE's sphere sums put its centre on
    the grain's ``centroid`` and its frame on the principal axes of the grain's ``inertia`` exactly.

    The real members (``densities`` each) give mass M, centre c and tensor T. Three pairs of ghosts of
    equal mass (radius the largest member's, one density rounded to a ``step`` grid so materials are
    shared) sit symmetrically about p = centroid + (M / M_g) (centroid - c), which moves the centre onto
    the centroid; the pairs lie along the eigenvectors of G = a I_grain - A (A: everything else about the
    centroid), at distances that make the pairs' tensor exactly G, for the smallest a (in steps of 25 %) at which
    G is a valid inertia tensor (each moment at most the sum of the other two). The sum is then a I_grain:
    the grain's own axes, whatever its shape. Returns (positions (6, 3), radius, density).
    """
    centers, radii = np.asarray(centers, float), np.asarray(radii, float)
    centroid, target = np.asarray(centroid, float), np.asarray(inertia, float)
    m = np.asarray(densities, float) * 4.0 / 3.0 * np.pi * radii**3
    c, t = sphere_sum_tensor(centers, radii, densities)
    r_g = float(radii.max())
    v_g = 4.0 / 3.0 * np.pi * r_g**3
    rho_g = GHOST_MASS * m.sum() / (6.0 * v_g)
    rho_g = np.exp(np.round(np.log(rho_g) / np.log1p(step)) * np.log1p(step))
    m_g = 6.0 * rho_g * v_g  # all six
    p = centroid + (m.sum() / m_g) * (centroid - c)

    def pa(v):
        return v.dot(v) * np.eye(3) - np.outer(v, v)

    a_rest = t + m.sum() * pa(c - centroid) + m_g * pa(p - centroid) + 0.4 * m_g * r_g**2 * np.eye(3)
    alpha = max(1.0, 1.01 * np.trace(a_rest) / np.trace(target))
    for _ in range(400):
        g_vals, g_vecs = np.linalg.eigh(alpha * target - a_rest)
        w = 0.5 * g_vals.sum() - g_vals  # pair k contributes w_k (I - f_k f_k^T)
        if w.min() >= 1e-9 * g_vals.sum() and g_vals.min() > 0:
            break
        alpha *= 1.25
    else:  # pragma: no cover - a grain of zero thickness
        raise ValueError("no ghost members complete this clump (a degenerate inertia tensor?)")
    d = np.sqrt(np.maximum(w, 0.0) / (m_g / 3.0))  # two ghosts of m_g / 6 at distance d: (m_g / 3) d^2
    pos = np.array([p + sgn * d[k] * g_vecs[:, k] for k in range(3) for sgn in (1.0, -1.0)])
    return pos, r_g, float(rho_g)


def _material_with_density(material, rho, cache):
    key = (material.id, round(float(rho), 9))
    if key not in cache:
        attrs = material.dict()
        attrs.pop("id", None)
        attrs["density"] = float(rho)
        attrs["label"] = ""
        mat = type(material)(**attrs)
        O.materials.append(mat)
        cache[key] = mat
    return cache[key]


def add_bodies(
    folder, material=None, density=None, clumps="clumps.txt", bodies="bodies.csv", poses=None, frame="exact"
):
    """Append every grainforge body in ``folder`` to ``O.bodies`` as a clump with its exact mass.

    Parameters
    ----------
    material : int or Material, optional
        YADE material (its density is used unless ``density`` is given); default ``O.materials[-1]``
        or a new ``FrictMat`` of density 2650.
    poses : dict, optional
        {clump id: (t, q)}: the grain is turned by q (a Quaternion or a 3x3 rotation matrix) about its
        centroid, which goes to t; applied to the members before clumping.
    frame : 'exact', 'balance' or 'spheres'
        'exact' (the default): six contact-free ghost members (`ghost_members`, ``groupMask = 0``) put
        YADE's clump centre and frame on the grain's own; 'balance': member densities that come close
        without extra members (see the module); 'spheres': every member at the material's density, YADE's
        frame is the spheres'.

    Returns
    -------
    list of (clump id, member ids (the grain's spheres, not the ghosts), centre offset, dropped
    off-diagonal fraction)
    """
    if frame not in ("exact", "balance", "spheres"):
        raise ValueError("frame must be 'exact', 'balance' or 'spheres', got %r" % (frame,))
    sph = read_clumps(os.path.join(folder, clumps))
    rows = read_bodies(os.path.join(folder, bodies))
    if material is None:
        if len(O.materials) == 0:
            from yade.wrapper import FrictMat

            O.materials.append(FrictMat(density=2650.0, young=5e7, poisson=0.3, frictionAngle=0.5))
        material = O.materials[-1]
    if isinstance(material, int):
        material = O.materials[material]
    rho = float(density if density is not None else material.density)
    out, cache = [], {}
    for row in rows:
        members = sph.get(row["id"])
        if members is None or len(members) < 1:
            raise ValueError("%s: clump %d has no spheres" % (clumps, row["id"]))
        centroid, inertia = row["centroid"], row["inertia"]
        if poses is not None and row["id"] in poses:
            t, q = poses[row["id"]]
            Rq = np.asarray(q, float) if np.ndim(q) == 2 else matrix(q.toRotationMatrix())
            xyz = (members[:, :3] - centroid).dot(Rq.T) + np.asarray(t)
            members = np.column_stack([xyz, members[:, 3]])
            inertia = Rq.dot(inertia).dot(Rq.T)
            centroid = np.asarray(t, float)
        if frame == "balance" and len(members) > 1:
            rhos = member_densities(members[:, :3], members[:, 3], centroid, inertia, float(material.density))
            mats = [_material_with_density(material, r, cache) for r in rhos]
        else:
            mats = [material] * len(members)
        balls = [utils.sphere(Vector3(*m[:3]), float(m[3]), material=mt) for m, mt in zip(members, mats)]
        if frame == "exact":
            gpos, g_r, g_rho = ghost_members(
                members[:, :3], members[:, 3], [mt.density for mt in mats], centroid, inertia
            )
            g_mat = _material_with_density(material, g_rho, cache)
            for x in gpos:
                ghost = utils.sphere(Vector3(*x), g_r, material=g_mat)
                ghost.groupMask = 0  # collides with nothing
                balls.append(ghost)
        cid, mids = O.bodies.appendClumped(balls, discretization=0)
        mids = list(mids)[: len(members)]
        offset, dropped = set_exact_mass(cid, row["volume"], centroid, inertia, rho)
        out.append((cid, mids, offset, dropped))
    return out


def read_level_sets(path):
    """The arrays of ``levelsets.npz`` (see grainforge.io.dem.write_level_sets)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def add_level_sets(folder, material=None, density=None, levelsets="levelsets.npz", bodies="bodies.csv", poses=None):
    """Append every grainforge body in ``folder`` to ``O.bodies`` as a level-set body (YADE's LS-DEM) with its
    grain's exact mass and principal inertia.

    Each body's grid is in its grain's principal frame about its centroid (as ``LevelSet`` needs it); the body is
    placed at the centroid, turned so that the grid's axes lie along ``rotation``.

    Parameters
    ----------
    material : int or Material, optional
        YADE material (its density is used unless ``density`` is given); default ``O.materials[-1]``.
    poses : dict, optional
        {body id: (t, q)}: the grain turned by q (a Quaternion or a 3x3 rotation matrix) about its centroid,
        which goes to t.

    Returns
    -------
    list of body ids, in the order of ``bodies.csv``
    """
    import yade.config
    from yade import Quaternion, Vector3i

    if "LS_DEM" not in yade.config.features:
        raise SystemExit(
            "grainforge: this YADE is built without LS_DEM (its features: %s): it cannot take level-set bodies; "
            "use a YADE built with level sets (Debian's yade is), or clumps ([bodies] kind = 'clump')"
            % ", ".join(yade.config.features)
        )
    from yade.utils import levelSetBody
    from yade.wrapper import RegularGrid

    ls = read_level_sets(os.path.join(folder, levelsets))
    rows = read_bodies(os.path.join(folder, bodies))
    if material is None:
        material = O.materials[-1]
    if isinstance(material, int):
        material = O.materials[material]
    rho = float(density if density is not None else material.density)
    ids = []
    for row in rows:
        i = row["id"]
        nx, ny, nz = (int(v) for v in ls["shape"][i])
        phi = ls["phi"][ls["start"][i] : ls["start"][i + 1]].reshape(nx, ny, nz)
        grid = RegularGrid(min=Vector3(*ls["origin"][i]), spacing=float(ls["spacing"][i]), nGP=Vector3i(nx, ny, nz))
        rot = np.asarray(ls["rotation"][i], float)
        centre = np.asarray(row["centroid"], float)
        if poses is not None and i in poses:
            t, q = poses[i]
            Rq = np.asarray(q, float) if np.ndim(q) == 2 else matrix(q.toRotationMatrix())
            rot = Rq.dot(rot)
            centre = np.asarray(t, float)
        w, x, y, z = quaternion_of(rot)
        b = levelSetBody(
            grid=grid,
            distField=phi.tolist(),
            nSurfNodes=int(ls["nodes"][i]),
            nodesPath=2,
            center=Vector3(*centre),
            orientation=Quaternion(w, x, y, z),
            material=material,
            dynamic=True,
        )
        ids.append(O.bodies.append(b))
        s = O.bodies[ids[-1]].state
        s.mass = rho * row["volume"]
        s.inertia = Vector3(*(rho * np.asarray(ls["principal"][i], float)))
    return ids


def box_walls(box, material):
    """Five walls of the box ``[[x0, y0, z0], [x1, y1, z1]]`` (m): the floor and four sides, open above (YADE's
    walls are infinite planes; level sets touch walls and boxes, not facets). Returns their ids."""
    (x0, y0, z0), (x1, y1, z1) = box
    planes = (((0, 0, z0), 2), ((x0, 0, 0), 0), ((x1, 0, 0), 0), ((0, y0, 0), 1), ((0, y1, 0), 1))
    return [O.bodies.append(utils.wall(Vector3(*v), axis, material=material)) for v, axis in planes]


def level_set_engines(kn, ratio):
    """The collider and interaction loop of level-set bodies and walls: bounds that match the grids (no Verlet
    margin: the collider runs every step) and a linear law of normal stiffness ``kn`` (N/m) and shear stiffness
    ``ratio * kn`` for every contact (level sets carry no radius for YADE to take a stiffness from)."""
    from yade.wrapper import (
        Bo1_LevelSet_Aabb,
        Bo1_Wall_Aabb,
        Ig2_LevelSet_LevelSet_ScGeom,
        Ig2_Wall_LevelSet_ScGeom,
        InsertionSortCollider,
        InteractionLoop,
        Ip2_FrictMat_FrictMat_FrictPhys,
        Law2_ScGeom_FrictPhys_CundallStrack,
        MatchMaker,
    )

    stiff = MatchMaker(algo="val", val=float(kn))
    shear = MatchMaker(algo="val", val=float(kn) * float(ratio))
    return [
        InsertionSortCollider([Bo1_LevelSet_Aabb(), Bo1_Wall_Aabb()], verletDist=0),
        InteractionLoop(
            [Ig2_LevelSet_LevelSet_ScGeom(), Ig2_Wall_LevelSet_ScGeom()],
            [Ip2_FrictMat_FrictMat_FrictPhys(kn=stiff, ks=shear)],
            [Law2_ScGeom_FrictPhys_CundallStrack(sphericalBodies=False)],
        ),
    ]


def level_set_top(body_id):
    """The highest surface node of a level-set body, m."""
    b = O.bodies[body_id]
    R = matrix(b.state.ori.toRotationMatrix())
    nodes = np.array([list(n) for n in b.shape.surfNodes])
    return float(b.state.pos[2] + (nodes.dot(R.T))[:, 2].max())


def averaged_unbalanced(body_ids, steps, gravity):
    """YADE's unbalanced force (the mean net force on the bodies over the mean contact force) with each body's
    net force averaged over the next ``steps`` steps, which it runs one at a time. A level set touches another
    body at its deepest surface node, and which node is deepest flickers under a body at rest: the
    instantaneous net force flickers with it, its average is the force that moves the body."""
    g = np.asarray(gravity, float)
    total = np.zeros((len(body_ids), 3))
    for _ in range(int(steps)):
        O.run(1, True)
        for k, b in enumerate(body_ids):
            total[k] += np.array(O.forces.f(b))
    net = total / max(1, int(steps)) + np.array([O.bodies[b].state.mass for b in body_ids])[:, None] * g
    contact = [
        (np.array(i.phys.normalForce) + np.array(i.phys.shearForce))
        for i in O.interactions
        if i.isReal and hasattr(i.phys, "normalForce")
    ]
    if not contact:
        return float("nan")
    return float(np.linalg.norm(net, axis=1).mean() / np.linalg.norm(np.array(contact), axis=1).mean())


def kinetic_energy(clump_ids):
    """Translational plus rotational kinetic energy of the clumps, J (each with its own inertia)."""
    e = 0.0
    for c in clump_ids:
        s = O.bodies[c].state
        w = np.array(s.angVel)
        R = matrix(s.ori.toRotationMatrix())
        e += 0.5 * s.mass * s.vel.squaredNorm() + 0.5 * w.dot(R.dot(np.diag(np.array(s.inertia))).dot(R.T)).dot(w)
    return e


def global_inertia(clump_id):
    """The clump's inertia tensor in the global frame about its centre, as YADE integrates it."""
    b = O.bodies[clump_id]
    R = matrix(b.state.ori.toRotationMatrix())
    return R.dot(np.diag(np.array(b.state.inertia))).dot(R.T)
