"""Flow (the validation issue): permeability by PoreSpy's SNOW2 network and OpenPNM's Stokes flow.

The known answer: a simple cubic array of touching spheres of radius a has k = a^2 / (4.5 phi_s K) with
phi_s = pi / 6 and the dimensionless drag K = 42.14 (Zick and Homsy 1982, J. Fluid Mech. 115, 13-26).
The check's tolerance is the accuracy the validation needs (15 %, the issue's target for packs
against the scan): a method no better than that could not tell a good pack from a bad one.
"""

import json

import numpy as np
import pytest

from grainforge import flow
from grainforge.errors import InputError

pytest.importorskip("porespy", reason="the flow extra (porespy, openpnm) is not installed")
pytest.importorskip("openpnm", reason="the flow extra (porespy, openpnm) is not installed")


def cubic_array(a: int, cells: int) -> np.ndarray:
    """Pore space of ``cells``^3 touching spheres of radius ``a`` voxels on a simple cubic lattice."""
    n = 2 * a * cells
    z, y, x = (np.mgrid[:n, :n, :n] + 0.5) % (2 * a) - a
    return x**2 + y**2 + z**2 >= a**2


def test_simple_cubic_array_matches_zick_and_homsy():
    a, voxel = 15, 1e-5
    pore = cubic_array(a, 4)
    res = flow.permeability(pore, spacing=voxel)
    exact = (a * voxel) ** 2 / (4.5 * (np.pi / 6) * 42.14)
    assert set(res.k) == {"z", "y", "x"}
    for axis, k in res.k.items():
        assert k == pytest.approx(exact, rel=0.15), axis
    assert abs(res.porosity - (1 - np.pi / 6)) < 0.01  # voxelised spheres
    assert res.pores > 64 and res.throats > res.pores and res.method == flow.METHOD


def test_permeability_scales_with_the_voxel_area_and_closes_with_a_wall():
    pore = cubic_array(8, 3)
    k1 = flow.permeability(pore, spacing=1.0, axes=(0,)).k["z"]
    k2 = flow.permeability(pore, spacing=2e-4, axes=(0,)).k["z"]
    assert k2 / k1 == pytest.approx(4e-8, rel=1e-9)
    walled = pore.copy()
    walled[20:23] = False  # a solid slab across axis 0: nothing flows along z, all flows along y and x
    res = flow.permeability(walled, spacing=1.0)
    assert res.k["z"] == 0.0 and res.k["y"] > 0 and res.k["x"] > 0


def test_inscribed_box_of_a_cylinder():
    z, y, x = np.mgrid[:30, :60, :60]
    cyl = (y - 29.5) ** 2 + (x - 29.5) ** 2 <= 30**2
    box = flow.inscribed_box(cyl)
    assert cyl[box].all()
    side = box[1].stop - box[1].start
    assert box[0] == slice(0, 30) and 60 / np.sqrt(2) - 3 <= side <= 60 / np.sqrt(2) + 1
    assert flow.inscribed_box(np.ones((10, 10, 10), bool)) == (slice(0, 10),) * 3
    with pytest.raises(InputError, match="no true voxel"):
        flow.inscribed_box(np.zeros((10, 10, 10), bool))


@pytest.mark.parametrize(
    "pore, spacing, match",
    [
        (np.zeros((20, 20, 20), bool), 1.0, "no void"),
        (np.ones((20, 20, 20), bool), 1.0, "no solid"),
        (np.arange(8000).reshape(20, 20, 20), 1.0, "labels"),
        (np.ones((20, 20, 20), float), 1.0, "dtype"),
        (np.ones((20, 20), bool), 1.0, "3D"),
        (cubic_array(5, 2), float("nan"), "spacing"),
        (cubic_array(5, 2), (1.0, 1.0, 2.0), "cubic voxels"),
    ],
)
def test_bad_input(pore, spacing, match):
    with pytest.raises(InputError, match=match):
        flow.permeability(pore, spacing=spacing)


def test_flow_scene_reports_scan_and_pack_permeability(tmp_path, small_snow_npy):
    from grainforge.scene import run

    from test_scene import npy_scene

    extra = (
        '[generate]\nshape = [48, 60, 60]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
        "[flow]\nunit = 1e-3\nsubvolume = 40\n"
    )
    summary = run(npy_scene(tmp_path, small_snow_npy, ["flow"], extra))
    assert summary["plan"] == ["input", "segment", "generate", "flow"]
    f = summary["flow"]
    assert f["method"] == flow.METHOD and f["source"] == "pack"  # no refine in the scene: as generated
    for axis in ("z", "y", "x"):
        assert f["k_scan"][axis] > 0 and f["k_pack"][axis] > 0
        assert f["k_rel_error"][axis] == pytest.approx(f["k_pack"][axis] / f["k_scan"][axis] - 1)
        assert 0 <= f["k_scan_cv"][axis] < 1
    # 1 mm voxels, grains about 14 mm: Kozeny-Carman puts k of such a bed near 1e-7 m^2
    assert 1e-8 < f["k_scan"]["z"] < 1e-6
    assert f["pack_box"][0] == 48 and f["pack_box"][1] < 60  # the box inside the cylinder
    saved = json.loads((tmp_path / "out" / "flow.json").read_text())
    assert len(saved["k_scan_subvolumes"]["z"]["values"]) == 8


def test_flow_scene_measures_the_refined_pack_when_asked(tmp_path, small_snow_npy):
    """[flow] source = 'refined' measures the pack after refine (the pack bodies are built from), not the
    pack as generated: its porosity is the refined labels' in the box inside the cylinder."""
    import tifffile

    from grainforge.scene import run

    from test_scene import npy_scene

    extra = (
        '[generate]\nshape = [48, 60, 60]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
        '[flow]\nunit = 1e-3\nsubvolume = 0\nsource = "refined"\n'
    )
    summary = run(npy_scene(tmp_path, small_snow_npy, ["flow", "refined_pack"], extra))
    plan = summary["plan"]
    assert "refine" in plan and plan.index("refine") < plan.index("flow")
    f = summary["flow"]
    assert f["source"] == "refined"
    refined = tifffile.imread(tmp_path / "out" / "refined_labels.tif")
    from grainforge.generate import cylinder_mask

    box = flow.inscribed_box(cylinder_mask(refined.shape))
    assert f["porosity_pack"] == pytest.approx(float(np.mean(refined[box] == 0)), abs=1e-12)


def test_flow_source_is_checked_before_work(tmp_path, small_snow_npy):
    from grainforge.errors import SceneError
    from grainforge.scene import run

    from test_scene import npy_scene

    with pytest.raises(SceneError, match=r"\[flow\] source"):
        run(npy_scene(tmp_path, small_snow_npy, ["flow"], '[flow]\nsource = "settled"\n'))
    assert not (tmp_path / "out" / "flow.json").exists()
