"""LAMMPS, run for real under ``mpirun -np 2``: the deck holds the bodies as exported (poses, masses, inertia),
gravity acts on each body as a whole, a settled pack stays at rest, the poses do not depend on the ranks."""

from __future__ import annotations

import numpy as np
import pytest

from grainforge import containers
from grainforge.bodies import build_bodies, moved, scaled
from grainforge.engines import Material, lammps
from grainforge.errors import EngineError, InputError
from grainforge.geometry import quat_to_matrix
from grainforge.settle import cloud, settle

UNIT = 1e-3  # metres per voxel: grains about 14 mm across


@pytest.fixture(scope="module")
def grains(snow):
    """The 16 largest snow grains (split by the distance transform, as this file's bounds were measured on),
    10-sphere clumps, voxel lengths."""
    from grainforge.segment import segment

    lab = segment(snow, split_by="distance").labels
    keep = np.argsort(np.bincount(lab.ravel())[1:])[-16:] + 1
    return build_bodies(np.where(np.isin(lab, keep), lab, 0), spacing=1.0, spheres=10, mesh_faces=None, workers=1)


@pytest.fixture(scope="module")
def loose(grains):
    """The grains in grainforge's loose cloud in a box: no two touch, none touches a wall."""
    box = containers.box(90.0, 90.0, 120.0)
    poses, _ = cloud(grains, box, rng=4)
    return moved(grains, poses), box


def test_member_masses_put_the_body_mass_at_its_centre(grains):
    """Independent of LAMMPS: the members' masses sum to the body's and their centre of mass is the body's."""
    for i in range(len(grains)):
        s = grains.sphere_body == i
        m = lammps.member_masses(grains.centers[s], grains.radii[s], 2.5, grains.centroid[i])
        assert np.all(m >= 0)
        assert abs(m.sum() - 2.5) < 1e-12
        com = (m[:, None] * grains.centers[s]).sum(0) / m.sum()
        assert np.linalg.norm(com - grains.centroid[i]) < 1e-9 * grains.equivalent_radius[i]


def test_round_trip_gravity_off(loose, tmp_path):
    """Gravity off, no contacts: after 300 steps on 2 ranks every pose is as exported to 1e-9 of d_eq, every
    body's mass and inertia tensor as given (LAMMPS' own from the infile)."""
    bodies, box = loose
    density = 2650.0
    deck = lammps.write_deck(tmp_path / "lammps_deck", bodies, box, material=Material(young=1e7), unit=UNIT)
    lammps.run_deck(deck, ranks=2, variables={"steps": 300, "gravity": 0})
    res = lammps.read_result(deck, bodies, unit=UNIT)
    si = scaled(bodies, UNIT)
    deq = 2 * si.equivalent_radius
    assert not res["lost"]
    pos = np.linalg.norm(res["poses"][:, :3] - si.centroid, axis=1) / deq
    rot = np.array([np.abs(quat_to_matrix(q) - np.eye(3)).max() for q in res["poses"][:, 3:]])
    assert pos.max() < 1e-9 and rot.max() < 1e-9
    mass_err = np.abs(res["mass"] / (density * si.volume) - 1)
    t = density * si.inertia
    inertia_err = np.linalg.norm(res["inertia"] - t, axis=(1, 2)) / np.linalg.norm(t, axis=(1, 2))
    assert mass_err.max() < 1e-9 and inertia_err.max() < 1e-6


