import numpy as np
import pytest
from scipy import ndimage as ndi
from skimage.filters import threshold_otsu

from grainforge.errors import InputError
from grainforge.segment import binarize, border_flags, clean, segment

from shapes import ball


def test_snow_defaults_meet_the_targets(snow, snow_segmentation):
    seg = snow_segmentation
    med = ndi.median_filter(snow.data, size=3)
    otsu_fraction = float(np.mean(med > threshold_otsu(med)))
    assert abs(seg.solid_fraction - otsu_fraction) < 0.03
    assert 250 <= seg.n_grains <= 450
    sizes = np.bincount(seg.labels.ravel())[1:]
    assert sizes.size == seg.n_grains and sizes.min() >= 32  # no grain below the speck size
    assert seg.labels.max() == seg.n_grains  # sequential labels
    assert seg.threshold == pytest.approx(threshold_otsu(med))


def test_border_flags_match_a_brute_force_check(snow_segmentation):
    lab = snow_segmentation.labels
    faces = np.concatenate(
        [
            lab[0].ravel(),
            lab[-1].ravel(),
            lab[:, 0].ravel(),
            lab[:, -1].ravel(),
            lab[:, :, 0].ravel(),
            lab[:, :, -1].ravel(),
        ]
    )
    expected = np.zeros(lab.max() + 1, bool)
    expected[faces] = True
    assert np.array_equal(snow_segmentation.border, expected[1:])
    assert 0 < snow_segmentation.border.sum() < snow_segmentation.n_grains


@pytest.mark.slow  # 8 s
def test_h_trades_over_against_under_segmentation(snow):
    counts = [segment(snow, h=h).n_grains for h in (0.3, 0.5, 1.0, 2.0)]
    assert counts == sorted(counts, reverse=True) and counts[0] > counts[-1] * 1.5


def _two_touching_balls(r=8, gap=0.8):
    b = ball(r)
    n = b.shape[0]
    img = np.zeros((n, n, int(n + 2 * r * gap)), bool)
    img[:, :, :n] |= b
    img[:, :, -n:] |= b
    return img


def test_two_touching_balls_are_split_and_one_is_one():
    seg = segment(_two_touching_balls())
    assert seg.n_grains == 2
    sizes = np.bincount(seg.labels.ravel())[1:]
    assert abs(sizes[0] - sizes[1]) < 0.05 * sizes.mean()  # split at the neck, not off-centre
    assert segment(np.pad(ball(8), 2)).n_grains == 1


def test_grey_input_with_noise_and_invert():
    rng = np.random.default_rng(1)
    truth = _two_touching_balls()
    grey = np.where(truth, 1000.0, 3000.0) + rng.normal(0, 150, truth.shape)  # dark grains
    seg = segment(grey, invert=True)
    assert seg.n_grains == 2
    assert np.mean(seg.binary == truth) > 0.99


def test_binary_input_is_used_as_is():
    b = np.pad(ball(6), 3)
    out, t = binarize(b.astype(np.uint8))
    assert t is None and np.array_equal(out, b)


def test_fill_pores_and_drop_specks():
    b = np.pad(ball(8), 4)
    c = np.array(b.shape) // 2
    b[tuple(c)] = False  # an enclosed pore
    b[1, 1, 1] = True  # a speck
    out = clean(b, min_size=32)
    assert out[tuple(c)] and not out[1, 1, 1]
    assert not clean(b, fill_pores=False)[tuple(c)]


def test_small_watershed_regions_are_merged_not_kept():
    seg = segment(_two_touching_balls(r=6), min_size=200)
    sizes = np.bincount(seg.labels.ravel())[1:]
    assert sizes.min() >= 200


def test_two_dimensional_slice(snow):
    seg = segment(snow.data[50], spacing=0.1)
    assert seg.labels.ndim == 2 and 20 < seg.n_grains < 150
    assert seg.spacing == (0.1, 0.1)


def test_border_flags_2d():
    lab = np.zeros((6, 6), int)
    lab[0, 2] = 1
    lab[3, 3] = 2
    lab[2, 5] = 3
    assert border_flags(lab).tolist() == [True, False, True]


def test_empty_image_is_an_error():
    with pytest.raises(InputError, match="empty: no solid voxel"):
        segment(np.zeros((10, 10, 10), np.uint8))


def test_full_image_is_an_error():
    with pytest.raises(InputError, match="full: every voxel is solid"):
        segment(np.ones((10, 10, 10), np.uint8))


