"""Descriptors against exact geometry. Tolerances are stated per resolution and tighten with it;
the README's table repeats them."""

import numpy as np
import pytest
from skimage.measure import regionprops

from grainforge.descriptors import GrainTable, describe

from shapes import ball, box, disc, ellipsoid, ellipsoid_area_exact


def one(mask, spacing=None):
    t = describe(mask.astype(np.int32), spacing=spacing)
    assert len(t) == 1
    return {k: t[k][0] for k in t.names}


def rel(a, b):
    return abs(a / b - 1.0)


# radius: (volume, area, lengths, sphericity >=)
BALL_TOL = {5: (0.025, 0.015, 0.006, 0.975), 10: (0.01, 0.01, 0.002, 0.985), 20: (0.005, 0.006, 0.001, 0.99)}


@pytest.mark.parametrize("r", sorted(BALL_TOL))
def test_ball(r):
    tv, ta, tl, ts = BALL_TOL[r]
    d = one(ball(r))
    assert rel(d["volume"], 4 / 3 * np.pi * r**3) < tv
    assert rel(d["surface_area"], 4 * np.pi * r**2) < ta
    assert rel(d["equivalent_diameter"], 2 * r) < tv
    assert ts <= d["sphericity"] <= 1.005
    for k in ("length_L", "length_I", "length_S"):
        assert rel(d[k], 2 * r) < tl
    assert d["elongation"] > 1 - 2 * tl and d["flatness"] > 1 - 2 * tl
    assert d["convexity"] > 0.995


# k for semi-axes (4k, 2k, k): (volume, area, lengths, elongation/flatness abs, sphericity abs)
ELL_TOL = {
    2.5: (0.03, 0.01, 0.07, 0.04, 0.015),
    5: (0.025, 0.01, 0.02, 0.01, 0.015),
    10: (0.01, 0.01, 0.005, 0.005, 0.01),
}


@pytest.mark.parametrize("k", sorted(ELL_TOL))
def test_ellipsoid(k):
    tv, ta, tl, tr, ts = ELL_TOL[k]
    a, b, c = 4 * k, 2 * k, k
    d = one(ellipsoid(a, b, c))
    V, A = 4 / 3 * np.pi * a * b * c, ellipsoid_area_exact(a, b, c)
    assert rel(d["volume"], V) < tv
    assert rel(d["surface_area"], A) < ta
    assert abs(d["sphericity"] - np.pi ** (1 / 3) * (6 * V) ** (2 / 3) / A) < ts
    assert rel(d["length_L"], 2 * a) < tl and rel(d["length_I"], 2 * b) < tl and rel(d["length_S"], 2 * c) < tl
    assert abs(d["elongation"] - 0.5) < tr and abs(d["flatness"] - 0.5) < tr
    assert abs(d["axis_z"]) > 0.999  # the major axis is z
    assert d["convexity"] > 0.985


def test_rotated_ellipsoid_orientation():
    th = 0.5
    axis = np.array([np.cos(th), np.sin(th), 0.0])  # major axis in (z, y, x)
    rot = np.array([axis, [-np.sin(th), np.cos(th), 0.0], [0.0, 0.0, 1.0]])
    d = one(ellipsoid(16, 8, 4, rotation=rot.T))
    found = np.array([d["axis_z"], d["axis_y"], d["axis_x"]])
    assert abs(found @ axis) > 0.999
    assert abs(d["elongation"] - 0.5) < 0.01


# side: (area, sphericity abs); the surface rounds the cube's edges, an error ~0.8/side
CUBE_TOL = {6: (0.14, 0.13), 12: (0.07, 0.06), 24: (0.035, 0.03)}


@pytest.mark.parametrize("s", sorted(CUBE_TOL))
def test_cube(s):
    ta, ts = CUBE_TOL[s]
    d = one(box(s, s, s))
    assert d["volume"] == s**3
    assert rel(d["surface_area"], 6 * s * s) < ta
    assert abs(d["sphericity"] - (np.pi / 6) ** (1 / 3)) < ts  # exact: 0.806
    for k in ("length_L", "length_I", "length_S"):  # ellipsoid of equal second moments
        assert d[k] == pytest.approx(2 * np.sqrt(5 / 12) * s, rel=1e-9)
    assert d["convexity"] > 0.995  # convex: the blurred level set stays convex


