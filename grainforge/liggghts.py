"""LIGGGHTS-PUBLIC settling: multisphere templates, one insertion per body at its place in the cloud,
mesh walls, gravity; poses read back from the member spheres.

LIGGGHTS has no command that places a body at a given pose, and a region small enough to pin a body
in grainforge's cloud is one whose volume LIGGGHTS cannot estimate ("Unable to calculate region volume",
seen at 25 um in a 5 cm domain). So LIGGGHTS pours its own cloud: each body gets its own
``particledistribution/discrete`` and ``insert/pack`` (one body, random orientation, no overlap) into one
region over the container's footprint, four times as tall as grainforge's cloud. It computes each template's centre of mass by Monte Carlo over the
spheres, so the body's reported centre is not the grain's centroid (and its ``clumptype`` and
``masstotal`` properties read back as garbage at the end of a run in 3.8.0); the final pose is therefore
fitted (Kabsch) to the member spheres' final positions: each body's atoms carry consecutive ids in
insertion order, in its template file's order. Multisphere runs serial in LIGGGHTS-PUBLIC (``mpirun`` is for plain spheres).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import EngineError


def _kabsch(a, b):
    """Rotation R and translation t with b ~ R a + t (least squares)."""
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def run_settle(bodies, workdir, poses_init, config, material, *, timeout=None, executable=None, progress=False):
    """Write and run the LIGGGHTS settling deck in ``workdir`` (bodies and poses in metres)."""
    from .engines import fill_template, run_liggghts
    from .io.atomic import write_text
    from .io.dem import _primes_above, write_liggghts_templates
    from .settle import bounding_radii

    workdir = Path(workdir)
    n = len(bodies)
    write_liggghts_templates(workdir / "templates", bodies, density=material.density, deck_folder="templates")
    rb = bounding_radii(bodies)
    seeds = _primes_above(20_000_000, 2 * n)
    # the cloud region: the container's footprint from the floor to four times the height of grainforge's own
    # cloud; LIGGGHTS places each body wholly inside it (all_in yes) at random, without overlap
    lo_c, hi_c = np.asarray(config["container_bounds"], float)
    m = 0.01 * float(rb.max())
    ztop = lo_c[2] + 4.0 * (float(config["cloud_top"]) - lo_c[2])  # its random pour is looser than ours
    if config["container_kind"] == "cylinder":
        cx, cy, rad = config["container_axis"]
        region = f"region cloud cylinder z {cx:.17g} {cy:.17g} {rad - m:.17g} {lo_c[2] + m:.17g} {ztop:.17g} units box"
    else:
        region = (f"region cloud block {lo_c[0] + m:.17g} {hi_c[0] - m:.17g} {lo_c[1] + m:.17g} {hi_c[1] - m:.17g} "
                  f"{lo_c[2] + m:.17g} {ztop:.17g} units box")
    lines = [region]
    for i in range(n):
        lines.append(f"fix pd{i} all particledistribution/discrete {seeds[2 * i]} 1 tmpl{i} 1.0")
        lines.append(f"fix in{i} all insert/pack seed {seeds[2 * i + 1]} distributiontemplate pd{i} insert_every once "
                     f"overlapcheck yes all_in yes orientation random vel constant 0 0 {-config.get('v0', 0.0):.17g} "
                     f"region cloud particles_in_region {i + 1} ntry_mc 10000")  # a target count in the region
    write_text(workdir / "inserts.in", "\n".join(lines) + "\n")
    v = np.asarray(config["walls_bounds"], float)  # the walls' box, written by settle() with the STL
    pad = 2 * float(rb.max())
    lo = np.minimum(v.min(0), poses_init[:, :3].min(0) - rb.max()) - pad
    hi = np.maximum(v.max(0), poses_init[:, :3].max(0) + rb.max()) + pad
    hi[2] = max(hi[2], ztop + pad)
    chunks = max(1, int(config["max_steps"]) // int(config["check_every"]))
    deck = fill_template(
        "settle.in", workdir / "in.settle", xlo=lo[0], xhi=hi[0], ylo=lo[1], yhi=hi[1], zlo=lo[2], zhi=hi[2],
        skin=0.2 * float(bodies.radii.min()), young=material.young, poisson=material.poisson,
        restitution=material.restitution, friction=material.friction, dt=config["dt"], walls="walls_ascii.stl",
        gravity=config["gravity"], templates="templates/templates.in", inserts="inserts.in",
        dmean=config["mean_diameter"], check=int(config["check_every"]), chunks=chunks, kinetic=config["kinetic"],
        atoms_dump="atoms.txt", mass=float(material.density * bodies.volume.sum()),
        soft=("soft_particles yes" if material.young < 5e6 else "hard_particles yes" if material.young > 1e9
              else "# 5e6 <= E <= 1e9 Pa: LIGGGHTS' own stiffness check stays on"))
    bar = (r"grainforge-check step=(\d+)", int(config["max_steps"]), "settle (liggghts)") if progress else None
    run = run_liggghts(deck, workdir=workdir, executable=executable, expect=["atoms.txt"],
                       timeout=timeout, progress=bar)
    text = run.log_text()
    hist = [(int(a), float(b)) for a, b in re.findall(r"grainforge-check step=(\d+) kinetic=(\S+)", text)]
    done = re.search(r"grainforge-done step=(\d+) kinetic=(\S+)", text)
    steps = int(done.group(1)) if done else (hist[-1][0] if hist else 0)
    ratio = float(done.group(2)) if done else np.inf
    atoms = _last_block(workdir / "atoms.txt", 5)
    by_id = {int(r[0]): r for r in atoms}
    counts = np.bincount(bodies.sphere_body, minlength=n)
    first = np.concatenate([[0], np.cumsum(counts)])
    poses = np.full((n, 7), np.nan)
    lost = []
    from .settle import matrix_to_quat

    for i in range(n):
        # insert/pack fixes run in order at the first step and number each body's atoms consecutively,
        # in the template file's order (checked: radii equal one by one)
        ids = range(first[i] + 1, first[i + 1] + 1)
        rows = [by_id.get(k) for k in ids]
        s = bodies.sphere_body == i
        if any(r is None for r in rows):
            lost.append(i)
            continue
        rows = np.array(rows)
        if not np.allclose(rows[:, 4], bodies.radii[s], rtol=1e-9, atol=0):
            raise EngineError(f"LIGGGHTS atoms {ids.start}-{ids.stop - 1} do not have body {i}'s radii: the "
                              f"insertion order is not the one grainforge wrote; log: {run.log}")
        if not np.all(np.isfinite(rows[:, 1:4])):
            lost.append(i)
            continue
        rot, t = _kabsch(bodies.centers[s] - bodies.centroid[i], rows[:, 1:4])
        poses[i, :3] = t  # the grain's centroid (the template's origin) goes to t
        poses[i, 3:] = matrix_to_quat(rot)
    res = {"steps": steps, "settled": bool(ratio < config["kinetic"]), "lost": lost,
           "history": {"step": [h[0] for h in hist], "kinetic": [h[1] for h in hist]}, "poses": poses}
    return res, run


def _last_block(path, ncols):
    """Rows of the last snapshot of a LAMMPS dump file."""
    lines = Path(path).read_text().splitlines()
    starts = [k for k, l in enumerate(lines) if l.startswith("ITEM: ENTRIES") or l.startswith("ITEM: ATOMS")]
    if not starts:
        raise EngineError(f"{path}: no snapshot in the dump")
    rows = []
    for l in lines[starts[-1] + 1:]:
        if l.startswith("ITEM"):
            break
        if l.strip():
            rows.append([float(v) for v in l.split()])
    return np.array(rows).reshape(-1, ncols)
