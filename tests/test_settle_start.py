"""The settle stage's generated start and what it measures: bodies at their grains' places, overlaps removed
by the smallest moves (proved with python-fcl, which shares no code with the relaxation), the zones, contacts
and fabric of a pack, and the start settled in both engines."""

import numpy as np
import pytest

from grainforge import containers
from grainforge.bodies import build_bodies, moved
from grainforge.check import check
from grainforge.errors import InputError
from grainforge.generate import cylinder_mask, generate
from grainforge.settle import (
    build_poses,
    contact_fabric,
    grain_contacts,
    relax,
    voxelize,
    zone_porosity,
    zones,
)


@pytest.fixture(scope="module")
def small_pack(snow_sample):
    """A generated pack in a cylinder (48 x 56 x 56 voxels), its 8-sphere greedy covers and its container.

    The covers (``iterations = 0``), which bulge least past the voxels: fitted clumps overlap their neighbours
    more at the build poses, and on a pack this low a relaxation by translations alone lifts the column by those
    overlaps (median move 0.42 d_eq fitted against 0.20 for the covers, docs/benchmarks.md)."""
    # named by the scan's watershed: the pack these tests' porosities and moves were measured on ("auto" judges
    # the namings by a KS over this pack's 45-odd grains, which a seed can tip either way)
    pack = generate(snow_sample, cylinder_mask((48, 56, 56)), rng=2, template=24, overlap=6, relabel="resegment")
    bodies = build_bodies(pack.labels, spacing=pack.spacing, spheres=8, mesh_faces=None, workers=1, iterations=0)
    r = 28.0
    return pack, bodies, containers.cylinder(r, 48.0, centre=(r, r))


def test_build_poses_put_every_grain_back_on_its_voxels(small_pack):
    """At the start poses the voxelised pack is the generated pack voxel for voxel (labels renumbered as bodies)."""
    pack, bodies, cyl = small_pack
    poses = build_poses(bodies, pack.spacing)
    assert np.allclose(poses[:, 3:], [1, 0, 0, 0])
    vox = voxelize(pack.labels, pack.spacing, bodies, poses, cyl, top=48.0)
    lut = np.zeros(int(pack.labels.max()) + 1, np.int64)
    lut[bodies.labels] = np.arange(1, len(bodies) + 1)
    nz, ny, nx = pack.labels.shape  # the grid of the container's bounds may hold one more row (its facets)
    assert vox.shape[0] == nz and not vox[:, ny:].any() and not vox[:, :, nx:].any()
    assert np.array_equal(vox[:, :ny, :nx], lut[pack.labels])


def test_the_settled_voxel_face_contacts_are_the_generated_ones_at_the_build_poses(small_pack):
    """`measure_settled` on a "run" that left every body at its grain's place: the settled pack as voxels is the
    generated pack, so its voxel-face contacts are the generated pack's pair for pair (one definition for both
    coordination numbers), and it reports them; the sphere-overlap contacts are another definition."""
    from grainforge.settle import SettleResult, measure_settled, touching_bodies

    pack, bodies, cyl = small_pack
    poses = build_poses(bodies, pack.spacing)
    vox = voxelize(pack.labels, pack.spacing, bodies, poses, cyl, top=48.0)
    settled = {tuple(p) for p in np.sort(grain_contacts(vox, np.arange(1, len(bodies) + 1)), axis=1).tolist()}
    generated = {tuple(p) for p in np.sort(grain_contacts(pack.labels, bodies.labels), axis=1).tolist()}
    assert settled == generated and len(generated) > 2 * len(bodies)
    spheres = {tuple(p) for p in touching_bodies(moved(bodies, poses)).tolist()}
    assert spheres != generated
    res = SettleResult("none", poses, True, 0, 0.0, 0.0, np.zeros(0, int), start="generated")
    m = measure_settled(res, bodies, cyl, pack.labels, pack.spacing).measures
    assert m["coordination_voxel_faces"] > 3 and np.isfinite(m["coordination_generated"])
    assert m["displacement_median_over_deq"] == pytest.approx(0.0, abs=1e-12)