@pytest.mark.parametrize("s, tol", [(6, 0.04), (12, 0.025), (24, 0.015)])
def test_l_shape_convexity(s, tol):
    m = np.zeros((s + 6, 2 * s + 6, 2 * s + 6), bool)
    m[3 : 3 + s, 3 : 3 + 2 * s, 3 : 3 + s] = True
    m[3 : 3 + s, 3 : 3 + s, 3 : 3 + 2 * s] = True
    assert abs(one(m)["convexity"] - 6 / 7) < tol  # volume 3, hull 3.5


def test_anisotropic_spacing_same_physical_ball():
    for sp in [(2.0, 1.0, 1.0), (1.0, 0.5, 0.5)]:
        d = one(ball(10, spacing=sp), spacing=sp)
        assert rel(d["volume"], 4 / 3 * np.pi * 1000) < 0.03
        assert rel(d["surface_area"], 4 * np.pi * 100) < 0.01
        assert rel(d["length_L"], 20) < 0.01 and rel(d["length_S"], 20) < 0.01


def test_against_regionprops_3d(snow_segmentation):
    lab = snow_segmentation.labels[:50, :50, :50].copy()
    sp = (2.0, 1.0, 1.5)
    t = describe(lab, spacing=sp)
    props = {p.label: p for p in regionprops(lab, spacing=sp)}
    assert len(t) == len(props)
    for i, label in enumerate(t["label"]):
        p = props[label]
        assert t["volume"][i] == pytest.approx(p.area)
        assert t["n_voxels"][i] == p.num_pixels
        c = np.array([t["centroid_z"][i], t["centroid_y"][i], t["centroid_x"][i]])
        np.testing.assert_allclose(c, np.asarray(p.centroid), atol=1e-9)
    big = t["n_voxels"] > 1000  # regionprops leaves out each voxel's own extent: close on big grains
    rp_major = np.array([props[l].axis_major_length for l in t["label"]])
    assert np.all(np.abs(t["length_L"][big] / rp_major[big] - 1) < 0.01)


def test_describe_in_worker_processes_gives_the_same_table(snow_segmentation):
    lab = snow_segmentation.labels
    serial = describe(lab, spacing=(1.0, 1.0, 1.0), workers=1)
    parallel = describe(lab, spacing=(1.0, 1.0, 1.0), workers=2)
    assert len(serial) == len(parallel) > 100
    for name in serial.names:
        np.testing.assert_array_equal(serial[name], parallel[name], err_msg=name)


