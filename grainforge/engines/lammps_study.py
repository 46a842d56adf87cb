"""LAMMPS: a mechanical test of multi-sphere grains in a cuboid cell of six servo-controlled walls.

This build of LAMMPS (Debian's 29 Sep 2021) has no ``fix controller`` and no ``ternary()``, so the servo is
written in LAMMPS' own input language: each wall is a plane region moved by ``fix wall/gran/region`` at a speed
that is constant over a chunk of steps and set between chunks from the measured wall force
(``lammps_templates/study*.in``). The deck runs as it is (``lmp -in study.in``, under ``mpirun`` too) and leaves
``records.txt`` (per record: step, time, stage, the six faces, their normal forces, kinetic energy, unbalanced
force), ``stages.txt``, ``pairs.dump`` (atom pairs in contact, for the body-body coordination) and
``atoms.dump`` (the member spheres at the end). `study` returns what `grainforge.engines.yade.study` returns, so
`grainforge.study.run_study` derives both engines' results in one way.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..bodies import bounding_radii
from ..errors import EngineError, InputError
from ..io.atomic import atomic_dir, write_text
from .lammps import data_file_lines, default_ranks, member_atoms, rigid_file_lines, run_lammps
from .physics import Material
from .process import cap_to_cores, fill_template, resource

__all__ = ["study", "write_study", "read_study", "wall_young", "CHUNK"]

#: steps between two servo updates of the walls (a record's steps are a multiple of it)
CHUNK = 10
#: a wall moves over a chunk this share of its stress error's force over the stiffness of the contacts on it (below
#: 1: the contacts alone would overshoot the target; 2.5 makes the walls swing between their largest speeds)
GAIN = 0.2
#: the servo's integral part gains this share of the proportional part at every update, in the triaxial's shear
#: only (the lateral walls follow the dilating sample); the held stages are proportional (with the integral part,
#: a dense cell's walls swing by 1.5 % about their targets)
INTEGRAL = 0.1
#: the walls' speed limit over the study's max_vel: YADE's TriaxialStressController caps a wall's step at max_vel dt
#: and carries (1 - wallDamping) of it plus 0.8 of its step before, so a wall in steady motion runs at
#: (1 - 0.25) / (1 - 0.8) = 3.75 max_vel
SPEED_LIMIT = 3.75
#: the static parts of the deck, copied beside study.in
_PARTS = ("study_servo.in", "study_hold.in", "study_shear.in", "study_record.in", "study_pairs.in")
#: the walls in order: (axis, side) for x-, x+, y-, y+, z-, z+
_WALLS = [(a, s) for a in range(3) for s in (0, 1)]


def wall_young(young: float, poisson: float) -> float:
    """The walls' Young's modulus that gives LAMMPS' wall contacts YADE's box contacts.

    fix wall/gran (LAMMPS 29 Sep 2021) takes E* = E / (2 (1 - nu)) and the sphere's radius against a flat wall;
    YADE's box contact takes the sphere's pair E* = E / (2 (1 - nu^2)) and half its radius, as against a sphere
    of its own size. Equal Hertz stiffness: E_wall = E / (sqrt(2) (1 + nu)). The wall contacts' compliance is
    part of the strain the walls measure, so the engines' E50 compare only with equal walls.

    Parameters
    ----------
    young : float
        The grains' Young's modulus, Pa.
    poisson : float
        Their Poisson's ratio.

    Returns
    -------
    float
        Pa.
    """
    return float(young) / (np.sqrt(2.0) * (1.0 + float(poisson)))


def _contact(young, restitution, poisson, friction) -> str:
    """The Hertz-Mindlin contact of pair_coeff and fix wall/gran/region."""
    return (
        f"hertz/material {float(young)!r} {float(restitution)!r} {float(poisson)!r} tangential mindlin NULL 1.0 "
        f"{float(friction)!r} damping tsuji"
    )


def _walls_block(lo, hi, wall_contact: str) -> str:
    """The six walls: faces, moving plane regions, granular wall fixes, their contact counts and stiffnesses."""
    centre = 0.5 * (np.asarray(lo) + np.asarray(hi))
    out = []
    for k, (axis, side) in enumerate(_WALLS, start=1):
        x0 = float(lo[axis] if side == 0 else hi[axis])
        sign = "+" if side == 0 else "-"
        point = [float(c) for c in centre]
        point[axis] = x0
        normal = [0, 0, 0]
        normal[axis] = 1 if side == 0 else -1
        move = ["NULL"] * 3
        move[axis] = f"v_d{k}"
        col = 2 + axis  # the wall fix's per-atom force column along the axis
        out += [
            f"variable p{k} equal {x0!r}",
            f"variable u{k} equal 0",
            f"variable f{k} equal v_p{k}{sign}v_u{k}*(step-v_s0)*dt",
            f"variable d{k} equal v_f{k}-{x0!r}",
            f"region r{k} plane {point[0]!r} {point[1]!r} {point[2]!r} {normal[0]} {normal[1]} {normal[2]} side in "
            f"move {' '.join(move)} units box",
            f"fix w{k} all wall/gran/region granular {wall_contact} region r{k} contacts",
            f"variable n{k} atom f_w{k}[1]!=0",
            f"variable k{k} atom 1.5*abs(f_w{k}[{col}])^(1.0/3.0)*(4.0/3.0*v_Es*sqrt(f_w{k}[8]))^(2.0/3.0)",
        ]
    return "\n".join(out)


def _servo_block() -> str:
    """Each axis' inward speed of its two walls for the next chunk (both walls alike: a pack between them cannot
    drift with them). On a stress-controlled axis: a proportional part, ``gain`` of the axis' stress error's force
    over the mean stiffness of the contacts on its walls per chunk (vmax inward when nothing touches them), and an
    integral part (i: ``integral`` of the proportional part, added at every update) that carries walls which must
    keep moving (a dilating sample's lateral walls) without a lag; both at most vmax. On a strain-controlled
    axis: g."""
    out = []
    areas = ("v_Ax", "v_Ay", "v_Az")
    for axis in range(3):
        a, lo, hi = axis + 1, 2 * axis + 1, 2 * axis + 2
        out += [
            f"variable i{a} equal 0",
            f"variable Fm{a} equal 0.5*(v_F{lo}+v_F{hi})",
            f"variable K{a} equal 0.5*(c_K[{lo}]+c_K[{hi}])",
            f"variable c{a} equal (v_K{a}>0)*v_gain*(v_t{a}*{areas[axis]}-v_Fm{a})/(v_K{a}+(v_K{a}<=0))/(v_N*dt)"
            f"+(v_K{a}<=0)*v_vmax",
            f"variable j{a} equal v_m{a}*(v_i{a}+v_integral*v_c{a})",
            f"variable ji{a} equal v_j{a}*(abs(v_j{a})<=v_vmax)+v_vmax*(v_j{a}>v_vmax)-v_vmax*(v_j{a}<-v_vmax)",
            f"variable e{a} equal v_c{a}+v_i{a}",
            f"variable s{a} equal v_e{a}*(abs(v_e{a})<=v_vmax)+v_vmax*(v_e{a}>v_vmax)-v_vmax*(v_e{a}<-v_vmax)",
            f"variable n{a}w equal v_m{a}*v_s{a}+(1-v_m{a})*v_g{a}",
        ]
    return "\n".join(out)


def _bodies_block(multi: int, lone: int) -> str:
    """The bodies' integration (multi-sphere: fix rigid/small; one sphere: nve/sphere), kinetic energy and the
    mean square of their net forces (v_fsq)."""
    out = ["group clumps type 1", "group lone type 2"]
    ke, fsq = [], []
    if multi:
        out += [
            "fix bodies clumps rigid/small molecule infile bodies.rigid",
            "compute ket clumps ke/rigid bodies",
            "compute ker clumps erotate/rigid bodies",
            "compute rb clumps rigid/local bodies fx fy fz",
            "compute fsr clumps reduce avesq c_rb[1] c_rb[2] c_rb[3]",
        ]
        ke += ["c_ket", "c_ker"]
        fsq.append(f"{multi}*(c_fsr[1]+c_fsr[2]+c_fsr[3])")
    if lone:
        out += [
            "fix spheres lone nve/sphere",
            "compute kel lone ke",
            "compute kerl lone erotate/sphere",
            "compute fl lone property/atom fx fy fz",
            "compute fsl lone reduce avesq c_fl[1] c_fl[2] c_fl[3]",
        ]
        ke += ["c_kel", "c_kerl"]
        fsq.append(f"{lone}*(c_fsl[1]+c_fsl[2]+c_fsl[3])")
    out += [f"variable ke equal {'+'.join(ke)}", f"variable fsq equal ({'+'.join(fsq)})/{multi + lone}"]
    return "\n".join(out)


def _tag(name: str) -> str:
    return name.replace(" ", "_")


def _hold(name: str, targets, mask, stages: list) -> list:
    """Lines of one held stage (``mask``: stress-controlled axes; the others stand still)."""
    stages.append({"name": name, "target": [float(t) for t in targets]})
    lines = [f"variable tag string {_tag(name)}"]
    for a in range(3):
        lines += [
            f"variable t{a + 1} equal {float(targets[a])!r}",
            f"variable m{a + 1} equal {1 if mask & (1 << a) else 0}",
            f"variable g{a + 1} equal 0",
        ]
    return lines + ["include study_hold.in", 'if "${ok} == 0" then "jump SELF finish"']


def _friction(cfg: dict, mu: float) -> list:
    m = cfg["material"]
    return [
        f"# the grains' friction from now on: {mu:g}",
        f"pair_coeff * * {_contact(m['young'], m['restitution'], m['poisson'], mu)}",
        "run 0 post no",
    ]


def _stages_block(cfg: dict) -> tuple[str, list]:
    """The test's stages as deck lines, and their names and targets in order."""
    m = cfg["material"]
    mu = float(m["friction"])
    mu_setup = mu if cfg.get("consolidation_friction") is None else float(cfg["consolidation_friction"])
    stages: list = []
    lines: list = []
    test = cfg["test"]
    if test == "triaxial":
        p0 = float(cfg["confining"])
        lines += _hold("consolidate", [p0] * 3, 7, stages)
        if mu_setup != mu:
            lines += _friction(cfg, mu) + _hold(f"friction {mu:g}", [p0] * 3, 7, stages)
        stages.append({"name": "shear", "target": [p0, p0, None]})
        lines += [
            "variable tag string shear",
            f"variable integral equal {INTEGRAL!r}",
            "variable m3 equal 0",
            "variable g3 equal 0.5*v_rate*v_Lz",
            "include study_shear.in",
        ]
    elif test == "isotropic":
        if mu_setup != mu:
            lines += _friction(cfg, mu)
        for p in cfg["stresses"]:
            lines += _hold(f"p={p:g}", [p] * 3, 7, stages)
    elif test == "oedometer":
        p0 = float(cfg["stresses"][0])
        lines += _hold("set-up", [p0] * 3, 7, stages)
        if mu_setup != mu:
            lines += _friction(cfg, mu) + _hold(f"friction {mu:g}", [p0] * 3, 7, stages)
        path = list(cfg["stresses"])
        if cfg.get("unload", True):
            path += path[-2::-1]
        for i, s in enumerate(path):
            kind = "load" if i < len(cfg["stresses"]) else "unload"
            lines += _hold(f"{kind} {s:g}", [0.0, 0.0, s], 4, stages)
    else:
        raise InputError(f"unknown test {test!r}")
    return "\n".join(lines + ["label finish"]), stages


def write_study(folder, bodies, box, config: dict) -> tuple[Path, list]:
    """The LAMMPS study deck folder: ``study.in`` and its parts, ``data.study``, ``bodies.rigid``.

    Parameters
    ----------
    folder : path-like
        Written atomically.
    bodies : BodySet
        At their cell poses, metres.
    box : tuple of ndarray (3,)
        The walls' inner faces at the start (lower and upper corners), metres.
    config : dict
        The study's keys (`grainforge.study.run`): material, law, wall_friction, consolidation_friction, test,
        confining, stresses, unload, strain, strain_rate, max_vel, dt, record_every, max_steps, tolerance,
        unbalanced.

    Returns
    -------
    folder : Path
    stages : list of dict
        The stages' names and targets, in order.
    """
    if config["law"] != "hertz":
        raise InputError(
            f"law = {config['law']!r} runs in YADE only (its k_n = E r has no LAMMPS pair style); LAMMPS runs the "
            "Hertz-Mindlin law: give law = 'hertz' or engine = 'yade'"
        )
    m = config["material"]
    material = Material(
        young=m["young"], poisson=m["poisson"], density=m["density"], friction=m["friction"],
        restitution=m["restitution"],
    )  # fmt: skip
    lo, hi = (np.asarray(b, float) for b in box)
    size = hi - lo
    rb = float(bounding_radii(bodies).max())
    mass = material.density * bodies.volume
    atoms, mols, _ = member_atoms(bodies, mass, material, np.zeros((0, 3)), float(bodies.radii.min()))
    members = np.bincount(bodies.sphere_body, minlength=len(bodies))
    lone = members[bodies.sphere_body] == 1  # per atom: its body is one sphere (type 2)
    atoms = [f"{a.split(' ', 2)[0]} 2 {a.split(' ', 2)[2]}" if one else a for a, one in zip(atoms, lone)]
    # the domain: room for the cell to widen by a half on every side (a dilating sample) before atoms are lost
    data = data_file_lines(bodies, np.zeros((0, 3)), lo - 0.5 * size - 2 * rb, hi + 0.5 * size + 2 * rb, atoms, mols)
    rigid = rigid_file_lines(bodies, mass, material, 0.0)
    multi = [line for line, k in zip(rigid[2:], members) if k > 1]
    rigid = [rigid[0], str(len(multi)), *multi]
    mu_setup = m["friction"] if config.get("consolidation_friction") is None else config["consolidation_friction"]
    chunk = int(min(CHUNK, config["record_every"]))
    record_every = chunk * max(1, round(config["record_every"] / chunk))
    stages_text, stages = _stages_block(config)
    skin = 0.2 * float(bodies.radii.min())
    r_max = float(bodies.radii.max())
    young_wall = wall_young(m["young"], m["poisson"])
    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        write_text(tmp / "data.study", "\n".join(data) + "\n")
        write_text(tmp / "bodies.rigid", "\n".join(rigid) + "\n")
        for part in _PARTS:
            shutil.copyfile(resource("lammps_templates", part), tmp / part)
        fill_template(
            "study.in",
            tmp / "study.in",
            folder="lammps_templates",
            test=config["test"],
            n=len(bodies),
            spheres=int(bodies.radii.size),
            ghost=2 * rb + 2 * r_max + 2 * skin,
            skin=skin,
            contact=_contact(m["young"], m["restitution"], m["poisson"], mu_setup),
            dt=float(config["dt"]),
            chunk=chunk,
            gain=GAIN,
            record_every=record_every,
            max_steps=int(config["max_steps"]),
            tolerance=float(config["tolerance"]),
            unbalanced=float(config["unbalanced"]),
            max_vel=SPEED_LIMIT * float(config["max_vel"]),
            strain_rate=float(config["strain_rate"]),
            # the wall contacts' E* as fix wall/gran (29 Sep 2021) takes it: E / (2 (1 - nu)), against a flat wall
            e_star=young_wall / (2.0 * (1.0 - float(m["poisson"]))),
            walls=_walls_block(lo, hi, _contact(young_wall, m["restitution"], m["poisson"], config["wall_friction"])),
            servo=_servo_block(),
            lz0=float(size[2]),
            strain=float(config["strain"]),
            stages=stages_text,
            bodies=_bodies_block(int((members > 1).sum()), int((members == 1).sum())),
        )
    return folder, stages


def _pair_counts(path: Path, body_of_atom: np.ndarray) -> dict:
    """Body pairs in contact per dumped step, from ``pairs.dump`` (atom ids from 1; the last dump of a step)."""
    out: dict = {}
    if not path.is_file():
        return out
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("ITEM: TIMESTEP"):
            step = int(lines[i + 1])
            count = int(lines[i + 3])
            rows = lines[i + 9 : i + 9 + count]
            if rows:
                ab = np.array([r.split()[:2] for r in rows], int) - 1
                a, b = body_of_atom[ab[:, 0]], body_of_atom[ab[:, 1]]
                keep = a != b
                pairs = np.unique(np.sort(np.column_stack([a[keep], b[keep]]), axis=1), axis=0)
                out[step] = int(len(pairs))
            else:
                out[step] = 0
            i += 9 + count
        else:
            i += 1
    return out


def read_study(folder, bodies, stages: list, log_path=None) -> dict:
    """What a LAMMPS study deck left, in the layout of `grainforge.engines.yade.study`'s result.

    Parameters
    ----------
    folder : path-like
        The deck folder after its run.
    bodies : BodySet
        The deck's bodies (metres).
    stages : list of dict
        `write_study`'s stages.
    log_path : path-like, optional
        The run's log (named in errors).

    Returns
    -------
    dict
        ``records``, ``stages``, ``steps``, ``finished``, ``blown``, ``escaped``, ``kinetic_max``,
        ``solid_volume``, ``clumps``.
    """
    folder = Path(folder)
    rec_path = folder / "records.txt"
    if not rec_path.is_file():
        raise EngineError(f"the LAMMPS study left no records.txt in {folder}; log: {log_path}")
    body_of_atom = np.asarray(bodies.sphere_body)
    pairs = _pair_counts(folder / "pairs.dump", body_of_atom)
    pairs.update(_pair_counts(folder / "pairs_end.dump", body_of_atom))
    dumped = np.array(sorted(pairs), int)
    records = []
    for line in rec_path.read_text().splitlines():
        f = line.split()
        if not f or f[0].startswith("#"):
            continue
        step = int(f[0])
        earlier = dumped[dumped <= step]
        vals = [float(v) for v in f[3:]]
        records.append(
            {
                "step": step,
                "time": float(f[1]),
                "stage": f[2].replace("_", " "),
                "faces": vals[0:6],
                "forces": vals[6:12],
                "contacts": pairs[int(earlier[-1])] if earlier.size else 0,
                "kinetic": vals[12],
                "unbalanced": vals[13] if np.isfinite(vals[13]) else None,
            }
        )
    ends = {}
    st_path = folder / "stages.txt"
    if st_path.is_file():
        for line in st_path.read_text().splitlines():
            f = line.split()
            if len(f) == 4 and f[0] == "grainforge-stage":
                ends[f[1].replace("_", " ")] = (int(f[2]), bool(int(float(f[3]))))
    done = []
    for s in stages:
        if s["name"] not in ends:
            break
        step, held = ends[s["name"]]
        done.append({**s, "step": step, "held": held})
    kinetic = np.array([r["kinetic"] for r in records], float)
    blown = bool(kinetic.size and not np.all(np.isfinite(kinetic)))
    escaped = []
    atoms_path = folder / "atoms.dump"
    if atoms_path.is_file() and records:
        _, table = _last_atoms(atoms_path)
        faces = np.array(records[-1]["faces"])
        mol = table[:, 1].astype(int) - 1
        xyz = table[:, 2:5]
        centre = np.zeros((len(bodies), 3))
        np.add.at(centre, mol, xyz)
        centre /= np.maximum(np.bincount(mol, minlength=len(bodies)), 1)[:, None]
        outside = ~np.all(np.isfinite(centre), axis=1)
        for a in range(3):
            outside |= (centre[:, a] < faces[2 * a]) | (centre[:, a] > faces[2 * a + 1])
        escaped = [int(i) for i in np.flatnonzero(outside)]
    finished = len(done) == len(stages) and all(s["held"] for s in done)
    return {
        "records": records,
        "stages": done,
        "steps": records[-1]["step"] if records else 0,
        "finished": bool(finished),
        "blown": blown,
        "escaped": escaped,
        "kinetic_max": float(np.nanmax(kinetic)) if kinetic.size else 0.0,
        "solid_volume": float(bodies.volume.sum()),
        "clumps": len(bodies),
    }


def _last_atoms(path: Path) -> tuple[int, np.ndarray]:
    """The step and rows (id mol x y z radius) of a one-snapshot custom dump."""
    lines = path.read_text().splitlines()
    step = int(lines[1])
    count = int(lines[3])
    rows = np.array([r.split() for r in lines[9 : 9 + count]], float)
    return step, rows


def study(bodies, box, config: dict, workdir, *, ranks="auto", timeout=None, executable=None, progress=None):
    """Write the study deck in ``workdir`` and run it: ``[mpirun -np RANKS] lmp -in study.in``.

    Parameters
    ----------
    bodies : BodySet
        At their cell poses, in metres.
    box : tuple of ndarray (3,)
        The walls' inner faces at the start (lower and upper corners), metres.
    config : dict
        See `write_study`.
    workdir : path-like
        The deck's folder (replaced), where it runs.
    ranks : int or "auto"
        MPI ranks ("auto": `grainforge.engines.lammps.default_ranks`).
    timeout : float, optional
        Seconds before the engine is stopped.
    executable : path-like, optional
        The ``lmp`` to run instead of the one on PATH.
    progress : tuple, optional
        ``(total steps, label)`` for a progress bar over the steps.

    Returns
    -------
    result : dict
        See `read_study`.
    run : EngineRun
        The finished process.
    """
    n = default_ranks() if ranks == "auto" else int(ranks)
    n = cap_to_cores(n, "[study] threads (LAMMPS ranks)")
    folder, stages = write_study(workdir, bodies, box, config)
    # the thermo lines (one per chunk) begin with the step
    bar = None if progress is None else (r"(?m)^\s+(\d+)\s+\d", int(progress[0]), progress[1])
    run = run_lammps(
        folder / "study.in",
        workdir=folder,
        ranks=n,
        executable=executable,
        log_name="study.log",
        expect=["records.txt", "atoms.dump"],
        timeout=timeout,
        progress=bar,
    )
    return read_study(folder, bodies, stages, run.log), run
