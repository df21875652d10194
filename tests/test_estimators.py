"""Tests of pipeline.estimation.estimators: recovery, covariance consistency, the paper's
Gauss-Newton iteration count, any-yaw robustness, anisotropic weighting,
degenerate refusals, outliers and analytic Jacobians."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from cameras.transforms import (
    R_to_euler_zyx,
    R_to_quat,
    T_from_vec6,
    apply_T,
    euler_zyx_to_R,
    exp_se3,
    exp_so3,
    invert_T,
    log_se3,
    make_T,
    rotation_angle,
    vec6_from_T,
)
from pipeline.estimation.estimators import (
    ML_TOL_SIGMA,
    OUTLIER_THRESHOLD,
    DegenerateGeometryError,
    EstimateResult,
    _residual_cholesky,
    estimate,
    estimate_closed_form,
    estimate_paper_gauss_newton,
    estimate_weighted,
    euler_cov_to_xi_cov,
    euler_zyx_partials,
    paper_residual_and_jacobian,
    residual_jacobian_xi,
    whitened_residuals_and_jacobian,
)
from pipeline.defaults import DEFAULT_T_BASE_CAMERA, DEFAULT_T_PLANNED_ACTUAL, default_grid

# ---------------------------------------------------------------- tolerances
#: noiseless recovery, mm and rad
NOISELESS_TOL = 1e-9
#: noisy recovery: every component of the error within this many reported sigmas
SIGMA_BOUND = 3.0
#: Monte-Carlo draws and the accepted band for the mean NEES (chi2(6): mean 6,
#: sd of a 300-draw mean 0.2; the band is ~3.5 sd). The unweighted methods
#: estimate sigma^2 from 48 dof, which inflates the mean to 6*48/46 = 6.26.
N_MC = 300
NEES_BAND_WEIGHTED = (5.3, 6.7)
NEES_BAND_UNWEIGHTED = (5.5, 7.1)
#: the paper's Gauss-Newton: practical convergence within this many iterations
PAPER_MAX_PRACTICAL_ITER = 6
#: ... and the true error at that iterate below these (mm, rad)
PAPER_PRACTICAL_ERR_MM = 0.05
PAPER_PRACTICAL_ERR_RAD = 5e-4
#: linear rate of eq 6 with beta = 0.75: step ratio 1 - beta, within this
PAPER_RATE_TOL = 0.02
#: finite-difference Jacobian check: relative error
FD_RTOL = 1e-6
#: anisotropic noise: weighted RMSE must be below this fraction of the closed form's
RMSE_GAIN = 0.6
#: agreement with scipy's align_vectors (rotation, rad)
SCIPY_AGREE_TOL = 1e-9
#: camera-like noise: lateral and depth (along the viewing ray) std, mm
LATERAL_STD_MM = 0.1
DEPTH_STD_MM = 1.0
#: isotropic noise std for the unweighted methods, mm
ISO_STD_MM = 0.2

T_PAPER = DEFAULT_T_PLANNED_ACTUAL
CAMERA_POS = DEFAULT_T_BASE_CAMERA[:3, 3]


# ---------------------------------------------------------------- helpers


def xi_error(T_true, T_hat):
    """Error in the covariance's coordinates: T_true = exp_se3(xi) @ T_hat."""
    return log_se3(T_true @ invert_T(T_hat))


def nees(T_true, res: EstimateResult) -> float:
    e = xi_error(T_true, res.T_planned_actual)
    return float(e @ np.linalg.solve(res.covariance, e))


def sigma_distance(T_a, T_b, cov):
    """``|xi|`` of ``T_a = exp_se3(xi) @ T_b`` in the metric of ``cov`` (sigmas)."""
    e = xi_error(T_a, T_b)
    return float(np.sqrt(e @ np.linalg.solve(cov, e)))


def max_err(T_true, T_hat):
    e = xi_error(T_true, T_hat)
    return max(np.abs(e[:3]).max(), np.abs(e[3:]).max())


def camera_covs(p, lateral=LATERAL_STD_MM, depth=DEPTH_STD_MM):
    """(N, 3, 3) camera-like covariances: std `depth` along the ray from the camera."""
    u = p - CAMERA_POS
    u /= np.linalg.norm(u, axis=1)[:, None]
    return lateral**2 * np.eye(3) + (depth**2 - lateral**2) * u[:, :, None] * u[:, None, :]


def draw(rng, C):
    return np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.standard_normal((len(C), 3)))


def pairs(T=T_PAPER, n=18):
    pp = default_grid(n)
    return pp, apply_T(invert_T(T), pp)