def _describe_many_small_grains(_):
    lab = np.zeros((40, 40, 120), np.int32)
    for i in range(110):  # over LIGHT_TASKS_PARALLEL_FROM: describe would start worker processes
        lab[5:8, 5 + (i % 10) * 3 : 7 + (i % 10) * 3, 2 + (i // 10) * 10 : 6 + (i // 10) * 10] = i + 1
    return len(describe(lab))


def test_describe_inside_a_multiprocessing_pool_worker():
    """A daemonic worker (multiprocessing.Pool's) may not start processes: describe measures in it."""
    import multiprocessing

    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.map(_describe_many_small_grains, [0]) == [110]


DISC_TOL = {5: (0.035, 0.035, 0.03, 0.96), 10: (0.01, 0.015, 0.01, 0.98), 20: (0.002, 0.01, 0.002, 0.98)}


@pytest.mark.parametrize("r", sorted(DISC_TOL))
def test_disc(r):
    ta, tp, tl, tc = DISC_TOL[r]
    d = one(disc(r))
    assert rel(d["area"], np.pi * r * r) < ta
    assert rel(d["perimeter"], 2 * np.pi * r) < tp
    assert tc <= d["circularity"] <= 1.005
    assert rel(d["length_major"], 2 * r) < tl and rel(d["length_minor"], 2 * r) < tl
    assert d["aspect_ratio"] > 0.99 and d["convexity"] > 0.99


@pytest.mark.parametrize("s, tp, tc", [(6, 0.06, 0.03), (12, 0.03, 0.01), (24, 0.015, 0.005)])
def test_rectangle_and_l_in_2d(s, tp, tc):
    m = np.zeros((s + 6, 2 * s + 6), bool)
    m[3 : 3 + s, 3 : 3 + 2 * s] = True
    d = one(m)
    assert d["area"] == 2 * s * s
    assert rel(d["perimeter"], 6 * s) < tp
    assert d["aspect_ratio"] == pytest.approx(0.5)
    assert abs(d["orientation"]) < 1e-9  # major axis along x
    lm = np.zeros((2 * s + 6, 2 * s + 6), bool)
    lm[3 : 3 + 2 * s, 3 : 3 + s] = True
    lm[3 : 3 + s, 3 : 3 + 2 * s] = True
    assert abs(one(lm)["convexity"] - 6 / 7) < tc


def test_rotated_ellipse_orientation():
    y, x = np.mgrid[-30:31, -30:31].astype(float)
    th = np.deg2rad(30)
    u = x * np.cos(th) + y * np.sin(th)
    v = -x * np.sin(th) + y * np.cos(th)
    d = one((u / 20) ** 2 + (v / 8) ** 2 <= 1)
    ang = d["orientation"]
    assert min(abs(ang - th), abs(ang - th + np.pi), abs(ang - th - np.pi)) < 0.01
    assert abs(d["aspect_ratio"] - 0.4) < 0.01


def test_against_regionprops_2d(snow_segmentation):
    lab = snow_segmentation.labels[50]
    from skimage.segmentation import relabel_sequential

    lab = relabel_sequential(lab)[0]
    t = describe(lab)
    props = {p.label: p for p in regionprops(lab)}
    big = t["n_voxels"] > 100
    assert big.sum() > 10
    for i in np.flatnonzero(big):
        p = props[t["label"][i]]
        assert t["area"][i] == p.area
        assert rel(t["perimeter"][i], p.perimeter) < 0.1
        assert rel(t["length_major"][i], p.axis_major_length) < 0.05


def test_small_and_thin_grains_are_finite():
    plate = np.zeros((5, 20, 20), bool)
    plate[2, 4:16, 4:16] = True  # one voxel thick
    tiny = np.zeros((6, 6, 6), bool)
    tiny[2:4, 2:4, 2:4] = True  # 8 voxels
    for m in (plate, tiny):
        d = one(m)
        for k, v in d.items():
            assert np.isfinite(v), k
        assert 0 < d["sphericity"] <= 1.2 and 0 < d["convexity"] <= 1


def test_labels_validation():
    from grainforge.errors import InputError

    with pytest.raises(InputError, match="integer"):
        describe(np.zeros((4, 4, 4), float))
    with pytest.raises(InputError, match="2D or 3D"):
        describe(np.zeros(5, int))


def test_table_csv_roundtrip(tmp_path, snow_sample):
    t = snow_sample.table
    path = t.to_csv(tmp_path / "g.csv")
    back = GrainTable.from_csv(path)
    assert back.names == t.names and len(back) == len(t)
    for k in t.names:
        np.testing.assert_array_equal(back[k], t[k])
    assert back["border"].dtype == bool and back["label"].dtype == np.int64


def test_taubin_counts_from_one_run_equal_separate_runs():
    """The descriptors try 50, then 20, then 5 Taubin iterations; one run gives all three exactly."""
    from grainforge.mesh import signed_volume, taubin, voxel_surface

    from shapes import ellipsoid

    v, f = voxel_surface(ellipsoid(9, 6, 4), (1.0, 1.0, 1.0))
    together = taubin(v, f, iterations=(50, 20, 5))
    for got, n in zip(together, (50, 20, 5)):
        assert np.array_equal(got, taubin(v, f, iterations=n))
    assert not np.array_equal(together[0], together[1])
    # the grain's surface is the most smoothed of them whose volume stays within 3 % of the raw one's
    from grainforge.descriptors import grain_mesh

    smooth, _ = grain_mesh(ellipsoid(9, 6, 4), (1.0, 1.0, 1.0))
    drift = [abs(signed_volume(t, f) / signed_volume(v, f) - 1) for t in together]
    first_ok = next(i for i, d in enumerate(drift) if d < 0.03)
    assert np.array_equal(smooth, together[first_ok])


def test_compiled_taubin_takes_the_sparse_steps_bit_for_bit():
    """mesh.taubin's compiled loop against the sparse-matrix form of the same iterations (v += lamb (W v - v),
    v -= nu (W v - v)), on a voxel surface: the same vertices, bit for bit."""
    from grainforge.mesh import taubin, umbrella, voxel_surface

    from shapes import ellipsoid

    v, f = voxel_surface(ellipsoid(9, 6, 4) | np.roll(ellipsoid(9, 6, 4), 5, axis=0), (1.0, 0.8, 1.2))
    w = umbrella(len(v), f)
    ref = np.array(v, float)
    for _ in range(30):
        ref += 0.5 * (w @ ref - ref)
        ref -= 0.53 * (w @ ref - ref)
    got = taubin(v, f, lamb=0.5, nu=0.53, iterations=30)
    assert np.array_equal(got, ref) and not np.array_equal(got, v)
