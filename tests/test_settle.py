"""Settling in the real engines, and numerical stability on stiff, soft and extreme cases.

Each stability case runs the engine briefly (a few thousand steps) from a cloud that reaches the floor
within the run (an initial downward speed), then asks: no NaN, no body lost or outside the container,
the kinetic energy finite and falling after its peak, and no two bodies (or a body and the wall)
penetrating by more than 1 % of the equivalent diameter (python-fcl).
"""

import numpy as np
import pytest

from grainforge import containers
from grainforge.bodies import Body, BodySet, body_from_mask, build_bodies, moved
from grainforge.check import check
from grainforge.engines.physics import OVERLAP_COEFF, Material, contact_young, rayleigh_time, safe_timestep
from grainforge.errors import InputError
from grainforge.settle import cloud, settle

from conftest import require_engine
from shapes import ellipsoid

pytestmark = pytest.mark.engine


@pytest.fixture(scope="module")
def snow_bodies(snow_segmentation):
    """The 40 largest snow grains (10-sphere clumps), lengths in voxels."""
    lab = snow_segmentation.labels
    sizes = np.bincount(lab.ravel())
    keep = np.argsort(sizes[1:])[-40:] + 1
    sub = np.where(np.isin(lab, keep), lab, 0)
    return build_bodies(sub, spacing=1.0, spheres=10, mesh_faces=None, workers=1)


def _assert_stable(res, bodies, container, tol=0.01):
    assert len(res.lost) == 0, f"lost {res.lost}"
    assert len(res.escaped) == 0, f"escaped {res.escaped}"
    ke = np.array([np.nan if v is None else v for v in res.history["kinetic"]], float)
    assert np.all(np.isfinite(ke))
    peak = int(np.argmax(ke))
    assert peak < len(ke) - 1 and ke[-1] < ke[peak], "kinetic energy never fell after its peak"
    r = check(moved(bodies, res.poses), container, tolerance=tol)
    assert r.pairs_over_tolerance == 0, r.summary()
    assert r.walls_over_tolerance == 0, r.summary()
    assert len(r.outside) == 0
    return r


def test_cloud_has_no_overlaps_and_stays_inside(snow_bodies):
    cyl = containers.cylinder(45.0, 40.0)
    poses, top = cloud(snow_bodies, cyl, rng=3)
    r = check(moved(snow_bodies, poses), cyl)
    assert len(r.pairs) == 0 and r.walls_over_tolerance == 0
    assert cyl.contains(poses[:, :3], top=np.inf).all()
    assert top > cyl.height  # 40 grains of about 16 voxels do not fit below the rim as a loose cloud


def test_auto_young_for_linear_and_hertz_contacts(snow_bodies):
    """young = 'auto': linear (YADE) from the pack's weight; Hertz (LIGGGHTS) carries the same force as that
    linear contact of two median member spheres at the overlap aimed at (half the tolerance of d_eq)."""
    cyl = containers.cylinder(45.0, 40.0)
    lin = contact_young(snow_bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01)
    assert lin == pytest.approx(
        2
        * OVERLAP_COEFF
        * 2650.0
        * 9.81
        * min(40.0e-3, snow_bodies.volume.sum() * 1e-9 / (0.55 * cyl.volume * 1e-9 / 40e-3))
        / 0.01
    )
    hz = contact_young(snow_bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01, law="hertz", poisson=0.25)
    r = np.median(snow_bodies.radii)
    d = 0.005 * np.median(2 * snow_bodies.equivalent_radius)
    f_linear = lin * r * d
    f_hertz = 4 / 3 * hz / (2 * (1 - 0.25**2)) * np.sqrt(r / 2) * d**1.5
    assert f_hertz == pytest.approx(f_linear, rel=1e-12)
    assert hz > 5 * lin  # Hertz contacts are much softer at overlaps of a fraction of a percent
    with pytest.raises(ValueError, match="law"):
        contact_young(snow_bodies, cyl, density=2650.0, law="hooke")