def test_relax_removes_the_overlaps_and_raises_no_pair(small_pack):
    pack, bodies, cyl = small_pack
    start = build_poses(bodies, pack.spacing)
    before = check(moved(bodies, start), cyl, tolerance=0.01)
    assert before.pairs_over_tolerance > 10 and before.walls_over_tolerance > 0  # clumps bulge past voxels
    rx = relax(bodies, cyl, start, target=0.004)
    after = check(moved(bodies, rx.poses), cyl, tolerance=0.01)
    assert after.pairs_over_tolerance == 0 and after.walls_over_tolerance == 0 and len(after.outside) == 0
    assert after.max_penetration_over_deq <= 0.004 + 1e-9
    was = {tuple(p): d for p, d in zip(before.pairs.tolist(), before.depth_over_deq)}
    for p, d in zip(after.pairs.tolist(), after.depth_over_deq):
        assert d <= max(was.get(tuple(p), 0.0), 0.004) + 1e-9, f"pair {p} went from {was.get(tuple(p))} to {d}"
    assert np.allclose(np.linalg.norm(rx.poses[:, 3:], axis=1), 1.0)  # turned by rotations
    deq = 2 * bodies.equivalent_radius
    assert np.median(rx.displacement / deq) < 0.2  # moved locally, not blown apart
    assert rx.initial_max_over_deq == pytest.approx(before.max_penetration_over_deq)
    assert rx.summary()["relax_rise_over_deq"] == pytest.approx(rx.rise_over_deq)


def test_relax_turning_the_bodies_lifts_the_pack_less_than_moving_them(small_pack):
    """Translations alone remove a column's overlaps by pushing it up; turns let neighbours slide past one
    another. Both leave no pair over the target; translations alone keep every orientation."""
    pack, bodies, cyl = small_pack
    start = build_poses(bodies, pack.spacing)
    turned = relax(bodies, cyl, start, target=0.004)
    moved_only = relax(bodies, cyl, start, target=0.004, turns=False)
    for rx in (turned, moved_only):
        assert check(moved(bodies, rx.poses), cyl, tolerance=0.01).max_penetration_over_deq <= 0.004 + 1e-9
    assert np.allclose(moved_only.poses[:, 3:], start[:, 3:]) and np.all(moved_only.turn < 1e-6)
    assert np.median(turned.turn) > 0.1  # degrees: the bodies did turn
    assert turned.rise_over_deq < moved_only.rise_over_deq
    assert np.median(turned.displacement) < np.median(moved_only.displacement)


def test_relax_says_when_the_overlaps_cannot_go(small_pack):
    pack, bodies, _ = small_pack
    tiny = containers.box(10.0, 10.0, 10.0)  # the whole pack squeezed into a tenth of its width
    start = build_poses(bodies, pack.spacing)
    start[:, :3] = 5.0
    with pytest.raises(InputError, match="not removed"):
        relax(bodies, tiny, start, max_rounds=3)


def test_contact_fabric_of_known_arrangements():
    c = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    chain = np.array([[0, 1], [1, 2], [2, 3]])
    z, a = contact_fabric(chain, c, np.ones(4, bool))
    assert z == pytest.approx(1.5) and a == pytest.approx(1.0)
    star = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0]], float)
    spokes = np.array([[6, k] for k in range(6)])
    z, a = contact_fabric(spokes, star, np.eye(7, dtype=bool)[6])
    assert z == pytest.approx(6.0) and a == pytest.approx(0.0, abs=1e-12)


def test_grain_contacts_are_shared_voxel_faces():
    lab = np.zeros((3, 3, 6), np.int32)
    lab[:, :, :2], lab[:, :, 2:4], lab[:, :, 5] = 4, 7, 9  # 4 touches 7; 9 is apart
    pairs = grain_contacts(lab, np.array([4, 7, 9]))
    assert pairs.tolist() == [[0, 1]]


def test_zones_of_a_cylinder():
    cyl = containers.cylinder(20.0, 30.0, centre=(20.0, 20.0))
    mask = cyl.voxel_mask((1.0, 1.0, 1.0))
    zs = zones(mask, (1.0, 1.0, 1.0), 4.0, (4.0, 26.0))
    inner = np.argwhere(zs["interior"])
    r = np.hypot(inner[:, 2] + 0.5 - 20, inner[:, 1] + 0.5 - 20)
    assert r.max() <= 20.0 and np.ptp(inner[:, 1]) > 25  # the largest square inside the circle: half-width ~14
    wall = np.argwhere(zs["wall"])
    rw = np.hypot(wall[:, 2] + 0.5 - 20, wall[:, 1] + 0.5 - 20)
    assert rw.min() > 15.5 and rw.max() <= 20.05  # a band of d_eq along the wall (the 96-gon circumscribes r)
    assert inner[:, 0].min() == 4 and inner[:, 0].max() == 25  # between the heights
    solid = np.zeros(mask.shape, bool)
    solid[:, :, :20] = True
    assert zone_porosity(solid, zs["interior"]) == pytest.approx(0.5, abs=0.05)


