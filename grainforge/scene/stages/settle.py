"""The settle stage's adapter: the container and material of a scene, the settled pack."""

from __future__ import annotations

from ...errors import SceneError
from ..table import COUNT, NONNEGATIVE, NUM, POSITIVE, Context, Param, Stage, between, scene_path
from .bodies import BODY_SOURCES, bodies_source, labels_of

__all__ = [
    "settle_container",
    "settle_material",
    "settle_start",
    "settle_porosity_target",
    "Settled",
    "settle_options_of",
    "SETTLE_STAGE",
]


def settle_container(params, scene_params, ctx: Context):
    """The settle container from ``[settle]``.

    Parameters
    ----------
    params : dict
        The [settle] parameters (``container``: 'auto', 'cylinder', 'box' or 'mesh', with its sizes).
    scene_params : dict
        Every stage's parameters ('auto' reads the [generate] grid and the [bodies] source).
    ctx : Context
        The scene's folder (an STL path is relative to it).

    Returns
    -------
    Container
        In the pack's length unit; 'auto' is the generation grid's container.
    """
    from ... import containers

    kind = params["container"]
    if kind == "auto":
        g = scene_params["generate"]
        if BODY_SOURCES.get(scene_params["bodies"]["source"]) is None or g["shape"] is None:
            raise SceneError(
                "[settle] container = 'auto' takes the generation grid's container; with bodies "
                "from the scan or a mask grid, give container = 'cylinder', 'box' or 'mesh'"
            )
        sp = scene_params["input"]["spacing"]
        sp = [float(sp)] * 3 if isinstance(sp, (int, float)) else [float(v) for v in sp]
        nz, ny, nx = g["shape"]
        if g["container"] == "cylinder":
            r = (g["radius"] if g["radius"] is not None else min(ny, nx) / 2.0) * sp[2]
            return containers.cylinder(r, nz * sp[0], centre=(r, r))
        return containers.box(nx * sp[2], ny * sp[1], nz * sp[0])
    if kind == "cylinder":
        if params["radius"] is None or params["height"] is None:
            raise SceneError("[settle] container = 'cylinder' needs radius and height (the pack's length unit)")
        return containers.cylinder(params["radius"], params["height"], centre=(params["radius"], params["radius"]))
    if kind == "box":
        size = params["size"]
        if not (isinstance(size, list) and len(size) == 3):
            raise SceneError(f"[settle] container = 'box' needs size = [lx, ly, lz], got {size!r}")
        return containers.box(*[float(v) for v in size])
    if kind == "mesh":
        if params["mesh"] is None:
            raise SceneError("[settle] container = 'mesh' needs mesh = 'container.stl' (a watertight STL)")
        return containers.from_mesh(scene_path(params["mesh"], ctx))
    raise SceneError(f"[settle] container must be 'auto', 'cylinder', 'box' or 'mesh', got {kind!r}")


def settle_material(params, bodies, container, scene_params, engine=None):
    """The ``[settle]`` material for an engine.

    Parameters
    ----------
    params : dict
        The [settle] parameters (young, poisson, density, friction, unit).
    bodies : BodySet
        The bodies ('auto' stiffness depends on their size and weight).
    container : Container
        The container (the pack's height under its weight).
    scene_params : dict
        Every stage's parameters.
    engine : str, optional
        The engine whose contact law sets 'auto' stiffness (default: the [settle] engine).

    Returns
    -------
    Material
        ``young = 'auto'`` is `grainforge.engines.contact_young` for these bodies and that engine's law.
    """
    from ...engines import Material, contact_young, engine_module

    young = params["young"]
    if young == "auto":
        tol = scene_params.get("check", {}).get("tolerance", 0.01)
        law = engine_module(engine or params["engine"]).CONTACT_LAW
        young = contact_young(
            bodies,
            container,
            density=params["density"],
            unit=params["unit"],
            tolerance=tol,
            law=law,
            poisson=params["poisson"],
        )
    elif isinstance(young, str):
        raise SceneError(f"[settle] young must be a number (Pa) or 'auto', got {young!r}")
    return Material(young=young, poisson=params["poisson"], density=params["density"], friction=params["friction"])


def settle_start(params, scene_params) -> str:
    """The settle start ``[settle] start`` names.

    Parameters
    ----------
    params : dict
        The [settle] parameters.
    scene_params : dict
        Every stage's parameters (the [bodies] source).

    Returns
    -------
    str
        'pour' or 'generated'; 'auto' is 'generated' for bodies of a generated pack settled in its own
        container (container = 'auto'), else 'pour'.

    Raises
    ------
    SceneError
        An unknown start, or 'generated' for the scan's own grains.
    """
    start = params["start"]
    if start not in ("generated", "pour", "auto"):
        raise SceneError(f"[settle] start must be 'auto', 'pour' or 'generated', got {start!r}")
    if start == "auto":
        generated = BODY_SOURCES.get(scene_params["bodies"]["source"]) is not None
        return "generated" if generated and params["container"] == "auto" else "pour"
    if start == "generated" and BODY_SOURCES.get(scene_params["bodies"]["source"]) is None:
        raise SceneError("[settle] start = 'generated' needs bodies from a generated pack ([bodies] source)")
    return start


