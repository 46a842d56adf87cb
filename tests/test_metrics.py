"""Metrics against analytic values on simple images."""

import numpy as np
import pytest

from grainforge import metrics
from grainforge.errors import InputError


def stripes(period=10, width=4, shape=(6, 8, 200)):
    """Solid slabs of ``width`` voxels every ``period`` voxels along x."""
    x = np.arange(shape[2])
    return np.broadcast_to((x % period) < width, shape).copy()


def test_porosity_with_and_without_mask():
    img = stripes()
    assert metrics.porosity(img) == pytest.approx(0.6)
    mask = np.zeros(img.shape, bool)
    mask[..., :4] = True  # only the first slab
    assert metrics.porosity(img, mask) == 0.0
    with pytest.raises(InputError, match="no true voxel"):
        metrics.porosity(img, np.zeros(img.shape, bool))


def test_s2_of_stripes_is_the_triangle():
    p, w = 10, 4
    s2 = metrics.two_point(stripes(p, w), axis=2, max_lag=2 * p)
    # exact for a periodic slab pattern (edge effects only in the normalisation by valid pairs)
    expected = [max(w - min(r % p, p - r % p), 0) / p for r in range(2 * p + 1)]
    np.testing.assert_allclose(s2, expected, atol=0.005)
    across = metrics.two_point(stripes(p, w), axis=1, max_lag=5)  # constant along y
    np.testing.assert_allclose(across, w / p, atol=1e-12)


def test_s2_of_a_random_image():
    rng = np.random.default_rng(0)
    phi = 0.3
    img = rng.random((60, 60, 60)) < phi
    s2 = metrics.two_point(img, axis=0, max_lag=10)
    assert s2[0] == pytest.approx(img.mean())
    np.testing.assert_allclose(s2[1:], phi**2, atol=0.004)  # independent voxels


def test_s2_with_a_mask_counts_only_inside_pairs():
    img = stripes(10, 4, (4, 4, 100))
    mask = np.zeros(img.shape, bool)
    mask[..., :50] = True
    outside = img.copy()
    outside[..., 50:] = True  # anything outside the mask must not matter
    np.testing.assert_allclose(
        metrics.two_point(img, axis=2, max_lag=12, mask=mask), metrics.two_point(outside, axis=2, max_lag=12, mask=mask)
    )


def test_chords_of_stripes():
    img = stripes(10, 4, (3, 3, 100))
    solid = metrics.chord_lengths(img, axis=2, phase=True)
    void = metrics.chord_lengths(img, axis=2, phase=False)
    assert set(solid.tolist()) == {4}  # every slab; the first touches the edge and is left out
    assert len(solid) == 9 * 9
    assert set(void.tolist()) == {6}
    assert len(void) == 9 * 9  # the last void run touches the edge
    assert metrics.chord_lengths(img, axis=0).size == 0  # every run along z touches both edges


def test_chords_of_random_image_are_geometric():
    rng = np.random.default_rng(1)
    phi = 0.6
    img = rng.random((40, 40, 400)) < phi
    c = metrics.chord_lengths(img, axis=2, phase=True)
    assert c.mean() == pytest.approx(1 / (1 - phi), rel=0.02)  # P(l) = (1 - phi) phi^(l - 1)


def test_lineal_path_of_stripes_and_random():
    p, w = 10, 4
    L = metrics.lineal_path(stripes(p, w, (2, 2, 1000)), axis=2, max_length=6, phase=True)
    np.testing.assert_allclose(L, [max(w - r + 1, 0) / p for r in range(1, 7)], atol=0.002)
    rng = np.random.default_rng(2)
    img = rng.random((30, 30, 300)) < 0.5
    Lv = metrics.lineal_path(img, axis=2, max_length=5, phase=False)
    np.testing.assert_allclose(Lv, 0.5 ** np.arange(1, 6), rtol=0.05)


def test_ks_distance():
    rng = np.random.default_rng(3)
    a = rng.normal(size=2000)
    assert metrics.ks_distance(a, a) == 0.0
    assert metrics.ks_distance(a, rng.normal(size=2000)) < 0.06
    assert metrics.ks_distance(a, a + 1.0) > 0.3
    assert np.isnan(metrics.ks_distance([], a))


def test_ks_pvalue_reads_a_distance_against_the_sample_sizes():
    """The same distance is noise between 100 and 350 values and a real difference between 2000 and 2000:
    under one distribution, samples of 104 and 350 differ by about 0.097 on average (the Kolmogorov
    distribution's mean 0.87 times sqrt(1/n + 1/m))."""
    rng = np.random.default_rng(4)
    d_small = [metrics.ks_test(rng.normal(size=104), rng.normal(size=350)) for _ in range(200)]
    mean_d = np.mean([d for d, _ in d_small])
    assert mean_d == pytest.approx(0.87 * np.sqrt(1 / 104 + 1 / 350), rel=0.1)
    assert np.mean([p < 0.05 for _, p in d_small]) < 0.1  # about 5 % false alarms
    d, p = metrics.ks_test(rng.normal(size=2000), rng.normal(0.3, size=2000))
    assert d > 0.08 and p < 1e-6
    assert metrics.ks_test(np.arange(10.0), np.arange(10.0)) == (0.0, 1.0)


def test_s2_max_abs_error():
    a = stripes(10, 4)
    assert metrics.s2_max_abs_error(a, a, max_lag=10) == 0.0
    b = stripes(10, 5)
    assert metrics.s2_max_abs_error(a, b, max_lag=10) == pytest.approx(0.1, abs=0.01)


def test_ks_between_halves_of_a_uniform_sample_is_small():
    from grainforge.descriptors import GrainTable

    rng = np.random.default_rng(4)
    n = 2000
    t = GrainTable(
        {
            "centroid_z": rng.random(n),
            "centroid_y": rng.random(n),
            "centroid_x": rng.random(n),
            "v": rng.random(n),
            "w": np.arange(n) / n,
        }
    )
    out = metrics.ks_between_halves(t, ["v", "w"])
    assert out["v"] < 0.06  # the same distribution in both halves
    t2 = GrainTable({"centroid_z": np.arange(n) / n, "v": np.arange(n) / n})
    assert metrics.ks_between_halves(t2, ["v"])["v"] == 1.0  # v grows with z: halves apart
