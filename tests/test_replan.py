"""Replanning and kinematic control (paper sections 4-6): eqs 20-23, 25-30, 33-44, the simulation, the CLI."""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from cameras.transforms import (
    R_to_quat,
    T_from_vec6,
    adjoint,
    apply_T,
    exp_so3,
    invert_T,
    log_se3,
    quat_multiply,
    rotation_angle,
)
from pipeline.robot.kinematics import fk, ik, jacobian, zebra_zero_like
from pipeline.replanning.replan import (
    KO,
    KP,
    PathProblem,
    TrajectoryError,
    assemble_DM,
    batch_grid_estimate,
    damped_pinv,
    hybrid_from_spatial,
    jbar,
    linearise,
    newton_path,
    pose_rates,
    position_rates,
    propagate,
    quaternion_error,
    replan_position,
    simulate,
    spatial_from_hybrid,
    velocity_space_calibration,
    velocity_space_problem,
    velocity_space_step,
    virtual_grid,
)
from pipeline.replanning.control import _quat_error_vec
from synth.app.cli import main as basecal_main
from cli_helpers import TerminalStream
from synth.app.replan_cmd import ReplanError, add_replan_parser, grid_from_dataset
from pipeline.replanning.trajectory import CircleTrajectory, default_circle
from pipeline.defaults import default_grid

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"
#: The paper's estimated displacement (section 6.1): p = [-11.8, -57.7, 2.6] mm, Phi = [0.38, 0, 0] rad (ZYX).
T_PAPER = T_from_vec6([-11.8, -57.7, 2.6, 0.38, 0.0, 0.0])


@pytest.fixture(scope="module")
def robot():
    return zebra_zero_like()


@pytest.fixture(scope="module")
def demo_result(tmp_path_factory):
    """``basecal run`` on the embedded demo dataset: (result.json path, its content, the true transform)."""
    from pipeline.io.dataset import load_truth
    from pipeline.run import run_pipeline, write_result

    out = tmp_path_factory.mktemp("run")
    path = write_result(run_pipeline(DEMO), out)
    return path, json.loads(path.read_text()), np.asarray(load_truth(DEMO)["T_planned_actual"], float)


def _vee_twist(Tdot: np.ndarray, T: np.ndarray) -> np.ndarray:
    X = Tdot @ invert_T(T)
    return np.array([X[0, 3], X[1, 3], X[2, 3], X[2, 1], X[0, 2], X[1, 0]])