def random_T(rng, angle=None, t_scale=100.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = rng.uniform(0, np.pi) if angle is None else angle
    return make_T(exp_so3(axis * ang), rng.normal(size=3) * t_scale)


# ---------------------------------------------------------------- noiseless recovery


@pytest.mark.parametrize("seed", range(5))
def test_noiseless_recovery_all_methods(seed):
    rng = np.random.default_rng(seed)
    T = random_T(rng, angle=rng.uniform(0, 2.5))  # < pi - 0.64: the paper's GN from 0 still converges
    pp, pa = pairs(T)
    C = camera_covs(pa)
    for res in (
        estimate_closed_form(pp, pa),
        estimate_weighted(pp, pa, camera_covs(pp), C),
        estimate_paper_gauss_newton(pp, pa, max_iter=200),
    ):
        assert res.converged, res.method
        assert max_err(T, res.T_planned_actual) < NOISELESS_TOL, res.method
        assert np.abs(res.residuals_mm).max() < NOISELESS_TOL
        assert res.inliers.all()


def test_paper_displacement_all_methods_recover_it():
    pp, pa = pairs()
    for m in ("paper", "closed-form", "weighted"):
        res = estimate(pp, pa, cov_actual=np.eye(3) * 0.01, method=m)
        np.testing.assert_allclose(res.translation_mm, [-10, -60, 0], atol=NOISELESS_TOL)
        np.testing.assert_allclose(res.euler_zyx, [np.pi / 9, 0, 0], atol=NOISELESS_TOL)


# ---------------------------------------------------------------- the paper's Gauss-Newton


def test_paper_gn_iteration_count_on_paper_displacement(record_property):
    """Eq 6 with beta = 0.75 from x0 = 0 on the paper's displacement and an 18-point grid.

    The error contracts by 1 - beta = 0.25 per iteration (linear convergence):
    60 mm * 0.25^6 ~ 0.015 mm after 6 iterations. Measured: practical
    convergence (step < 0.1 mm and < 1e-3 rad) at iteration 6, true error
    0.016 mm / 9e-5 rad there; exact convergence (step < 1e-10) at 21.
    """
    pp, pa = pairs()
    res = estimate_paper_gauss_newton(pp, pa)
    k = res.info["iterations_practical"]
    record_property("paper_gn_iterations_practical", k)
    record_property("paper_gn_iterations_exact_1e-10", res.iterations)
    assert k is not None and k <= PAPER_MAX_PRACTICAL_ITER
    xk = res.history[k]
    x_true = vec6_from_T(T_PAPER)
    assert np.abs(xk[:3] - x_true[:3]).max() < PAPER_PRACTICAL_ERR_MM
    assert np.abs(xk[3:] - x_true[3:]).max() < PAPER_PRACTICAL_ERR_RAD
    # ... but not yet at the practical tolerance one iteration earlier
    assert np.abs(res.history[k - 1][:3] - x_true[:3]).max() > PAPER_PRACTICAL_ERR_MM
    # exact convergence takes many more iterations because of the linear rate
    assert res.converged and 6 < res.iterations <= 30
    steps = np.array(res.info["step_norms"])
    ratios = steps[3:12] / steps[2:11]
    np.testing.assert_allclose(ratios, 1 - 0.75, atol=PAPER_RATE_TOL)
    assert len(res.history) == len(res.cost_history) == res.iterations + 1
    assert np.all(np.diff(res.cost_history[:15]) < 0)


def test_paper_gn_full_step_converges_quadratically():
    pp, pa = pairs()
    res = estimate_paper_gauss_newton(pp, pa, beta=1.0)
    assert res.converged and res.iterations <= 6
    assert max_err(T_PAPER, res.T_planned_actual) < NOISELESS_TOL


def test_paper_gn_near_pi_is_slow_or_fails(record_property):
    """Record the paper's GN from x0 = 0 as yaw approaches pi (not an algorithmic guarantee).

    Measured (18-point grid, t = (-10, -60, 0)): exact iterations 21, 23, 27,
    31, 37 for yaw pi/9, pi/2, 0.9pi, 0.99pi, pi - 1e-3 and practical ones
    6, 9, 12, 16, 22. At yaw = pi exactly, x0 = 0 is a saddle (d cost/d phi = 0
    by symmetry): the iteration converges in translation only to the
    rotation-free fit (x ~ 550 mm off, yaw off by pi), the practical test
    fires there (iteration 8), and only rounding noise lets it escape to the
    solution after ~70 more iterations.
    """
    pp = default_grid()
    exact, practical = [], []
    for yaw in (np.pi / 9, np.pi / 2, 0.9 * np.pi, 0.99 * np.pi, np.pi - 1e-3):
        T = make_T(euler_zyx_to_R([yaw, 0, 0]), [-10, -60, 0])
        res = estimate_paper_gauss_newton(pp, apply_T(invert_T(T), pp), max_iter=300)
        exact.append(res.iterations)
        practical.append(res.info["iterations_practical"])
    record_property("paper_gn_exact_iters_vs_yaw", exact)
    record_property("paper_gn_practical_iters_vs_yaw", practical)
    assert exact == sorted(exact) and practical == sorted(practical)
    assert practical[-2] > PAPER_MAX_PRACTICAL_ITER  # 0.99 pi misses the paper's budget

    T = make_T(euler_zyx_to_R([np.pi, 0, 0]), [-10, -60, 0])
    res = estimate_paper_gauss_newton(pp, apply_T(invert_T(T), pp), max_iter=300)
    k = res.info["iterations_practical"]
    record_property("paper_gn_yaw_pi", (k, res.iterations, res.converged))
    T_k = T_from_vec6(res.history[k])
    assert rotation_angle(T[:3, :3].T @ T_k[:3, :3]) > 3.0  # "converged" at the wrong pose


def test_paper_gn_refuses_gimbal_lock():
    pp, pa = pairs()
    with pytest.raises(DegenerateGeometryError, match="gimbal lock"):
        estimate_paper_gauss_newton(pp, pa, x0=[0, 0, 0, 0, np.pi / 2, 0])


# ---------------------------------------------------------------- closed form


def test_closed_form_matches_scipy_align_vectors():
    rng = np.random.default_rng(3)
    for _ in range(5):
        T = random_T(rng)
        pp, pa = pairs(T)
        pp = pp + rng.normal(scale=0.5, size=pp.shape)
        w = rng.uniform(0.2, 3.0, size=len(pp))
        for weights in (None, w):
            res = estimate_closed_form(pp, pa, weights=weights)
            ws = np.ones(len(pp)) if weights is None else w
            cp = ws @ pp / ws.sum()
            ca = ws @ pa / ws.sum()
            rot, _ = Rotation.align_vectors(pp - cp, pa - ca, weights=ws)
            R_ref = rot.as_matrix()
            assert rotation_angle(R_ref.T @ res.rotation) < SCIPY_AGREE_TOL
            np.testing.assert_allclose(res.translation_mm, cp - R_ref @ ca, atol=1e-8)


def test_closed_form_reflection_fix_on_planar_points():
    """A planar grid leaves the SVD a reflection ambiguity; det(R) must still be +1."""
    rng = np.random.default_rng(4)
    pp = default_grid(18)[:9]  # the lower z layer of the grid: planar
    assert np.ptp(pp[:, 2]) == 0
    for _ in range(10):
        T = random_T(rng)
        pa = apply_T(invert_T(T), pp)
        res = estimate_closed_form(pp + rng.normal(scale=0.1, size=pp.shape), pa)
        assert np.linalg.det(res.rotation) == pytest.approx(1.0)
        assert rotation_angle(T[:3, :3].T @ res.rotation) < 0.01


# ---------------------------------------------------------------- noisy recovery and covariance


def test_noisy_recovery_within_reported_sigma():
    rng = np.random.default_rng(5)
    pp, pa = pairs()
    Cp, Ca = camera_covs(pp), camera_covs(pa)
    res = estimate_weighted(pp + draw(rng, Cp), pa + draw(rng, Ca), Cp, Ca)
    e = xi_error(T_PAPER, res.T_planned_actual)
    assert np.all(np.abs(e) < SIGMA_BOUND * res.std)
    for est in (estimate_closed_form, estimate_paper_gauss_newton):
        r = est(pp + rng.normal(scale=ISO_STD_MM, size=pp.shape), pa + rng.normal(scale=ISO_STD_MM, size=pa.shape))
        e = xi_error(T_PAPER, r.T_planned_actual)
        assert np.all(np.abs(e) < SIGMA_BOUND * r.std), r.method
        # residual variance estimate: 2 * ISO_STD^2 per axis (both sets noisy)
        assert r.info["sigma2_mm2"] == pytest.approx(2 * ISO_STD_MM**2, rel=0.5)


def test_monte_carlo_covariance_matches_scatter(record_property):
    """Mean NEES over N_MC draws ~ 6: the reported covariance matches the scatter."""
    rng = np.random.default_rng(6)
    pp, pa = pairs()
    Cp, Ca = camera_covs(pp), camera_covs(pa)
    n_w, n_c, n_p = [], [], []
    for _ in range(N_MC):
        res = estimate_weighted(pp + draw(rng, Cp), pa + draw(rng, Ca), Cp, Ca)
        n_w.append(nees(T_PAPER, res))
        ppn = pp + rng.normal(scale=ISO_STD_MM, size=pp.shape)
        pan = pa + rng.normal(scale=ISO_STD_MM, size=pa.shape)
        n_c.append(nees(T_PAPER, estimate_closed_form(ppn, pan)))
        n_p.append(nees(T_PAPER, estimate_paper_gauss_newton(ppn, pan)))
    means = (np.mean(n_w), np.mean(n_c), np.mean(n_p))
    record_property("nees_means_weighted_closed_paper", means)
    assert NEES_BAND_WEIGHTED[0] < means[0] < NEES_BAND_WEIGHTED[1]
    assert NEES_BAND_UNWEIGHTED[0] < means[1] < NEES_BAND_UNWEIGHTED[1]
    assert NEES_BAND_UNWEIGHTED[0] < means[2] < NEES_BAND_UNWEIGHTED[1]
    # closed form and paper GN minimise the same cost: same estimate, same covariance
    assert means[1] == pytest.approx(means[2], rel=1e-6)


def test_weighted_beats_closed_form_under_anisotropic_noise(record_property):
    rng = np.random.default_rng(7)
    pp, pa = pairs()
    Cp, Ca = camera_covs(pp), camera_covs(pa)
    ew, ec = [], []
    for _ in range(100):
        ppn, pan = pp + draw(rng, Cp), pa + draw(rng, Ca)
        ew.append(xi_error(T_PAPER, estimate_weighted(ppn, pan, Cp, Ca).T_planned_actual))
        ec.append(xi_error(T_PAPER, estimate_closed_form(ppn, pan).T_planned_actual))
    ew, ec = np.array(ew), np.array(ec)
    rmse = lambda e: np.sqrt((e**2).sum(axis=1).mean())  # noqa: E731
    gain_t = rmse(ew[:, :3]) / rmse(ec[:, :3])
    gain_r = rmse(ew[:, 3:]) / rmse(ec[:, 3:])
    record_property("rmse_ratio_weighted_over_closed_t_r", (gain_t, gain_r))
    assert gain_t < RMSE_GAIN and gain_r < RMSE_GAIN


# ---------------------------------------------------------------- any rotation


SWEEP_YAWS = np.concatenate(
    [np.linspace(-np.pi, np.pi, 73), [np.pi - 1e-9, -np.pi + 1e-9, np.pi - 1e-6, 1e-9, -1e-9, 1e-12, 0.0]]
)


def test_closed_form_and_weighted_any_yaw():
    rng = np.random.default_rng(8)
    pp = default_grid()
    Cp = camera_covs(pp)
    worst = 0.0
    for yaw in SWEEP_YAWS:
        T = make_T(euler_zyx_to_R([yaw, 0, 0]), [-10, -60, 0])
        pa = apply_T(invert_T(T), pp)
        Ca = camera_covs(pa)
        assert max_err(T, estimate_closed_form(pp, pa).T_planned_actual) < NOISELESS_TOL, yaw
        assert max_err(T, estimate_weighted(pp, pa, Cp, Ca).T_planned_actual) < NOISELESS_TOL, yaw
        res = estimate_weighted(pp + draw(rng, Cp), pa + draw(rng, Ca), Cp, Ca)
        assert res.converged, yaw
        worst = max(worst, nees(T, res))
    assert worst < chi2.ppf(1 - 1e-4, 6)


@pytest.mark.parametrize(
    "euler",
    [[0.3, np.pi / 2, 0.0], [0.3, -np.pi / 2, 0.2], [0.0, 1.5, np.pi], [np.pi, 0.0, np.pi - 1e-9], [2.0, -1.2, -2.9]],
)
def test_closed_form_and_weighted_large_roll_pitch(euler):
    rng = np.random.default_rng(9)
    T = make_T(euler_zyx_to_R(euler), [30, -20, 15])
    pp, pa = pairs(T)
    Cp, Ca = camera_covs(pp), camera_covs(pa)
    assert max_err(T, estimate_closed_form(pp, pa).T_planned_actual) < NOISELESS_TOL
    res = estimate_weighted(pp + draw(rng, Cp), pa + draw(rng, Ca), Cp, Ca)
    assert res.converged and nees(T, res) < chi2.ppf(0.9999, 6)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, np.pi - 1e-8, np.pi - 1e-12, np.pi])
