"""grainforge.mesh: rasteriser, mass properties and the compiled sums against independent references
(trimesh, the winding number, the numpy forms)."""

import numpy as np
import pytest
import trimesh

from grainforge import mesh


@pytest.mark.slow  # 29 s: the winding number at every voxel
def test_rasterize_matches_the_exact_inside_test():
    from grainforge.mesh import winding_number

    torus = trimesh.creation.torus(major_radius=9.0, minor_radius=3.5, major_sections=48, minor_sections=24)
    v = np.asarray(torus.vertices) + 14.0
    f = np.asarray(torus.faces)
    shape = (28, 28, 28)
    got = mesh.rasterize(v, f, shape)
    grid = np.argwhere(np.ones(shape, bool)).astype(float)
    exact = (np.abs(winding_number(v, f, grid)) > 0.5).reshape(shape)
    assert exact.sum() > 1000 and not got[14, 14, 14]  # the hole of a torus: a grain not star-shaped
    assert np.array_equal(got, exact)  # ray parity is exact at voxel centres off the surface
    assert np.array_equal(mesh.rasterize(v, f[:, ::-1], shape), exact)  # either orientation
    sp = (0.5, 1.0, 2.0)  # anisotropic voxels, a box the torus does not fill
    shape2 = (60, 30, 16)
    grid2 = np.argwhere(np.ones(shape2, bool)) * np.asarray(sp)
    exact2 = (np.abs(winding_number(v, f, grid2)) > 0.5).reshape(shape2)
    assert np.array_equal(mesh.rasterize(v, f, shape2, spacing=sp), exact2)


def test_rasterize_of_a_box_on_voxel_centres_counts_each_voxel_once():
    """Faces through voxel centres and rays along the box's edges (the parity test's degenerate cases)."""
    box = trimesh.creation.box(extents=(6.0, 6.0, 6.0))
    got = mesh.rasterize(np.asarray(box.vertices) + 5.0, np.asarray(box.faces), (12, 12, 12))
    assert got.sum() == 216 and got[2:8, 2:8, 2:8].all()


def test_mass_properties_match_trimesh_on_a_rotated_ellipsoid():
    """The closed-form volume, area, centre and second moments (per evolution step, on bare arrays)
    against trimesh's, on a shape with no symmetry axis along the grid."""

    ico = trimesh.creation.icosphere(subdivisions=3)
    rot = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])[:3, :3]
    v = (np.asarray(ico.vertices) * [6.0, 2.5, 1.2]) @ rot.T + [40.0, -3.0, 7.0]
    f = np.asarray(ico.faces)
    tm = trimesh.Trimesh(v, f, process=False)
    vol, a, centre, moments = mesh.mass(v, f)
    inertia = np.asarray(tm.moment_inertia)
    assert vol == pytest.approx(tm.volume, rel=1e-12) and mesh.volume(v, f) == pytest.approx(tm.volume, rel=1e-12)
    assert a == pytest.approx(tm.area, rel=1e-12)
    np.testing.assert_allclose(centre, tm.center_mass, atol=1e-10)
    np.testing.assert_allclose(moments, np.trace(inertia) / 2 * np.eye(3) - inertia, atol=1e-9 * np.abs(inertia).max())
    assert mesh.volume(v, f[:, ::-1]) == pytest.approx(-tm.volume, rel=1e-12)  # inward faces: negative


def test_compiled_mesh_sums_equal_their_numpy_forms_on_evolved_meshes(snow_segmentation):
    """The evolution's compiled sums (mass properties, volume, the capped step and its face-flip refusal)
    against their numpy forms, on fitted grains and on a step that turns faces over."""
    from scipy import ndimage as ndi

    from grainforge.kernels import bounded_flip
    from grainforge.refine import fit_sphere_mesh

    labels = snow_segmentation.labels
    objs = ndi.find_objects(labels)
    for lab in (3, 12, 55):
        v, f, _ = fit_sphere_mesh(labels[objs[lab - 1]] == lab)
        got, ref = mesh.mass(v, f), mesh.mass_numpy(v, f)
        for a, b in zip(got, ref):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * abs(ref[0]))
        assert mesh.volume(v, f) == pytest.approx(-mesh.signed_volume(v, f), rel=1e-12)
        topo = mesh.topology(len(v), f)
        rng = np.random.default_rng(lab)
        for scale, flips in ((0.05, False), (3.0, True)):
            new = v + scale * rng.normal(size=v.shape)
            cand, flipped = bounded_flip()(v, new, topo.edges, np.ascontiguousarray(f, np.int64), 0.5)
            np.testing.assert_allclose(cand, v + mesh.bounded_step(new - v, v, topo), rtol=0, atol=1e-12)
            turned = bool(np.any(np.einsum("ij,ij->i", mesh.face_cross(cand, f), mesh.face_cross(v, f)) <= 0))
            assert flipped == turned
        # a mirrored copy turns every face over; the cap (half the shortest edge) keeps a small step from it
        mirrored = v * [1.0, 1.0, -1.0]
        assert bounded_flip()(v, mirrored, topo.edges, np.ascontiguousarray(f, np.int64), 1e9)[1]


def test_descriptors_of_a_sphere_and_an_ellipsoid_and_outward_normals():
    """Sphericity near 1 for a fine icosphere, the ellipsoid's axis ratios, normals pointing away from the
    centre, the hull volume of a convex mesh its volume, and oriented() turning inward faces out."""
    v, f = mesh.icosphere(4)
    v = v * 3.0 + 10.0
    d = mesh.descriptors(v, f)
    assert d["volume"] == pytest.approx(4 / 3 * np.pi * 27, rel=0.01)
    assert d["sphericity"] == pytest.approx(1.0, abs=0.01) and d["convexity"] == pytest.approx(1.0, abs=1e-9)
    n, _ = mesh.vertex_normals(v, mesh.topology(len(v), f))
    assert np.all(np.einsum("ij,ij->i", n, v - 10.0) > 0.99 * 3.0)
    e = mesh.icosphere(4)[0] * [8.0, 4.0, 2.0]
    de = mesh.descriptors(e, f)
    assert de["elongation"] == pytest.approx(0.5, abs=0.01) and de["flatness"] == pytest.approx(0.5, abs=0.01)
    assert mesh.volume(v, mesh.oriented(v, f[:, ::-1])) > 0
    assert mesh.edge_lengths(v, mesh.topology(len(v), f)).min() > 0


def test_to_trimesh_and_decimate_keep_a_watertight_outward_mesh():
    v, f = mesh.icosphere(4)
    tm = mesh.to_trimesh(v * 5.0, f[:, ::-1])  # inward faces: inverted to outward
    assert tm.volume > 0 and tm.is_watertight
    small = mesh.decimate(tm, 200)
    assert small.is_watertight and small.is_winding_consistent and 150 <= len(small.faces) <= 260
    assert small.volume == pytest.approx(tm.volume, rel=0.05)
