"""Nothing lost, nothing hung: outputs that would overwrite an input or a user's file, two runs into one
folder, a cache whose files were deleted or changed, an engine that never returns, and signals (every
process grainforge started ends with it)."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from grainforge.errors import EngineError, InputError
from grainforge.io.guard import LOCK, Manifest, OutputLock
from grainforge.scene import parse_scene, plan, run

CLI = [sys.executable, "-m", "grainforge.cli"]


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _scene(folder, outputs, *, path="crop.npy", output="out", extra=""):
    scene = folder / "scene.toml"
    scene.write_text(
        f'output = "{output}"\noutputs = {json.dumps(outputs)}\n[input]\npath = "{path}"\n'
        f"[segment]\nallow_few_grains = true\n{extra}"
    )
    return scene


@pytest.fixture()
def crop(tmp_path, snow):
    np.save(tmp_path / "crop.npy", snow.data[:60, :60, :60])
    return tmp_path / "crop.npy"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) is not running
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------- data lost
def test_an_output_that_is_the_input_stops_before_any_work(tmp_path, snow):
    from grainforge.io.images import write_tiff

    write_tiff(tmp_path / "labels.tif", snow.data[:60, :60, :60])
    before = _sha(tmp_path / "labels.tif")
    scene = _scene(tmp_path, ["labels"], path="labels.tif", output=".")
    with pytest.raises(InputError, match="would overwrite the input"):
        run(scene)
    assert _sha(tmp_path / "labels.tif") == before and not (tmp_path / ".cache").exists()


def test_an_output_folder_inside_an_input_folder_is_refused(tmp_path, snow):
    from grainforge.io.images import write_tiff

    slices = tmp_path / "slices"
    slices.mkdir()
    for i in range(3):
        write_tiff(slices / f"s{i:03d}.tif", snow.data[i, :60, :60])
    scene = _scene(tmp_path, ["descriptors"], path="slices", output="slices/out")
    with pytest.raises(InputError, match="would overwrite the input"):
        run(scene)


def test_a_file_grainforge_did_not_write_is_never_replaced(tmp_path, crop):
    out = tmp_path / "out"
    out.mkdir()
    (out / "grains.csv").write_text("my own table\n")
    (out / "meshes").mkdir()
    (out / "meshes" / "my_grain.stl").write_text("solid mine\nendsolid mine\n")
    with pytest.raises(InputError, match=r"not written by grainforge.*grains\.csv"):
        run(_scene(tmp_path, ["descriptors"]))
    with pytest.raises(InputError, match=r"not written by grainforge.*my_grain\.stl"):
        run(_scene(tmp_path, ["meshes"], extra='[bodies]\nsource = "scan"\n'))
    assert (out / "grains.csv").read_text() == "my own table\n"
    assert (out / "meshes" / "my_grain.stl").is_file() and not (out / ".cache").exists()


def test_grainforge_replaces_what_it_wrote(tmp_path, crop):
    scene = _scene(tmp_path, ["descriptors", "labels"])
    run(scene)
    manifest = Manifest(tmp_path / "out")
    assert {"grains.csv", "labels.tif", "summary.json"} <= manifest.files
    scene.write_text(scene.read_text().replace("allow_few_grains = true", "allow_few_grains = true\nh = 1.0"))
    run(scene)  # a rerun with another parameter replaces its own files without a word
    assert manifest.foreign("grains.csv") == []


def test_a_rerun_with_nothing_changed_publishes_nothing(tmp_path, crop):
    scene = _scene(tmp_path, ["descriptors", "labels"])
    first = run(scene)
    assert sorted(first["published"]) == ["grains.csv", "labels.tif"]
    out = tmp_path / "out"
    stamps = {f: (out / f).stat().st_mtime_ns for f in ("grains.csv", "labels.tif")}
    again = run(scene)
    assert again["published"] == []
    assert {f: (out / f).stat().st_mtime_ns for f in stamps} == stamps


def test_an_output_the_user_changed_stops_the_run_that_would_replace_it(tmp_path, crop):
    from grainforge.io.images import read_image, write_tiff

    scene = _scene(tmp_path, ["labels"])
    run(scene)
    out = tmp_path / "out"
    labels = read_image(out / "labels.tif").data.copy()
    labels[labels == 1] = 0  # the user's own edit: grain 1 taken out
    write_tiff(out / "labels.tif", labels)
    edited = _sha(out / "labels.tif")
    scene.write_text(scene.read_text() + "h = 1.0\n")
    with pytest.raises(InputError, match=r"changed since: .*labels\.tif.*move \(or rename\) them to keep your edit"):
        run(scene)
    assert _sha(out / "labels.tif") == edited and not list((out / ".cache").glob("segment-*.partial"))
    (out / "labels.tif").rename(tmp_path / "my_labels.tif")
    assert run(scene)["published"] == ["labels.tif"]


def test_deck_results_are_never_in_the_way_and_move_aside_when_the_deck_changes(tmp_path):
    out = tmp_path / "out"
    (out / "yade_deck").mkdir(parents=True)
    (out / "yade_deck" / "run.py").write_text("deck 1\n")
    manifest = Manifest(out)
    manifest.record("yade_deck")
    (out / "yade_deck" / "poses.csv").write_text("1,0,0,0\n")  # what running the deck wrote
    assert manifest.foreign("yade_deck") == ["yade_deck/poses.csv"] and manifest.changed("yade_deck") == []
    assert manifest.holds("yade_deck", {"run.py": [7, _sha(out / "yade_deck" / "run.py")]})
    moved = manifest.move_deck_runs("yade_deck")
    assert moved.parent == out / "deck_runs" and (moved / "poses.csv").read_text() == "1,0,0,0\n"
    assert sorted(p.name for p in (out / "yade_deck").iterdir()) == ["run.py"]


@pytest.mark.engine
def test_the_readme_sequence_run_the_scene_run_its_yade_deck_run_the_scene_again(tmp_path, crop):
    """The README's steps on a small crop: settle, check and export only the YADE deck (no other format
    written, pyvista never imported); the deck runs as it is, a user's YADE script loads the settled pack
    with one call, and the scene runs again."""
    from conftest import ROOT, require_engine

    require_engine("yade")
    scene = _scene(
        tmp_path,
        ["settled_clumps", "settled_figure", "settled_pack", "check", "yade_deck", "summary"],
        extra='[bodies]\nsource = "scan"\nspheres = 8\nmesh_faces = 200\n'
        '[settle]\ncontainer = "cylinder"\nradius = 35.0\nheight = 40.0\nunit = 1e-3\nmax_steps = 150000\n'
        "check_every = 2500\n",  # the demo's step limit: fitted clumps interlock and can need more than 60 000
    )
    code = textwrap.dedent(f"""
        import json, sys
        from grainforge.scene import run
        s = run({str(scene)!r})
        print(json.dumps({{"summary": s, "pyvista": "pyvista" in sys.modules}}))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    s = res["summary"]
    assert not res["pyvista"]
    assert s["plan"] == ["input", "segment", "bodies", "settle", "check", "export"]
    st, ck, ex = s["settle"], s["check"], s["export"]
    for key in ("engine", "grains", "settled", "escaped", "porosity", "seconds", "steps", "young"):
        assert key in st
    for key in ("pairs_over_tolerance", "max_penetration_over_deq", "outside_container", "seconds"):
        assert key in ck
    assert st["engine"] == "yade" and st["settled"] and st["escaped"] == 0
    assert 0.3 < st["porosity"] < 0.8
    assert ck["pairs_over_tolerance"] == 0 and ck["outside_container"] == 0
    assert ex["formats"] == ["yade"] and ex["files"] == 6 and ex["seconds"] > 0 and ex["bodies"] == st["grains"]
    out = tmp_path / "out"
    assert (out / "settled.png").stat().st_size > 10_000
    assert not (out / "liggghts_deck").exists() and not (out / "vtk").exists()
    stage = next(out.glob(".cache/export-*"))
    assert sorted(p.name for p in stage.iterdir()) == ["done.json", "yade_deck"]
    # the deck runs as it is
    run_deck = subprocess.run(
        ["yade", "-n", "-x", str(out / "yade_deck" / "run.py"), "steps=200"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run_deck.returncode == 0, run_deck.stdout[-2000:] + run_deck.stderr[-2000:]
    assert "grainforge deck: done at step 200" in run_deck.stdout
    # the README's sequence: run the scene, run its deck, run the scene again: nothing changed, nothing
    # published, the deck's results left where the deck wrote them
    results = {f: (out / "yade_deck" / f).read_bytes() for f in ("poses.csv", "result.json")}
    again = run(scene)
    assert again["published"] == [] and all(again[st]["cached"] for st in again["plan"])
    assert {f: (out / "yade_deck" / f).read_bytes() for f in results} == results
    # a changed deck: the earlier deck's results move to deck_runs/, said
    scene.write_text(scene.read_text() + "[export]\nsteps = 300\n")
    changed = run(scene)
    assert changed["published"] == ["yade_deck"]
    assert json.loads((out / "yade_deck" / "deck.json").read_text())["steps"] == 300
    assert not (out / "yade_deck" / "poses.csv").exists()
    (kept,) = (out / "deck_runs").iterdir()
    assert kept.name.startswith("yade_deck-")
    assert {f: (kept / f).read_bytes() for f in results} == results
    # a user's YADE script pulls the settled pack in with one call
    res = subprocess.run(
        ["yade", "-n", "-x", str(ROOT / "examples" / "yade_load_pack.py"), str(out / "yade_settled"), "200"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert f"loaded {st['grains']} clumps" in res.stdout


# ---------------------------------------------------------------------------------------------- one run at a time
def test_a_second_run_into_a_folder_in_use_is_refused(tmp_path, crop):
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        out = tmp_path / "out"
        out.mkdir()
        (out / LOCK).write_text(json.dumps({"pid": sleeper.pid, "host": os.uname().nodename, "started": "now"}))
        with pytest.raises(InputError, match=rf"in use by another grainforge run \(PID {sleeper.pid}"):
            run(_scene(tmp_path, ["descriptors"]))
        assert (out / LOCK).is_file()  # the other run's lock stays
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_stale_lock_is_taken_over(tmp_path, crop, caplog):
    gone = subprocess.Popen(["true"])
    gone.wait()
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK).write_text(json.dumps({"pid": gone.pid, "host": os.uname().nodename, "started": "then"}))
    run(_scene(tmp_path, ["descriptors"]))
    assert "no longer runs: taken over" in caplog.text and not (out / LOCK).exists()


def test_the_lock_is_released_when_a_run_fails(tmp_path):
    with pytest.raises(RuntimeError):
        with OutputLock(tmp_path):
            assert (tmp_path / LOCK).is_file()
            raise RuntimeError("boom")
    assert not (tmp_path / LOCK).exists()


# ---------------------------------------------------------------------------------------------- cache
@pytest.mark.parametrize("damage", ["delete", "truncate", "same_size"])
def test_a_damaged_cache_reruns_its_stage(tmp_path, crop, damage, caplog):
    scene = _scene(tmp_path, ["descriptors", "labels"])
    first = run(scene)
    (cached,) = (tmp_path / "out" / ".cache").glob("segment-*")
    f = cached / "labels.tif"
    if damage == "delete":
        f.unlink()
    elif damage == "truncate":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:
        data = bytearray(f.read_bytes())
        data[-100] ^= 0xFF
        f.write_bytes(bytes(data))
    steps = {s.stage: s.cached for s in plan(parse_scene(scene))}
    assert steps == {"input": True, "segment": False}
    assert "cannot be reused" in caplog.text
    second = run(scene)
    assert not second["segment"]["cached"] and second["sample"]["grains"] == first["sample"]["grains"]
    assert _sha(tmp_path / "out" / "labels.tif") == _sha(cached / "labels.tif")


def test_an_unreadable_done_file_reruns_its_stage(tmp_path, crop):
    scene = _scene(tmp_path, ["descriptors"])
    run(scene)
    (cached,) = (tmp_path / "out" / ".cache").glob("segment-*")
    (cached / "done.json").write_text("{not json")
    assert not {s.stage: s.cached for s in plan(parse_scene(scene))}["segment"]
    assert not run(scene)["segment"]["cached"]


# ---------------------------------------------------------------------------------------------- hangs and signals
def _fake_yade(folder):
    """A `yade` that starts a child and never returns nor prints: the pids go to folder/pids."""
    exe = folder / "bin" / "yade"
    exe.parent.mkdir()
    exe.write_text(
        textwrap.dedent(f"""\
        #!/bin/bash
        sleep 300 &
        echo "$$ $!" > {folder}/pids
        wait
    """)
    )
    exe.chmod(0o755)
    return exe


def _wait_for(path, seconds=30):
    t = time.monotonic()
    while not path.exists() or not path.read_text().strip():
        if time.monotonic() - t > seconds:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.1)
    return [int(v) for v in path.read_text().split()]


def test_an_engine_that_prints_nothing_is_stopped_as_hung(tmp_path):
    from grainforge.engines import run_engine

    exe = _fake_yade(tmp_path)
    t0 = time.monotonic()
    with pytest.raises(
        EngineError, match=r"wrote nothing to its log for 2 s \(the \[settle\] stall limit\) and was stopped as hung"
    ):
        run_engine([str(exe)], workdir=tmp_path / "w", stall=2.0)
    assert time.monotonic() - t0 < 20
    pids = _wait_for(tmp_path / "pids")
    assert not any(_alive(p) for p in pids)  # the engine and its child


@pytest.mark.parametrize(
    "sig,code,word", [(signal.SIGTERM, 128 + signal.SIGTERM, "stopped by SIGTERM"), (signal.SIGINT, 130, "interrupted")]
)
def test_a_signal_ends_grainforge_and_every_engine_process(tmp_path, sig, code, word):
    """grainforge started as from a terminal: SIGINT at its default. A shell's background job (a CI runner's
    ``cmd &``) starts with SIGINT ignored, which grainforge, like every program, keeps ignoring."""
    _fake_yade(tmp_path)
    env = dict(os.environ, PATH=f"{tmp_path / 'bin'}:{os.environ['PATH']}")
    proc = subprocess.Popen(
        CLI + ["doctor"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    pids = _wait_for(tmp_path / "pids")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert word in err and "Traceback" not in err
    time.sleep(0.5)
    assert not any(_alive(p) for p in pids)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
@pytest.mark.parametrize("engine", ["one process", "mpirun"])
def test_an_engine_ends_with_a_script_that_dies_without_unwinding(tmp_path, sig, engine):
    """A user's script calls the library (no CLI, no signal handlers) and is killed: the engine goes too
    (an engine that ends its own children on SIGTERM, as YADE and LIGGGHTS do; mpirun and its ranks)."""
    import shutil

    from grainforge.engines.process import mpi_command

    pids = tmp_path / "pids"
    if engine == "mpirun":
        if shutil.which("mpirun") is None:
            pytest.fail("mpirun is not installed (apt-get install openmpi-bin); CI installs it")
        cmd = mpi_command(["bash", "-c", f"echo $$ >> {pids}; exec sleep 300"], 2)
        expected = 2
    else:
        exe = tmp_path / "engine"
        exe.write_text(f"#!/bin/bash\nsleep 300 &\ntrap 'kill $!; exit 143' TERM\necho \"$$ $!\" > {pids}\nwait\n")
        exe.chmod(0o755)
        cmd, expected = [str(exe)], 2
    code = f"from grainforge.engines import run_engine; run_engine({cmd!r}, workdir={str(tmp_path / 'w')!r}, stall=600)"
    proc = subprocess.Popen([sys.executable, "-c", code])
    t = time.monotonic()
    while not pids.exists() or len(pids.read_text().split()) < expected:
        assert time.monotonic() - t < 60, "the engine never started"
        time.sleep(0.1)
    alive = [int(v) for v in pids.read_text().split()]
    proc.send_signal(sig)
    proc.wait(timeout=30)
    t = time.monotonic()
    while any(_alive(p) for p in alive) and time.monotonic() - t < 15:
        time.sleep(0.1)
    assert not any(_alive(p) for p in alive)


def test_workers_end_with_their_parent(tmp_path):
    code = textwrap.dedent(f"""
        import signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from grainforge import cli
        from grainforge.parallel import pmap
        from slow_task import slow
        signal.signal(signal.SIGTERM, cli._stop)
        try:
            pmap(slow, [{str(tmp_path)!r}] * 4, workers=2)
        except cli.Stopped:
            sys.exit(3)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    t = time.monotonic()
    while len(list(tmp_path.glob("worker-*"))) < 2:
        assert time.monotonic() - t < 30, "the workers never started"
        time.sleep(0.1)
    workers = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 3
    time.sleep(0.5)
    assert not any(_alive(p) for p in workers)


# ---------------------------------------------------------------------------------------------- silently wrong
def test_an_rgb_tiff_is_refused_or_converted_on_request(tmp_path):
    import tifffile

    from grainforge.io.images import read_image

    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[..., 1] = 200
    tifffile.imwrite(tmp_path / "photo.tif", rgb, photometric="rgb")
    with pytest.raises(InputError, match="an RGB image.*rgb = 'luminance'"):
        read_image(tmp_path / "photo.tif")
    grey = read_image(tmp_path / "photo.tif", rgb="luminance")
    assert grey.shape == (20, 30) and np.allclose(grey.data, 0.7154 * 200)


@pytest.mark.parametrize("scale", ["1e300", "uint64"])
def test_grey_values_of_an_extreme_range_segment_as_the_plain_scan(snow, scale):
    import warnings

    from grainforge.segment import segment

    g = snow.data[:50, :50, :50]
    ref = segment(g)
    big = g.astype(np.float64) * 1e300 if scale == "1e300" else g.astype(np.uint64) * np.uint64(2**40)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        seg = segment(big)
    assert seg.n_grains == ref.n_grains and abs(seg.solid_fraction - ref.solid_fraction) < 1e-3


@pytest.mark.parametrize(
    "table,match",
    [
        ("[segment]\nsigma = -2", r"\[segment\] sigma = -2: must be at least 0"),
        ("[segment]\ndenoise = -3", r"denoise = -3: must be at least 0 and at most 25"),
        ("[segment]\ndenoise = 1000", r"denoise = 1000: must be"),
        ("[generate]\ncontact_quantile = 5", r"contact_quantile = 5: must be more than 0 and at most 1"),
        ("[bodies]\nmin_radius = 50", r"min_radius = 50: must be more than 0 and at most 1"),
        ("[bodies]\nmesh_faces = -10", r"mesh_faces = -10: must be at least 0"),
        ("[settle]\nmax_steps = 0", r"max_steps = 0: must be at least 1"),
        ("[settle]\nunit = 0", r"unit = 0: must be more than 0"),
        ("[settle]\nstall = -1", r"stall = -1: must be more than 0"),
        ("[report]\nrealizations = 0", r"realizations = 0: must be at least 1"),
    ],
)
def test_out_of_range_scene_values_are_named(tmp_path, table, match):
    import tomllib

    from grainforge.errors import SceneError

    with pytest.raises(SceneError, match=match):
        parse_scene({"output": "o", "input": {"path": "x.npy"}, **tomllib.loads(table)})


def test_a_template_of_the_wrong_length_is_named(snow_sample):
    from grainforge.generate import generate

    with pytest.raises(InputError, match=r"template must be one number or 3"):
        generate(snow_sample, (40, 40, 40), template=[16, 16])


def test_a_container_too_small_for_any_grain_is_an_error(snow_sample):
    from grainforge.generate import generate

    grid = np.zeros((40, 40, 40), bool)
    grid[18:21, 18:21, 18:21] = True
    with pytest.raises(InputError, match="the pack holds no grain"):
        generate(snow_sample, grid, template=16, overlap=4, rng=0)


def test_a_flow_subvolume_as_large_as_the_scan_is_named(tmp_path, crop):
    scene = _scene(
        tmp_path,
        ["flow"],
        extra="[generate]\nshape = [40, 40, 40]\ntemplate = 24\noverlap = 6\n[flow]\nunit = 1e-3\nsubvolume = 64\n",
    )
    with pytest.raises(InputError, match=r"subvolume = 64.*give less than 60"):
        run(scene)


def test_a_slice_outside_the_scan_is_named(tmp_path, crop):
    with pytest.raises(InputError, match=r"\[report\] slice = 500 is outside the scan's slices 0..59"):
        run(_scene(tmp_path, ["figure"], extra="[report]\nslice = 500\n"))


@pytest.mark.parametrize(
    "args,match",
    [
        (["--resolution", "2"], "--resolution must be at least 8"),
        (["--density", "-100"], "--density must be a positive number"),
    ],
)
def test_clump_options_out_of_range(tmp_path, args, match):
    from shapes import ellipsoid

    np.save(tmp_path / "grain.npy", ellipsoid(6, 4, 3)[0].astype(np.uint8))
    r = subprocess.run(CLI + ["clump", str(tmp_path / "grain.npy"), *args], capture_output=True, text=True)
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr


def test_clump_of_a_grey_scan_is_refused(tmp_path, snow):
    np.save(tmp_path / "scan.npy", snow.data[:30, :30, :30])
    r = subprocess.run(CLI + ["clump", str(tmp_path / "scan.npy")], capture_output=True, text=True)
    assert r.returncode == 2 and "not one grain's mask" in r.stderr


def test_an_output_folder_that_is_a_file_is_named(tmp_path, crop):
    (tmp_path / "afile").write_text("x")
    scene = _scene(tmp_path, ["descriptors"])
    for out in (tmp_path / "afile", tmp_path / "afile" / "under"):
        r = subprocess.run(CLI + ["run", "-q", str(scene), "-o", str(out)], capture_output=True, text=True)
        assert r.returncode == 2 and "cannot be the output folder" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "afile").read_text() == "x"


def test_report_from_another_folder_finds_a_relative_scene(tmp_path, crop):
    scene = _scene(tmp_path, ["descriptors", "figure"])
    r = subprocess.run(CLI + ["run", "-q", "scene.toml"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = subprocess.run(
        CLI + ["report", "-q", "--rerun", str(tmp_path / "out")], cwd=elsewhere, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "report.md").is_file() and scene.exists()


def test_an_engine_result_that_is_not_json_names_the_log(tmp_path):
    from grainforge.engines import read_engine_json

    (tmp_path / "result.json").write_text("{truncated")
    with pytest.raises(EngineError, match=r"is not the result an engine run writes.*log: .*yade.log"):
        read_engine_json(tmp_path / "result.json", tmp_path / "yade.log")


@pytest.mark.engine
def test_a_run_that_did_not_settle_is_said_in_the_last_lines(tmp_path, snow):
    from conftest import require_engine

    require_engine("yade")
    np.save(tmp_path / "crop.npy", snow.data[:40, :40, :40])
    scene = _scene(
        tmp_path,
        ["settled_pack"],
        # the distance-transform split: its grains of this crop fit the 40-voxel box (the contact split
        # leaves one of 47 voxels across, an error of its own)
        extra='split = "distance"\n[bodies]\nsource = "scan"\nspheres = 4\nmesh_faces = 100\n'
        '[settle]\ncontainer = "box"\nsize = [40.0, 40.0, 80.0]\n'
        "unit = 1e-3\nmax_steps = 200\ncheck_every = 100\n",
    )
    r = subprocess.run(CLI + ["run", "-q", str(scene)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert "WARNING: the pack did NOT settle" in r.stderr.strip().splitlines()[-1] or any(
        "did NOT settle" in line for line in r.stderr.strip().splitlines()[-3:]
    )


def test_the_run_says_last_what_went_wrong_in_the_settle_and_the_check():
    from grainforge.report.page import run_warnings

    ok = {"settle": {"settled": True, "escaped": 0}, "check": {"pairs_over_tolerance": 0, "walls_over_tolerance": 0}}
    assert run_warnings(ok) == [] and run_warnings({}) == []
    bad = {
        "settle": {"settled": False, "steps": 200, "escaped": 2},
        "check": {
            "pairs_over_tolerance": 8,
            "walls_over_tolerance": 0,
            "tolerance": 0.01,
            "max_penetration_over_deq": 0.019,
        },
    }
    said = run_warnings(bad)
    assert len(said) == 3 and "did NOT settle: 200 steps" in said[0] and "2 bodies ended outside" in said[1]
    assert "8 body pairs" in said[2] and "tolerance = 0.01" in said[2] and "deepest 0.019" in said[2]


def test_the_report_page_says_first_what_went_wrong(tmp_path):
    from grainforge.report import write_report

    summary = {
        "scene": "s.toml",
        "grainforge": "x",
        "plan": ["settle", "check"],
        "settle": {"seconds": 1.0, "cached": False, "settled": False, "steps": 200, "escaped": 2},
        "check": {"seconds": 0.1, "cached": False, "pairs_over_tolerance": 3},
    }
    page = write_report(tmp_path, summary).read_text()
    head = page[: page.index("## Every stage")]
    assert "## Warnings" in head and "did NOT settle: 200 steps" in head
    assert "2 bodies ended outside" in head and "3 body pairs overlap" in head
    summary["settle"].update(settled=True, escaped=0)
    summary["check"]["pairs_over_tolerance"] = 0
    assert "## Warnings" not in write_report(tmp_path, summary).read_text()


@pytest.mark.parametrize("shape", [[-5, 10, 10], [10, 10], [0, 4, 4], [2.5, 4, 4]])
def test_a_raw_file_with_a_bad_shape_is_named(tmp_path, shape):
    from grainforge.io.images import read_image

    (tmp_path / "scan.raw").write_bytes(bytes(1000))
    with pytest.raises(InputError, match="shape must be 2 or 3 positive integers|file holds"):
        read_image(tmp_path / "scan.raw", shape=shape, dtype="uint8")


def test_a_needle_mesh_gets_a_clear_error_or_a_clump(tmp_path):
    import trimesh

    needle = trimesh.creation.cylinder(radius=0.01, height=40.0, sections=12)
    needle.export(tmp_path / "needle.stl")
    r = subprocess.run(
        CLI + ["clump", str(tmp_path / "needle.stl"), "--spheres", "6"], capture_output=True, text=True, timeout=300
    )
    assert "Traceback" not in r.stderr
    assert r.returncode == 0 or (r.returncode == 2 and "grainforge: error:" in r.stderr)


# ------------------------------------------------------------------------------------- engines sized to the machine
def test_more_ranks_or_threads_than_cpus_are_lowered_unless_asked(caplog):
    from grainforge.engines.process import mpi_command
    from grainforge.engines.yade import yade_threads
    from grainforge.parallel import available_cpus

    cpus = available_cpus()
    cmd = mpi_command(["lmp"], 1000)
    assert "--oversubscribe" not in cmd and cmd[cmd.index("-np") + 1] == str(cpus)
    assert f"[settle] ranks = 1000 is more than the {cpus} CPU(s)" in caplog.text
    assert yade_threads(1000) == cpus and "[settle] threads = 1000" in caplog.text
    asked = mpi_command(["lmp"], 1000, oversubscribe=True)
    assert "--oversubscribe" in asked and asked[asked.index("-np") + 1] == "1000"
    assert yade_threads(1000, oversubscribe=True) == 1000


def test_a_scene_with_too_many_ranks_runs_lammps_on_the_cpus(tmp_path, crop, caplog):
    """[settle] ranks = 1000 on this machine: LAMMPS runs on as many ranks as there are CPUs, said."""
    from grainforge.parallel import available_cpus

    scene = _scene(
        tmp_path,
        ["settled"],
        extra='[bodies]\nsource = "scan"\nspheres = 4\nmesh_faces = 100\n'
        '[settle]\nengine = "lammps"\nranks = 1000\nmax_steps = 2000\ncheck_every = 1000\nunit = 1e-3\n'
        'container = "box"\nsize = [70.0, 70.0, 120.0]\nstart = "pour"\n',
    )
    s = run(scene)
    assert s["settle"]["ranks"] == available_cpus() and "lowered to" in caplog.text


def _procs(word):
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if word in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode():
                    found.append(int(entry.name))
            except OSError:
                pass
    return [p for p in found if _alive(p)]


def test_mpirun_killed_while_it_starts_its_ranks_leaves_nothing(tmp_path):
    """The caller dies without unwinding (SIGABRT) while mpirun starts 24 ranks: mpirun and every rank go."""
    import shutil

    from grainforge.engines.process import mpi_command

    if shutil.which("mpirun") is None:
        pytest.fail("mpirun is not installed (apt-get install openmpi-bin); CI installs it")
    mark = f"grainforge-rank-{os.getpid()}"
    cmd = mpi_command(["bash", "-c", f"exec -a {mark} sleep 300"], 24, oversubscribe=True)
    code = f"from grainforge.engines import run_engine; run_engine({cmd!r}, workdir={str(tmp_path / 'w')!r})"
    proc = subprocess.Popen([sys.executable, "-c", code])
    t = time.monotonic()
    while not _procs("mpirun --allow-run-as-root"):
        assert time.monotonic() - t < 60, "mpirun never started"
        time.sleep(0.02)
    time.sleep(0.3)  # mpirun is starting its ranks
    proc.send_signal(signal.SIGABRT)
    proc.wait(timeout=30)
    t = time.monotonic()
    while (_procs(mark) or _procs(str(tmp_path / "w"))) and time.monotonic() - t < 20:
        time.sleep(0.2)
    assert not _procs(mark), "ranks outlived their caller"


# ---------------------------------------------------------------------------------------------- a hung engine
def test_a_silent_engine_is_stopped_by_its_own_rhythm(tmp_path, monkeypatch):
    from grainforge.engines import process

    monkeypatch.setattr(process, "STALL_FLOOR", 2.0)
    monkeypatch.setattr(process, "STALL_BEATS", 3.0)
    beats = "for i in 1 2 3 4 5; do echo step $i; sleep 1; done; exec sleep 300"
    t = time.monotonic()
    with pytest.raises(EngineError, match=r"wrote nothing to its log for \d+ s \(3 times the longest interval"):
        process.run_engine(["bash", "-c", beats], workdir=tmp_path, stall=600)
    assert time.monotonic() - t < 60


def test_a_hung_yade_is_stopped_within_its_rhythm(tmp_path, monkeypatch):
    """A real YADE that prints a few progress lines, then hangs: stopped after a few of its intervals (beats
    and floor lowered for the test), not after [settle] stall."""
    from grainforge.engines import process
    from grainforge.engines.yade import run_yade

    from conftest import require_engine

    require_engine("yade")
    monkeypatch.setattr(process, "STALL_FLOOR", 3.0)
    monkeypatch.setattr(process, "STALL_BEATS", 3.0)
    script = tmp_path / "hang.py"
    script.write_text(
        "import time\nfor i in range(5):\n    print('grainforge: step %d' % i, flush=True)\n    time.sleep(1.0)\n"
        "time.sleep(1000)\n"
    )
    t = time.monotonic()
    with pytest.raises(EngineError, match="stopped as hung"):
        run_yade(script, workdir=tmp_path / "w", stall=600)
    assert time.monotonic() - t < 120
    assert not _procs(str(script))


# ------------------------------------------------------------------------------------- clear errors, not tracebacks
def test_one_sphere_bodies_for_liggghts_or_lammps_are_refused_at_parse(tmp_path, crop):
    from grainforge.errors import SceneError

    for outputs, extra in (
        (["templates"], ""),
        (["liggghts_deck"], ""),
        (["settled"], '[settle]\nengine = "lammps"\n'),
    ):
        scene = _scene(tmp_path, outputs, extra='[bodies]\nsource = "scan"\nspheres = 1\n' + extra)
        with pytest.raises(SceneError, match=r"spheres = 1 with .*need at least 2 spheres per body; give spheres = 2"):
            plan(parse_scene(scene))
    plan(parse_scene(_scene(tmp_path, ["clumps"], extra='[bodies]\nsource = "scan"\nspheres = 1\n')))  # YADE: fine


def test_a_huge_sigma_is_refused_before_it_smooths_for_hours(tmp_path, crop):
    with pytest.raises(InputError, match=r"sigma = 1000000.0 voxels smooths over more than a quarter of the image"):
        run(_scene(tmp_path, ["labels"], extra="sigma = 1e6\n"))
    from grainforge.segment import segment

    with pytest.raises(InputError, match="h must be 'auto' or a number of voxels, at least 0"):
        segment(np.load(crop), h=-1.0)


@pytest.mark.parametrize("spacing", [1e200, 1e-200, 1e-320])
def test_a_spacing_that_would_overflow_or_vanish_is_refused(tmp_path, crop, spacing):
    scene = tmp_path / "scene.toml"
    scene.write_text(
        f'output = "out"\noutputs = ["descriptors"]\n[input]\npath = "crop.npy"\nspacing = {spacing!r}\n'
        "[segment]\nallow_few_grains = true\n"
    )
    with pytest.raises(InputError, match=r"lies outside 1e-09 to 1e\+09: a grain's volume and inertia"):
        run(scene)


def test_a_spacing_at_either_end_of_the_range_measures_grains(snow):
    from grainforge.descriptors import describe
    from grainforge.segment import segment

    labels = segment(snow.data[:40, :40, :40], threshold="otsu").labels
    base = describe(labels, spacing=1.0)
    for s in (1e-9, 1e9):
        d = describe(labels, spacing=s)
        assert np.allclose(d["volume"], base["volume"] * s**3, rtol=1e-6)
        assert np.allclose(d["sphericity"], base["sphericity"], rtol=1e-6)


@pytest.mark.parametrize(("max_steps", "check_every"), [(3000, 100000), (1, 2000)])
def test_a_step_limit_that_no_check_fits_in_is_refused_at_parse(tmp_path, crop, max_steps, check_every):
    scene = _scene(
        tmp_path,
        ["settled"],
        extra=f'[bodies]\nsource = "scan"\n[settle]\nmax_steps = {max_steps}\ncheck_every = {check_every}\n',
    )
    with pytest.raises(InputError, match=rf"max_steps = {max_steps} is less than two checks of check_every"):
        plan(parse_scene(scene))


def test_an_empty_output_name_is_refused(tmp_path, crop):
    from grainforge.errors import SceneError

    with pytest.raises(SceneError, match="the output folder is an empty name"):
        parse_scene(_scene(tmp_path, ["labels"]), output="")
    with pytest.raises(SceneError, match="the output folder is an empty name"):
        parse_scene(_scene(tmp_path, ["labels"], output=""))


# ---------------------------------------------------------------------------------------------- silent wrong results
def test_clump_refuses_a_mask_of_two_grains_and_one_of_a_voxel(tmp_path, capsys):
    from grainforge.cli import main

    z, y, x = np.mgrid[:40, :40, :40]
    two = ((z - 12) ** 2 + (y - 12) ** 2 + (x - 12) ** 2 < 36) | ((z - 28) ** 2 + (y - 28) ** 2 + (x - 28) ** 2 < 36)
    np.save(tmp_path / "two.npy", two.astype(np.uint8))
    one = np.zeros((5, 5, 5), np.uint8)
    one[2, 2, 2] = 1
    np.save(tmp_path / "one.npy", one)
    assert main(["clump", str(tmp_path / "two.npy"), "-o", str(tmp_path / "c2")]) == 2
    assert "the mask holds 2 separate pieces, and a clump is one rigid grain" in capsys.readouterr().err
    assert main(["clump", str(tmp_path / "one.npy"), "-o", str(tmp_path / "c1")]) == 2
    assert "the grain is 1 voxel(s), too few to hold its shape" in capsys.readouterr().err
    assert not (tmp_path / "c1").exists() and not (tmp_path / "c2").exists()


def test_clump_of_a_thin_plate_warns_that_it_is_a_poor_copy(tmp_path, caplog):
    import trimesh

    from grainforge.cli import main

    trimesh.creation.box((1.0, 1.0, 0.1)).export(tmp_path / "plate.stl")
    assert main(["clump", str(tmp_path / "plate.stl"), "-o", str(tmp_path / "c")]) == 0
    assert "the clump is a poor copy of the grain" in caplog.text and "--min-radius" in caplog.text


@pytest.mark.parametrize("kind", ["uint64", "float16"])
def test_info_on_wide_and_half_float_scans_gives_the_threshold_run_uses(tmp_path, snow, capsys, kind):
    import tifffile

    from grainforge.cli import main

    d = snow.data[:60, :60, :60]
    data = d.astype(np.uint64) * np.uint64(2**48) if kind == "uint64" else d.astype(np.float16)
    tifffile.imwrite(tmp_path / "scan.tif", data)
    assert main(["info", str(tmp_path / "scan.tif")]) == 0
    info = json.loads(capsys.readouterr().out)
    scale = 2.0**48 if kind == "uint64" else 1.0
    assert float(d.min()) * scale < info["threshold"] < float(d.max()) * scale
    assert 0.5 < info["solid_fraction"] < 0.7  # the snow's grains: 0.60


def test_a_folder_of_slices_with_one_missing_is_refused(tmp_path, snow):
    import tifffile

    from grainforge.io.images import read_image

    folder = tmp_path / "slices"
    folder.mkdir()
    for i in range(20):
        if i != 7:
            tifffile.imwrite(folder / f"scan_{i:04d}.tif", snow.data[i, :40, :40])
    with pytest.raises(InputError, match=r"1 slice\(s\) missing from the numbering 0 to 19 \(number\(s\) 7\)"):
        read_image(folder)
    tifffile.imwrite(folder / "scan_0007.tif", snow.data[7, :40, :40])
    assert read_image(folder).data.shape == (20, 40, 40)


def test_a_byte_swapped_raw_file_is_said(tmp_path, snow):
    from grainforge.io.images import read_image

    d = snow.data[:30, :50, :50]
    d.astype(">u2").tofile(tmp_path / "scan.raw")
    with pytest.raises(InputError, match=r"looks byte-swapped. Give \[input\] byte_order = 'big'"):
        read_image(tmp_path / "scan.raw", shape=[30, 50, 50], dtype="uint16")
    back = read_image(tmp_path / "scan.raw", shape=[30, 50, 50], dtype="uint16", byte_order="big")
    assert np.array_equal(back.data, d)


# ---------------------------------------------------------------------------------------------- meshes other tools read
def test_a_grain_mesh_with_a_small_hole_is_closed_and_said(tmp_path, caplog):
    import trimesh

    from grainforge.bodies import load_mesh

    ball = trimesh.creation.icosphere(2)
    trimesh.Trimesh(ball.vertices, ball.faces[1:]).export(tmp_path / "holed.stl")  # one face missing: 3 open edges
    mesh = load_mesh(tmp_path / "holed.stl")
    assert mesh.is_watertight and abs(mesh.volume / ball.volume - 1) < 1e-6  # STL holds float32
    assert "3 open edges closed" in caplog.text
    keep = np.ones(len(ball.faces), bool)
    keep[:40] = False  # a hole of 40 faces: not a small one
    trimesh.Trimesh(ball.vertices, ball.faces[keep]).export(tmp_path / "open.stl")
    with pytest.raises(InputError, match="not watertight"):
        load_mesh(tmp_path / "open.stl")


def test_a_binary_ply_with_carriage_return_line_ends_is_read(tmp_path):
    import trimesh

    from grainforge.bodies import load_mesh

    ball = trimesh.creation.icosphere(2)
    head, body = ball.export(file_type="ply", encoding="binary").split(b"end_header\n", 1)
    (tmp_path / "cr.ply").write_bytes(head.replace(b"\n", b"\r") + b"end_header\r" + body)
    mesh = load_mesh(tmp_path / "cr.ply")
    assert len(mesh.faces) == len(ball.faces) and abs(mesh.volume / ball.volume - 1) < 1e-6  # PLY: float32


# ---------------------------------------------------------------------------------------------- a full disk
def test_a_full_disk_names_the_file_and_the_space(tmp_path, crop):
    from grainforge.errors import DiskFullError

    if os.geteuid() != 0:
        pytest.skip("a small tmpfs for a full disk needs root (CI runs as root)")
    disk = tmp_path / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(disk)], check=True)
    try:
        scene = _scene(tmp_path, ["labels"], output=str(disk / "out"))
        with pytest.raises(DiskFullError, match=r"labels\.tif: the disk is full \(0\.\d MB left on the file system"):
            run(scene)
        assert not list((disk / "out" / ".cache").glob("*.partial"))
    finally:
        subprocess.run(["umount", str(disk)], check=True)
