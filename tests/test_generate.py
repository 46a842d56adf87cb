import numpy as np
import pytest
from scipy import ndimage as ndi

from grainforge.errors import InputError
from grainforge.generate import contacts, generate, min_cut, ssd_brute_force, transforms
from grainforge.generate.search import SearchLevel


@pytest.fixture(scope="module")
def ti3(snow_segmentation):
    return snow_segmentation.labels[:60, :60, :60].copy()


@pytest.fixture(scope="module")
def ti2(snow_segmentation):
    from skimage.segmentation import relabel_sequential

    return relabel_sequential(snow_segmentation.labels[50])[0].astype(np.int32)


@pytest.mark.parametrize("ndim", [2, 3])
def test_fft_ssd_equals_brute_force_and_is_never_negative(ndim):
    rng = np.random.default_rng(ndim)
    ti = (rng.random((14,) * ndim) < 0.55).astype(float)
    t = (5,) * ndim
    weight = (rng.random(t) < 0.6).astype(float)
    weight[rng.random(t) < 0.2] = 10.0  # hard-data weights
    data = (rng.random(t) < 0.5).astype(float)
    lev = SearchLevel(ti, t)
    fast = lev.ssd(weight, data)
    slow = ssd_brute_force(ti, weight, data)
    np.testing.assert_allclose(fast, slow, atol=1e-8)
    assert fast.min() >= 0.0
    # a window copied from the training image matches itself exactly: the rounding must not go below 0
    u = (3,) * ndim
    exact = ti[tuple(slice(a, a + k) for a, k in zip(u, t))]
    s = lev.ssd(np.ones(t), exact)
    assert s[u] == 0.0 and s.min() >= 0.0


def test_transforms_count_and_keep_content():
    a = np.arange(24).reshape(2, 3, 4)
    assert len(transforms(3, "none")) == 1
    flips = transforms(3, "flips")
    rots = transforms(3, "rotations")
    assert len(flips) == 8 and len(rots) == 16
    outs = {f(a).tobytes() + bytes(f(a).shape) for f in rots}
    assert len(outs) == 16  # all distinct
    for f in rots:
        assert sorted(f(a).ravel()) == list(range(24))
    assert len(transforms(2, "flips")) == 4
    with pytest.raises(InputError, match="symmetry"):
        transforms(3, "mirror")


def test_min_cut_follows_the_cheap_path():
    region = np.ones((6, 10), bool)
    old = np.zeros_like(region)
    old[:, 0] = True
    new = np.zeros_like(region)
    new[:, -1] = True
    cost = np.ones(region.shape)
    cost[:, 6] = 0.0  # a free column: the cut must pass next to it
    take_new = min_cut(region, old, new, cost)
    assert take_new[:, 7:].all() and not take_new[:, :6].any()
    assert take_new[old].sum() == 0 and take_new[new].all()


def test_contacts_counts_shared_faces():
    lab = np.zeros((4, 4), int)
    lab[:, :2] = 1
    lab[:, 2:] = 2
    pairs, faces = contacts(lab)
    assert pairs.tolist() == [[1, 2]] and faces.tolist() == [4]


@pytest.mark.parametrize(
    "fixture, grid, template, overlap, tol", [("ti2", (150, 130), 24, 8, 0.04), ("ti3", (70, 70, 70), 20, 6, 0.03)]
)
def test_generation_2d_and_3d_keeps_porosity_and_grains(request, fixture, grid, template, overlap, tol):
    ti = request.getfixturevalue(fixture)
    from scipy import ndimage as ndi

    # k=1: picking at random among several best candidates drifts towards solid by 0.01 to 0.03
    # (README, known limits); the best candidate does not
    packs = [generate(ti, grid, template=template, overlap=overlap, k=1, rng=seed) for seed in range(3)]
    # windows sample the training image's middle more than its edges: the porosity to expect is the
    # mean over every window; one small 2D realization fluctuates by about 0.03, so three are averaged
    void = ndi.uniform_filter((ti == 0).astype(float), size=template, mode="constant")
    half = template // 2
    expected = void[tuple(slice(half, s - template + half + 1) for s in ti.shape)].mean()
    assert abs(np.mean([p.porosity for p in packs]) - expected) < tol
    pack = packs[0]
    lab = pack.labels
    assert lab.shape == grid and lab.dtype == np.int32
    # every grain has one label: labels are sequential and each label is one connected piece
    from scipy import ndimage as ndi

    assert lab.max() == pack.n_grains == len(np.unique(lab)) - 1
    pieces = [ndi.label(lab == g)[1] for g in range(1, pack.n_grains + 1)]
    assert all(p == 1 for p in pieces)
    assert pack.seam.max() > 0 and pack.patches > 4


