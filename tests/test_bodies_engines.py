"""The bodies issue's acceptance in the real engines: YADE and LIGGGHTS load the clump and template
files grainforge wrote and integrate the grain's own mass and inertia (relative error below 1 %)."""

import numpy as np
import pytest
from scipy import ndimage as ndi

from grainforge.bodies import BodySet, body_from_mask
from grainforge.engines import liggghts_body_check, yade_body_check, yade_frame_errors

from conftest import require_engine

pytestmark = pytest.mark.engine


@pytest.fixture(scope="module")
def snow_bodies(snow_segmentation):
    """Three real snow grains of different sizes, 0.1 mm voxels, set apart along x."""
    lab = snow_segmentation.labels
    objs = ndi.find_objects(lab)
    sizes = np.bincount(lab.ravel())[1:]
    picks = [int(np.argsort(sizes)[k]) for k in (len(sizes) // 4, len(sizes) // 2, len(sizes) - 3)]
    out = []
    for n, i in enumerate(picks):
        sl = objs[i]
        off = np.array([s.start for s in sl]) * 1e-4 + np.array([0.0, 0.0, 0.01 * n])
        out.append(body_from_mask(lab[sl] == i + 1, spacing=1e-4, label=i + 1, offset=off))
    return BodySet.from_bodies(out, spacing=(1e-4,) * 3)


def test_yade_integrates_the_exact_mass_and_inertia(snow_bodies, tmp_path):
    require_engine("yade")
    res = yade_body_check(snow_bodies, tmp_path / "exact", density=2650.0)
    predicted = yade_frame_errors(snow_bodies)
    assert len(res) == len(snow_bodies)
    for i, (r, n) in enumerate(zip(res, np.bincount(snow_bodies.sphere_body))):
        assert r["members"] == n  # the grain's spheres; the six ghosts are not counted
        assert r["mass_error"] < 1e-9
        # the ghost members put YADE's frame on the grain's: its own inertia and centre, every grain
        assert r["inertia_error"] < 1e-6 and r["centre_offset_over_deq"] < 1e-9
        assert predicted["inertia_error"][i] < 1e-9


def test_yade_balanced_members_are_predicted_and_exact_for_a_large_grain(snow_bodies, tmp_path):
    require_engine("yade")
    res = yade_body_check(snow_bodies, tmp_path / "balanced", density=2650.0, frame="balance")
    predicted = yade_frame_errors(snow_bodies, frame="balance")
    for i, r in enumerate(res):
        assert r["mass_error"] < 1e-9
        # grainforge predicts what YADE integrates
        assert r["inertia_error"] == pytest.approx(predicted["inertia_error"][i], abs=2e-3)
        assert r["centre_offset_over_deq"] == pytest.approx(predicted["centre_offset_over_deq"][i], abs=2e-3)
    # the largest grain, a clump whose members span it: the grain's own inertia and centre
    assert res[-1]["inertia_error"] < 0.01 and res[-1]["centre_offset_over_deq"] < 0.01


@pytest.mark.parametrize("spheres", [8, pytest.param(20, marks=pytest.mark.slow)])
def test_yade_frame_is_the_grains_for_every_snow_grain(snow_segmentation, spheres):
    """The prediction over every snow grain: with ghost members every clump's frame is the grain's; the
    density balance alone leaves an error where members cluster in a grain's thick part."""
    from grainforge.bodies import build_bodies

    bodies = build_bodies(snow_segmentation.labels, spacing=1.0, spheres=spheres, mesh_faces=None)
    exact = yade_frame_errors(bodies)
    assert exact["inertia_error"].max() < 1e-8 and exact["centre_offset_over_deq"].max() < 1e-9
    bal = yade_frame_errors(bodies, frame="balance")
    assert np.median(bal["inertia_error"]) < 0.01
    assert bal["inertia_error"].max() > 0.01  # why the ghosts are the default


def test_yade_without_balanced_members_puts_the_clump_frame_off_the_grain(snow_bodies, tmp_path):
    """Why add_bodies corrects the frame: YADE's own (the spheres') misplaces the centre and leaves an
    inertia error of several percent on real grains."""
    require_engine("yade")
    plain = yade_body_check(snow_bodies, tmp_path / "plain", frame="spheres")
    assert max(r["inertia_error"] for r in plain) > 0.01
    assert max(r["centre_offset_over_deq"] for r in plain) > 0.01
    assert all(r["mass_error"] < 1e-9 for r in plain)  # the mass itself is set either way


def test_liggghts_integrates_the_exact_mass_and_inertia(snow_bodies, tmp_path):
    require_engine("liggghts")
    res = liggghts_body_check(snow_bodies, tmp_path)
    assert len(res) == len(snow_bodies)
    for r in res:
        assert r["mass_error"] < 1e-5  # the dump prints 6 digits
        assert r["inertia_error"] < 0.01
