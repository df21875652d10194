"""A kinematic simulation of the arm at its true actual base following a replanning scheme (1 ms RK4).

:func:`simulate` runs any of the schemes (``"none"``, ``"position"``,
``"pose"``, ``"velocity-space"``; :data:`MODES`) with the control laws of
:mod:`pipeline.replanning.control` (eqs 20-23, 38-42, 44), joint rates
integrated by RK4 at 1 ms (or finer), and measures the tracking error in the
planned frame, where the task was planned (the paper's world frame during
planning): the :class:`Simulation` record. Frames and names: ``docs/conventions.md``;
the paper's symbols: the glossary in ``docs/replanning.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from cameras.transforms import adjoint, invert_T, rotation_angle
from pipeline.replanning.control import (
    DAMPING_EPS_REL,
    KO,
    KP,
    _cross,
    _quat_error_vec,
    replan_position,
)
from pipeline.replanning.trajectory import (
    SINGULAR_COND,
    Trajectory,
    TrajectoryError,
    TrajectorySamples,
    check_reachable,
    default_seed,
    singularity_kind,
)
from pipeline.replanning.velocity_space import VelocitySpaceCalibration
from pipeline.robot.kinematics import SerialRobot

__all__ = ["MODES", "MAX_JOINT_RATE", "Simulation", "simulate", "settling_time"]

#: Simulation modes of :func:`simulate`.
MODES = ("none", "position", "pose", "velocity-space")
#: Largest joint rate the simulation accepts before it reports the trajectory
#: (a singularity or an unreachable pose drives the rates up), rad/s.
MAX_JOINT_RATE = 5.0
#: Steps of the integration between two calls of :func:`simulate`'s ``progress``.
PROGRESS_EVERY = 100


# =========================================================================== #
# Simulation
# =========================================================================== #
def settling_time(t: np.ndarray, error: np.ndarray, tol: float) -> float | None:
    """First time after which ``error`` stays at or below ``tol`` (None: it never settles).

    Parameters
    ----------
    t : (K,) float, s
    error : (K,) float
    tol : float

    Returns
    -------
    float or None, s
    """
    above = np.flatnonzero(np.asarray(error) > tol)
    if above.size == 0:
        return float(t[0])
    if above[-1] == len(t) - 1:
        return None
    return float(t[above[-1] + 1])


@dataclass(frozen=True, eq=False)
class Simulation:
    """A kinematic simulation of the arm at its true actual base (:func:`simulate`).

    Attributes
    ----------
    mode : str
        One of :data:`MODES`.
    t : (K,) float, s
        Every integration step (1 ms or finer).
    q : (K, n) float, rad
        Joint angles: the replanned joint trajectory (the controller sees
        only the encoders, so these are also what the robot executes).
    q_dot : (K, n) float, rad/s
    T_actual_tool : (K, 4, 4) float
        ``fk(q)``: the tool pose in the actual frame (the controller's model).
    T_planned_tool : (K, 4, 4) float
        The executed tool pose in the planned frame (the world the task was
        planned in), ``T_planned_actual_true @ fk_true(q)``.
    desired : TrajectorySamples
        The planned trajectory at ``t`` (planned frame).
    error_mm : (K,) float
        Position error in the planned frame, ``|p_executed - p_desired|``, mm.
    orientation_error_rad : (K,) float
        Angle of ``R_executed R_desired^T``, rad.
    controller_error_mm : (K,) float
        The error the controller sees: ``|T_planned_c p_actual_tool - p_desired|``
        (position mode: ``|p_actual_desired - p_actual_tool|``), mm.
    cond : (K,) float
        Jacobian conditioning along the run (:func:`pipeline.replanning.trajectory.conditioning`).
    T_planned_c : (K, 4, 4) float
        The base pose the controller used: the estimate ``T_planned_actual_est``,
        the identity for ``"none"``, the calibration frame ``T_planned_c(t)``
        (the paper's ``T_c(t)``) for ``"velocity-space"``.
    calibration_signal : (K, 6) float
        The calibration control signal ``v_c(t)`` (``"velocity-space"``), else zeros.
    T_planned_actual_est, T_planned_actual_true : (4, 4) float
    dt : float, s
    Kp, Ko : float, 1/s
    calibration : VelocitySpaceCalibration or None
    """

    mode: str
    t: np.ndarray
    q: np.ndarray
    q_dot: np.ndarray
    T_actual_tool: np.ndarray
    T_planned_tool: np.ndarray
    desired: TrajectorySamples
    error_mm: np.ndarray
    orientation_error_rad: np.ndarray
    controller_error_mm: np.ndarray
    cond: np.ndarray
    T_planned_c: np.ndarray
    calibration_signal: np.ndarray
    T_planned_actual_est: np.ndarray
    T_planned_actual_true: np.ndarray
    dt: float
    Kp: float
    Ko: float
    calibration: VelocitySpaceCalibration | None = None
    notes: tuple = field(default_factory=tuple)

    def metrics(self, settle_mm: float = 1.0, steady_from: float | None = None) -> dict:
        """Tracking figures in the planned frame.

        Parameters
        ----------
        settle_mm : float
            Settling band, mm.
        steady_from : float, s, optional
            Start of the steady-state window; default the settling time (and
            at least the velocity-space horizon) plus ``5 / K_p``.

        Returns
        -------
        dict
            ``settling_time_s`` (None: never within ``settle_mm``),
            ``steady_state_from_s``, ``steady_state_error_mm`` (max over the
            window), ``steady_state_rms_mm``, ``peak_error_mm`` (whole run),
            ``initial_error_mm``, ``final_error_mm``, ``error_at_6s_mm``
            (None if the run is shorter), ``peak_orientation_error_rad``,
            ``steady_state_orientation_error_rad``, ``min_conditioning``,
            ``peak_joint_rate_rad_s``.
        """
        ts = settling_time(self.t, self.error_mm, settle_mm)
        if steady_from is None:
            base = ts if ts is not None else self.t[-1]
            if self.calibration is not None:
                base = max(base, self.calibration.horizon_s)
            steady_from = min(base + 5.0 / self.Kp, float(self.t[-1]))
        win = self.t >= steady_from - 1e-12
        if not np.any(win):
            win = self.t >= self.t[-1]
        e6 = None
        if self.t[-1] >= 6.0 - 1e-9:
            e6 = float(np.interp(6.0, self.t, self.error_mm))
        return {
            "settling_band_mm": float(settle_mm),
            "settling_time_s": ts,
            "steady_state_from_s": float(steady_from),
            "steady_state_error_mm": float(np.max(self.error_mm[win])),
            "steady_state_rms_mm": float(np.sqrt(np.mean(self.error_mm[win] ** 2))),
            "peak_error_mm": float(np.max(self.error_mm)),
            "initial_error_mm": float(self.error_mm[0]),
            "final_error_mm": float(self.error_mm[-1]),
            "error_at_6s_mm": e6,
            "peak_orientation_error_rad": float(np.max(self.orientation_error_rad)),
            "steady_state_orientation_error_rad": float(np.max(self.orientation_error_rad[win])),
            "min_conditioning": float(np.min(self.cond)),
            "peak_joint_rate_rad_s": float(np.max(np.abs(self.q_dot))),
        }


def simulate(
    robot: SerialRobot,
    traj: Trajectory,
    mode: str,
    T_planned_actual_est: np.ndarray | None = None,
    *,
    T_planned_actual_true: np.ndarray | None = None,
    calibration: VelocitySpaceCalibration | None = None,
    q0: str | np.ndarray | None = None,
    t_end: float | None = None,
    dt: float = 1e-3,
    Kp: float = KP,
    Ko: float = KO,
    closed_loop: bool = True,
    robot_true: SerialRobot | None = None,
    precheck: bool = True,
    precheck_dt: float = 0.05,
    singular_cond: float = SINGULAR_COND,
    max_joint_rate: float = MAX_JOINT_RATE,
    progress: Callable[[int, int], None] | None = None,
) -> Simulation:
    """Simulate the arm at its true actual base following a replanning scheme.

    The controller knows only the joint angles (encoders), the planned
    trajectory and its estimate of the base (``T_planned_actual_est``, or the
    calibration frame ``T_planned_c(t)``); the true base
    ``T_planned_actual_true`` only decides where the tool really is in the
    planned frame (the world the task was planned in). Joint rates are
    integrated by classical RK4 with step ``dt`` (1 ms or finer); the error in
    the planned frame is recorded at every step.

    Modes:

    * ``"none"``: no replanning, the planned program (pose control as if the
      arm stood at the planned base, ``T_planned_c = I``): the error is the
      base displacement's effect on the tool;
    * ``"position"``: eqs 20-23 (``closed_loop=False``: eq 22), damped pseudo-inverse;
    * ``"pose"``: eqs 38-42 with ``T_planned_actual_est``;
    * ``"velocity-space"``: eq 44 with ``T_planned_c(t)`` and its twist, of ``calibration``.

    Parameters
    ----------
    robot : SerialRobot
        The controller's model (a DH or URDF robot).
    traj : Trajectory
        The planned trajectory (planned frame).
    mode : str
    T_planned_actual_est : (4, 4) float, optional
        The estimate (modes position, pose; kept as the reference for ``"none"``,
        whose controller uses the identity); default identity. Ignored in
        ``"velocity-space"``, where it is ``calibration.T_planned_actual``.
    T_planned_actual_true : (4, 4) float, optional
        Where the arm really stands (default the estimate).
    calibration : VelocitySpaceCalibration, optional
        Required for ``"velocity-space"``.
    q0 : {"planned", "replanned"} or (n,) float, optional
        Initial joint angles: the planned program's first configuration (IK
        at the planned base; default for ``"none"`` and ``"velocity-space"``,
        whose calibration frame starts at the planned base), the replanned one (IK of
        the first desired pose at the estimated actual base; default for
        ``"position"`` and ``"pose"``), or given.
    t_end : float, s, optional
        Default ``traj.duration``.
    dt : float, s
        Integration step, at most 1 ms.
    Kp, Ko : float, 1/s
    closed_loop : bool
        Position mode: eq 23 (True) or eq 22.
    robot_true : SerialRobot, optional
        The real arm (default ``robot``): its forward kinematics gives the executed pose.
    precheck : bool
        Before integrating, follow the replanned path with IK every
        ``precheck_dt`` s (:func:`pipeline.replanning.trajectory.check_reachable`) and
        report unreachable poses and singularities with their time.
    singular_cond : float
        Conditioning below which the run stops as singular.
    max_joint_rate : float, rad/s
        Joint rate above which the run stops.
    progress : callable, optional
        Called as ``progress(done, n_steps)`` every :data:`PROGRESS_EVERY`
        steps of the integration and at its end (a progress bar's update).

    Returns
    -------
    Simulation

    Raises
    ------
    TrajectoryError
        Unreachable or singular trajectory, or joint rates beyond the limit,
        with the time (``t_s``) and the reason.
    ValueError
        Bad arguments.
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose from {', '.join(MODES)}")
    if not (0 < dt <= 1e-3 + 1e-15):
        raise ValueError(f"dt must be in (0, 1 ms], got {dt} s")
    if mode == "velocity-space" and calibration is None:
        raise ValueError("mode 'velocity-space' needs a calibration (velocity_space_calibration)")
    T_est = np.eye(4) if T_planned_actual_est is None else np.asarray(T_planned_actual_est, float)
    if mode == "velocity-space":
        T_est = calibration.T_planned_actual
    T_true = T_est if T_planned_actual_true is None else np.asarray(T_planned_actual_true, float)
    robot_true = robot if robot_true is None else robot_true
    t_end = traj.duration if t_end is None else float(t_end)
    n_steps = int(round(t_end / dt))
    if n_steps < 1:
        raise ValueError(f"t_end {t_end} s is shorter than one step")
    n = robot.n_joints
    notes = []

    # --- the desired trajectory on the half-step grid (RK4 stages) ---------------
    th = np.arange(2 * n_steps + 1) * (0.5 * dt)
    S = traj.sample(th)
    T_planned_desired = S.T
    V_desired = np.hstack([S.v, S.w])
    if mode == "none":
        T_planned_c = np.broadcast_to(np.eye(4), (len(th), 4, 4))
        V_planned_c = None
    elif mode in ("position", "pose"):
        T_planned_c = np.broadcast_to(T_est, (len(th), 4, 4))
        V_planned_c = None
    else:
        T_planned_c, V_planned_c = calibration.twist_planned_c(th, "right")
        V_planned_c_left = calibration.twist_planned_c(th, "left")[1]  # the last RK4 stage of a step ends an interval
    T_model = np.eye(4) if mode == "none" else T_est  # the base the replanned path is checked from

    # --- start configuration and the reachability / singularity pre-check -------
    seed = default_seed(robot)
    if q0 is None:
        q0 = "planned" if mode in ("none", "velocity-space") else "replanned"
    if isinstance(q0, str):
        if q0 not in ("planned", "replanned"):
            raise ValueError(f"q0 must be 'planned', 'replanned' or joint angles, got {q0!r}")
        if S.q is not None and q0 == "planned":
            q_start = np.array(S.q[0])
        else:
            base_T = np.eye(4) if q0 == "planned" else T_model
            start = check_reachable(robot, traj.sample(np.array([0.0])), base_T, q0=seed,
                                    base="planned" if q0 == "planned" else "actual",
                                    position_only=False, singular_cond=singular_cond)
            q_start = start.q[0]
    else:
        q_start = np.asarray(q0, float).reshape(n)
    if precheck:
        if mode == "velocity-space":
            check_reachable(robot, traj, calibration.T_planned_c, dt=precheck_dt, t_end=t_end, q0=q_start,
                            base="actual", singular_cond=singular_cond)
        else:
            check_reachable(robot, traj, T_model, dt=precheck_dt, t_end=t_end, q0=q_start,
                            base="planned" if mode == "none" else "actual",
                            position_only=(mode == "position"), singular_cond=singular_cond)

    # --- the controller ---------------------------------------------------------
    L = max(0.5 * robot.reach_mm, 1.0)
    eps = DAMPING_EPS_REL * robot.reach_mm
    W6 = np.array([1.0, 1.0, 1.0, L, L, L])
    if mode == "position":
        p_actual_desired, v_actual_desired = replan_position(T_est, S.p, S.v)  # eqs 20-21
    if V_planned_c is not None:
        Ad_c_planned = adjoint(invert_T(np.asarray(T_planned_c)))  # Ad_{T_planned_c}^{-1}, at every stage time
    else:
        Ad_c_planned_0 = adjoint(invert_T(T_planned_c[0]))

    def rate(q, j, left=False, lam2=None):
        """Joint rates at stage time index j; with ``lam2`` None an SVD gives the damping
        and the conditioning, else the damped normal equations are solved with ``lam2``."""
        T_actual_tool, J = robot.fk_jacobian(q)
        if mode == "position":
            u = v_actual_desired[j] + (Kp * (p_actual_desired[j] - T_actual_tool[:3, 3]) if closed_loop else 0.0)
            A, b = J[:3], u  # eq 23 (eq 22)
        else:
            T_c = T_planned_c[j]
            R_c, p_c = T_c[:3, :3], T_c[:3, 3]
            p_planned_tool = R_c @ T_actual_tool[:3, 3] + p_c
            R_planned_tool = R_c @ T_actual_tool[:3, :3]
            v = V_desired[j, :3] + Kp * (T_planned_desired[j, :3, 3] - p_planned_tool)  # eq 41
            w = V_desired[j, 3:] - Ko * _quat_error_vec(R_planned_tool, T_planned_desired[j, :3, :3])  # eq 42
            V_spatial = np.concatenate([v + _cross(p_planned_tool, w), w])  # spatial twist, planned frame
            if V_planned_c is not None:
                V_actual = Ad_c_planned[j] @ (V_spatial - (V_planned_c_left[j] if left else V_planned_c[j]))  # eq 44
            else:
                V_actual = Ad_c_planned_0 @ V_spatial  # eq 40
            V_hybrid = np.concatenate([V_actual[:3] + _cross(V_actual[3:], T_actual_tool[:3, 3]), V_actual[3:]])
            A, b = W6[:, None] * J, W6 * V_hybrid
        if lam2 is None:
            U_, s, Vt = np.linalg.svd(A, full_matrices=False)
            s_min = s[-1]
            lam2 = eps * eps * (1.0 - (s_min / eps) ** 2) if s_min < eps else 0.0
            qd = Vt.T @ ((U_.T @ b) * s / (s * s + lam2))
            return qd, s_min / s[0], Vt[-1], lam2
        # the same damped pseudo-inverse, A^T (A A^T + lam2 I)^-1 b
        return A.T @ np.linalg.solve(A @ A.T + lam2 * np.eye(A.shape[0]), b), None, None, lam2

    # --- RK4 at dt --------------------------------------------------------------
    Q = np.empty((n_steps + 1, n))
    QD = np.empty((n_steps + 1, n))
    C = np.empty(n_steps + 1)
    q = q_start.copy()
    h2 = 0.5 * dt
    for k in range(n_steps + 1):
        j = 2 * k
        k1, c, vmin, lam2 = rate(q, j)
        Q[k], QD[k], C[k] = q, k1, c
        if c < singular_cond:
            raise TrajectoryError(
                f"{singularity_kind(vmin)} singularity: Jacobian conditioning {c:.2e} at q = "
                f"{np.round(q, 3).tolist()} rad", t_s=k * dt, reason="singular", base="actual")
        rmax = float(np.max(np.abs(k1)))
        if rmax > max_joint_rate:
            raise TrajectoryError(
                f"joint rates reach {rmax:.2f} rad/s (limit {max_joint_rate:g} rad/s; conditioning {c:.2e}, "
                f"{singularity_kind(vmin)}): the path is at or near a singularity or out of reach",
                t_s=k * dt, reason="joint rates", base="actual")
        if progress is not None and (k % PROGRESS_EVERY == 0 or k == n_steps):
            progress(k, n_steps)
        if k == n_steps:
            break
        k2 = rate(q + h2 * k1, j + 1, lam2=lam2)[0]  # the step keeps the damping of its first stage
        k3 = rate(q + h2 * k2, j + 1, lam2=lam2)[0]
        k4 = rate(q + dt * k3, j + 2, True, lam2=lam2)[0]
        q = q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    # --- evaluation in the planned frame -------------------------------------------
    t = np.arange(n_steps + 1) * dt
    rec = slice(0, 2 * n_steps + 1, 2)
    Sd = TrajectorySamples(t, S.p[rec], S.R[rec], S.v[rec], S.w[rec], None if S.q is None else S.q[rec])
    T_actual_tool = robot.fk_batch(Q)
    T_planned_tool = T_true @ robot_true.fk_batch(Q)
    err = np.linalg.norm(T_planned_tool[:, :3, 3] - Sd.p, axis=1)
    oerr = rotation_angle(np.einsum("kij,klj->kil", T_planned_tool[:, :3, :3], Sd.R))
    T_c_rec = np.array(T_planned_c[rec])
    if mode == "position":
        cerr = np.linalg.norm(p_actual_desired[rec] - T_actual_tool[:, :3, 3], axis=1)
    else:
        p_est = np.einsum("kij,kj->ki", T_c_rec[:, :3, :3], T_actual_tool[:, :3, 3]) + T_c_rec[:, :3, 3]
        cerr = np.linalg.norm(p_est - Sd.p, axis=1)
    signal = calibration.signal(t) if mode == "velocity-space" else np.zeros((len(t), 6))
    if mode == "position":
        notes.append("position replanning (eqs 20-23): J_p^+ is a damped pseudo-inverse (the 6R arm is "
                     "redundant for position); the orientation is not controlled")
    return Simulation(mode, t, Q, QD, T_actual_tool, T_planned_tool, Sd, err, oerr, cerr, C, T_c_rec, signal, T_est,
                      T_true, dt, Kp, Ko, calibration if mode == "velocity-space" else None, tuple(notes))
