"""The study stage: what a test's curve gives (exact, on synthetic curves), the cell of six servo walls in YADE
and in LAMMPS against Hertz's law on regular sphere arrays, a random pack's strength against its friction in
both engines, and bad [study] values refused before any engine starts."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from grainforge.bodies.sets import Body, BodySet
from grainforge.errors import InputError, SceneError
from grainforge.study import (
    StudyOptions,
    compression_quantities,
    curve,
    cut_cell,
    friction_angle,
    interior_cube,
    run_study,
    triaxial_quantities,
)

from conftest import require_engine


def _spheres(centres, radii) -> BodySet:
    out = []
    for k, (c, r) in enumerate(zip(np.asarray(centres, float), np.broadcast_to(radii, (len(centres),)))):
        v = 4 / 3 * np.pi * r**3
        out.append(
            Body(
                label=k + 1,
                centers=c[None],
                radii=np.array([r]),
                volume=v,
                centroid=c,
                inertia=np.eye(3) * 0.4 * v * r * r,
                vertices=np.zeros((0, 3)),
                faces=np.zeros((0, 3), int),
                errors={},
            )
        )
    return BodySet.from_bodies(out)


def _cubic(n=4, r=1.0) -> BodySet:
    g = r + 2 * r * np.arange(n)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return _spheres(np.column_stack([x.ravel(), y.ravel(), z.ravel()]), r)


def _hertz_stress(strain, *, n, r, young, poisson):
    """The contact force along a simple cubic array's axis of n equal Hertz spheres (radius r, metres) between
    rigid walls at a strain along it: n - 1 sphere contacts and 2 wall contacts (YADE's box contacts, and LAMMPS'
    walls of `wall_young`, act as sphere-sphere contacts of the same radius) share the shortening, each carrying
    F = 4/3 E* sqrt(r/2) d^1.5 with E* = E / (2 (1 - nu^2))."""
    delta = 2 * r * n * np.asarray(strain) / (n + 1)
    return 4 / 3 * young / (2 * (1 - poisson**2)) * np.sqrt(r / 2) * delta**1.5


# ------------------------------------------------------------------------------ derived quantities, exact
def _synthetic_shear(e_peak=0.01, p0=1e5, phi_peak=40.0, phi_cs=30.0, slope=-0.5):
    """A shear curve whose quantities are known: the deviator rises linearly to the peak friction angle at
    e_peak axial strain, falls linearly to the critical one by 10 % strain and stays there; the volume contracts, then
    dilates at d(ev)/d(ea) = slope."""
    ea = np.linspace(0.0, 0.2, 2001)
    k_peak = (1 + np.sin(np.radians(phi_peak))) / (1 - np.sin(np.radians(phi_peak)))
    k_cs = (1 + np.sin(np.radians(phi_cs))) / (1 - np.sin(np.radians(phi_cs)))
    q_peak, q_cs = p0 * (k_peak - 1), p0 * (k_cs - 1)
    e_mod = q_peak / e_peak
    q = np.where(ea <= e_peak, e_mod * ea, np.interp(ea, [e_peak, 0.1, 0.2], [q_peak, q_cs, q_cs]))
    ev = np.where(ea <= 0.02, 0.2 * ea, 0.004 + slope * (ea - 0.02))
    s3 = np.full_like(ea, p0)
    s1 = s3 + q
    return {
        "axial_strain": ea,
        "volumetric_strain": ev,
        "sigma_x": s3,
        "sigma_y": s3,
        "sigma_z": s1,
        "p": (s1 + 2 * s3) / 3,
        "q": q,
        "inertial_number": np.full_like(ea, 5e-4),
    }


def test_triaxial_quantities_of_a_known_curve_are_exact():
    c = _synthetic_shear()
    got = triaxial_quantities(c, confining=1e5)
    assert got["friction_angle_peak"] == pytest.approx(40.0, abs=1e-9)
    assert got["friction_angle_critical"] == pytest.approx(30.0, abs=1e-9)
    assert got["critical_drift"] == pytest.approx(0.0, abs=1e-9)
    assert got["critical_window"] == pytest.approx(0.05)
    # d(ev)/d(ea) = -0.5: sin(psi) = 0.5 / 2.5
    assert got["dilatancy_angle"] == pytest.approx(np.degrees(np.arcsin(0.2)), abs=1e-6)
    k_peak = (1 + np.sin(np.radians(40.0))) / (1 - np.sin(np.radians(40.0)))
    assert got["e50"] == pytest.approx(1e5 * (k_peak - 1) / 0.01, rel=1e-9)
    assert got["peak_strain"] == pytest.approx(0.01)
    assert got["lateral_error"] == pytest.approx(0.0, abs=1e-12)
    assert got["inertial_number"] == pytest.approx(5e-4)
    # a test still hardening at its end has a drift
    rising = _synthetic_shear(phi_cs=40.0)
    rising["sigma_z"] = rising["sigma_z"] * (1 + rising["axial_strain"])
    assert triaxial_quantities(rising, confining=1e5)["critical_drift"] > 0.5


def test_friction_angle_is_mohr_coulomb():
    assert friction_angle(3.0, 1.0) == pytest.approx(30.0)
    assert friction_angle(1.0, 1.0) == pytest.approx(0.0)


def test_compression_quantities_of_a_known_path_are_exact():
    s = np.array([25e3, 50e3, 100e3, 200e3, 400e3, 200e3, 100e3])
    e = np.concatenate([0.7 - 0.1 * np.log10(s[:5] / 25e3), 0.7 - 0.4 + 0.02 * np.log10(400e3 / s[5:]) - 0.1 * 0.0])
    e[5:] = e[4] + 0.02 * np.log10(400e3 / s[5:])
    m = 5e7
    eps = np.concatenate([s[:5] / m, s[4] / m - (s[4] - s[5:]) / (3 * m)])
    loading = [True] * 5 + [False] * 2
    got = compression_quantities(s, eps, e, loading)
    assert got["compression_index"] == pytest.approx(0.1, rel=1e-9)
    assert got["swelling_index"] == pytest.approx(0.02, rel=1e-9)
    assert got["constrained_modulus"] == pytest.approx(m, rel=1e-9)
    assert len(got["modulus"]) == 4


def test_the_curve_from_walls():
    """Six walls of a 2 x 3 x 4 cell, pressed: stresses, strains, porosity and coordination from their records."""
    rec = []
    for k, s in enumerate((0.0, 0.01)):
        lz = 4.0 * (1 - s)
        faces = [0.0, 2.0, 0.0, 3.0, 0.0, lz]
        forces = [1.0 * 3 * lz, 1.0 * 3 * lz, 2.0 * 2 * lz, 2.0 * 2 * lz, 3.0 * 6, 3.0 * 6]
        rec.append({"step": k, "time": k * 1.0, "stage": "x", "faces": faces, "forces": forces, "contacts": 30 + k})
    c = curve(rec, solid_volume=12.0, bodies=20, d50=0.5, density=1000.0)
    assert c["sigma_x"] == pytest.approx([1.0, 1.0])
    assert c["sigma_y"] == pytest.approx([2.0, 2.0])
    assert c["sigma_z"] == pytest.approx([3.0, 3.0])
    assert c["p"] == pytest.approx([2.0, 2.0])
    assert c["q"] == pytest.approx([np.sqrt(3.0), np.sqrt(3.0)])
    assert c["axial_strain"] == pytest.approx([0.0, 0.01])
    assert c["volumetric_strain"] == pytest.approx([0.0, 0.01])
    assert c["porosity"] == pytest.approx([0.5, 1 - 12.0 / (24 * 0.99)])
    assert c["coordination"] == pytest.approx([3.0, 3.1])
    assert c["inertial_number"][1] == pytest.approx(0.01 * 0.5 * np.sqrt(1000.0 / 2.0))


# ------------------------------------------------------------------------------ bad values, before any engine
@pytest.mark.parametrize(
    "fields, message",
    [
        ({"confining": -1e5}, "confining must be a positive number"),
        ({"strain": 1.5}, r"strain must be in \(0, 1\)"),
        ({"test": "shear box"}, "test must be one of triaxial, oedometer, isotropic"),
        ({"stresses": (2e5, 1e5)}, "stresses must increase"),
        ({"stresses": (-1.0,)}, "stresses must be a positive number"),
        ({"law": "jkr"}, "law must be one of hertz, linear"),
        ({"size": 1}, "size must be at least 2 grain diameters"),
        ({"engine": "liggghts"}, "engine must be one of yade, lammps"),
        ({"engine": "lammps", "law": "linear"}, "runs in YADE only"),
    ],
)
def test_bad_study_options_are_clear_errors(fields, message):
    with pytest.raises(InputError, match=message):
        StudyOptions(**fields)


def test_bad_study_values_in_a_scene_stop_at_parse(tmp_path):
    from grainforge.scene import parse_scene, plan

    for extra, message in (
        ("confining = -5.0\n", r"\[study\] confining = -5.0: must be more than 0"),
        ("strain = 2.0\n", r"\[study\] strain = 2.0: must be more than 0 and less than 1"),
        ('test = "direct shear"\n', "test must be one of triaxial, oedometer, isotropic"),
        ("stresses = [1e5, 5e4]\n", "stresses must increase"),
    ):
        scene = tmp_path / "s.toml"
        scene.write_text('output = "out"\noutputs = ["study"]\n[input]\npath = "grainforge:snow"\n[study]\n' + extra)
        with pytest.raises(SceneError, match=message):
            plan(parse_scene(scene))


def test_a_young_modulus_too_soft_for_the_stress_is_refused_before_the_engine():
    with pytest.raises(InputError, match=r"young = 1e\+06 Pa is 10 times the test's largest stress"):
        run_study(_cubic(n=3), workdir="unused", young=1e6, confining=1e5)
    lost = _cubic(n=3)
    lost.centers[0, 0] = np.nan
    with pytest.raises(InputError, match="poses that are not finite"):
        run_study(lost, workdir="unused", young=1e8)


def test_a_study_needs_a_settled_interior_and_bodies():
    from grainforge import containers

    pack = _cubic(n=3, r=1.0)
    with pytest.raises(InputError, match="no interior to cut a study's cell from"):
        interior_cube(pack, containers.box(6.0, 6.0, 6.0))
    few = _cubic(n=2, r=1.0)
    with pytest.raises(InputError, match="holds 8 bodies, fewer than 20"):
        cut_cell(few, np.zeros(3), np.full(3, 6.0))
    with pytest.raises(InputError, match="at least 20 bodies in its cell, got 8"):
        run_study(few, workdir="unused")


def test_the_interior_cube_of_a_cylinder_keeps_off_its_walls():
    from grainforge import containers

    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-9, 9, 4000), rng.uniform(-9, 9, 4000), rng.uniform(0, 30, 4000)])
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < 9]
    pack = _spheres(pts, 0.5)
    cyl = containers.cylinder(10.0, 40.0)
    lo, hi = interior_cube(pack, cyl)
    side = hi[0] - lo[0]
    assert hi - lo == pytest.approx([side] * 3)
    corner = np.hypot(*(hi[:2] - cyl.origin[:2]))
    assert corner == pytest.approx(10.0 - 1.0, abs=0.05)  # one d50 (1.0) from the wall
    assert lo[2] == pytest.approx(1.0)
    cell = cut_cell(pack, lo, hi)
    assert np.all((cell.centroid >= lo) & (cell.centroid <= hi))
    with pytest.raises(InputError, match="does not fit the settled pack's interior"):
        interior_cube(pack, cyl, size=50)


# ------------------------------------------------------------------------------ in YADE
@pytest.mark.parametrize(
    "engine, young, stresses, tests",
    [
        ("yade", 1e8, (2e4, 5e4, 1e5), ("isotropic", "oedometer")),
        ("yade", 1e6, (2.5e3, 5e3, 1e4), ("isotropic",)),  # soft: overlaps of 7 % of the diameter
        ("yade", 7e10, (2e4, 5e4, 1e5), ("isotropic",)),  # quartz-stiff
        ("lammps", 1e8, (2e4, 5e4, 1e5), ("isotropic", "oedometer")),
        ("lammps", 7e10, (2e4, 5e4, 1e5), ("isotropic",)),
    ],
)
def test_a_cubic_array_of_hertz_spheres_follows_hertz_isotropically_and_oedometrically(
    tmp_path, engine, young, stresses, tests
):
    """Frictionless equal spheres on a simple cubic lattice: the wall stress at every held stage against the
    stress Hertz's law gives at the measured strain, within 2 %, for Young's moduli from 1e6 to 7e10 Pa, in
    YADE and in LAMMPS."""
    require_engine("yade" if engine == "yade" else "lmp")
    n, r_mm = 4, 1.0
    pack = _cubic(n=n, r=r_mm)
    nu = 0.3
    kw = dict(young=young, poisson=nu, friction=0.0, law="hertz", stresses=stresses, tolerance=0.004, engine=engine)
    for test in tests:
        res = run_study(pack, workdir=tmp_path / test, unit=1e-3, test=test, unload=False, threads=1, **kw)
        assert res.meta["finished"], res.flags
        assert res.meta["engine"] == engine
        c = res.curve
        ends = [max(i for i, s in enumerate(c["stage"]) if s == st["name"]) for st in res.meta["stages"]]
        assert len(ends) == (3 if test == "isotropic" else 4)
        r = r_mm * 1e-3
        # the lateral sides' product over the start's: (1 - ev) / (1 - ea), x and y alike by symmetry
        lateral = (1 - c["volumetric_strain"]) / (1 - c["axial_strain"])
        for i in ends:
            force = _hertz_stress(c["axial_strain"][i], n=n, r=r, young=young, poisson=nu)
            want = n * n * force / ((2 * r * n) ** 2 * lateral[i])
            assert c["sigma_z"][i] == pytest.approx(want, rel=0.02), (test, c["stage"][i])
        assert res.quantities["stress_error"] < 0.01
        assert np.all(c["coordination"][ends] == pytest.approx(2 * 3 * n * n * (n - 1) / n**3))  # 144 pairs
        if test == "oedometer":  # the lateral walls stand still after the set-up
            assert np.ptp(lateral[ends[1:]]) < 1e-6
            assert res.quantities["constrained_modulus"] > 0


def _random_pack(n=160, seed=0):
    """Spheres of radius 1 mm +- 20 % at random, without overlaps, in a 14 mm box (solid fraction 0.25)."""
    rng = np.random.default_rng(seed)
    centres, radii = [], []
    while len(centres) < n:
        r = rng.uniform(0.8, 1.2)
        c = rng.uniform(r, 14.0 - r, 3)
        if all(np.linalg.norm(c - o) >= r + q for o, q in zip(centres, radii)):
            centres.append(c)
            radii.append(r)
    return _spheres(np.array(centres), np.array(radii))


def test_a_random_packs_peak_friction_angle_rises_with_its_friction(tmp_path):
    """A dense random sphere pack (consolidated without friction), sheared at friction 0 to 1: each test stays
    in its cell and the peak friction angle rises with the friction."""
    require_engine("yade")
    pack = _random_pack()
    got = {}
    for mu in (0.0, 0.5, 1.0):
        res = run_study(
            pack, workdir=tmp_path / f"mu{mu}", unit=1e-3, test="triaxial", confining=1e5, young=1e8,
            friction=mu, consolidation_friction=0.0, strain=0.05, threads=1,
        )  # fmt: skip
        assert res.meta["finished"], res.flags
        assert res.quantities["lateral_error"] < 0.02  # the servo walls hold the confining stress
        got[mu] = res.quantities["friction_angle_peak"]
    assert got[0.0] + 3.0 < got[0.5] < got[1.0], got


def test_lammps_and_yade_agree_on_a_random_pack_and_the_lammps_deck_runs_as_it_is(tmp_path):
    """The same dense random sphere pack sheared in LAMMPS (servoed wall planes) and in YADE (its triaxial
    stress controller), Hertz-Mindlin in both: LAMMPS' walls hold the confining stress within 2 %, its peak
    friction angle rises with the friction, and at friction 0.5 the two engines' E50 are within 15 % (the peak
    friction angle of a 160-sphere cell moves by 3 degrees with the servo's chunk: benchmarks/mechanics.py
    --engines compares it on the scan's cells). The LAMMPS deck, run again by hand (lmp -in study.in), gives the
    same records."""
    exe = require_engine("lmp")
    require_engine("yade")
    pack = _random_pack()
    kw = dict(unit=1e-3, test="triaxial", confining=1e5, young=1e8, consolidation_friction=0.0, strain=0.05, threads=1)
    got = {}
    for mu in (0.5, 1.0):
        res = run_study(pack, workdir=tmp_path / f"lammps{mu}", friction=mu, engine="lammps", **kw)
        assert res.meta["finished"], res.flags
        assert res.quantities["lateral_error"] < 0.02
        assert res.quantities["inertial_number"] <= 1.05e-3
        got[mu] = res.quantities
    assert got[0.5]["friction_angle_peak"] + 3.0 < got[1.0]["friction_angle_peak"]
    yade = run_study(pack, workdir=tmp_path / "yade", friction=0.5, engine="yade", **kw).quantities
    assert got[0.5]["e50"] == pytest.approx(yade["e50"], rel=0.15)
    deck = tmp_path / "lammps0.5"
    again = tmp_path / "again"
    shutil.copytree(deck, again, ignore=shutil.ignore_patterns("records.txt", "stages.txt", "*.dump", "*.log"))
    subprocess.run([exe, "-in", "study.in", "-log", "none"], cwd=again, check=True, capture_output=True, timeout=600)
    assert (again / "records.txt").read_text() == (deck / "records.txt").read_text()


def test_the_study_stage_writes_its_curve_quantities_figure_report_and_a_deck_that_runs(tmp_path):
    """The stage's adapter on a settled pack of spheres in a box: the cube cut from its interior tested in
    YADE; study.csv, study.json, the figure, the report's "Mechanics" section, and the deck run as it is."""
    import json
    import subprocess

    from grainforge import containers
    from grainforge.report import write_report
    from grainforge.scene.stages.settle import Settled
    from grainforge.scene.stages.study import STUDY_STAGE
    from grainforge.scene.table import Context

    require_engine("yade")
    rng = np.random.default_rng(1)
    g = 1.0 + 2.0 * np.arange(12)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    centres = np.column_stack([x.ravel(), y.ravel(), z.ravel()]) + rng.uniform(-0.05, 0.05, (g.size**3, 3))
    pack = _spheres(centres, rng.uniform(0.85, 0.95, g.size**3))
    settled = Settled(pack, containers.box(24.0, 24.0, 24.0))
    params = {k: p.default for k, p in STUDY_STAGE.params.items()}
    params.update(young=1e8, strain=0.05, size=5.0, threads=1)
    scene_params = {"settle": {"unit": 1e-3, "friction": 0.5, "poisson": 0.3, "density": 2650.0}}
    ctx = Context(tmp_path, params=scene_params)
    metrics, res = STUDY_STAGE.run(params, {"settle": settled}, tmp_path, ctx)
    s = metrics["study"]
    assert s["test"] == "triaxial" and s["finished"] and 20 <= s["bodies"] <= 216
    assert 0 < s["friction_angle_peak"] < 60 and s["e50"] > 0
    rows = (tmp_path / "study.csv").read_text().splitlines()
    assert rows[0].split(",")[:4] == ["step", "time", "stage", "axial_strain"]
    assert len(rows) - 1 == len(res.curve["step"]) and any(",shear," in r for r in rows)
    saved = json.loads((tmp_path / "study.json").read_text())
    assert saved["quantities"]["friction_angle_peak"] == pytest.approx(s["friction_angle_peak"])
    assert (tmp_path / "study.png").stat().st_size > 20_000
    page = write_report(tmp_path / "page", {"plan": ["study"], "study": s}, study=(saved, tmp_path / "study.png"))
    text = page.read_text()
    assert "## Mechanics" in text and "friction angle peak" in text and (tmp_path / "page/report/study.png").exists()
    deck = tmp_path / "study_deck"
    assert sorted(p.name for p in deck.iterdir()) >= ["bodies.csv", "clumps.txt", "config.json", "grainforge_yade.py"]
    cfg = json.loads((deck / "config.json").read_text())
    cfg.update(max_steps=300, out="again.json")
    (deck / "config.json").write_text(json.dumps(cfg))
    ran = subprocess.run(
        ["yade", "-j1", "-n", "-x", "study.py", "config.json"], cwd=deck, capture_output=True, text=True, timeout=600
    )
    assert ran.returncode == 0, ran.stdout[-2000:] + ran.stderr[-2000:]
    assert json.loads((deck / "again.json").read_text())["steps"] == 300