def test_edge_angles_near_0_and_pi(angle):
    rng = np.random.default_rng(10)
    T = random_T(rng, angle=angle)
    pp, pa = pairs(T)
    for res in (estimate_closed_form(pp, pa), estimate_weighted(pp, pa, None, np.eye(3) * 0.04)):
        assert max_err(T, res.T_planned_actual) < NOISELESS_TOL
        assert rotation_angle(res.rotation) == pytest.approx(angle, abs=1e-7)
        q = res.quaternion_wxyz
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)


# ---------------------------------------------------------------- degenerate refusals


ALL_METHODS = [
    lambda pp, pa: estimate_closed_form(pp, pa),
    lambda pp, pa: estimate_paper_gauss_newton(pp, pa),
    lambda pp, pa: estimate_weighted(pp, pa, None, np.eye(3)),
]


@pytest.mark.parametrize("est", ALL_METHODS)
def test_refuses_two_points(est):
    pp, pa = pairs()
    with pytest.raises(DegenerateGeometryError, match="at least 3"):
        est(pp[:2], pa[:2])


@pytest.mark.parametrize("est", ALL_METHODS)
def test_refuses_collinear_points(est):
    line = np.linspace(0, 100, 5)[:, None] * np.array([1.0, 0.5, 0.2]) + [200, 0, 100]
    with pytest.raises(DegenerateGeometryError, match="non-collinear"):
        est(line, apply_T(invert_T(T_PAPER), line))
    # 0.02 mm off the line: still refused, and the message says by how much
    off = line.copy()
    off[2] += [0, 0, 0.05]
    with pytest.raises(DegenerateGeometryError, match=r"5 points in p_planned spread 0\.0[12]\d* mm \(RMS\) off a line 113\.6 mm long"):
        est(off, apply_T(invert_T(T_PAPER), off))


