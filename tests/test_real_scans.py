"""Scans that look like lab CT of grains in a tube (`phantoms.tube_scan`: a wall ring of its own grey level,
a dark gap in it, background, a radial intensity trend, blur, noise, partial volume, grains touching over a
face), with their true labels: the defaults must find the tube's inside, remove the trend, and split long
grains that touch along their sides."""

import numpy as np
import pytest
from phantoms import match_scores, tube_scan
from scipy import ndimage as ndi

from grainforge.errors import InputError
from grainforge.generate import cylinder_mask
from grainforge.grey import Mixture, fit_trend, mixture, thresholds
from grainforge.region import find_region
from grainforge.segment import segment


@pytest.fixture(scope="module")
def long_2d():
    return tube_scan(ndim=2, aspect=3.0, size=320, semi=4)


@pytest.fixture(scope="module")
def long_3d():
    return tube_scan(ndim=3, aspect=3.0, size=96, height=40, semi=3.5)


# ---------------------------------------------------------------------------------------------- the wall
@pytest.mark.parametrize("wall_grey", ["between", "bright", "dark"])
def test_the_region_is_the_inside_of_the_walls_inner_edge(wall_grey):
    ph = tube_scan(ndim=2, aspect=2.0, size=240, semi=4, wall_grey=wall_grey, wall=7.0, seed=3)
    reg = find_region(ph.image)
    assert reg.kind == "cylinder", reg.how
    assert np.hypot(*np.subtract(reg.params["centre"], ph.centre)) < 1.0
    assert abs(reg.params["radius"] - ph.radius) <= 2.0, reg.how
    assert "wall" in reg.params and "container wall" in reg.how
    assert abs(reg.params["wall"][1] - (ph.radius + 7.0)) <= 2.5


def test_a_thick_wall_in_3d_and_grains_touching_it_are_cut(long_3d):
    seg = segment(long_3d.image, region="auto")
    reg = seg.region
    assert reg.kind == "cylinder" and abs(reg.params["radius"] - long_3d.radius) <= 2.0, reg.how
    # nothing of the wall is solid, and every grain within reach of the region's outside is flagged cut
    assert not seg.binary[~reg.mask].any()
    near = ndi.binary_dilation(~reg.mask, iterations=2)
    touching = np.unique(seg.labels[near & (seg.labels > 0)])
    assert touching.size > 5 and seg.border[touching - 1].all()


def test_without_a_wall_the_field_of_view_is_still_found():
    ph = tube_scan(ndim=2, aspect=1.0, size=200, semi=4, wall=0.0, seed=5)
    reg = find_region(ph.image)
    # without a wall the edge is where the grains stop, a voxel or two inside the pore that meets the background
    assert reg.kind == "cylinder" and abs(reg.params["radius"] - ph.radius) <= 3.0, reg.how
    assert "container wall" not in reg.how


# ---------------------------------------------------------------------------------------------- the trend
@pytest.mark.parametrize("trend", [0.2, -0.15])
def test_a_radial_trend_is_measured_and_removed(trend):
    ph = tube_scan(ndim=2, aspect=2.0, size=280, semi=4, trend=trend, seed=1)
    seg = segment(ph.image, region="auto", min_size=8)
    assert seg.trend.applied
    assert seg.trend.rim == pytest.approx(-trend, abs=0.04)
    assert abs(seg.solid_fraction - ph.solid_fraction) <= 0.02
    # without the correction more of the rim's voxels take the wrong phase
    raw = segment(ph.image, region="auto", min_size=8, flatten="none")
    yy, xx = np.indices(ph.image.shape)
    rim = (np.hypot(yy - ph.centre[0], xx - ph.centre[1]) > 0.8 * ph.radius) & seg.mask & raw.mask
    truth = ph.labels > 0
    wrong = [np.count_nonzero((s.binary != truth) & rim) for s in (seg, raw)]
    assert wrong[0] < wrong[1], wrong


def test_a_trend_too_small_to_matter_is_left_and_said(snow):
    seg = segment(snow.data)
    assert not seg.trend.applied and 0 < seg.trend.share < 0.1


@pytest.mark.slow  # 10 s; radial trends (2D) stay in the default run
def test_an_axial_gradient_in_3d_is_removed(long_3d):
    ph = tube_scan(ndim=3, aspect=1.5, size=96, height=40, semi=3.5, trend=0.0, axial=0.25, seed=2)
    t = fit_trend(ph.image, ph.inside, phases=2, centre=ph.centre, radius=ph.radius)
    assert t.applied and t.amplitude == pytest.approx(0.25, abs=0.05)
    seg = segment(ph.image, region="auto")
    assert abs(seg.solid_fraction - ph.solid_fraction) <= 0.02


# ---------------------------------------------------------------------------------------------- long grains
@pytest.mark.parametrize("aspect,share", [(1.0, 0.9), (2.0, 0.9), (3.0, 0.9), (4.0, 0.8)])
def test_touching_grains_are_found_one_to_one(aspect, share):
    ph = tube_scan(ndim=2, aspect=aspect, size=320, semi=4, seed=0)
    seg = segment(ph.image, region="auto", min_size=8)
    m = match_scores(seg.labels, ph.labels, ph.inside)
    assert m["matched"] >= share, m
    assert abs(seg.solid_fraction - ph.solid_fraction) <= 0.02


