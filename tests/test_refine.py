"""Refine (the refinement issue, part 2): split, merge, and repair defective grains on a spherical mesh."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from grainforge.generate import Pack, cylinder_mask, generate, with_labels
from grainforge.mesh import descriptors as mesh_descriptors
from grainforge.mesh import rasterize, volume
from grainforge.mismatch import find_defects
from grainforge.refine import evolve, fit_sphere_mesh, refine
from grainforge.refine.repair import _fits

from shapes import ellipsoid


def _box(mask, pad=3):
    return np.pad(mask, pad)


def _bent():
    """Three quarters of a thick ring: a grain whose centroid lies outside it (not star-shaped)."""
    z, y, x = np.mgrid[-6:7, -15:16, -15:16].astype(float)
    return _box(((np.sqrt(x**2 + y**2) - 9.5) ** 2 + z**2 < 16) & ~((x < 0) & (y < 0)))


@pytest.mark.parametrize(
    "name, mask",
    [
        ("needle 10:1:1", _box(ellipsoid(15.0, 1.6, 1.6))),
        ("flake 10:1:10", _box(ellipsoid(12.0, 1.3, 12.0))),
        ("cube", _box(np.ones((10, 10, 10), bool))),
    ],
)
def test_the_sphere_mesh_wraps_extreme_grains(name, mask):
    v, f, resid = fit_sphere_mesh(mask)
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert resid < 0.35, name  # mean |phi| at the vertices before the volume offset, voxels
    d = mesh_descriptors(v, f)
    assert d["volume"] / mask.sum() == pytest.approx(1.0, abs=1e-3), name  # offset to the grain's volume
    ok, dice = _fits(mask, v, f, (1.0, 1.0, 1.0))
    assert ok and dice >= 0.85, name


def test_a_bent_grain_is_repaired_or_left_exactly_as_it_is(snow_sample):
    """A bent grain (its centroid outside it, not star-shaped): refine uses a fit only when it covers the
    grain (Dice >= 0.85), else keeps the grain voxel for voxel."""
    mask = _bent()
    c = np.argwhere(mask).mean(0).round().astype(int)
    assert not mask[tuple(c)]
    from grainforge.refine.repair import BALLOON_DICE, FIT_DICE

    fits = []
    for s, floor in (("outside", FIT_DICE), ("inside", BALLOON_DICE)):
        v, f, _ = fit_sphere_mesh(mask, start=s)
        fits.append(_fits(mask, v, f, (1.0, 1.0, 1.0), floor)[0])
    shape = tuple(np.array(mask.shape) + 4)
    lab = np.zeros(shape, np.int32)
    lab[2:-2, 2:-2, 2:-2][mask] = 1
    pack = Pack(
        labels=lab,
        mask=np.ones(shape, bool),
        spacing=(1.0, 1.0, 1.0),
        seam=np.zeros(shape, np.float32),
        disagreement=np.zeros(shape, np.uint8),
        seam_cut=np.zeros(1, bool),
        wall_cut=np.zeros(1, bool),
        patches=0,
    )
    d = replace(find_defects(snow_sample, pack), shape=np.ones(1, bool))
    res = refine(snow_sample, pack, d, rng=0, passes=1)
    (rep,) = res.repairs
    assert rep["kept"] == (not any(fits))
    if rep["kept"]:
        assert np.array_equal(res.labels, lab)  # left exactly as it was
    else:
        floor = FIT_DICE if rep["fit"] == "outside" else BALLOON_DICE
        assert rep["fit_dice"] >= floor and (res.labels > 0).sum() > 0.5 * mask.sum()


def test_place_fits_a_grain_cut_by_a_wall_into_the_free_space():
    """A ball of radius 6 whose centre is 2 voxels from a wall (a third of it beyond): placed, it loses at
    most 3 % of its volume, holds only free voxels, and is moved (not only shrunk) off the wall."""
    from grainforge.refine import place
    from grainforge.refine.repair import PLACE_LOSS

    shape = (30, 30, 30)
    free = np.ones(shape, bool)
    free[:, :, :8] = False  # the wall: x < 8
    ico = trimesh.creation.icosphere(subdivisions=3)
    v0 = np.asarray(ico.vertices) * 6.0 + [15.0, 15.0, 10.0]
    f = np.asarray(ico.faces)
    verts, kept, lost = place(v0, f, free)
    assert lost <= PLACE_LOSS
    assert not (kept & ~free).any() and kept.sum() > 0
    assert verts.mean(0)[2] > v0.mean(0)[2] + 1.0  # stepped away from the wall
    assert volume(verts, f) / volume(v0, f) > 0.5  # and stays a grain of about its size
    assert rasterize(verts, f, shape)[kept].all()


def test_evolution_reaches_its_targets_stably():
    mask = _box(np.ones((10, 10, 10), bool))  # a cube: sphericity 0.8, elongation and flatness 1
    v, f, _ = fit_sphere_mesh(mask)
    vol = float(mask.sum())
    target = {"volume": vol, "sphericity": 0.9, "elongation": 0.7, "flatness": 0.6}
    ev = evolve(v, f, target, tol=0.03)
    assert ev.converged and ev.steps < 300
    d = mesh_descriptors(ev.verts, f)
    for k in ("sphericity", "elongation", "flatness"):
        assert abs(d[k] - target[k]) <= 0.03
    assert d["volume"] == pytest.approx(vol, rel=1e-6)  # rescaled to the grain's own volume every step
    assert ev.max_volume_drift < 0.05  # before the rescale: at most 5 % per step
    tm = trimesh.Trimesh(ev.verts, f, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    edges = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
    assert edges.min() > 0


@pytest.fixture(scope="module")
def generated(snow_sample):
    # a 32-voxel template (1.5 d90, not the 4 grain lengths "auto" asks): a small pack with seams to repair
    pack = generate(snow_sample, cylinder_mask((60, 80, 80)), rng=2, template=32, overlap=8)
    return pack, find_defects(snow_sample, pack)


def test_refine_repairs_without_touching_neighbours(snow_sample, generated):
    """One pass: the defective grains are repaired, every other grain keeps every voxel."""
    pack, before = generated
    res = refine(snow_sample, pack, before, rng=1, passes=1)
    s = res.summary()
    assert s["repaired"] == before.shape.sum() and s["split"] > 0
    new = res.labels
    assert not new[~pack.mask].any()  # nothing leaves the container
    touched = np.concatenate([[False], before.defective])  # by old label
    kept = (pack.labels > 0) & ~touched[pack.labels]
    # every voxel of an untouched grain still belongs to one and the same grain ...
    old_of_new = {}
    for o, n in zip(pack.labels[kept], new[kept]):
        assert old_of_new.setdefault(int(o), int(n)) == int(n)
    # ... unless a fragment merged into it (it only gains), and it gains nothing from a repaired grain
    assert (new[kept] > 0).all()
    after = find_defects(snow_sample, with_labels(pack, new))
    # a small cylinder: 4 of 5 grains touch its wall, which bounds their repair; fused grains are split,
    # fragments go, and the defective share falls (measured 0.26 -> 0.16 here in one pass, 0.10 in three)
    assert after.summary()["defective"] < before.summary()["defective"]
    assert after.fused.sum() <= before.fused.sum() / 3
    assert res.merged + res.removed == before.fragment.sum()
    wall = dict(zip(before.labels.tolist(), before.wall.tolist()))
    smallest = float(snow_sample.values("volume")[0])
    for r in res.repairs:
        assert r["volume_drift"] < 0.05
        if r.get("dropped"):  # a piece the wall cut that no whole grain of a scan grain's size fits
            assert wall[r["label"]] and r["voxels"] == 0
        elif r.get("shrunk"):  # ... or one that fits only smaller: a whole grain still
            assert wall[r["label"]] and smallest <= r["voxels"] < 0.5 * r["voxels_before"]
        elif not r["kept"]:
            assert r["voxels"] >= 0.5 * r["voxels_before"]  # refine refuses a repair that would lose half


def test_further_passes_repair_what_the_first_made(snow_sample, generated):
    """Passes after the first judge again only the grains a pass made or changed, and repair those: the
    defective share falls further; still nothing leaves the container, and the result does not depend on
    the number of worker processes."""
    pack, before = generated
    one = refine(snow_sample, pack, before, rng=1, passes=1)
    res = refine(snow_sample, pack, before, rng=1, passes=3, workers=2)
    serial = refine(snow_sample, pack, before, rng=1, passes=3, workers=1)
    np.testing.assert_array_equal(res.labels, serial.labels)  # the same pack for any number of workers
    assert [r["steps"] for r in res.repairs] == [r["steps"] for r in serial.repairs]
    assert [r["label"] for r in res.repairs[: len(one.repairs)]] == [r["label"] for r in one.repairs]
    assert len(res.repairs) > len(one.repairs)  # the later passes found grains to repair
    assert not res.labels[~pack.mask].any()
    from scipy import ndimage as ndi

    for g, sl in enumerate(ndi.find_objects(res.labels), start=1):  # every grain one face-connected piece
        assert sl is not None and ndi.label(res.labels[sl] == g)[1] == 1, g
    d1 = find_defects(snow_sample, with_labels(pack, one.labels)).summary()["defective"]
    d3 = find_defects(snow_sample, with_labels(pack, res.labels)).summary()["defective"]
    assert d3 < d1


def test_judging_again_reuses_the_unchanged_grains_and_gives_the_same(snow_sample, generated):
    """`Refined.unchanged` names the grains refine left voxel for voxel as they were; judging the refined
    pack with the earlier judgement's measurements for those (`find_defects(..., known=...)`) gives the
    same defects, table and KS as measuring every grain again."""
    pack, before = generated
    res = refine(snow_sample, pack, before, rng=1, passes=3)
    assert res.unchanged and len(res.unchanged) < res.labels.max()
    for new, old in res.unchanged.items():  # unchanged means the same voxels
        np.testing.assert_array_equal(res.labels == new, pack.labels == old)
    refined = with_labels(pack, res.labels)
    full = find_defects(snow_sample, refined)
    fast = find_defects(snow_sample, refined, known=(before, res.unchanged))
    for name in ("labels", "logpdf", "waist", "shape", "fused", "fragment", "seam", "wall"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(full, name), err_msg=name)
    assert fast.ks == full.ks
    for col in full.table.names:
        np.testing.assert_array_equal(fast.table[col], full.table[col], err_msg=col)


def test_defects_round_trip_with_their_table(tmp_path, generated):
    from grainforge.mismatch import Defects

    _, before = generated
    back = Defects.load(before.save(tmp_path / "d.npz"))
    assert back.table is not None and back.table.names == before.table.names
    np.testing.assert_array_equal(back.table["sphericity"], before.table["sphericity"])
    np.testing.assert_array_equal(back.waist, before.waist)


def test_refine_extreme_grains_in_a_pack(snow_sample):
    """A needle, a flake, a cube, a plate one voxel thick, a grain on the wall and one of 8 voxels, all
    forced through refinement: no error, no NaN, each repaired or kept as it was, none leaves the mask."""
    shape = (40, 64, 64)
    mask = cylinder_mask(shape)
    lab = np.zeros(shape, np.int32)
    lab[8:38, 10:13, 30:33] = 1  # needle 30 x 3 x 3
    lab[5:25, 20:22, 40:60] = 2  # flake 20 x 2 x 20
    lab[28:36, 40:48, 20:28] = 3  # cube
    lab[2:3, 30:50, 10:30] = 4  # plate one voxel thick
    lab[10:20, 28:38, 0:8] = 5  # on the wall (cut by the cylinder)
    lab[30:32, 15:17, 45:47] = 6  # 8 voxels
    lab[~mask] = 0
    pack = Pack(
        labels=lab,
        mask=mask,
        spacing=(1.0, 1.0, 1.0),
        seam=np.zeros(shape, np.float32),
        disagreement=np.zeros(shape, np.uint8),
        seam_cut=np.zeros(6, bool),
        wall_cut=np.zeros(6, bool),
        patches=0,
    )
    d = find_defects(snow_sample, pack)
    forced = replace(d, shape=~d.fragment, fused=np.zeros(6, bool))
    res = refine(snow_sample, pack, forced, rng=0, passes=1)
    assert not res.labels[~mask].any()
    assert res.merged + res.removed == int(d.fragment.sum()) >= 1  # the 8-voxel grain is a fragment
    for r in res.repairs:
        assert r["kept"] or (r["after"] is not None and all(np.isfinite(list(r["after"].values()))))
        assert np.isfinite(r["volume_drift"])
    assert len(res.repairs) == int((~d.fragment).sum())


def test_refine_scene_and_bodies_from_the_refined_pack(tmp_path, small_snow_npy):
    import tifffile

    from grainforge.scene import run

    from test_scene import npy_scene

    extra = (
        '[generate]\nshape = [40, 50, 50]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
        '[bodies]\nsource = "refined"\nspheres = 4\nmesh_faces = 100\n'
    )
    summary = run(npy_scene(tmp_path, small_snow_npy, ["refined_pack", "repairs", "clumps", "report"], extra))
    assert summary["plan"][:5] == ["input", "segment", "generate", "mismatch", "refine"] and "bodies" in summary["plan"]
    r = summary["refine"]
    assert r["grains_after"] == summary["bodies"]["count"] + summary["bodies"]["skipped_small"]
    assert 0 <= r["defective_after"] <= 1 and r["defective_before"] > 0 and summary["bodies"]["source"] == "refined"
    names = {"volume", "sphericity", "elongation", "flatness", "convexity"}
    assert set(r["ks_before"]) == names == set(r["ks_after"])
    assert r["ks_before"] == summary["pack"]["ks"]  # the generated pack's, as generation measured them
    assert set(r["ks_scan_halves"]) == names and all(0 < v <= 1 for v in r["ks_scan_halves"].values())
    assert r["ks_met"] == {k: r["ks_after"][k] < max(0.05, r["ks_scan_halves"][k]) for k in names}
    assert r["seconds_per_grain"] > 0 and r["seconds"] >= r["refine_seconds"]
    lab = tifffile.imread(tmp_path / "out" / "refined_labels.tif")
    assert lab.shape == (40, 50, 50) and lab.max() == r["grains_after"]
    text = (tmp_path / "out" / "report.md").read_text()
    assert "(report/error_map_after.png)" in text and "| refine |" in text
    met = "all" if all(r["ks_met"].values()) else "not "
    assert f"KS below the scan's halves {met}" in text


def test_settle_container_auto_is_the_grid_for_refined_bodies(tmp_path):
    from grainforge.scene import Context, parse_scene
    from grainforge.scene.stages.settle import settle_container

    scene = parse_scene(
        {
            "output": str(tmp_path),
            "outputs": ["settled_pack"],
            "input": {"path": "grainforge:snow"},
            "generate": {"shape": [40, 50, 50], "container": "cylinder"},
            "bodies": {"source": "refined"},
        }
    )
    c = settle_container(scene.params["settle"], scene.params, Context(tmp_path))
    assert c.kind == "cylinder" and tuple(c.size) == (25.0, 40.0)


def test_compiled_fit_takes_the_numpy_steps_and_the_offset_volume_is_the_mesh_volume(snow_segmentation):
    """The compiled level-set loop of fit_sphere_mesh against its numpy form, on real grains from both starts:
    the same vertices up to rounding (1e-8 of a voxel); the cubic for the volume offset against meshing it."""
    from scipy import ndimage as ndi

    from grainforge.mesh import offset_volume, topology, vertex_normals

    labels = snow_segmentation.labels
    objs = ndi.find_objects(labels)
    for lab in (1, 7, 40, 90):
        mask = labels[objs[lab - 1]] == lab
        for start in ("outside", "inside"):
            v, f, resid = fit_sphere_mesh(mask, start=start)
            v_np, f_np, resid_np = fit_sphere_mesh(mask, start=start, numpy_steps=True)
            assert np.array_equal(f, f_np)
            assert np.abs(v - v_np).max() < 1e-8 and abs(resid - resid_np) < 1e-8
            assert np.abs(v - v.mean(0)).max() > 1.0  # a real mesh, not a collapsed one
        n, _ = vertex_normals(v, topology(len(v), f))
        at = offset_volume(v, n, f)
        for t in (-1.0, -0.3, 0.0, 0.7, 2.0):
            assert at(t) == pytest.approx(volume(v + t * n, f), rel=1e-10)


def test_refine_keeps_every_grain_box_as_find_objects_would(snow_sample, generated, monkeypatch):
    """refine keeps the grains' boxes up to date through splits, merges and repairs instead of searching the
    grid again: before every pass they equal scipy's find_objects of the labels."""
    from scipy import ndimage as ndi

    import grainforge.refine.passes as R

    pack, defects = generated
    seen = []
    real = R._one_pass

    def checked(state, defects_):
        truth = ndi.find_objects(state.labels)
        assert state.objs[: len(truth)] == truth and all(o is None for o in state.objs[len(truth) :])
        seen.append(len(truth))
        return real(state, defects_)

    monkeypatch.setattr(R, "_one_pass", checked)
    res = R.refine(snow_sample, pack, defects, rng=3, workers=1, passes=3)
    assert len(seen) >= 2 and res.split + res.merged + len(res.repairs) > 0
    whole = tuple(slice(0, n) for n in res.labels.shape)
    assert [R._box(res.labels, g, whole) for g in (1, 5)] == ndi.find_objects(res.labels)[:5:4]


