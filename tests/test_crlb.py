"""Cramér-Rao bound: Fisher information of the measurement model, nuisance elimination, NEES."""

import numpy as np
import pytest
from scipy.stats import chi2

from cameras.silhouette import disc_ellipse, sphere_ellipse
from cameras.transforms import apply_T, exp_se3, invert_T, log_se3, skew
from synth.accuracy import crlb
from pipeline.estimation.estimators import estimate_weighted
from pipeline.robot.kinematics import ik, zebra_zero_like
from pipeline.robot.encoders import encoder_points
from pipeline.vision.points import CameraModel, camera_points
from pipeline.defaults import DEFAULT_K, DEFAULT_T_BASE_CAMERA, DEFAULT_T_PLANNED_ACTUAL, default_grid

RADIUS = 12.0
#: The library's covariance differentiates numerically (1e-3 px steps).
FD_RTOL = 1e-4


def _camera_model(shape="sphere"):
    return CameraModel(K=DEFAULT_K, dist=None, T_base_camera=DEFAULT_T_BASE_CAMERA, shape=shape, radius=RADIUS,
                       A0=500.0, z0=750.0)


def _c_camera(points_base):
    return apply_T(invert_T(DEFAULT_T_BASE_CAMERA), points_base)


@pytest.mark.parametrize("shape", ["sphere", "disc"])
def test_camera_information_is_inverse_of_pipeline_covariance(shape):
    g = default_grid(18)
    c = _c_camera(g)
    ell = (sphere_ellipse if shape == "sphere" else disc_ellipse)(DEFAULT_K, c, RADIUS)
    s_A = 0.005 * ell.area
    info = crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, c, RADIUS, shape, 0.3, area_std_px2=s_A)
    _, cov = camera_points(_camera_model(shape), ell.centre_uv, ell.area, pixel_std=0.3, area_std_px2=s_A)
    np.testing.assert_allclose(np.linalg.inv(info), cov, rtol=FD_RTOL, atol=1e-9)


@pytest.mark.parametrize("shape", ["sphere", "disc"])
def test_camera_measurement_jacobian_by_finite_differences(shape):
    c = _c_camera(default_grid(6))
    H = crlb.camera_measurement_jacobian(DEFAULT_K, c, RADIUS, shape)
    f = sphere_ellipse if shape == "sphere" else disc_ellipse
    h = 1e-2  # the ellipse goes through an eigen-decomposition: keep its rounding out of the quotient
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        ep, em = f(DEFAULT_K, c + d, RADIUS), f(DEFAULT_K, c - d, RADIUS)
        num = np.column_stack([(ep.centre_uv - em.centre_uv) / (2 * h), (ep.area - em.area) / (2 * h)])
        np.testing.assert_allclose(H[:, :, k], num, rtol=1e-5, atol=1e-6 * np.abs(H).max())


def test_relative_area_noise_adds_the_variance_term():
    c = _c_camera(default_grid(4))
    A = sphere_ellipse(DEFAULT_K, c, RADIUS).area
    fixed = crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, c, RADIUS, "sphere", 0.3,
                                          area_std_px2=0.005 * A)
    rel = crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, c, RADIUS, "sphere", 0.3, area_std_rel=0.005)
    extra = rel - fixed
    assert np.all(np.linalg.eigvalsh(extra) > -1e-12)  # more information, never less
    assert np.max(np.abs(extra)) < 1e-3 * np.max(np.abs(fixed))  # 2 rel^2 of the area term: tiny
    with pytest.raises(ValueError):
        crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, c, RADIUS, "sphere", 0.3)


def test_encoder_information_is_inverse_of_pipeline_covariance():
    robot = zebra_zero_like()
    Q = np.array([ik(robot, exp_se3(np.r_[p, 0, 0, 0])).q for p in default_grid(5)])
    _, cov = encoder_points(robot, Q, 2e-4)
    np.testing.assert_allclose(np.linalg.inv(crlb.encoder_point_information(robot, Q, 2e-4)), cov, rtol=1e-10)


def _measurement_vector(theta, n, T0):
    """All blobs' (u, v, A), both sessions, as a function of [xi (6), x_1..x_n (3n)]."""
    T = exp_se3(theta[:6]) @ T0
    x = theta[6:].reshape(n, 3)
    T_cb = invert_T(DEFAULT_T_BASE_CAMERA)
    out = []
    for pts in (x, apply_T(invert_T(T), x)):
        e = sphere_ellipse(DEFAULT_K, apply_T(T_cb, pts), RADIUS)
        out.append(np.column_stack([e.centre_uv, e.area]).ravel())
    return np.concatenate(out)


def test_nuisance_elimination_matches_the_full_fisher_matrix():
    """Schur complement of the full (6 + 3N) Fisher matrix of the raw blob measurements."""
    n = 5
    g = default_grid(18)[[0, 4, 8, 10, 15]]
    T = DEFAULT_T_PLANNED_ACTUAL
    theta0 = np.concatenate([np.zeros(6), g.ravel()])
    s_px, s_A = 0.3, 2.5
    h = 1e-5
    G = np.empty((6 * n, 6 + 3 * n))
    for k in range(len(theta0)):
        d = np.zeros_like(theta0)
        d[k] = h
        G[:, k] = (_measurement_vector(theta0 + d, n, T) - _measurement_vector(theta0 - d, n, T)) / (2 * h)
    w = np.tile([1 / s_px**2, 1 / s_px**2, 1 / s_A**2], 2 * n)
    F = G.T @ (w[:, None] * G)
    schur = F[:6, :6] - F[:6, 6:] @ np.linalg.solve(F[6:, 6:], F[6:, :6])
    T_cb = invert_T(DEFAULT_T_BASE_CAMERA)
    ip = crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, apply_T(T_cb, g), RADIUS, "sphere", s_px,
                                       area_std_px2=s_A)
    ia = crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, apply_T(T_cb, apply_T(invert_T(T), g)),
                                       RADIUS, "sphere", s_px, area_std_px2=s_A)
    Fp = crlb.pose_information(g, T, ip, ia)
    np.testing.assert_allclose(Fp, schur, rtol=1e-5, atol=1e-6 * np.abs(schur).max())