def test_clumps_with_members_a_tenth_of_their_largest_stay_in_the_cell(tmp_path):
    """Each body a sphere with a ten times smaller one on its surface: the triaxial stays in its cell."""
    require_engine("yade")
    rng = np.random.default_rng(2)
    g = 1.2 + 2.6 * np.arange(3)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    centres = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    out = []
    for k, c in enumerate(centres):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        v = 4 / 3 * np.pi
        out.append(
            Body(
                label=k + 1,
                centers=np.array([c, c + 0.95 * d]),
                radii=np.array([1.0, 0.1]),
                volume=v,
                centroid=c,
                inertia=np.eye(3) * 0.4 * v,
                vertices=np.zeros((0, 3)),
                faces=np.zeros((0, 3), int),
                errors={},
            )
        )
    bodies = BodySet.from_bodies(out)
    res = run_study(bodies, workdir=tmp_path, unit=1e-3, young=1e8, strain=0.03, friction=1.0, threads=1)
    assert res.meta["finished"], res.flags
    assert np.all(np.isfinite(res.curve["sigma_z"])) and res.quantities["friction_angle_peak"] > 0


def test_the_linear_law_on_a_cubic_array_follows_k_n_equal_e_r(tmp_path):
    """YADE's linear law (k_n = E r between equal spheres, and at the walls): the wall stress at each held stage
    against n^2 E r d / A, within 2 %."""
    require_engine("yade")
    n, r = 4, 1e-3
    young = 1e7
    res = run_study(
        _cubic(n=n, r=1.0), workdir=tmp_path, unit=1e-3, test="isotropic", stresses=(1e4, 2e4), law="linear",
        young=young, friction=0.0, tolerance=0.004, threads=1,
    )  # fmt: skip
    c = res.curve
    lateral = (1 - c["volumetric_strain"]) / (1 - c["axial_strain"])
    for st in res.meta["stages"]:
        i = max(k for k, s in enumerate(c["stage"]) if s == st["name"])
        delta = 2 * r * n * c["axial_strain"][i] / (n + 1)
        want = n * n * young * r * delta / ((2 * r * n) ** 2 * lateral[i])
        assert c["sigma_z"][i] == pytest.approx(want, rel=0.02), st["name"]


def test_the_report_finds_the_checkouts_tradeoff_curves_with_the_study(tmp_path):
    """tradeoffs = "auto" is this checkout's benchmarks/results/tradeoffs.json, which holds the study's curve."""
    import json

    from grainforge.scene import parse_scene
    from grainforge.scene.stages.report import tradeoffs_file

    from conftest import ROOT

    scene = tmp_path / "s.toml"
    scene.write_text('output = "out"\noutputs = ["figure"]\n[input]\npath = "grainforge:snow"\n')
    path = tradeoffs_file(parse_scene(scene))
    assert path == ROOT / "benchmarks" / "results" / "tradeoffs.json"
    study = json.loads(path.read_text())["stages"]["study"]
    assert [p["setting"] for p in study["knobs"][0]["points"]] == [1, 4, 8, 16, 24, 40]
