"""The exact maximum-likelihood estimator (issue 14 items 3 and "done when" (c), (d)).

* Its gradient is that of the exact cost (the residual covariance ``S(R)``
  inside it), checked against central differences of a cost written here
  independently of the estimator's code.
* ``converged=True`` only at a stationary point of that cost: on seeded
  anisotropic draws every converged estimate is within ``STATIONARY_SIGMA``
  of it (the stationarity measured with the finite-difference gradient).
* Unbiased where the frozen-``S`` equations it replaced are not: at 500
  camera-against-camera pairs, the Monte-Carlo bias (antithetic pairs of
  draws, so that the linear part of the error cancels and the bias is
  resolved to a few thousandths of a sigma) is below ``BIAS_SIGMA``, while
  the frozen-``S`` root is off by up to ~0.3 sigma (the predicted
  ``F^-1 grad(0.5 log det S)``).
* One implementation: the single estimate is the batch of one, bit for bit.

The 1,000-draw and 10,000-trial versions are in ``benchmarks/bench_estimators.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from cameras.transforms import apply_T, exp_se3, exp_so3, invert_T, kabsch, log_se3, make_T
from pipeline.defaults import DEFAULT_T_BASE_CAMERA, DEFAULT_T_PLANNED_ACTUAL, default_grid
from pipeline.estimation.estimators import (
    DEFAULT_F_SCALE,
    ML_TOL_SIGMA,
    OUTLIER_THRESHOLD,
    estimate_weighted,
    get_estimator,
)
from pipeline.estimation.ml_solver import MLProblem, ml_covariance, ml_terms, solve_ml
from pipeline.estimation.normal_equations import _apply_step

#: Draws of the stationarity test (the benchmark runs 1,000), and the issue's bound (sigmas).
STATIONARY_DRAWS = 300
STATIONARY_SIGMA = 1e-3
#: Antithetic pairs of the bias test at N = 500 (the benchmark runs 10,000 trials), the bias bound
#: (sigmas, every axis), the largest standard error of the bias estimate that makes the test
#: meaningful, and the frozen-S bias that must be seen (it is ~0.2 sigma).
BIAS_PAIRS = 150
BIAS_N = 500
BIAS_SIGMA = 0.02
BIAS_SE_MAX = 0.006
FROZEN_BIAS_MIN = 0.15
FROZEN_STEPS = 8
#: A trial alone against the same trial in a batch (mm and rotation entries): rounding.
ROUNDING = 1e-11
#: MLProblem's three evaluations of the terms: numpy's matrix form, the compiled pass as many problems take
#: it (numba's JIT) and as few do (the ahead-of-time build of ``make install``: required here).
FORMS = {"matrix": {"small": True, "aot": False}, "ahead-of-time": {"small": True, "aot": True},
         "jit": {"small": False}}
#: Central-difference steps (mm, rad) and the relative agreement of the gradients.
FD_STEP = (1e-4, 1e-7)
FD_RTOL = 1e-6

CAMERA_POS = DEFAULT_T_BASE_CAMERA[:3, 3]


def camera_covs(p, lateral, depth, camera=CAMERA_POS):
    """(N, 3, 3) camera-like covariances: one-sigma ``depth`` along the ray from ``camera``, ``lateral`` across."""
    u = p - camera
    u = u / np.linalg.norm(u, axis=1)[:, None]
    return lateral**2 * np.eye(3) + (depth**2 - lateral**2) * u[:, :, None] * u[:, None, :]


def draw(rng, C):
    return np.einsum("...ij,...j->...i", np.linalg.cholesky(C), rng.standard_normal(C.shape[:-1]))


def exact_cost(T, pp, pa, Cp, Ca, mask=None, loss="linear", f_scale=DEFAULT_F_SCALE):
    """The cost written out: ``0.5 f^2 sum rho(d^2 / f^2)``, ``d^2 = r^T (Cp + R Ca R^T)^-1 r`` at this R."""
    R = T[:3, :3]
    r = pp - apply_T(T, pa)
    d2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(Cp + R @ Ca @ R.T), r)
    if mask is not None:
        d2 = d2[mask]
    if loss == "linear":
        return 0.5 * d2.sum()
    z = d2 / f_scale**2
    return 0.5 * f_scale**2 * np.where(z <= 1, z, 2 * np.sqrt(z) - 1).sum()


def fd_gradient(T, *args, **kw):
    g = np.zeros(6)
    for k in range(6):
        h = FD_STEP[k // 3]
        d = np.zeros(6)
        d[k] = h
        g[k] = (exact_cost(exp_se3(d) @ T, *args, **kw) - exact_cost(exp_se3(-d) @ T, *args, **kw)) / (2 * h)
    return g


def anisotropic_problem(rng, n, t_scale=100.0):
    """Points seen from both bases with camera-like covariances on both sides (different rays)."""
    axis = rng.normal(size=3)
    T = make_T(exp_so3(axis / np.linalg.norm(axis) * rng.uniform(0.05, 1.0)), rng.normal(size=3) * t_scale)
    x = default_grid(n) if n in (6, 18) else rng.uniform([150, -250, -50], [450, 250, 250], size=(n, 3))
    lat, dep = rng.uniform(0.05, 0.3), rng.uniform(0.5, 3.0)
    Cp = camera_covs(x, lat, dep)
    pa_true = apply_T(invert_T(T), x)
    Ca = camera_covs(pa_true, lat * rng.uniform(0.5, 2), dep * rng.uniform(0.5, 2), camera=CAMERA_POS + [40, -30, 0])
    return T, x + draw(rng, Cp), pa_true + draw(rng, Ca), Cp, Ca


# --------------------------------------------------------------------------- the gradient
@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_gradient_is_the_exact_costs(loss):
    rng = np.random.default_rng(1)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 40)
    T_hat = exp_se3([0.3, -0.2, 0.4, 2e-3, -1e-3, 3e-3]) @ T
    f2 = DEFAULT_F_SCALE**2
    cost, g, H, d2, pd = ml_terms(MLProblem(pp[None], pa[None], Cp[None], Ca[None]), T_hat[None, :3, :3],
                                  T_hat[None, :3, 3], np.ones((40, 1)), loss, f2)
    g_fd = fd_gradient(T_hat, pp, pa, Cp, Ca, loss=loss)
    assert cost[0] == pytest.approx(exact_cost(T_hat, pp, pa, Cp, Ca, loss=loss), rel=1e-12)
    np.testing.assert_allclose(g[0], g_fd, rtol=0, atol=FD_RTOL * np.abs(g_fd).max())
    # the frozen-S gradient differs from it by the dS/dR term, here well beyond the check's resolution
    _, g_frozen, *_ = ml_terms(MLProblem(pp[None], pa[None], Cp[None], Ca[None]), T_hat[None, :3, :3],
                               T_hat[None, :3, 3], np.ones((40, 1)), loss, f2, exact=False)
    assert np.abs(g_frozen[0] - g_fd).max() > 100 * FD_RTOL * np.abs(g_fd).max()


# --------------------------------------------------------------------------- converged means stationary
def _stationarity_sigma(res, pp, pa, Cp, Ca, loss):
    """The Newton step to the stationary point, in sigmas of the reported covariance, from the
    finite-difference gradient of the cost over the estimate's inliers."""
    g = fd_gradient(res.T_planned_actual, pp, pa, Cp, Ca, mask=res.inliers, loss=loss)
    return float(np.sqrt(g @ res.covariance @ g))


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_converged_only_at_the_stationary_point(loss, record_property):
    rng = np.random.default_rng(2026 if loss == "linear" else 2027)
    worst, n_conv = 0.0, 0
    for k in range(STATIONARY_DRAWS):
        n = (6, 18, 50)[k % 3]
        T, pp, pa, Cp, Ca = anisotropic_problem(rng, n)
        res = estimate_weighted(pp, pa, Cp, Ca, loss=loss, outlier_threshold=OUTLIER_THRESHOLD if loss != "linear"
                                else None)
        if not res.converged:
            continue
        n_conv += 1
        worst = max(worst, _stationarity_sigma(res, pp, pa, Cp, Ca, loss))
    record_property("worst_converged_distance_sigma", worst)
    assert n_conv >= 0.99 * STATIONARY_DRAWS
    assert worst < STATIONARY_SIGMA, worst