def _dumbbell(r1, r2, gap=1.0):
    """Two balls of radii r1 and r2 joined by a waist (their centres r1 + r2 - gap apart), as a bool mask."""
    n = int(2 * (r1 + r2) + 8)
    z, y, x = np.mgrid[:n, : 2 * int(max(r1, r2)) + 6, : 2 * int(max(r1, r2)) + 6].astype(float)
    c = int(max(r1, r2)) + 3
    a = (z - (r1 + 3)) ** 2 + (y - c) ** 2 + (x - c) ** 2 <= r1**2
    b = (z - (2 * r1 + r2 + 3 - gap)) ** 2 + (y - c) ** 2 + (x - c) ** 2 <= r2**2
    return a | b


def test_a_split_trims_a_lobe_smaller_than_any_grain():
    """A fused grain is split along its waist into two grains when both lobes are grains (at least the
    scan's smallest grain), and the small lobe is made void when it is not: merged back as a fragment it
    would fuse the grain again (measured: the fused count went up and down pass after pass)."""
    from scipy import ndimage as ndi

    from grainforge.refine.repair import split_fused_grain

    for r2, smallest, want in ((6.0, 229, (1, 0)), (3.0, 229, (0, 1))):
        m = _dumbbell(7.0, r2)
        labels = m.astype(np.int64)
        made, trimmed = split_fused_grain(labels, 1, ndi.find_objects(labels)[0], 2, smallest)
        assert (made, trimmed) == want
        sizes = np.bincount(labels.ravel())
        assert sizes[1] > 1000  # the larger lobe keeps the label
        if made:
            assert sizes[2] >= smallest and sizes[1] + sizes[2] == m.sum()
        else:
            assert len(sizes) == 2 and sizes[1] < m.sum()  # no new grain, the small lobe is void
            assert ndi.label(labels == 1)[1] == 1
        assert not labels[~m].any()


