"""3-D points from the camera and the encoders: depth models, covariances, self-calibration."""

import numpy as np
import pytest

from cameras.distortion import distort_pixels
from cameras.silhouette import area_law_constant, disc_ellipse, sphere_ellipse
from cameras.transforms import apply_T, invert_T
from pipeline.robot.kinematics import fk_points, zebra_zero_like
from pipeline.robot.encoders import encoder_points
from cameras.refraction import CameraPort, FlatPort, air_camera_from_paraxial, project_port
from pipeline.vision.points import CameraModel, camera_points, default_area_std, self_calibrate_area_law
from pipeline.vision.refractive import blob_through_port
from pipeline import defaults

#: The exact silhouette model recovers the sphere centre to this, mm.
EXACT_TOL_MM = 1e-6
#: Off-axis, the area law's depth error exceeds this at a 20 degree field angle, mm.
AREA_LAW_BIAS_MM = 5.0
#: Monte-Carlo covariance check: relative error of the standard deviations.
MC_STD_RTOL = 0.08
#: With undeclared-but-known distortion, the centre is recovered to this, mm.
DISTORTED_TOL_MM = 0.05

K = defaults.DEFAULT_K
R_SPHERE = 12.0
#: Behind a port: the air camera whose in-water paraxial pinhole is the default camera.
PORT = CameraPort(FlatPort(d=20.0, t=10.0))
K_AIR = air_camera_from_paraxial(K, PORT.flat)[0]
#: Through the port the exact model recovers the centre to this, mm (Newton's tolerance is 1e-8 mm).
PORT_TOL_MM = 1e-8


def _model(shape="sphere", dist=None, T=None, port=None):
    z0 = 750.0
    return CameraModel(K=K if port is None else K_AIR, dist=dist,
                       T_base_camera=defaults.DEFAULT_T_BASE_CAMERA if T is None else T, shape=shape,
                       radius=R_SPHERE, A0=area_law_constant(K, shape, R_SPHERE, z0), z0=z0, port=port)


def _sphere_centres(angles_deg, z=750.0):
    a = np.radians(np.asarray(angles_deg, float))
    return np.stack([z * np.tan(a), np.zeros_like(a), np.full_like(a, z)], axis=1)


def test_area_law_biased_off_axis_silhouette_exact():
    c_cam = _sphere_centres([0.0, 5.0, 10.0, 15.0, 20.0])
    e = sphere_ellipse(K, c_cam, R_SPHERE)
    m = _model()
    p_exact, _ = camera_points(m, e.centre_uv, e.area, depth="silhouette")
    p_law, _ = camera_points(m, e.centre_uv, e.area, depth="area-law")
    c_base = apply_T(m.T_base_camera, c_cam)
    err_exact = np.linalg.norm(p_exact - c_base, axis=1)
    err_law = np.linalg.norm(p_law - c_base, axis=1)
    assert np.all(err_exact < EXACT_TOL_MM)
    assert err_law[0] < 0.01  # on axis at z0 the law holds
    assert np.all(np.diff(err_law) > 0)  # the bias grows with the field angle
    assert err_law[-1] > AREA_LAW_BIAS_MM
    # and it is a depth bias: the law puts the sphere too close (its image is larger)
    z_law = apply_T(invert_T(m.T_base_camera), p_law)[:, 2]
    assert np.all(z_law[1:] < c_cam[1:, 2])


def test_disc_area_law_is_exact():
    c_cam = _sphere_centres([0.0, 12.0]) + [0.0, 40.0, -100.0]
    e = disc_ellipse(K, c_cam, R_SPHERE)
    m = _model("disc")
    for depth in ("area-law", "silhouette"):
        p, _ = camera_points(m, e.centre_uv, e.area, depth=depth)
        assert np.allclose(p, apply_T(m.T_base_camera, c_cam), atol=1e-6), depth


@pytest.mark.parametrize("depth", ["silhouette", "area-law"])
def test_covariance_matches_monte_carlo(depth):
    rng = np.random.default_rng(0)
    c_cam = _sphere_centres([12.0]) + [0, 60.0, 0]
    e = sphere_ellipse(K, c_cam, R_SPHERE)
    m = _model()
    s_px, s_A = 0.3, 4.0
    p0, C = camera_points(m, e.centre_uv, e.area, pixel_std=s_px, area_std_px2=s_A, depth=depth)
    n = 4000
    uv = e.centre_uv + rng.normal(0, s_px, (n, 2))
    A = e.area + rng.normal(0, s_A, n)
    p, _ = camera_points(m, uv, A, pixel_std=s_px, area_std_px2=s_A, depth=depth)
    emp = np.cov(p.T)
    assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(C[0])), rtol=MC_STD_RTOL)
    # depth is far noisier than x, y: the camera looks down the base z axis
    assert C[0][2, 2] > 10 * max(C[0][0, 0], C[0][1, 1])


def test_components_add_up():
    e = sphere_ellipse(K, _sphere_centres([3.0, 9.0]), R_SPHERE)
    p, C, Cl, Ca = camera_points(_model(), e.centre_uv, e.area, pixel_std=0.4, components=True)
    assert np.allclose(C, Cl + Ca)
    assert np.all(np.linalg.eigvalsh(C) > 0)