def test_an_unconverged_stop_says_so():
    rng = np.random.default_rng(3)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 50)
    res = estimate_weighted(pp, pa, Cp, Ca, max_iter=1)
    assert not res.converged and res.iterations == 1
    assert _stationarity_sigma(res, pp, pa, Cp, Ca, "huber") > ML_TOL_SIGMA


# --------------------------------------------------------------------------- unbiased at N = 500
def _bias_sigma(errors, cov):
    """Antithetic pairs' mean error and its standard error, per axis, in sigmas of the mean covariance."""
    e = 0.5 * (errors[0::2] + errors[1::2])
    s = np.sqrt(np.diag(cov))
    return e.mean(axis=0) / s, e.std(axis=0, ddof=1) / np.sqrt(len(e)) / s


def test_exact_ml_is_unbiased_where_frozen_weights_are_not(record_property):
    rng = np.random.default_rng(500)
    T = DEFAULT_T_PLANNED_ACTUAL
    x = rng.uniform([150, -250, -50], [450, 250, 250], size=(BIAS_N, 3))
    Cp = camera_covs(x, 0.05, 3.0)  # a camera's depth noise 60x its lateral noise, on both sides
    pa0 = apply_T(invert_T(T), x)
    Ca = camera_covs(pa0, 0.075, 3.9, camera=CAMERA_POS + [40, -30, 0])
    zp = draw(rng, np.broadcast_to(Cp, (BIAS_PAIRS, BIAS_N, 3, 3)))
    za = draw(rng, np.broadcast_to(Ca, (BIAS_PAIRS, BIAS_N, 3, 3)))
    pp = np.stack([x + zp, x - zp], axis=1).reshape(-1, BIAS_N, 3)  # +z, -z, +z, -z, ...
    pa = np.stack([pa0 + za, pa0 - za], axis=1).reshape(-1, BIAS_N, 3)
    M = len(pp)
    Cps, Cas = np.broadcast_to(Cp, (M, BIAS_N, 3, 3)), np.broadcast_to(Ca, (M, BIAS_N, 3, 3))
    res = get_estimator("weighted-gaussian").estimate_batch(pp, pa, Cps, Cas)
    assert res.ok.all() and res.converged.all()
    err = log_se3(T @ invert_T(res.T_planned_actual))
    cov = res.covariance.mean(axis=0)
    bias, se = _bias_sigma(err, cov)
    # the frozen-S root (the iteratively re-weighted equations without dS/dR) from the same start
    tr = np.trace(Cps, axis1=2, axis2=3) + np.trace(Cas, axis1=2, axis2=3)
    R0, t0, _ = kabsch(pp, pa, 1.0 / tr)
    prob, mask = MLProblem(pp, pa, Cps, Cas), np.ones((BIAS_N, M))
    for _ in range(FROZEN_STEPS):  # plain Gauss-Newton: the frozen equations are no cost's gradient
        _, g, H, *_ = ml_terms(prob, R0, t0, mask, exact=False)
        R0, t0 = _apply_step(R0, t0, -np.linalg.solve(H, g[..., None])[..., 0])
    assert np.sqrt(np.einsum("mi,mij,mj->m", g, np.linalg.inv(H), g)).max() < 1e-6  # at the frozen root
    bias_f, _ = _bias_sigma(log_se3(T @ invert_T(make_T(R0, t0))), cov)
    record_property("bias_sigma_exact", bias.tolist())
    record_property("bias_sigma_frozen", bias_f.tolist())
    assert np.all(se < BIAS_SE_MAX), se  # resolved finely enough to see a bias of BIAS_SIGMA
    assert np.all(np.abs(bias) < BIAS_SIGMA), (bias, se)
    assert np.abs(bias_f).max() > FROZEN_BIAS_MIN, bias_f