def test_the_distance_split_alone_merges_long_grains_side_by_side(long_2d):
    """The failure the contact split exists for: the same scan, the same h and sigma, seeds from the
    distance transform alone."""
    seg = segment(long_2d.image, region="auto", min_size=8)
    old = segment(long_2d.image, region="auto", min_size=8, split_by="distance")
    got, was = (match_scores(s.labels, long_2d.labels, long_2d.inside) for s in (seg, old))
    assert got["matched"] >= 0.9 and was["matched"] < 0.8 and was["merged"] > 3 * max(got["merged"], 1)


def test_long_grains_in_3d(long_3d):
    seg = segment(long_3d.image, region="auto")
    m = match_scores(seg.labels, long_3d.labels, long_3d.inside)
    assert m["matched"] >= 0.9, m
    assert abs(seg.solid_fraction - long_3d.solid_fraction) <= 0.02


def test_h_and_sigma_follow_the_grain_size(snow):
    seg = segment(snow.data)
    assert seg.split["h"] == pytest.approx(0.5, abs=0.05) and seg.split["sigma"] == pytest.approx(1.0, abs=0.1)
    # at twice its voxel size (grains some 7 voxels across) the median filter is left out
    coarse = segment(ndi.zoom(snow.data.astype(np.float32), 0.5, order=1), min_size=4)
    assert coarse.denoise == 0 and seg.denoise == 3
    assert abs(coarse.n_grains / seg.n_grains - 1) <= 0.10


@pytest.mark.slow  # 35 s: a 200^3 segmentation
def test_the_snow_at_half_its_voxel_size_gives_its_grains(snow):
    seg = segment(snow.data)
    fine = ndi.zoom(snow.data.astype(np.float32), 2, order=1)
    big = segment(fine, min_size=256)
    assert big.split["half_width"] == pytest.approx(2 * seg.split["half_width"], rel=0.15)
    assert abs(big.n_grains / seg.n_grains - 1) <= 0.10


# ---------------------------------------------------------------------------------------------- phases
def _three_phases(seed=0):
    """A broad pore peak (8000, 40 % of the voxels), mortar (21000) and aggregate (25000) overlapping into one
    peak beside it: multi-level Otsu puts a threshold on the pores' flank and none between the other two."""
    rng = np.random.default_rng(seed)
    kind = rng.choice(3, size=200_000, p=[0.40, 0.35, 0.25])
    g = np.array([8000.0, 21000.0, 25000.0])[kind] + np.array([4000.0, 1800.0, 1800.0])[kind] * rng.standard_normal(
        kind.size
    )
    return g, kind


def test_a_mixture_separates_overlapping_phases_where_otsu_does_not(snow):
    g, kind = _three_phases()
    mix = mixture(g, 3)
    assert mix.mean == pytest.approx([8000, 21000, 25000], rel=0.05)
    auto = thresholds(g, phases=3)
    otsu = thresholds(g, threshold="otsu", phases=3)

    def error(ts):  # the share of voxels given the wrong phase
        return float(np.mean(np.digitize(g, ts, right=True) != kind))

    assert error(otsu) > 0.4 and error(auto) < 0.12
    # where the peaks are separate (the snow), auto is Otsu's threshold
    med = ndi.median_filter(snow.data, 3)
    assert thresholds(med) == thresholds(med, threshold="otsu")


def test_phases_that_cannot_be_told_apart_are_an_error_that_says_what_to_give():
    rng = np.random.default_rng(1)
    g = 20000 + 2000 * rng.standard_normal(100_000)  # one peak, asked for three phases
    with pytest.raises(InputError, match=r"do not show 3 phases.*give \[segment\] threshold"):
        thresholds(g, phases=3)


def test_crossings_lie_between_the_means():
    mix = Mixture(np.array([0.3, 0.7]), np.array([10.0, 20.0]), np.array([2.0, 2.0]))
    (c,) = mix.crossings()
    assert 10 < c < 15  # the heavier phase takes the middle


# ---------------------------------------------------------------------------------------------- generation
def test_a_2d_cylinder_is_a_disk():
    disk = cylinder_mask((40, 50))
    assert disk.shape == (40, 50) and disk[20, 25] and not disk[0, 0]
    assert disk.sum() == pytest.approx(np.pi * 20**2, rel=0.05)
    with pytest.raises(InputError, match="2D one"):
        cylinder_mask((4, 4, 4, 4))


def test_a_core_whose_aggregate_and_mortar_cannot_be_told_apart_stops_loudly():
    """Aggregates (25000) in a mortar (21000) with pores, noise 0.15 of the contrast: the defaults do not read
    it, and the run stops saying what was found and what to set, never a pack of one grain in silence."""
    from grainforge.segment import check_granular

    ph = tube_scan(ndim=2, aspect=1.5, size=320, semi=5, matrix=21000.0, grain_grey=25000.0, noise=0.15, fill=0.3)
    seg = segment(ph.image, region="auto", phases=3, grain_phase=2, min_size=8)
    with pytest.raises(InputError, match=r"does not look like a granular sample.*threshold"):
        check_granular(seg)