def test_grain_from_two_patches_is_one_grain():
    # a training image of one long bar along x (plus void): the pack's bar crosses every x seam
    ti = np.zeros((12, 12, 60), np.int32)
    ti[4:8, 4:8, :] = 1
    pack = generate(ti, (12, 12, 100), template=(12, 12, 20), overlap=(4, 4, 6), k=1, levels=1, rng=0)
    assert pack.n_grains == 1
    assert np.all(pack.labels[4:8, 4:8, :] == 1)


def test_two_touching_grains_across_a_seam_stay_two():
    # cubes of 6 voxels stacked along x with one-voxel necks: real contacts, not cuts
    ti = np.zeros((10, 10, 64), np.int32)
    for i in range(8):
        ti[2:8, 2:8, i * 8 : i * 8 + 7] = i + 1
        ti[4:6, 4:6, i * 8 + 7] = i + 1  # the neck, part of grain i
    pack = generate(ti, (10, 10, 64), template=(10, 10, 20), overlap=(3, 3, 6), k=1, levels=1, rng=0)
    assert 7 <= pack.n_grains <= 9


def test_same_seed_same_pack_bit_for_bit(ti3):
    a = generate(ti3, (50, 50, 50), template=20, overlap=6, rng=42, path="random", symmetry="flips")
    b = generate(ti3, (50, 50, 50), template=20, overlap=6, rng=42, path="random", symmetry="flips")
    c = generate(ti3, (50, 50, 50), template=20, overlap=6, rng=43, path="random", symmetry="flips")
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.seam, b.seam)
    assert not np.array_equal(a.labels, c.labels)


def test_mask_container_and_wall_option(ti3):
    z, y, x = np.mgrid[:40, :60, :60]
    cyl = (y - 29.5) ** 2 + (x - 29.5) ** 2 <= 28**2
    keep = generate(ti3, cyl, template=20, overlap=6, rng=1)
    assert not keep.labels[~cyl].any()  # outside is void
    assert keep.wall_cut.any()
    # wall-cut grains are exactly those with a voxel next to the outside
    from scipy import ndimage as ndi

    near = ndi.binary_dilation(~np.pad(cyl, 1))[1:-1, 1:-1, 1:-1]
    touching = np.unique(keep.labels[near & (keep.labels > 0)])
    assert set(touching.tolist()) == set((np.flatnonzero(keep.wall_cut) + 1).tolist())
    removed = generate(ti3, cyl, template=20, overlap=6, rng=1, wall="remove")
    assert removed.n_grains == keep.n_grains - keep.wall_cut.sum()
    assert not removed.labels[near].any()


def test_hard_data_is_honoured(ti3):
    hard = -np.ones((50, 50, 50), np.int8)
    rng = np.random.default_rng(0)
    pts = tuple(rng.integers(0, 50, size=(3, 400)))
    truth = generate(ti3, (50, 50, 50), template=20, overlap=6, rng=7).labels > 0
    hard[pts] = truth[pts]
    with_hard = generate(ti3, (50, 50, 50), template=20, overlap=6, rng=3, hard=hard)
    without = generate(ti3, (50, 50, 50), template=20, overlap=6, rng=3)
    assert np.array_equal(with_hard.labels[pts] > 0, truth[pts])  # every hard voxel honoured
    # matching on the hard data leaves fewer voxels to force than a simulation that ignores them
    miss_without = np.mean((without.labels[pts] > 0) != truth[pts])
    assert with_hard.hard_mismatch < 0.75 * miss_without