# --------------------------------------------------------------------------- one implementation
@pytest.mark.parametrize("name", ["weighted", "weighted-gaussian"])
def test_the_single_estimate_is_the_batch_of_one(name):
    rng = np.random.default_rng(7)
    est = get_estimator(name)
    for n in (6, 18, 50):
        T, pp, pa, Cp, Ca = anisotropic_problem(rng, n)
        pp[2] += [3.0, -2.0, 1.0]  # an outlier for the robust one
        single = est.estimate(pp, pa, Cp, Ca)
        batch = est.estimate_batch(pp[None], pa[None], Cp[None], Ca[None])
        np.testing.assert_array_equal(batch.T_planned_actual[0], single.T_planned_actual)
        np.testing.assert_array_equal(batch.covariance[0], single.covariance)
        assert bool(batch.converged[0]) == single.converged and batch.n_outliers[0] == single.info["n_outliers"]
        np.testing.assert_array_equal(batch.inliers[0], single.inliers)


def test_batches_are_solved_trial_by_trial_whatever_their_company():
    """Blocks and early-converged trials leave the others' arithmetic alone: a trial's estimate is
    the same alone and in a batch."""
    rng = np.random.default_rng(8)
    probs = [anisotropic_problem(rng, 18)[1:] for _ in range(5)]
    pp, pa, Cp, Ca = (np.stack(a) for a in zip(*probs))
    batch = get_estimator("weighted").estimate_batch(pp, pa, Cp, Ca)
    for m in range(5):
        one = get_estimator("weighted").estimate_batch(pp[m:m + 1], pa[m:m + 1], Cp[m:m + 1], Ca[m:m + 1])
        # rounding only (numpy sums one column in another order than many)
        np.testing.assert_allclose(one.T_planned_actual[0], batch.T_planned_actual[m], rtol=0, atol=ROUNDING)