def test_timestep_is_capped_with_a_message():
    mat = Material(young=7e10)
    t_r = rayleigh_time(1e-3, mat)
    dt, msg = safe_timestep(1e-3, mat, dt=2 * t_r)
    assert dt == pytest.approx(0.3 * t_r) and "capped" in msg and "Rayleigh" in msg
    dt, msg = safe_timestep(1e-3, mat, dt=0.1 * t_r)
    assert dt == pytest.approx(0.1 * t_r) and msg is None
    with pytest.raises(InputError, match="dt_factor"):
        safe_timestep(1e-3, mat, dt_factor=0.9)
    with pytest.raises(InputError, match="young"):
        Material(young=float("nan"))


def test_yade_settles_snow_grains_in_a_cylinder(snow_bodies, tmp_path):
    require_engine("yade")
    cyl = containers.cylinder(45.0, 60.0)
    res = settle(
        snow_bodies,
        cyl,
        workdir=tmp_path,
        unit=1e-4,
        material=Material(young=1e6),
        max_steps=60000,
        check_every=2000,
        rng=1,
        profile=True,
    )
    assert res.settled, res.history
    _assert_stable(res, snow_bodies, cyl)
    # with profile, YADE's engines' seconds: the contacts and the integrator among them, over the run's steps
    costs = res.costs
    assert costs["steps"] == res.steps and {"InteractionLoop", "NewtonIntegrator"} <= set(costs["sections"])
    assert 0 < costs["loop_seconds"] <= res.seconds and costs["sections"]["InteractionLoop"] > 0
    # at rest on the floor: the lowest grain's spheres reach down to it
    final = moved(snow_bodies, res.poses)
    assert (final.centers[:, 2] - final.radii).min() == pytest.approx(0.0, abs=0.2)


def _drop(bodies, container, tmp_path, *, material, unit, steps, v0, **kw):
    require_engine("yade")
    return settle(
        bodies,
        container,
        workdir=tmp_path,
        unit=unit,
        material=material,
        max_steps=steps,
        check_every=steps // 10,
        v0=v0,
        rng=2,
        **kw,
    )


@pytest.mark.parametrize("case", ["stiff_70GPa", "soft_1MPa", "very_light", "very_heavy"])
def test_stability_of_materials(case, snow_bodies, tmp_path):
    # each case at a length scale where it is a real material: stiff rock blocks of about 15 m,
    # soft 1.5 mm grains, grains of cork-like and of tungsten-like density
    young, unit, density, v0 = {
        "stiff_70GPa": (7e10, 1.0, 2650.0, 2.0),
        "soft_1MPa": (1e6, 1e-4, 2650.0, 0.05),
        "very_light": (1e7, 1e-3, 100.0, 1.0),
        "very_heavy": (1e7, 1e-3, 19000.0, 0.2),
    }[case]
    bodies = BodySet.from_bodies(list(snow_bodies)[:12])
    cyl = containers.cylinder(40.0, 60.0)
    res = _drop(bodies, cyl, tmp_path, material=Material(young=young, density=density), unit=unit, steps=6000, v0=v0)
    _assert_stable(res, bodies, cyl)


def _tiny_sphere_bodies(n=8):
    """Clumps of a big sphere and a sphere 100 times smaller on its surface: r_min / r_max = 0.01."""
    out = []
    for k in range(n):
        R = 5.0
        centers = np.array([[0.0, 0.0, 0.0], [R * 0.99, 0.0, 0.0]]) + np.array([20.0 * k, 0.0, 0.0])
        radii = np.array([R, 0.01 * R])
        vol = 4 / 3 * np.pi * R**3
        out.append(
            Body(
                label=k + 1,
                centers=centers,
                radii=radii,
                volume=vol,
                centroid=centers[0],
                inertia=np.eye(3) * 0.4 * vol * R * R,
                vertices=np.zeros((0, 3)),
                faces=np.zeros((0, 3), int),
                errors={},
            )
        )
    return BodySet.from_bodies(out)