def test_tolerance_rule_and_levels(ti3):
    a = generate(ti3, (40, 40, 40), template=20, overlap=6, tol=0.05, levels=1, rng=0)
    b = generate(ti3, (40, 40, 40), template=20, overlap=6, k=2, levels=3, rng=0)
    assert a.n_grains > 0 and b.n_grains > 0


def test_cheapest_cut_pick_makes_cheaper_seams(ti2):
    """Pasting, of the k best matches, the one whose cut costs least leaves less seam cost than a random
    one of them (2D, three seeds each), and is still the same pack for the same seed."""

    def seams(pick, seed):
        return float(generate(ti2, (150, 130), template=24, overlap=8, k=4, pick=pick, rng=seed).seam.sum())

    random = [seams("random", s) for s in (1, 2, 3)]
    cheapest = [seams("cheapest_cut", s) for s in (1, 2, 3)]
    assert np.mean(cheapest) < 0.9 * np.mean(random)
    again = generate(ti2, (150, 130), template=24, overlap=8, k=4, pick="cheapest_cut", rng=3)
    assert float(again.seam.sum()) == cheapest[2]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(grid=(10, 80, 80)), "smaller than the template"),
        (dict(template=70, grid=(80, 80, 80)), "larger than the training image"),
        (dict(overlap=20), "smaller than the template"),
        (dict(overlap=0), "at least 1"),
        (dict(grid=np.zeros((40, 40, 40), bool)), "no true voxel"),
        (dict(path="spiral"), "path must be"),
        (dict(wall="cut"), "wall must be"),
        (dict(levels=5), "coarsens the template"),
        (dict(tol=-1.0), "tol must be"),
        (dict(pick="best"), "pick must be"),
        (dict(hard=np.full((40, 40, 40), 3, np.int8)), "hard data must hold"),
        (dict(smooth=float("nan")), "smooth must be"),
        (dict(smooth=-1.0), "smooth must be"),
    ],
)
def test_bad_input(ti3, kwargs, message):
    args = dict(grid=(40, 40, 40), template=20, overlap=6)
    args.update(kwargs)
    grid = args.pop("grid")
    with pytest.raises(InputError, match=message):
        generate(ti3, grid, **args)


def test_bad_training_images():
    with pytest.raises(InputError, match="no grain"):
        generate(np.zeros((30, 30, 30), np.int32), (40, 40, 40), template=10, overlap=3)
    with pytest.raises(InputError, match="no void"):
        generate(np.ones((30, 30, 30), np.int32), (40, 40, 40), template=10, overlap=3)
    with pytest.raises(InputError, match="integer grain labels"):
        generate(np.ones((30, 30, 30), bool), (40, 40, 40), template=10, overlap=3)


