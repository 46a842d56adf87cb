"""The report page (the validation issue): written after a scene's stages, rebuilt by ``grainforge report OUT``."""

import json

import numpy as np
import pytest

from grainforge import containers
from grainforge.bodies import build_bodies, moved
from grainforge.cli import main
from grainforge.report import render_settled
from grainforge.scene import run
from grainforge.settle import cloud

from test_scene import npy_scene

pytest.importorskip("matplotlib", reason="the render extra is not installed")


def _png(path):
    import matplotlib.image as mpimg

    return mpimg.imread(path)


def test_report_page_from_a_scene_and_rebuilt_from_the_cache(tmp_path, small_snow_npy):
    pytest.importorskip("porespy", reason="the flow extra is not installed")
    extra = (
        '[generate]\nshape = [48, 60, 60]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
        "[flow]\nunit = 1e-3\nsubvolume = 0\n"
    )
    scene = npy_scene(tmp_path, small_snow_npy, ["flow", "defects", "report"], extra)
    summary = run(scene)
    out = tmp_path / "out"
    page = out / "report.md"
    assert summary["report"]["path"] == str(page)
    text = page.read_text()
    for stage in ("segment", "generate", "mismatch", "flow"):
        assert f"| {stage} |" in text
    assert "## Permeability" in text and f"{summary['flow']['k_scan']['z']:.3g}" in text
    for name in ("statistics", "grains", "pack", "error_map"):
        assert f"(report/{name}.png)" in text
        img = _png(out / "report" / f"{name}.png")
        assert img.shape[0] > 200 and img[..., :3].std() > 0.05  # a picture, not a blank canvas
    assert "settled_3d" not in text  # nothing settled in this scene
    assert {"report.md", "report/"} <= set(summary["files"])
    # rebuilt from the cached stages: nothing reruns
    page.unlink()
    assert main(["report", str(out), "-q"]) == 0
    assert page.read_text() == text.replace("| False |", "| True |")
    assert json.loads((out / "summary.json").read_text())["generate"]["cached"]
    # and again with the page there and every stage cached: the page is written again, not skipped
    assert main(["report", str(out), "-q"]) == 0
    assert page.read_text() == text.replace("| False |", "| True |")
    assert "![error against run time](report/tradeoffs.png)" in text  # the checkout's curves found


def test_report_of_a_folder_that_is_not_an_output(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no summary.json" in capsys.readouterr().err


def test_render_settled_pack_in_3d(snow_segmentation, tmp_path):
    pytest.importorskip("pyvista", reason="the render extra is not installed")
    lab = snow_segmentation.labels
    keep = np.argsort(np.bincount(lab.ravel())[1:])[-12:] + 1
    bodies = build_bodies(np.where(np.isin(lab, keep), lab, 0), spacing=1.0, spheres=6, mesh_faces=None, workers=1)
    cyl = containers.cylinder(40.0, 60.0)
    poses, _ = cloud(bodies, cyl, rng=2)
    path = render_settled(moved(bodies, poses), cyl, tmp_path / "pack.png", window=(300, 300))
    img = _png(path)
    assert img.shape[:2] == (300, 300)
    coloured = np.ptp(img[..., :3], axis=2) > 0.1  # the tab20 colours of the bodies, on white and grey
    assert coloured.mean() > 0.02


def test_report_band_over_further_realizations(tmp_path, small_snow_npy, monkeypatch):
    """[report] realizations = 3: the report stage generates two more packs with the [generate] settings and
    the next seeds, and the page's statistics are drawn over all three (a band); 0 is refused before any work."""
    import grainforge.generate.run as G
    import grainforge.report.page as R
    from grainforge.errors import SceneError
    from grainforge.generate import Pack
    from grainforge.scene import parse_scene

    judged = []  # relabel "auto": each pack named both ways and judged by its shapes
    real_auto = G.name_grains_auto
    monkeypatch.setattr(G, "name_grains_auto", lambda *a, **kw: (judged.append(1), real_auto(*a, **kw))[1])
    seen = []
    real = R.plot_statistics
    monkeypatch.setattr(
        R,
        "plot_statistics",
        lambda sample, packs, path, **kw: (seen.append(list(packs)), real(sample, packs, path, **kw))[1],
    )
    extra = (
        '[generate]\nshape = [40, 48, 48]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 5\n'
        "[report]\nrealizations = 3\n"
    )
    summary = run(npy_scene(tmp_path, small_snow_npy, ["pack_figure", "report"], extra))
    assert summary["report"]["realizations"] == 3 and summary["report"]["realizations_seconds"] > 0
    assert len(seen) == 1 and len(seen[0]) == 3
    main_pack, *more = seen[0]
    # relabel = "auto": the generate stage judged the naming once; the further packs take the one it kept
    assert len(judged) == 1 and main_pack.relabel in ("resegment", "pasted")
    assert all(p.relabel == main_pack.relabel for p in more)
    assert all(p.labels.shape == main_pack.labels.shape for p in more)
    assert not np.array_equal(more[0].labels, main_pack.labels) and not np.array_equal(more[0].labels, more[1].labels)
    cache = next((tmp_path / "out" / ".cache").glob("report-*"))
    assert np.array_equal(Pack.load(cache / "pack_2.npz").labels, more[1].labels)
    with pytest.raises(SceneError, match="realizations = 0: must be at least 1"):
        parse_scene(npy_scene(tmp_path, small_snow_npy, ["report"], "[report]\nrealizations = 0\n"))