def test_undistortion_with_declared_distortion():
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    c_cam = _sphere_centres([0.0, 8.0, 14.0]) + [0.0, -50.0, 0.0]
    e = sphere_ellipse(K, c_cam, R_SPHERE)
    uv_d = distort_pixels(K, dist, e.centre_uv)
    # the distorted image's area: the ideal area times the local area scale of the distortion
    h = 0.5
    du = distort_pixels(K, dist, e.centre_uv + [h, 0]) - distort_pixels(K, dist, e.centre_uv - [h, 0])
    dv = distort_pixels(K, dist, e.centre_uv + [0, h]) - distort_pixels(K, dist, e.centre_uv - [0, h])
    A_d = e.area * np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]) / (2 * h) ** 2
    m = _model(dist=dist)
    p, _ = camera_points(m, uv_d, A_d)
    assert np.all(np.linalg.norm(p - apply_T(m.T_base_camera, c_cam), axis=1) < DISTORTED_TOL_MM)


@pytest.mark.parametrize("shape", ["sphere", "disc"])
def test_port_points_are_exact_and_their_covariance_matches_monte_carlo(shape):
    rng = np.random.default_rng(7)
    m = _model(shape, port=PORT)
    c_cam = _sphere_centres([0.0, 10.0, 22.0]) + [0.0, 80.0, -150.0]
    uv, A = blob_through_port(K_AIR, PORT, shape, R_SPHERE, c_cam)
    p, C = camera_points(m, uv, A, pixel_std=0.3, area_std_px2=4.0)
    assert np.abs(p - apply_T(m.T_base_camera, c_cam)).max() < PORT_TOL_MM
    n = 1000
    k = 2  # the blob farthest off the axis
    draws, _ = camera_points(m, uv[k] + rng.normal(0, 0.3, (n, 2)), A[k] + rng.normal(0, 4.0, n), pixel_std=0.3,
                             area_std_px2=4.0)
    assert np.allclose(np.sqrt(np.diag(np.cov(draws.T))), np.sqrt(np.diag(C[k])), rtol=MC_STD_RTOL)


def test_port_with_declared_distortion_and_area_law():
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    m = _model(dist=dist, port=PORT)
    c_cam = _sphere_centres([0.0, 8.0, 14.0]) + [0.0, -50.0, 0.0]
    uv, A = blob_through_port(K_AIR, PORT, "sphere", R_SPHERE, c_cam)
    h = 0.5
    du = distort_pixels(K_AIR, dist, uv + [h, 0]) - distort_pixels(K_AIR, dist, uv - [h, 0])
    dv = distort_pixels(K_AIR, dist, uv + [0, h]) - distort_pixels(K_AIR, dist, uv - [0, h])
    A_d = A * np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]) / (2 * h) ** 2
    p, C = camera_points(m, distort_pixels(K_AIR, dist, uv), A_d)
    assert np.all(np.linalg.norm(p - apply_T(m.T_base_camera, c_cam), axis=1) < DISTORTED_TOL_MM)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    # the area law behind a port: the centre lies on the centroid's refracted ray at the law's depth
    p_law, _ = camera_points(_model(port=PORT), project_port(K_AIR, PORT, c_cam), A, depth="area-law")
    z = apply_T(invert_T(m.T_base_camera), p_law)[:, 2]
    np.testing.assert_allclose(z, 750.0 * np.sqrt(m.A0 / A))
    np.testing.assert_allclose(project_port(K_AIR, PORT, apply_T(invert_T(m.T_base_camera), p_law)),
                               project_port(K_AIR, PORT, c_cam), atol=1e-9)


def test_encoder_points_covariance():
    rng = np.random.default_rng(1)
    robot = zebra_zero_like()
    q = np.array([[0.3, 0.4, -0.6, 0.1, 0.9, -0.2]])
    s = 1e-3
    p, C = encoder_points(robot, q, s)
    assert np.allclose(p, fk_points(robot, q))
    draws = fk_points(robot, q + rng.normal(0, s, (5000, 6)))
    assert np.allclose(np.sqrt(np.diag(np.cov(draws.T))), np.sqrt(np.diag(C[0])), rtol=MC_STD_RTOL)


def test_self_calibrate_area_law_recovers_the_constant():
    m = _model("disc")
    p_base = defaults.default_grid(18)
    c_cam = apply_T(invert_T(m.T_base_camera), p_base)
    e = disc_ellipse(K, c_cam, R_SPHERE)
    A0, z0, rel = self_calibrate_area_law(m, e.area, p_base, z0=750.0)
    assert np.isclose(A0, m.A0, rtol=1e-9) and z0 == 750.0 and rel < 1e-9


def test_default_area_std():
    A = np.array([500.0, 2000.0])
    floor = default_area_std(A)
    assert np.allclose(floor, 0.005 * A)
    withnoise = default_area_std(A, noise_std=3.0, plateau=150.0, edge_width_px=1.5)
    assert np.all(withnoise > floor)


def test_refusals():
    m = _model()
    with pytest.raises(ValueError, match="depth model"):
        camera_points(m, [[320.0, 240.0]], [500.0], depth="stereo")
    with pytest.raises(ValueError, match="finite"):
        camera_points(m, [[np.nan, 240.0]], [500.0])
    with pytest.raises(ValueError, match="areas"):
        camera_points(m, [[320.0, 240.0], [330, 240]], [500.0])
    with pytest.raises(ValueError, match="at least 2"):
        self_calibrate_area_law(m, np.array([500.0]), np.zeros((1, 3)))
