"""The overlap check (python-fcl) on cases with known answers, and the containers it checks against."""

import numpy as np
import pytest

from grainforge import containers
from grainforge.bodies import Body, BodySet
from grainforge.check import check, sphere_pairs
from grainforge.errors import InputError


def _body(centers, radii, label=1):
    centers = np.atleast_2d(np.asarray(centers, float))
    radii = np.asarray(radii, float)
    vol = float((4 / 3 * np.pi * radii**3).sum())  # the tests' bodies: disjoint or nested spheres
    c = centers.mean(axis=0)
    return Body(
        label=label,
        centers=centers,
        radii=radii,
        volume=vol,
        centroid=c,
        inertia=np.eye(3) * 0.4 * vol * radii.max() ** 2,
        vertices=np.zeros((0, 3)),
        faces=np.zeros((0, 3), int),
        errors={},
    )


def _set(*bodies):
    return BodySet.from_bodies(list(bodies))


def test_touching_spheres_are_not_over_tolerance():
    b = _set(_body([[0, 0, 0]], [1.0], 1), _body([[2.0, 0, 0]], [1.0], 2))
    r = check(b, tolerance=0.01)
    assert r.pairs_over_tolerance == 0
    assert r.max_penetration_over_deq == pytest.approx(0.0, abs=1e-12)


def test_overlap_by_a_known_depth():
    b = _set(_body([[0, 0, 0], [1.5, 0, 0]], [1.0, 1.0], 1), _body([[3.3, 0, 0]], [1.0], 2))
    r = check(b, tolerance=0.01)
    assert r.pairs.tolist() == [[0, 1]]
    assert r.depth[0] == pytest.approx(1.0 + 1.0 - 1.8)  # member (1.5, 0, 0) against (3.3, 0, 0)
    assert r.depth_over_deq[0] == pytest.approx(0.2 / (2 * 1.0))  # the smaller body's d_eq
    assert r.pairs_over_tolerance == 1


def test_a_grain_wholly_inside_another_is_found_with_its_true_depth():
    b = _set(_body([[0, 0, 0]], [3.0], 1), _body([[0.5, 0, 0]], [0.5], 2))
    r = check(b, tolerance=0.01)
    assert len(r.pairs) == 1
    assert r.depth[0] == pytest.approx(3.0 + 0.5 - 0.5)


def test_a_chain_of_ten_overlapping_spheres_gives_all_nine_pairs():
    # fcl's default callback stops after its contact limit (2 of 9 found, measured): ours never stops
    bodies = _set(*[_body([[1.8 * k, 0, 0]], [1.0], k + 1) for k in range(10)])
    r = check(bodies, tolerance=0.01)
    assert sorted(map(tuple, r.pairs.tolist())) == [(k, k + 1) for k in range(9)]
    np.testing.assert_allclose(r.depth, 0.2)


def test_members_of_one_body_are_not_pairs():
    i, j, d = sphere_pairs([[0, 0, 0], [0.5, 0, 0]], [1.0, 1.0], [7, 7])
    assert len(i) == 0


def test_a_grain_poking_through_the_wall():
    cyl = containers.cylinder(10.0, 20.0)
    b = _set(
        _body([[0, 0, 5]], [2.0], 1), _body([[9.0, 0, 5], [8.0, 0, 5]], [1.5, 1.0], 2), _body([[0, 0, 30]], [1.0], 3)
    )
    r = check(b, cyl, tolerance=0.01)
    assert r.wall_over_deq[0] == 0.0
    assert r.wall_over_deq[1] * 2 * b.equivalent_radius[1] == pytest.approx(0.5)  # 9 + 1.5 - 10
    assert r.walls_over_tolerance == 1
    assert r.outside.tolist() == []  # above the rim is still inside (no lid)
    far = _set(_body([[25, 0, 5]], [1.0], 1))
    assert check(far, cyl).outside.tolist() == [0]


def test_mesh_container_agrees_with_the_exact_cylinder():
    exact = containers.cylinder(10.0, 20.0, sections=256)
    mesh = containers.from_mesh(exact.mesh())
    pts = np.array([[0, 0, 5], [9.5, 0, 5], [0, 9.0, 0.5], [12, 0, 5]], float)
    r = np.ones(len(pts))
    np.testing.assert_allclose(mesh.penetration(pts, r), exact.penetration(pts, r), atol=2e-3)
    np.testing.assert_array_equal(mesh.contains(pts), exact.contains(pts))


def test_container_walls_are_open_at_the_top_and_carried_up():
    box = containers.box(4.0, 5.0, 6.0)
    v, f = box.walls(top=20.0)
    assert v[:, 2].max() == pytest.approx(20.0)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = np.array([2.0, 2.5, 3.0])
    # inward normals: the floor points up, side walls toward the axis
    floor = np.all(np.abs(tri[:, :, 2]) < 1e-12, axis=1)
    assert floor.any() and np.all(n[floor, 2] > 0)
    sides = ~floor
    to_axis = centre[None, :2] - tri[sides].mean(axis=1)[:, :2]
    assert np.all(np.einsum("ij,ij->i", n[sides, :2], to_axis) > 0)
    assert not np.any(np.all(np.abs(tri[:, :, 2] - 6.0) < 1e-12, axis=1) & (n[:, 2] < 0))  # no lid


def test_voxel_mask_of_a_cylinder():
    cyl = containers.cylinder(20.0, 10.0)
    m = cyl.voxel_mask(1.0)
    assert m.shape[0] == 10
    assert m.sum() == pytest.approx(np.pi * 400 * 10, rel=0.02)


def test_containers_reject_bad_sizes_and_grains_that_do_not_fit():
    with pytest.raises(InputError, match="positive"):
        containers.box(1.0, -2.0, 3.0)
    with pytest.raises(InputError, match="positive"):
        containers.cylinder(float("nan"), 3.0)
    with pytest.raises(InputError, match="smaller than the largest grain"):
        containers.cylinder(1.0, 10.0).check_fits([2.5])
