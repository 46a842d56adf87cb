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


def test_bad_requests():
    m = ball(5)
    with pytest.raises(InputError, match="at least 2 spheres"):
        clump(m, spheres=1)
    with pytest.raises(InputError, match="at least 2 spheres"):
        clump(m, spheres=0)
    with pytest.raises(InputError, match="empty"):
        clump(np.zeros((5, 5, 5), bool))
    with pytest.raises(InputError, match="precision must be"):
        clump(m, precision=1.5)


def test_precision_target_stops_early():
    m = ellipsoid(12, 8, 6)
    c = clump(m, spheres=60, precision=0.9)
    assert c.n_spheres < 30 and clump_errors(m, c).precision >= 0.9
