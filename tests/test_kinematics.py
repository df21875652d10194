"""Tests of pipeline.robot.kinematics: DH forward kinematics, Jacobians, IK, manifest I/O."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from cameras.transforms import euler_zyx_to_R, invert_T, log_so3, make_T
from pipeline.robot.kinematics import (
    DHRobot,
    DHRow,
    IKError,
    dh_transform,
    fk,
    fk_batch,
    fk_points,
    frames,
    frames_batch,
    ik,
    ik_position,
    jacobian,
    jacobian_batch,
    position_jacobian,
    position_jacobian_batch,
    reach_mm,
    wrap_angles,
    zebra_zero_like,
)
from pipeline.defaults import DEFAULT_R_PLANNED_TOOL, DEFAULT_T_PLANNED_ACTUAL, default_grid

#: Exact-arithmetic comparisons (FK by hand, batched vs loop), mm or unitless.
EXACT_TOL = 1e-9
#: Central-difference step (rad) and tolerance of Jacobian checks (mm/rad, rad/rad).
FD_STEP = 1e-6
FD_TOL = 1e-6
#: IK acceptance, as asked of the solver.
IK_TOL_MM = 1e-6
IK_TOL_RAD = 1e-8
#: Monte-Carlo check of J Sigma J^T: encoder one-sigma (rad), draws, relative tolerance.
JOINT_STD = 0.0005
MC_DRAWS = 20000
MC_REL_TOL = 0.05
#: A point well outside the arm's reach, mm.
FAR_POINT = np.array([2000.0, 0.0, 0.0])

N = 6


@pytest.fixture(scope="module")
def robot() -> DHRobot:
    return zebra_zero_like()


@pytest.fixture(scope="module")
def random_q() -> np.ndarray:
    return np.random.default_rng(1234).uniform(-np.pi, np.pi, size=(8, N))


def rot_err(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle between two rotations, accurate near zero (unlike arccos of the trace)."""
    return float(np.linalg.norm(log_so3(R_a @ R_b.T)))


# --------------------------------------------------------------------------- FK
def test_dh_transform_matches_definition():
    row = DHRow(a=12.0, alpha=0.7, d=-5.0, offset=0.3)
    q = -1.1
    th = q + row.offset

    def Rz(t):
        return make_T([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]], [0, 0, 0])

    def Rx(t):
        return make_T([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]], [0, 0, 0])

    expected = Rz(th) @ make_T(np.eye(3), [0, 0, row.d]) @ make_T(np.eye(3), [row.a, 0, 0]) @ Rx(row.alpha)
    np.testing.assert_allclose(dh_transform(row, q), expected, atol=EXACT_TOL)


