"""Clumps of a user's grain mesh: voxels by an inside test at their centres, errors against the mesh itself,
checked by an inside test the code under test does not use (the generalised winding number)."""

import numpy as np
import pytest
import trimesh

from grainforge.bodies import body_from_mesh, clump, clump_errors, load_mesh, mesh_clump_errors, optimise_clump
from grainforge.errors import InputError
from grainforge.mesh import winding_number

from shapes import bumpy_grain, ellipsoid


def independent_precision(mesh, centers, radii, per_deq=40, shift=0.21):
    """1 - |mesh xor union| / |mesh| on a grid of its own, the mesh's inside by winding number."""
    d_eq = 2 * (3 * mesh.volume / (4 * np.pi)) ** (1 / 3)
    h = d_eq / per_deq
    lo = np.minimum(mesh.bounds[0], (centers - radii[:, None]).min(0)) - (1 + shift) * h
    hi = np.maximum(mesh.bounds[1], (centers + radii[:, None]).max(0)) + h
    axes = [np.arange(a, b, h) for a, b in zip(lo, hi)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = winding_number(np.asarray(mesh.vertices), np.asarray(mesh.faces), pts) > 0.5
    union = np.zeros(len(pts), bool)
    for c, r in zip(centers, radii):
        union |= ((pts - c) ** 2).sum(1) < r * r
    return 1 - np.count_nonzero(inside ^ union) / np.count_nonzero(inside)


def test_reported_precision_is_the_clumps_against_the_mesh():
    rot = trimesh.transformations.rotation_matrix(0.7, (1, 2, 3))
    ell = trimesh.creation.icosphere(2)
    ell.apply_scale((3.0, 2.0, 1.0))
    ell.apply_transform(rot)
    b = body_from_mesh(ell, spheres=20)
    mine = independent_precision(ell, b.centers, b.radii)
    assert b.errors["precision"] == pytest.approx(mine, abs=0.005)
    assert b.errors["precision"] > 0.9  # a clump, not a blob
    assert b.errors["dice"] > 0.95 and b.errors["volume_error"] < 0.03


def test_a_sphere_mesh_with_one_sphere():
    ball = trimesh.creation.icosphere(4, radius=2.0)
    b = body_from_mesh(ball, spheres=1)
    assert b.n_spheres == 1 and b.errors["precision"] >= 0.98
    np.testing.assert_allclose(b.centers[0], 0.0, atol=0.02)
    assert b.radii[0] == pytest.approx(2.0, rel=0.01)
    assert b.errors["hausdorff_over_deq"] < 1 / 60  # the measure samples both surfaces d_eq / 60 apart


def test_precision_rises_with_spheres_on_an_irregular_grain():
    grain = bumpy_grain()
    precs = [body_from_mesh(grain, spheres=n).errors["precision"] for n in (10, 30, 60)]
    assert precs[0] < precs[1] < precs[2]
    assert precs[1] > 0.94  # measured 0.953 on this grain (the greedy cover alone: 0.91)


def test_optimising_a_greedy_cover_improves_it_and_never_makes_it_worse():
    m = ellipsoid(14, 9, 6)
    greedy = clump(m, spheres=12)
    fitted = optimise_clump(greedy, m, iterations=50)
    before, after = clump_errors(m, greedy).precision, clump_errors(m, fitted).precision
    assert after > before + 0.02
    assert fitted.radii.min() >= 0.3 * greedy.mass.equivalent_radius - 1e-9
    same = optimise_clump(greedy, m, iterations=0)
    assert same is greedy


def test_mesh_errors_of_an_exact_sphere():
    ball = trimesh.creation.icosphere(4, radius=1.0)
    e = mesh_clump_errors(ball, np.zeros((1, 3)), np.array([1.0]))
    assert e["precision"] > 0.99 and e["volume_error"] < 0.01
    assert e["hausdorff_over_deq"] < 1 / 60  # the measure samples both surfaces d_eq / 60 apart
    assert e["inertia_error"] < 0.02 and e["centroid_offset_over_deq"] < 1e-3
    half = mesh_clump_errors(ball, np.zeros((1, 3)), np.array([0.5 ** (1 / 3)]))  # half the volume
    assert half["precision"] == pytest.approx(0.5, abs=0.01)
    assert half["hausdorff_over_deq"] == pytest.approx((1 - 0.5 ** (1 / 3)) / 2, abs=0.01)


def test_union_loss_gradient_matches_finite_differences():
    from grainforge.kernels import near_spheres, union_loss

    rng = np.random.default_rng(2)
    pts = rng.uniform(-2, 2, (400, 3))
    y = (np.linalg.norm(pts, axis=1) < 1.2).astype(float)
    w = rng.uniform(0.5, 2.0, 400)
    n = 3
    x = np.concatenate([rng.normal(0, 0.3, 3 * n), [0.8, 0.6, 0.5]])
    ptr, idx = near_spheres()(pts, x, n, 10.0)
    grad = np.zeros(4 * n)
    loss = union_loss()
    base = loss(x, pts, y, w, 0.2, n, ptr, idx, grad)
    g = grad.copy()
    for k in range(4 * n):
        e = np.zeros(4 * n)
        e[k] = 1e-6
        fd = (loss(x + e, pts, y, w, 0.2, n, ptr, idx, grad) - loss(x - e, pts, y, w, 0.2, n, ptr, idx, grad)) / 2e-6
        assert fd == pytest.approx(g[k], rel=1e-4, abs=1e-6)
    assert base > 0


def test_inside_out_mesh_is_repaired_and_said():
    ball = trimesh.creation.icosphere(3)
    ball.invert()
    m = load_mesh(ball)
    assert m.volume > 0
    b = body_from_mesh(ball, spheres=4)
    assert "inside out" in b.errors["repaired"]


def test_zero_volume_and_self_crossing_meshes_are_named():
    flat = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]], process=False
    )
    with pytest.raises(InputError, match="no volume|not watertight|no triangles"):
        load_mesh(flat)
    a = trimesh.creation.icosphere(3)
    b = trimesh.creation.icosphere(3)
    b.apply_translation((1.0, 0, 0))
    crossing = trimesh.util.concatenate([a, b])  # two closed surfaces through each other: one mesh
    with pytest.raises(InputError, match="crosses itself"):
        body_from_mesh(crossing, spheres=5)
