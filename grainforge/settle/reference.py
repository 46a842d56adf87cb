"""The doctor's reference settle: the snow's grains as clumps at their places, the box laid 2 x 2 x 2, and an
engine's rate on it (`reference_rate`)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from ..engines import engine_module
from ..engines.physics import Material
from .run import settle
from .start import build_poses, relax

__all__ = ["reference_rate"]


@functools.lru_cache(maxsize=1)
def _reference_pack():
    """`reference_rate`'s bodies, box and start (made once a process): the snow scan's grains relaxed in a
    box of the scan, laid 2 x 2 x 2 (about 21 000 spheres: enough for threads and ranks to share work)."""
    from .. import containers
    from ..bodies import BodySet, build_bodies
    from ..data import snow
    from ..segment import segment

    labels = segment(snow()).labels
    one = build_bodies(labels, spacing=(1.0, 1.0, 1.0), spheres=8, mesh_faces=None, workers=1, iterations=0)
    nz, ny, nx = labels.shape
    poses = relax(one, containers.box(float(nx), float(ny), float(nz)), build_poses(one, (1.0, 1.0, 1.0))).poses
    tiles = [np.array([i * nx, j * ny, k * nz], float) for k in range(2) for j in range(2) for i in range(2)]
    bodies = BodySet.from_bodies(list(one) * len(tiles))
    start = np.concatenate([np.hstack([poses[:, :3] + shift, poses[:, 3:]]) for shift in tiles])
    return bodies, containers.box(2.0 * nx, 2.0 * ny, 2.0 * nz), start


def reference_rate(engine: str, workdir, *, parallel: int = 1, steps: int = 1000) -> dict:
    """This machine's settle rate for ``engine``: the bundled snow scan's grains as 8-sphere clumps at their
    places, their overlaps removed (`relax`), the scan's box laid 2 x 2 x 2, under gravity.

    Two runs, of a tenth of ``steps`` and of ``steps``: the rate is the sphere-steps of the difference over its
    seconds, so the engine's start-up and the files it reads and writes are not in it (a settle's own rate,
    over its whole run, is that plus its start-up). The pack is dense from the first step, as a generated
    start is, so its sphere-steps per second are those of a settle's contacts. ``grainforge doctor --rates``
    runs it for every engine and keeps the rates (`grainforge.engines.rates.record_rate`).

    Parameters
    ----------
    engine : str
        "yade", "liggghts" or "lammps".
    workdir : path-like
        The runs' folder.
    parallel : int
        YADE's threads or LAMMPS' ranks (LIGGGHTS runs one process).
    steps : int
        Steps of the longer run (neither is expected to settle).

    Returns
    -------
    dict
        ``sphere_steps_per_second``, ``spheres``, ``steps`` and ``seconds`` of the difference, and the longer
        run's ``pace``.
    """
    from ..engines import contact_young

    bodies, box, start = _reference_pack()
    law = engine_module(engine).CONTACT_LAW
    young = contact_young(bodies, box, density=2650.0, unit=1e-3, law=law)
    runs = []
    for n in (max(1, steps // 10), steps):
        runs.append(
            settle(
                bodies,
                box,
                workdir=Path(workdir) / f"steps-{n}",
                engine=engine,
                unit=1e-3,
                material=Material(young=young),
                max_steps=n,
                check_every=max(1, n // 2),
                threads=parallel,
                ranks=parallel,
                poses=start,
                start="generated",
            )
        )
    short, long = runs
    d_steps, d_seconds = long.steps - short.steps, long.seconds - short.seconds
    return {
        "sphere_steps_per_second": d_steps * len(bodies.radii) / max(d_seconds, 1e-9),
        "spheres": int(len(bodies.radii)),
        "steps": int(d_steps),
        "seconds": float(d_seconds),
        "pace": long.pace,
    }
