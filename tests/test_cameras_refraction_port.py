"""cameras.refraction's paraxial pinhole, the remap to a pinhole, and the brute-force sphere silhouette."""

import numpy as np
import pytest

from cameras.pinhole import project
from cameras.refraction import (
    FlatPort,
    air_camera_from_paraxial,
    paraxial_pinhole,
    project_flat_port,
    ray_hits_sphere,
    refracted_pixels_to_pinhole,
    sphere_coverage_flat_port,
    unproject_flat_port,
)
from cameras.silhouette import sphere_ellipse

ROUND_TRIP_TOL_PX = 1e-9
#: Paraxial model at a field angle of 1e-5 rad: the O(theta^3) error is ~1e-12 px.
PARAXIAL_TOL_PX = 1e-9
#: Brute-force coverage (24 x 24 rays a pixel) vs the exact ellipse of a 13 px sphere.
COVERAGE_AREA_REL = 1e-3
COVERAGE_CENTROID_PX = 5e-3

K = np.array([[610.0, 0.0, 322.0], [0.0, 605.0, 241.0], [0.0, 0.0, 1.0]])
PORTS = [FlatPort(d=20.0, t=10.0), FlatPort(d=5.0, t=15.0, n_glass=1.53, n_water=1.345), FlatPort(d=40.0, t=0.0)]


def _centroid(cov):
    v, u = np.indices(cov.shape)
    return np.array([(cov * u).sum(), (cov * v).sum()]) / cov.sum()


@pytest.mark.parametrize("port", PORTS)
def test_refracted_pixels_to_pinhole_round_trip(port):
    rng = np.random.default_rng(31)
    p = np.column_stack([rng.uniform(-400, 400, (200, 2)), rng.uniform(port.z_water + 20.0, 1500.0, 200)])
    uv = project_flat_port(K, port, p)
    for K_pinhole in (K, paraxial_pinhole(K, port)[0], np.array([[900.0, 1.5, 300.0], [0, 880.0, 250.0], [0, 0, 1]])):
        back = refracted_pixels_to_pinhole(K, port, uv, p[:, 2], K_pinhole)
        np.testing.assert_allclose(back, project(K_pinhole, p), rtol=0, atol=ROUND_TRIP_TOL_PX)
    one = refracted_pixels_to_pinhole(K, port, uv[0], float(p[0, 2]), K)
    assert one.shape == (2,)
    with pytest.raises(ValueError, match="beyond the port"):
        refracted_pixels_to_pinhole(K, port, uv[:2], port.z_water, K)


@pytest.mark.parametrize("port", PORTS)
def test_paraxial_pinhole_round_trip_and_accuracy(port):
    K_skew = K.copy()
    K_skew[0, 1] = 2.0
    K_w, z_virtual = paraxial_pinhole(K_skew, port)
    K_back, z_back = air_camera_from_paraxial(K_w, port)
    np.testing.assert_allclose(K_back, K_skew, rtol=1e-15, atol=0)
    assert z_back == z_virtual
    np.testing.assert_allclose(K_w[:2, :2], K_skew[:2, :2] * port.n_water, rtol=1e-15)
    np.testing.assert_array_equal(K_w[:2, 2], K_skew[:2, 2])
    # near the axis the port camera is the paraxial pinhole centred at (0, 0, z_virtual)
    theta = 1e-5
    p = np.array([[theta * 700, 0.0, 700.0], [-theta * 300, theta * 300, 300.0], [0.0, -theta * 1200, 1200.0]])
    shifted = p - [0.0, 0.0, z_virtual]
    np.testing.assert_allclose(project_flat_port(K, port, p), project(paraxial_pinhole(K, port)[0], shifted),
                               rtol=0, atol=PARAXIAL_TOL_PX)
    # and off the axis its error grows as theta^3
    errs = [np.abs(project_flat_port(K, port, p * [t / theta, t / theta, 1])
                   - project(paraxial_pinhole(K, port)[0], p * [t / theta, t / theta, 1] - [0, 0, z_virtual])).max()
            for t in (1e-2, 1e-3)]
    assert 500 < errs[0] / errs[1] < 2000


@pytest.mark.parametrize("port", PORTS)
def test_virtual_centre_is_where_near_axis_rays_cross_the_axis(port):
    """An independent check of z_virtual: trace a near-axis ray back in the water to the optical axis."""
    o, w = unproject_flat_port(K, port, K[:2, 2] + [1e-4, 0.0])
    z_cross = o[2] - o[0] * w[2] / w[0]
    assert np.isclose(z_cross, paraxial_pinhole(K, port)[1], rtol=0, atol=1e-6)


def test_ray_hits_sphere():
    s = np.array([0.0, 0.6, 0.0, 0.11, 0.09])  # sine of the angle to the centre's direction
    d = np.column_stack([s, np.zeros(5), np.sqrt(1 - s**2)])
    d[2, 2] = -1.0
    hit = ray_hits_sphere(np.zeros((5, 3)), d, [0.0, 0.0, 100.0], 10.0)
    # through the centre; well off; pointing away; passing 11 mm from the centre; passing 9 mm from it
    assert hit.tolist() == [True, False, False, False, True]
    assert ray_hits_sphere(np.array([[0.0, 0.0, 100.0]]), np.array([[0.0, 0.0, 1.0]]), [0, 0, 100.0], 10.0)[0]


@pytest.mark.parametrize("c", [[0.0, 0.0, 600.0], [150.0, -90.0, 700.0], [-200.0, 120.0, 800.0]])
def test_sphere_coverage_through_a_port_of_unit_indices_is_the_pinhole_ellipse(c):
    air = FlatPort(d=10.0, t=5.0, n_glass=1.0, n_water=1.0)
    c = np.array(c)
    cov = sphere_coverage_flat_port(K, air, c, 13.0, (640, 480), supersample=24)
    e = sphere_ellipse(K, c[None], 13.0)
    assert abs(cov.sum() / e.area[0] - 1) < COVERAGE_AREA_REL
    assert np.linalg.norm(_centroid(cov) - e.centre_uv[0]) < COVERAGE_CENTROID_PX


def test_sphere_coverage_refusals():
    port = PORTS[0]
    with pytest.raises(ValueError, match="not wholly beyond the port"):
        sphere_coverage_flat_port(K, port, [0.0, 0.0, port.z_water + 5.0], 10.0, (640, 480))
    with pytest.raises(ValueError, match="radius"):
        sphere_coverage_flat_port(K, port, [0.0, 0.0, 500.0], 0.0, (640, 480))
    assert sphere_coverage_flat_port(K, port, [5000.0, 0.0, 500.0], 10.0, (640, 480)).sum() == 0.0
