"""LIGGGHTS-PUBLIC settling: grainforge's own loose cloud exported as a LIGGGHTS deck
(`grainforge.export.write_liggghts_deck`: one multisphere template per body with the grain's exact mass
and inertia, each body placed at its cloud pose within about 1e-7 of its d_eq, mesh walls, Hertz
contacts, LAMMPS ``units micro``), run until settled, poses read back from the member spheres (a Kabsch
fit of each template to its atoms, which carry consecutive ids per body in insertion order).
Multisphere runs serial in LIGGGHTS-PUBLIC (``mpirun`` is for plain spheres).
"""

from __future__ import annotations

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


def run_settle(bodies, container, poses_init, unit, workdir, *, material, dt, max_steps, check_every, kinetic,
               v0=0.0, unsafe_dt=False, timeout=None, executable=None, progress=False, stall=None):
    """Settle ``bodies`` (pack units, ``unit`` metres each) from ``poses_init`` with LIGGGHTS in ``workdir``.

    Returns ({steps, settled, lost, history, poses (n, 7, metres)}, the engine run)."""
    from .export import read_liggghts_result, run_liggghts_deck, write_liggghts_deck
    from .settle import GRAVITY, matrix_to_quat, moved, quat_to_matrix

    posed = moved(bodies, poses_init)
    deck = write_liggghts_deck(Path(workdir) / "deck", posed, container, material=material, unit=unit,
                               gravity=GRAVITY, steps=int(max_steps), dt=dt, every=int(check_every),
                               kinetic=kinetic, v0=v0, unsafe_dt=unsafe_dt)
    bar = (r"grainforge-check step=(\d+)", int(max_steps), "settle (liggghts)") if progress else None
    run = run_liggghts_deck(deck, timeout=timeout, executable=executable, progress=bar, stall=stall)
    r = read_liggghts_result(deck, posed, unit=unit)
    poses = np.full((len(bodies), 7), np.nan)
    for i in range(len(bodies)):
        if i in r["lost"]:
            continue
        rot = quat_to_matrix(r["poses"][i, 3:]) @ quat_to_matrix(poses_init[i, 3:])  # cloud turn, then LIGGGHTS'
        poses[i, :3] = r["poses"][i, :3]
        poses[i, 3:] = matrix_to_quat(rot)
    ke = r["history"]["kinetic"]
    res = {"steps": r["steps"], "settled": bool(ke and ke[-1] < kinetic), "lost": r["lost"],
           "history": r["history"], "poses": poses}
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
