"""Blocked generation (`grainforge.generate.blocks`) on a Dask LocalCluster: the blocks' plan, one pack whatever the
workers, unique labels, no block structure, a worker killed mid-run, Ctrl-C, a rerun that reuses blocks."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from grainforge.generate import GenerateOptions, generate
from grainforge.generate.blocks import STRIDE, generate_blocked, plan_blocks

#: a small grid cut into 4 slabs of 32 (2 templates of 16): two phases of two blocks
SHAPE = (128, 48, 48)
OPTS = GenerateOptions(template=16, overlap=4)


def _blocks():
    return plan_blocks(SHAPE, (16,) * 3, (4,) * 3, "auto")


@pytest.fixture(scope="module")
def alone(snow_sample, tmp_path_factory):
    """The small grid's blocked pack made in this process, and its store (the reference the other runs match)."""
    store = tmp_path_factory.mktemp("blocks") / "one"
    return _blocked(snow_sample, store), store


def _blocked(sample, store, client=None, seed=3, info=None):
    return generate_blocked(sample, np.ones(SHAPE, bool), OPTS, _blocks(), seed=seed, store=store, client=client,
                            info=info)  # fmt: skip


def test_the_blocks_tile_the_grid_and_a_phase_s_blocks_never_touch():
    shape = (200, 300, 90)
    blocks = plan_blocks(shape, (16, 16, 16), (4, 4, 4), [50, 60, 90])
    cover = np.zeros(shape, np.int32)
    for b in blocks:
        cover[b.core_slices] += 1
    assert (cover == 1).all()  # every voxel in one core
    assert len({b.phase for b in blocks}) == 4  # z and y cut: four colours
    done = np.zeros(shape, bool)
    for phase in sorted({b.phase for b in blocks}):
        mine = [b for b in blocks if b.phase == phase]
        seen = np.zeros(shape, np.int32)
        for b in mine:
            seen[b.window_slices] += 1
            outside = np.ones(shape, bool)
            outside[b.core_slices] = False
            window = np.zeros(shape, bool)
            window[b.window_slices] = True
            assert done[window & outside].all()  # a window reaches only into blocks already made
        assert seen.max() == 1  # windows of one phase are disjoint: they run at the same time
        for b in mine:
            done[b.core_slices] = True
    assert plan_blocks((60, 48, 48), (16,) * 3, (4,) * 3, "auto") == []  # too small: one piece
    assert plan_blocks(shape, (16,) * 3, (4,) * 3, "none") == []


def test_a_block_makes_again_the_grains_its_neighbours_ended_at_its_faces():
    """The grains of a neighbour at the core's face that lie whole in the window are freed with the pore space
    nearest them; a grain that reaches the window's edge (it may go on) and one off the face stay."""
    from grainforge.generate.blocks import Block, _face_grains

    block = Block(0, 1, ((10, 20), (0, 8), (0, 8)), ((4, 26), (0, 8), (0, 8)), (10, 8, 8))
    prev = np.zeros((22, 8, 8), np.int64)  # window voxels; the core is window z 6..15
    prev[2:6, 1:4, 1:4] = 5  # at the face (window z 5), whole inside the window
    prev[0:6, 5:8, 5:8] = 7  # at the face, but on the window's lower edge (z 0, inside the grid)
    prev[18:21, 2:6, 2:6] = 9  # below the upper face (window z 16), not touching it
    frozen = np.ones(prev.shape, bool)
    frozen[6:16] = False
    freed = _face_grains(block, prev, frozen, (30, 8, 8))
    assert freed[prev == 5].all() and not freed[(prev == 7) | (prev == 9)].any()
    assert freed[2:6, 0, 1:4].all()  # the pores next to grain 5 go with it
    assert not freed[20:, 2:6, 2:6].any() and not freed[6:16].any()  # grain 9's pores and the core (not frozen)


def test_a_blocked_pack_is_one_pack_whatever_the_workers(snow_sample, alone, tmp_path):
    from distributed import Client, LocalCluster

    alone = alone[0]
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, Client(cluster) as c:
        info = {}
        two = _blocked(snow_sample, tmp_path / "two", client=c, info=info)
        pids = {json.loads(p.read_text())["pid"] for p in (tmp_path / "two" / "records").glob("*.json")}
    assert np.array_equal(alone.labels, two.labels)  # each block its own stream: the workers change nothing
    assert len(pids) == 2 and os.getpid() not in pids  # both workers ran blocks
    assert info["blocks"] == 4
    labels = two.labels
    n = int(labels.max())
    assert n == two.n_grains and np.array_equal(np.unique(labels), np.arange(n + 1))  # 1..n, each used
    assert labels.max() < STRIDE
    from scipy import ndimage as ndi

    pieces = sum(ndi.label(labels[sl] == g)[1] for g, sl in enumerate(ndi.find_objects(labels), 1))
    assert pieces == n  # one label, one grain: no two blocks gave the same label to different grains