def test_constant_grey_image_is_an_error():
    with pytest.raises(InputError, match="single grey value"):
        segment(np.full((10, 10, 10), 500, np.uint16))


def test_only_specks_is_an_error():
    img = np.zeros((10, 10, 10), np.uint8)
    img[5, 5, 5] = 1
    with pytest.raises(InputError, match="no grain of at least min_size"):
        segment(img)


def test_bad_parameters():
    img = np.pad(ball(5), 2)
    with pytest.raises(InputError, match="threshold must be one of auto, otsu, mixture"):
        segment(img.astype(float) * 7 + 1, threshold="mean")
    with pytest.raises(InputError, match="h must be finite and positive"):
        segment(img, h=0)
    with pytest.raises(InputError, match="spacing"):
        segment(img, spacing=-1)


def test_blockwise_split_matches_the_whole_image_split(snow_segmentation):
    """Large images are split block by block (bounded memory); the grains are the same."""
    from grainforge.segment import split_grains

    b = snow_segmentation.binary
    whole = split_grains(b, block=0)
    blocks = split_grains(b, block=40)  # 3 x 3 x 3 blocks, grains crossing every block face
    assert blocks.max() == whole.max()
    m = whole > 0
    assert np.array_equal(m, blocks > 0)
    pairs, counts = np.unique(np.stack([whole[m], blocks[m]]), axis=1, return_counts=True)
    best = np.zeros(int(whole.max()) + 1)
    np.maximum.at(best, pairs[0], counts)
    assert best.sum() / m.sum() > 0.999  # each grain's voxels in one block-split grain
    # measured: 99.995 % on the snow scan mirrored to 200^3 (2198 grains both ways)


def test_merging_small_regions_keeps_the_smallest_first_rule():
    from grainforge.split import _merge_small

    lab = np.zeros((1, 1, 12), np.int32)
    lab[0, 0, :] = [1, 1, 1, 1, 1, 2, 3, 3, 4, 4, 4, 4]  # 2 (one voxel) joins 1 or 3: 3 shares as many faces
    out = _merge_small(lab.copy(), 3)
    sizes = np.bincount(out.ravel())
    assert (sizes[sizes > 0] >= 3).all()
    assert out[0, 0, 0] == 1 and out[0, 0, -1] == 4
    iso = np.zeros((3, 3, 3), np.int32)
    iso[1, 1, 1] = 5  # isolated and small: dropped
    assert _merge_small(iso, 2).max() == 0


@pytest.mark.slow  # 13 s
def test_h_maxima_is_skimages_voxel_for_voxel(snow_segmentation):
    """grainforge's flood h-maxima against skimage's reconstruction: the snow scan's smoothed distance
    transform (the real use), and images made of exact ties and plateaus, 2D and 3D, where rounding
    decides (integers, large values, h equal to a step)."""
    from skimage.morphology import h_maxima as sk_h_maxima

    from grainforge.segment import h_maxima

    edt = ndi.gaussian_filter(ndi.distance_transform_edt(snow_segmentation.binary), 1.0)
    # and with wide empty space around it, as outside a pack's cylinder: one large plateau of zeros
    empty = ndi.gaussian_filter(ndi.distance_transform_edt(np.pad(snow_segmentation.binary[:50], 30)), 1.0)
    assert np.array_equal(h_maxima(empty, 0.5), sk_h_maxima(empty, 0.5))
    for h in (0.5, 1.0, 3.0):
        ours = h_maxima(edt, h)
        assert ours.dtype == np.uint8
        assert np.array_equal(ours, sk_h_maxima(edt, h)), h
    assert h_maxima(edt, 0.5).sum() > 100  # the scan's grains seed: not an empty agreement
    rng = np.random.default_rng(3)
    for trial in range(120):
        shape = tuple(rng.integers(1, 12, rng.choice([2, 3])))
        kind = trial % 3
        if kind == 0:
            f = rng.integers(0, 5, shape).astype(float)  # plateaus, ties at exactly h
        elif kind == 1:
            f = np.round(ndi.gaussian_filter(rng.random(shape) * 10, 1.0), 1) * 1e6
        else:
            f = rng.random(shape)
        for h in (1.0, 2.0, 0.25):
            h = h * 1e6 if kind == 1 else h
            if h > np.ptp(f):
                assert not h_maxima(f, h).any()
                continue
            assert np.array_equal(h_maxima(f, h), sk_h_maxima(f, h)), (trial, shape, h)
    with pytest.raises(InputError, match="h = 0"):
        h_maxima(edt, 0)
