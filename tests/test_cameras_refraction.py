"""Tests of cameras.refraction: flat-port camera against an independent Fermat ray trace."""

import numpy as np
import pytest
from scipy.optimize import minimize, root

from cameras.pinhole import project
from cameras.refraction import FlatPort, point_at_depth, project_flat_port, snell_refract, unproject_flat_port

ROUND_TRIP_TOL_MM = 1e-9  # project -> unproject -> point at the same depth
PINHOLE_TOL_PX = 1e-9  # unit indices reduce to the pinhole up to floating point
FERMAT_TOL_PX = 1e-8  # BFGS then a root polish of grad OPL = 0
PARAXIAL_REL_TOL = 1e-5  # magnification vs n_water at theta ~ 1e-3 rad

K = np.array([[900.0, 0.0, 330.0], [0.0, 905.0, 250.0], [0.0, 0.0, 1.0]])
PORT = FlatPort(d=25.0, t=10.0)


def water_points(rng, n, port=PORT):
    return np.column_stack([rng.uniform(-600, 600, (n, 2)), rng.uniform(port.z_water + 5.0, 2000.0, n)])


def fermat_pixel(K, port, p):
    """Pixel of the stationary optical path from the camera centre to p (needs d > 0).

    The free variables are the (x, y) of the path on each interface of a layer of
    positive thickness; the pixel is the projection of the first one.
    """
    zs = [port.d] + ([port.d + port.t] if port.t > 0 else [])
    ns = [port.n_air] + ([port.n_glass] if port.t > 0 else []) + [port.n_water]

    def opl(x):
        pts = [np.zeros(3)] + [np.array([x[2 * k], x[2 * k + 1], z]) for k, z in enumerate(zs)] + [p]
        f, g = 0.0, np.zeros(len(x))
        for k in range(len(pts) - 1):
            seg = pts[k + 1] - pts[k]
            length = np.linalg.norm(seg)
            f += ns[k] * length
            unit = ns[k] * seg[:2] / length
            if k < len(zs):  # end point is free variable k
                g[2 * k : 2 * k + 2] += unit
            if k > 0:  # start point is free variable k - 1
                g[2 * k - 2 : 2 * k] -= unit
        return f, g

    x0 = np.concatenate([p[:2] * z / p[2] for z in zs])  # straight line
    res = minimize(opl, x0, jac=True, method="BFGS", options={"gtol": 1e-10, "maxiter": 1000})
    # polish: the stationarity condition grad OPL = 0 solved to machine precision
    sol = root(lambda x: opl(x)[1], res.x, method="hybr", options={"xtol": 1e-15})
    return project(K, np.array([sol.x[0], sol.x[1], zs[0]]))


def test_project_unproject_round_trip():
    rng = np.random.default_rng(20)
    p = water_points(rng, 300)
    uv = project_flat_port(K, PORT, p)
    o, w = unproject_flat_port(K, PORT, uv)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(o[:, 2], PORT.z_water, rtol=0, atol=1e-12)
    np.testing.assert_allclose(point_at_depth(o, w, p[:, 2]), p, rtol=0, atol=ROUND_TRIP_TOL_MM)


def test_on_axis_point_is_the_principal_point():
    np.testing.assert_allclose(project_flat_port(K, PORT, [0.0, 0.0, 500.0]), K[:2, 2], rtol=0, atol=PINHOLE_TOL_PX)


@pytest.mark.parametrize(
    "port",
    [PORT, FlatPort(d=0.5, t=12.0), FlatPort(d=40.0, t=0.0), FlatPort(d=5.0, t=3.0, n_glass=1.77, n_water=1.0)],
)
def test_against_fermat_ray_trace(port):
    rng = np.random.default_rng(21)
    p = np.column_stack([rng.uniform(-80, 80, (6, 2)), rng.uniform(port.z_water + 30.0, 300.0, 6)])
    uv = project_flat_port(K, port, p)
    uv_fermat = np.array([fermat_pixel(K, port, pi) for pi in p])
    np.testing.assert_allclose(uv, uv_fermat, rtol=0, atol=FERMAT_TOL_PX)
    # refraction matters here: the pinhole pixel is far off
    if port.n_water != port.n_air:
        assert np.abs(uv - project(K, p)).max() > 1.0


@pytest.mark.parametrize("n", [1.0, 1.333])
def test_equal_indices_reduce_to_pinhole(n):
    rng = np.random.default_rng(22)
    port = FlatPort(d=30.0, t=8.0, n_air=n, n_glass=n, n_water=n)
    p = water_points(rng, 100, port)
    np.testing.assert_allclose(project_flat_port(K, port, p), project(K, p), rtol=0, atol=PINHOLE_TOL_PX)
    o, w = unproject_flat_port(K, port, project(K, p))
    np.testing.assert_allclose(np.cross(w, p), 0.0, rtol=0, atol=1e-9)  # the ray passes through the centre


@pytest.mark.parametrize("port", [FlatPort(d=0.0, t=0.0), FlatPort(d=1e-6, t=1e-6)])
def test_paraxial_magnification_is_n_water(port):
    p = np.array([[1.0, 0.0, 1000.0], [0.0, -0.8, 900.0]])
    offset = project_flat_port(K, port, p) - K[:2, 2]
    offset_pinhole = project(K, p) - K[:2, 2]
    m = offset[[0, 1], [0, 1]] / offset_pinhole[[0, 1], [0, 1]]
    np.testing.assert_allclose(m, port.n_water, rtol=PARAXIAL_REL_TOL)
    # off-axis the magnification grows beyond n_water (tan ratio)
    wide = np.array([[600.0, 0.0, 1000.0]])
    m_wide = (project_flat_port(K, port, wide) - K[:2, 2])[0, 0] / (project(K, wide) - K[:2, 2])[0, 0]
    assert m_wide > port.n_water * (1 + 100 * PARAXIAL_REL_TOL)


def test_snell_vector_form_obeys_sines_law():
    rng = np.random.default_rng(23)
    i = rng.normal(size=(50, 3))
    i[:, 2] = np.abs(i[:, 2]) + 0.5
    i /= np.linalg.norm(i, axis=1, keepdims=True)
    t = snell_refract(i, [0.0, 0.0, 1.0], 1.0, 1.49)
    sin_i = np.linalg.norm(i[:, :2], axis=1)
    sin_t = np.linalg.norm(t[:, :2], axis=1)
    np.testing.assert_allclose(1.0 * sin_i, 1.49 * sin_t, rtol=0, atol=1e-14)
    cross_z = i[:, 0] * t[:, 1] - i[:, 1] * t[:, 0]
    np.testing.assert_allclose(cross_z, 0.0, rtol=0, atol=1e-14)  # coplanar with the normal
    with pytest.raises(ValueError, match="total internal reflection"):
        snell_refract(np.array([[0.8, 0.0, 0.6]]), [0.0, 0.0, 1.0], 1.49, 1.0)


def test_refusals():
    with pytest.raises(ValueError, match="not in the water"):
        project_flat_port(K, PORT, [[0.0, 0.0, 500.0], [0.0, 0.0, PORT.z_water]])
    with pytest.raises(ValueError, match="cone"):
        project_flat_port(K, FlatPort(d=0.0, t=5.0), [[1000.0, 0.0, 100.0]])
    with pytest.raises(ValueError, match="d >= 0"):
        FlatPort(d=-1.0, t=5.0)
    with pytest.raises(ValueError, match="indices"):
        FlatPort(d=1.0, t=5.0, n_glass=0.0)