def test_fk_zero_pose_by_hand(robot):
    # q = 0: upper arm (279.4) and forearm (228.6) stretched along base x, the
    # wrist centre at x = 508, the flange 60 mm further along x; flange axes:
    # x = base z, y = -base y, z = base x (worked through the DH rows by hand).
    expected = np.array(
        [[0.0, 0.0, 1.0, 568.0], [0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    )
    np.testing.assert_allclose(fk(robot, np.zeros(N)), expected, atol=EXACT_TOL)
    assert reach_mm(robot) == pytest.approx(568.0)


def test_fk_elbow_and_base_rotation_by_hand(robot):
    # q1 = pi/2 swings the stretched arm to base +y; q3 = +pi/2 (theta_3 = pi)
    # folds the forearm, and the straight wrist with it, to point up from the elbow.
    q = np.array([np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(fk(robot, q)[:3, 3], [0.0, 568.0, 0.0], atol=EXACT_TOL)
    q = np.array([0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0])
    T = fk(robot, q)
    np.testing.assert_allclose(T[:3, 3], [279.4, 0.0, 228.6 + 60.0], atol=EXACT_TOL)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, 1.0], atol=EXACT_TOL)  # tool z up


def test_fk_uses_base_and_tool_transforms(robot, random_q):
    T_bl = make_T(euler_zyx_to_R([0.3, -0.2, 0.1]), [10.0, -20.0, 30.0])
    T_ft = make_T(euler_zyx_to_R([-0.5, 0.4, 0.2]), [1.0, 2.0, 25.0])
    r2 = DHRobot("mounted", robot.rows, T_base_link0=T_bl, T_flange_tool=T_ft)
    for q in random_q:
        np.testing.assert_allclose(fk(r2, q), T_bl @ fk(robot, q) @ T_ft, atol=EXACT_TOL)


def test_frames_chain(robot, random_q):
    q = random_q[0]
    F = frames(robot, q)
    assert F.shape == (N + 2, 4, 4)
    np.testing.assert_allclose(F[0], robot.T_base_link0, atol=EXACT_TOL)
    for i, row in enumerate(robot.rows):
        np.testing.assert_allclose(F[i + 1], F[i] @ dh_transform(row, q[i]), atol=EXACT_TOL)
    np.testing.assert_allclose(F[-1], fk(robot, q), atol=EXACT_TOL)


def test_batched_equals_loop(robot, random_q):
    T = fk_batch(robot, random_q)
    J = jacobian_batch(robot, random_q)
    Jp = position_jacobian_batch(robot, random_q)
    F = frames_batch(robot, random_q)
    P = fk_points(robot, random_q)
    assert T.shape == (len(random_q), 4, 4) and J.shape == (len(random_q), 6, N)
    assert Jp.shape == (len(random_q), 3, N) and P.shape == (len(random_q), 3)
    for k, q in enumerate(random_q):
        np.testing.assert_allclose(T[k], fk(robot, q), atol=EXACT_TOL)
        np.testing.assert_allclose(F[k], frames(robot, q), atol=EXACT_TOL)
        np.testing.assert_allclose(J[k], jacobian(robot, q), atol=EXACT_TOL)
        np.testing.assert_allclose(Jp[k], position_jacobian(robot, q), atol=EXACT_TOL)
        np.testing.assert_allclose(P[k], fk(robot, q)[:3, 3], atol=EXACT_TOL)
    np.testing.assert_allclose(fk_points(robot, random_q[0]), P[0], atol=EXACT_TOL)


def test_fk_rejects_wrong_shape(robot):
    with pytest.raises(ValueError, match="shape"):
        fk(robot, np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        fk_batch(robot, np.zeros((3, 7)))


# --------------------------------------------------------------------- Jacobian
def test_jacobian_matches_finite_differences(robot, random_q):
    T_bl = make_T(euler_zyx_to_R([0.3, -0.2, 0.1]), [10.0, -20.0, 30.0])
    T_ft = make_T(euler_zyx_to_R([-0.5, 0.4, 0.2]), [1.0, 2.0, 25.0])
    mounted = DHRobot("mounted", robot.rows, T_base_link0=T_bl, T_flange_tool=T_ft)
    for r in (robot, mounted):
        for q in random_q:
            J = jacobian(r, q)
            for i in range(N):
                dq = np.zeros(N)
                dq[i] = FD_STEP
                Tp, Tm = fk(r, q + dq), fk(r, q - dq)
                v_fd = (Tp[:3, 3] - Tm[:3, 3]) / (2 * FD_STEP)
                # spatial angular velocity: log(R(q+h) R(q-h)^T) / 2h
                w_fd = log_so3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * FD_STEP)
                np.testing.assert_allclose(J[:3, i], v_fd, atol=FD_TOL * max(1.0, np.abs(v_fd).max()))
                np.testing.assert_allclose(J[3:, i], w_fd, atol=FD_TOL)


def test_position_jacobian_propagates_covariance(robot):
    # J Sigma_q J^T against the sample covariance of fk_points under encoder
    # noise (the dataset example's joint_std), on a Monte-Carlo batch.
    q = np.array([0.2, -0.6, 1.9, 0.3, -0.4, 0.5])
    rng = np.random.default_rng(5)
    Q = q + rng.normal(0.0, JOINT_STD, size=(MC_DRAWS, N))
    C_mc = np.cov(fk_points(robot, Q).T)
    Jp = position_jacobian_batch(robot, q[None])[0]
    C_lin = Jp @ (JOINT_STD**2 * np.eye(N)) @ Jp.T
    np.testing.assert_allclose(C_mc, C_lin, atol=MC_REL_TOL * np.abs(C_lin).max())


# --------------------------------------------------------------------------- IK
def _targets(base: str) -> list[np.ndarray]:
    out = []
    for p in default_grid():
        T_planned_tool = make_T(DEFAULT_R_PLANNED_TOOL, p)
        if base == "planned":
            out.append(T_planned_tool)
        else:
            out.append(invert_T(DEFAULT_T_PLANNED_ACTUAL) @ T_planned_tool)
    return out


@pytest.mark.parametrize("base", ["planned", "actual"])
def test_ik_reaches_every_default_grid_point(robot, base):
    failures = []
    for k, T_target in enumerate(_targets(base)):
        try:
            res = ik(robot, T_target)
        except IKError as e:  # collect them all for a useful message
            failures.append(f"point {k} {T_target[:3, 3].tolist()}: {e}")
            continue
        T = fk(robot, res.q)
        pe = np.linalg.norm(T[:3, 3] - T_target[:3, 3])
        re = rot_err(T[:3, :3], T_target[:3, :3])
        if not (res.converged and pe <= IK_TOL_MM and re <= IK_TOL_RAD):
            failures.append(f"point {k}: {pe:.3g} mm, {re:.3g} rad")
        assert np.all(res.q > -np.pi) and np.all(res.q <= np.pi)
        assert res.position_error_mm == pytest.approx(pe, abs=1e-12)
    assert not failures, f"{base} base:\n" + "\n".join(failures)


def test_ik_prefers_solution_near_q0_and_is_deterministic(robot, random_q):
    q_true = np.array([0.3, 0.9, -1.8, 0.4, 1.1, -0.6])
    T_target = fk(robot, q_true)
    res = ik(robot, T_target, q0=q_true + 0.05)
    np.testing.assert_allclose(res.q, q_true, atol=1e-7)
    a = ik(robot, T_target)
    b = ik(robot, T_target)
    np.testing.assert_array_equal(a.q, b.q)


def test_ik_restarts_when_the_first_start_cannot_move(robot):
    # At q = 0 the arm is stretched along +x: every joint moves the tool
    # perpendicular to x, so for a point straight behind the base the gradient
    # J^T r is exactly zero and the first start cannot move; only restarts can
    # reach it.
    p = np.array([-300.0, 0.0, 0.0])
    assert np.allclose(position_jacobian(robot, np.zeros(N)).T @ (p - fk_points(robot, np.zeros(N))), 0.0)
    res = ik_position(robot, p, np.zeros(N), rng=np.random.default_rng(7))
    assert res.converged
    assert np.linalg.norm(fk_points(robot, res.q) - p) <= IK_TOL_MM
    # and with an orientation, from the same start
    res = ik(robot, make_T(DEFAULT_R_PLANNED_TOOL, p), q0=np.zeros(N))
    T = fk(robot, res.q)
    assert np.linalg.norm(T[:3, 3] - p) <= IK_TOL_MM
    assert rot_err(T[:3, :3], DEFAULT_R_PLANNED_TOOL) <= IK_TOL_RAD


def test_ik_wraps_angles(robot):
    q_true = np.array([3.0, 0.9, -1.8, 0.4, 1.1, -3.0])
    res = ik(robot, fk(robot, q_true), q0=q_true + np.array([2 * np.pi, 0, 0, 0, 0, -2 * np.pi]))
    assert np.all(res.q > -np.pi) and np.all(res.q <= np.pi)
    np.testing.assert_allclose(wrap_angles(res.q - q_true), 0.0, atol=1e-7)
    assert wrap_angles(np.pi) == pytest.approx(np.pi) and wrap_angles(-np.pi) == pytest.approx(np.pi)


def test_ik_raises_on_unreachable_point(robot):
    T_far = make_T(DEFAULT_R_PLANNED_TOOL, FAR_POINT)
    with pytest.raises(IKError, match=r"mm") as info:
        ik(robot, T_far)
    # the closest the arm gets is its full reach, 2000 - 568 mm
    assert info.value.result.position_error_mm > 2000.0 - reach_mm(robot) - 1.0
    assert not info.value.result.converged
    with pytest.raises(IKError):
        ik_position(robot, FAR_POINT, None)


def test_ik_position_only_and_with_orientation(robot):
    p = default_grid()[4]
    res = ik_position(robot, p, q0=np.array([0.0, 0.8, -1.6, 0.0, 0.8, 0.0]))
    np.testing.assert_allclose(fk(robot, res.q)[:3, 3], p, atol=IK_TOL_MM)
    res = ik_position(robot, p, None, R_base_tool=DEFAULT_R_PLANNED_TOOL)
    T = fk(robot, res.q)
    np.testing.assert_allclose(T[:3, 3], p, atol=IK_TOL_MM)
    assert rot_err(T[:3, :3], DEFAULT_R_PLANNED_TOOL) <= IK_TOL_RAD


def test_ik_respects_joint_limits(robot):
    # Unlimited, the IK bends the elbow (q3 > 0) on the lower grid layer; a
    # limit q3 <= 0 must make it find the other elbow branch instead.
    lower_layer = _targets("planned")[:9]
    assert any(ik(robot, T).q[2] > 0 for T in lower_layer)
    lim = np.tile([-np.pi, np.pi], (N, 1))
    lim[2] = [-np.pi, 0.0]
    r = DHRobot("limited", robot.rows, joint_limits=lim)
    for T_target in lower_layer:
        res = ik(r, T_target)
        assert lim[2, 0] <= res.q[2] <= lim[2, 1]
        T = fk(r, res.q)
        assert np.linalg.norm(T[:3, 3] - T_target[:3, 3]) <= IK_TOL_MM
        assert rot_err(T[:3, :3], T_target[:3, :3]) <= IK_TOL_RAD


# --------------------------------------------------------------------- manifest
def test_manifest_round_trip(robot):
    m = robot.to_manifest()
    json.dumps(m)  # JSON-serialisable
    assert m["name"] == "zebra-zero-like" and len(m["dh"]) == N
    assert DHRobot.from_manifest(json.loads(json.dumps(m))) == robot
    lim = np.tile([-2.0, 2.0], (N, 1))
    r2 = DHRobot("x", robot.rows, T_base_link0=make_T(np.eye(3), [1, 2, 3]), joint_limits=lim)
    assert DHRobot.from_manifest(r2.to_manifest()) == r2
    assert DHRobot.from_manifest(r2.to_manifest()) != robot


def test_from_manifest_dataset_example(robot):
    # the dataset format's example, with its 7-digit angles
    h = 1.5707963
    m = {
        "name": "zebra-zero-like",
        "T_base_link0": np.eye(4).tolist(),
        "dh": [
            {"a": 0.0, "alpha": h, "d": 0.0, "offset": 0.0},
            {"a": 279.4, "alpha": 0.0, "d": 0.0, "offset": 0.0},
            {"a": 0.0, "alpha": h, "d": 0.0, "offset": h},
            {"a": 0.0, "alpha": -h, "d": 228.6, "offset": 0.0},
            {"a": 0.0, "alpha": h, "d": 0.0, "offset": 0.0},
            {"a": 0.0, "alpha": 0.0, "d": 60.0, "offset": 0.0},
        ],
        "T_flange_tool": np.eye(4).tolist(),
    }
    r = DHRobot.from_manifest(m)
    q = np.array([0.2, 0.5, -1.0, 0.3, 0.7, -0.4])
    np.testing.assert_allclose(fk(r, q)[:3, 3], fk(robot, q)[:3, 3], atol=1e-3)
    # optional transforms default to identity, offset to 0
    m2 = {"dh": [{"a": 1.0, "alpha": 0.0, "d": 2.0}]}
    r2 = DHRobot.from_manifest(m2)
    np.testing.assert_array_equal(r2.T_base_link0, np.eye(4))
    assert r2.rows[0].offset == 0.0


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda m: m["dh"][2].pop("alpha"), r"robot\.dh\[2\]\.alpha"),
        (lambda m: m["dh"][1].__setitem__("a", "long"), r"robot\.dh\[1\]\.a"),
        (lambda m: m["dh"][0].__setitem__("d", float("nan")), r"robot\.dh\[0\]\.d"),
        (lambda m: m["dh"][3].__setitem__("alfa", 0.0), r"robot\.dh\[3\].*alfa"),
        (lambda m: m["dh"].__setitem__(4, [0, 0, 0, 0]), r"robot\.dh\[4\]"),
        (lambda m: m.pop("dh"), r"robot\.dh"),
        (lambda m: m.__setitem__("T_flange_tool", np.diag([1.0, 1, -1, 1]).tolist()), r"robot\.T_flange_tool"),
    ],
)
def test_from_manifest_refuses_malformed(robot, mutate, field):
    m = copy.deepcopy(robot.to_manifest())
    mutate(m)
    with pytest.raises(ValueError, match=field):
        DHRobot.from_manifest(m)


