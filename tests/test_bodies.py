"""Bodies (first part of the bodies issue): exact mass properties and greedy multi-sphere clumps."""

import numpy as np
import pytest

from grainforge.bodies import clump, clump_errors, mass_properties
from grainforge.errors import InputError

from shapes import ball, box, ellipsoid


def test_mass_properties_of_a_box_are_exact():
    m = box(4, 6, 10, pad=2)
    sp = (0.5, 1.0, 2.0)
    mp = mass_properties(m, spacing=sp)
    a, b, c = 4 * 0.5, 6 * 1.0, 10 * 2.0  # side lengths along z, y, x
    V = a * b * c
    assert mp.volume == pytest.approx(V)
    expected = V / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(mp.inertia, expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(mp.centroid, (np.array([2, 2, 2]) + (np.array([4, 6, 10]) - 1) / 2) * sp)
    assert np.linalg.det(mp.axes) == pytest.approx(1.0)


def test_mass_properties_of_a_ball_converge():
    for r, tol in [(6, 0.06), (12, 0.02)]:
        mp = mass_properties(ball(r))
        exact = 0.4 * (4 / 3 * np.pi * r**3) * r * r
        assert np.allclose(mp.principal, exact, rtol=tol)


def test_clump_precision_and_dem_cost_on_an_ellipsoid():
    m = ellipsoid(12, 8, 6)
    c = clump(m, spheres=30)
    e = clump_errors(m, c)
    # Ferellec-McDowell, measured here: 0.943 with 29 spheres, with r_min as small as 0.02 r_eq
    assert e.precision > 0.943 and e.spheres <= 30
    assert e.rmin_over_req >= 0.3
    assert e.dice > 0.97 and e.volume_error < 0.05 and e.hausdorff_over_deq < 0.1
    assert e.centroid_offset_over_deq < 0.01


def test_more_spheres_never_lower_precision():
    m = box(14, 14, 14)
    precs = [clump_errors(m, clump(m, spheres=n)).precision for n in (10, 20, 40)]
    assert precs == sorted(precs)


def test_cube_never_collapses_to_one_sphere():
    m = box(12, 12, 12)
    c = clump(m, spheres=20)
    assert c.n_spheres >= 8
    assert clump_errors(m, c).precision > 0.85


def test_needle_gets_spheres_along_its_length():
    m = ellipsoid(30, 3, 3)  # aspect ratio 10 along z
    c = clump(m, spheres=20)
    z = c.centers[:, 0]
    length = m.any(axis=(1, 2)).sum()
    assert (z.max() - z.min()) > 0.8 * length - 2 * c.radii.max()
    assert clump_errors(m, c).precision > 0.85


@pytest.mark.parametrize("shape", ["tiny", "plate"])
def test_small_and_thin_grains_give_valid_clumps(shape):
    if shape == "tiny":
        m = np.zeros((6, 6, 6), bool)
        m[2:4, 2:4, 2:4] = True
    else:
        m = np.zeros((5, 20, 20), bool)
        m[2, 4:16, 4:16] = True
    # a one-voxel plate holds only spheres of one voxel's radius: it takes many of them
    c = clump(m, spheres=80)
    assert c.n_spheres >= 2
    assert np.all(np.isfinite(c.centers)) and np.all(c.radii > 0)
    assert clump_errors(m, c).dice > 0.5


@pytest.mark.parametrize("voxels", [1, 2, 8, 27])
def test_no_member_lies_inside_another_even_in_a_tiny_grain(voxels):
    """A member inside another adds nothing to the clump and two at one place break LAMMPS' rigid/small: the
    fitted clump of a grain of one to 27 voxels has at least two members, none inside another."""
    from grainforge.bodies import body_from_mask

    m = np.zeros((7, 7, 7), bool)
    m.flat[np.ravel_multi_index(np.unravel_index(np.arange(voxels), (3, 3, 3)), (7, 7, 7)) + 2 * (49 + 7 + 1)] = True
    b = body_from_mask(m, spheres=10, mesh_faces=None)
    c, r = b.centers, b.radii
    inside = np.linalg.norm(c[:, None] - c[None], axis=2) + r[:, None] <= r[None, :] + 1e-9
    np.fill_diagonal(inside, False)
    assert len(r) >= 2 and not inside.any()


def test_bad_requests():
    m = ball(5)
    assert clump(m, spheres=1).n_spheres == 1
    with pytest.raises(InputError, match="at least 1 sphere"):
        clump(m, spheres=0)
    with pytest.raises(InputError, match="empty"):
        clump(np.zeros((5, 5, 5), bool))
    with pytest.raises(InputError, match="precision must be"):
        clump(m, precision=1.5)


def test_precision_target_stops_early():
    m = ellipsoid(12, 8, 6)
    c = clump(m, spheres=60, precision=0.9)
    assert c.n_spheres < 30 and clump_errors(m, c).precision >= 0.9


# ----------------------------------------------------------------------------------------------
# meshes, mesh input, bodies of a labelled image, writers
# ----------------------------------------------------------------------------------------------
import trimesh  # noqa: E402

from grainforge.bodies import BodySet, body_from_mask, body_from_mesh, build_bodies, grain_body_mesh, load_mesh  # noqa: E402
from grainforge.io import dem  # noqa: E402


def _torus(R=10, r=4):
    n = R + r + 3
    z, y, x = np.mgrid[-r - 3 : r + 4, -n : n + 1, -n : n + 1]
    return (np.hypot(x, y) - R) ** 2 + z**2 <= r * r


EXTREME = {
    "needle": lambda: ellipsoid(30, 3, 3),
    "flake": lambda: ellipsoid(3, 30, 30),
    "plate": lambda: np.pad(np.ones((1, 12, 12), bool), 3),
    "through_hole": _torus,
    "eight_voxels": lambda: np.pad(np.ones((2, 2, 2), bool), 3),
    "cube": lambda: box(12, 12, 12),
}


@pytest.mark.parametrize("name", list(EXTREME))
def test_extreme_grains_give_watertight_meshes_and_valid_clumps(name):
    m = EXTREME[name]()
    b = body_from_mask(m, spacing=0.5, spheres=20)
    mesh = b.mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert b.n_spheres >= 2 and np.all(b.radii > 0) and np.all(np.isfinite(b.centers))
    assert b.volume == pytest.approx(m.sum() * 0.125)  # exact: voxels of 0.5
    # the mesh encloses about the grain's volume (thin shapes lose most to the smooth surface)
    assert b.errors["mesh_volume_error"] < (0.5 if name in ("plate", "eight_voxels") else 0.12)
    if name == "through_hole":
        assert mesh.euler_number == 0  # genus 1: the hole stays open
    if name == "cube":
        assert b.n_spheres >= 8


def test_mesh_is_decimated_to_the_target_and_stays_close():
    m = ellipsoid(16, 11, 8)
    full = grain_body_mesh(m, faces=0)
    small = grain_body_mesh(m, faces=500)
    assert len(full.faces) > 2000 and len(small.faces) <= 520
    assert small.is_watertight and small.is_winding_consistent
    assert small.volume == pytest.approx(full.volume, rel=0.01)
    exact = 4 / 3 * np.pi * 16 * 11 * 8
    assert small.volume == pytest.approx(exact, rel=0.03)


def test_engine_frame_is_the_same_points_in_x_y_z_order():
    m = ellipsoid(12, 4, 4)  # long along z (axis 0)
    b = body_from_mask(m, spacing=(2.0, 1.0, 1.0), offset=(100.0, 0.0, 0.0))
    lo, hi = b.vertices.min(0), b.vertices.max(0)
    ext = hi - lo
    assert ext[2] > 2 * ext[0]  # z is the third engine coordinate
    assert b.centroid[2] == pytest.approx(100.0 + (m.shape[0] - 1) / 2 * 2.0, abs=0.3)
    w, axes = b.principal()
    assert abs(axes[2, 0]) > 0.99  # the smallest moment is about the long (z) axis


def test_mesh_input_uses_the_mesh_mass_properties(tmp_path):
    box_mesh = trimesh.creation.box(extents=(2.0, 4.0, 8.0))
    box_mesh.apply_translation((1.0, 2.0, 3.0))
    path = tmp_path / "grain.stl"
    box_mesh.export(path)
    b = body_from_mesh(path, spheres=30)
    assert b.volume == pytest.approx(64.0)
    np.testing.assert_allclose(b.centroid, (1.0, 2.0, 3.0), atol=1e-9)
    np.testing.assert_allclose(np.diag(b.inertia), 64 / 12 * np.array([16 + 64, 4 + 64, 4 + 16]), rtol=1e-9)
    # spheres sit inside the box's span along each axis, and cover it
    assert np.all(b.centers.min(0) > (0.0, 0.0, -1.0)) and np.all(b.centers.max(0) < (2.0, 4.0, 7.0))
    assert b.errors["precision"] > 0.8 and b.n_spheres <= 30


def test_bad_meshes_are_named(tmp_path):
    open_mesh = trimesh.creation.icosphere(2)
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 3)
    p = tmp_path / "open.stl"
    open_mesh.export(p)
    with pytest.raises(InputError, match="not watertight .*edges"):
        load_mesh(p)
    empty = tmp_path / "empty.stl"
    empty.write_text("solid empty\nendsolid empty\n")
    with pytest.raises(InputError, match="empty.stl"):
        load_mesh(empty)
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"\x00\x01 not a mesh")
    with pytest.raises(InputError, match="junk.stl"):
        load_mesh(junk)
    with pytest.raises(InputError, match="at least 1 sphere"):
        body_from_mesh(trimesh.creation.icosphere(2), spheres=0)


