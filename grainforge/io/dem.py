"""Writers of DEM bodies: YADE clump text, LIGGGHTS multisphere templates, STL meshes, VTK for ParaView.

Every writer takes a `grainforge.bodies.BodySet` (the engines' (x, y, z) frame) and writes atomically.
Formats:

- ``clumps.txt`` (YADE, ``ymport.textClumps`` and ``yade_scripts/grainforge_yade.py``): ``x y z r id``
  per member sphere, one clump's lines consecutive, ``#`` header lines, no blank lines.
- ``bodies.csv``: per body its index (the clump id), grain label, volume, centroid and inertia tensor
  about the centroid, per unit density: the exact values an engine must be given.
- ``liggghts/body_NNNNN.txt`` (LIGGGHTS ``particletemplate/multisphere ... spheres file``): ``x y z r``
  relative to the grain's centroid, exactly the body's sphere count (at least 2);
  ``liggghts/templates.in`` holds the matching ``fix particletemplate/multisphere`` commands with the
  grain's own mass and inertia tensor, and a ``particledistribution/discrete`` over them.
- ``meshes/body_NNNNN.stl`` binary STL; ``spheres.vtp`` (points with ``radius`` and ``body`` arrays) and
  ``meshes.vtp`` (faces with a ``body`` cell array), read by ParaView (glyph the spheres by radius).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import EngineError, InputError
from .atomic import atomic_dir, atomic_path, write_text

__all__ = [
    "write_yade_clumps",
    "write_body_table",
    "primes_above",
    "liggghts_template_line",
    "liggghts_template_commands",
    "template_name",
    "write_liggghts_templates",
    "write_stl_meshes",
    "write_vtk",
    "read_dump_last",
]

FMT = "%.17g"  # round-trip floats: poses and quaternions must survive the text


def _g(v) -> str:
    return FMT % float(v)


def write_yade_clumps(path, bodies) -> Path:
    """``x y z r id`` lines, one clump's spheres consecutive (YADE ``ymport.textClumps``).

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    bodies : BodySet
        The DEM bodies.

    Returns
    -------
    Path
    """
    lines = ["# grainforge clumps: x y z r clumpId (engine frame, pack units); masses in bodies.csv"]
    for j in range(bodies.radii.size):
        c = bodies.centers[j]
        lines.append(f"{_g(c[0])} {_g(c[1])} {_g(c[2])} {_g(bodies.radii[j])} {int(bodies.sphere_body[j])}")
    return write_text(path, "\n".join(lines) + "\n")


BODY_COLUMNS = ("id", "label", "volume", "cx", "cy", "cz", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")


def write_body_table(path, bodies) -> Path:
    """``bodies.csv``: exact volume, centroid and inertia (about the centroid, per unit density).

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    bodies : BodySet
        The DEM bodies.

    Returns
    -------
    Path
    """
    rows = [",".join(BODY_COLUMNS)]
    for i in range(len(bodies)):
        c, t = bodies.centroid[i], bodies.inertia[i]
        vals = [bodies.volume[i], *c, t[0, 0], t[1, 1], t[2, 2], t[0, 1], t[0, 2], t[1, 2]]
        rows.append(f"{i},{int(bodies.labels[i])}," + ",".join(_g(v) for v in vals))
    return write_text(path, "\n".join(rows) + "\n")


def write_level_sets(path, bodies) -> Path:
    """``levelsets.npz``: every body's level set as YADE's ``levelSetBody`` takes it (``grainforge_yade.py``
    reads it): ``phi`` (all grid values, body after body, x fastest last: index (i, j, k) of body ``b`` is
    ``phi[start[b] + (i * ny + j) * nz + k]``), ``start``, ``shape`` (nx, ny, nz), ``origin`` (local coordinates
    of grid point 0), ``spacing``, ``rotation`` (columns: the local axes in the pack frame), ``principal``
    (principal inertia per unit density about the local axes), ``nodes`` (surface nodes).

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    bodies : BodySet
        DEM bodies with level sets (``kind = "levelset"``).

    Returns
    -------
    Path
    """
    if not bodies.has_level_sets:
        raise InputError("these bodies have no level sets: build them with [bodies] kind = 'levelset'")
    arrays = {
        "phi": bodies.ls_phi.astype(np.float64),
        "start": bodies.ls_start,
        "shape": bodies.ls_shape,
        "origin": bodies.ls_origin,
        "spacing": bodies.ls_spacing,
        "rotation": bodies.ls_rotation,
        "principal": bodies.ls_principal,
        "nodes": bodies.ls_nodes,
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return path


def primes_above(start: int, n: int) -> list[int]:
    """The first ``n`` primes above ``start``: LIGGGHTS wants a prime seed above 10000 per fix.

    Parameters
    ----------
    start, n : int
        The value the primes exceed, and how many.

    Returns
    -------
    list of int
    """
    out, k = [], start + 1
    while len(out) < n:
        if k > 1 and all(k % d for d in range(2, int(k**0.5) + 1)):
            out.append(k)
        k += 1
    return out


def liggghts_template_line(
    bodies,
    i: int,
    *,
    density: float,
    seed: int,
    folder: str = ".",
    body_type: int | None = None,
    atom_type: int = 1,
    ntry: int = 100000,
) -> str:
    """The ``fix tmpl{i} particletemplate/multisphere`` command of body ``i``: its exact mass and inertia tensor
    (``use_density``: the body volume is mass over density), multisphere type ``body_type`` (default ``i + 1``;
    LIGGGHTS wants the types of the templates present to run 1, 2, ...), ``seed`` a prime above 10000.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    i : int
        The body's index.
    density : float
        Grain density, kg/m^3.
    seed : int
        LIGGGHTS' prime seed of the template (above 10000).
    folder : str
        How the deck names the templates' folder (relative to where the engine runs).
    body_type : int, optional
        The template's type id in the deck (default ``i + 1``).
    atom_type : int
        The LAMMPS atom type of the wall spheres.
    ntry : int
        LIGGGHTS' Monte Carlo points for the template's volume check.

    Returns
    -------
    str
    """
    s = int(np.count_nonzero(bodies.sphere_body == i))
    m = density * bodies.volume[i]
    t = density * bodies.inertia[i]
    return (
        f"fix tmpl{i} all particletemplate/multisphere {seed} atom_type {atom_type} density constant "
        f"{_g(density)} nspheres {s} ntry {int(ntry)} spheres file {folder}/{template_name(i)} "
        f"scale 1.0 type {i + 1 if body_type is None else int(body_type)} mass {_g(m)} inertia_tensor "
        f"{_g(t[0, 0])} {_g(t[0, 1])} {_g(t[0, 2])} {_g(t[1, 1])} {_g(t[1, 2])} {_g(t[2, 2])} use_density"
    )


def liggghts_template_commands(
    bodies, *, density: float, folder: str = ".", atom_type: int = 1, ntry: int = 100000, seed: int = 10000
) -> str:
    """``fix particletemplate/multisphere`` lines for every body (`liggghts_template_line`), and one
    ``particledistribution/discrete`` ``pdd`` over them with equal weights. ``folder`` is how the deck
    reaches the template files. LIGGGHTS 3.8 re-initialises every template at each ``run`` at a cost that
    grows with the cube of the number of templates (docs/benchmarks.md), so
    for hundreds of bodies insert them in batches (`grainforge.export` does) rather than include all of these.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    density : float
        Grain density, kg/m^3.
    folder : str
        How the deck names the templates' folder (relative to where the engine runs).
    atom_type : int
        The LAMMPS atom type of the wall spheres.
    ntry : int
        LIGGGHTS' Monte Carlo points for each template's volume check.
    seed : int
        The first of the templates' prime seeds (above 10000).

    Returns
    -------
    str
    """
    n = len(bodies)
    primes = primes_above(seed, n + 1)
    lines = [f"# grainforge: {n} multisphere templates with exact mass and inertia (density {density:g})"]
    lines += [
        liggghts_template_line(
            bodies, i, density=density, seed=primes[i], folder=folder, atom_type=atom_type, ntry=ntry
        )
        for i in range(n)
    ]
    weights = " ".join(f"tmpl{i} {1.0 / n:.17g}" for i in range(n))
    lines.append(f"fix pdd all particledistribution/discrete {primes[n]} {n} {weights}")
    return "\n".join(lines) + "\n"


def template_name(i: int) -> str:
    """The file name of body ``i``'s LIGGGHTS template.

    Parameters
    ----------
    i : int
        The body's index.

    Returns
    -------
    str
    """
    return f"body_{i:05d}.txt"


def write_liggghts_templates(folder, bodies, *, density: float = 2650.0, commands: bool = True, **kw) -> Path:
    """One ``x y z r`` file per body (relative to its centroid) and, with ``commands``, ``templates.in``
    (see the module).

    Parameters
    ----------
    folder : path-like
        The folder written (replaced only when the new one is complete).
    bodies : BodySet
        The DEM bodies.
    density : float
        Grain density, kg/m^3.
    commands : bool
        Also write ``templates.in`` with the template commands.
    **kw
        Keywords of `liggghts_template_commands`.

    Returns
    -------
    Path
    """
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        for i in range(len(bodies)):
            s = bodies.sphere_body == i
            if s.sum() < 2:
                raise InputError(
                    f"body {i} has {int(s.sum())} sphere(s); a LIGGGHTS multisphere template needs at least 2: "
                    f"build the bodies with more spheres ([bodies] spheres)"
                )
            rel = bodies.centers[s] - bodies.centroid[i]
            text = "\n".join(f"{_g(x)} {_g(y)} {_g(z)} {_g(r)}" for (x, y, z), r in zip(rel, bodies.radii[s]))
            (tmp / template_name(i)).write_text(text + "\n")
        if commands:
            (tmp / "templates.in").write_text(
                liggghts_template_commands(
                    bodies, density=density, folder=kw.pop("deck_folder", str(folder.name)), **kw
                )
            )
    return folder


def write_stl_meshes(folder, bodies) -> Path:
    """``body_NNNNN.stl`` (binary) per body mesh.

    Parameters
    ----------
    folder : path-like
        The folder written (replaced only when the new one is complete).
    bodies : BodySet
        The DEM bodies.

    Returns
    -------
    Path
    """
    import trimesh

    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        for i, b in enumerate(bodies):
            if len(b.faces) == 0:
                raise ValueError(f"body {i} has no mesh (the bodies were built with mesh_faces=None)")
            trimesh.Trimesh(b.vertices, b.faces, process=False).export(tmp / f"body_{i:05d}.stl")
    return folder


def write_vtk(folder, bodies) -> list[Path]:
    """``spheres.vtp`` and ``meshes.vtp`` for ParaView (pyvista, the ``render`` extra).

    Parameters
    ----------
    folder : path-like
        The folder written (replaced only when the new one is complete).
    bodies : BodySet
        The DEM bodies.

    Returns
    -------
    list of Path
    """
    from ..errors import require

    pv = require("pyvista", "render")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pts = pv.PolyData(np.asarray(bodies.centers, float))
    pts["radius"] = np.asarray(bodies.radii, float)
    pts["body"] = np.asarray(bodies.sphere_body, np.int64)
    out = [folder / "spheres.vtp"]
    with atomic_path(out[0]) as tmp:
        pts.save(str(tmp))
    if len(bodies.faces):
        nf = np.diff(bodies.face_start)
        shift = np.repeat(bodies.vert_start[:-1], nf)
        faces = bodies.faces + shift[:, None]
        cells = np.hstack([np.full((len(faces), 1), 3), faces]).ravel()
        mesh = pv.PolyData(np.asarray(bodies.vertices, float), cells)
        mesh.cell_data["body"] = np.repeat(np.arange(len(bodies)), nf)
        out.append(folder / "meshes.vtp")
        with atomic_path(out[1]) as tmp:
            mesh.save(str(tmp))
    return out


def read_dump_last(path, ncols: int) -> np.ndarray:
    """The rows of the last snapshot of a LAMMPS (or LIGGGHTS) dump file.

    Parameters
    ----------
    path : path-like
        The file read.
    ncols : int
        Columns per row.

    Returns
    -------
    ndarray, shape (rows, ncols)
    """
    lines = Path(path).read_text().splitlines()
    starts = [k for k, l in enumerate(lines) if l.startswith("ITEM: ENTRIES") or l.startswith("ITEM: ATOMS")]
    if not starts:
        raise EngineError(f"{path}: no snapshot in the dump")
    rows = []
    for l in lines[starts[-1] + 1 :]:
        if l.startswith("ITEM"):
            break
        if l.strip():
            rows.append([float(v) for v in l.split()])
    return np.array(rows).reshape(-1, ncols)
