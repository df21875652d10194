"""Kalman fusion: agreement with a batch weighted solve, online steps, refusals."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from cameras.transforms import T_from_vec6, apply_T, invert_T, log_se3, vec6_from_T
from pipeline.estimation.fusion import KalmanFusion, Measurement, kalman_fuse, so3_left_jacobian
from pipeline.defaults import DEFAULT_T_PLANNED_ACTUAL, default_grid

#: The filter's final estimate may differ from the batch one by this many sigma.
BATCH_AGREEMENT_SIGMA = 0.1
#: Noiseless data: recovered to this, mm / rad.
EXACT_TOL = 1e-7
#: Finite-difference check of the left Jacobian.
FD_TOL = 1e-6

CAM_COV = np.diag([0.3, 0.3, 3.0]) ** 2
ENC_COV = np.diag([0.1, 0.15, 0.08]) ** 2


def _measurements(T, rng, noisy=True, n=18):
    g = default_grid(n)
    pa = apply_T(invert_T(T), g)
    out = []
    for i in range(n):
        for sensor, cov in (("camera", CAM_COV), ("encoders", ENC_COV)):
            e1 = rng.multivariate_normal(np.zeros(3), cov) if noisy else 0.0
            e2 = rng.multivariate_normal(np.zeros(3), cov) if noisy else 0.0
            out.append(Measurement(g[i] + e1, pa[i] + e2, cov, cov, sensor, i, frame=n + i))
    return out


def _batch(ms, T0):
    def resid(x):
        T = T_from_vec6(x)
        R = T[:3, :3]
        r = []
        for m in ms:
            S = m.cov_planned + R @ m.cov_actual @ R.T
            L = np.linalg.cholesky(np.linalg.inv(S))
            r.append(L.T @ (m.p_planned - apply_T(T, m.p_actual)))
        return np.concatenate(r)

    sol = least_squares(resid, vec6_from_T(T0), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return T_from_vec6(sol.x)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_final_estimate_agrees_with_batch(seed):
    rng = np.random.default_rng(seed)
    T = DEFAULT_T_PLANNED_ACTUAL
    ms = _measurements(T, rng)
    res = kalman_fuse(ms)
    Tb = _batch(ms, T)
    d = log_se3(res.T_planned_actual @ invert_T(Tb))
    std = np.sqrt(np.diag(res.covariance))
    assert np.all(np.abs(d) / std < BATCH_AGREEMENT_SIGMA), d / std


def test_noiseless_recovers_exactly_for_large_rotation():
    rng = np.random.default_rng(5)
    for x in ([-10, -60, 0, np.pi / 9, 0, 0], [30, 5, -20, 2.5, 0.3, -0.2], [0, 0, 0, np.pi - 1e-3, 0, 0]):
        T = T_from_vec6(np.array(x, float))
        res = kalman_fuse(_measurements(T, rng, noisy=False))
        d = log_se3(res.T_planned_actual @ invert_T(T))
        assert np.all(np.abs(d) < EXACT_TOL), (x, d)


def test_online_steps_and_observability():
    rng = np.random.default_rng(3)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng)
    kf = KalmanFusion()
    steps = [kf.update(m) for m in ms]
    assert len(steps) == len(ms)
    # two measurements of one point cannot give a rotation
    assert not steps[0].observable and not steps[1].observable
    assert steps[0].covariance is None
    assert steps[-1].observable and steps[-1].covariance is not None
    first = next(i for i, s in enumerate(steps) if s.observable)
    assert first >= 3
    # the uncertainty shrinks as data comes in
    traces = [np.trace(s.covariance) for s in steps[first:]]
    assert traces[-1] < traces[0]
    assert all(b <= a * (1 + 1e-9) for a, b in zip(traces, traces[1:]))
    # NIS is a chi-square with 3 dof: its mean is ~3
    nis = np.array([s.nis for s in steps if s.nis is not None])
    assert 1.5 < nis.mean() < 5.0
    assert steps[-1].to_json()["observable"] is True


def test_fused_beats_each_sensor_alone():
    # two sensors of comparable accuracy, so that fusion gains measurably
    global CAM_COV, ENC_COV
    saved = CAM_COV, ENC_COV
    CAM_COV, ENC_COV = np.diag([0.2, 0.2, 1.0]) ** 2, np.diag([0.3, 0.35, 0.25]) ** 2
    errs = {"camera": [], "encoders": [], "fused": []}
    for seed in range(30):
        rng = np.random.default_rng(100 + seed)
        T = DEFAULT_T_PLANNED_ACTUAL
        ms = _measurements(T, rng)
        for key, sub in (("camera", [m for m in ms if m.sensor == "camera"]),
                         ("encoders", [m for m in ms if m.sensor == "encoders"]), ("fused", ms)):
            res = kalman_fuse(sub)
            errs[key].append(np.linalg.norm(res.T_planned_actual[:3, 3] - T[:3, 3]))
    CAM_COV, ENC_COV = saved
    rms = {k: np.sqrt(np.mean(np.square(v))) for k, v in errs.items()}
    assert rms["fused"] < min(rms["encoders"], rms["camera"]), rms


def test_not_observable_refused():
    rng = np.random.default_rng(0)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng)
    with pytest.raises(ValueError, match="not observable"):
        kalman_fuse(ms[:2])  # one grid point, two sensors


def test_collinear_points_refused():
    T = DEFAULT_T_PLANNED_ACTUAL
    g = np.array([[200.0, 0, 100], [250, 0, 100], [300, 0, 100], [350, 0, 100]])
    pa = apply_T(invert_T(T), g)
    ms = [Measurement(g[i], pa[i], ENC_COV, ENC_COV, "encoders", i) for i in range(4)]
    with pytest.raises(ValueError, match="not observable"):
        kalman_fuse(ms)


def test_nan_measurement_refused():
    m = Measurement(np.array([np.nan, 0, 0]), np.zeros(3), ENC_COV, ENC_COV, "camera", 7)
    with pytest.raises(ValueError, match="point 7"):
        KalmanFusion().update(m)


def test_left_jacobian_finite_difference():
    from cameras.transforms import exp_so3, log_so3

    rng = np.random.default_rng(9)
    for w in (np.zeros(3), np.array([1e-8, 0, 0]), rng.normal(size=3), np.array([0, 0, np.pi - 1e-3])):
        Jl = so3_left_jacobian(w)
        h = 1e-6
        for k in range(3):
            dw = np.zeros(3)
            dw[k] = h
            num = log_so3(exp_so3(w + dw) @ exp_so3(w).T) / h
            assert np.allclose(num, Jl[:, k], atol=FD_TOL * 10), (w, k)


def test_gross_outlier_is_gated():
    rng = np.random.default_rng(4)
    T = DEFAULT_T_PLANNED_ACTUAL
    ms = _measurements(T, rng)
    clean = kalman_fuse(ms)
    bad = list(ms)
    k = len(bad) - 5
    m = bad[k]
    bad[k] = Measurement(m.p_planned + [15.0, 0, 0], m.p_actual, m.cov_planned, m.cov_actual, m.sensor, m.point)
    res = kalman_fuse(bad)
    assert res.steps[k].gated and sum(s.gated for s in res.steps) == 1
    d = log_se3(res.T_planned_actual @ invert_T(clean.T_planned_actual))
    assert np.all(np.abs(d) / np.sqrt(np.diag(res.covariance)) < 1.0)
    # without the gate it pulls the estimate away
    ungated = kalman_fuse(bad, gate=np.inf)
    assert not any(s.gated for s in ungated.steps)
    d2 = log_se3(ungated.T_planned_actual @ invert_T(clean.T_planned_actual))
    assert np.abs(d2[:3]).max() > np.abs(d[:3]).max()


def test_early_outlier_found_by_the_final_recheck():
    """An outlier among the first measurements (before the gate can judge it) is found at the end."""
    rng = np.random.default_rng(8)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng)
    clean = kalman_fuse(ms)
    bad = list(ms)
    m = bad[2]
    bad[2] = Measurement(m.p_planned + [0.0, 25.0, 0.0], m.p_actual, m.cov_planned, m.cov_actual, m.sensor, m.point)
    res = kalman_fuse(bad)
    gated = [k for k, s in enumerate(res.steps) if s.gated]
    assert gated == [2]
    d = log_se3(res.T_planned_actual @ invert_T(clean.T_planned_actual))
    assert np.all(np.abs(d) / np.sqrt(np.diag(res.covariance)) < 1.0)
    single_pass = kalman_fuse(bad, recheck=False)
    assert not single_pass.steps[2].gated


# --------------------------------------------------------------------------- compact records
#: A step stored by column holds at most this many bytes (tracemalloc, numbers and flags; the measurement
#: is referenced), and the FilterStep objects at least this many times more.
MAX_STEP_BYTES = 600
STEP_OBJECT_FACTOR = 1.5
#: A measurement viewing a shared table holds at most this many bytes (its slots and ints).
MAX_MEASUREMENT_BYTES = 260
MEASUREMENT_OBJECT_FACTOR = 2.0


def _traced_bytes_each(n, *makers):
    """The bytes an item (tracemalloc) of what each of ``makers`` builds (all kept to the end), and the builds."""
    import tracemalloc

    sizes, out = [], []
    tracemalloc.start()
    try:
        for make in makers:
            a0 = tracemalloc.get_traced_memory()[0]
            out.append(make())
            sizes.append((tracemalloc.get_traced_memory()[0] - a0) / n)
    finally:
        tracemalloc.stop()
    return sizes, out


def _same_step(a, b):
    ma, mb = a.measurement, b.measurement
    assert (ma.sensor, ma.point, ma.frame) == (mb.sensor, mb.point, mb.frame)
    for name in ("p_planned", "p_actual", "cov_planned", "cov_actual"):
        np.testing.assert_array_equal(getattr(ma, name), getattr(mb, name))
    np.testing.assert_array_equal(a.T_planned_actual, b.T_planned_actual)
    assert (a.covariance is None) == (b.covariance is None)
    if a.covariance is not None:
        np.testing.assert_array_equal(a.covariance, b.covariance)
    np.testing.assert_array_equal(a.innovation_mm, b.innovation_mm)
    assert a.nis == b.nis and type(a.nis) is type(b.nis)
    assert (a.iterations, a.observable, a.gated) == (b.iterations, b.observable, b.gated)
    assert type(a.iterations) is int and type(a.observable) is bool and type(a.gated) is bool


def test_measurement_round_trip_and_immutable():
    import pickle

    rng = np.random.default_rng(3)
    pp, pa = rng.normal(size=3), rng.normal(size=3)
    m = Measurement(list(pp), pa, CAM_COV, ENC_COV, "camera", np.int64(7), frame=12)
    np.testing.assert_array_equal(m.p_planned, pp)
    np.testing.assert_array_equal(m.p_actual, pa)
    np.testing.assert_array_equal(m.cov_planned, CAM_COV)
    np.testing.assert_array_equal(m.cov_actual, ENC_COV)
    assert m.cov_planned.shape == (3, 3) and (m.sensor, m.point, m.frame) == ("camera", 7, 12)
    assert type(m.point) is int and type(m.frame) is int
    with pytest.raises(AttributeError, match="immutable"):
        m.point = 3
    with pytest.raises(ValueError):  # a view of the read-only row
        m.p_planned[0] = 1.0
    back = pickle.loads(pickle.dumps(m))
    for name in ("p_planned", "p_actual", "cov_planned", "cov_actual"):
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name))
    assert (back.sensor, back.point, back.frame) == (m.sensor, m.point, m.frame)
    assert "point=7" in repr(m)
    with pytest.raises(ValueError, match="cov_actual must have shape"):
        Measurement(pp, pa, CAM_COV, np.eye(2), "camera", 0)


def test_measurements_share_their_table():
    """Measurements of one table share its arrays, which are the given float64 arrays themselves (a
    sensor's pairs are not copied again), seen read-only; stack_measurements gathers them back in order."""
    from pipeline.estimation.fusion import measurement_arrays, stack_measurements

    n = 2000
    rng = np.random.default_rng(4)
    pp, pa = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    cp, ca = np.broadcast_to(CAM_COV, (n, 3, 3)).copy(), np.broadcast_to(ENC_COV, (n, 3, 3)).copy()
    table = measurement_arrays(pp, pa, cp, ca)
    assert all(np.shares_memory(t, a) and not t.flags.writeable for t, a in zip(table, (pp, pa, cp, ca)))
    assert pp.flags.writeable  # the caller's arrays are left as they were
    (per_shared, per_own), (shared, own) = _traced_bytes_each(
        n, lambda: [Measurement.from_arrays(table, k, "camera", 1000 + k, 3000 + k) for k in range(n)],
        lambda: [Measurement(pp[k], pa[k], cp[k], ca[k], "camera", 1000 + k, 3000 + k) for k in range(n)])
    assert per_shared <= MAX_MEASUREMENT_BYTES, per_shared
    assert per_own >= MEASUREMENT_OBJECT_FACTOR * per_shared, (per_own, per_shared)
    for k in (0, n // 2, n - 1):
        np.testing.assert_array_equal(shared[k].p_actual, pa[k])
        np.testing.assert_array_equal(shared[k].cov_planned, own[k].cov_planned)
        assert shared[k].p_planned.base is not None  # a view, not a copy
    with pytest.raises(ValueError):
        shared[5].cov_actual[0, 0] = 1.0
    # gathered by table, in the order given, across tables
    other = measurement_arrays(pa[:10], pp[:10], ca[:10], cp[:10])
    mixed = [shared[7], Measurement.from_arrays(other, 3, "encoders", 0), own[2], shared[0]]
    got = stack_measurements(mixed)
    want = [np.stack([getattr(m, f) for m in mixed]) for f in ("p_planned", "p_actual", "cov_planned", "cov_actual")]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    np.testing.assert_array_equal(got[0][1], pa[3])
    with pytest.raises(ValueError, match="p_actual must have shape"):
        measurement_arrays(pp, pa[:5], cp, ca)


def test_filter_steps_round_trip_slices_and_pickle():
    import pickle

    from pipeline.estimation.fusion import FilterSteps, FusionResult

    rng = np.random.default_rng(5)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng)
    kf = KalmanFusion(gate=np.inf)
    made = [kf.update(m) for m in ms[:-1]] + [kf.refuse(ms[-1])]
    assert made[0].covariance is None and made[0].nis is None and made[-1].gated
    steps = kf.steps
    assert isinstance(steps, FilterSteps) and len(steps) == len(made)
    for a, b in zip(made, steps):
        _same_step(a, b)
    _same_step(steps[-1], made[-1])
    _same_step(steps[-len(made)], made[0])
    part = steps[2:7:2]
    assert isinstance(part, tuple) and len(part) == 3
    _same_step(part[1], made[4])
    with pytest.raises(IndexError):
        steps[len(made)]
    np.testing.assert_array_equal(steps.gated, [s.gated for s in made])
    np.testing.assert_array_equal(steps.iterations, [s.iterations for s in made])
    assert steps.measurements == tuple(ms)
    res = kf.result()
    n = len(res.steps)
    kf.update(ms[0])  # the result's steps do not move with the filter, nor the filter's with the result
    assert len(res.steps) == n and len(kf.steps) == n + 1
    _same_step(res.steps[-1], made[-1])
    back = pickle.loads(pickle.dumps(res))
    assert len(back.steps) == n
    np.testing.assert_array_equal(back.steps[-1].T_planned_actual, made[-1].T_planned_actual)
    after = kf.steps[n]
    res.steps.append(made[0])
    _same_step(kf.steps[n], after)
    _same_step(res.steps[n], made[0])
    # a FusionResult given a list stores it by column
    listed = FusionResult(res.T_planned_actual, res.covariance, steps=made)
    assert isinstance(listed.steps, FilterSteps) and len(listed.steps) == len(made)
    _same_step(listed.steps[3], made[3])
    assert "gated" in repr(steps)


def test_filter_steps_memory_by_column():
    from pipeline.estimation.fusion import FilterSteps

    rng = np.random.default_rng(6)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng)
    kf = KalmanFusion(gate=np.inf)
    for m in ms:
        kf.update(m)
    one = kf.steps[-1]
    n = 4000
    def columns():
        cols = FilterSteps()
        for _ in range(n):
            cols.append(one)
        return cols

    (per_col, per_obj), (cols, objs) = _traced_bytes_each(
        n, columns, lambda: [type(one)(one.measurement, one.T_planned_actual.copy(), one.covariance.copy(),
                                       one.innovation_mm.copy(), float(one.nis), int(one.iterations), True)
                             for _ in range(n)])
    assert per_col <= MAX_STEP_BYTES, per_col
    assert per_obj >= STEP_OBJECT_FACTOR * per_col, (per_obj, per_col)
    assert len(objs) == len(cols)