def test_pieces_the_flat_end_cut_become_whole_smaller_grains_or_go(snow_sample):
    """Slabs the container's flat end cut (3 and 6 voxels thick, under neighbours): a whole grain of their
    shape does not fit where they are. The 6-voxel slab becomes a whole grain under half its voxels but no
    smaller than the scan's smallest grain (``shrunk``); the 3-voxel one fits none and goes (``dropped``).
    The neighbours keep every voxel."""
    shape = (30, 40, 40)
    lab = np.zeros(shape, np.int32)
    lab[0:3, 24:38, 24:38] = 1  # 3 voxels thick, 588 voxels
    lab[0:6, 2:21, 2:21] = 2  # 6 thick, 2166 voxels
    lab[3:12, 22:39, 22:39] = 3  # neighbours over them
    lab[6:14, 1:22, 1:22] = 4
    mask = np.ones(shape, bool)
    pack = with_labels(
        Pack(
            labels=lab,
            mask=mask,
            spacing=(1.0, 1.0, 1.0),
            seam=np.zeros(shape, np.float32),
            disagreement=np.zeros(shape, np.uint8),
            seam_cut=np.zeros(4, bool),
            wall_cut=np.zeros(4, bool),
            patches=0,
        ),
        lab,
    )
    d = find_defects(snow_sample, pack)
    assert d.wall[:2].all() and not d.wall[2:].any()
    forced = replace(d, shape=np.array([True, True, False, False]), fused=np.zeros(4, bool), fragment=np.zeros(4, bool))
    res = refine(snow_sample, pack, forced, rng=0, passes=1)
    by = {r["label"]: r for r in res.repairs}
    assert by[1].get("dropped") and by[1]["voxels"] == 0 and res.dropped == 1
    assert by[2].get("shrunk") and not by[2]["kept"]
    smallest = float(snow_sample.values("volume")[0])
    assert smallest <= by[2]["voxels"] < 0.5 * by[2]["voxels_before"]
    assert res.labels.max() == 3  # grain 1 is gone
    for old in (3, 4):  # the neighbours, voxel for voxel
        (new,) = np.unique(res.labels[lab == old])
        np.testing.assert_array_equal(res.labels == new, lab == old)
    from scipy import ndimage as ndi

    g = res.labels == np.unique(res.labels[lab == 2])[-1]
    assert g.sum() == by[2]["voxels"] and ndi.label(g)[1] == 1 and not (g & (lab > 2)).any()