def _two_grains():
    lab = np.zeros((30, 30, 50), np.int32)
    lab[
        ellipsoid(10, 6, 5, pad=0).nonzero()[0] + 4,
        ellipsoid(10, 6, 5, pad=0).nonzero()[1] + 8,
        ellipsoid(10, 6, 5, pad=0).nonzero()[2] + 5,
    ] = 1
    lab[5:15, 5:20, 30:45] = 2
    return lab


def test_build_bodies_is_the_same_in_parallel_and_round_trips(tmp_path):
    lab = _two_grains()
    one = build_bodies(lab, spacing=0.1, workers=1)
    two = build_bodies(lab, spacing=0.1, workers=2)
    assert len(one) == 2 and list(one.labels) == [1, 2]
    for k in ("centers", "radii", "vertices", "faces", "inertia"):
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k))
    assert one.volume[1] == pytest.approx(10 * 15 * 15 * 1e-3)
    one.save(tmp_path / "b.npz")
    back = BodySet.load(tmp_path / "b.npz")
    np.testing.assert_array_equal(back.centers, one.centers)
    assert back[1].errors["precision"] == one[1].errors["precision"]
    s = back.summary()
    assert s["count"] == 2 and s["rmin_over_req_min"] >= 0.3 - 1e-9 and 0.5 < s["precision_median"] <= 1


