"""The sample's region, phases, the loud failure on results that cannot be a granular sample, and the
size-dependent generation defaults: on scans made unlike the bundled snow cube (a cylindrical field of
view with a wall, a blank frame, three phases, grains twice the size, 2D)."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage as ndi

from grainforge.errors import InputError
from grainforge.generate import auto_sizes, generate, window_clear
from grainforge.metrics import ks_distance
from grainforge.region import CUT_REACH, find_region, make_region
from grainforge.sample import Sample, from_segmentation
from grainforge.segment import check_granular, problems, segment

from shapes import adjusted_rand_index, cylinder_scan, three_phase_scan


@pytest.fixture(scope="module")
def cyl(snow):
    img, clean, disk = cylinder_scan(snow.data)
    return img, clean, disk


# ---------------------------------------------------------------------------------------------- finding it
@pytest.mark.parametrize("ring", [3.0, 0.0])
@pytest.mark.parametrize("centre,radius", [((61.3, 58.7), 44.0), ((55.0, 64.2), 38.5)])
def test_auto_finds_a_cylindrical_field_of_view_within_a_voxel(snow, ring, centre, radius):
    img, _, _ = cylinder_scan(snow.data, radius=radius, centre=centre, ring=ring)
    reg = find_region(img)
    assert reg.kind == "cylinder", reg.how
    assert np.hypot(*np.subtract(reg.params["centre"], centre)) < 1.0
    assert abs(reg.params["radius"] - radius) < 1.0
    assert ("wall" in reg.params) == bool(ring)
    assert "cylindrical field of view" in reg.how
    if ring:
        assert abs(reg.params["wall"][1] - (radius + ring)) < 1.5


def test_auto_finds_the_cylinder_of_a_2d_slice_with_a_wall(snow):
    img, _, _ = cylinder_scan(snow.data[50], radius=40.0, centre=(60.0, 61.0))
    reg = find_region(img)
    assert reg.kind == "cylinder" and abs(reg.params["radius"] - 40.0) < 1.0


def test_auto_leaves_a_scan_that_is_sample_to_its_edges_whole(snow):
    for image in (snow.data, snow.data[50], snow.data[:, 40]):
        reg = find_region(image)
        assert reg.kind == "all" and reg.mask.all(), reg.how


@pytest.mark.parametrize("ndim", [2, 3])
def test_auto_finds_a_blank_frame(snow, ndim):
    g = snow.data if ndim == 3 else snow.data[50]
    pad = [(3, 4), (7, 5), (6, 9)][-ndim:]
    img = np.pad(g, pad, constant_values=0)
    reg = find_region(img)
    assert reg.kind == "box", reg.how
    assert reg.params["lo"] == [p[0] for p in pad]
    assert reg.params["hi"] == [p[0] + n for p, n in zip(pad, g.shape)]


# ---------------------------------------------------------------------------------------------- segmenting in it
@pytest.mark.slow  # 25 s
def test_cylinder_scan_matches_the_same_grains_without_background(cyl):
    img, clean, disk = cyl
    truth = np.broadcast_to(disk, img.shape)
    ref_seg = segment(clean, region=truth.copy())
    ref = from_segmentation(ref_seg)
    seg = segment(img, region="auto")
    got = from_segmentation(seg)
    assert seg.region.kind == "cylinder"
    assert abs(got.solid_fraction - ref.solid_fraction) <= 0.01
    assert abs(seg.threshold - ref_seg.threshold) < 100
    # the shapes at the reference's threshold: the region is under test here, and a threshold 35 grey values
    # off (0.15 % of the range) moves the KS distance of these 64 whole grains past 0.05 on the clean scan
    # itself (Otsu's threshold follows the region's voxels by some 15)
    shapes = from_segmentation(segment(img, region="auto", threshold=ref_seg.threshold))
    for name in got.shape_names + ("equivalent_diameter",):
        assert ks_distance(ref.values(name), shapes.values(name)) <= 0.05, name
    # every grain within reach of the true boundary is flagged cut; none outside the sample
    near = ndi.binary_dilation(~truth, iterations=CUT_REACH)
    touching = np.unique(seg.labels[near & (seg.labels > 0)])
    assert seg.border[touching - 1].all()
    assert not seg.labels[~truth].any()
    # the whole image as sample: the background counts as pore space and the wall as grain
    whole = segment(img, region="all")
    assert whole.solid_fraction < got.solid_fraction - 0.2


def test_a_blank_frame_cuts_the_grains_at_its_edge(snow):
    g = snow.data[50].copy()
    g[:8], g[-8:], g[:, :8], g[:, -8:] = 0, 0, 0, 0  # a crop with an empty frame: half-disks at its edge
    seg = segment(g, region="auto", min_size=8)
    assert seg.region.kind == "box" and seg.region.params["lo"] == [8, 8]
    inner = np.zeros(g.shape, bool)
    inner[8:-8, 8:-8] = True
    at_edge = np.unique(seg.labels[inner & ~ndi.binary_erosion(inner) & (seg.labels > 0)])
    assert at_edge.size > 5 and seg.border[at_edge - 1].all()
    assert seg.border.sum() >= at_edge.size
    all_seg = segment(g, region="all", min_size=8)
    assert all_seg.border.sum() < at_edge.size  # without the region the frame's grains pass as whole


def test_the_sample_keeps_its_region_and_measures_inside_it(cyl, tmp_path):
    img, _, _ = cyl
    sample = from_segmentation(segment(img, region="auto"))
    inside = sample.region
    assert inside is not None and sample.solid_fraction == pytest.approx(
        np.count_nonzero(sample.labels[inside]) / inside.sum()
    )
    assert sample.meta["region"]["kind"] == "cylinder"
    back = Sample.load(sample.save(tmp_path / "s.npz"))
    assert np.array_equal(back.region, inside) and back.solid_fraction == sample.solid_fraction


# ---------------------------------------------------------------------------------------------- phases
def test_three_phases_find_the_grains_the_matrix_separates(snow_segmentation):
    ref = snow_segmentation
    img = three_phase_scan(ref.binary)
    seg3 = segment(img, phases=3)
    assert len(seg3.threshold) == 2 and seg3.grain_phase == 2
    assert adjusted_rand_index(seg3.labels, ref.labels) >= 0.9
    # as two phases, the pores split from grain and matrix together: not the grains
    seg2 = segment(img)
    assert adjusted_rand_index(seg2.labels, ref.labels) < 0.5


def test_given_thresholds_and_a_middle_grain_phase(snow_segmentation):
    solid = snow_segmentation.binary
    # grains darker than their matrix; pores in the matrix, a matrix film of 3 voxels around the grains
    img = three_phase_scan(solid, grain=24000.0, matrix=32000.0, gap=3)
    seg = segment(img, threshold=[14000, 28000], grain_phase=1)
    assert seg.phases == 3 and adjusted_rand_index(seg.labels, snow_segmentation.labels) >= 0.9


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(phases=1), "phases must be an integer from 2 to 5"),
        (dict(phases=3, grain_phase=3), "grain_phase must be 0"),
        (dict(threshold=[20000, 10000]), "increasing grey values"),
        (dict(threshold=[1e4, float("nan")]), "threshold must be"),
        (dict(invert=True, grain_phase=1), "invert or grain_phase"),
    ],
)
def test_bad_phase_settings_are_named(snow, kw, match):
    with pytest.raises(InputError, match=match):
        segment(snow.data[:20, :20, :20], **kw)


def test_phases_that_leave_no_grain(snow):
    with pytest.raises(InputError, match="grain_phase 1 of 3 phases"):
        segment(snow.data, threshold=[1000, 2000], grain_phase=1)


# ---------------------------------------------------------------------------------------------- region errors
@pytest.mark.parametrize(
    "spec,match",
    [
        ({"cylinder": {"centre": [500, 500], "radius": 10}}, "holds no voxel"),
        ({"cylinder": {"centre": [5, 5]}}, "cylinder must be"),
        ({"box": [[0, 10], [0, 10]]}, "integer pairs"),
        ({"box": [[0, 10], [0, 10], [5, 500]]}, "must lie inside"),
        ({"sphere": 3}, "a table must be"),
        ("nowhere.tif", "not 'all', 'auto' or an existing mask file"),
        (np.ones((5, 5, 5), bool), "the mask must be the scan's shape"),
        (np.zeros((20, 20, 20), bool), "no nonzero voxel"),
    ],
)
def test_bad_regions_are_named(snow, spec, match, tmp_path):
    with pytest.raises(InputError, match=match):
        make_region(spec, snow.data[:20, :20, :20], base=tmp_path)


def test_a_region_that_holds_no_grain(snow):
    g = snow.data.copy()
    g[:, :30, :30] = g.min()  # a corner of pore space
    with pytest.raises(InputError, match=r"no grain of at least min_size.*given as a box.*check \[input\] region"):
        segment(g, region={"box": [[0, 100], [0, 30], [0, 30]]})


def test_a_mask_file_region(snow, tmp_path):
    m = np.zeros(snow.shape, np.uint8)
    m[:, 10:90, 10:90] = 1
    np.save(tmp_path / "m.npy", m)
    reg = make_region("m.npy", snow.data, base=tmp_path)
    assert reg.kind == "mask" and reg.mask.sum() == m.sum()


# ---------------------------------------------------------------------------------------------- loud failure
def _balls(n, r, shape, seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros(shape, np.uint8)
    zz, yy, xx = np.indices(shape)
    for _ in range(n):
        c = [rng.uniform(r + 2, s - r - 2) for s in shape]
        img[(zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2 <= r * r] = 1
    return img


def test_one_grain_filling_the_sample_is_an_error(cyl):
    img, _, disk = cyl
    core = np.where(np.broadcast_to(disk, img.shape), 30000, 5000).astype(np.uint16)  # a solid core, no grains
    core[:, 60:62, 58:60] = 5000  # a pore so the core is not all solid
    seg = segment(core, region="all")
    found = problems(seg)
    assert any("one grain fills" in p or "holds" in p for p in found)
    with pytest.raises(InputError, match=r"does not look like a granular sample.*\[input\] region"):
        check_granular(seg)


def test_a_grain_larger_than_a_quarter_and_too_few_whole_grains():
    img = _balls(6, 5, (60, 60, 60))
    img[5:45, 5:45, 5:45] = 1  # one block of a third of the volume
    seg = segment(img, denoise=0, min_size=8)
    found = problems(seg)
    assert any("more than 25%" in p for p in found) and any("whole" in p for p in found)


def test_a_solid_fraction_near_zero():
    img = _balls(40, 1.6, (120, 120, 120), seed=1)
    seg = segment(img, denoise=0, min_size=4)
    assert seg.solid_fraction < 0.02
    assert any("solid fraction" in p for p in problems(seg))


def test_allow_few_grains_goes_on_with_a_warning(caplog):
    seg = segment(_balls(5, 4, (40, 40, 40)), denoise=0, min_size=8)
    with pytest.raises(InputError, match="only"):
        check_granular(seg)
    assert check_granular(seg, allow_few_grains=True)
    assert "does not look like a granular sample" in caplog.text


def test_the_snow_scan_passes(snow_segmentation):
    assert problems(snow_segmentation) == []


def test_the_cli_stops_a_one_grain_scene_without_a_traceback(tmp_path, cyl):
    img, _, disk = cyl
    core = np.where(np.broadcast_to(disk, img.shape), 30000, 5000).astype(np.uint16)
    np.save(tmp_path / "core.npy", core)
    (tmp_path / "s.toml").write_text(
        'output = "out"\noutputs = ["labels"]\n[input]\npath = "core.npy"\nregion = "all"\n'
    )
    r = subprocess.run(
        [sys.executable, "-m", "grainforge.cli", "run", "-q", str(tmp_path / "s.toml")], capture_output=True, text=True
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "does not look like a granular sample" in r.stderr and "allow_few_grains" in r.stderr
    assert not (tmp_path / "out" / "labels.tif").exists()


@pytest.mark.slow  # 11 s; test_generation_from_a_cylinder_scan runs a cylinder scene
def test_a_scene_with_a_cylinder_region_says_what_it_found(tmp_path, cyl):
    img, _, _ = cyl
    np.save(tmp_path / "cyl.npy", img)
    (tmp_path / "s.toml").write_text('output = "out"\noutputs = ["labels", "figure"]\n[input]\npath = "cyl.npy"\n')
    r = subprocess.run(
        [sys.executable, "-m", "grainforge.cli", "run", "-q", str(tmp_path / "s.toml")], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert "region: a cylindrical field of view" in r.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["sample"]["region"]["kind"] == "cylinder"
    assert abs(summary["sample"]["region"]["radius"] - 44.0) < 1.0


# ---------------------------------------------------------------------------------------------- generation in it
def test_window_clear_against_direct_counting():
    rng = np.random.default_rng(0)
    out = rng.random((13, 11, 9)) > 0.97
    got = window_clear(out, (4, 3, 5))
    want = np.array(
        [[[not out[a : a + 4, b : b + 3, c : c + 5].any() for c in range(5)] for b in range(9)] for a in range(10)]
    )
    assert np.array_equal(got, want)


def test_generation_takes_training_windows_only_inside_the_region(snow_sample):
    # poison the outside of a box region with one solid block: a window taken there would paste it
    region = np.zeros(snow_sample.labels.shape, bool)
    region[:, :, :64] = True
    labels = snow_sample.labels.copy()
    labels[:, :, 64:] = labels.max() + 1
    from dataclasses import replace

    poisoned = replace(snow_sample, labels=labels, region=region)
    pack = generate(poisoned, (48, 48, 48), template=24, overlap=6, rng=2, resimulate=True)
    sizes = np.bincount(pack.labels.ravel())[1:]
    inside_max = np.bincount(snow_sample.labels[region].ravel())[1:].max()
    assert sizes.max() <= 1.5 * inside_max
    assert abs(pack.porosity - float(np.mean(labels[region] == 0))) < 0.1
    with pytest.raises(InputError, match="holds no"):
        generate(poisoned, (80, 80, 80), template=70, overlap=8, rng=2)


def test_generation_from_a_cylinder_scan(cyl):
    img, _, _ = cyl
    sample = from_segmentation(segment(img, region="auto"))
    pack = generate(sample, (40, 60, 60), rng=1)
    assert pack.template == (40, 40, 40) and pack.overlap == (10, 10, 10)  # 4 grain lengths, held to the grid
    assert abs(pack.porosity - (1 - sample.solid_fraction)) < 0.08


# ---------------------------------------------------------------------------------------------- sizes
def test_auto_template_follows_the_grain_size(snow_sample, snow_segmentation):
    # the snow: 4 grain lengths (d90 33 voxels) would be 136; the 100^3 scan holds (t / 2)^3 windows up to 64
    got = auto_sizes(snow_sample)
    assert got["template"] == 64 and got["overlap"] == 16 and not got["capped"]
    assert 30 < got["length90"] < 36 and got["d90"] < got["length90"]
    up = np.repeat(np.repeat(np.repeat(snow_segmentation.labels, 2, 0), 2, 1), 2, 2)
    big = auto_sizes(up)  # twice the voxels: the length doubles, the larger scan allows 128
    assert big["template"] == 128 and big["overlap"] == 32 and not big["capped"]
    assert big["length90"] == pytest.approx(2 * got["length90"], rel=0.05)
    # a small grid: the length rule gives way to it, the diameter rule (1.5 d90, here 32) stands
    assert auto_sizes(snow_sample, grid=(40, 60, 60))["template"] == 40
    assert auto_sizes(snow_sample, grid=(24, 60, 60))["template"] == 32
    flat = auto_sizes(np.repeat(np.repeat(snow_segmentation.labels[50], 2, 0), 2, 1))
    assert flat["template"] >= 48


def test_auto_template_follows_the_grain_length():
    """Long grains get a template of about 4 of their lengths, round grains of the same width a smaller one."""
    from phantoms import tube_scan

    got = {}
    for aspect in (1.0, 3.0):
        ph = tube_scan(ndim=2, aspect=aspect, size=480, semi=4)
        got[aspect] = auto_sizes(ph.labels)
        length = got[aspect]["length90"]
        assert got[aspect]["template"] >= 4 * length and got[aspect]["template"] < 4 * length + 8
    assert got[3.0]["length90"] > 2 * got[1.0]["length90"]
    assert got[3.0]["template"] > 2 * got[1.0]["template"] - 8


def test_a_scan_too_small_for_its_grains_is_said(caplog):
    lab = np.zeros((60, 60, 60), np.int32)
    zz, yy, xx = np.indices(lab.shape)
    for i, c in enumerate(np.ndindex(2, 2, 2), start=1):  # 8 whole balls of radius 14: d90 about 28 voxels
        cz, cy, cx = 15 + 30 * np.asarray(c)
        lab[(zz - cz) ** 2 + (yy - cy) ** 2 + (xx - cx) ** 2 <= 14**2] = i
    got = auto_sizes(lab)
    assert got["capped"] and got["template"] < 1.5 * got["d90"]
    assert "the scan is small for its grains" in caplog.text


def test_an_explicit_template_wins(snow_sample):
    pack = generate(snow_sample, (40, 40, 40), template=24, overlap=6, rng=0, resimulate=False, smooth=0)
    assert pack.template == (24, 24, 24) and pack.overlap == (6, 6, 6)
    with pytest.raises(InputError, match="voxels or 'auto'"):
        generate(snow_sample, (40, 40, 40), template="big")


def test_flow_takes_the_scans_box_inside_its_region(cyl):
    from grainforge.flow import scan_box

    img, _, disk = cyl
    sample = from_segmentation(segment(img, region="auto"))
    box = scan_box(sample)
    assert sample.region[box].all()
    side = min(s.stop - s.start for s in box[1:])
    assert side >= 44.0 * np.sqrt(2) - 3  # the square inscribed in the radius-44 disk
    assert box[0] == slice(0, img.shape[0])


def test_info_says_which_region_auto_would_take(tmp_path, cyl):
    img, _, _ = cyl
    np.save(tmp_path / "cyl.npy", img)
    r = subprocess.run(
        [sys.executable, "-m", "grainforge.cli", "info", str(tmp_path / "cyl.npy")], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["region"]["kind"] == "cylinder" and abs(info["region"]["radius"] - 44.0) < 1.0
    assert "cylindrical field of view" in info["region"]["how"]
