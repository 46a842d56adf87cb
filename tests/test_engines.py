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


def test_an_engine_run_counts_the_cpu_its_processes_used(tmp_path):
    """`EngineRun.cpu_seconds`: a child that computes for a second used about a second of CPU (its own
    child's included); one that sleeps for a second used almost none."""
    import sys

    from grainforge.engines import run_engine

    busy = (
        f"{sys.executable} -c 'import time; t = time.process_time(); "
        'exec("while time.process_time() - t < 0.5: pass")\' & '
        f"{sys.executable} -c 'import time; t = time.process_time(); "
        'exec("while time.process_time() - t < 0.5: pass")\'; wait'
    )
    run = run_engine(["bash", "-c", busy], workdir=tmp_path / "busy")
    assert 0.9 <= run.cpu_seconds <= 1.0 + 0.5  # two half-second children (and bash's own start-up)
    idle = run_engine(["sleep", "1"], workdir=tmp_path / "idle")
    assert idle.seconds >= 1.0 and idle.cpu_seconds < 0.2


def test_rates_alone_are_kept_per_engine_and_cores_and_a_broken_file_is_said(tmp_path, monkeypatch, caplog):
    from grainforge.engines.rates import rate_alone, rates_file, record_rate

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert rates_file() == tmp_path / "grainforge" / "rates.json"
    assert rate_alone("yade", 2) is None
    record_rate("yade", 2, 1.5e6, spheres=2500)
    record_rate("yade", 1, 8.0e5, spheres=2500)
    record_rate("lammps", 2, 7.0e6, spheres=2500)
    assert rate_alone("yade", 2)["sphere_steps_per_second"] == 1.5e6
    assert rate_alone("yade", 1)["sphere_steps_per_second"] == 8.0e5
    assert rate_alone("lammps", 1) is None and rate_alone("liggghts", 1) is None
    rates_file().write_text("{ not json")
    assert rate_alone("yade", 2) is None
    assert "cannot be read" in caplog.text and "doctor --rates" in caplog.text


@pytest.mark.slow  # 100 s: four YADE runs of 21 000 spheres (the doctor's own path)
def test_the_reference_rate_is_what_a_settle_is_measured_against(tmp_path, monkeypatch):
    """The doctor's reference settle in YADE (one thread) runs; kept as this machine's rate, the next
    settle on one thread reports its rate over it, the share of its core it used and how it ran."""
    require_engine("yade")
    from grainforge.engines.rates import record_rate
    from grainforge.settle import reference_rate

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    first = reference_rate("yade", tmp_path / "a", parallel=1, steps=400)
    assert first["steps"] == 400 - 40 and first["spheres"] > 20000  # the two runs' difference
    assert "rate_vs_alone" not in first["pace"] and first["pace"]["threads"] == 1
    assert 0.2 < first["pace"]["cpu_share"] <= 1.2  # one thread, YADE's start-up included
    record_rate("yade", 1, first["sphere_steps_per_second"], spheres=first["spheres"])
    second = reference_rate("yade", tmp_path / "b", parallel=1, steps=400)
    pace = second["pace"]  # the longer run's, its start-up included
    assert pace["sphere_steps_per_second"] < second["sphere_steps_per_second"]
    assert pace["sphere_steps_per_second_alone"] == first["sphere_steps_per_second"]
    assert pace["rate_vs_alone"] == pytest.approx(pace["sphere_steps_per_second"] / first["sphere_steps_per_second"])


def test_log_costs_reads_both_logs_timing_breakdowns():
    """LAMMPS' ``Section | min | avg | ...`` table and LIGGGHTS 3.8's ``Pair  time (%) = ...`` lines give the same
    layout: loop seconds and steps summed over the runs, seconds per part."""
    from grainforge.engines.process import log_costs

    lammps = (
        "Loop time of 2.5 on 2 procs for 1000 steps with 5000 atoms\n\n"
        "Section |  min time  |  avg time  |  max time  |%varavg| %total\n"
        "---------------------------------------------------------------\n"
        "Pair    | 1.0        | 1.2        | 1.4        |   3.0 | 48.00\n"
        "Modify  | 0.5        | 0.8        | 1.0        |   2.0 | 32.00\n"
        "Nlocal:    2500 ave 2600 max 2400 min\nNghost:    700 ave 720 max 680 min\n"
    )
    liggghts = (
        "Loop time of 0.5 on 1 procs for 200 steps with 400 atoms, finish time Mon Dec 21 02:38:52 2026\n"
        "Pair  time (%) = 0.1 (20.0)\nNeigh time (%) = 0.05 (10.0)\nOther time (%) = 0.3 (60.0)\n"
        "Loop time of 1.5 on 1 procs for 600 steps with 400 atoms, finish time Mon Dec 21 02:38:53 2026\n"
        "Pair  time (%) = 0.3 (20.0)\nNeigh time (%) = 0.15 (10.0)\nOther time (%) = 0.9 (60.0)\n"
    )
    a, b = log_costs(lammps), log_costs(liggghts)
    assert a["loop_seconds"] == 2.5 and a["steps"] == 1000 and a["ranks"] == 2 and a["local_atoms"] == 2500
    assert a["sections"] == {"Pair": 1.2, "Modify": 0.8}
    assert b["loop_seconds"] == 2.0 and b["steps"] == 800 and b["atoms"] == 400
    assert b["sections"] == pytest.approx({"Pair": 0.4, "Neigh": 0.2, "Other": 1.2})
    assert log_costs("no run here") == {}