def settle_porosity_target(params, scan=None) -> float | None:
    """The interior porosity ``[settle] porosity`` asks for.

    Parameters
    ----------
    params : dict
        The [settle] parameters: ``porosity`` None, a number, or 'scan'.
    scan : Sample, optional
        The scan's sample ('scan' is 1 - its solid fraction in its region); without it (the plan) only the value
        is checked.

    Returns
    -------
    float or None
        The target, or None when there is none (or the scan is not given).
    """
    v = params["porosity"]
    if isinstance(v, str):
        if v != "scan":
            raise SceneError(f"[settle] porosity must be a number in (0, 1) or 'scan', got {v!r}")
        return None if scan is None else 1.0 - float(scan.solid_fraction)
    return v


def settle_options_of(params, material, start: str, progress: bool):
    """The `SettleOptions` of a scene's ``[settle]``.

    Parameters
    ----------
    params : dict
        The [settle] parameters.
    material : Material
        `settle_material`'s.
    start : str
        `settle_start`'s.
    progress : bool
        A progress bar over the engine's steps.

    Returns
    -------
    SettleOptions
        Checked when made.
    """
    from ...engines import SettleOptions

    return SettleOptions(
        engine=params["engine"],
        start=start,
        unit=params["unit"],
        material=material,
        damping=params["damping"],
        dt_factor=params["dt_factor"],
        dt=params["dt"],
        max_steps=params["max_steps"],
        check_every=params["check_every"],
        unbalanced=params["unbalanced"],
        kinetic=params["kinetic"],
        threads=params["threads"],
        ranks=None if params["ranks"] == "auto" else params["ranks"],
        oversubscribe=params["oversubscribe"],
        timeout=params["timeout"],
        stall=params["stall"],
        progress=progress,
    )


def _run_settle(params, inputs, workdir, ctx):
    from ...report import plot_settled, plot_wall_profile
    from ...settle import PorosityTarget, settle_pack, settle_to_porosity

    bodies = inputs["bodies"]
    scene_params = ctx.params
    container = settle_container(params, scene_params, ctx)
    material = settle_material(params, bodies, container, scene_params)
    labels, spacing = labels_of(inputs, scene_params["bodies"]["source"])
    tol = scene_params.get("check", {}).get("tolerance", 0.01)
    target = settle_porosity_target(params, inputs["segment"])
    options = settle_options_of(params, material, settle_start(params, scene_params), ctx.progress)
    run = dict(workdir=workdir / "engine", scan=inputs["segment"], options=options, rng=params["seed"])
    if target is None:
        pack = settle_pack(bodies, container, labels, spacing, tolerance=tol, **run)
    else:
        goal = PorosityTarget(target, params["porosity_tolerance"], params["porosity_tries"])
        pack = settle_to_porosity(bodies, container, labels, spacing, goal, check_tolerance=tol, **run)
    pack.save(workdir)
    res = pack.result
    plot_settled(
        pack.voxels,
        container,
        pack.spacing,
        workdir / "settled.png",
        history=res.history,
        title=f"{len(bodies)} grains settled with {res.engine} from the {res.start} start ({res.steps} steps, "
        f"{'settled' if res.settled else 'NOT settled'})",
    )
    plot_wall_profile(pack.profile, workdir / "wall_profile.png")
    summary = {**pack.summary(), "young": float(material.young)}
    return {"settle": summary}, Settled(pack.bodies, container, pack.voxels, pack.spacing)


class Settled:
    """The settle stage's value: ``bodies`` at rest in their ``container``, and the settled pack as voxels
    (``voxels``, ``spacing``), read from ``settled_labels.tif`` on first use when the stage came from its cache
    (only the flow stage reads them)."""

    def __init__(self, bodies, container, voxels=None, spacing=None, *, path=None):
        self.bodies, self.container, self._voxels, self._spacing, self._path = bodies, container, voxels, spacing, path

    def _read(self):
        if self._voxels is None:
            from ...io.images import read_image

            img = read_image(self._path)
            self._voxels, self._spacing = img.data, tuple(float(v) for v in img.spacing)

    @property
    def voxels(self):
        self._read()
        return self._voxels

    @property
    def spacing(self) -> tuple:
        self._read()
        return self._spacing


def _load_settle(workdir, params, ctx):
    import numpy as np

    from ...bodies import BodySet
    from ...containers import Container

    with np.load(workdir / "container.npz") as z:
        c = Container(str(z["kind"]), z["vertices"], z["faces"], tuple(z["size"].tolist()), z["origin"])
    return Settled(BodySet.load(workdir / "settled.npz"), c, path=workdir / "settled_labels.tif")