def test_resimulated_grains_are_whole_training_grains_and_neighbours_stay(snow_segmentation):
    """The re-simulation pastes whole training grains (at most RESIM_CLIP of one lost to its neighbours or
    the container), in the mask, never changes a grain it does not replace but for fragments smaller than any
    whole training grain (which only lose voxels), and clears the seam on them."""
    from grainforge.generate import cylinder_mask, transforms
    from grainforge.generate.resimulate import RESIM_CLIP, _Pool, _resimulate, _smallest_whole
    from grainforge.generate.search import block_mean

    ti = snow_segmentation.labels
    mask = cylinder_mask((64, 80, 80))
    pack = generate(ti, mask, template=24, overlap=6, rng=3, resimulate=False, relabel="resegment")
    labels, seam = pack.labels.copy(), pack.seam.copy()
    pool_labels = [np.ascontiguousarray(f(ti)) for f in transforms(3, "flips")]
    solid = [(lab > 0).astype(float) for lab in pool_labels]
    pool = _Pool(pool_labels, solid, 2, [SearchLevel(block_mean(s, 2), (12, 12, 12)) for s in solid])
    out, flags, replaced, placements = _resimulate(labels, mask, seam, pool, (24, 24, 24), 8, np.random.default_rng(0))
    assert replaced > 5 and len(placements) >= replaced
    assert not out[~mask].any()
    pasted = {gid for gid, *_ in placements}
    assert set(np.flatnonzero(flags)) == pasted
    replaced_ids = pasted & set(range(1, int(pack.labels.max()) + 1))
    # every grain not replaced keeps exactly its voxels; a fragment may only lose some
    size = np.bincount(pack.labels.ravel())
    fragments = 0
    for g in range(1, int(pack.labels.max()) + 1):
        if g not in replaced_ids:
            if size[g] < _smallest_whole(pool):
                assert not ((out == g) & (pack.labels != g)).any(), g
                fragments += not np.array_equal(out == g, pack.labels == g)
            else:
                assert np.array_equal(out == g, pack.labels == g), g
    for gid, j, t, shift in placements:
        src = np.argwhere(pool_labels[j] == t) + np.asarray(shift)
        assert ((src >= 0) & (src < np.asarray(mask.shape))).all()
        target = np.zeros(mask.shape, bool)
        target[tuple(src.T)] = True
        mine = out == gid
        assert not (mine & ~target).any(), "a pasted grain has a voxel its training grain does not"
        if ndi.label(mine)[1] == 1:
            assert mine.sum() >= (1 - RESIM_CLIP) * len(src)
        assert not seam[mine].any()
    # the training grains pasted are whole: clear of the training image's faces
    for gid, j, t, shift in placements:
        box = ndi.find_objects(pool_labels[j])[t - 1]
        assert all(s.start > 0 and s.stop < n for s, n in zip(box, pool_labels[j].shape))


def test_resimulation_replaces_seam_grains_in_2d_and_3d(ti2, ti3):
    for ti, grid, t, o in ((ti2, (120, 120), 24, 6), (ti3, (56, 56, 56), 20, 6)):
        off = generate(ti, grid, template=t, overlap=o, rng=5, resimulate=False, relabel="resegment")
        on = generate(ti, grid, template=t, overlap=o, rng=5, relabel="resegment")
        assert off.resimulated == 0 and on.resimulated > 0
        assert on.seam_cut.sum() < off.seam_cut.sum()
        assert abs(on.porosity - off.porosity) < 0.05


def test_fill_notches_grows_grains_into_their_notches_to_the_porosity_asked():
    """fill_notches: void voxels next to a grain, the most enclosed first (a notch before a flat face), each
    joining the grain it shares most faces with; no grain loses a voxel, none leaves the mask."""
    from grainforge.generate import fill_notches

    labels = np.zeros((20, 20, 30), np.int32)
    labels[4:14, 4:14, 3:13] = 1
    labels[4:14, 4:14, 15:25] = 2
    labels[8, 8, 3] = 0  # a one-voxel notch in grain 1's face
    labels[4, 6:9, 19] = 0  # a groove three voxels long in grain 2's top
    mask = np.ones(labels.shape, bool)
    mask[:, :, 28:] = False
    before = labels.copy()
    n_mask = mask.sum()
    # one voxel of solid to give back: the notch, the most enclosed void voxel of all
    got = fill_notches(labels, mask, 1.0 - (np.count_nonzero(before) + 1) / n_mask)
    assert got == 1 and labels[8, 8, 3] == 1 and np.array_equal(labels[before > 0], before[before > 0])
    # three more: the groove, joined to grain 2
    fill_notches(labels, mask, 1.0 - (np.count_nonzero(before) + 4) / n_mask)
    assert (labels[4, 6:9, 19] == 2).all()
    # 300 more: exactly the porosity asked, grains one piece each, only void next to them filled, mask kept
    target = 1.0 - (np.count_nonzero(before) + 304) / n_mask
    got = fill_notches(labels, mask, target)
    assert got == 300 and np.count_nonzero(labels) == np.count_nonzero(before) + 304
    assert np.array_equal(labels[before > 0], before[before > 0]) and not labels[~mask].any()
    for g in (1, 2):
        assert ndi.label(labels == g)[1] == 1
    assert fill_notches(labels, mask, target) == 0  # nothing to give back
    assert fill_notches(labels, mask, 0.9) == 0  # never takes solid away
    # far more than two layers hold: it stops after two, every grain grown by at most two voxels
    start = labels.copy()
    fill_notches(labels, mask, 0.2)
    assert (ndi.distance_transform_edt(start == 0)[labels > 0] <= 2.0).all()
    assert (ndi.distance_transform_edt(start == 0)[labels > 0] == 2.0).any()
    assert np.count_nonzero(labels) < (1 - 0.2) * n_mask


