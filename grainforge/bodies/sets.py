"""Every grain of a labelled image as bodies (`BodySet`, `build_bodies`), their files, a set moved, scaled, bounded."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from ..errors import InputError
from ..io.images import check_spacing
from ..options import with_fields
from .fit import FIT_ITERATIONS
from .mass import check_clump_options, check_iterations
from .meshes import MESH_FACES, Body, one_body_from_mask

__all__ = ["BodyOptions", "BodySet", "build_bodies", "write_bodies", "moved", "scaled", "bounding_radii"]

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
)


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


@dataclass(repr=False)
class BodySet:
    """The bodies of a pack, in the engines' (x, y, z) frame (lengths in the pack's units).

    Stored flat: sphere ``j`` belongs to body ``sphere_body[j]`` (an index into the arrays, not a label);
    mesh ``i`` is ``vertices[vert_start[i]:vert_start[i+1]]`` and ``faces[face_start[i]:face_start[i+1]]``
    (face indices local to the body's vertices).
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
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __repr__(self) -> str:
        return f"BodySet({len(self)} bodies, {self.radii.size} spheres, {len(self.faces)} faces)"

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
        )

    def save(self, path) -> None:
        """One ``.npz`` (written atomically)."""
        import json

        from ..io.atomic import atomic_path

        arrays = {k: getattr(self, k) for k in _ARRAYS}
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
            errors=errors,
            spacing=tuple(d["spacing"].tolist()),
            meta=json.loads(str(d["meta"])),
        )

    def summary(self) -> dict:
        """The summary.json ``bodies`` group."""
        prec = self.errors.get("precision", np.array([np.nan]))
        counts = np.bincount(self.sphere_body, minlength=len(self))
        rmin = np.array([self.radii[self.sphere_body == i].min() for i in range(len(self))])
        return {
            "count": len(self),
            "spheres_total": int(self.radii.size),
            "precision_median": float(np.median(prec)),
            "precision_p05": float(np.percentile(prec, 5)),
            "spheres_mean": float(counts.mean()),
            "rmin_over_req_min": float((rmin / self.equivalent_radius).min()),
            "faces_mean": float(np.diff(self.face_start).mean()),
        }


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
    """

    spheres: int = 20
    precision: float | None = None
    min_radius: float = 0.3
    mesh_faces: int | None = MESH_FACES
    min_voxels: int = 1
    iterations: int | None = None

    def __post_init__(self):
        check_clump_options(min_radius=self.min_radius, mesh_faces=self.mesh_faces, min_voxels=self.min_voxels)
        check_iterations(FIT_ITERATIONS if self.iterations is None else self.iterations)


def build_bodies(
    labels, *, spacing=None, options: BodyOptions | None = None, workers=None, progress=False, meta=None, **fields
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
    kw = dict(spheres=spheres, precision=precision, min_radius=min_radius, mesh_faces=mesh_faces, iterations=iterations)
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

    out = pmap(_grain_task, tasks, workers=workers, progress=progress, desc="bodies")
    meta = dict(
        meta or {},
        skipped=skipped,
        spheres=spheres,
        precision=precision,
        min_radius=min_radius,
        mesh_faces=mesh_faces,
        iterations=iterations,
    )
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
    from dataclasses import replace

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
    return replace(bodies, centroid=poses[:, :3].copy(), centers=centers, vertices=verts, inertia=inertia)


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