def test_stability_with_tiny_member_spheres(tmp_path):
    bodies = _tiny_sphere_bodies()
    assert bodies.radii.min() / bodies.radii.max() == pytest.approx(0.01)
    box = containers.box(40.0, 40.0, 40.0)
    res = _drop(bodies, box, tmp_path, material=Material(young=1e7), unit=1e-3, steps=8000, v0=0.3)
    _assert_stable(res, bodies, box)


@pytest.mark.parametrize("shape", ["needle", "flake"])
def test_stability_of_needles_and_flakes(shape, tmp_path):
    m = ellipsoid(30, 3, 3) if shape == "needle" else ellipsoid(3, 24, 24)
    b = body_from_mask(m, spheres=20, mesh_faces=None)
    bodies = BodySet.from_bodies([b, *[body_from_mask(m, spheres=20, label=k, mesh_faces=None) for k in (2, 3, 4)]])
    cyl = containers.cylinder(70.0, 60.0)
    res = _drop(bodies, cyl, tmp_path, material=Material(young=1e7), unit=1e-3, steps=8000, v0=0.3)
    _assert_stable(res, bodies, cyl)


def test_the_timestep_cap_is_what_keeps_bodies(snow_bodies, tmp_path):
    """At 3 Rayleigh times (refused without unsafe_dt) bodies blow up or leave; capped, none does."""
    bodies = BodySet.from_bodies(list(snow_bodies)[:12])
    cyl = containers.cylinder(40.0, 60.0)
    mat = Material(young=1e7)
    t_r = rayleigh_time(float(bodies.radii.min()) * 1e-3, mat)
    bad = _drop(
        bodies, cyl, tmp_path / "unsafe", material=mat, unit=1e-3, steps=3000, v0=0.5, dt=3 * t_r, unsafe_dt=True
    )
    assert len(bad.escaped) > 0
    good = _drop(bodies, cyl, tmp_path / "capped", material=mat, unit=1e-3, steps=3000, v0=0.5, dt=3 * t_r)
    assert good.dt == pytest.approx(0.3 * t_r) and good.messages
    assert len(good.escaped) == 0 and len(good.lost) == 0


def test_liggghts_settles_snow_grains_in_a_cylinder(snow_bodies, tmp_path):
    require_engine("liggghts")
    cyl = containers.cylinder(45.0, 60.0)
    res = settle(
        snow_bodies,
        cyl,
        workdir=tmp_path,
        engine="liggghts",
        unit=1e-4,
        material=Material(young=5e6),
        max_steps=60000,
        check_every=2000,
        rng=1,
    )
    assert res.settled, res.history
    _assert_stable(res, snow_bodies, cyl)
    assert res.costs["steps"] >= res.steps and res.costs["sections"]["Pair"] > 0  # the log's timing breakdown
    final = moved(snow_bodies, res.poses)
    assert (final.centers[:, 2] - final.radii).min() == pytest.approx(0.0, abs=0.2)


def test_a_settle_says_how_fast_it_ran_against_the_machine_alone(snow_bodies, tmp_path, monkeypatch):
    """The settle's pace: its threads, sphere-steps per second (its steps x spheres over its seconds), the share
    of its core YADE used, the cores others kept busy, and the rate over the one `grainforge doctor --rates`
    kept for this engine and thread count (none for another count)."""
    from grainforge.engines.rates import record_rate

    require_engine("yade")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    record_rate("yade", 1, 2.0e5, spheres=20000)
    record_rate("yade", 2, 4.0e5, spheres=20000)
    cyl = containers.cylinder(45.0, 60.0)
    res = settle(snow_bodies, cyl, workdir=tmp_path / "run", unit=1e-4, material=Material(young=5e6),
                 max_steps=200, check_every=100, threads=1, rng=1)  # fmt: skip
    pace = res.pace
    assert pace["threads"] == 1
    assert pace["sphere_steps_per_second"] == pytest.approx(res.steps * snow_bodies.radii.size / res.seconds)
    assert 0.05 < pace["cpu_share"] <= 1.1 and 0 <= pace["others_cores"] <= 2.0
    assert pace["sphere_steps_per_second_alone"] == 2.0e5
    assert pace["rate_vs_alone"] == pytest.approx(pace["sphere_steps_per_second"] / 2.0e5)
    assert res.summary()["rate_vs_alone"] == pace["rate_vs_alone"]