def test_refill_gives_the_pack_the_training_images_porosity(snow_segmentation):
    """generate(refill=True): more grains re-simulated than with the plain rules, and the pack's porosity is
    the training image's (to one voxel); the same seed, the same pack."""
    from grainforge.generate import cylinder_mask

    ti = snow_segmentation.labels
    mask = cylinder_mask((48, 64, 64))
    plain = generate(ti, mask, template=24, overlap=6, rng=4)
    refilled = generate(ti, mask, template=24, overlap=6, rng=4, refill=True)
    again = generate(ti, mask, template=24, overlap=6, rng=4, refill=True)
    assert refilled.resimulated > plain.resimulated
    assert abs(refilled.porosity - np.mean(ti == 0)) <= 1.0 / mask.sum()
    assert np.array_equal(refilled.labels, again.labels)
    assert not refilled.labels[~mask].any()


def _sphericity(labels):
    """Per grain, the descriptors' sphericity (row i: label i + 1)."""
    from grainforge.descriptors import describe

    return np.asarray(describe(labels, workers=1)["sphericity"])


def test_smooth_seams_moves_a_seams_step_into_its_notch_keeping_every_grains_voxels():
    """smooth_seams: a grain stepped where a seam crosses it loses the step's surface; its voxel count, its
    voxels away from the seam, its neighbour, the hard voxels and the mask all stay; the same input gives the
    same output; a grain the step would break is left as it was."""
    from grainforge.generate import smooth_seams

    labels = np.zeros((24, 28, 30), np.int32)
    labels[4:16, 4:16, 4:14] = 1  # the old pattern's half of a grain
    labels[5:17, 7:19, 14:24] = 1  # the new pattern's half: its surface misses the old one by 1 and 3 voxels
    labels[4:18, 20:26, 4:24] = 2  # a neighbour across a one-voxel gap
    seam = np.zeros(labels.shape, np.float32)
    seam[:, :, 13:15] = 1.0  # the cut between the two patterns
    mask = np.ones(labels.shape, bool)
    mask[:, :, 27:] = False
    before = labels.copy()
    assert smooth_seams(labels, mask, seam, [1, 2], sigma=1.5) >= 1
    one, one_before = labels == 1, before == 1
    assert one.sum() == one_before.sum() and ndi.label(one)[1] == 1
    assert np.array_equal(labels == 2, before == 2)  # the neighbour gains and loses nothing
    assert _sphericity(labels)[0] > _sphericity(before)[0] + 0.015  # the step's surface is smoothed away
    zone = ndi.distance_transform_edt(seam == 0) <= 2.0
    assert np.array_equal(labels[~zone], before[~zone]) and not labels[~mask].any()
    again = before.copy()
    smooth_seams(again, mask, seam, [1, 2], sigma=1.5)
    assert np.array_equal(again, labels)
    # voxels fixed by hard data stay; and sigma 0 changes nothing
    fixed = np.zeros(labels.shape, bool)
    fixed[:, :, 14:16] = True
    held = before.copy()
    smooth_seams(held, mask, seam, [1], sigma=1.5, fixed=fixed)
    assert np.array_equal(held[fixed], before[fixed]) and np.count_nonzero(held == 1) == one_before.sum()
    still = before.copy()
    assert smooth_seams(still, mask, seam, [1, 2], sigma=0) == 0 and np.array_equal(still, before)
    # a thin bridge across the seam that the blur would cut: the grain is left whole, as it was
    thin = np.zeros((20, 20, 30), np.int32)
    thin[5:15, 5:15, 2:12] = 1
    thin[9, 9, 12:18] = 1
    thin[5:15, 5:15, 18:28] = 1
    seam2 = np.zeros(thin.shape, np.float32)
    seam2[:, :, 14:16] = 1.0
    kept = thin.copy()
    assert smooth_seams(kept, np.ones(thin.shape, bool), seam2, [1], sigma=1.5) == 0
    assert np.array_equal(kept, thin)