def test_build_bodies_fits_every_clump_and_never_makes_one_worse():
    """The fitted clumps (the default) against the greedy covers of the same grains (iterations = 0), on the
    snow scan's grains: none less precise on its own voxels, the median clearly more."""
    import grainforge.data
    from grainforge.segment import segment

    lab = segment(grainforge.data.snow().data[:40, :40, :40]).labels
    sizes = np.bincount(lab.ravel())
    lab = np.where(sizes[lab] >= 200, lab, 0)
    fitted = build_bodies(lab, spheres=10, mesh_faces=None, workers=1)
    greedy = build_bodies(lab, spheres=10, mesh_faces=None, workers=1, iterations=0)
    assert len(fitted) == len(greedy) >= 5 and fitted.meta["iterations"] == 50
    pf, pg = np.asarray(fitted.errors["precision"]), np.asarray(greedy.errors["precision"])
    assert np.all(pf >= pg - 1e-12)
    assert np.median(pf) > np.median(pg) + 0.02
    assert np.all(fitted.radii.reshape(-1) >= 0.3 * fitted.equivalent_radius[fitted.sphere_body] - 1e-9)
    for i in range(len(fitted)):  # no member inside another (the fit's bounds can push two onto one place)
        s = fitted.sphere_body == i
        c, r = fitted.centers[s], fitted.radii[s]
        inside = np.linalg.norm(c[:, None] - c[None], axis=2) + r[:, None] <= r[None, :] + 1e-9
        np.fill_diagonal(inside, False)
        assert not inside.any(), i
    with pytest.raises(InputError, match="iterations"):
        build_bodies(lab, iterations=-1)


def test_build_bodies_bad_input():
    with pytest.raises(InputError, match="3D"):
        build_bodies(np.zeros((5, 5), int))
    with pytest.raises(InputError, match="integers"):
        build_bodies(np.zeros((5, 5, 5), float))
    with pytest.raises(InputError, match="no grains"):
        build_bodies(np.zeros((5, 5, 5), int))