# --------------------------------------------------------------------------- #
# Eqs 38, 40, 43: the adjoint; eq 42: the quaternion error
# --------------------------------------------------------------------------- #
def test_adjoint_maps_spatial_twists_between_the_bases(robot):
    """Eq 38: v_be = Ad_{T_bb1} v_b1e for the spatial twist of the tool, with the
    Jacobian's hybrid velocity [p_dot, omega] converted to and from it."""
    rng = np.random.default_rng(0)
    T_bb1 = T_from_vec6([-10.0, -60.0, 5.0, 0.35, 0.05, -0.02])
    q0 = np.array([0.1, 1.2, -1.6, np.pi, -1.5, 0.2])
    qd = rng.normal(size=6)
    h = 1e-6
    Ta = lambda s: fk(robot, q0 + s * qd)  # noqa: E731  T_b1e(t)
    V_b1 = _vee_twist((Ta(h) - Ta(-h)) / (2 * h), Ta(0.0))
    V_b = _vee_twist((T_bb1 @ Ta(h) - T_bb1 @ Ta(-h)) / (2 * h), T_bb1 @ Ta(0.0))
    np.testing.assert_allclose(adjoint(T_bb1) @ V_b1, V_b, rtol=1e-6, atol=1e-5)
    # the geometric Jacobian gives the hybrid velocity; its spatial form is the twist above
    Vh = jacobian(robot, q0) @ qd
    p = Ta(0.0)[:3, 3]
    np.testing.assert_allclose(spatial_from_hybrid(p, Vh), V_b1, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(hybrid_from_spatial(p, spatial_from_hybrid(p, Vh)), Vh, atol=1e-12)
    # eq 40's Ad^{-1} is Ad of the inverse; composition
    A, B = T_from_vec6(rng.normal(size=6) * 50), T_from_vec6(rng.normal(size=6))
    np.testing.assert_allclose(np.linalg.inv(adjoint(A)), adjoint(invert_T(A)), atol=1e-9)
    np.testing.assert_allclose(adjoint(A) @ adjoint(B), adjoint(A @ B), atol=1e-9)


def test_quaternion_error_eq42():
    rng = np.random.default_rng(1)
    R_bd = exp_so3(rng.normal(size=3))
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    a = 0.7
    R_be = exp_so3(a * n) @ R_bd  # the estimated world orientation, a rad from the desired
    R_c = exp_so3(rng.normal(size=3))
    q_c, q_b1e, q_bd = R_to_quat(R_c), R_to_quat(R_c.T @ R_be), R_to_quat(R_bd)
    e = quaternion_error(q_c, q_b1e, q_bd)
    np.testing.assert_allclose(e, np.r_[np.cos(a / 2), np.sin(a / 2) * n], atol=1e-12)
    # the short way round whatever the input signs; the matrix form used in the control loop agrees
    np.testing.assert_allclose(quaternion_error(-q_c, q_b1e, -q_bd), e, atol=1e-12)
    np.testing.assert_allclose(_quat_error_vec(R_be, R_bd), e[1:], atol=1e-12)
    np.testing.assert_allclose(quaternion_error(q_bd, [1, 0, 0, 0], q_bd), [1, 0, 0, 0], atol=1e-12)
    assert abs(quat_multiply(e, q_bd) @ R_to_quat(R_be)) == pytest.approx(1.0, abs=1e-12)  # e_q * q_bd = q_be


def test_pose_control_rejects_orientation_and_position_offsets(robot):
    """Eqs 41-42 with the exact transform: |e_p| = e0 exp(-K_p t) and, with
    omega = omega_bd - K_o e_qv, tan(a/4) = tan(a0/4) exp(-K_o t / 2)."""
    T = T_PAPER
    traj = default_circle()
    T0 = invert_T(T) @ traj.sample(np.array([0.0])).T[0]
    a0, n = 0.1, np.array([0.6, 0.0, 0.8])
    T_off = T0.copy()
    T_off[:3, :3] = (T[:3, :3].T @ exp_so3(a0 * n) @ T[:3, :3]) @ T0[:3, :3]  # world rotation a0 about n
    T_off[:3, 3] += T[:3, :3].T @ np.array([1.5, -1.0, 0.5])  # world offset
    q0 = ik(robot, T_off, np.array([0.0, 1.2, -1.6, np.pi, -1.5, 0.0])).q
    sim = simulate(robot, traj, "pose", T, T_planned_actual_true=T, q0=q0, t_end=0.6)
    e0 = np.linalg.norm([1.5, -1.0, 0.5])
    assert sim.error_mm[0] == pytest.approx(e0, rel=1e-9)
    assert sim.orientation_error_rad[0] == pytest.approx(a0, rel=1e-9)
    for t in (0.1, 0.2, 0.3):
        k = int(round(t / sim.dt))
        assert sim.error_mm[k] == pytest.approx(e0 * np.exp(-KP * t), rel=1e-4)
        a = 4 * np.arctan(np.tan(a0 / 4) * np.exp(-KO * t / 2))
        assert sim.orientation_error_rad[k] == pytest.approx(a, rel=1e-4)
    # the simulation's inner loop is the public eq 40 function
    S = traj.sample(np.array([0.0]))
    qd = pose_rates(robot, q0, T, S.T[0], np.r_[S.v[0], S.w[0]])
    np.testing.assert_allclose(sim.q_dot[0], qd, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- #
# Section 4: eqs 20-23
# --------------------------------------------------------------------------- #
def test_replanned_trajectory_eqs_20_21():
    traj = default_circle()
    t = np.linspace(0, 10, 51)
    S = traj.sample(t)
    p_a, v_a = replan_position(T_PAPER, S.p, S.v)
    np.testing.assert_allclose(apply_T(T_PAPER, p_a), S.p, atol=1e-10)  # the same points in the world
    h = 1e-6
    p_plus, p_minus = replan_position(T_PAPER, traj.sample(t + h).p)[0], replan_position(T_PAPER, traj.sample(t - h).p)[0]
    fd = (p_plus - p_minus) / (2 * h)
    np.testing.assert_allclose(v_a[1:-1], fd[1:-1], atol=1e-6)


def test_eqs_22_and_23_agree_without_error(robot):
    """With the exact transform and the arm on the replanned path, eq 23's feedback stays
    zero and the open-loop scheme (eq 22) follows the same joint trajectory."""
    traj = default_circle()
    s23 = simulate(robot, traj, "position", T_PAPER, t_end=1.5)
    s22 = simulate(robot, traj, "position", T_PAPER, t_end=1.5, closed_loop=False)
    assert s23.dt == s22.dt == 1e-3
    assert np.max(np.abs(s23.q - s22.q)) < 1e-8
    assert s23.error_mm.max() < 1e-6 and s22.error_mm.max() < 1e-6
    # damped pseudo-inverse = Moore-Penrose away from singularities (minimum-norm rates)
    J = jacobian(robot, s23.q[0])[:3]
    np.testing.assert_allclose(damped_pinv(J, eps=1.0)[0], np.linalg.pinv(J), atol=1e-12)
    p_ad, v_ad = replan_position(T_PAPER, s23.desired.p[:1], s23.desired.v[:1])
    np.testing.assert_allclose(s23.q_dot[0], position_rates(robot, s23.q[0], p_ad[0], v_ad[0]), atol=1e-12)


def test_eq23_rejects_an_initial_offset_with_rate_kp(robot):
    traj = default_circle()
    p_ad, _ = replan_position(T_PAPER, traj.sample(np.array([0.0])).p)
    T_start = invert_T(T_PAPER) @ traj.sample(np.array([0.0])).T[0]
    offset = np.array([2.0, -1.0, 1.5])
    T_start[:3, 3] += offset
    q0 = ik(robot, T_start, np.array([0.0, 1.2, -1.6, np.pi, -1.5, 0.0])).q
    s23 = simulate(robot, traj, "position", T_PAPER, q0=q0, t_end=0.5)
    e0 = np.linalg.norm(offset)
    assert s23.controller_error_mm[0] == pytest.approx(e0, rel=1e-8)
    t = s23.t[1:301]
    rate = -np.log(s23.controller_error_mm[1:301] / e0) / t
    np.testing.assert_allclose(rate, KP, rtol=1e-6)  # exponential, rate K_p = 20 1/s
    np.testing.assert_allclose(s23.error_mm, s23.controller_error_mm, atol=1e-9)  # exact T: world = controller
    s22 = simulate(robot, traj, "position", T_PAPER, q0=q0, t_end=0.3, closed_loop=False)
    np.testing.assert_allclose(s22.controller_error_mm, e0, rtol=1e-6)  # eq 22 keeps the offset


# --------------------------------------------------------------------------- #
# Section 5.1: Psi, Gamma, D_M, the Newton iteration (eqs 25-30)
# --------------------------------------------------------------------------- #
def _unicycle_problem(M=20, h=0.1, x_d=(1.0, 1.0, np.pi / 2)):
    f = lambda x, u: np.array([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]])  # noqa: E731
    dfdx = lambda x, u: np.array([[0, 0, -u[0] * np.sin(x[2])], [0, 0, u[0] * np.cos(x[2])], [0, 0, 0.0]])  # noqa: E731
    dfdu = lambda x, u: np.array([[np.cos(x[2]), 0], [np.sin(x[2]), 0], [0, 1.0]])  # noqa: E731
    return PathProblem.from_ode(f, dfdx, dfdu, np.zeros(3), np.array(x_d), 2, M, h, n_sub=4)


def _fd_DM_check(prob, U, rng, n_dir=4, eps=1e-6):
    _, Psi, Gam = linearise(prob, U)
    D = assemble_DM(Psi, Gam)
    assert D.shape == (len(prob.x0), prob.M * prob.n_u)
    for _ in range(n_dir):
        dU = rng.normal(size=U.shape)
        fd = (propagate(prob, U + eps * dU)[-1] - propagate(prob, U - eps * dU)[-1]) / (2 * eps)
        assert np.linalg.norm(D @ dU.ravel() - fd) <= 1e-7 * np.linalg.norm(fd)
    # single columns: the first and the last interval
    for col in (0, D.shape[1] - 1):
        dU = np.zeros(U.size)
        dU[col] = 1.0
        dU = dU.reshape(U.shape)
        fd = (propagate(prob, U + eps * dU)[-1] - propagate(prob, U - eps * dU)[-1]) / (2 * eps)
        np.testing.assert_allclose(D[:, col], fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


def test_DM_matches_perturbed_integrations_generic_ode():
    rng = np.random.default_rng(2)
    prob = _unicycle_problem()
    _fd_DM_check(prob, rng.normal(size=(prob.M, 2)) * [1.0, 0.5], rng)


def test_DM_matches_perturbed_integrations_velocity_space():
    rng = np.random.default_rng(3)
    prob = velocity_space_problem(*virtual_grid(T_PAPER, default_grid(18)), horizon=2.0, n_intervals=8)
    U = rng.normal(size=(8, 6)) * [3, 3, 3, 0.1, 0.1, 0.1]
    _fd_DM_check(prob, U, rng)


def test_velocity_space_step_is_eq35_with_psi_exp_Ah():
    """The closed-form step integrates x_dot = J-bar v_c (eq 35) and Psi = e^{A h} (eq 28)."""
    rng = np.random.default_rng(4)
    x = velocity_space_problem(*virtual_grid(T_PAPER, default_grid(18))).x0
    u = np.r_[rng.normal(size=3) * 3, rng.normal(size=3) * 0.1]
    h = 1e-7
    np.testing.assert_allclose((velocity_space_step(x, u, h, False)[0] - x) / h, jbar(x) @ u, rtol=1e-5, atol=1e-6)
    # A = d(J-bar(x) u)/dx by central differences; it depends on omega only
    eps = 1e-5
    A = np.empty((len(x), len(x)))
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = eps
        A[:, i] = (jbar(x + d) @ u - jbar(x - d) @ u) / (2 * eps)
    hh = 0.1
    _, Psi, Gam = velocity_space_step(x, u, hh, True)
    np.testing.assert_allclose(Psi.toarray(), expm(A * hh), atol=1e-9)
    assert Gam.shape == (len(x), 6)


def test_newton_error_norm_falls_monotonically():
    prob = _unicycle_problem()
    res = newton_path(prob)
    assert res.converged
    assert np.all(np.diff(res.error_norms) < 0)
    assert res.error_norms[-1] < 1e-10
    np.testing.assert_allclose(propagate(prob, res.U)[-1], prob.x_d, atol=1e-10)
    assert np.all((res.gammas > 0) & (res.gammas <= 1.0))


# --------------------------------------------------------------------------- #
# Section 5.2: the velocity-space calibration (eqs 33-37)
# --------------------------------------------------------------------------- #
def test_velocity_space_matches_batch_least_squares_and_the_fused_estimate(demo_result):
    """T_c(T) on the demo dataset's measured grid (encoders): the batch least-squares estimate of
    the same cost to 1e-6 mm / 1e-8 rad, and the pipeline's fused estimate within its 3 sigma."""
    _, doc, _ = demo_result
    p0, q0, pd, qd = grid_from_dataset(DEMO)
    assert len(p0) == 18
    cal = velocity_space_calibration(p0, q0, pd, qd, horizon=5.0, n_intervals=20)
    res = cal.newton
    assert res.converged and res.iterations <= 10
    assert np.all(np.diff(res.error_norms) < 0)  # monotone
    T_vs = cal.T_planned_actual
    T_b, cost, _ = batch_grid_estimate(p0, q0, pd, qd)
    assert np.linalg.norm(T_vs[:3, 3] - T_b[:3, 3]) < 1e-6
    assert rotation_angle(T_vs[:3, :3] @ T_b[:3, :3].T) < 1e-8
    assert res.error_norms[-1] ** 2 == pytest.approx(cost, rel=1e-9)
    fused = doc["sensors"]["fused"]
    d = log_se3(T_vs @ invert_T(np.array(fused["T_planned_actual"])))
    sigma = np.sqrt(np.diag(np.array(fused["covariance"])))
    assert np.all(np.abs(d) <= 3 * sigma), (d / sigma).round(2)
    # the calibration frame T_planned_c (the paper's T_c) runs from the planned base to the actual one
    np.testing.assert_allclose(cal.T_planned_c(np.array([0.0]))[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(cal.T_planned_c(np.array([5.0]))[0], T_vs, atol=1e-9)


def test_velocity_space_noisy_virtual_grid_agrees_with_batch():
    rng = np.random.default_rng(5)
    p0, q0, pd, qd = virtual_grid(T_PAPER, default_grid(12))
    pd = pd + rng.normal(scale=0.2, size=pd.shape)
    qd = qd + rng.normal(scale=1e-3, size=qd.shape)
    cal = velocity_space_calibration(p0, q0, pd, qd, horizon=5.0, n_intervals=10, quat_weight=1e4)
    T_b, _, _ = batch_grid_estimate(p0, q0, pd, qd, quat_weight=1e4)
    assert np.linalg.norm(cal.T_planned_actual[:3, 3] - T_b[:3, 3]) < 1e-6
    assert rotation_angle(cal.T_planned_actual[:3, :3] @ T_b[:3, :3].T) < 1e-8
    assert np.all(np.diff(cal.newton.error_norms) < 0)


def test_reproduces_the_papers_simulation_section_6_2(robot):
    """18-point virtual grid from the paper's estimated displacement, velocity-space calibration
    over T = 5 s, control law eq 44 at 1 ms: on the circle within about 5 s and kept there."""
    cal = velocity_space_calibration(*virtual_grid(T_PAPER, default_grid(18)), horizon=5.0, n_intervals=25)
    assert cal.newton.converged and np.all(np.diff(cal.newton.error_norms) < 0)
    np.testing.assert_allclose(cal.T_planned_actual, T_PAPER, atol=1e-9)  # the exact transform
    sim = simulate(robot, default_circle(), "velocity-space", calibration=cal, T_planned_actual_true=T_PAPER, t_end=8.0)
    m = sim.metrics()
    assert sim.dt <= 1e-3
    assert sim.error_mm[0] > 30.0  # starts where the unreplanned program puts it
    assert 4.0 <= m["settling_time_s"] <= 5.2  # "after approximately 5 s"
    assert np.all(sim.error_mm[sim.t >= 6.0] < 1.0)
    assert np.all(sim.error_mm[sim.t >= 5.5] < 0.1) and m["steady_state_error_mm"] < 0.1
    assert m["peak_joint_rate_rad_s"] < 1.0
    # the calibration signal: constant rates carry the 0.38 rad yaw over the 5 s
    np.testing.assert_allclose(sim.calibration_signal[sim.t < 5.0, 5], -0.38 / 5.0, atol=1e-9)
    assert np.all(sim.calibration_signal[sim.t >= 5.0] == 0)
    # the simulation's inner loop is eq 44 through the public function
    S = default_circle().sample(np.array([0.0]))
    T_planned_c, V_planned_c = cal.twist_planned_c(np.array([0.0]))
    qd = pose_rates(robot, sim.q[0], T_planned_c[0], S.T[0], np.r_[S.v[0], S.w[0]], V_planned_c=V_planned_c[0])
    np.testing.assert_allclose(sim.q_dot[0], qd, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- #
# With basecal run's estimate on the default dataset
# --------------------------------------------------------------------------- #
def test_replanning_with_the_demo_estimate(robot, demo_result):
    """The replanner adds almost nothing to the estimate's own error; without replanning the
    world error is the base displacement's effect on the tool."""
    _, doc, T_true = demo_result
    T_hat = np.array(doc["T_planned_actual"])
    e_est = np.linalg.norm(T_hat[:3, 3] - T_true[:3, 3])
    traj = default_circle()
    for mode in ("pose", "position"):
        m = simulate(robot, traj, mode, T_hat, T_planned_actual_true=T_true, t_end=2.0).metrics()
        assert m["steady_state_error_mm"] <= 1.5 * e_est, (mode, m["steady_state_error_mm"], e_est)
    none = simulate(robot, traj, "none", T_hat, T_planned_actual_true=T_true, t_end=2.0)
    p_bd = none.desired.p
    displaced = np.linalg.norm(apply_T(T_true, p_bd) - p_bd, axis=1)
    np.testing.assert_allclose(none.error_mm, displaced, atol=1e-6)
    assert displaced.min() > 40.0 and none.metrics()["steady_state_error_mm"] > 100 * e_est


# --------------------------------------------------------------------------- #
# Unreachable and singular trajectories
# --------------------------------------------------------------------------- #
def test_simulate_reports_unreachable_and_singular_trajectories(robot):
    with pytest.raises(TrajectoryError) as ei:
        simulate(robot, default_circle(centre=[2000.0, 0.0, 0.0]), "pose", T_PAPER, t_end=1.0)
    assert ei.value.reason == "unreachable" and ei.value.t_s == 0.0 and ei.value.base == "actual"
    t_sing = (np.pi + np.arcsin(0.4)) / (np.pi / 5)  # wrist centre on the joint-1 axis
    with pytest.raises(TrajectoryError) as ei:
        simulate(robot, CircleTrajectory(centre=[30.0, 0.0, 330.0]), "pose", np.eye(4), t_end=6.0)
    assert ei.value.reason == "singular" and abs(ei.value.t_s - t_sing) < 0.06
    # without the pre-check, the 1 ms loop itself stops at the singularity
    with pytest.raises(TrajectoryError) as ei:
        simulate(robot, CircleTrajectory(centre=[30.0, 0.0, 330.0], phase=0.9 * np.pi), "pose", np.eye(4),
                 t_end=1.5, precheck=False)
    assert ei.value.reason in ("singular", "joint rates")
    assert abs(ei.value.t_s - (t_sing - 0.9 * np.pi / (np.pi / 5))) < 0.05


# --------------------------------------------------------------------------- #
# The CLI handler
# --------------------------------------------------------------------------- #
def _args(argv):
    p = argparse.ArgumentParser(prog="basecal")
    sub = p.add_subparsers(dest="command", required=True)
    add_replan_parser(sub)
    return p.parse_args(argv)


def test_cli_replan_writes_all_outputs(demo_result, tmp_path, capsys):
    result, _, T_true = demo_result
    out = tmp_path / "vs"
    args = _args(["replan", str(result), "--dataset", str(DEMO), "--mode", "velocity-space", "--horizon", "1",
                  "--intervals", "10", "--t-end", "2", "--out", str(out)])
    assert args.func(args) == 0
    for name in ("replanned_trajectory.csv", "tracking.csv", "summary.json", "path_world.png", "vc_error.png"):
        assert (out / name).is_file(), name
    for png in ("path_world.png", "vc_error.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "velocity-space" and s["truth"]["source"].endswith("truth.json")
    np.testing.assert_allclose(s["truth"]["T_planned_actual"], T_true)
    m = s["metrics"]
    for key in ("steady_state_error_mm", "peak_error_mm", "settling_time_s"):
        assert key in m
    assert m["steady_state_error_mm"] < 0.2 and m["settling_time_s"] < 1.2
    assert s["velocity_space"]["newton_iterations"] >= 1 and s["velocity_space"]["newton_converged"]
    rows = list(csv.reader(open(out / "replanned_trajectory.csv")))
    assert rows[0][:7] == ["t_s", "q1_rad", "q2_rad", "q3_rad", "q4_rad", "q5_rad", "q6_rad"]
    assert "x_actual_mm" in rows[0] and "qw_actual" in rows[0] and len(rows) == 1 + 201
    # the CSV's actual-frame pose is the forward kinematics of its joints
    r = np.array(rows[100], float)
    np.testing.assert_allclose(fk(zebra_zero_like(), r[1:7])[:3, 3], r[7:10], atol=1e-6)
    trk = list(csv.reader(open(out / "tracking.csv")))
    assert "error_mm" in trk[0] and "vc_x_mm_s" in trk[0] and len(trk) == 1 + 201
    assert "velocity-space" in capsys.readouterr().out


def test_cli_replan_pose_with_a_csv_trajectory(demo_result, tmp_path):
    result, _, _ = demo_result
    t = np.linspace(0, 1, 11)
    f = tmp_path / "line.csv"
    f.write_text("t,x,y,z\n" + "".join(f"{a},{260 + 30 * a},{10 * a},{170}\n" for a in t))
    out = tmp_path / "pose"
    args = _args(["replan", str(result), "--dataset", str(DEMO), "--trajectory", str(f), "--mode", "pose",
                  "--out", str(out), "--no-plots", "--sample-dt", "0"])
    assert args.func(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["trajectory"]["kind"] == "CartesianTrajectory" and s["metrics"]["steady_state_error_mm"] < 0.1
    assert len(list(csv.reader(open(out / "tracking.csv")))) == 1 + 1001  # every 1 ms step
    assert not (out / "path_world.png").exists()


def test_cli_replan_unreachable_is_one_line_with_time_and_reason(demo_result, tmp_path, capsys):
    result, _, _ = demo_result
    argv = ["replan", str(result), "--mode", "pose", "--centre", "2000,0,0", "--out", str(tmp_path / "x")]
    args = _args(argv)
    with pytest.raises(ReplanError) as ei:
        args.func(args)
    msg = str(ei.value)
    assert "\n" not in msg and "unreachable" in msg and "t = 0.000 s" in msg
    assert basecal_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("basecal: error: trajectory unreachable") and "t = 0.000 s" in err[0]
    assert basecal_main(["replan", "/nonexistent/result.json", "--out", str(tmp_path / "y")]) == 2
    assert "no such result file" in capsys.readouterr().err


def test_cli_replan_without_truth_reports_no_world_error(demo_result, tmp_path, capsys):
    """Without truth.json the arm is simulated at the estimated base: its error is the tracking error against
    that base, printed under that name, and the world error is said to be unmeasurable (not scored 1e-10 mm)."""
    result, _, _ = demo_result
    ds = Path(shutil.copytree(DEMO, tmp_path / "ds", ignore=shutil.ignore_patterns("truth.json")))
    out = tmp_path / "pose"
    assert basecal_main(["replan", str(result), "--dataset", str(ds), "--mode", "pose", "--t-end", "0.5",
                         "--no-plots", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "world error: steady state" not in text
    assert "tracking error against the estimated base: steady state" in text
    assert "world error: not measurable without truth.json" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["truth"]["known"] is False and "no truth.json" in s["truth"]["source"] and s["estimate_error"] is None


def test_cli_replan_progress_bar_on_a_terminal_and_quiet(demo_result, tmp_path):
    """A bar over the simulation's steps on a terminal's stderr; --quiet: no bar and no summary."""
    result, _, _ = demo_result

    for flags, bar in (([], True), (["--quiet"], False)):
        out, err = io.StringIO(), TerminalStream()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = basecal_main(["replan", str(result), "--dataset", str(DEMO), "--mode", "pose", "--t-end", "0.3",
                               "--no-plots", "--out", str(tmp_path / f"o{len(flags)}"), *flags])
        assert rc == 0, err.getvalue()
        assert ("simulating" in err.getvalue()) == bar and (out.getvalue() != "") == bar, (flags, err.getvalue())
        assert (tmp_path / f"o{len(flags)}" / "summary.json").is_file()
