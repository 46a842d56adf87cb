"""Error against run time: the benchmark's points are measured, its JSON has the shape the report reads,
and the report places a run on the curves."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "tradeoffs.json"
STAGES = ("generate", "generate_2d", "refine", "bodies", "settle", "flow")


def _check_shape(data, *, min_settings):
    assert set(data) >= {"date", "machine", "command", "scan", "stages"}
    for stage, res in data["stages"].items():
        assert res["knobs"], stage
        longest = max(len(k["points"]) for k in res["knobs"])
        assert longest >= min_settings, (stage, longest)
        for knob in res["knobs"]:
            defaults = [p for p in knob["points"] if p["default"]]
            assert len(defaults) == 1 and defaults[0]["setting"] == knob["default"], (stage, knob["knob"])
            for p in knob["points"]:
                assert set(p) == {"setting", "seconds", "cost", "errors", "default"}
                assert math.isfinite(p["seconds"]) and math.isfinite(p["cost"]) and p["seconds"] >= 0
                assert p["errors"] and all(math.isfinite(v) for v in p["errors"].values()), (stage, p)
                # a point that ran measured its time (only "no refine pass" costs nothing)
                assert p["seconds"] > 0 or (stage == "refine" and p["setting"] == 0)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("tradeoffs")
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "tradeoffs.py"),
            "--quick",
            "--out",
            str(out),
            "--stages",
            "generate",
            "refine",
            "bodies",
            "flow",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, json.loads((out / "tradeoffs.json").read_text()), proc.stdout


@pytest.mark.slow  # the quick benchmark run: 26 s
def test_quick_run_writes_measured_points_and_figures(quick):
    out, data, stdout = quick
    _check_shape(data, min_settings=2)
    assert set(data["stages"]) == {"generate", "refine", "bodies", "flow"}
    for stage in data["stages"]:
        assert (out / f"tradeoffs_{stage}.png").stat().st_size > 5000
        assert f"### {stage}" in stdout
    # the numbers move with the knob: more spheres, a truer clump and more seconds per grain of DEM cost
    b = {p["setting"]: p for p in data["stages"]["bodies"]["knobs"][0]["points"]}
    assert b[10]["errors"]["imprecision_median"] < b[5]["errors"]["imprecision_median"]
    assert b[10]["errors"]["dem_cost"] > b[5]["errors"]["dem_cost"]
    # refine: a pass repairs something, so the defective share after one pass is below the generated pack's
    r = {p["setting"]: p for p in data["stages"]["refine"]["knobs"][0]["points"]}
    assert r[1]["errors"]["defective_after"] < r[0]["errors"]["defective_after"]


@pytest.mark.slow  # the quick benchmark run
def test_quick_generate_point_is_the_pack_the_stage_makes(quick):
    """The default point's errors are those of the pack `generate` makes with those settings (same seed, same
    pack bit for bit), measured here independently of the benchmark."""
    import grainforge.data
    from grainforge.generate import cylinder_mask, generate
    from grainforge.metrics import s2_max_abs_error
    from grainforge.sample import from_segmentation
    from grainforge.segment import segment

    _, data, _ = quick
    knob = data["stages"]["generate"]["knobs"][0]
    point = next(p for p in knob["points"] if p["default"])
    sample = from_segmentation(segment(grainforge.data.snow()))
    grid = cylinder_mask(tuple(data["stages"]["generate"]["grid"]))
    pack = generate(sample, grid, rng=1, template=32, overlap=8, k=4, levels=2, resimulate=True)
    solid = pack.labels > 0
    porosity = 1 - solid[grid].mean()
    assert abs(point["errors"]["porosity_error"] - abs(porosity - (1 - sample.solid_fraction))) < 1e-9
    d_med = float(np.median(sample.values("equivalent_diameter")))
    s2 = s2_max_abs_error(sample.labels > 0, solid, max_lag=int(np.ceil(3 * d_med)), mask_b=grid)
    assert abs(point["errors"]["s2_max_abs_error"] - s2) < 1e-9
    assert point["cost"] == pytest.approx(point["seconds"] / (grid.sum() / 1e6))


def test_committed_curves_cover_every_stage():
    """benchmarks/results/tradeoffs.json, which docs/benchmarks.md shows: every stage, four settings or more on
    a knob of each (the 2D generate and flow included, and benchmarks/mechanics.py's study), all finite, the
    default marked once per knob."""
    data = json.loads(RESULTS.read_text())
    assert not data["quick"]
    assert set(data["stages"]) == set(STAGES) | {"study"}
    _check_shape(data, min_settings=4)


def test_report_places_the_run_on_the_curves(tmp_path, quick):
    from grainforge.report import scene_tradeoffs, write_report

    _, data, _ = quick
    summary = {
        "plan": ["generate", "bodies"],
        "generate": {"seconds": 12.0, "simulation_seconds": 10.0, "container_voxels": 2_000_000, "ndim": 3},
        "pack": {"s2_max_abs_error": 0.02},
        "bodies": {"seconds": 30.0, "count": 600, "precision_median": 0.8},
    }
    here = scene_tradeoffs(summary)
    assert here["generate"] == {"cost": 5.0, "error": 0.02, "seconds": 10.0}
    assert here["bodies"]["cost"] == pytest.approx(0.05) and here["bodies"]["error"] == pytest.approx(0.2)
    page = write_report(tmp_path, summary, tradeoffs=data).read_text()
    assert "## Error against run time" in page and "report/tradeoffs.png" in page
    assert (tmp_path / "report" / "tradeoffs.png").stat().st_size > 5000
    # a generate stage cached without its container's size: the pack given to the page says it
    from types import SimpleNamespace

    cached = {**summary, "generate": {"seconds": 12.0, "simulation_seconds": 10.0}}
    pack = SimpleNamespace(mask=np.ones((100, 100, 100), bool), labels=np.zeros((100, 100, 100), np.int32))
    page = write_report(tmp_path / "cached", cached, packs=[pack], tradeoffs=data).read_text()
    assert "| generate | 10 | 10 seconds per million container voxels |" in page
    # without curves the section still gives the seconds and errors, and says where the curves come from
    (tmp_path / "none").mkdir()
    page = write_report(tmp_path / "none", summary).read_text()
    assert "benchmarks/tradeoffs.py" in page and "tradeoffs.png" not in page


def test_scene_names_a_missing_curves_file(tmp_path):
    from grainforge.errors import SceneError
    from grainforge.scene import parse_scene

    scene = {
        "output": str(tmp_path / "out"),
        "outputs": ["report"],
        "input": {"path": "grainforge:snow"},
        "report": {"tradeoffs": "nowhere.json"},
    }
    with pytest.raises(SceneError, match="tradeoffs"):
        parse_scene(scene)