@pytest.mark.engine
@pytest.mark.parametrize("engine", ["yade", "liggghts"])
def test_the_generated_start_settles_in_both_engines(small_pack, snow_sample, engine, tmp_path):
    """The bodies start at their grains' places (relaxed), come to rest under gravity (the settled test),
    nothing is lost or over the check's tolerance, and the measures against the generated pack are there."""
    from grainforge.engines import Material, contact_young, engine_module
    from grainforge.settle import settle_pack

    from conftest import require_engine

    require_engine(engine)
    pack, bodies, cyl = small_pack
    law = engine_module(engine).CONTACT_LAW
    young = contact_young(bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01, law=law)
    sp = settle_pack(
        bodies,
        cyl,
        pack.labels,
        pack.spacing,
        scan=snow_sample,
        start="generated",
        workdir=tmp_path / engine,
        engine=engine,
        unit=1e-3,
        material=Material(young=young, friction=0.5),
        max_steps=60000,
        check_every=1000,
        threads=2,
    )
    res = sp.result
    assert res.settled and len(res.lost) == 0 and len(res.escaped) == 0
    assert res.start == "generated" and res.relaxation is not None
    assert np.allclose(res.start_poses, res.relaxation.poses)
    final = check(sp.bodies, cyl, tolerance=0.01)
    assert final.pairs_over_tolerance == 0 and final.walls_over_tolerance == 0
    m = sp.measures
    for key in (
        "porosity_interior",
        "porosity_interior_generated",
        "porosity_wall",
        "coordination",
        "coordination_generated",
        "fabric_anisotropy",
        "displacement_median_over_deq",
        "s2_max_abs_error",
    ):
        assert np.isfinite(m[key]), key  # fmt: skip
    assert 0.2 < m["porosity_interior"] < 0.6 and m["coordination"] > 2
    # the settled pack stays where it was generated: it sinks, it is not poured
    assert m["displacement_median_over_deq"] < 1.0
    assert abs(m["porosity_interior"] - m["porosity_interior_generated"]) < 0.1


@pytest.mark.parametrize("target", [0.0, 1.0, -0.2, 1.5, float("nan"), "dense"])
def test_a_porosity_outside_0_1_is_refused_before_any_pour(small_pack, target, tmp_path):
    from grainforge.settle import settle_to_porosity

    pack, bodies, cyl = small_pack
    with pytest.raises(InputError, match="porosity must be a number in"):
        settle_to_porosity(bodies, cyl, pack.labels, pack.spacing, target, workdir=tmp_path, engine="yade")
    assert not any(tmp_path.iterdir())  # nothing ran


def test_scene_refuses_a_porosity_outside_0_1(tmp_path):
    from grainforge.errors import SceneError
    from grainforge.scene import parse_scene

    for bad in (0.0, 1.0, 1.2):
        scene = {"output": str(tmp_path), "outputs": ["settled_pack"], "input": {"path": "grainforge:snow"}}
        scene["generate"] = {"shape": [40, 48, 48]}
        scene["settle"] = {"porosity": bad}
        with pytest.raises((SceneError, InputError), match="porosity"):
            parse_scene(scene)
    from grainforge.scene import plan

    with pytest.raises(SceneError, match="start must be 'auto', 'pour' or 'generated'"):
        plan(parse_scene({**scene, "settle": {"start": "drop"}}))  # the plan stops, before any stage runs
    with pytest.raises(SceneError, match="needs bodies from a generated pack"):
        plan(parse_scene({**scene, "settle": {"start": "generated"}, "bodies": {"source": "scan"}}))
    assert not any(tmp_path.iterdir())


