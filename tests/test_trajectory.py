"""Trajectories (the paper's circle, CSV, joint space via eq 18) and their reachability checks."""

from __future__ import annotations

import numpy as np
import pytest

from cameras.transforms import T_from_vec6, exp_so3, quat_to_R
from pipeline.robot.kinematics import fk, jacobian, zebra_zero_like
from pipeline.replanning.trajectory import (
    CIRCLE_OMEGA_RAD_S,
    CIRCLE_RADIUS_MM,
    DEFAULT_CIRCLE_CENTRE,
    CartesianTrajectory,
    CircleTrajectory,
    JointTrajectory,
    TrajectoryError,
    check_reachable,
    conditioning,
    default_circle,
    load_trajectory_csv,
    singularity_kind,
    write_trajectory_csv,
)
from pipeline.defaults import DEFAULT_T_PLANNED_ACTUAL

#: The paper's estimated displacement (section 6.1), used for its simulation (section 6.2).
T_PAPER = T_from_vec6([-11.8, -57.7, 2.6, 0.38, 0.0, 0.0])


@pytest.fixture(scope="module")
def robot():
    return zebra_zero_like()


def test_circle_is_the_papers(robot):
    c = default_circle()
    assert c.radius == CIRCLE_RADIUS_MM == 75.0
    assert c.omega == pytest.approx(np.pi / 5) and CIRCLE_OMEGA_RAD_S == pytest.approx(np.pi / 5)
    assert c.duration == pytest.approx(10.0)  # one turn
    t = np.linspace(0.0, 10.0, 101)
    S = c.sample(t)
    expect = DEFAULT_CIRCLE_CENTRE + np.stack([75 * np.sin(np.pi / 5 * t), 0 * t, 75 * np.cos(np.pi / 5 * t)], 1)
    np.testing.assert_allclose(S.p, expect, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(S.p - DEFAULT_CIRCLE_CENTRE, axis=1), 75.0)
    assert np.all(S.p[:, 1] == DEFAULT_CIRCLE_CENTRE[1])  # the xz-plane
    # velocity = derivative of position (central differences)
    h = 1e-6
    fd = (c.sample(t[1:-1] + h).p - c.sample(t[1:-1] - h).p) / (2 * h)
    np.testing.assert_allclose(S.v[1:-1], fd, atol=1e-6)
    np.testing.assert_allclose(S.R, np.broadcast_to(np.eye(3), (101, 3, 3)))
    assert np.all(S.w == 0)
    # a given (time-varying) orientation
    w0 = np.array([0.0, 0.0, 0.1])
    c2 = CircleTrajectory(
        R_planned_tool=lambda tt: (np.array([exp_so3(w0 * x) for x in tt]), np.tile(w0, (len(tt), 1))))
    S2 = c2.sample(np.array([2.0]))
    np.testing.assert_allclose(S2.R[0], exp_so3(w0 * 2.0))
    # outside [0, duration]: the end pose held at rest
    S3 = c.sample(np.array([-1.0, 11.0]))
    np.testing.assert_allclose(S3.p, c.sample(np.array([0.0, 10.0])).p)
    assert np.all(S3.v == 0)


@pytest.mark.parametrize("name,T", [("planned", np.eye(4)), ("default actual", DEFAULT_T_PLANNED_ACTUAL),
                                    ("paper's estimate", T_PAPER)])
def test_default_circle_reachable_along_the_whole_circle(robot, name, T):
    """IK along the whole default circle, from the planned base and the displaced ones, one branch."""
    chk = check_reachable(robot, default_circle(), T, dt=0.05, base=name)
    assert len(chk.t) == 201
    assert chk.min_cond > 0.1  # far from every singularity
    steps = np.linalg.norm(np.diff(chk.q, axis=0), axis=1)
    assert steps.max() < 0.05  # continuous joint path
    Tw = T @ np.array([fk(robot, q) for q in chk.q])
    np.testing.assert_allclose(Tw[:, :3, 3], default_circle().sample(chk.t).p, atol=1e-5)


def test_unreachable_circle_is_reported_with_time_and_reason(robot):
    with pytest.raises(TrajectoryError) as ei:
        check_reachable(robot, default_circle(centre=[2000.0, 0.0, 0.0]), np.eye(4), base="planned")
    e = ei.value
    assert e.reason == "unreachable" and e.t_s == 0.0 and e.base == "planned"
    assert "t = 0.000 s" in str(e) and "out of reach" in str(e) and "\n" not in str(e)
    # partly out of reach: the first sample beyond reach (sin(w t) > 0.73 first at t ~ 0.35 s)
    with pytest.raises(TrajectoryError) as ei:
        check_reachable(robot, default_circle(centre=[480.0, 0.0, 100.0]), np.eye(4), base="planned")
    assert ei.value.reason == "unreachable" and 0.2 < ei.value.t_s < 0.5


def test_singular_circle_is_reported_with_time_and_reason(robot):
    """A circle whose wrist centre crosses the joint-1 axis: the shoulder singularity at
    x = 30 + 75 sin(w t) = 0, t = (pi + asin(0.4)) / w = 5.655 s."""
    with pytest.raises(TrajectoryError) as ei:
        check_reachable(robot, CircleTrajectory(centre=[30.0, 0.0, 330.0]), np.eye(4), base="planned")
    e = ei.value
    assert e.reason == "singular" and "shoulder" in str(e)
    assert abs(e.t_s - (np.pi + np.arcsin(0.4)) / (np.pi / 5)) < 0.06