def test_a_bad_step_is_refused_and_damped():
    """A start far off (a 1-radian rotation error): Gauss-Newton's first steps raise the cost, the
    damping grows until they do not, and the solve still ends at the stationary point."""
    rng = np.random.default_rng(9)
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, 18)
    T0 = exp_se3([50.0, -40.0, 30.0, 0.6, -0.5, 0.7]) @ T
    costs = []
    R, t, conv, it, cost, d2, H, ok = solve_ml(MLProblem(pp[None], pa[None], Cp[None], Ca[None]), T0[None, :3, :3],
                                                T0[None, :3, 3], np.ones((18, 1)),
                                                on_iteration=lambda R, t, c: costs.append(float(c[0])))
    assert conv[0] and np.all(np.diff(costs) <= 0)
    ref = estimate_weighted(pp, pa, Cp, Ca, loss="linear", outlier_threshold=None)
    d = log_se3(make_T(R[0], t[0]) @ invert_T(ref.T_planned_actual))
    assert np.sqrt(d @ np.linalg.solve(ref.covariance, d)) < 3 * ML_TOL_SIGMA


def test_a_problem_whose_residual_covariance_is_not_positive_definite_is_flagged_alone():
    """The matrix form's fast path (one factorisation for all) falls back per pair: a non-positive-definite
    S_n, or a NaN, flags its own problem (``pd`` False) and leaves the others' numbers unchanged."""
    rng = np.random.default_rng(12)
    probs = [anisotropic_problem(rng, 18) for _ in range(3)]
    pp, pa, Cp, Ca = (np.stack(a) for a in zip(*[p[1:] for p in probs]))
    T = np.stack([p[0] for p in probs])
    mask = np.ones((18, 3))
    good = [ml_terms(MLProblem(pp[:1], pa[:1], Cp[:1], Ca[:1], **FORMS["matrix"]), T[:1, :3, :3], T[:1, :3, 3],
                     mask[:, :1], "linear")]
    Cp, Ca = Cp.copy(), Ca.copy()
    Cp[1, 4], Ca[1, 4] = -np.eye(3), np.zeros((3, 3))  # S = -I: not positive definite
    Cp[2, 7, 0, 0] = np.nan
    for form in FORMS.values():
        with np.errstate(invalid="ignore"):  # the NaN's own problem
            cost, g, H, d2, pd = ml_terms(MLProblem(pp, pa, Cp, Ca, **form), T[:, :3, :3], T[:, :3, 3], mask,
                                          "linear")
        assert pd.tolist() == [True, False, False]
        np.testing.assert_allclose(cost[0], good[0][0][0], rtol=ROUNDING)
        np.testing.assert_allclose(H[0], good[0][2][0], rtol=ROUNDING, atol=ROUNDING * np.abs(H[0]).max())
        np.testing.assert_allclose(d2[:, 0], good[0][3][:, 0], rtol=ROUNDING)