def test_robot_is_immutable(robot):
    with pytest.raises(Exception):
        robot.name = "other"  # type: ignore[misc]
    with pytest.raises(ValueError):
        robot.T_base_link0[0, 3] = 1.0


# ----------------------------------------------------------------- the interface
def test_single_configuration_path_equals_the_batch(robot, random_q):
    """One configuration runs the DH chain on floats, a batch on arrays: the same numbers."""
    mounted = DHRobot("mounted", robot.rows, T_base_link0=make_T(euler_zyx_to_R([0.1, 0.2, 0.3]), [1, 2, 3]),
                      T_flange_tool=make_T(euler_zyx_to_R([0.3, -0.2, 0.1]), [10, 0, 40]))
    for r in (robot, mounted):
        T_b, J_b = r.fk_batch(random_q), r.jacobian_batch(random_q)
        for k, q in enumerate(random_q):
            T, J = r.fk_jacobian(q)
            np.testing.assert_allclose(T, T_b[k], rtol=0, atol=1e-12)
            np.testing.assert_allclose(J, J_b[k], rtol=0, atol=1e-10)
            np.testing.assert_allclose(r.fk(q), T, rtol=0, atol=0)
            np.testing.assert_allclose(r.jacobian(q), J, rtol=0, atol=0)
            np.testing.assert_allclose(r.position_jacobian(q), J[:3], rtol=0, atol=0)
            np.testing.assert_allclose(r.fk_points(q), T[:3, 3], rtol=0, atol=0)