def test_conditioning_names_singularities(robot):
    c, v = conditioning(robot, jacobian(robot, np.array([0.3, 1.2, -1.6, 0.4, 0.0, 0.2])))  # q5 = 0
    assert c < 1e-10 and singularity_kind(v).startswith("wrist")
    c, v = conditioning(robot, jacobian(robot, np.array([0.3, 0.5, 0.0, 0.0, 0.7, 0.2])))  # stretched (q3 = 0)
    assert c < 1e-10 and singularity_kind(v).startswith("elbow")
    c, _ = conditioning(robot, jacobian(robot, np.array([0.0, 1.2, -1.6, np.pi, -1.5, 0.0])))
    assert c > 0.1


def test_csv_cartesian_layouts(tmp_path):
    t = np.linspace(0, 2, 21)
    p = np.stack([250 + 20 * t, 10 * np.sin(t), 150 + 5 * t**2], 1)
    # with a header, no quaternion: constant orientation
    f = tmp_path / "a.csv"
    f.write_text("# a comment\nt,x,y,z\n" + "".join(f"{a},{b},{c},{d}\n" for a, (b, c, d) in zip(t, p)))
    tr = load_trajectory_csv(f)
    assert isinstance(tr, CartesianTrajectory) and tr.duration == pytest.approx(2.0)
    S = tr.sample(t)
    np.testing.assert_allclose(S.p, p, atol=1e-9)
    np.testing.assert_allclose(S.v[5:-5], np.stack([20 + 0 * t, 10 * np.cos(t), 10 * t], 1)[5:-5], atol=2e-2)
    # headerless with quaternions, time offset removed
    ang = 0.3 * t
    q = np.stack([np.cos(ang / 2), 0 * t, 0 * t, np.sin(ang / 2)], 1)
    f2 = tmp_path / "b.csv"
    f2.write_text("".join(",".join(str(x) for x in (a + 100.0, *pp, *qq)) + "\n" for a, pp, qq in zip(t, p, q)))
    tr2 = load_trajectory_csv(f2)
    S2 = tr2.sample(t)
    np.testing.assert_allclose(S2.R, quat_to_R(q), atol=1e-9)
    np.testing.assert_allclose(S2.w[2:-2], np.tile([0, 0, 0.3], (17, 1)), atol=1e-6)  # planned-frame rate
    # write / read round trip
    f3 = write_trajectory_csv(tmp_path / "c.csv", S2)
    S3 = load_trajectory_csv(f3).sample(t)
    np.testing.assert_allclose(S3.p, S2.p, atol=1e-9)
    np.testing.assert_allclose(S3.R, S2.R, atol=1e-9)


def test_csv_joint_space_is_turned_into_cartesian_by_fk(tmp_path, robot):
    """Eq 18 p_bd = k(theta_bd) and eq 19 p_bd_dot = J_p(theta_bd) theta_bd_dot."""
    t = np.linspace(0, 1, 11)
    q0 = np.array([0.0, 1.2, -1.6, np.pi, -1.5, 0.0])
    Q = q0 + np.outer(t, [0.2, -0.1, 0.1, 0.0, 0.2, 0.3])
    f = tmp_path / "j.csv"
    f.write_text("".join(",".join(str(x) for x in (a, *qq)) + "\n" for a, qq in zip(t, Q)))  # 7 columns
    tr = load_trajectory_csv(f, robot)
    assert isinstance(tr, JointTrajectory)
    S = tr.sample(t)
    np.testing.assert_allclose(S.q, Q, atol=1e-12)
    np.testing.assert_allclose(S.T, np.array([fk(robot, x) for x in Q]), atol=1e-9)
    h = 1e-6
    fd = (tr.sample(t[1:-1] + h).p - tr.sample(t[1:-1] - h).p) / (2 * h)
    np.testing.assert_allclose(S.v[1:-1], fd, atol=1e-4)
    # with a header naming the joints
    f2 = tmp_path / "j2.csv"
    f2.write_text("t,q1,q2,q3,q4,q5,q6\n" + "".join(",".join(str(x) for x in (a, *qq)) + "\n" for a, qq in zip(t, Q)))
    assert isinstance(load_trajectory_csv(f2, robot), JointTrajectory)


@pytest.mark.parametrize("text,what", [
    ("t,x,y,z\n0,1,2,3\n0,1,2,3\n", "increase"),
    ("0,1,2\n1,2,3\n", "columns"),
    ("t,x,y,z\n0,1,2,abc\n1,2,3,4\n", "not a number"),
    ("t,a,b\n0,1,2\n1,2,3\n", "neither"),
    ("t,x,y,z\n0,1,2,3\n", "at least 2"),
])
def test_csv_errors_name_the_problem(tmp_path, text, what):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(TrajectoryError, match=what):
        load_trajectory_csv(f)
    with pytest.raises(TrajectoryError, match="does not exist"):
        load_trajectory_csv(tmp_path / "missing.csv")


def test_singularity_crossed_between_samples_is_located_by_bisection(robot):
    """Samples 0.3 s apart straddle the shoulder singularity: the sign change of det J is
    found and bisected to 1 ms."""
    with pytest.raises(TrajectoryError) as ei:
        check_reachable(robot, CircleTrajectory(centre=[30.0, 0.0, 330.0]), np.eye(4), dt=0.3, base="planned")
    assert ei.value.reason == "singular" and "det J changes sign" in str(ei.value)
    assert abs(ei.value.t_s - (np.pi + np.arcsin(0.4)) / (np.pi / 5)) < 2e-3