def test_accepts_points_well_off_a_line():
    line = np.linspace(0, 100, 5)[:, None] * np.array([1.0, 0.5, 0.2]) + [200, 0, 100]
    line[2] += [0, 0, 10.0]
    res = estimate_closed_form(line, apply_T(invert_T(T_PAPER), line))
    assert max_err(T_PAPER, res.T_planned_actual) < NOISELESS_TOL


@pytest.mark.parametrize("est", ALL_METHODS)
def test_refuses_coincident_points(est):
    p = np.tile([250.0, 10.0, 120.0], (6, 1))
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        est(p, apply_T(invert_T(T_PAPER), p))


@pytest.mark.parametrize("est", ALL_METHODS)
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_refuses_nonfinite(est, bad):
    pp, pa = pairs()
    pa = pa.copy()
    pa[4, 1] = bad
    with pytest.raises(DegenerateGeometryError, match=r"NaN or infinite coordinates at rows \[4\]"):
        est(pp, pa)


@pytest.mark.parametrize("est", ALL_METHODS)
def test_refuses_mismatched_shapes(est):
    pp, pa = pairs()
    with pytest.raises(ValueError, match="pair point for point"):
        est(pp, pa[:-1])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        est(pp[:, :2], pa[:, :2])


def test_closed_form_refuses_too_few_positive_weights():
    pp, pa = pairs()
    w = np.zeros(len(pp))
    w[:2] = 1
    with pytest.raises(DegenerateGeometryError, match="positive weight"):
        estimate_closed_form(pp, pa, weights=w)
    with pytest.raises(ValueError, match="non-negative"):
        estimate_closed_form(pp, pa, weights=-np.ones(len(pp)))


