"""DEM decks (the export issue): written, run as they are in the real engines, and read back.

Round trip: a pack whose bodies do not touch (grainforge's loose cloud) is exported, each engine runs a
few hundred steps without gravity, and the poses, masses and inertia tensors it reports must be the
exported ones (poses within 1e-6 of the equivalent diameter, mass and inertia within 1 %). A settled
pack, exported and run on with gravity, stays at rest.
"""

import json

import numpy as np
import pytest

from grainforge import containers
from grainforge import export as ex
from grainforge.bodies import build_bodies, moved, scaled
from grainforge.engines import Material, liggghts, yade
from grainforge.engines.physics import Units
from grainforge.errors import EngineError, InputError
from grainforge.geometry import quat_to_matrix
from grainforge.settle import cloud, settle

from conftest import require_engine

UNIT = 1e-3  # metres per voxel: grains about 14 mm across


@pytest.fixture(scope="module")
def grains(snow_segmentation):
    """The 16 largest snow grains, 10-sphere greedy covers (``iterations = 0``), voxel lengths.

    The covers, not the fitted clumps: settled by YADE (seed 1), the fitted clumps of these grains leave one
    perched on top (z 56 of the cylinder's 60) which LIGGGHTS' Hertz contacts roll by 0.11 d_eq, a new rest
    and not a deck's fault; the covers' pile re-seats by at most 0.029 d_eq, which the tests below bound."""
    lab = snow_segmentation.labels
    keep = np.argsort(np.bincount(lab.ravel())[1:])[-16:] + 1
    sub = np.where(np.isin(lab, keep), lab, 0)
    return build_bodies(sub, spacing=1.0, spheres=10, mesh_faces=200, workers=1, iterations=0)


@pytest.fixture(scope="module")
def loose(grains):
    """The grains in grainforge's loose cloud in a box: no two touch, none touches a wall."""
    box = containers.box(90.0, 90.0, 120.0)
    poses, _ = cloud(grains, box, rng=4)
    return moved(grains, poses), box


def _errors(res, bodies, density):
    si = scaled(bodies, UNIT)
    deq = 2 * si.equivalent_radius
    pos = np.linalg.norm(res["poses"][:, :3] - si.centroid, axis=1) / deq
    rot = np.array([np.abs(quat_to_matrix(q) - np.eye(3)).max() for q in res["poses"][:, 3:]])
    mass = np.abs(res["mass"] / (density * si.volume) - 1)
    t = density * si.inertia
    inertia = np.linalg.norm(res["inertia"] - t, axis=(1, 2)) / np.linalg.norm(t, axis=(1, 2))
    return pos, rot, mass, inertia


def _assert_as_exported(res, bodies, density):
    """Poses within 1e-6 of d_eq (and of a turn), mass and inertia within 1 %."""
    pos, rot, mass, inertia = _errors(res, bodies, density)
    assert pos.max() < 1e-6 and rot.max() < 1e-6
    assert mass.max() < 0.01 and inertia.max() < 0.01


@pytest.mark.engine
def test_yade_deck_round_trip_without_gravity(loose, tmp_path):
    require_engine("yade")
    bodies, box = loose
    mat = Material(young=1e7)
    deck = yade.write_deck(tmp_path / "yade_deck", bodies, box, material=mat, unit=UNIT)
    assert sorted(p.name for p in deck.iterdir()) == [
        "bodies.csv",
        "clumps.txt",
        "container.stl",
        "deck.json",
        "grainforge_yade.py",
        "run.py",
    ]
    yade.run_deck(deck, "steps=300", "gravity=0")
    res = yade.read_result(deck)
    assert res["steps"] == 300
    _assert_as_exported(res, bodies, mat.density)