def test_free_fall_of_bodies_is_exact(loose, tmp_path):
    """Gravity on, no contact yet: every body drops the same g t^2 / 2 (to the integrator's first-step
    offset of 1/n in n steps, as `grainforge.engines.physics.freefall_result` allows) without turning:
    gravity's force is the body's weight and its torque about the centre of mass zero, because the members'
    masses are balanced."""
    bodies, box = loose
    lifted = moved(bodies, np.c_[bodies.centroid + [0, 0, 400.0], np.tile([1.0, 0, 0, 0], (len(bodies), 1))])
    tall = containers.box(90.0, 90.0, 600.0)
    deck = lammps.write_deck(tmp_path / "d", lifted, tall, material=Material(young=1e7), unit=UNIT, dt=1e-5)
    lammps.run_deck(deck, ranks=2, variables={"steps": 2000, "every": 2000, "kinetic": 0})
    res = lammps.read_result(deck, lifted, unit=UNIT)
    si = scaled(lifted, UNIT)
    t = 2000 * 1e-5
    drop = si.centroid[:, 2] - res["poses"][:, 2]
    assert np.ptp(drop) < 1e-9 * drop.mean()
    assert abs(drop.mean() / (0.5 * 9.81 * t * t) - 1) < 2 / 2000
    rot = np.array([np.abs(quat_to_matrix(q) - np.eye(3)).max() for q in res["poses"][:, 3:]])
    assert rot.max() < 1e-9
    # the same poses on one rank: without contacts nothing depends on how the domain is cut
    one = lammps.write_deck(tmp_path / "d1", lifted, tall, material=Material(young=1e7), unit=UNIT, dt=1e-5)
    lammps.run_deck(one, ranks=1, variables={"steps": 2000, "every": 2000, "kinetic": 0})
    poses_one = lammps.read_result(one, lifted, unit=UNIT)["poses"]
    assert np.abs(poses_one[:, :3] - res["poses"][:, :3]).max() / UNIT < 1e-9 * 2 * lifted.equivalent_radius.min()
    # an initial downward speed: v0 t more
    fast = lammps.write_deck(tmp_path / "v", lifted, tall, material=Material(young=1e7), unit=UNIT, dt=1e-5, v0=0.5)
    lammps.run_deck(fast, ranks=2, variables={"steps": 2000, "every": 2000, "kinetic": 0})
    drop_v = si.centroid[:, 2] - lammps.read_result(fast, lifted, unit=UNIT)["poses"][:, 2]
    assert np.ptp(drop_v) < 1e-9 * drop_v.mean()
    assert abs((drop_v.mean() - drop.mean()) / (0.5 * t) - 1) < 2 / 2000
    with pytest.raises(InputError, match="v0"):
        lammps.write_deck(tmp_path / "bad_v", lifted, tall, material=Material(young=1e7), unit=UNIT, v0=-1.0)


def test_settle_then_run_on_stays_at_rest_and_ranks_agree(grains, tmp_path):
    """Settled with LAMMPS into a cylinder on 2 ranks, the domain really cut (both ranks hold atoms and ghosts):
    nothing lost, nothing outside, no deep overlap; the settled pack run on with gravity barely moves; one rank
    settles the same grains to the same pack height (a pour is chaotic: the ranks' different summation order
    moves single grains by a few thousandths of d_eq, so poses are compared exactly only without contacts,
    in the free-fall test)."""
    from grainforge.check import check

    cyl = containers.cylinder(45.0, 150.0, centre=(45.0, 45.0))
    kw = dict(
        engine="lammps", unit=UNIT, material=Material(young=5e6), max_steps=60000, check_every=2000, kinetic=1e-5, rng=2
    )
    res = settle(grains, cyl, workdir=tmp_path / "two", threads=1, ranks=2, **kw)
    assert res.settled and not len(res.escaped)
    final = moved(grains, res.poses)
    r = check(final, cyl, tolerance=0.01)
    assert r.pairs_over_tolerance == 0 and r.walls_over_tolerance == 0 and not len(r.outside), r.summary()
    c2 = res.costs  # the decomposition's cost, from LAMMPS' own timing breakdown
    assert c2["ranks"] == 2 and c2["atoms"] == grains.radii.size and c2["steps"] >= res.steps
    assert 0 < c2["comm_share"] < 1 and c2["ghost_atoms"] > 0 and c2["sections"]["Pair"] > 0
    assert c2["local_atoms"] == pytest.approx(grains.radii.size / 2, rel=0.5)
    one = settle(grains, cyl, workdir=tmp_path / "one", ranks=1, **kw)
    assert one.costs["ranks"] == 1
    deq = 2 * grains.equivalent_radius
    assert one.settled and not len(one.escaped)
    assert abs(one.poses[:, 2].mean() - res.poses[:, 2].mean()) / deq.mean() < 0.02
    deck = lammps.write_deck(tmp_path / "on", final, cyl, material=Material(young=5e6), unit=UNIT)
    lammps.run_deck(deck, ranks=2, variables={"steps": 2000, "every": 1000, "kinetic": 0})
    on = lammps.read_result(deck, final, unit=UNIT)
    moved_by = np.linalg.norm(on["poses"][:, :3] / UNIT - final.centroid, axis=1) / deq
    assert np.max(moved_by) < 0.01


def test_faults_name_the_fix(loose, tmp_path):
    bodies, box = loose
    with pytest.raises(EngineError, match="apt-get install lammps"):
        lammps.run_lammps(tmp_path / "in.pack", workdir=tmp_path, executable="/nonexistent/lmp")
    deck = lammps.write_deck(tmp_path / "bad", bodies, box, material=Material(young=1e7), unit=UNIT)
    with pytest.raises(EngineError, match="lammps_deck.log"):
        lammps.run_deck(deck, ranks=2, variables={"steps": "ten"})