def test_weighted_refuses_bad_covariances():
    pp, pa = pairs()
    with pytest.raises(ValueError, match="needs cov"):
        estimate_weighted(pp, pa)
    with pytest.raises(ValueError, match="shape"):
        estimate_weighted(pp, pa, np.eye(3)[None].repeat(5, 0))
    with pytest.raises(ValueError, match="symmetric"):
        estimate_weighted(pp, pa, np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(ValueError, match="positive definite"):
        estimate_weighted(pp, pa, np.diag([1.0, 1.0, 0.0]))


# ---------------------------------------------------------------- outliers


def test_gross_outlier_is_flagged_and_does_not_move_the_estimate():
    rng = np.random.default_rng(11)
    pp, pa = pairs()
    Cp, Ca = camera_covs(pp), camera_covs(pa)
    ppn, pan = pp + draw(rng, Cp), pa + draw(rng, Ca)
    k = 7
    pan_bad = pan.copy()
    pan_bad[k] += [25.0, -10.0, 5.0]  # a gross mismatch (wrong grid point, bad detection)
    res = estimate_weighted(ppn, pan_bad, Cp, Ca)
    assert res.info["n_outliers"] == 1 and not res.inliers[k] and res.inliers[np.arange(18) != k].all()
    assert res.mahalanobis[k] > OUTLIER_THRESHOLD
    keep = np.arange(18) != k
    ref = estimate_weighted(ppn[keep], pan[keep], Cp[keep], Ca[keep])
    assert ref.info["n_outliers"] == 0
    # the same stationary point, each within ML_TOL_SIGMA of it (in sigmas of the estimate)
    assert sigma_distance(ref.T_planned_actual, res.T_planned_actual, ref.covariance) < 3 * ML_TOL_SIGMA
    np.testing.assert_allclose(res.covariance, ref.covariance, rtol=1e-6)
    assert nees(T_PAPER, res) < chi2.ppf(0.999, 6)
    # the unweighted closed form is dragged by it: far outside the weighted estimate's ellipsoid
    e_c = xi_error(T_PAPER, estimate_closed_form(ppn, pan_bad).T_planned_actual)
    assert e_c @ np.linalg.solve(res.covariance, e_c) > 10 * chi2.ppf(0.999, 6)


def test_losses_agree_on_clean_data():
    rng = np.random.default_rng(12)
    pp, pa = pairs()
    Cp, Ca = camera_covs(pp), camera_covs(pa)
    ppn, pan = pp + draw(rng, Cp), pa + draw(rng, Ca)
    ref = estimate_weighted(ppn, pan, Cp, Ca, loss="linear")
    for loss in ("huber", "cauchy"):
        res = estimate_weighted(ppn, pan, Cp, Ca, loss=loss)
        e = xi_error(ref.T_planned_actual, res.T_planned_actual)
        assert np.all(np.abs(e) < 0.5 * ref.std), loss
    with pytest.raises(ValueError, match="loss"):
        estimate_weighted(ppn, pan, Cp, Ca, loss="l1")


# ---------------------------------------------------------------- analytic Jacobians


def _fd(fun, x0, h):
    x0 = np.asarray(x0, dtype=float)
    cols = []
    for j in range(len(x0)):
        d = np.zeros_like(x0)
        d[j] = h
        cols.append((fun(x0 + d) - fun(x0 - d)).ravel() / (2 * h))
    return np.stack(cols, axis=-1)


def test_weighted_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(13)
    T_hat = random_T(rng, angle=2.0)
    pa = rng.uniform(-200, 300, size=(10, 3))
    pp = apply_T(T_hat, pa) + rng.normal(size=pa.shape)
    Cp = camera_covs(pp)
    Ca = camera_covs(pa, 0.3, 2.0)
    L = _residual_cholesky(T_hat[:3, :3], Cp, Ca)  # frozen, as in the linearisation
    e_of = lambda xi: whitened_residuals_and_jacobian(exp_se3(xi) @ T_hat, pp, pa, L)[0]  # noqa: E731
    r_of = lambda xi: pp - apply_T(exp_se3(xi) @ T_hat, pa)  # noqa: E731

    def e_exact(xi):  # S(R) inside: the factor re-computed at every T
        T = exp_se3(xi) @ T_hat
        return whitened_residuals_and_jacobian(T, pp, pa, _residual_cholesky(T[:3, :3], Cp, Ca))[0]

    _, A = whitened_residuals_and_jacobian(T_hat, pp, pa, L)
    _, A_exact = whitened_residuals_and_jacobian(T_hat, pp, pa, L, Ca)
    J = residual_jacobian_xi(T_hat, pa)
    assert np.abs(A_exact - A).max() > 1e-3 * np.abs(A).max()  # the dS/dR term is not negligible here
    for analytic, fun in ((A, e_of), (J, r_of), (A_exact, e_exact)):
        num = _fd(fun, np.zeros(6), 1e-6)
        ana = analytic.reshape(-1, 6)
        assert np.abs(num - ana).max() < FD_RTOL * np.abs(ana).max()


def test_paper_jacobian_and_euler_partials_match_finite_differences():
    rng = np.random.default_rng(14)
    x = np.concatenate([rng.normal(size=3) * 50, [0.7, -0.4, 2.1]])
    pa = rng.uniform(-200, 300, size=(8, 3))
    pp = rng.uniform(-200, 300, size=(8, 3))
    f, J = paper_residual_and_jacobian(x, pp, pa)
    num = _fd(lambda y: paper_residual_and_jacobian(y, pp, pa)[0], x, 1e-6)
    assert np.abs(num - J).max() < FD_RTOL * np.abs(J).max()
    R, *dR = euler_zyx_partials(x[3:])
    np.testing.assert_allclose(R, euler_zyx_to_R(x[3:]), atol=1e-14)
    num = _fd(lambda a: euler_zyx_to_R(a), x[3:], 1e-6)
    for j in range(3):
        np.testing.assert_allclose(dR[j].ravel(), num[:, j], atol=1e-8)


def test_euler_to_xi_covariance_mapping_matches_finite_differences():
    """xi = M dx for T(x + dx) = exp_se3(xi) @ T(x): checks the Euler-rate matrix and skew(t) term."""
    x = np.array([40.0, -60.0, 25.0, 0.6, -0.5, 1.1])
    T = T_from_vec6(x)
    M = _fd(lambda y: log_se3(T_from_vec6(y) @ invert_T(T)), x, 1e-6)
    cov_x = np.diag([1.0, 2.0, 3.0, 1e-4, 2e-4, 3e-4])
    np.testing.assert_allclose(euler_cov_to_xi_cov(x, cov_x), M @ cov_x @ M.T, rtol=1e-6, atol=1e-12)


# ---------------------------------------------------------------- result object and dispatcher


def test_result_object_properties_and_immutability():
    rng = np.random.default_rng(15)
    pp, pa = pairs()
    ppn = pp + rng.normal(scale=0.1, size=pp.shape)
    res = estimate_weighted(ppn, pa, np.eye(3) * 0.01)
    T = res.T_planned_actual
    np.testing.assert_array_equal(res.translation_mm, T[:3, 3])
    np.testing.assert_allclose(res.euler_zyx, R_to_euler_zyx(T[:3, :3]))
    np.testing.assert_allclose(res.quaternion_wxyz, R_to_quat(T[:3, :3]))
    np.testing.assert_allclose(res.std, np.sqrt(np.diag(res.covariance)))
    np.testing.assert_allclose(res.residual_norms_mm, np.linalg.norm(res.residuals_mm, axis=1))
    np.testing.assert_allclose(res.residuals_mm, ppn - apply_T(T, pa), atol=1e-12)
    assert res.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.covariance) > 0)
    assert res.mahalanobis.shape == (18,) and res.inliers.dtype == bool
    assert all(h.shape == (6,) for h in res.history) and len(res.history) == len(res.cost_history)
    assert np.all(np.diff(res.cost_history) <= 0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.method = "x"
    with pytest.raises(ValueError):
        res.T_planned_actual[0, 0] = 2.0
    assert estimate_closed_form(pp, pa).mahalanobis is None


def test_dispatcher():
    rng = np.random.default_rng(16)
    pp, pa = pairs()
    Cp = camera_covs(pp)
    ppn = pp + draw(rng, Cp)
    assert estimate(ppn, pa, Cp, method="paper").method == "paper"
    assert estimate(ppn, pa, Cp).method == "weighted"
    cf = estimate(ppn, pa, Cp, method="closed-form")
    ref = estimate_closed_form(ppn, pa, weights=1 / np.trace(Cp, axis1=1, axis2=2))
    np.testing.assert_allclose(cf.T_planned_actual, ref.T_planned_actual)
    with pytest.raises(ValueError, match="needs cov"):
        estimate(pp, pa, method="weighted")
    with pytest.raises(ValueError, match="method must be"):
        estimate(pp, pa, method="ransac")


def test_threshold_literals_are_the_chi_square_quantiles():
    from pipeline.estimation.estimators import DEFAULT_F_SCALE, OUTLIER_THRESHOLD

    assert np.isclose(OUTLIER_THRESHOLD, np.sqrt(chi2.ppf(0.999, 3)), rtol=1e-12)
    assert np.isclose(DEFAULT_F_SCALE, np.sqrt(chi2.ppf(0.95, 3)), rtol=1e-12)


# ---------------------------------------------------------------- the registry, one problem vs a batch
from pipeline.estimation.estimators import (  # noqa: E402
    ESTIMATORS,
    Estimator,
    get_estimator,
    paper_normal_equations,
    register,
    unit_weight_covariance,
)
from pipeline.estimation.ml_solver import MLProblem, ml_terms  # noqa: E402

#: A batch of one against the single path of the paper's method and the closed form: same core
#: functions, rounding only (mm, rad entries of T); the weighted ML's single estimate *is* its batch
#: of one (tested to the bit).
BATCH_SINGLE_TOL = 1e-9


def _noisy_problem(seed, n=18):
    rng = np.random.default_rng(seed)
    pp, pa = pairs(n=n)
    Cp, Ca = camera_covs(pp), camera_covs(pa, 0.2, 1.5)
    return pp + draw(rng, Cp), pa + draw(rng, Ca), Cp, Ca


def test_registry_has_the_builtin_estimators_and_refuses_unknown_names():
    assert {"weighted", "weighted-gaussian", "kalman", "paper", "closed-form"} <= set(ESTIMATORS)
    assert get_estimator("closed_form") is ESTIMATORS["closed-form"] is get_estimator("closedform")
    with pytest.raises(ValueError, match="method must be one of"):
        get_estimator("ransac")
    with pytest.raises(ValueError, match="already registered"):
        @register
        class Impostor(Estimator):  # noqa: F841
            name = "paper"


def test_a_registered_estimator_is_one_class_and_estimate_finds_it():
    calls = []

    @register
    class Toy(Estimator):
        name = "toy-closed-form"
        description = "the closed form under another name"

        def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options):
            calls.append(options)
            return estimate_closed_form(p_planned, p_actual)

    try:
        pp, pa, Cp, Ca = _noisy_problem(20)
        res = estimate(pp, pa, Cp, Ca, method="toy-closed-form", flag=1)
        np.testing.assert_array_equal(res.T_planned_actual, estimate_closed_form(pp, pa).T_planned_actual)
        assert calls == [{"flag": 1}]
        # the default batch loops over estimate; a failing trial is ok=False, not an exception
        bp, ba = np.stack([pp, pp]), np.stack([pa, pa])
        ba[1, :] = ba[1, 0]  # coincident points: degenerate
        b = get_estimator("toy-closed-form").estimate_batch(bp, ba)
        assert b.ok.tolist() == [True, False] and np.array_equal(b.T_planned_actual[0], res.T_planned_actual)
    finally:
        ESTIMATORS.pop("toy-closed-form")


