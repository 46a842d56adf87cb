"""Every grain of a labelled image as bodies (`BodySet`, `build_bodies`), their files, a set moved, scaled, bounded."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError
from ..io.images import check_spacing
from ..options import with_fields
from .fit import FIT_ITERATIONS
from .levelset import GRID_CELLS
from .mass import check_clump_options, check_iterations
from .meshes import MESH_FACES, Body, one_body_from_mask

__all__ = [
    "KINDS",
    "LEVEL_SET_ENGINES",
    "BodyOptions",
    "BodySet",
    "build_bodies",
    "write_bodies",
    "moved",
    "scaled",
    "bounding_radii",
]

# ----------------------------------------------------------------------------------------------
# all grains of a labelled image
# ----------------------------------------------------------------------------------------------
ERROR_COLUMNS = (
    "precision",
    "dice",
    "volume_error",
    "inertia_error",
    "hausdorff_over_deq",
    "centroid_offset_over_deq",
    "spheres",
    "rmin_over_req",
    "mesh_faces",
    "mesh_volume_error",
    "ls_precision",
    "ls_dice",
    "ls_volume_error",
    "ls_hausdorff_over_deq",
    "ls_grid_points",
    "ls_grid_spacing",
    "ls_nodes",
)

#: what `BodyOptions.kind` takes: multi-sphere clumps, or level sets (LS-DEM, YADE only) beside them
KINDS = ("clump", "levelset")
#: the engines that take level-set bodies
LEVEL_SET_ENGINES = ("yade",)


#: the arrays of a `BodySet` that `BodySet.save` writes and `BodySet.load` reads
_ARRAYS = (
    "labels",
    "volume",
    "centroid",
    "inertia",
    "sphere_body",
    "centers",
    "radii",
    "vert_start",
    "vertices",
    "face_start",
    "faces",
)
#: the level sets' arrays (empty for clumps): grid values of every body one after another
_LS_ARRAYS = ("ls_start", "ls_phi", "ls_shape", "ls_origin", "ls_spacing", "ls_rotation", "ls_principal", "ls_nodes")


@dataclass(repr=False)
class BodySet:
    """The bodies of a pack, in the engines' (x, y, z) frame (lengths in the pack's units).

    Stored flat: sphere ``j`` belongs to body ``sphere_body[j]`` (an index into the arrays, not a label);
    mesh ``i`` is ``vertices[vert_start[i]:vert_start[i+1]]`` and ``faces[face_start[i]:face_start[i+1]]``
    (face indices local to the body's vertices). Level sets (``kind = "levelset"``): body ``i``'s grid values are
    ``ls_phi[ls_start[i]:ls_start[i+1]]`` in the shape ``ls_shape[i]``, its frame ``ls_rotation[i]`` (columns: the
    local axes) about its centroid; every ``ls_`` array is empty for clumps alone.
    """

    labels: np.ndarray
    volume: np.ndarray
    centroid: np.ndarray
    inertia: np.ndarray
    sphere_body: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    vert_start: np.ndarray
    vertices: np.ndarray
    face_start: np.ndarray
    faces: np.ndarray
    errors: dict
    spacing: tuple
    meta: dict
    ls_start: np.ndarray = None
    ls_phi: np.ndarray = None
    ls_shape: np.ndarray = None
    ls_origin: np.ndarray = None
    ls_spacing: np.ndarray = None
    ls_rotation: np.ndarray = None
    ls_principal: np.ndarray = None
    ls_nodes: np.ndarray = None

    def __post_init__(self):
        empty = {
            "ls_start": np.zeros(1, np.int64),
            "ls_phi": np.zeros(0, np.float32),
            "ls_shape": np.zeros((0, 3), np.int64),
            "ls_origin": np.zeros((0, 3)),
            "ls_spacing": np.zeros(0),
            "ls_rotation": np.zeros((0, 3, 3)),
            "ls_principal": np.zeros((0, 3)),
            "ls_nodes": np.zeros(0, np.int64),
        }
        for k, v in empty.items():
            if getattr(self, k) is None:
                object.__setattr__(self, k, v)

    @property
    def has_level_sets(self) -> bool:
        """Every body carries a level set (``kind = "levelset"``)."""
        return len(self) > 0 and len(self.ls_nodes) == len(self)

    def without_level_sets(self) -> "BodySet":
        """The same bodies as their clumps alone (the level-set arrays dropped).

        Returns
        -------
        BodySet
        """
        return replace(self, **{k: None for k in _LS_ARRAYS})

    @property
    def kind(self) -> str:
        return "levelset" if self.has_level_sets else "clump"

    def level_set(self, i: int):
        """Body ``i``'s `LevelSet` (an `InputError` for clumps)."""
        from .levelset import LevelSet

        if not self.has_level_sets:
            raise InputError("these bodies are clumps: build them with [bodies] kind = 'levelset' for level sets")
        return LevelSet(
            phi=self.ls_phi[self.ls_start[i] : self.ls_start[i + 1]].reshape(tuple(self.ls_shape[i])),
            origin=self.ls_origin[i],
            spacing=float(self.ls_spacing[i]),
            rotation=self.ls_rotation[i],
            centroid=self.centroid[i],
            principal=self.ls_principal[i],
            volume=float(self.volume[i]),
            nodes=int(self.ls_nodes[i]),
        )

    def __len__(self) -> int:
        return int(self.labels.size)

    def __getitem__(self, i: int) -> Body:
        s = self.sphere_body == i
        v0, v1 = self.vert_start[i], self.vert_start[i + 1]
        f0, f1 = self.face_start[i], self.face_start[i + 1]
        return Body(
            label=int(self.labels[i]),
            centers=self.centers[s],
            radii=self.radii[s],
            volume=float(self.volume[i]),
            centroid=self.centroid[i],
            inertia=self.inertia[i],
            vertices=self.vertices[v0:v1],
            faces=self.faces[f0:f1],
            errors={k: float(v[i]) for k, v in self.errors.items()},
            level_set=self.level_set(i) if self.has_level_sets else None,
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __repr__(self) -> str:
        ls = f", {len(self)} level sets" if self.has_level_sets else ""
        return f"BodySet({len(self)} bodies, {self.radii.size} spheres, {len(self.faces)} faces{ls})"

    @property
    def equivalent_radius(self) -> np.ndarray:
        return (3.0 * self.volume / (4.0 * np.pi)) ** (1.0 / 3.0)

    @classmethod
    def from_bodies(cls, bodies, *, spacing=(1.0, 1.0, 1.0), meta=None) -> "BodySet":
        bodies = list(bodies)
        if not bodies:
            raise InputError("no bodies: the pack holds no grains")
        nv = np.cumsum([0] + [len(b.vertices) for b in bodies])
        nf = np.cumsum([0] + [len(b.faces) for b in bodies])
        keys = [k for k in ERROR_COLUMNS if all(k in b.errors for b in bodies)]
        sets = [b.level_set for b in bodies]
        ls = {}
        if all(x is not None for x in sets):
            ls = dict(
                ls_start=np.cumsum([0] + [x.phi.size for x in sets]).astype(np.int64),
                ls_phi=np.concatenate([x.phi.ravel() for x in sets]).astype(np.float32),
                ls_shape=np.array([x.shape for x in sets], np.int64),
                ls_origin=np.array([x.origin for x in sets], float),
                ls_spacing=np.array([x.spacing for x in sets], float),
                ls_rotation=np.array([x.rotation for x in sets], float),
                ls_principal=np.array([x.principal for x in sets], float),
                ls_nodes=np.array([x.nodes for x in sets], np.int64),
            )
        elif any(x is not None for x in sets):
            raise InputError("some bodies have level sets and some do not: a body set is one kind")
        return cls(
            labels=np.array([b.label for b in bodies], np.int64),
            volume=np.array([b.volume for b in bodies]),
            centroid=np.array([b.centroid for b in bodies]).reshape(-1, 3),
            inertia=np.array([b.inertia for b in bodies]).reshape(-1, 3, 3),
            sphere_body=np.concatenate([np.full(b.n_spheres, i) for i, b in enumerate(bodies)]),
            centers=np.concatenate([b.centers for b in bodies]).reshape(-1, 3),
            radii=np.concatenate([b.radii for b in bodies]),
            vert_start=nv,
            vertices=np.concatenate([b.vertices for b in bodies]).reshape(-1, 3),
            face_start=nf,
            faces=np.concatenate([b.faces for b in bodies]).reshape(-1, 3).astype(np.int64),
            errors={k: np.array([b.errors[k] for b in bodies], float) for k in keys},
            spacing=tuple(float(s) for s in spacing),
            meta=dict(meta or {}),
            **ls,
        )

    def save(self, path) -> None:
        """One ``.npz`` (written atomically)."""
        import json

        from ..io.atomic import atomic_path

        arrays = {k: getattr(self, k) for k in _ARRAYS + _LS_ARRAYS}
        arrays.update({f"error_{k}": v for k, v in self.errors.items()})
        arrays["spacing"] = np.asarray(self.spacing)
        arrays["meta"] = np.array(json.dumps(self.meta, default=str))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)

    @classmethod
    def load(cls, path) -> "BodySet":
        import json

        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        errors = {k[6:]: d.pop(k) for k in list(d) if k.startswith("error_")}
        return cls(
            **{k: d[k] for k in _ARRAYS},
            **{k: d[k] for k in _LS_ARRAYS if k in d},
            errors=errors,
            spacing=tuple(d["spacing"].tolist()),
            meta=json.loads(str(d["meta"])),
        )

    def summary(self) -> dict:
        """The summary.json ``bodies`` group."""
        prec = self.errors.get("precision", np.array([np.nan]))
        counts = np.bincount(self.sphere_body, minlength=len(self))
        rmin = np.array([self.radii[self.sphere_body == i].min() for i in range(len(self))])
        out = {
            "count": len(self),
            "spheres_total": int(self.radii.size),
            "precision_median": float(np.median(prec)),
            "precision_p05": float(np.percentile(prec, 5)),
            "spheres_mean": float(counts.mean()),
            "rmin_over_req_min": float((rmin / self.equivalent_radius).min()),
            "faces_mean": float(np.diff(self.face_start).mean()),
            "kind": self.kind,
        }
        if self.has_level_sets:
            lp = self.errors.get("ls_precision", np.array([np.nan]))
            lv = self.errors.get("ls_volume_error", np.array([np.nan]))
            out.update(
                levelset_precision_median=float(np.median(lp)),
                levelset_precision_p05=float(np.percentile(lp, 5)),
                levelset_volume_error_max=float(np.max(lv)),
                levelset_grid_spacing_median=float(np.median(self.ls_spacing)),
                levelset_grid_points_total=int(self.ls_phi.size),
                levelset_nodes_mean=float(self.ls_nodes.mean()),
            )
        return out


def _grain_task(args):
    label, crop, spacing, offset, kw = args
    return one_body_from_mask(label, crop, spacing, offset, **kw)


@dataclass(frozen=True)
class BodyOptions:
    """How `build_bodies` makes each grain's body, checked when made.

    Parameters
    ----------
    spheres : int
        Member spheres per clump, at most (`clump`).
    precision : float, optional
        Stop each clump at this voxel precision: the cheapest clump for it (`clump`).
    min_radius : float
        The smallest member sphere over the grain's equivalent radius, in (0, 1] (it sets the timestep).
    mesh_faces : int or None
        Target faces per mesh (0 keeps all, None makes no meshes).
    min_voxels : int
        Grains smaller than this are left out (and counted in ``meta['skipped']``).
    iterations : int, optional
        L-BFGS-B iterations per round of `optimise_clump` on each clump (0: the greedy cover alone; default
        `FIT_ITERATIONS`).
    kind : {"clump", "levelset"}
        ``"levelset"``: each body also gets its grain's level set (`grainforge.bodies.levelset.level_set`) and
        its mesh is the level set's zero surface; YADE settles level sets (LS-DEM), the clumps stay for the
        other engines' decks and the start's overlap removal.
    grid_spacing : float, optional
        Level-set grid spacing, pack units (default: the equivalent diameter over ``grid_cells``, at most a voxel).
    grid_cells : float
        Level-set grid cells per equivalent diameter when ``grid_spacing`` is not given.
    nodes : int, optional
        Surface nodes per level set (default: the surface area over the grid spacing squared).
    """

    spheres: int = 20
    precision: float | None = None
    min_radius: float = 0.3
    mesh_faces: int | None = MESH_FACES
    min_voxels: int = 1
    iterations: int | None = None
    kind: str = "clump"
    grid_spacing: float | None = None
    grid_cells: float = GRID_CELLS
    nodes: int | None = None

    def __post_init__(self):
        check_clump_options(min_radius=self.min_radius, mesh_faces=self.mesh_faces, min_voxels=self.min_voxels)
        check_iterations(FIT_ITERATIONS if self.iterations is None else self.iterations)
        if self.kind not in KINDS:
            raise InputError(f"kind must be one of {', '.join(map(repr, KINDS))}, got {self.kind!r}")
        if self.grid_spacing is not None and not (
            isinstance(self.grid_spacing, (int, float)) and np.isfinite(self.grid_spacing) and self.grid_spacing > 0
        ):
            raise InputError(f"grid_spacing must be a positive length, got {self.grid_spacing!r}")

    @property
    def level_set(self) -> dict | None:
        """The `level_set` keywords of each grain (None for clumps alone)."""
        if self.kind != "levelset":
            return None
        return {"grid_spacing": self.grid_spacing, "grid_cells": self.grid_cells, "nodes": self.nodes}


def build_bodies(
    labels,
    *,
    spacing=None,
    options: BodyOptions | None = None,
    workers=None,
    progress=False,
    meta=None,
    client=None,
    **fields,
) -> BodySet:
    """Every grain of a labelled 3D image -> `BodySet`.

    Parameters
    ----------
    labels : ndarray of int, 3D (0 is void)
        The grains.
    spacing : float or sequence of 3 float
        Voxel size per axis.
    options : BodyOptions, optional
        Spheres, precision, smallest sphere, mesh faces, smallest grain, fit iterations; default `BodyOptions()`.
    workers : int, optional
        Processes (default: the CPUs available, at most 8); 1 runs in this process.
    progress : bool
        A progress bar over the grains.
    meta : dict, optional
        Stored with the body set (``BodySet.meta``).
    client : distributed.Client, optional
        Build the grains' bodies on this Dask cluster instead of this machine's processes.
    **fields
        `BodyOptions` fields to replace (``spheres=24``, ``mesh_faces=None``, ...).

    Returns
    -------
    BodySet
        One body per grain of at least ``min_voxels`` voxels, in label order.
    """
    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise InputError(f"bodies need a 3D labelled image, got {lab.ndim}D")
    if not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be integers, got dtype {lab.dtype}")
    o = with_fields(BodyOptions, options, fields, owner="build_bodies")
    sp = np.asarray(check_spacing(spacing, 3))
    spheres, precision, min_radius, mesh_faces, min_voxels = (
        o.spheres, o.precision, o.min_radius, o.mesh_faces, o.min_voxels
    )  # fmt: skip
    iterations = check_iterations(FIT_ITERATIONS if o.iterations is None else o.iterations)
    objects = ndi.find_objects(lab)
    sizes = np.bincount(lab.ravel())
    kw = dict(
        spheres=spheres,
        precision=precision,
        min_radius=min_radius,
        mesh_faces=mesh_faces,
        iterations=iterations,
        level_set=o.level_set,
    )
    tasks, skipped = [], 0
    for i, sl in enumerate(objects):
        if sl is None:
            continue
        if sizes[i + 1] < min_voxels:
            skipped += 1
            continue
        tasks.append((i + 1, lab[sl] == i + 1, sp, np.array([s.start for s in sl]) * sp, kw))
    if not tasks:
        raise InputError(
            "the labelled image holds no grains" + (f" of at least {min_voxels} voxels" if skipped else "")
        )
    from ..parallel import pmap

    out = pmap(_grain_task, tasks, workers=workers, progress=progress, desc="bodies", client=client)
    meta = dict(
        meta or {},
        skipped=skipped,
        spheres=spheres,
        precision=precision,
        min_radius=min_radius,
        mesh_faces=mesh_faces,
        iterations=iterations,
        kind=o.kind,
    )
    if o.level_set is not None:
        meta.update(grid_spacing=o.grid_spacing, grid_cells=o.grid_cells, nodes=o.nodes)
    return BodySet.from_bodies(out, spacing=sp, meta=meta)


# ----------------------------------------------------------------------------------------------
# a body set moved, scaled, bounded
# ----------------------------------------------------------------------------------------------
def write_bodies(bodies: BodySet, folder, *, density: float = 2650.0, meshes: bool = True) -> dict:
    """Write a body set's files into ``folder``: ``bodies.npz`` (`BodySet.save`), ``yade/clumps.txt`` and
    ``yade/bodies.csv`` (YADE clumps and the body table), ``liggghts/`` (multisphere templates) and, with
    ``meshes``, ``meshes/`` (one STL per body; an empty folder otherwise).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    folder : path-like
        The folder the body files go into (each file written atomically).
    density : float
        kg/m^3, written into the LIGGGHTS templates.
    meshes : bool
        Write the bodies' meshes (they must have them).

    Returns
    -------
    dict
        ``{"bodies", "clumps", "templates", "meshes"}`` to the paths written.
    """
    from ..io import dem

    folder = Path(folder)
    out = {"bodies": folder / "bodies.npz", "clumps": folder / "yade", "templates": folder / "liggghts"}
    bodies.save(out["bodies"])
    dem.write_yade_clumps(out["clumps"] / "clumps.txt", bodies)
    dem.write_body_table(out["clumps"] / "bodies.csv", bodies)
    dem.write_liggghts_templates(out["templates"], bodies, density=density)
    out["meshes"] = folder / "meshes"
    if meshes:
        dem.write_stl_meshes(out["meshes"], bodies)
    else:
        out["meshes"].mkdir(parents=True, exist_ok=True)
    return out


def moved(bodies: BodySet, poses) -> BodySet:
    """The bodies at ``poses``: spheres, meshes, centroids and inertia tensors moved.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    poses : array-like, shape (n, 7)
        ``(x, y, z, qw, qx, qy, qz)`` per body: a point p of body i goes to R(q) (p - centroid_i) + (x, y, z).

    Returns
    -------
    BodySet
    """

    from ..geometry import quat_to_matrix

    poses = np.asarray(poses, float)
    if poses.shape != (len(bodies), 7):
        raise InputError(f"poses must be ({len(bodies)}, 7), got {poses.shape}")
    rots = np.array([quat_to_matrix(q) for q in poses[:, 3:]])
    c0 = bodies.centroid
    sb = bodies.sphere_body
    centers = np.einsum("nij,nj->ni", rots[sb], bodies.centers - c0[sb]) + poses[sb, :3]
    vb = np.repeat(np.arange(len(bodies)), np.diff(bodies.vert_start))
    verts = np.einsum("nij,nj->ni", rots[vb], bodies.vertices - c0[vb]) + poses[vb, :3] if len(vb) else bodies.vertices
    inertia = np.einsum("nij,njk,nlk->nil", rots, bodies.inertia, rots)
    ls = {"ls_rotation": np.einsum("nij,njk->nik", rots, bodies.ls_rotation)} if bodies.has_level_sets else {}
    return replace(bodies, centroid=poses[:, :3].copy(), centers=centers, vertices=verts, inertia=inertia, **ls)


def scaled(bodies: BodySet, unit: float) -> BodySet:
    """The bodies with every length multiplied by ``unit`` (volumes by unit^3, inertia per unit density
    by unit^5).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    unit : float
        Metres per length unit of the pack.

    Returns
    -------
    BodySet
    """
    from dataclasses import replace

    return replace(
        bodies,
        centroid=bodies.centroid * unit,
        centers=bodies.centers * unit,
        radii=bodies.radii * unit,
        vertices=bodies.vertices * unit,
        volume=bodies.volume * unit**3,
        inertia=bodies.inertia * unit**5,
        ls_phi=(bodies.ls_phi * unit).astype(np.float32),
        ls_origin=bodies.ls_origin * unit,
        ls_spacing=bodies.ls_spacing * unit,
        ls_principal=bodies.ls_principal * unit**5,
    )


def bounding_radii(bodies: BodySet) -> np.ndarray:
    """Per body: the radius about its centroid that holds all its member spheres (and its mesh).

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.

    Returns
    -------
    ndarray, shape (n,)
    """
    sb = bodies.sphere_body
    reach = np.linalg.norm(bodies.centers - bodies.centroid[sb], axis=1) + bodies.radii
    out = np.zeros(len(bodies))
    np.maximum.at(out, sb, reach)
    if len(bodies.vertices):
        vb = np.repeat(np.arange(len(bodies)), np.diff(bodies.vert_start))
        np.maximum.at(out, vb, np.linalg.norm(bodies.vertices - bodies.centroid[vb], axis=1))
    return out