def test_a_blocked_pack_shows_no_block_structure(snow_sample, alone):
    """Porosity within the overlap of the three block faces against the rest, and the pack's porosity, against
    one-piece packs of the same grid."""
    from grainforge.metrics import two_point

    pack = alone[0]
    serial = [generate(snow_sample, SHAPE, OPTS, rng=s) for s in (3, 4)]
    faces = np.zeros(SHAPE[0], bool)
    for z in (32, 64, 96):
        faces[z - 4 : z + 4] = True

    def split(lab):
        solid = lab > 0
        return 1 - solid[faces].mean(), 1 - solid[~faces].mean()

    near, away = split(pack.labels)
    spread = [abs(a - b) for a, b in map(split, (p.labels for p in serial))]
    assert abs(near - away) < max(spread) + 0.03, (near, away, spread)
    porosities = [p.porosity for p in serial]
    assert min(porosities) - 0.03 < pack.porosity < max(porosities) + 0.03

    # S2 across the faces (along z) against S2 along y and x of the same pack, which no face crosses: the porosity
    # is the same on both sides of the comparison (between two one-piece packs of this grid S2 differs by up to
    # 0.034, their porosities), and a structure at the faces shows as a z that differs from y and x
    def anisotropy(lab):
        z, y, x = (two_point(lab > 0, axis=a, max_lag=12) for a in range(3))
        return np.max(np.abs(z - (y + x) / 2))

    assert anisotropy(pack.labels) < max(anisotropy(p.labels) for p in serial) + 0.01

    # grains continued across a block face keep one label: as many grains cross the faces as in one piece
    def crossing(lab):
        return sum(np.intersect1d(lab[z - 1][lab[z - 1] > 0], lab[z][lab[z] > 0]).size for z in (32, 64, 96))

    assert crossing(pack.labels) > 0.6 * np.mean([crossing(p.labels) for p in serial])

    # grains ending flat at a face (at least 10 voxels in the layer on one side, none on the other): as few as at
    # the same planes in one piece, give or take two a face (the block after a face makes those grains again)
    def flat_ends(lab):
        n = 0
        for z in (32, 64, 96):
            for a, b in ((lab[z - 1], lab[z]), (lab[z], lab[z - 1])):
                ids, counts = np.unique(a[a > 0], return_counts=True)
                n += np.setdiff1d(ids[counts >= 10], b).size
        return n

    assert flat_ends(pack.labels) <= max(flat_ends(p.labels) for p in serial) + 2 * 3


def test_a_killed_worker_s_block_runs_again_and_the_pack_completes(snow_sample, alone, tmp_path):
    from distributed import Client, LocalCluster

    alone = alone[0]
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, Client(cluster) as c:
        pids = c.run(os.getpid)
        out = {}
        t = threading.Thread(target=lambda: out.update(pack=_blocked(snow_sample, tmp_path / "two", client=c)))
        t.start()
        deadline = time.time() + 120
        while not any(c.processing().values()) and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # a block under way
        victim = next(w for w, tasks in c.processing().items() if tasks)
        os.kill(pids[victim], signal.SIGKILL)
        t.join(timeout=600)
        assert not t.is_alive()
    assert np.array_equal(out["pack"].labels, alone.labels)


def test_a_rerun_reuses_the_finished_blocks(snow_sample, alone, tmp_path):
    import shutil

    from grainforge.generate.blocks import chunk_shape, open_store, pack_key

    first, made = alone
    store = tmp_path / "store"
    shutil.copytree(made, store)
    # as if the run had stopped in the last block's writes: its saved voxels are written again, not made again on
    # what it half changed (a block stopped while it computes is made again: the killed worker's test)
    (store / "records" / "3.json").unlink()
    info = {}
    again = _blocked(snow_sample, store, info=info)
    assert info["reused"] == 3
    assert np.array_equal(first.labels, again.labels)
    # another pack (another seed): its key differs, and the store is made anew, its finished blocks forgotten
    import zarr

    mask = np.ones(SHAPE, bool)
    assert pack_key(snow_sample, mask, OPTS, 3, _blocks()) != pack_key(snow_sample, mask, OPTS, 4, _blocks())
    stored = zarr.open_group(str(store), mode="r").attrs["key"]
    assert open_store(store, SHAPE, chunk_shape(_blocks(), SHAPE), stored, mask)["done"][...].all()  # kept
    root = open_store(store, SHAPE, chunk_shape(_blocks(), SHAPE), "another pack", mask)
    assert not any((store / "records").iterdir()) and not root["done"][...].any()


def _descendants(pid):
    import psutil

    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