@pytest.mark.parametrize("name", ["closed-form", "paper", "weighted-gaussian", "weighted"])
def test_batch_of_one_equals_the_single_estimate(name):
    est = get_estimator(name)
    for seed in range(4):
        pp, pa, Cp, Ca = _noisy_problem(30 + seed)
        single = est.estimate(pp, pa, Cp, Ca)
        batch = est.estimate_batch(pp[None], pa[None], Cp[None], Ca[None])
        assert batch.ok[0] and batch.converged[0] and batch.method == name
        if name in ("closed-form", "paper"):
            np.testing.assert_allclose(batch.T_planned_actual[0], single.T_planned_actual, rtol=0,
                                       atol=BATCH_SINGLE_TOL)
            np.testing.assert_allclose(batch.covariance[0], single.covariance, rtol=1e-9, atol=0)
        else:
            assert single.info["n_outliers"] == int(batch.n_outliers[0])
            np.testing.assert_array_equal(batch.T_planned_actual[0], single.T_planned_actual)
            np.testing.assert_array_equal(batch.covariance[0], single.covariance)


def test_normal_equations_are_those_of_the_analytic_jacobians():
    """The batched cores against the (finite-difference checked) Jacobians of one problem."""
    pp, pa, Cp, Ca = _noisy_problem(40, n=9)
    T = estimate_closed_form(pp, pa).T_planned_actual @ exp_se3([0.3, -0.2, 0.1, 0.01, -0.02, 0.015])
    # the paper's: J^T J and J^T f of eq 5
    x = vec6_from_T(T)
    f, J = paper_residual_and_jacobian(x, pp, pa)
    from pipeline.estimation.estimators import _paper_moments

    JtJ, Jtf, R = paper_normal_equations(x, _paper_moments(pp, pa))
    np.testing.assert_allclose(JtJ, J.T @ J, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(Jtf, J.T @ f, rtol=1e-10, atol=1e-7)
    # the closed form's sum w J^T J
    w = np.linspace(0.5, 2.0, len(pp))
    Jx = residual_jacobian_xi(T, pa)
    _, _, H = unit_weight_covariance(T[:3, :3], T[:3, 3], pp, pa, w)
    np.testing.assert_allclose(H, np.einsum("n,nij,nik->jk", w, Jx, Jx), rtol=1e-12, atol=1e-9)
    # the weighted ML's: its Gauss-Newton matrix is sum A^T A of the frozen whitened Jacobian, its
    # exact gradient sum A^T e of the whitened residual with S(R) inside (both finite-difference checked)
    L = _residual_cholesky(T[:3, :3], Cp, Ca)
    e, A = whitened_residuals_and_jacobian(T, pp, pa, L)
    _, A_exact = whitened_residuals_and_jacobian(T, pp, pa, L, Ca)
    prob = MLProblem(pp[None], pa[None], Cp[None], Ca[None])
    cost, g, H, d2, pd = ml_terms(prob, T[None, :3, :3], T[None, :3, 3], np.ones((len(pp), 1)))
    np.testing.assert_allclose(H[0], np.einsum("nij,nik->jk", A, A), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(g[0], np.einsum("nij,ni->j", A_exact, e), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(d2[:, 0], np.sum(e * e, axis=1), rtol=1e-10)
    assert cost[0] == pytest.approx(0.5 * np.sum(e * e), rel=1e-12) and pd[0]
    _, g_frozen, *_ = ml_terms(prob, T[None, :3, :3], T[None, :3, 3], np.ones((len(pp), 1)), exact=False)
    np.testing.assert_allclose(g_frozen[0], np.einsum("nij,ni->j", A, e), rtol=1e-10, atol=1e-10)


@pytest.fixture(params=["moments", "ahead-of-time"])
def few_fits_form(request, monkeypatch):
    """How few fits' sandwich is computed: numpy's moments (as where the build is missing) or the compiled
    pass built ahead of time by make install (required here)."""
    from pipeline.estimation import ml_aot

    if request.param == "moments":
        monkeypatch.setattr(ml_aot, "_AOT", [None])
    else:
        assert ml_aot.aot_sandwich() is not None, "build it: python -m pipeline.estimation.compiled (make install)"
    return request.param


def test_sandwich_covariance_is_its_definition(few_fits_form):
    """The sandwich of few fits (from the moments: one batched product, no covariance rotated point by
    point; or the compiled pass built ahead of time) equals H^-1 (sum w^2 J^T S J) H^-1 written out with the
    Jacobians of residual_jacobian_xi, one problem and a batch, with and without weights and with either
    covariance absent."""
    from pipeline.estimation.normal_equations import inverse_information, sandwich_covariance

    probs = [_noisy_problem(60 + s) for s in range(3)]
    pp, pa, Cp, Ca = (np.stack(a) for a in zip(*probs))
    T = np.stack([estimate_closed_form(p, a).T_planned_actual for p, a, *_ in probs])
    w = np.random.default_rng(61).uniform(0.3, 1.0, pp.shape[:2])
    for weights in (None, w):
        for cp, ca in ((Cp, Ca), (None, Ca), (Cp, None)):
            cov, H = sandwich_covariance(T[:, :3, :3], T[:, :3, 3], pp, pa, cp, ca, weights)
            for m in range(len(T)):
                J = residual_jacobian_xi(T[m], pa[m])
                R = T[m, :3, :3]
                S = (0 if cp is None else cp[m]) + (0 if ca is None else R @ ca[m] @ R.T)
                wm = np.ones(len(J)) if weights is None else weights[m]
                Hm = np.einsum("n,nij,nik->jk", wm, J, J)
                Bm = np.einsum("n,nij,nil,nlk->jk", wm**2, J, np.broadcast_to(S, (len(J), 3, 3)), J)
                Hi = np.linalg.inv(Hm)
                np.testing.assert_allclose(H[m], Hm, rtol=1e-12, atol=1e-9)
                np.testing.assert_allclose(cov[m], Hi @ Bm @ Hi, rtol=1e-9, atol=1e-12 * np.abs(cov[m]).max())
                one = sandwich_covariance(R, T[m, :3, 3], pp[m], pa[m], None if cp is None else cp[m],
                                          None if ca is None else ca[m], None if weights is None else wm)[0]
                np.testing.assert_allclose(one, cov[m], rtol=1e-12, atol=1e-15 * np.abs(cov[m]).max())
    big = np.concatenate([H] * 30)  # enough for the block inverse
    np.testing.assert_allclose(inverse_information(big), np.linalg.inv(big), rtol=1e-9, atol=1e-12 * np.abs(H).max() ** -1)


def test_sandwich_of_many_fits_in_the_compiled_pass_is_that_of_the_moments(few_fits_form):
    """A batch of at least SANDWICH_COMPILED_MIN fits (the JIT's compiled pass) gives the sandwich of each
    fit as few fits have it (the moments, or the build ahead of time; to rounding), with and without
    weights, either covariance absent, and covariances given once for every fit (broadcast)."""
    from pipeline.estimation.normal_equations import SANDWICH_COMPILED_MIN, sandwich_covariance

    probs = [_noisy_problem(80 + s) for s in range(3)]
    pp, pa, Cp, Ca = (np.stack(a) for a in zip(*probs))
    T = np.stack([estimate_closed_form(p, a).T_planned_actual for p, a, *_ in probs])
    k = -(-SANDWICH_COMPILED_MIN // 3)  # copies of the three: a batch of at least the threshold
    tile = lambda a: np.concatenate([a] * k)  # noqa: E731
    w = np.random.default_rng(81).uniform(0.3, 1.0, pp.shape[:2])
    for weights in (None, w):
        for cp, ca in ((Cp, Ca), (None, Ca), (Cp, None), (Cp[0], Ca[1])):
            few = sandwich_covariance(T[:, :3, :3], T[:, :3, 3], pp, pa, cp, ca, weights)
            cp_many, ca_many = (None if C is None else (C if C.ndim == 3 else tile(C)) for C in (cp, ca))
            many = sandwich_covariance(tile(T[:, :3, :3]), tile(T[:, :3, 3]), tile(pp), tile(pa), cp_many, ca_many,
                                       None if weights is None else tile(weights))
            assert len(many[0]) >= SANDWICH_COMPILED_MIN
            for a, b in zip(many, few):
                np.testing.assert_allclose(a, tile(b), rtol=1e-10, atol=1e-13 * np.abs(b).max())


def test_paper_step_in_floats_is_the_normal_equations_step():
    """The single estimate's step of eq 6 (Python floats, through the normal equations' structure) equals
    beta * solve(J^T J, J^T f) of paper_normal_equations, far from and near the solution."""
    from pipeline.estimation.estimators import _paper_moments
    from pipeline.estimation.normal_equations import euler_zyx_R_floats, paper_step, paper_step_constants

    pp, pa, _, _ = _noisy_problem(70)
    moments = _paper_moments(pp, pa)
    constants = paper_step_constants(moments)
    x_hat = vec6_from_T(estimate_closed_form(pp, pa).T_planned_actual)
    for x in (np.zeros(6), x_hat, x_hat + [5.0, -3.0, 2.0, 0.4, -0.3, 0.2], np.array([1.0, 2.0, 3.0, 2.5, 1.2, -2.8])):
        JtJ, Jtf, R = paper_normal_equations(x, moments)
        R_f, trig = euler_zyx_R_floats(*x[3:].tolist())
        np.testing.assert_allclose(np.array(R_f), R, rtol=0, atol=1e-15)
        step = np.array(paper_step(x.tolist(), R_f, trig, constants, 0.75))
        ref = 0.75 * np.linalg.solve(JtJ, Jtf)
        np.testing.assert_allclose(step, ref, rtol=1e-9, atol=1e-11)  # (mm, rad: the rounding floor near x_hat)
