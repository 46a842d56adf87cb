"""Export: DEM input decks that run as they are, one folder per format.

Each deck takes a `grainforge.bodies.BodySet` at its final poses and a `grainforge.containers.Container`
in the pack's length unit, ``unit`` metres per length unit, and is written atomically by its engine's
module: ``yade_deck/`` (`grainforge.engines.yade.write_deck`: ``yade -n -x yade_deck/run.py``),
``liggghts_deck/`` (`grainforge.engines.liggghts.write_deck`: ``liggghts -in in.pack``), ``lammps_deck/``
(`grainforge.engines.lammps.write_deck`: ``mpirun -np N lmp -in in.pack``); ``vtk/``
(`write_vtk_deck`: ``spheres.vtp``, ``meshes.vtp``, ``container.vtp`` for ParaView; pyvista, imported only
here).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .engines import lammps, liggghts, yade
from .errors import InputError

__all__ = ["FORMATS", "export", "write_vtk_deck"]

FORMATS = ("yade", "liggghts", "lammps", "vtk")


def write_vtk_deck(folder, bodies, container) -> Path:
    """``spheres.vtp``, ``meshes.vtp`` (when the bodies have meshes) and ``container.vtp``.

    Parameters
    ----------
    folder : path-like
        Written atomically.
    bodies : BodySet
        The DEM bodies.
    container : Container
        The container.

    Returns
    -------
    Path
    """
    from .errors import require
    from .io.atomic import atomic_dir
    from .io.dem import write_vtk

    pv = require("pyvista", "render")
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_vtk(tmp, bodies)
        v, f = container.vertices, container.faces
        pv.PolyData(np.asarray(v, float), np.hstack([np.full((len(f), 1), 3), f]).ravel()).save(
            str(tmp / "container.vtp")
        )
    return folder


def export(
    bodies, container, folder, *, formats=FORMATS, material, hertz_material=None, unit: float = 1.0, **study
) -> dict:
    """Write the decks of ``formats`` into ``folder``: ``yade_deck/``, ``liggghts_deck/``, ``lammps_deck/``, ``vtk/``.

    Parameters
    ----------
    bodies : BodySet
        At their final poses, pack units.
    container : Container
        The container.
    folder : path-like
        The folder the decks go into (each deck folder replaced only when the new one is complete).
    formats : sequence of str
        Some of `FORMATS`.
    material : Material
        The YADE deck's (linear contacts).
    hertz_material : Material, optional
        The LIGGGHTS and LAMMPS decks' (default ``material``): their Hertz contacts need a stiffer E for the
        same overlaps as YADE's linear ones (`grainforge.engines.physics.contact_young` with ``law='hertz'``).
    unit : float
        Metres per pack length unit.
    **study
        To the YADE deck (``study``, ``steps``, ``strain``, ...) and, where they apply (``steps``,
        ``gravity``, ``dt``, ``dt_factor``), to the LIGGGHTS and LAMMPS decks.

    Returns
    -------
    dict
        {format: folder}
    """
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise InputError(f"export formats must be some of {', '.join(FORMATS)}, got {list(formats)!r}")
    folder = Path(folder)
    hertz = hertz_material or material
    shared = {k: v for k, v in study.items() if k in ("steps", "gravity", "dt", "dt_factor")}
    out = {}
    if "yade" in formats:
        out["yade"] = yade.write_deck(folder / "yade_deck", bodies, container, material=material, unit=unit, **study)
    if "liggghts" in formats:
        out["liggghts"] = liggghts.write_deck(
            folder / "liggghts_deck", bodies, container, material=hertz, unit=unit, **shared
        )
    if "lammps" in formats:
        out["lammps"] = lammps.write_deck(
            folder / "lammps_deck", bodies, container, material=hertz, unit=unit, **shared
        )
    if "vtk" in formats:
        out["vtk"] = write_vtk_deck(folder / "vtk", bodies, container)
    return out