def test_targets_are_drawn_inside_the_scan_typical_set(snow_sample):
    """Repair targets lie above the shape test's log-density threshold (a target in the tail would leave
    the repaired grain an outlier): drawn as the sampler draws, some would not (3.4 % of a 3000-grain
    pack's repair targets were, measured)."""
    from grainforge.mismatch import shape_threshold
    from grainforge.refine.passes import _target

    rng = np.random.default_rng(5)
    thr = shape_threshold(snow_sample)
    vols = np.quantile(snow_sample.values("volume"), [0.01, 0.05, 0.5, 0.95])  # the tail is widest for small grains
    names = snow_sample.shape_names
    got = [_target(snow_sample, float(v), thr, rng) for v in vols for _ in range(20)]
    X = np.array([[t[k] for k in names] for t in got])
    assert (snow_sample.logpdf(X) >= thr).all()
    np.testing.assert_array_equal(X[:, 0], np.repeat(vols, 20))
    plain = snow_sample.draw(1000, size=float(vols[0]), rng=rng)
    assert (snow_sample.logpdf(plain.matrix(names)) < thr).mean() > 0.01  # the tail the rule avoids (3.5 %)


def test_judging_a_pass_flags_seams_and_walls_as_with_labels_does(generated):
    from grainforge.generate import seam_flags, wall_flags
    from grainforge.refine.passes import _Grid

    pack, before = generated
    from scipy import ndimage as ndi

    grid = _Grid(pack, before.error_map)
    lab = pack.labels.copy()
    lab[lab % 3 == 0] = 0  # some grains only, as a pass judges
    which = [g for g in range(1, int(lab.max()) + 1) if g % 3]
    seam, wall = grid.flags(lab, ndi.find_objects(lab), which)
    np.testing.assert_array_equal(seam, seam_flags(lab, pack.seam))
    np.testing.assert_array_equal(wall, wall_flags(lab, pack.mask))
    assert seam.any() and wall.any() and not wall.all()