def test_a_porosity_of_scan_is_the_scans_and_no_other_word_is_taken(snow_sample, tmp_path):
    """``[settle] porosity = "scan"``: the segmented scan's porosity in its region (1 - its solid fraction); any
    other word stops the plan before a stage runs. A negative deposition friction is refused before a pour."""
    from grainforge.errors import SceneError
    from grainforge.scene import parse_scene, plan
    from grainforge.scene.stages.settle import settle_porosity_target
    from grainforge.settle import deposit

    scene = {"output": str(tmp_path / "out"), "outputs": ["settled_pack"], "input": {"path": "grainforge:snow"}}
    scene["generate"] = {"shape": [40, 48, 48]}
    assert settle_porosity_target({"porosity": "scan"}, snow_sample) == pytest.approx(1 - snow_sample.solid_fraction)
    assert 0.3 < settle_porosity_target({"porosity": "scan"}, snow_sample) < 0.5  # the snow's 0.407
    assert (
        settle_porosity_target({"porosity": 0.4}, snow_sample) == 0.4
        and settle_porosity_target({"porosity": None}) is None
    )
    assert len(plan(parse_scene({**scene, "settle": {"porosity": "scan"}}))) > 3
    with pytest.raises(SceneError, match="porosity must be a number in \\(0, 1\\) or 'scan', got 'dense'"):
        plan(parse_scene({**scene, "settle": {"porosity": "dense"}}))
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match="deposition friction must be a number >= 0"):
        deposit(None, None, None, (1, 1, 1), -0.1, workdir=tmp_path / "try")
    assert not (tmp_path / "try").exists()


def test_the_report_says_a_porosity_target_and_warns_when_it_was_missed(tmp_path):
    from grainforge.report import write_report

    st = {"start": "pour", "steps": 4000, "settled": True, "porosity_interior": 0.4301, "porosity_target": 0.47}
    st.update(porosity_reached=0.4301, porosity_reachable=False, deposition_friction=1.0)
    st["porosity_tries"] = [[0.5, 0.4012], [1.0, 0.4477]]
    page = write_report(tmp_path / "missed", {"plan": ["settle"], "settle": st}).read_text()
    assert "the porosity target 0.4700 was not reached: the interior stands at 0.4301" in page.split("## Every")[0]
    assert "Porosity target 0.4700: the interior reached 0.4301 (NOT within the tolerance)" in page
    assert "0.5: 0.4012, 1: 0.4477" in page
    st.update(porosity_target=0.43, porosity_reachable=True)
    page = write_report(tmp_path / "met", {"plan": ["settle"], "settle": st}).read_text()
    assert "## Warnings" not in page and "Porosity target 0.4300: the interior reached 0.4301 (within" in page


def test_the_auto_start_is_generated_only_for_a_generated_pack_in_its_own_container():
    from grainforge.scene.stages.settle import settle_start

    def start(container, source):
        return settle_start({"start": "auto", "container": container}, {"bodies": {"source": source}})

    assert start("auto", "refined") == "generated" and start("auto", "pack") == "generated"
    assert start("cylinder", "refined") == "pour" and start("mesh", "pack") == "pour"
    assert start("cylinder", "scan") == "pour"


@pytest.mark.engine
@pytest.mark.parametrize(
    "engine, target",
    [
        pytest.param("yade", 0.38, marks=pytest.mark.slow),
        ("liggghts", 0.38),
        pytest.param("yade", 0.43, marks=pytest.mark.slow),
    ],
)
def test_a_chosen_porosity_is_reached_by_the_deposition_friction(small_pack, snow_sample, engine, target, tmp_path):
    """Dense (0.38) and looser (0.43) interior porosities of the small pack, inside what deposition frictions 0 to
    0.5 give it (about 0.30 to 0.51 here): reached within 0.01 after the material's friction is restored, the pack
    settled and overlap-free, the tries recorded. (LIGGGHTS at 0.43 is left out: on these 45 grains its interior
    porosity jumps by 0.1 between deposition frictions 0.40 and 0.43, so six pours do not find 0.43 +- 0.01.
    YADE's cases are `slow`: its interior porosity here rose from 0.361 to 0.391 between deposition frictions
    0.274 and 0.284, so that six pours find 0.38 +- 0.01 in some runs and not in others, with one thread or two;
    YADE's porosity target is measured on the demo's 721 bodies in docs/benchmarks.md.) A second search for the
    same target with the first one's pours shared pours nothing again."""
    from grainforge.engines import Material, contact_young, engine_module
    from grainforge.settle import settle_to_porosity

    from conftest import require_engine

    require_engine(engine)
    pack, bodies, cyl = small_pack
    young = contact_young(bodies, cyl, density=2650.0, unit=1e-3, tolerance=0.01, law=engine_module(engine).CONTACT_LAW)
    pours = []
    sp = settle_to_porosity(
        bodies,
        cyl,
        pack.labels,
        pack.spacing,
        target,
        material=Material(young=young, friction=0.5),
        scan=snow_sample,
        workdir=tmp_path,
        engine=engine,
        unit=1e-3,
        max_steps=60000,
        check_every=1000,
        threads=2,
        rng=0,
        pours=pours,
    )
    m = sp.measures
    assert m["porosity_reachable"], m["porosity_tries"]
    assert abs(m["porosity_reached"] - target) <= 0.01 and m["porosity_reached"] == m["porosity_interior"]
    assert 2 <= len(m["porosity_tries"]) <= 6 and 0 <= m["deposition_friction"] <= 1.0
    assert sp.result.settled
    assert check(sp.bodies, cyl, tolerance=0.01).pairs_over_tolerance == 0
    assert len(pours) == len(m["porosity_tries"])  # every pour of the search is in the shared list
    again = settle_to_porosity(
        bodies, cyl, pack.labels, pack.spacing, target, material=Material(young=young, friction=0.5), scan=snow_sample,
        workdir=tmp_path / "again", engine=engine, unit=1e-3, max_steps=60000, threads=2, pours=pours,
    )  # fmt: skip
    # the try that met the target is read from the list, not poured again: only the restore run is new
    assert again.measures["porosity_tries"] == m["porosity_tries"] and len(pours) == len(m["porosity_tries"])
    assert sorted(p.name for p in (tmp_path / "again").iterdir()) == ["restore"]