def test_writers(tmp_path):
    bodies = build_bodies(_two_grains(), spacing=0.1, workers=1)
    dem.write_yade_clumps(tmp_path / "clumps.txt", bodies)
    rows = np.loadtxt(tmp_path / "clumps.txt", comments="#")
    assert rows.shape == (bodies.radii.size, 5)
    ids = rows[:, 4].astype(int)
    assert np.all(np.diff(ids) >= 0)  # one clump's lines consecutive
    np.testing.assert_allclose(rows[:, :3], bodies.centers, rtol=1e-15)
    dem.write_body_table(tmp_path / "bodies.csv", bodies)
    t = np.loadtxt(tmp_path / "bodies.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(t[:, 2], bodies.volume, rtol=1e-15)
    np.testing.assert_allclose(t[:, 6], bodies.inertia[:, 0, 0], rtol=1e-15)

    dem.write_liggghts_templates(tmp_path / "lig", bodies, density=2500.0)
    for i in range(len(bodies)):
        t = np.loadtxt(tmp_path / "lig" / dem.template_name(i), ndmin=2)
        assert t.shape == ((bodies.sphere_body == i).sum(), 4)
        # relative to the grain's centroid
        np.testing.assert_allclose(t[:, :3] + bodies.centroid[i], bodies.centers[bodies.sphere_body == i], atol=1e-12)
    text = (tmp_path / "lig" / "templates.in").read_text()
    assert text.count("particletemplate/multisphere") == 2 and "use_density" in text
    assert f"nspheres {int((bodies.sphere_body == 0).sum())} " in text
    assert f"mass {float(2500.0 * bodies.volume[0]):.17g} " in text

    dem.write_stl_meshes(tmp_path / "stl", bodies)
    for i in range(len(bodies)):
        m = trimesh.load(tmp_path / "stl" / f"body_{i:05d}.stl")
        assert m.is_watertight and m.volume == pytest.approx(bodies[i].mesh().volume, rel=1e-6)


def test_vtk_writer(tmp_path):
    pv = pytest.importorskip("pyvista", reason="pyvista is the render extra")
    bodies = build_bodies(_two_grains(), spacing=0.1, workers=1)
    spheres, meshes = dem.write_vtk(tmp_path, bodies)
    s = pv.read(spheres)
    assert s.n_points == bodies.radii.size
    np.testing.assert_allclose(s["radius"], bodies.radii)
    m = pv.read(meshes)
    assert m.n_cells == len(bodies.faces) and set(np.unique(m["body"])) == {0, 1}


def test_cli_clump_of_an_stl(tmp_path):
    import subprocess
    import sys

    mesh = trimesh.creation.capsule(height=4.0, radius=1.0)
    stl = tmp_path / "grain.stl"
    mesh.export(stl)
    out = subprocess.run(
        [sys.executable, "-m", "grainforge.cli", "clump", str(stl), "--spheres", "30"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "precision" in out.stdout
    rows = np.loadtxt(tmp_path / "grain_clump" / "clumps.txt", comments="#", ndmin=2)
    assert 2 <= len(rows) <= 30
    t = np.loadtxt(tmp_path / "grain_clump" / "bodies.csv", delimiter=",", skiprows=1)
    assert t[2] == pytest.approx(mesh.volume, rel=1e-6)  # STL stores float32 vertices
    bad = subprocess.run(
        [sys.executable, "-m", "grainforge.cli", "clump", str(tmp_path / "none.stl")], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "none.stl" in bad.stderr


def test_a_pinched_grain_is_meshed_closed_by_one_voxel(caplog):
    """A refined grain of the demo (7071 voxels, one face-connected piece) whose voxels pinch: marching
    cubes gives edges of four faces, smoothed or raw; the mesh is then made of the grain closed by one
    voxel, watertight and within a few per cent of the grain's volume, and the log says so."""
    from pathlib import Path

    z = np.load(Path(__file__).parent / "data" / "pinched_grain.npz")
    m = np.unpackbits(z["mask"])[: int(np.prod(z["shape"]))].reshape(z["shape"]).astype(bool)
    import trimesh

    from grainforge.descriptors import grain_mesh

    raw = trimesh.Trimesh(*grain_mesh(m, np.ones(3), smooth=False), process=True)
    assert not raw.is_watertight  # the case the fallback is for
    with caplog.at_level("WARNING", logger="grainforge.bodies"):
        mesh = grain_body_mesh(m, spacing=1.0, offset=(3.0, 4.0, 5.0))
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(m.sum(), rel=0.05)
    assert "closing" in caplog.text
    # in place: the mesh's centre is the grain's (engine frame x, y, z = voxel x + 5, y + 4, z + 3)
    c = np.argwhere(m).mean(0)
    assert np.allclose(mesh.center_mass, [c[2] + 5.0, c[1] + 4.0, c[0] + 3.0], atol=0.3)
