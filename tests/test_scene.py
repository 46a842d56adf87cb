import json
import subprocess
import sys
import textwrap

import pytest

from grainforge.errors import InputError, SceneError
from grainforge.scene import parse_scene, plan, run


def write_scene(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def npy_scene(tmp_path, npy, outputs, extra="", *, few=True):
    """A scene reading ``npy`` (beside the scene) into ``tmp_path/out``.

    ``few``: the fast 60^3 crop holds 15 whole grains, fewer than a shape distribution needs, so the
    scene says ``[segment] allow_few_grains = true`` (the segment stage stops otherwise)."""
    if few:
        if "[segment]\n" in extra:
            extra = extra.replace("[segment]\n", "[segment]\nallow_few_grains = true\n", 1)
        else:
            extra = extra + "\n[segment]\nallow_few_grains = true\n"
    return write_scene(
        tmp_path,
        f'output = "out"\noutputs = {json.dumps(outputs)}\n'
        f'[input]\npath = "{npy.name}"\nspacing = [1.0, 1.0, 1.0]\n{extra}',
    )


@pytest.fixture()
def descriptors_scene(tmp_path, small_snow_npy):
    return npy_scene(tmp_path, small_snow_npy, ["descriptors"])


def test_descriptors_only_runs_input_and_segment_without_pyvista_or_fcl(descriptors_scene):
    code = textwrap.dedent(f"""
        import json, sys
        from grainforge.scene import run
        s = run({str(descriptors_scene)!r})
        print(json.dumps({{"plan": s["plan"], "mods": [m for m in ("pyvista", "fcl", "matplotlib", "vtk")
                                                      if m in sys.modules]}}))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["plan"] == ["input", "segment"]
    assert res["mods"] == []
    outdir = descriptors_scene.parent / "out"
    assert sorted(p.name for p in outdir.iterdir() if not p.name.startswith(".")) == ["grains.csv", "summary.json"]


def test_second_run_is_all_cached_and_one_changed_parameter_reruns_what_depends_on_it(tmp_path, small_snow_npy):
    scene = npy_scene(tmp_path, small_snow_npy, ["labels", "descriptors", "figure"])
    first = run(scene)
    assert [first[s]["cached"] for s in first["plan"]] == [False, False, False]
    assert first["plan"] == ["input", "segment", "report"]
    second = run(scene)
    assert all(second[s]["cached"] for s in second["plan"])
    assert second["sample"] == first["sample"]
    assert all(s.cached for s in plan(parse_scene(scene)))

    scene.write_text(scene.read_text().replace("[segment]\n", "[segment]\nh = 1.0\n"))
    third = run(scene)
    assert third["input"]["cached"] and not third["segment"]["cached"] and not third["report"]["cached"]
    assert third["sample"]["grains"] < first["sample"]["grains"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["sample"]["grains"] == third["sample"]["grains"]
    for key in ("grains", "solid_fraction", "border_grains"):
        assert key in summary["sample"]
    for stage in ("input", "segment", "report"):
        assert summary[stage]["seconds"] > 0
    assert (tmp_path / "out" / "sample.png").stat().st_size > 10_000


def test_changed_input_file_invalidates_the_cache(tmp_path, small_snow_npy):
    import numpy as np

    scene = npy_scene(tmp_path, small_snow_npy, ["descriptors"])
    run(scene)
    data = np.load(small_snow_npy)
    np.save(small_snow_npy, data[:, :, ::-1].copy())
    steps = plan(parse_scene(scene))
    assert [s.cached for s in steps] == [False, False]


def test_failed_stage_leaves_no_cache_entry_and_no_outputs(tmp_path, small_snow_npy):
    scene = npy_scene(tmp_path, small_snow_npy, ["labels"], "[segment]\nthreshold = 1e9\n")
    with pytest.raises(InputError, match="empty: no solid voxel"):
        run(scene)
    cache = tmp_path / "out" / ".cache"
    assert not any(p.name.startswith("segment") and (p / "done.json").exists() for p in cache.iterdir())
    assert not (tmp_path / "out" / "labels.tif").exists()
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.parametrize(
    "text, message",
    [
        (
            'outputs = ["labels"]\n[input]\npath = "x.npy"\n[segmnet]\nh = 1',
            r"unknown key or stage 'segmnet'; allowed:.*segment",
        ),
        (
            'output = "o"\n[input]\npath = "x.npy"\n[segment]\nthreshhold = 3',
            r"unknown key 'threshhold' in \[segment\]; allowed: threshold",
        ),
        ('output = "o"\noutputs = ["lables"]\n[input]\npath = "x.npy"', r"unknown output 'lables'; allowed: labels"),
        (
            'output = "o"\n[input]\npath = "x.npy"\n[segment]\nh = "high"',
            r"\[segment\] h = 'high': must be 'auto' or a number",
        ),
        (
            'output = "o"\n[input]\npath = "x.npy"\n[segment]\ndenoise = true',
            r"\[segment\] denoise = True: expected str or int",
        ),
        ('output = "o"\n[input]\nspacing = 1.0', r"\[input\] path is required"),
        ('[input]\npath = "x.npy"', r"output \(the output folder\) is required"),
        ('output = "o"\n[input]\npath = "x.npy"\n[refine]\nsteps = 3', r"unknown key 'steps' in \[refine\]"),
        ('output = "o"\n[input\npath = 1', r"not valid TOML"),
    ],
)
def test_scene_errors_name_the_problem(tmp_path, text, message):
    path = write_scene(tmp_path, text)
    with pytest.raises(SceneError, match=message):
        parse_scene(path)


def test_missing_scene_and_missing_input(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        parse_scene(tmp_path / "nope.toml")
    scene = write_scene(tmp_path, 'output = "o"\n[input]\npath = "missing.tif"\n')
    with pytest.raises(InputError, match="missing.tif: no such file"):
        plan(parse_scene(scene))


def test_cli_plan_run_and_errors(tmp_path, descriptors_scene, small_snow_npy):
    exe = [sys.executable, "-m", "grainforge.cli"]
    p = subprocess.run(exe + ["plan", str(descriptors_scene)], capture_output=True, text=True)
    assert p.returncode == 0 and "input" in p.stdout and "run" in p.stdout
    r = subprocess.run(exe + ["run", "-q", str(descriptors_scene)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "grains.csv" in r.stdout and "solid fraction" in r.stdout
    p = subprocess.run(exe + ["plan", str(descriptors_scene)], capture_output=True, text=True)
    assert p.stdout.count("cached") == 2
    bad = write_scene(tmp_path, 'output = "o"\n[input]\npath = "x.npy"\n[segment]\nhh = 1\n', "bad.toml")
    e = subprocess.run(exe + ["run", str(bad)], capture_output=True, text=True)
    assert e.returncode == 2 and "unknown key 'hh' in [segment]" in e.stderr
    i = subprocess.run(exe + ["info", str(small_snow_npy)], capture_output=True, text=True)
    info = json.loads(i.stdout)
    assert info["shape"] == [60, 60, 60] and 0.4 < info["solid_fraction"] < 0.8


def test_example_scene_is_valid():
    from pathlib import Path

    scene = parse_scene(Path(__file__).parent.parent / "examples" / "snow.toml")
    # the demo: the whole pipeline as it exists
    assert {"labels", "descriptors", "pack", "clumps", "templates", "settled_pack", "check"} <= set(scene.outputs)
    assert [st.stage for st in plan(scene)] == [
        "input",
        "segment",
        "generate",
        "report",
        "mismatch",
        "refine",
        "bodies",
        "settle",
        "check",
        "export",
        "flow",
        "study",
    ]
    assert {"yade_deck", "liggghts_deck", "vtk", "flow", "defects", "refined_pack", "report"} <= set(scene.outputs)
    assert {"study", "study_curve", "study_figure", "study_deck"} <= set(scene.outputs)  # the demo's triaxial
    assert scene.params["bodies"]["source"] == "refined"  # the demo's DEM bodies are the repaired grains
    only = parse_scene(Path(__file__).parent.parent / "examples" / "describe_only.toml")
    assert [st.stage for st in plan(only)] == ["input", "segment"]


def test_generate_scene_in_a_cylinder(tmp_path, small_snow_npy):
    import numpy as np
    import tifffile

    extra = '[generate]\nshape = [40, 50, 50]\ncontainer = "cylinder"\ntemplate = 20\noverlap = 6\nseed = 3\n'
    scene = npy_scene(tmp_path, small_snow_npy, ["pack", "seams", "pack_figure"], extra)
    first = run(scene)
    assert first["plan"] == ["input", "segment", "generate", "report"]
    for key in ("grains", "porosity", "s2_max_abs_error", "ks"):
        assert key in first["pack"]
    assert set(first["pack"]["ks"]) == {"volume", "sphericity", "elongation", "flatness", "convexity"}
    assert first["generate"]["patches"] > 0 and first["generate"]["seconds"] > 0
    assert abs(first["pack"]["porosity"] - first["pack"]["scan_porosity"]) < 0.06
    out = tmp_path / "out"
    labels = tifffile.imread(out / "pack_labels.tif")
    assert labels.shape == (40, 50, 50) and labels.max() == first["pack"]["grains"]
    assert labels[:, 0, 0].max() == 0  # the corners are outside the cylinder
    assert (out / "pack.png").stat().st_size > 20_000 and (out / "seams.tif").is_file()
    assert not (out / "labels.tif").exists()  # not asked for
    # a changed generation parameter reruns generation (and the figure), not segmentation
    scene.write_text(scene.read_text().replace("seed = 3", "seed = 4"))
    second = run(scene)
    assert second["segment"]["cached"] and not second["generate"]["cached"]
    assert not np.array_equal(tifffile.imread(out / "pack_labels.tif"), labels)
    third = run(scene)
    assert all(third[s]["cached"] for s in third["plan"])


def test_generate_scene_errors(tmp_path, small_snow_npy):
    scene = npy_scene(tmp_path, small_snow_npy, ["pack"], "[generate]\nshape = [40, 50]\n")
    with pytest.raises(SceneError, match=r"\[generate\] shape must be 3 positive integers"):
        run(scene)
    scene = npy_scene(tmp_path, small_snow_npy, ["pack"], '[generate]\nshape = [40, 50, 50]\ncontainer = "sphere"\n')
    with pytest.raises(SceneError, match="container must be 'box' or 'cylinder'"):
        run(scene)


def test_readme_scene_example_is_a_valid_scene():
    import re
    import tomllib
    from pathlib import Path

    text = (Path(__file__).parent.parent / "README.md").read_text()
    block = re.search(r"## Scene reference.*?```toml\n(.*?)```", text, re.S).group(1)
    scene = parse_scene(tomllib.loads(block), output=Path("/nonexistent/out"))
    stages = [st.stage for st in plan(scene)]
    assert set(stages) == {
        "input",
        "segment",
        "generate",
        "report",
        "mismatch",
        "refine",
        "bodies",
        "settle",
        "check",
        "export",
        "flow",
    }
    assert stages.index("settle") < stages.index("check") and stages.index("bodies") < stages.index("settle")
    assert stages.index("settle") < stages.index("export")
    assert scene.params["export"]["formats"] == ["yade", "liggghts", "vtk"]
    assert scene.params["generate"]["container"] == "cylinder"
    assert scene.params["settle"]["engine"] == "yade" and scene.params["bodies"]["source"] == "pack"


def test_bodies_scene_from_the_scan_writes_engine_files_and_summary(tmp_path, small_snow_npy):
    scene = npy_scene(
        tmp_path,
        small_snow_npy,
        ["clumps", "templates", "meshes", "body_errors", "summary"],
        '[bodies]\nsource = "scan"\nspheres = 10\nmesh_faces = 300\nworkers = 1\n',
    )
    s = run(scene)
    assert s["plan"] == ["input", "segment", "bodies"]  # the scan's grains: no generation
    out = tmp_path / "out"
    n = s["bodies"]["count"]
    assert n == s["sample"]["grains"] or n == s["sample"]["grains"] - s["bodies"]["skipped_small"]
    for key in ("count", "precision_median", "precision_p05", "spheres_mean", "rmin_over_req_min", "seconds"):
        assert key in s["bodies"]
    assert s["bodies"]["spheres_mean"] <= 10 and s["bodies"]["rmin_over_req_min"] >= 0.3 - 1e-9
    assert len(list((out / "liggghts").glob("body_*.txt"))) == n
    assert len(list((out / "meshes").glob("body_*.stl"))) == n
    ids = [int(l.split()[4]) for l in (out / "yade" / "clumps.txt").read_text().splitlines() if not l.startswith("#")]
    assert sorted(set(ids)) == list(range(n))
    rows = (out / "body_errors.csv").read_text().splitlines()
    assert rows[0].startswith("label,precision") and len(rows) == n + 1
    # a second run with one more sphere redoes only the bodies
    scene2 = npy_scene(tmp_path, small_snow_npy, ["clumps"], '[bodies]\nsource = "scan"\nspheres = 11\n')
    assert [st.cached for st in plan(parse_scene(scene2))] == [True, True, False]


def test_bodies_from_the_pack_need_generation(tmp_path, small_snow_npy):
    scene = npy_scene(tmp_path, small_snow_npy, ["bodies"], "[generate]\nshape = [40, 40, 40]\n")
    assert [st.stage for st in plan(parse_scene(scene))] == ["input", "segment", "generate", "bodies"]
    bad = npy_scene(tmp_path, small_snow_npy, ["bodies"], '[bodies]\nsource = "pile"\n')
    with pytest.raises(SceneError, match="source must be 'pack'"):
        plan(parse_scene(bad))


def test_export_scene_errors(tmp_path, small_snow_npy):
    bad = npy_scene(tmp_path, small_snow_npy, ["yade_deck"], '[export]\nformats = ["liggghts"]\n')
    with pytest.raises(SceneError, match="yade_deck .*leaves out"):
        parse_scene(bad)
    bad = npy_scene(tmp_path, small_snow_npy, ["yade_deck"], '[export]\nformats = ["abaqus"]\n')
    with pytest.raises(SceneError, match="formats must be"):
        parse_scene(bad)
    bad = npy_scene(tmp_path, small_snow_npy, ["yade_deck"], '[export]\nstudy = "shear"\n')
    with pytest.raises(SceneError, match="study must be"):
        parse_scene(bad)
    both = parse_scene(npy_scene(tmp_path, small_snow_npy, ["yade_deck", "vtk"]))
    assert both.params["export"]["formats"] == ["yade", "vtk"]
    assert [st.stage for st in plan(both)][-2:] == ["settle", "export"]


def test_generate_in_an_stl_container(tmp_path, small_snow_npy):
    import numpy as np
    import tifffile
    import trimesh

    cup = trimesh.creation.cylinder(radius=20.0, height=30.0, sections=64)
    cup.apply_translation((20.0, 20.0, 15.0))
    cup.export(tmp_path / "cup.stl")
    scene = npy_scene(tmp_path, small_snow_npy, ["pack"], '[generate]\nmask = "cup.stl"\ntemplate = 16\noverlap = 4\n')
    run(scene)
    lab = tifffile.imread(tmp_path / "out" / "pack_labels.tif")
    assert lab.shape == (30, 40, 40)
    # nothing outside the cylinder: the corners of every slice are void
    assert not lab[:, 0, 0].any() and not lab[:, -1, -1].any()
    assert 0.3 < np.mean(lab[:, 20, :] > 0) < 0.9