def test_bound_equals_the_weighted_estimators_covariance_at_the_truth():
    g = default_grid(18)
    T = DEFAULT_T_PLANNED_ACTUAL
    pa = apply_T(invert_T(T), g)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(18, 3, 3))
    Cp = A @ np.transpose(A, (0, 2, 1)) * 0.1 + 0.01 * np.eye(3)
    B = rng.normal(size=(18, 3, 3))
    Ca = B @ np.transpose(B, (0, 2, 1)) * 0.1 + 0.01 * np.eye(3)
    res = estimate_weighted(g, pa, Cp, Ca, T0=T)  # noiseless: the solution is the truth
    C = crlb.pose_crlb(g, T, np.linalg.inv(Cp), np.linalg.inv(Ca))
    np.testing.assert_allclose(C, res.covariance, rtol=1e-8, atol=1e-14)


def test_fused_bound_is_below_each_sensor():
    robot = zebra_zero_like()
    g = default_grid(18)
    T = DEFAULT_T_PLANNED_ACTUAL
    xa = apply_T(invert_T(T), g)
    T_cb = invert_T(DEFAULT_T_BASE_CAMERA)
    cam = [crlb.camera_point_information(DEFAULT_K, DEFAULT_T_BASE_CAMERA, apply_T(T_cb, x), RADIUS, "sphere", 0.3,
                                         area_std_rel=0.005) for x in (g, xa)]
    enc = [crlb.encoder_point_information(robot, np.array([ik(robot, exp_se3(np.r_[p, 0, 0, 0])).q for p in x]), 2e-4)
           for x in (g, xa)]
    Cc, Ce = crlb.pose_crlb(g, T, *cam), crlb.pose_crlb(g, T, *enc)
    Cf = crlb.pose_crlb(g, T, crlb.fused_point_information(cam[0], enc[0]), crlb.fused_point_information(cam[1], enc[1]))
    for C in (Cc, Ce):
        assert np.linalg.eigvalsh(C - Cf).min() > -1e-12 * np.abs(C).max()


def test_collinear_points_have_no_bound():
    g = np.column_stack([np.linspace(0, 100, 5), np.zeros(5), np.zeros(5)])
    I = np.broadcast_to(np.eye(3), (5, 3, 3))
    with pytest.raises(ValueError, match="singular"):
        crlb.pose_crlb(g, np.eye(4), I, I)


def test_error_bounds_and_pose_errors_agree_with_the_xi_convention():
    T = DEFAULT_T_PLANNED_ACTUAL
    xi = np.array([0.3, -0.2, 0.1, 1e-3, -2e-3, 5e-4])
    T_hat = invert_T(exp_se3(xi)) @ T  # T_true = exp(xi) T_hat
    e_t, e_r, xi_back = crlb.pose_errors(T, T_hat)
    np.testing.assert_allclose(xi_back[0], xi, atol=1e-12)
    np.testing.assert_allclose(e_r[0], xi[3:], atol=1e-12)
    G = np.hstack([np.eye(3), -skew(T[:3, 3])])
    np.testing.assert_allclose(e_t[0], -(G @ xi), atol=1e-3)  # first order (omega x rho ~ 6e-4 mm left)
    C = np.diag([1.0, 2.0, 3.0, 1e-6, 2e-6, 3e-6])
    ct, cr = crlb.error_bounds(C, T)
    np.testing.assert_allclose(ct, G @ C @ G.T)
    np.testing.assert_allclose(cr, C[3:, 3:])
    np.testing.assert_allclose(log_se3(T @ invert_T(T_hat)), xi, atol=1e-12)


def test_nees_band_and_consistency():
    lo, hi = crlb.nees_band(1000)
    assert lo == pytest.approx(chi2.ppf(0.025, 6000) / 1000)
    assert hi == pytest.approx(chi2.ppf(0.975, 6000) / 1000)
    rng = np.random.default_rng(1)
    C = np.diag([1.0, 4.0, 9.0, 1e-6, 4e-6, 1e-6])
    L = np.linalg.cholesky(C)
    x = rng.standard_normal((20000, 6)) @ L.T
    v = crlb.nees(x, C)
    assert v.shape == (20000,)
    honest = crlb.nees_consistency(v)
    assert honest["ok"] and abs(honest["fraction_outside"] - 0.05) < 0.01
    assert not crlb.nees_consistency(crlb.nees(x, 0.9 * C))["ok"]  # a 10 % optimistic covariance is caught
    assert np.isnan(crlb.nees(x[:1], np.full((6, 6), np.nan))[0])


def test_efficiency_handles_zero_mse():
    np.testing.assert_allclose(crlb.efficiency([1.0, 2.0], [2.0, 0.0]), [0.5, np.nan])
