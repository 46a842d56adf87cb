"""Level-set bodies (LS-DEM): a grain's signed distance on a grid in its principal frame, in YADE for real."""

import json

import numpy as np
import pytest

from grainforge.bodies import BodySet, build_bodies, level_set, level_set_errors, moved
from grainforge.bodies.levelset import MAX_GRID_POINTS
from grainforge.errors import EngineError, GrainforgeError, InputError
from grainforge.geometry import random_rotations

from conftest import require_engine
from shapes import ball, ellipsoid


def inside_samples(ls, step):
    """Points of a lattice of ``step`` turned against every axis (the test's own, not the library's: an
    axis-aligned lattice quantises a voxel staircase's faces) inside the level set, pack frame."""
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_euler("xyz", [0.31, 0.77, 1.13]).as_matrix()
    reach = 0.5 * np.linalg.norm(np.asarray(ls.shape) * ls.spacing)
    axis = np.arange(-reach, reach, step)
    u = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3) @ turn.T
    x = u + ls.centroid
    return x[ls.distance(x) < 0]


def sampled_mass(points, step):
    """Volume, centroid and inertia tensor (per unit density) of sample points each standing for step^3."""
    v = len(points) * step**3
    c = points.mean(axis=0)
    d = points - c
    s = d.T @ d * step**3
    return v, c, np.trace(s) * np.eye(3) - s


def test_a_ball_as_a_level_set_has_the_ball_s_volume_and_inertia():
    r = 9.0
    mask = ball(r)
    ls = level_set(mask, spacing=1.0)
    exact_v = 4 / 3 * np.pi * r**3
    exact_i = 0.4 * exact_v * r**2
    v, c, inertia = sampled_mass(inside_samples(ls, 0.25), 0.25)
    assert abs(v / exact_v - 1) < 0.01  # voxelisation of a 9-voxel ball: about 0.5 %
    assert np.allclose(np.diag(inertia) / exact_i, 1, atol=0.02)
    assert np.linalg.norm(c - ls.centroid) < 0.02 * r
    assert abs(ls.volume / exact_v - 1) < 0.01 and np.allclose(ls.principal / exact_i, 1, atol=0.02)
    e = level_set_errors(mask, ls, spacing=1.0)
    assert e["volume_error"] < 0.005 and e["precision"] > 0.99


@pytest.mark.parametrize("turned", [False, True])
def test_an_ellipsoid_as_a_level_set_lies_along_its_axes_with_the_exact_inertia(turned):
    a, b, c = 12.0, 8.0, 6.0  # semi-axes along z, y, x of the mask, in half-voxels
    rot = random_rotations(1, np.random.default_rng(3))[0] if turned else np.eye(3)
    mask = ellipsoid(a, b, c, spacing=(0.5, 0.5, 0.5), rotation=rot)
    ls = level_set(mask, spacing=0.5)
    vol = 4 / 3 * np.pi * a * b * c
    exact = np.sort([vol * (b * b + c * c) / 5, vol * (a * a + c * c) / 5, vol * (a * a + b * b) / 5])
    step = 0.25
    v, cen, inertia = sampled_mass(inside_samples(ls, step), step)
    assert abs(v / vol - 1) < 0.01
    # the sampled body's inertia in the level set's own frame is diagonal, with the exact moments
    local = ls.rotation.T @ inertia @ ls.rotation
    off = local - np.diag(np.diag(local))
    assert np.abs(off).max() < 0.01 * np.abs(local).max()
    assert np.allclose(np.sort(np.diag(local)) / exact, 1, atol=0.02)
    assert np.allclose(np.sort(ls.principal) / exact, 1, atol=0.02)
    # the longest axis (the smallest moment) of the ellipsoid is the local axis of the smallest moment
    long_axis = rot[::-1, 0]  # the semi-axis a lies along rot's first column (z, y, x): as (x, y, z)
    k = int(np.argmin(ls.principal))
    assert abs(abs(ls.rotation[:, k] @ long_axis) - 1) < 1e-3
    assert np.linalg.det(ls.rotation) == pytest.approx(1.0)