def test_liggghts_checks_sooner_than_its_bodies_are_placed(snow_bodies, tmp_path):
    """LIGGGHTS places the bodies 50 at a time, one step a batch: with more batches than ``check_every``
    steps the first check lies behind the step already reached, and the deck runs on to the next step
    (``run N upto`` behind the current step is an error in LIGGGHTS)."""
    from grainforge.bodies import BodySet

    require_engine("liggghts")
    doubled = BodySet.from_bodies(list(snow_bodies) * 2)  # 80 bodies: two batches, two placing steps
    res = settle(
        doubled,
        containers.cylinder(45.0, 60.0),
        workdir=tmp_path,
        engine="liggghts",
        unit=1e-4,
        material=Material(young=5e6),
        max_steps=4,
        check_every=1,
        rng=1,
    )
    # the bodies start at rest: a check before they have fallen is calm, and one calm check is not settled
    assert not res.settled and 2 <= res.steps <= 4 and len(res.lost) == 0
    assert len(res.history["kinetic"]) >= 2 and res.history["kinetic"][0] < 1e-5


@pytest.mark.slow  # 76 s; LIGGGHTS settles in the default run in test_settle_start and test_lammps' decks
def test_liggghts_pours_every_scan_grain_into_the_cylinder_and_loses_none(snow_segmentation, tmp_path):
    """The demo's settle in LIGGGHTS on the scan's own grains: every grain of the snow scan (8-sphere fitted
    clumps, as the demo's), poured from rest into the scan's inscribed cylinder with the demo's material
    (friction 0.5, E from `contact_young` for Hertz contacts, 1 mm voxels), 100 000 steps. At rest (the kinetic
    energy a thousandth of its peak; LIGGGHTS' settled test, which damps by restitution alone, is not always met
    here within the steps) and every body inside the container by the exact inside test and python-fcl's wall
    check: none escaped through the faceted wall."""
    require_engine("liggghts")
    lab = snow_segmentation.labels
    bodies = build_bodies(lab, spacing=1.0, spheres=8, mesh_faces=None, min_voxels=8)
    r = lab.shape[2] / 2.0
    cyl = containers.cylinder(r, float(lab.shape[0]), centre=(r, r))
    young = contact_young(bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01, law="hertz")
    res = settle(
        bodies,
        cyl,
        workdir=tmp_path,
        engine="liggghts",
        unit=1e-3,
        material=Material(young=young, friction=0.5),
        max_steps=100000,
        check_every=2000,
        rng=7,
    )
    assert len(bodies) > 250
    ke = np.asarray(res.history["kinetic"], float)
    assert ke[-1] < 1e-3 * ke.max(), ke[-5:]
    _assert_stable(res, bodies, cyl)


@pytest.mark.parametrize("case", ["stiff_70GPa", "tiny_spheres"])
def test_liggghts_stability(case, snow_bodies, tmp_path):
    require_engine("liggghts")
    if case == "stiff_70GPa":
        bodies, cont, mat, unit, v0 = (
            BodySet.from_bodies(list(snow_bodies)[:12]),
            containers.cylinder(40.0, 60.0),
            Material(young=7e10),
            1.0,
            2.0,
        )
    else:
        bodies, cont, mat, unit, v0 = (
            _tiny_sphere_bodies(),
            containers.box(40.0, 40.0, 40.0),
            Material(young=1e7),
            1e-3,
            0.3,
        )
    # the same cloud as YADE's; the tiny spheres' timestep (0.9 us) needs 100 000 steps for the 5 mm balls to
    # land and come to rest (30 000 end mid-bounce, 1 % of d_eq into the floor during the impact)
    steps = 30000 if case == "stiff_70GPa" else 120000
    res = settle(
        bodies,
        cont,
        workdir=tmp_path,
        engine="liggghts",
        unit=unit,
        material=mat,
        max_steps=steps,
        check_every=steps // 10,
        v0=v0,
        rng=2,
    )
    _assert_stable(res, bodies, cont)