@pytest.mark.parametrize(
    "sig,code",
    [(signal.SIGINT, 130), pytest.param(signal.SIGTERM, 128 + signal.SIGTERM, marks=pytest.mark.slow)],
)  # SIGTERM's path through the CLI is the engines' (tests/test_faults.py); here in `make test-all`
def test_ctrl_c_ends_the_cluster_and_every_worker(tmp_path, sig, code):
    scene = tmp_path / "scene.toml"
    scene.write_text(
        'output = "out"\noutputs = ["pack"]\n[input]\npath = "grainforge:snow"\n'
        "[generate]\nshape = [256, 100, 100]\ntemplate = 32\noverlap = 8\n[parallel]\nworkers = 2\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "grainforge.cli", "run", str(scene)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline, kids, workers = time.time() + 300, [], []
    while time.time() < deadline and proc.poll() is None:
        kids = _descendants(proc.pid)
        workers = [k for k in kids if "spawn_main" in " ".join(k.cmdline())]
        if len(workers) >= 2 and any((tmp_path / "out" / ".cache").glob("*.blocks/records/*.json")):
            break  # the two workers, and a block finished: the next under way
        time.sleep(0.2)
    assert proc.poll() is None and len(workers) >= 2, "the cluster never started"
    time.sleep(1.0)
    kids = _descendants(proc.pid)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "Traceback" not in err
    time.sleep(1.0)
    assert not [k.pid for k in kids if k.is_running() and k.status() != "zombie"]


@pytest.mark.parametrize(
    "table,words",
    [
        ("workers = 0", "workers = 0: must be 'auto' or a whole number"),
        ("threads = 2", "unknown key 'threads' in [parallel]"),
        ('block = "big"', "block = 'big': must be 'auto', 'none' or positive sizes"),
        ('scheduler = "host:8786"', "give an address like 'tcp://host:8786'"),
        ('jobqueue = "lsf"', "jobqueue = 'lsf': must be 'slurm' or 'pbs'"),
    ],
)
def test_a_bad_parallel_table_is_said_when_the_scene_is_read(table, words):
    import tomllib
    from pathlib import Path

    from grainforge.errors import SceneError
    from grainforge.scene import parse_scene

    raw = tomllib.loads(f'outputs = ["pack"]\n[input]\npath = "grainforge:snow"\n[parallel]\n{table}\n')
    with pytest.raises(SceneError, match=re.escape(words)):
        parse_scene(raw, output=Path("/nonexistent/out"))


def test_the_blocks_are_part_of_the_pack_s_cache_key_and_the_workers_are_not():
    import tomllib
    from pathlib import Path

    from grainforge.scene import parse_scene
    from grainforge.scene.plan import plan

    def key(parallel):
        raw = tomllib.loads(f'outputs = ["pack"]\n[input]\npath = "grainforge:snow"\n[parallel]\n{parallel}\n')
        steps = plan(parse_scene(raw, output=Path("/nonexistent/out")))
        return next(s.key for s in steps if s.stage == "generate")

    assert key("workers = 1") == key("workers = 2")  # each block its own stream: the same pack
    assert key("workers = 1") != key('block = "none"')


def test_a_grid_larger_than_memory_is_said_before_it_is_made(tmp_path):
    from grainforge.errors import InputError
    from grainforge.scene import run

    scene = tmp_path / "scene.toml"
    scene.write_text(
        'output = "out"\noutputs = ["pack"]\n[input]\npath = "grainforge:snow"\n'
        "[generate]\nshape = [4096, 4096, 4096]\n"
    )  # 2 TiB once assembled
    with pytest.raises(InputError, match="GiB available: give a smaller grid"):
        run(scene)
    assert not list((tmp_path / "out" / ".cache").glob("*.blocks"))


@pytest.mark.slow  # about 35 s: in `make test-all`
def test_a_scene_pointed_at_an_existing_cluster_makes_its_blocks_and_bodies_there(tmp_path):
    """A Dask scheduler and two workers started apart (as on a cluster); the scene names the scheduler."""
    from distributed import Client

    from grainforge.scene import run

    bin_dir = os.path.dirname(sys.executable)
    sfile = tmp_path / "scheduler.json"
    procs = [
        subprocess.Popen([os.path.join(bin_dir, "dask"), "scheduler", "--scheduler-file", str(sfile), "--port", "0",
                          "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ]  # fmt: skip
    try:
        deadline = time.time() + 60
        while not sfile.exists() and time.time() < deadline:
            time.sleep(0.2)
        address = json.loads(sfile.read_text())["address"]
        procs.append(
            subprocess.Popen([os.path.join(bin_dir, "dask"), "worker", "--scheduler-file", str(sfile), "--nworkers",
                              "2", "--nthreads", "1", "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        )  # fmt: skip
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
            scene = tmp_path / "scene.toml"
            scene.write_text(
                'output = "out"\noutputs = ["pack", "clumps"]\n[input]\npath = "grainforge:snow"\n'
                "[generate]\nshape = [128, 48, 48]\ntemplate = 16\noverlap = 4\n"
                f'[bodies]\nspheres = 4\nmesh_faces = 100\n[parallel]\nscheduler = "{address}"\n'
            )
            summary = run(scene)
            seen = c.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
        assert summary["generate"]["blocks"] == 4 and summary["generate"]["workers"] == 2
        assert summary["bodies"]["count"] > 20
        assert "grainforge-block" in seen and "batch" in seen  # the blocks and the bodies ran on that cluster
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=60)