def test_every_grain_of_a_labelled_image_gets_a_level_set_that_moves_with_it(tmp_path):
    lab = np.zeros((30, 30, 44), int)
    z, y, x = ellipsoid(8, 6, 5, pad=0).nonzero()
    lab[z + 7, y + 9, x + 3] = 1
    z, y, x = ball(7).nonzero()
    lab[z + 5, y + 5, x + 25] = 2
    bodies = build_bodies(lab, spacing=0.5, kind="levelset", spheres=8, workers=1)
    assert bodies.has_level_sets and bodies.kind == "levelset"
    s = bodies.summary()
    assert s["levelset_volume_error_max"] < 0.01 and s["levelset_precision_median"] > 0.97
    bodies.save(tmp_path / "b.npz")
    back = BodySet.load(tmp_path / "b.npz")
    assert np.array_equal(back.ls_phi, bodies.ls_phi) and back.has_level_sets
    clumps = bodies.without_level_sets()  # the same bodies, their clumps alone
    assert clumps.kind == "clump" and len(clumps) == len(bodies) and np.array_equal(clumps.radii, bodies.radii)
    # a pose moves the level set with the body: a point's distance is the same before and after
    q = np.array([0.8, 0.2, -0.4, 0.4])
    q /= np.linalg.norm(q)
    poses = np.array([[5.0, 6.0, 7.0, *q], [20.0, 1.0, 3.0, 1, 0, 0, 0]])
    after = moved(bodies, poses)
    from grainforge.geometry import quat_to_matrix

    p = bodies.centroid[0] + np.random.default_rng(0).normal(size=(50, 3)) * 3
    p_after = (p - bodies.centroid[0]) @ quat_to_matrix(q).T + poses[0, :3]
    assert np.allclose(bodies.level_set(0).distance(p), after.level_set(0).distance(p_after), atol=1e-9)


def test_level_set_bad_cases_are_clear_errors():
    plate = np.zeros((3, 20, 20), bool)
    plate[1, 2:18, 2:18] = True  # one voxel thick
    with pytest.raises(InputError, match="thick, less than two grid cells.*finer \\[bodies\\] grid_spacing"):
        level_set(plate, spacing=1.0, grid_spacing=1.0)
    with pytest.raises(InputError, match=f"more than {MAX_GRID_POINTS:,}.*coarser \\[bodies\\] grid_spacing"):
        level_set(ball(8), spacing=1.0, grid_spacing=0.05)
    with pytest.raises(InputError, match="grid_cells"):
        level_set(ball(5), grid_cells=2)
    with pytest.raises(InputError, match="nodes"):
        level_set(ball(5), nodes=3)
    with pytest.raises(InputError, match="kind must be one of 'clump', 'levelset'"):
        build_bodies(np.pad(ball(4), 1).astype(int), kind="spheres")


@pytest.fixture(scope="module")
def two_grains():
    """A flat grain on the floor and a smaller flat grain above it, off its centre, as level-set bodies (mm)."""
    lab = np.zeros((40, 30, 30), int)
    z, y, x = ellipsoid(4, 11, 10, pad=0).nonzero()
    lab[z + 2, y + 4, x + 5] = 1
    z, y, x = ellipsoid(3.5, 7, 8, pad=0).nonzero()
    lab[z + 20, y + 9, x + 9] = 2
    return build_bodies(lab, spacing=1.0, kind="levelset", spheres=8, workers=1)


@pytest.mark.engine
def test_two_level_set_grains_come_to_rest_on_each_other_without_interpenetrating(two_grains, tmp_path):
    require_engine("yade")
    from grainforge.check import check
    from grainforge.containers import box
    from grainforge.engines.physics import Material
    from grainforge.mesh import distance_to_surface, winding_number
    from grainforge.settle import settle

    cont = box(30, 30, 60)
    res = settle(
        two_grains,
        cont,
        workdir=tmp_path / "run",
        start="generated",
        spacing=(1, 1, 1),
        unit=1e-3,
        material=Material(young=1e7, friction=0.5),
        max_steps=60000,
        unbalanced=0.05,
    )
    assert res.settled and not len(res.escaped), res.summary()
    at_rest = moved(two_grains, res.poses)
    low_top = at_rest[0].vertices[:, 2].max()
    high = at_rest[1]
    assert high.vertices[:, 2].min() > 0.5 * low_top  # the top grain rests on the other, not on the floor
    assert high.vertices[:, 2].min() < low_top
    c = check(at_rest, cont, tolerance=0.01)
    assert len(c.pairs) == 1 and c.pairs_over_tolerance == 0 and c.walls_over_tolerance == 0, c.summary()
    # an independent measure: the other mesh's winding number and point-surface distance
    for a, b in ((at_rest[0], at_rest[1]), (at_rest[1], at_rest[0])):
        w = winding_number(b.vertices, b.faces, a.vertices)
        deep = distance_to_surface(b.vertices, b.faces, a.vertices[w > 0.5]) if np.any(w > 0.5) else np.zeros(1)
        assert deep.max() < 0.01 * 2 * min(a.equivalent_radius, b.equivalent_radius)
    log = (tmp_path / "run" / "yade.log").read_text()
    assert "2 level-set bodies" in log and "5 walls" in log


@pytest.mark.engine
def test_a_yade_deck_of_level_sets_builds_them_with_the_grains_mass(two_grains, tmp_path):
    require_engine("yade")
    from grainforge.containers import box
    from grainforge.engines.physics import Material
    from grainforge.engines.yade import read_result, run_deck, write_deck

    deck = write_deck(tmp_path / "deck", two_grains, box(30, 30, 60), material=Material(young=1e7), unit=1e-3)
    cfg = json.loads((deck / "deck.json").read_text())
    assert cfg["levelsets"] == "levelsets.npz" and (deck / "levelsets.npz").exists() and cfg["kn"] > 0
    run_deck(deck, "steps=200")
    out = read_result(deck)
    assert np.allclose(out["mass"], 2650 * two_grains.volume * 1e-9, rtol=1e-9)
    exact = two_grains.inertia * 2650 * 1e-15
    assert np.allclose(out["inertia"], exact, rtol=1e-6, atol=1e-6 * np.abs(exact).max())
    assert "2 level-set bodies, 5 walls" in (deck / "yade_deck.log").read_text()


