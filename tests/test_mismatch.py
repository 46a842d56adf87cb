"""Mismatch (the refinement issue, part 1): the error map and the defective grains with their reasons."""

import numpy as np
import pytest
import tifffile

from grainforge.generate import cylinder_mask, generate
from grainforge.mismatch import find_defects, shape_threshold, waist_depth, waist_threshold
from grainforge.scene import run

from shapes import ellipsoid
from test_scene import npy_scene


def ball(r, shape=None, centre=None):
    n = shape or (2 * r + 3,) * 3
    c = np.asarray(centre if centre is not None else [(s - 1) / 2 for s in n])
    z, y, x = np.indices(n)
    return (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r * r


def test_waist_depth_tells_a_dumbbell_from_convex_grains():
    assert waist_depth(ball(6)) == 0.0
    assert waist_depth(np.ones((8, 8, 8), bool)) == 0.0  # a cube's plateau of maxima is one peak
    assert waist_depth(ellipsoid(12.0, 4.0, 4.0)) < 0.1  # one ridge, highest at the centre
    # two balls of radius 6 that just touch: in voxels their contact is a disc of radius sqrt(6^2 - 5.5^2) = 2.4,
    # so the neck's inscribed radius is about 3 of the lobes' 6 and the waist depth about 0.5
    two = ball(6, (15, 15, 27), (7, 7, 6.5)) | ball(6, (15, 15, 27), (7, 7, 18.5))
    assert 0.4 < waist_depth(two) < 0.7
    neck = ball(6, (15, 15, 23), (7, 7, 6)) | ball(6, (15, 15, 23), (7, 7, 16))  # overlapping: a neck
    assert 0.1 < waist_depth(neck) < waist_depth(two)
    assert waist_depth(np.zeros((4, 4, 4), bool)) == 0.0


@pytest.fixture(scope="module")
def pack(snow_sample):
    return generate(snow_sample, cylinder_mask((60, 80, 80)), rng=2)


def test_calibration_on_the_scan_itself(snow_sample):
    """Thresholds are quantiles of the scan's own grains: at 5 %, about 5 % of the real grains fail each."""
    from scipy import ndimage as ndi

    t = shape_threshold(snow_sample, 0.05)
    assert shape_threshold(snow_sample, 0.2) > t
    w = waist_threshold(snow_sample, 0.05)
    labs = np.asarray(snow_sample.table["label"])[snow_sample.distribution_rows]
    objs = ndi.find_objects(snow_sample.labels)
    depth = np.array([waist_depth(snow_sample.labels[objs[lab - 1]] == lab) for lab in labs])
    assert 0.02 <= np.mean(depth > w) <= 0.06
    with pytest.raises(Exception, match="quantile"):
        shape_threshold(snow_sample, 1.5)


def test_defects_of_a_generated_pack(snow_sample, pack):
    d = find_defects(snow_sample, pack)
    n = pack.n_grains
    assert len(d.labels) == n and set(d.labels) == set(range(1, n + 1))
    s = d.summary()
    assert s["grains"] == n and 0 < s["defective"] < 0.6
    assert s["shape"] + s["fused"] + s["fragment"] >= s["defective_count"]
    small = np.bincount(pack.labels.ravel())[1:] < snow_sample.values("volume")[0]
    assert np.array_equal(d.fragment, small[d.labels - 1])
    assert not (d.fragment & d.shape).any()
    for i in np.flatnonzero(d.defective)[:5]:
        assert d.reasons(i)
    assert np.array_equal(d.seam, pack.seam_cut[d.labels - 1]) and np.array_equal(d.wall, pack.wall_cut[d.labels - 1])
    m = d.error_map
    assert m.shape == pack.labels.shape and m.dtype == np.float32
    assert m.min() >= 0 and m.max() == pytest.approx(1.0) and not m[~pack.mask].any()
    assert np.array_equal(m > 0, ((pack.seam > 0) | (pack.disagreement > 0)) & pack.mask)


def test_a_needle_and_two_fused_grains_are_flagged(snow_sample, pack):
    """Paste a needle (aspect 10) and two touching balls into the pack: both must come out defective."""
    from dataclasses import replace

    lab = pack.labels.copy()
    lab[25:35, 30:60, 38:41] = 0
    needle = np.zeros_like(lab, bool)
    needle[29:32, 30:60, 38:41] = True  # 3 x 30 x 3 voxels
    lab[needle] = lab.max() + 1
    two = np.zeros_like(lab, bool)
    two[10:25, 30:45, 14:41] = ball(6, (15, 15, 27), (7, 7, 6.5)) | ball(6, (15, 15, 27), (7, 7, 18.5))
    lab[10:25, 30:45, 14:41][two[10:25, 30:45, 14:41]] = 0
    lab[two] = lab.max() + 1
    from skimage.segmentation import relabel_sequential

    lab = relabel_sequential(lab)[0]
    n = int(lab.max())
    extra = np.zeros(n, bool)
    p2 = replace(pack, labels=lab, seam_cut=extra, wall_cut=extra.copy())
    d = find_defects(snow_sample, p2)
    i_needle = int(np.flatnonzero(d.labels == lab[30, 45, 39])[0])
    i_two = int(np.flatnonzero(d.labels == lab[17, 37, 20])[0])
    assert d.shape[i_needle]
    assert d.fused[i_two]


def test_mismatch_scene_writes_the_map_and_the_table(tmp_path, small_snow_npy):
    extra = '[generate]\nshape = [40, 50, 50]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
    summary = run(npy_scene(tmp_path, small_snow_npy, ["defects", "error_map"], extra))
    assert summary["plan"] == ["input", "segment", "generate", "mismatch"]
    m = summary["mismatch"]
    assert m["grains"] > 0 and 0 <= m["defective"] <= 1 and m["seconds"] > 0
    rows = (tmp_path / "out" / "defects.csv").read_text().splitlines()
    assert rows[0] == "label,logpdf,waist,defective,reasons,seam,wall" and len(rows) == m["grains"] + 1
    emap = tifffile.imread(tmp_path / "out" / "error_map.tif")
    assert emap.shape == (40, 50, 50) and emap.dtype == np.float32 and emap.max() <= 1.0


def test_mismatch_stage_takes_the_generate_stages_table(tmp_path, small_snow_npy):
    """The generate stage saves the grains' table with the pack; the mismatch stage judges with it instead of
    measuring the grains again, and judges them as a fresh measurement would."""
    from dataclasses import replace

    from grainforge.descriptors import describe
    from grainforge.generate import Pack
    from grainforge.mismatch import Defects
    from grainforge.sample import Sample

    extra = '[generate]\nshape = [40, 50, 50]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
    run(npy_scene(tmp_path, small_snow_npy, ["defects"], extra))
    cache = tmp_path / "out" / ".cache"
    pack = Pack.load(next(cache.glob("generate-*/pack.npz")))
    sample = Sample.load(next(cache.glob("segment-*/sample.npz")))
    staged = Defects.load(next(cache.glob("mismatch-*/defects.npz")))
    fresh_table = describe(pack.labels, spacing=pack.spacing)
    assert pack.table is not None and pack.table.names == fresh_table.names
    for name in fresh_table.names:
        assert np.array_equal(pack.table[name], fresh_table[name]), name
    fresh = find_defects(sample, replace(pack, table=None))
    assert np.array_equal(staged.labels, fresh.labels) and np.array_equal(staged.defective, fresh.defective)
    assert np.allclose(staged.logpdf, fresh.logpdf) and staged.ks == fresh.ks


def test_waist_sweep_is_the_level_by_level_definition(snow_segmentation):
    """The union-find sweep (grainforge.kernels.waist_sweep) against labelling {dt > t} at every distinct
    distance value: the same depth, level, lobes and component ids on every grain of the scan and on random
    blobs in 2D and 3D (many with several lobes, ties between levels)."""
    from scipy import ndimage as ndi

    from grainforge.mismatch import _deepest_waist, _deepest_waist_by_levels, lobes

    labels = snow_segmentation.labels
    masks = [labels[sl] == i + 1 for i, sl in enumerate(ndi.find_objects(labels)) if sl is not None]
    rng = np.random.default_rng(1)
    for _ in range(80):
        shape = tuple(rng.integers(2, 15, rng.choice([2, 3])))
        masks.append(ndi.binary_opening(rng.random(shape) < 0.7) | (rng.random(shape) < 0.05))
    with_waist = 0
    for m in masks:
        fast, slow = _deepest_waist(m), _deepest_waist_by_levels(m)
        assert fast[0] == slow[0] == waist_depth(m)
        assert fast[1] == slow[1] and fast[3] == slow[3]
        if slow[2] is not None:
            with_waist += 1
            assert np.array_equal(fast[2], slow[2])
    assert with_waist > 100  # most grains have a second maximum somewhere: the comparison is not vacuous
    two = np.zeros((9, 21, 9), bool)
    two[:, :10] = ndi.distance_transform_edt(np.ones((9, 10, 9))) > 0  # two boxes joined by a thin neck
    two[4, 9:12, 4] = True
    two[:, 11:] = True
    assert set(np.unique(lobes(two))) == {0, 1, 2}
