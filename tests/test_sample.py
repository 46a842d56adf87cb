import numpy as np
import pytest
from scipy.stats import ks_2samp

from grainforge.descriptors import GrainTable
from grainforge.errors import InputError
from grainforge.sample import Sample


def test_border_grains_left_out_of_distribution(snow_sample):
    rows = snow_sample.distribution_rows
    assert rows.sum() == snow_sample.n_grains - snow_sample.border_grains
    assert not np.any(snow_sample.table["border"][rows])
    assert np.all(np.diff(snow_sample.values("sphericity")) >= 0)


def test_save_load_roundtrip(tmp_path, snow_sample):
    path = snow_sample.save(tmp_path / "snow_sample")
    assert path.suffix == ".npz" and path.with_suffix(".csv").is_file()
    back = Sample.load(path)
    assert np.array_equal(back.labels, snow_sample.labels)
    assert back.spacing == snow_sample.spacing and back.include_border == snow_sample.include_border
    for k in snow_sample.table.names:
        np.testing.assert_array_equal(back.table[k], snow_sample.table[k])
    assert back.meta["threshold"] == snow_sample.meta["threshold"]
    d1 = back.draw(50, rng=3).matrix(back.shape_names)
    d2 = snow_sample.draw(50, rng=3).matrix(back.shape_names)
    np.testing.assert_array_equal(d1, d2)


def test_load_rejects_other_files(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.arange(3))
    with pytest.raises(InputError, match="other.npz: not a grainforge sample"):
        Sample.load(tmp_path / "other.npz")


def test_draw_is_reproducible_and_in_range(snow_sample):
    a = snow_sample.draw(500, rng=7)
    b = snow_sample.draw(500, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.matrix(a.names), b.matrix(b.names))
    assert np.all(a["volume"] > 0)
    for k in ("sphericity", "elongation", "flatness", "convexity"):
        assert np.all((a[k] > 0) & (a[k] < 1))


def test_draws_match_marginals_and_correlations(snow_sample):
    names = snow_sample.shape_names
    data = snow_sample.table.matrix(names)[snow_sample.distribution_rows]
    draws = snow_sample.draw(4000, rng=1).matrix(names)
    for j, name in enumerate(names):
        assert ks_2samp(draws[:, j], data[:, j]).statistic < 0.12, name
    c_data = np.corrcoef(np.log(data).T)
    c_draw = np.corrcoef(np.log(draws).T)
    strong = np.abs(c_data) > 0.3
    np.fill_diagonal(strong, False)
    assert strong.any()  # the snow grains do have correlated descriptors
    assert np.all(np.sign(c_draw[strong]) == np.sign(c_data[strong]))
    assert np.max(np.abs(c_draw - c_data)) < 0.2


def _synthetic_sample(n=400, seed=0):
    """Grains whose sphericity falls with size: a correlation the conditional draw must follow."""
    rng = np.random.default_rng(seed)
    logv = rng.uniform(np.log(100), np.log(10000), n)
    sph = 0.95 - 0.06 * (logv - np.log(100)) + rng.normal(0, 0.01, n)
    cols = {
        "volume": np.exp(logv),
        "sphericity": sph,
        "elongation": rng.uniform(0.5, 0.9, n),
        "flatness": rng.uniform(0.5, 0.9, n),
        "convexity": rng.uniform(0.8, 0.95, n),
        "border": np.zeros(n, bool),
    }
    return Sample(labels=np.zeros((4, 4, 4), np.int32), spacing=(1.0, 1.0, 1.0), table=GrainTable(cols))


def test_conditional_draw_follows_size():
    s = _synthetic_sample()
    for v in (200.0, 1000.0, 5000.0):
        d = s.draw(400, size=v, rng=2)
        assert np.all(d["volume"] == v)
        expected = 0.95 - 0.06 * (np.log(v) - np.log(100))
        assert abs(np.median(d["sphericity"]) - expected) < 0.02


def test_logpdf_prefers_typical_grains(snow_sample):
    t = snow_sample.table.select(snow_sample.distribution_rows)
    typical = np.median(t.matrix(snow_sample.shape_names), axis=0)
    odd = typical.copy()
    odd[1:] = [0.3, 0.1, 0.1, 0.3]  # a needle-like, non-convex grain of the same size
    lp = snow_sample.logpdf(np.vstack([typical, odd]))
    assert lp[0] > lp[1] + 5


def test_too_few_grains():
    s = _synthetic_sample(n=4)
    with pytest.raises(InputError, match="more than 5 grains"):
        s.draw(3)


def test_bad_size():
    with pytest.raises(InputError, match="size must be finite and positive"):
        _synthetic_sample().draw(2, size=-1.0)