def test_a_mesh_container_is_walled_by_frozen_spheres(grains, tmp_path):
    """An STL container (a faceted cylinder given as a mesh): its walls are frozen wall spheres in the deck; the
    grains settle in it on 2 ranks, none lost or outside, none through its faces (fcl, against the mesh)."""
    import trimesh

    from grainforge.check import check

    cyl = trimesh.creation.cylinder(radius=48.0, height=150.0, sections=20)
    cyl.apply_translation((48.0, 48.0, 75.0))
    mesh = containers.from_mesh(cyl)
    assert mesh.kind == "mesh"
    kw = dict(engine="lammps", unit=UNIT, material=Material(young=5e6), max_steps=60000, check_every=2000, rng=2)
    res = settle(grains, mesh, workdir=tmp_path / "m", ranks=2, kinetic=1e-5, **kw)
    assert res.settled and not len(res.escaped)
    final = moved(grains, res.poses)
    r = check(final, mesh, tolerance=0.01)
    assert r.pairs_over_tolerance == 0 and r.walls_over_tolerance == 0 and not len(r.outside), r.summary()
    assert final.centers[:, 2].min() - final.radii[final.centers[:, 2].argmin()] > -1e-6  # none through the floor
    data = (tmp_path / "m" / "deck" / "data.pack").read_text()
    n_wall = int(data.splitlines()[0].split(" wall spheres")[0].rsplit(" ", 1)[1])
    from grainforge.engines.physics import open_walls

    walls_v, walls_f = open_walls(moved(grains, res.start_poses), mesh)  # the deck's walls: up past the cloud
    area = trimesh.Trimesh(walls_v, walls_f).area
    assert 1 < n_wall * (grains.radii.min() ** 2) / area < 5  # faces split to edges of 0.7 to 1.4 r_min


def test_scene_settles_with_lammps_and_its_deck_runs_as_it_is(tmp_path, small_snow_npy):
    """A scene with [settle] engine = "lammps", ranks = 2 and the lammps_deck output: settled, checked by fcl, and
    the exported deck runs unchanged with a plain ``lmp -in in.pack`` (one process, no mpirun)."""
    import subprocess

    from grainforge.scene import run

    from test_scene import npy_scene

    scene = npy_scene(
        tmp_path,
        small_snow_npy,
        ["settled", "check", "lammps_deck", "summary"],
        '[bodies]\nsource = "scan"\nspheres = 8\nmesh_faces = 200\n'
        '[settle]\nengine = "lammps"\nranks = 2\ncontainer = "cylinder"\nradius = 35.0\nheight = 40.0\n'
        "unit = 1e-3\nmax_steps = 200000\ncheck_every = 2500\n",
    )
    s = run(scene)
    st, ck = s["settle"], s["check"]
    assert st["engine"] == "lammps" and st["settled"] and st["escaped"] == 0 and st["lost"] == 0
    assert ck["pairs_over_tolerance"] == 0 and ck["outside_container"] == 0 and ck["walls_over_tolerance"] == 0
    assert s["export"]["formats"] == ["lammps"]
    deck = tmp_path / "out" / "lammps_deck"
    assert {p.name for p in deck.iterdir()} >= {"in.pack", "data.pack", "bodies.rigid", "units.json"}
    proc = subprocess.run(
        ["lmp", "-in", "in.pack", "-var", "steps", "500", "-log", "none"],
        cwd=deck,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "grainforge-deck-done" in proc.stdout


def test_a_drag_on_the_bodies_is_fix_rigid_smalls_langevin_at_zero_temperature(loose, tmp_path):
    """``body_damping`` (s) puts a zero-temperature Langevin drag on the rigid bodies in the deck; without it the
    deck has none; a time that is not positive is refused before anything is written."""
    from grainforge.engines import DeckOptions

    bodies, box = loose
    plain = lammps.write_deck(tmp_path / "plain", bodies, box, material=Material(young=1e7), unit=UNIT)
    damped = lammps.write_deck(
        tmp_path / "damped", bodies, box, material=Material(young=1e7), unit=UNIT, body_damping=0.04
    )
    line = [x for x in (damped / "in.pack").read_text().splitlines() if x.startswith("fix bodies")]
    assert line == ["fix bodies grains rigid/small molecule infile bodies.rigid langevin 0.0 0.0 0.04 48271"]
    assert "langevin" not in (plain / "in.pack").read_text()
    with pytest.raises(InputError, match="body_damping"):
        DeckOptions(body_damping=-1.0)