def test_generate_smooths_only_seam_cut_grains_near_seams_and_keeps_every_grains_voxels(snow_segmentation):
    """generate(smooth=1.5), the default, against smooth=0 with the same seed: the same grains with the same
    voxel counts (the porosity to the voxel), the grains no seam cuts and everything away from the seams
    unchanged, and the grains smoothed rounder on average."""
    from grainforge.generate import cylinder_mask

    ti = snow_segmentation.labels
    mask = cylinder_mask((48, 64, 64))
    raw = generate(ti, mask, template=24, overlap=6, rng=3, smooth=0)
    pack = generate(ti, mask, template=24, overlap=6, rng=3)
    assert raw.smoothed == 0 and pack.smoothed > 0
    assert np.array_equal(np.bincount(raw.labels.ravel()), np.bincount(pack.labels.ravel()))
    assert np.array_equal(raw.seam_cut, pack.seam_cut)
    changed = raw.labels != pack.labels
    assert changed.any()
    touched = np.unique(np.concatenate([raw.labels[changed], pack.labels[changed]]))
    assert raw.seam_cut[touched[touched > 0] - 1].all()  # only seam-cut grains change
    zone = ndi.distance_transform_edt(raw.seam == 0) <= 2.0
    assert not (changed & ~zone).any()
    cut = np.flatnonzero(raw.seam_cut)
    assert _sphericity(pack.labels)[cut].mean() > _sphericity(raw.labels)[cut].mean()


def test_options_object_gives_the_keyword_call_s_pack_and_is_checked_when_made(ti3):
    """GenerateOptions: the same pack as the keywords, keywords override its fields, a bad value is named
    when the options are made (before any work), an unknown option is a TypeError."""
    from grainforge.generate import GenerateOptions

    opts = GenerateOptions(template=20, overlap=6, k=2, smooth=0.0)
    a = generate(ti3, (40, 40, 40), opts, rng=5)
    b = generate(ti3, (40, 40, 40), template=20, overlap=6, k=2, smooth=0.0, rng=5)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.seam_cut, b.seam_cut)
    c = generate(ti3, (40, 40, 40), opts, smooth=1.5, rng=5)  # the keyword wins
    d = generate(ti3, (40, 40, 40), template=20, overlap=6, k=2, smooth=1.5, rng=5)
    assert np.array_equal(c.labels, d.labels) and c.smoothed == d.smoothed
    assert not np.array_equal(a.labels, c.labels)  # the override changed something
    for bad, message in ((dict(levels=0), "levels must be"), (dict(symmetry="mirror"), "symmetry must be")):
        with pytest.raises(InputError, match=message):
            GenerateOptions(**bad)
    with pytest.raises(TypeError):
        GenerateOptions(templat=20)


def test_relabel_auto_keeps_the_naming_closer_to_the_scans_shapes():
    """relabel "auto" with a Sample: the pack named both ways and judged by the largest shape KS against the
    scan; the pack is the one the chosen naming gives when asked for, bit for bit. Smooth long grains touching
    along their sides (a 2D tube phantom of aspect 3) are named as pasted: resegmented, the binary pack's
    watershed merges them, and the final packs say so too."""
    from phantoms import tube_scan

    from grainforge.metrics import pack_errors
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment

    sample = from_segmentation(segment(tube_scan(ndim=2, aspect=3.0, size=320, semi=4).image, min_size=8))
    auto = generate(sample, (400, 400), rng=1)
    assert auto.relabel == "pasted"
    assert np.array_equal(auto.labels, generate(sample, (400, 400), rng=1, relabel="pasted").labels)
    resegmented = generate(sample, (400, 400), rng=1, relabel="resegment")
    assert max(pack_errors(sample, auto)["ks"].values()) < max(pack_errors(sample, resegmented)["ks"].values())