def test_regrow_gives_a_placed_grain_its_voxels_back_in_the_free_space_only():
    """regrow: a grain that placing shrank grows back to the count asked, only into free voxels, in one piece,
    an outward offset of its surface (first where it is most enclosed by itself); never past the count."""
    from scipy import ndimage as ndi

    from grainforge.refine import regrow

    free = np.ones((24, 24, 24), bool)
    free[:, :, 17:] = False  # a neighbour's voxels
    grain = np.zeros(free.shape, bool)
    grain[6:16, 6:16, 6:16] = True
    small = ndi.binary_erosion(grain)  # placing cost it its outer layer
    out = regrow(small, free, int(grain.sum()))
    assert out.sum() == grain.sum() and not (out & ~free).any() and (out >= small).all()
    assert ndi.label(out)[1] == 1
    # an offset of its surface, not a spike: within two voxels of it, nearly the layer it lost
    assert (ndi.distance_transform_edt(~small)[out] <= 2.0).all() and (out & grain).sum() >= 0.95 * grain.sum()
    assert np.array_equal(regrow(grain, free, int(grain.sum())), grain)  # nothing to give back
    trimmed = regrow(grain, free, int(small.sum()) + 5)  # a repair that rounds up: its most exposed voxels go
    assert trimmed.sum() == small.sum() + 5 and (trimmed >= small).all() and ndi.label(trimmed)[1] == 1
    assert regrow(small, free, int(small.sum()) + 10).sum() == small.sum() + 10
    # hemmed in: it takes what free space there is around it and no more
    tight = np.zeros(free.shape, bool)
    tight[5:17, 5:17, 5:17] = True
    boxed = regrow(small, tight, 10 * int(grain.sum()))
    assert not (boxed & ~tight).any() and boxed.sum() < 10 * grain.sum()


def test_repaired_grains_keep_their_voxel_count(snow_sample, generated):
    """refine(keep_volume=True), the default: every repaired grain not cut by the wall ends with at most its
    voxels and, over the pass, loses far fewer than without (placing steps and shrinks it)."""
    pack, before = generated
    kept = refine(snow_sample, pack, before, rng=1, passes=1)
    lossy = refine(snow_sample, pack, before, rng=1, passes=1, keep_volume=False)

    def lost(res, at_most: bool):
        written = [r for r in res.repairs if not r["kept"] and not r.get("shrunk") and not r.get("dropped")]
        if at_most:  # without keep_volume a rasterised repair may round up past its count
            assert all(r["voxels"] <= r["voxels_before"] for r in written)
        return sum(r["voxels_before"] - r["voxels"] for r in written), sum(r["voxels_before"] for r in written)

    (a, n_a), (b, n_b) = lost(kept, True), lost(lossy, False)
    assert b > 0.05 * n_b  # placing costs the repairs voxels ...
    assert a < 0.25 * b and a < 0.02 * n_a  # ... given back
    assert np.count_nonzero(kept.labels) > np.count_nonzero(lossy.labels)