def test_level_sets_go_only_to_yade_and_into_a_box(two_grains, tmp_path):
    from grainforge.containers import box, cylinder
    from grainforge.settle import settle

    with pytest.raises(EngineError, match="lammps cannot take level-set bodies: only YADE"):
        settle(
            two_grains, box(30, 30, 60), workdir=tmp_path / "a", engine="lammps", start="generated", spacing=(1, 1, 1)
        )
    with pytest.raises(EngineError, match="level-set bodies settle in a box.*cylinder"):
        settle(two_grains, cylinder(20, 60), workdir=tmp_path / "b", start="generated", spacing=(1, 1, 1))


def test_a_scene_asking_another_engine_for_level_sets_is_a_clear_error(tmp_path):
    from grainforge.scene import parse_scene, plan

    scene = tmp_path / "s.toml"
    scene.write_text(
        'output = "out"\noutputs = ["liggghts_deck"]\n[input]\npath = "grainforge:snow"\nspacing = 1.0\n'
        '[bodies]\nsource = "scan"\nkind = "levelset"\n[settle]\ncontainer = "box"\nsize = [100, 100, 100]\n'
    )
    with pytest.raises(GrainforgeError, match="kind = 'levelset' with liggghts_deck: only YADE takes level-set"):
        plan(parse_scene(scene))


def test_the_clump_command_makes_a_mesh_s_level_set_and_says_its_errors_against_the_mesh(tmp_path):
    import subprocess
    import sys

    import trimesh

    mesh = trimesh.creation.icosphere(4, radius=5.0)
    mesh.apply_scale([1.0, 1.5, 2.2])
    mesh.apply_translation([3.0, -2.0, 7.0])
    mesh.export(tmp_path / "grain.stl")
    r = subprocess.run(
        [sys.executable, "-m", "grainforge.cli", "clump", str(tmp_path / "grain.stl"), "--kind", "levelset"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if "level set on a" in x)
    vol = float(line.split("volume error ")[1].split(",")[0])
    prec = float(line.split("precision ")[1].split(",")[0])
    assert vol < 0.01 and prec > 0.97
    ls = np.load(tmp_path / "grain_levelset" / "levelsets.npz")
    assert ls["phi"].size == np.prod(ls["shape"][0]) and ls["nodes"][0] > 27
    # the grid's frame: the mesh's principal axes, the longest (the smallest moment) along the mesh's z
    k = int(np.argmin(ls["principal"][0]))
    assert abs(ls["rotation"][0][:, k] @ np.array([0.0, 0.0, 1.0])) > 0.999
    rows = (tmp_path / "grain_levelset" / "bodies.csv").read_text().splitlines()
    cx, cy, cz = (float(v) for v in rows[1].split(",")[3:6])
    assert np.allclose([cx, cy, cz], mesh.center_mass)


def test_a_scene_settling_level_sets_in_a_cylinder_is_a_clear_error(tmp_path):
    from grainforge.scene import parse_scene, plan

    scene = tmp_path / "s.toml"
    scene.write_text(
        'output = "out"\noutputs = ["settled_pack"]\n[input]\npath = "grainforge:snow"\nspacing = 1.0\n'
        '[generate]\nshape = [40, 40, 40]\ncontainer = "cylinder"\n[bodies]\nkind = "levelset"\n'
    )
    with pytest.raises(GrainforgeError, match="kind = 'levelset' with a cylinder settle container.*container = 'box'"):
        plan(parse_scene(scene))


def test_a_level_set_timestep_follows_the_lightest_body_against_its_contact_stiffness(two_grains):
    from grainforge.engines.physics import MAX_DT_FACTOR, Material, body_timestep

    mat = Material(young=1e7)
    kn = 1e7 * two_grains.equivalent_radius.mean() * 1e-3
    t_c = np.sqrt(2650.0 * two_grains.volume.min() * 1e-9 / kn)
    dt, msg = body_timestep(two_grains, mat, 1e-3)
    assert dt == pytest.approx(0.2 * t_c) and msg is None
    capped, msg = body_timestep(two_grains, mat, 1e-3, dt=t_c)
    assert capped == pytest.approx(MAX_DT_FACTOR * t_c) and "capped" in msg
    # softer contacts, a longer step: dt grows as 1 / sqrt(E)
    assert body_timestep(two_grains, Material(young=1e7 / 4), 1e-3)[0] == pytest.approx(2 * dt)