def test_module_functions_are_the_methods(robot, random_q):
    q = random_q[0]
    assert np.array_equal(fk(robot, q), robot.fk(q)) and np.array_equal(jacobian(robot, q), robot.jacobian(q))
    assert np.array_equal(fk_batch(robot, random_q), robot.fk_batch(random_q))
    assert np.array_equal(position_jacobian_batch(robot, random_q), robot.position_jacobian_batch(random_q))
    assert reach_mm(robot) == robot.reach_mm and robot.revolute.all() and robot.revolute.shape == (N,)


def test_ik_with_partly_infinite_limits(robot):
    """Limits of which some are infinite (a URDF's continuous joints): the IK draws its starts inside
    the finite ones and in (-pi, pi] elsewhere, and keeps its solution inside them."""
    from pipeline.robot.kinematics import SerialRobot

    lim = np.array([[-2.9, 2.9], [-2.8, 2.8], [-2.7, 2.7], [-np.inf, np.inf], [-2.5, 2.5], [-2.4, 2.4]])

    class Limited(SerialRobot):  # the DH arm's chain with URDF-style limits
        n_joints, joint_limits, reach_mm, _revolute_flags = N, lim, robot.reach_mm, (True,) * N
        T_base_link0, T_flange_tool = robot.T_base_link0, robot.T_flange_tool

        def _chain(self, Q):
            return robot._chain(Q)

    r = Limited()
    q_true = np.array([0.3, 0.9, -1.8, 2.5, 1.1, -0.6])
    res = ik(r, fk(robot, q_true))
    assert res.converged and np.all(res.q >= lim[:, 0]) and np.all(res.q <= lim[:, 1])
    np.testing.assert_allclose(fk(robot, res.q), fk(robot, q_true), atol=1e-6)


def test_fk_points_covariance_is_J_sigma_J_transposed(robot, random_q):
    s = np.array([1e-4, 2e-4, 3e-4, 4e-4, 5e-4, 6e-4])
    p, C = robot.fk_points_covariance(random_q, s)
    J = robot.position_jacobian_batch(random_q)
    np.testing.assert_allclose(p, robot.fk_points(random_q), rtol=0, atol=EXACT_TOL)
    np.testing.assert_allclose(C, (J * s**2) @ np.transpose(J, (0, 2, 1)), rtol=1e-12, atol=1e-18)
    assert np.array_equal(C, np.swapaxes(C, 1, 2))  # exactly symmetric