def test_filter_steps_empty_and_across_blocks():
    import pickle

    from pipeline.estimation.fusion import STEP_BLOCK, FilterSteps

    empty = FilterSteps()
    assert len(empty) == 0 and empty.gated.shape == (0,) and empty.iterations.dtype == np.int64
    assert empty[:] == () and list(empty) == []
    with pytest.raises(IndexError):
        empty[0]
    rng = np.random.default_rng(8)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng)
    kf = KalmanFusion(gate=np.inf)
    made = [kf.update(m) for m in ms]
    n = 2 * STEP_BLOCK + 3  # three blocks, the last partly written
    many = [made[k % len(made)] for k in range(n)]
    cols = FilterSteps(many)
    assert len(cols) == n
    for k in (0, STEP_BLOCK - 1, STEP_BLOCK, 2 * STEP_BLOCK, n - 1):
        _same_step(cols[k], many[k])
    np.testing.assert_array_equal(cols.iterations, [s.iterations for s in many])
    back = pickle.loads(pickle.dumps(cols))
    back.append(many[0])  # a restored sequence still grows
    assert len(back) == n + 1
    _same_step(back[n - 1], many[n - 1])
    _same_step(back[n], many[0])


def test_held_measurements_numbers_follow_the_held_list():
    """The filter re-weights its held measurements from arrays it grows as they arrive: after every
    update they are the held measurements' numbers, in order (past the arrays' first doubling), and the
    estimate is that of the same measurements re-weighted from the objects."""
    from pipeline.estimation.fusion import stack_measurements

    rng = np.random.default_rng(21)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng, n=30)
    kf = KalmanFusion(gate=np.inf)
    longest = 0
    for m in ms:
        kf.update(m)
        n = len(kf._pending)
        longest = max(longest, n)
        if n:
            for held, want in zip(kf._held, stack_measurements(kf._pending)):
                np.testing.assert_array_equal(held[:n], want)
    assert longest > 16, longest  # the arrays grew at least once
    A, b, c = kf._frozen[0].copy(), kf._frozen[1].copy(), kf._frozen[2]
    kf.A, kf.b, kf.c = A.copy(), b.copy(), c
    kf._add_many(kf._pending, kf.T[:3, :3])
    A_objects, b_objects = kf.A.copy(), kf.b.copy()
    kf.A, kf.b, kf.c = A.copy(), b.copy(), c
    kf._add_held(kf.T[:3, :3])
    np.testing.assert_array_equal(kf.A, A_objects)
    np.testing.assert_array_equal(kf.b, b_objects)


def test_the_kalman_estimator_keeps_its_own_copy_of_the_numbers():
    """The kalman estimator's result holds its measurements (``info["fusion"]``): changing the arrays
    it was given, after the call, does not change them."""
    from pipeline.estimation.estimators import get_estimator

    rng = np.random.default_rng(22)
    ms = _measurements(DEFAULT_T_PLANNED_ACTUAL, rng, n=8)
    pp = np.array([m.p_planned for m in ms])
    pa = np.array([m.p_actual for m in ms])
    cp = np.array([m.cov_planned for m in ms])
    ca = np.array([m.cov_actual for m in ms])
    res = get_estimator("kalman").estimate(pp, pa, cp, ca)
    first = res.info["fusion"].steps.measurements[0]
    want = first.p_planned.copy(), first.cov_actual.copy()
    pp[:] = 0.0
    ca[:] = 0.0
    np.testing.assert_array_equal(first.p_planned, want[0])
    np.testing.assert_array_equal(first.cov_actual, want[1])