def _check_settle(params, outputs, needed, where) -> None:
    """Two calm checks fit in max_steps (when the scene settles); threads and ranks a number or 'auto'."""
    if "settle" in needed:
        from ...engines import check_steps

        check_steps(params["settle"]["max_steps"], params["settle"]["check_every"], where)
    for key in ("threads", "ranks"):
        if isinstance(params["settle"][key], str) and params["settle"][key] != "auto":
            raise SceneError(f"{where}[settle] {key} must be a number or 'auto', got {params['settle'][key]!r}")


SETTLE_STAGE = Stage(
    "settle",
    ("bodies", "segment"),
    {
        "engine": Param("yade", (str,), "'yade', 'liggghts' or 'lammps'"),
        "container": Param("auto", (str,), "'auto' (the generation grid's), 'cylinder', 'box' or 'mesh'"),
        "radius": Param(None, NUM, "cylinder radius (the pack's length unit)", check=POSITIVE),
        "height": Param(None, NUM, "cylinder height", check=POSITIVE),
        "size": Param(None, (list,), "box [lx, ly, lz]"),
        "mesh": Param(None, (str,), "container STL (watertight; its top is opened)"),
        "unit": Param(1e-4, NUM, "metres per length unit of the pack (the engine runs in SI)", check=POSITIVE),
        "young": Param(
            "auto",
            (str, int, float),
            "Young's modulus, Pa, or 'auto': the softest that keeps overlaps under half the "
            "check's tolerance under the pack's weight (softer settles in fewer steps)",
            check=POSITIVE,
        ),
        "poisson": Param(0.3, NUM, "Poisson's ratio", check=between(0, 0.5, hi_open=True)),
        "density": Param(2650.0, NUM, "kg/m^3", check=POSITIVE),
        "friction": Param(0.5, NUM, "friction coefficient", check=NONNEGATIVE),
        "damping": Param(0.4, NUM, "YADE's numerical damping", check=between(0, 1, hi_open=True)),
        "dt_factor": Param(
            0.2,
            NUM,
            "timestep over the Rayleigh time of the smallest member sphere",
            check=between(0, 1, lo_open=True),
        ),
        "dt": Param(None, NUM, "a fixed timestep, s (capped at 0.3 of the Rayleigh time)", check=POSITIVE),
        "max_steps": Param(200000, (int,), "step limit: reaching it reports settled = false", check=COUNT),
        "check_every": Param(2000, (int,), "steps between settling checks", check=COUNT),
        "unbalanced": Param(0.01, NUM, "settled below this unbalanced force ratio", check=POSITIVE),
        "kinetic": Param(1e-5, NUM, "and below this kinetic energy over (M g d_eq)", check=POSITIVE),
        "threads": Param(
            "auto",
            (int, str),
            "YADE OpenMP threads, or 'auto': the cores no other process keeps busy when the run starts",
            check=COUNT,
        ),
        "ranks": Param(
            "auto", (int, str), "LAMMPS MPI ranks (mpirun -np), or 'auto': the cores this process may use", check=COUNT
        ),
        "timeout": Param(None, NUM, "seconds before the engine is stopped (an error); none by default", check=POSITIVE),
        "stall": Param(
            600.0,
            NUM,
            "seconds without output from the engine before it is stopped as hung (an upper bound: a "
            "silence of 10 times its longest interval between outputs, at least 120 s, is one too)",
            check=POSITIVE,
        ),
        "oversubscribe": Param(
            False, (bool,), "keep threads and ranks above the CPUs this process may use (else lowered)"
        ),
        "seed": Param(0, (int,), "orientations of the loose cloud", check=between(0, None, whole=True)),
        "start": Param(
            "auto",
            (str,),
            "'pour' (a loose cloud poured in), 'generated' (the bodies where their grains are in the "
            "generated pack, overlaps removed, then gravity) or 'auto': generated when the bodies come "
            "from a generated pack and settle into its own container (container = 'auto'), else pour",
        ),
        "porosity": Param(
            None,
            NUM + (str,),
            "an interior porosity to reach, in (0, 1), or 'scan' (the segmented scan's porosity in its "
            "region), by the friction during deposition (none: what the start gives)",
            check=between(0, 1, lo_open=True, hi_open=True),
        ),
        "porosity_tolerance": Param(
            0.01, NUM, "how close the interior porosity must come", check=between(0, 0.5, lo_open=True)
        ),
        "porosity_tries": Param(
            6, (int,), "pours at most in the search for the porosity", check=between(2, None, whole=True)
        ),
    },
    _run_settle,
    _load_settle,
    needs_from=bodies_source,
    version="2",
    files={
        "settled": "settled.npz",
        "settled_pack": "settled_labels.tif",
        "settle_log": "settle.log",
        "settled_figure": "settled.png",
        "wall_profile": "wall_profile.png",
        "settled_clumps": "yade_settled",
    },
    folders=("settled_clumps",),
    check=_check_settle,
)