@pytest.mark.engine
@pytest.mark.parametrize("batch", [liggghts.INSERT_BATCH, 5])
def test_liggghts_deck_round_trip_without_gravity(loose, tmp_path, batch):
    """All 16 bodies inserted in one step, or 5 per step (4 batches, the last of one body): LIGGGHTS sees only
    one batch's templates at a time, their multisphere types restarting at 1."""
    require_engine("liggghts")
    bodies, box = loose
    mat = Material(young=1e7)
    deck = liggghts.write_deck(tmp_path / "liggghts_deck", bodies, box, material=mat, unit=UNIT, insert_batch=batch)
    assert {"in.pack", "place.in", "container.stl", "templates"} <= {p.name for p in deck.iterdir()}
    assert len(list((deck / "templates").glob("body_*.txt"))) == len(bodies)
    place = (deck / "place.in").read_text()
    assert place.count("\nrun 1") == -(-len(bodies) // batch) and place.count("unfix tmpl") == len(bodies)
    liggghts.run_deck(deck, variables={"steps": 300, "gravity": 0})
    res = liggghts.read_result(deck, bodies, unit=UNIT)
    _assert_as_exported(res, bodies, mat.density)
    # LIGGGHTS' own body centre is the grain's centroid (use_density: no Monte-Carlo centre)
    si = scaled(bodies, UNIT)
    assert np.abs(res["body_centre"] - si.centroid).max() / (2 * si.equivalent_radius.min()) < 1e-6


def _settled_in(engine, grains, workdir):
    """The grains settled by ``engine`` into a cylinder (E = 1e7 Pa), at their settled poses."""
    require_engine(engine)
    cyl = containers.cylinder(40.0, 60.0)
    res = settle(
        grains,
        cyl,
        workdir=workdir,
        engine=engine,
        unit=UNIT,
        material=Material(young=1e7),
        max_steps=60000,
        check_every=2000,
        rng=1,
        v0=0.3,
    )
    assert res.settled and len(res.escaped) == 0
    return moved(grains, res.poses), cyl


@pytest.fixture(scope="module")
def settled(grains, tmp_path_factory):
    """The grains settled by YADE (its linear contacts)."""
    return _settled_in("yade", grains, tmp_path_factory.mktemp("settle"))


@pytest.fixture(scope="module")
def settled_liggghts(grains, tmp_path_factory):
    """The grains settled by LIGGGHTS (its Hertz contacts) into the same cylinder."""
    return _settled_in("liggghts", grains, tmp_path_factory.mktemp("settle_liggghts"))


@pytest.mark.engine
def test_settled_pack_stays_at_rest_in_yade(settled, tmp_path):
    bodies, cyl = settled
    deck = yade.write_deck(tmp_path / "yade_deck", bodies, cyl, material=Material(young=1e7), unit=UNIT)
    yade.run_deck(deck, "steps=3000", "check_every=500")
    res = yade.read_result(deck)
    ke = np.array(res["history"]["kinetic"])
    assert np.all(np.isfinite(ke)) and ke.max() < 1e-4  # over M g d_eq: at rest, no burst
    pos, _, _, _ = _errors(res, bodies, 2650.0)
    assert pos.max() < 0.01  # no grain moved by 1 % of its size
    final = res["poses"][:, :3] / UNIT
    assert cyl.contains(final, top=np.inf).all()


@pytest.mark.engine
def test_settled_pack_stays_at_rest_in_liggghts(settled_liggghts, tmp_path):
    bodies, cyl = settled_liggghts
    deck = liggghts.write_deck(tmp_path / "liggghts_deck", bodies, cyl, material=Material(young=1e7), unit=UNIT)
    # all 6000 steps, the settled test off: the contacts' forces are rebuilt from the overlaps at the start
    run = liggghts.run_deck(deck, variables={"steps": 6000, "every": 500, "kinetic": 0})
    res = liggghts.read_result(deck, bodies, unit=UNIT)
    pos, _, _, _ = _errors(res, bodies, 2650.0)
    assert np.all(np.isfinite(res["poses"]))
    assert pos.max() < 0.01  # no grain moved by 1 % of its size
    assert cyl.contains(res["poses"][:, :3] / UNIT, top=np.inf).all()
    # thermo: step, atoms, ke (the deck's units); every atom kept, the kinetic energy small against M g d_eq
    rows = [
        l.split()
        for l in run.log_text().splitlines()
        if l.split()[:1] and l.split()[0].isdigit() and len(l.split()) == 3
    ]
    # the bodies are inserted one step per batch before the loop's first thermo line: every atom there
    assert int(rows[0][0]) == -(-len(bodies) // liggghts.INSERT_BATCH)
    assert all(int(r[1]) == bodies.radii.size for r in rows)
    si = scaled(bodies, UNIT)
    units = Units(json.loads((deck / "units.json").read_text())["units"])
    assert units.name == "micro"  # a 8 cm cylinder: coordinates below 1e6 um
    scale = 2650.0 * si.volume.sum() * 9.81 * 2 * si.equivalent_radius.mean() * units.energy
    ke = np.array([float(r[2]) for r in rows[1:]]) / scale
    assert ke.max() < 1e-3 and ke[-1] < 1e-8 and ke[-1] < ke.max() * 1e-3


@pytest.mark.engine
def test_yade_compression_study_writes_a_rising_stress_strain_curve(settled, tmp_path):
    bodies, cyl = settled
    deck = yade.write_deck(
        tmp_path / "yade_deck",
        bodies,
        cyl,
        material=Material(young=1e7),
        unit=UNIT,
        study="compression",
        strain=0.004,
        strain_rate=0.5,
        check_every=20,
    )
    yade.run_deck(deck)
    rows = np.loadtxt(deck / "study.csv", delimiter=",", skiprows=1, ndmin=2)
    strain, stress = rows[:, 2], rows[:, 3]
    assert len(rows) >= 5 and strain[-1] >= 0.004 and np.all(np.diff(strain) > 0)
    assert stress[-1] > 0 and stress[-1] > stress[len(stress) // 2] >= 0


def test_vtk_deck_has_spheres_meshes_and_container(loose, tmp_path):
    import pyvista as pv

    bodies, box = loose
    folder = ex.write_vtk_deck(tmp_path / "vtk", bodies, box)
    spheres = pv.read(folder / "spheres.vtp")
    assert spheres.n_points == bodies.radii.size
    assert np.allclose(spheres["radius"], bodies.radii)
    assert set(np.unique(spheres["body"])) == set(range(len(bodies)))
    assert pv.read(folder / "meshes.vtp").n_cells == len(bodies.faces)
    assert pv.read(folder / "container.vtp").n_cells == len(box.faces)


def test_bad_exports_are_refused(loose, tmp_path):
    bodies, box = loose
    mat = Material()
    with pytest.raises(InputError, match="study must be"):
        yade.write_deck(tmp_path / "a", bodies, box, material=mat, study="shear")
    with pytest.raises(InputError, match="unit"):
        yade.write_deck(tmp_path / "a", bodies, box, material=mat, unit=float("nan"))
    with pytest.raises(InputError, match="formats"):
        ex.export(bodies, box, tmp_path, formats=("abaqus",), material=mat)
    lost = moved(bodies, np.full((len(bodies), 7), np.nan))
    with pytest.raises(InputError, match="non-finite"):
        liggghts.write_deck(tmp_path / "b", lost, box, material=mat)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    shifted = moved(
        bodies, np.c_[bodies.centroid - [bodies.centroid[0, 0], 0, 0], np.tile([1.0, 0, 0, 0], (len(bodies), 1))]
    )
    with pytest.raises(InputError, match="centre on or outside the container's walls"):
        yade.write_deck(tmp_path / "c", shifted, box, material=mat)  # body 0's centroid on the wall x = 0
    with pytest.raises(InputError, match="not a grainforge YADE deck"):
        yade.run_deck(tmp_path)


@pytest.mark.engine
def test_engine_failures_name_the_log(loose, tmp_path):
    require_engine("yade")
    require_engine("liggghts")
    bodies, box = loose
    mat = Material(young=1e7)
    out = ex.export(bodies, box, tmp_path, formats=("yade", "liggghts"), material=mat, unit=UNIT)
    with pytest.raises(EngineError, match="cannot start|not found|no such"):
        yade.run_deck(out["yade"], executable="/nonexistent/yade")
    # a crash: the deck asks for a study run.py does not know
    with pytest.raises(EngineError, match=r"exited with code .*yade_deck\.log"):
        yade.run_deck(out["yade"], "study=shear")
    # a LIGGGHTS deck with a template file gone
    (out["liggghts"] / "templates" / "body_00003.txt").unlink()
    with pytest.raises(EngineError, match=r"liggghts_deck\.log"):
        liggghts.run_deck(out["liggghts"], variables={"steps": 10})