def test_the_next_deposition_friction_brackets_in_friction_and_never_repeats():
    """The tries of a small pack whose porosity is not monotone in mu_d (measured: 0.315 gave 0.4026, 0.286
    gave 0.4066): the next pour lies between the highest friction below the target and the lowest higher one
    above it, and is never one already poured."""
    from grainforge.settle.porosity import _next_friction

    tries = [(0.5, 0.4502), (0.0, 0.3046), (0.2589, 0.3586), (0.3152, 0.4026)]
    mu = _next_friction(tries, 0.38)
    assert 0.2589 < mu < 0.3152
    tries.append((mu, 0.4066))  # above the target, and above the higher friction's porosity
    nxt = _next_friction(tries, 0.38)
    assert 0.2589 < nxt < mu and min(abs(nxt - t[0]) for t in tries) > 1e-3
    narrow = [(0.0, 0.30), (0.5, 0.46), (0.45, 0.399), (0.455, 0.45)]  # the interpolation lands on a tried one
    assert _next_friction(narrow, 0.40) == pytest.approx(0.4525)  # so the bracket's middle


def test_the_settled_interiors_permeability_is_the_packs_at_the_build_poses(small_pack, tmp_path):
    """The flow stage's measure of a settled pack (`interior_pores`, then the pore network) on bodies left at
    their grains' places: the pore space is the generated pack's own over the interior's box, voxel for voxel,
    so k is the generated pack's k on that box, computed here straight from the pack's labels. The same from
    the stage's cached value, whose voxels are read from ``settled_labels.tif`` only when flow asks."""
    from grainforge.flow import permeability
    from grainforge.io.images import write_tiff
    from grainforge.scene.stages.flow import settled_flow
    from grainforge.scene.stages.settle import Settled
    from grainforge.settle import interior_pores
    from grainforge.settle.measure import _bounding_box, _settled_zones

    pack, bodies, cyl = small_pack
    poses = build_poses(bodies, pack.spacing)
    final = moved(bodies, poses)
    vox = voxelize(pack.labels, pack.spacing, bodies, poses, cyl)
    pore = interior_pores(vox, cyl, pack.spacing, final)
    _, _, zs, _ = _settled_zones(vox, cyl, pack.spacing, final)
    box = _bounding_box(zs["interior"])
    own = pack.labels[box] == 0  # the generated pack on the same box, not through voxelize
    assert pore.shape == own.shape and min(pore.shape) >= 8 and np.array_equal(pore, own)
    k_pack = permeability(own, spacing=np.asarray(pack.spacing) * 1e-3)
    scan_k = {"k_scan": {"z": 2 * k_pack.k["z"], "y": 0.0}}
    out = settled_flow(Settled(final, cyl, vox, pack.spacing), scan_k, 1e-3)
    assert out["k_settled"]["z"] == pytest.approx(k_pack.k["z"], rel=1e-12) and k_pack.k["z"] > 0
    assert out["k_settled_rel_error"]["z"] == pytest.approx(-0.5, rel=1e-9) and out["k_settled_rel_error"]["y"] is None
    assert out["settled_box"] == list(own.shape)
    cached = Settled(final, cyl, path=write_tiff(tmp_path / "settled_labels.tif", vox, spacing=pack.spacing))
    assert cached._voxels is None  # nothing read until flow asks
    assert settled_flow(cached, scan_k, 1e-3)["k_settled"]["z"] == pytest.approx(k_pack.k["z"], rel=1e-12)