def test_a_singular_residual_covariance_is_named_as_such():
    """A rank-2 covariance on one side and none on the other: S_0 singular (Cholesky may still pass on a
    rounding-sized pivot); the estimator says the covariances are singular, not that the geometry is."""
    rng = np.random.default_rng(1)
    pa = rng.normal(size=(6, 3)) * 100
    pp = pa + [1.0, 2.0, 3.0] + 0.01 * rng.normal(size=(6, 3))
    Cp, Ca = np.tile(0.01 * np.eye(3), (6, 1, 1)), np.tile(0.01 * np.eye(3), (6, 1, 1))
    v = rng.normal(size=(2, 3))
    Cp[0], Ca[0] = v.T @ v, np.zeros((3, 3))
    with pytest.raises(ValueError, match="singular"):
        estimate_weighted(pp, pa, Cp, Ca, loss="linear", outlier_threshold=None)


@pytest.mark.parametrize("compiled", ["jit", "ahead-of-time"])
def test_a_problem_of_many_points_has_the_same_terms_in_both_layouts(compiled):
    """One problem of 5,000 points: the compiled pass (numba's JIT, as many problems take it, or the
    ahead-of-time build) and the matrix form give the same cost, gradient, matrices and distances (to
    rounding), with and without the matrices, with the Huber loss's Newton curvature and with the sandwich."""
    rng = np.random.default_rng(13)
    n = 5000
    T, pp, pa, Cp, Ca = anisotropic_problem(rng, n)
    mask = np.ones((n, 1))
    mask[::7] = 0.0
    pose = (T[None, :3, :3], T[None, :3, 3])
    for kw in ({"sandwich": True}, {"hessian": False, "sandwich": True}, {}, {"newton": True}):
        f2 = DEFAULT_F_SCALE**2 if "newton" not in kw else 0.2  # (Newton's curvature: pairs beyond the corner)
        planes, matrix = (ml_terms(MLProblem(pp[None], pa[None], Cp[None], Ca[None], **FORMS[form]), *pose, mask,
                                   "huber", f2, **kw) for form in (compiled, "matrix"))
        assert len(planes) == len(matrix)
        for a, b in zip(planes, matrix):
            if b is None:
                assert a is None
            elif b.dtype == bool:
                assert a.tolist() == b.tolist()
            else:
                np.testing.assert_allclose(a, b, rtol=ROUNDING, atol=ROUNDING * np.abs(b).max())


@pytest.mark.parametrize("compiled", ["jit", "ahead-of-time"])
def test_the_two_layouts_give_the_same_numbers(compiled):
    """MLProblem's matrix form and compiled pass (numba's JIT, as many problems take it, or the
    ahead-of-time build few problems take): one cost, gradient, matrix."""
    rng = np.random.default_rng(10)
    probs = [anisotropic_problem(rng, 18) for _ in range(4)]
    pp, pa, Cp, Ca = (np.stack(a) for a in zip(*[p[1:] for p in probs]))
    T = np.stack([exp_se3(rng.normal(size=6) * [0.3, 0.3, 0.3, 1e-3, 1e-3, 1e-3]) @ p[0] for p in probs])
    mask = np.ones((18, 4))
    mask[3, 1] = 0.0
    for loss in ("linear", "huber"):
        out = [ml_terms(MLProblem(pp, pa, Cp, Ca, **FORMS[form]), T[:, :3, :3], T[:, :3, 3], mask, loss,
                        DEFAULT_F_SCALE**2, newton=True, sandwich=False) for form in ("matrix", compiled)]
        for a, b in zip(*out):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())
        cov = [ml_covariance(MLProblem(pp, pa, Cp, Ca, **FORMS[form]), T[:, :3, :3], T[:, :3, 3], mask, loss,
                             DEFAULT_F_SCALE**2) for form in ("matrix", compiled)]
        np.testing.assert_allclose(cov[0], cov[1], rtol=1e-9, atol=1e-12 * np.abs(cov[1]).max())
