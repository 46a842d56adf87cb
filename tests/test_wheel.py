"""A wheel of grainforge, installed into a fresh virtual environment away from the checkout, settles a
small pack with YADE and writes both decks: the engine scripts and templates ship inside the wheel."""

import json
import subprocess
import sys
import sysconfig
import textwrap
import venv
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, require_engine


@pytest.mark.engine
@pytest.mark.slow  # 33 s: a fresh virtual environment
def test_a_wheel_in_a_fresh_environment_settles_and_exports(tmp_path, snow):
    require_engine("yade")
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("grainforge-*.whl")
    env = tmp_path / "env"
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    # the dependencies come from this environment's site-packages (a path, so its editable grainforge is not
    # loaded); grainforge itself only from the wheel
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    Path(site, "grainforge-test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run(
        [str(py), "-m", "pip", "install", "--no-deps", "-q", str(wheel)], capture_output=True, text=True, timeout=600
    )
    assert inst.returncode == 0, inst.stderr[-3000:]
    work = tmp_path / "work"
    work.mkdir()
    np.save(work / "crop.npy", snow.data[:60, :60, :60])
    (work / "scene.toml").write_text(
        textwrap.dedent("""\
        output = "out"
        outputs = ["settled_pack", "yade_deck", "liggghts_deck", "lammps_deck"]
        [input]
        path = "crop.npy"
        [segment]
        allow_few_grains = true
        [bodies]
        source = "scan"
        spheres = 6
        mesh_faces = 200
        [settle]
        container = "cylinder"
        radius = 35.0
        height = 40.0
        unit = 1e-3
        max_steps = 4000
        check_every = 2000
    """)
    )
    code = textwrap.dedent("""
        import json, grainforge
        from grainforge.scene import run
        s = run("scene.toml")
        print(json.dumps({"file": grainforge.__file__, "settle": s["settle"], "export": s["export"]}))
    """)
    r = subprocess.run([str(py), "-c", code], cwd=work, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert str(env) in res["file"] and str(ROOT) not in res["file"]
    assert res["settle"]["steps"] > 0 and res["settle"]["grains"] > 10
    assert sorted(res["export"]["formats"]) == ["lammps", "liggghts", "yade"]
    out = work / "out"
    assert (out / "yade_deck" / "run.py").is_file() and (out / "yade_deck" / "grainforge_yade.py").is_file()
    assert (out / "liggghts_deck" / "in.pack").is_file() and (out / "settled_labels.tif").is_file()
    assert (out / "lammps_deck" / "in.pack").is_file()
