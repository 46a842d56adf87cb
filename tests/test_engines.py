"""The real DEM engines: they run, integrate gravity as expected, and their failures are reported."""

import os

import pytest

from grainforge.engines import check_liggghts, check_yade, fill_template, find_engine, run_liggghts, run_yade
from grainforge.errors import EngineError

from conftest import require_engine

pytestmark = pytest.mark.engine


def test_yade_free_fall(tmp_path):
    require_engine("yade")
    r = check_yade(tmp_path, steps=2000, dt=5e-5)
    assert r["version"].startswith("2023")
    # leapfrog from rest at -dt/2: relative offset 1/n exactly, far below the tolerance of 2/n
    assert r["drop_rel_error"] == pytest.approx(1 / 2000, rel=1e-3)
    assert r["ok"]


def test_liggghts_free_fall(tmp_path):
    require_engine("liggghts")
    r = check_liggghts(tmp_path, steps=2000, dt=5e-5)
    assert "3.8" in r["version"]
    assert r["drop_rel_error"] < 1e-9  # velocity Verlet is exact under constant gravity
    assert r["t"] == pytest.approx(0.1)


def test_yade_script_that_raises_is_an_error_naming_the_log(tmp_path):
    require_engine("yade")
    script = tmp_path / "boom.py"
    script.write_text("raise RuntimeError('deliberate failure')\n")
    with pytest.raises(EngineError, match=r"exited with code .*log: .*yade\.log[\s\S]*deliberate failure"):
        run_yade(script, workdir=tmp_path / "run")
    assert (tmp_path / "run" / "yade.log").is_file()


def test_yade_missing_output_is_an_error(tmp_path):
    require_engine("yade")
    script = tmp_path / "quiet.py"
    script.write_text("O.run(1, True)\n")
    with pytest.raises(EngineError, match="wrote no result.json"):
        run_yade(script, workdir=tmp_path, expect=["result.json"])


def test_liggghts_bad_deck_is_an_error(tmp_path):
    require_engine("liggghts")
    deck = tmp_path / "bad.in"
    deck.write_text("atom_style granular\nthis_is_not_a_command 1 2 3\n")
    with pytest.raises(EngineError, match=r"liggghts.*log: .*liggghts\.log[\s\S]*ERROR"):
        run_liggghts(deck, workdir=tmp_path)


def test_missing_engine_says_how_to_install():
    with pytest.raises(EngineError, match="not found on PATH; install it with: apt-get install yade"):
        find_engine("yade", "/nonexistent/yade")


def test_template_needs_every_value(tmp_path):
    with pytest.raises(EngineError, match="needs a value for 'zmax'"):
        fill_template("freefall.in", tmp_path / "x.in", dt=1e-4, steps=10, z0=0.5)
    assert not (tmp_path / "x.in").exists()


def test_free_cores_counts_this_process_own_work_as_free_and_another_process_as_busy():
    """Right after this process's own work (a thread still spinning, as BLAS or numba threads do after a
    relaxation) an idle machine has every core free; a busy loop in another process takes one."""
    import subprocess
    import sys
    import threading
    import time

    from grainforge.engines.process import free_cores
    from grainforge.parallel import available_cpus

    cpus = available_cpus()
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            sum(range(1000))

    mine = threading.Thread(target=spin)
    mine.start()
    try:
        time.sleep(0.2)
        assert free_cores(sample=1.0) == cpus
    finally:
        stop.set()
        mine.join()
    if cpus < 2:
        return
    # another process (not below this one: its parent exits at once)
    pid = int(
        subprocess.run(
            ["bash", "-c", f"{sys.executable} -c 'while True: pass' >/dev/null 2>&1 & echo $!"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    try:
        time.sleep(0.5)
        assert free_cores(sample=1.0) == cpus - 1
    finally:
        os.kill(pid, 9)
