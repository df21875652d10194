"""Trajectory replanning and kinematic control at a displaced base (paper sections 4 and 5).

The arm was planned at the ``planned`` base (the world frame during planning)
and stands at the ``actual`` base, ``T_planned_actual`` (the paper's
``T_bb1``) away. Given an estimate of that transform (``result.json`` of
``basecal run``) or the calibration grid itself, the functions here make the
tool follow the planned trajectory in the world:

* **Position replanning** (section 4, eqs 20-23): the new desired trajectory
  in the actual frame ``p_b1d = R^T (p_bd - p)`` (eq 20), its velocity
  ``R^T p_bd_dot`` (eq 21), the open-loop joint rates (eq 22) and the
  closed-loop ones with ``K_p = 20 I 1/s`` (eq 23). The 6R arm is redundant
  for a 3-D position, so ``J_p^{-1}`` is replaced by a **damped
  pseudo-inverse** (minimum-norm joint rates; the damping is zero away from
  singularities and rises smoothly near them), see :func:`damped_pinv`.
* **Full-pose kinematic control** (section 5.3, eqs 38-42): the desired world
  twist (position loop ``K_p``, quaternion-error orientation loop ``K_o =
  10``) carried into the actual frame with the adjoint ``Ad_T^{-1}`` (eq 40).
* **Calibration and replanning in the velocity space** (sections 5.1-5.2,
  eqs 24-37, and eqs 43-44): a general continuous-Newton path solver
  (:class:`PathProblem`, :func:`assemble_DM`, :func:`newton_path`: the
  discretised linearisation ``Psi``, ``Gamma`` of eq 28, ``D_M`` of eq 29, the
  pseudo-inverse update of eq 30 with a line search for ``gamma_k``) and on it
  :func:`velocity_space_calibration`, the calibration control signal
  ``v_c(t) = (v_c, omega_c)`` over a horizon ``T`` that carries the grid
  poses ``[p; q]`` (eq 35's state) from their planned-frame values to their
  actual-frame values; ``T_c(t)`` integrated from it feeds the control law of
  eq 44.
* :func:`simulate`: a kinematic simulation of the arm at its *true* actual
  base following any of the schemes (``"none"``, ``"position"``, ``"pose"``,
  ``"velocity-space"``), joint rates integrated with RK4 at 1 ms (or finer),
  the tracking error measured in the world (planned) frame.

Frames and units follow ``docs/conventions.md``: mm, rad, s; ``T_a_b`` maps
frame b into frame a; twists ``[v, omega]``. Velocities called *hybrid* are
``[p_dot, omega]``, the tool-origin velocity and the angular velocity in one
frame's coordinates (what :func:`pipeline.robot.kinematics.jacobian` gives);
*spatial* twists are ``[p_dot - omega x p, omega]``, the ones the adjoint
``Ad_T = [[R, skew(p) R], [0, R]]`` (eq 43) maps between frames.

Everything is a pure function or a frozen result object; nothing here reads or
writes files (see :mod:`synth.app.replan_cmd`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from cameras.transforms import (
    R_to_quat,
    adjoint,
    exp_so3,
    invert_T,
    make_T,
    quat_conjugate,
    quat_multiply,
    skew,
)
from pipeline.robot.kinematics import DHRobot, fk_batch, reach_mm
from pipeline.replanning.trajectory import (
    DEFAULT_R_PLANNED_TOOL,
    SINGULAR_COND,
    Trajectory,
    TrajectoryError,
    TrajectorySamples,
    check_reachable,
    default_seed,
    fk_jacobian,
    singularity_kind,
)

__all__ = [
    "KP",
    "KO",
    "BETA",
    "MODES",
    "TrajectoryError",
    # position replanning
    "replan_position",
    "damped_pinv",
    "position_rates",
    # pose control
    "quat_left",
    "quat_right",
    "quaternion_error",
    "spatial_from_hybrid",
    "hybrid_from_spatial",
    "pose_rates",
    # continuous-Newton path solver
    "PathProblem",
    "NewtonPathResult",
    "propagate",
    "linearise",
    "assemble_DM",
    "newton_path",
    # velocity-space calibration
    "grid_state",
    "grid_poses",
    "jbar",
    "velocity_space_step",
    "velocity_space_problem",
    "VelocitySpaceCalibration",
    "velocity_space_calibration",
    "batch_grid_estimate",
    "virtual_grid",
    # simulation
    "Simulation",
    "simulate",
    "settling_time",
]

#: Position gain K_p of eqs 23 and 41 (the paper's section 6), 1/s.
KP = 20.0
#: Orientation gain K_o of eq 42 (the paper's section 6), 1/s.
KO = 10.0
#: The paper's continuous-Newton gain beta (section 6); the first trial step
#: of the line search for gamma_k (eq 30) is 1 (a full Gauss-Newton step),
#: halved until the error norm falls.
BETA = 0.75
#: Simulation modes of :func:`simulate`.
MODES = ("none", "position", "pose", "velocity-space")

#: Damped pseudo-inverse: damping starts when the smallest singular value of
#: the (scaled) Jacobian falls below this fraction of the arm's reach (mm/rad).
DAMPING_EPS_REL = 0.02
#: Largest joint rate the simulation accepts before it reports the trajectory
#: (a singularity or an unreachable pose drives the rates up), rad/s.
MAX_JOINT_RATE = 5.0


# =========================================================================== #
# Section 4: position replanning (eqs 20-23)
# =========================================================================== #
def replan_position(T_planned_actual: np.ndarray, p_planned: np.ndarray, v_planned: np.ndarray | None = None):
    """The new desired trajectory in the actual frame (eqs 20-21).

    Parameters
    ----------
    T_planned_actual : (4, 4) float
        The (estimated) base displacement ``T_bb1``.
    p_planned : (K, 3) or (3,) float, mm
        Desired tool origin ``p_bd`` in the planned frame.
    v_planned : (K, 3) or (3,) float, mm/s, optional
        Its velocity ``p_bd_dot`` (``J_p(theta_bd) theta_bd_dot``, eq 19).

    Returns
    -------
    p_actual : same shape as ``p_planned``, mm
        ``p_b1d = R_bb1^T (p_bd - p_bb1)`` (eq 20).
    v_actual : same shape as ``v_planned``, mm/s, or None
        ``p_b1d_dot = R_bb1^T p_bd_dot`` (eq 21).
    """
    T = np.asarray(T_planned_actual, float)
    R, p = T[:3, :3], T[:3, 3]
    p_a = (np.asarray(p_planned, float) - p) @ R
    v_a = None if v_planned is None else np.asarray(v_planned, float) @ R
    return p_a, v_a


def damped_pinv(J: np.ndarray, scale: np.ndarray | None = None, eps: float = 1.0, lam_max: float | None = None):
    """Damped (singularity-robust) pseudo-inverse of a Jacobian.

    With ``W = diag(scale)`` and the SVD ``W J = U S V^T``,
    ``J^+ = V diag(s / (s^2 + lam^2)) U^T W`` where
    ``lam^2 = lam_max^2 (1 - (s_min / eps)^2)`` when ``s_min < eps`` and 0
    otherwise (Nakamura-Hanafusa / Maciejewski). Away from singularities it is
    the Moore-Penrose pseudo-inverse (minimum-norm joint rates for the
    redundant 3 x 6 position Jacobian, the inverse for the 6 x 6 one).

    Parameters
    ----------
    J : (m, n) float
    scale : (m,) float, optional
        Row weights (e.g. a length on the angular rows so that mm and rad balance).
    eps : float
        Smallest singular value (of ``W J``) below which damping starts.
    lam_max : float, optional
        Damping at a singularity (default ``eps``).

    Returns
    -------
    J_pinv : (n, m) float
    s_min : float
        Smallest singular value of ``W J``.
    lam : float
        The damping used.
    """
    J = np.asarray(J, float)
    W = np.ones(J.shape[0]) if scale is None else np.asarray(scale, float)
    U, s, Vt = np.linalg.svd(W[:, None] * J, full_matrices=False)
    s_min = float(s[-1])
    lam_max = eps if lam_max is None else lam_max
    lam2 = lam_max**2 * (1.0 - (s_min / eps) ** 2) if s_min < eps else 0.0
    inv = s / (s**2 + lam2)
    return (Vt.T * inv) @ U.T * W[None, :], s_min, math.sqrt(lam2)


def position_rates(
    robot: DHRobot,
    q: np.ndarray,
    p_actual_desired: np.ndarray,
    v_actual_desired: np.ndarray,
    *,
    Kp: float = KP,
    closed_loop: bool = True,
    eps: float | None = None,
) -> np.ndarray:
    """Joint rates of the position replanning schemes (eq 22 open loop, eq 23 closed loop).

    ``theta_dot = J_p^+(theta) [p_b1d_dot + K_p (p_b1d - p_b1e)]`` (eq 23;
    without the bracket's second term: eq 22), with ``J_p^+`` the damped
    pseudo-inverse (:func:`damped_pinv`): the arm is redundant for position.

    Parameters
    ----------
    robot : DHRobot
    q : (n,) float, rad
        Measured joint angles (encoders) at the actual base.
    p_actual_desired : (3,) float, mm
        ``p_b1d`` (eq 20).
    v_actual_desired : (3,) float, mm/s
        ``p_b1d_dot`` (eq 21).
    Kp : float, 1/s
    closed_loop : bool
        Eq 23 (True) or eq 22 (False).
    eps : float, optional
        Damping threshold, mm/rad (default 2 % of the reach).

    Returns
    -------
    q_dot : (n,) float, rad/s
    """
    T, J = fk_jacobian(robot, np.asarray(q, float))
    u = np.asarray(v_actual_desired, float).copy()
    if closed_loop:
        u += Kp * (np.asarray(p_actual_desired, float) - T[:3, 3])
    eps = DAMPING_EPS_REL * reach_mm(robot) if eps is None else eps
    Jp, _, _ = damped_pinv(J[:3], eps=eps)
    return Jp @ u


# =========================================================================== #
# Section 5.3: full-pose kinematic control (eqs 38-42)
# =========================================================================== #
def quat_left(a: np.ndarray) -> np.ndarray:
    """(4, 4) matrix of the left product: ``quat_left(a) @ b == a * b`` (Hamilton, ``[w, x, y, z]``)."""
    w, x, y, z = np.asarray(a, float)
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def quat_right(b: np.ndarray) -> np.ndarray:
    """(4, 4) matrix of the right product: ``quat_right(b) @ a == a * b``."""
    w, x, y, z = np.asarray(b, float)
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def quaternion_error(
    q_planned_actual: np.ndarray, q_actual_tool: np.ndarray, q_planned_desired: np.ndarray
) -> np.ndarray:
    """The error quaternion of eq 42, ``e_q = q_bb1 * q_b1e * q_bd^{-1}``.

    Parameters
    ----------
    q_planned_actual : (4,) float
        ``q_bb1`` (the estimate, or ``q_c``), ``[w, x, y, z]``.
    q_actual_tool : (4,) float
        ``q_b1e``, the measured tool orientation at the actual base.
    q_planned_desired : (4,) float
        ``q_bd``, the desired tool orientation in the planned frame.

    Returns
    -------
    e_q : (4,) float
        Unit quaternion with ``w >= 0`` (the short way round). Its vector part
        ``e_qv = sin(a / 2) n`` where the estimated world orientation is the
        desired one rotated by angle ``a`` about ``n`` (planned frame):
        ``R_be = exp(a n) R_bd``.

    Notes
    -----
    With this (Hamilton) product order, ``omega = omega_bd - K_o e_qv``
    drives ``e_qv`` to zero (``d a / dt = -K_o sin(a / 2)``); the paper's
    ``+ K_o e_qv`` is the same law written with the conjugate error
    ``q_bd * (q_bb1 * q_b1e)^{-1}``. :func:`pose_rates` uses the stable sign.
    """
    e = quat_multiply(quat_multiply(np.asarray(q_planned_actual, float), np.asarray(q_actual_tool, float)),
                      quat_conjugate(np.asarray(q_planned_desired, float)))
    e = e / np.linalg.norm(e)
    return -e if e[0] < 0 else e


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` of two 3-vectors (np.cross has a large per-call overhead)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _quat_error_vec(R_be: np.ndarray, R_bd: np.ndarray) -> np.ndarray:
    """Vector part of :func:`quaternion_error` from rotation matrices (w >= 0), fast."""
    E = R_be @ R_bd.T
    w = 0.5 * math.sqrt(max(1.0 + E[0, 0] + E[1, 1] + E[2, 2], 0.0))
    if w < 1e-6:  # 180 degrees away: fall back on the general conversion
        return R_to_quat(E)[1:]
    return np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) / (4.0 * w)


def spatial_from_hybrid(p: np.ndarray, V_hybrid: np.ndarray) -> np.ndarray:
    """Spatial twist ``[p_dot - omega x p, omega]`` of a frame at origin ``p`` (mm)
    from its hybrid velocity ``[p_dot, omega]`` (mm/s, rad/s), same coordinates.

    Parameters
    ----------
    p : (3,) float, mm
    V_hybrid : (6,) float

    Returns
    -------
    V_spatial : (6,) float
    """
    V = np.asarray(V_hybrid, float)
    return np.concatenate([V[:3] + np.cross(p, V[3:]), V[3:]])


def hybrid_from_spatial(p: np.ndarray, V_spatial: np.ndarray) -> np.ndarray:
    """Inverse of :func:`spatial_from_hybrid`: ``[v + omega x p, omega]``."""
    V = np.asarray(V_spatial, float)
    return np.concatenate([V[:3] + np.cross(V[3:], p), V[3:]])


def pose_rates(
    robot: DHRobot,
    q: np.ndarray,
    T_planned_c: np.ndarray,
    T_planned_desired: np.ndarray,
    V_planned_desired: np.ndarray,
    *,
    V_c: np.ndarray | None = None,
    Kp: float = KP,
    Ko: float = KO,
    eps: float | None = None,
) -> np.ndarray:
    """Joint rates of the full-pose kinematic control (eqs 38-42; with ``V_c`` eq 44).

    With ``T_c`` the (estimated) base pose, the estimated world tool pose is
    ``T_be = T_c T_b1e``; the desired world velocity is

    * ``v_be = p_bd_dot + K_p (p_bd - R_c p_b1e - p_c)`` (eq 41),
    * ``omega_be = omega_bd - K_o e_qv``, ``e_q = q_c * q_b1e * q_bd^{-1}`` (eq 42;
      sign: see :func:`quaternion_error`);

    as a spatial twist it is carried into the actual frame by the adjoint,
    ``V_b1e = Ad_{T_c}^{-1} (V_be - V_c)`` (eqs 40, 43-44; ``V_c = 0`` when
    ``T_c`` is constant), and ``theta_dot = J^+(theta) V_b1e`` with the
    geometric Jacobian (hybrid velocities) and the damped pseudo-inverse.

    Parameters
    ----------
    robot : DHRobot
    q : (n,) float, rad
        Measured joint angles at the actual base.
    T_planned_c : (4, 4) float
        ``T_bb1`` (eq 40) or ``T_c(t)`` (eq 44).
    T_planned_desired : (4, 4) float
        ``T_bd``, the desired tool pose in the planned frame.
    V_planned_desired : (6,) float
        ``[p_bd_dot (mm/s), omega_bd (rad/s)]``, planned frame (hybrid).
    V_c : (6,) float, optional
        Spatial twist of ``T_c``, ``(d T_c / dt) T_c^{-1}`` in the planned frame (eq 43).
    Kp, Ko : float, 1/s
    eps : float, optional
        Damping threshold of the scaled Jacobian, mm/rad.

    Returns
    -------
    q_dot : (n,) float, rad/s
    """
    T, J = fk_jacobian(robot, np.asarray(q, float))
    Tc = np.asarray(T_planned_c, float)
    Td = np.asarray(T_planned_desired, float)
    Vd = np.asarray(V_planned_desired, float)
    T_be = Tc @ T
    v_w = Vd[:3] + Kp * (Td[:3, 3] - T_be[:3, 3])
    w_w = Vd[3:] - Ko * _quat_error_vec(T_be[:3, :3], Td[:3, :3])
    Vs = spatial_from_hybrid(T_be[:3, 3], np.concatenate([v_w, w_w]))
    if V_c is not None:
        Vs = Vs - np.asarray(V_c, float)
    Vs_b1 = adjoint(invert_T(Tc)) @ Vs  # Ad_{T_c}^{-1} = Ad_{T_c^{-1}}
    Vh_b1 = hybrid_from_spatial(T[:3, 3], Vs_b1)
    L = max(0.5 * reach_mm(robot), 1.0)
    eps = DAMPING_EPS_REL * reach_mm(robot) if eps is None else eps
    Jp, _, _ = damped_pinv(J, scale=np.array([1, 1, 1, L, L, L], float), eps=eps)
    return Jp @ Vh_b1


# =========================================================================== #
# Section 5.1: the continuous-Newton path solver (eqs 25-30)
# =========================================================================== #
StepFn = Callable[[np.ndarray, np.ndarray, float, bool], tuple]


@dataclass(frozen=True, eq=False)
class PathProblem:
    """A two-point path problem ``x_dot = f(x, u)``, ``x(0) = x0``, find ``u`` with ``x(T) = x_d`` (eq 25).

    The input is piecewise constant over ``M`` intervals of length ``h``
    (``T = M h``): ``U`` is (M, n_u). ``step(x, u, h, jac)`` advances one
    interval and returns ``x_next`` and, when ``jac`` is True, also the
    discretised linearisation of eq 28: ``Psi = d x_next / d x`` (n_x, n_x)
    and ``Gamma = d x_next / d u`` (n_x, n_u).

    Attributes
    ----------
    x0, x_d : (n_x,) float
        Initial and desired final state.
    n_u : int
    M : int
    h : float, s
    step : callable
    weights : (n_x,) float, optional
        The error is ``e = weights * (x(T) - x_d)`` (default all 1).
    """

    x0: np.ndarray
    x_d: np.ndarray
    n_u: int
    M: int
    h: float
    step: StepFn
    weights: np.ndarray | None = None

    @property
    def horizon(self) -> float:
        """``T = M h``, s."""
        return self.M * self.h

    @classmethod
    def from_ode(cls, f, dfdx, dfdu, x0, x_d, n_u, M, h, *, n_sub: int = 4, weights=None) -> "PathProblem":
        """A problem from the continuous dynamics, integrated by RK4 with ``n_sub`` sub-steps.

        ``Psi`` and ``Gamma`` are obtained by integrating the variational
        equations ``d Phi_x/dt = A Phi_x``, ``d Phi_u/dt = A Phi_u + B``
        (``A = df/dx``, ``B = df/du``, the linearisation of eq 28) with the
        same RK4 steps, which makes them the exact derivatives of the
        discrete map (RK methods commute with linearisation); for ``A`` and
        ``B`` constant over the interval they are the paper's
        ``e^{A h}`` and ``int_0^h e^{A s} ds B`` to RK4 accuracy.

        Parameters
        ----------
        f : callable ``(x, u) -> (n_x,)``
        dfdx : callable ``(x, u) -> (n_x, n_x)``
        dfdu : callable ``(x, u) -> (n_x, n_u)``
        x0, x_d : (n_x,) float
        n_u, M : int
        h : float, s
        n_sub : int
            RK4 sub-steps per interval.
        weights : (n_x,) float, optional
        """
        nx = len(x0)

        def step(x, u, hh, jac):
            d = hh / n_sub
            if not jac:
                for _ in range(n_sub):
                    k1 = f(x, u)
                    k2 = f(x + 0.5 * d * k1, u)
                    k3 = f(x + 0.5 * d * k2, u)
                    k4 = f(x + d * k3, u)
                    x = x + d / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                return (x,)
            Px = np.eye(nx)
            Pu = np.zeros((nx, n_u))

            def g(x_, Px_, Pu_):
                A = dfdx(x_, u)
                return f(x_, u), A @ Px_, A @ Pu_ + dfdu(x_, u)

            for _ in range(n_sub):
                a1 = g(x, Px, Pu)
                a2 = g(x + 0.5 * d * a1[0], Px + 0.5 * d * a1[1], Pu + 0.5 * d * a1[2])
                a3 = g(x + 0.5 * d * a2[0], Px + 0.5 * d * a2[1], Pu + 0.5 * d * a2[2])
                a4 = g(x + d * a3[0], Px + d * a3[1], Pu + d * a3[2])
                x = x + d / 6.0 * (a1[0] + 2 * a2[0] + 2 * a3[0] + a4[0])
                Px = Px + d / 6.0 * (a1[1] + 2 * a2[1] + 2 * a3[1] + a4[1])
                Pu = Pu + d / 6.0 * (a1[2] + 2 * a2[2] + 2 * a3[2] + a4[2])
            return x, Px, Pu

        return cls(np.asarray(x0, float), np.asarray(x_d, float), int(n_u), int(M), float(h), step,
                   None if weights is None else np.asarray(weights, float))


def propagate(problem: PathProblem, U: np.ndarray) -> np.ndarray:
    """States at the interval ends, ``x(k h)`` for k = 0..M: ``x = F(x0, u)``.

    Parameters
    ----------
    problem : PathProblem
    U : (M, n_u) float

    Returns
    -------
    X : (M + 1, n_x) float
    """
    U = np.asarray(U, float).reshape(problem.M, problem.n_u)
    X = np.empty((problem.M + 1, len(problem.x0)))
    X[0] = problem.x0
    for k in range(problem.M):
        X[k + 1] = problem.step(X[k], U[k], problem.h, False)[0]
    return X


def linearise(problem: PathProblem, U: np.ndarray) -> tuple[np.ndarray, list, np.ndarray]:
    """The discretised linearisation along ``U`` (eq 28).

    Returns
    -------
    X : (M + 1, n_x) float
    Psi : list of M (n_x, n_x) arrays (dense, or scipy sparse where the step returns one)
        ``Psi(k)``: ``delta x(k + 1) = Psi(k) delta x(k) + Gamma(k) delta u(k)``.
    Gamma : (M, n_x, n_u) float
    """
    U = np.asarray(U, float).reshape(problem.M, problem.n_u)
    nx = len(problem.x0)
    X = np.empty((problem.M + 1, nx))
    Psi = []
    Gam = np.empty((problem.M, nx, problem.n_u))
    X[0] = problem.x0
    for k in range(problem.M):
        X[k + 1], P, Gam[k] = problem.step(X[k], U[k], problem.h, True)
        Psi.append(P)
    return X, Psi, Gam


def assemble_DM(Psi: np.ndarray, Gamma: np.ndarray) -> np.ndarray:
    """The matrix ``D_M`` of eq 29, ``delta x(M) = D_M delta u``.

    ``D_M = [Psi(M-1)...Psi(1) Gamma(0), ..., Psi(M-1) Gamma(M-2), Gamma(M-1)]``.

    Parameters
    ----------
    Psi : sequence of M (n_x, n_x) arrays (dense or scipy sparse)
    Gamma : (M, n_x, n_u) float

    Returns
    -------
    D_M : (n_x, M n_u) float
        Columns grouped by interval: ``D_M[:, k n_u:(k+1) n_u]`` acts on ``u(k)``.
    """
    M, nx, nu = Gamma.shape
    D = np.empty((nx, M * nu))
    P = np.eye(nx)
    for k in range(M - 1, -1, -1):
        D[:, k * nu:(k + 1) * nu] = P @ Gamma[k]
        P = np.asarray(P @ Psi[k])
    return D


def _pinv_apply(D: np.ndarray, e: np.ndarray, rcond: float) -> np.ndarray:
    """``D^+ e`` (Moore-Penrose) through the eigen-decomposition of the smaller Gram matrix.

    ``D^+ = D^T (D D^T)^+`` (or ``(D^T D)^+ D^T``); singular values below
    ``rcond`` times the largest are cut (eigenvalues below ``rcond^2``), so
    ``rcond`` must stay above ~1e-7 (the Gram matrix's rounding).
    """
    if D.shape[0] <= D.shape[1]:
        lam, V = np.linalg.eigh(D @ D.T)
        keep = lam > rcond**2 * lam[-1]
        return D.T @ (V[:, keep] @ ((V[:, keep].T @ e) / lam[keep]))
    lam, V = np.linalg.eigh(D.T @ D)
    keep = lam > rcond**2 * lam[-1]
    return V[:, keep] @ ((V[:, keep].T @ (D.T @ e)) / lam[keep])


@dataclass(frozen=True)
class NewtonPathResult:
    """Outcome of :func:`newton_path`.

    Attributes
    ----------
    U : (M, n_u) float
        The input found.
    X : (M + 1, n_x) float
        The states along it.
    error : (n_x,) float
        Final (weighted) error ``e = weights * (x(T) - x_d)``.
    error_norms : (k + 1,) float
        ``||e||`` at the start and after each accepted iteration (strictly falling).
    gammas : (k,) float
        The line-search step ``gamma_k`` of each iteration.
    iterations : int
    converged : bool
    reason : str
    """

    U: np.ndarray
    X: np.ndarray
    error: np.ndarray
    error_norms: np.ndarray
    gammas: np.ndarray
    iterations: int
    converged: bool
    reason: str


def newton_path(
    problem: PathProblem,
    U0: np.ndarray | None = None,
    *,
    gamma0: float = 1.0,
    shrink: float = 0.5,
    max_iter: int = 50,
    atol: float = 1e-12,
    xtol: float = 1e-11,
    rcond: float = 1e-6,
) -> NewtonPathResult:
    """Solve a :class:`PathProblem` by the discretised continuous Newton method (eqs 27-30).

    Each iteration linearises along the current input, assembles ``D_M``
    (eq 29, the Frechet derivative of ``F(x0, .)``) and updates
    ``u(k+1) = u(k) - gamma_k D_M^+ e(k)`` (eq 30) with the Moore-Penrose
    pseudo-inverse (singular values below ``rcond`` times the largest cut:
    ``D_M`` is rank-deficient when the final state lies on a manifold, as
    the rigid grid motion of the velocity-space calibration does). The line
    search takes ``gamma_k = gamma0 shrink^j`` for the smallest j that lowers
    ``||e||`` (Armijo condition on ``||e||^2``), so the error norm falls
    monotonically; for a least-squares problem (``x_d`` not reachable) the
    iteration converges to a stationary point of ``||e||^2``.

    Parameters
    ----------
    problem : PathProblem
    U0 : (M, n_u) float, optional
        Start (default zero: the paper's ``u(0) = 0``).
    gamma0 : float
        First trial step (1: a full Gauss-Newton step).
    shrink : float
        Line-search factor in (0, 1).
    max_iter : int
    atol : float
        Converged when ``||e|| <= atol`` ...
    xtol : float
        ... or when an iteration moves ``x(T)`` by less than ``xtol`` (max-norm).
    rcond : float
        Relative cut-off of the pseudo-inverse.

    Returns
    -------
    NewtonPathResult
    """
    M, nu = problem.M, problem.n_u
    U = np.zeros((M, nu)) if U0 is None else np.array(U0, float).reshape(M, nu)
    w = np.ones(len(problem.x0)) if problem.weights is None else problem.weights

    def err(X):
        return w * (X[-1] - problem.x_d)

    X = propagate(problem, U)
    e = err(X)
    norms = [float(np.linalg.norm(e))]
    gammas: list[float] = []
    converged, reason = False, f"not converged in {max_iter} iterations"
    if norms[0] <= atol:
        return NewtonPathResult(U, X, e, np.array(norms), np.array(gammas), 0, True, "initial error within atol")
    it = 0
    for it in range(1, max_iter + 1):
        _, Psi, Gam = linearise(problem, U)
        D = w[:, None] * assemble_DM(Psi, Gam)
        dU = _pinv_apply(D, e, rcond).reshape(M, nu)
        pred = float(np.linalg.norm(D @ dU.ravel()) ** 2)  # decrease of ||e||^2 per unit gamma, to first order x2
        E2 = norms[-1] ** 2
        gamma = gamma0
        accepted = False
        for _ in range(60):
            U_new = U - gamma * dU
            X_new = propagate(problem, U_new)
            e_new = err(X_new)
            E2_new = float(e_new @ e_new)
            if E2_new < E2 and E2_new <= E2 - 1e-4 * gamma * pred:
                accepted = True
                break
            gamma *= shrink
        if not accepted:
            it -= 1
            converged, reason = True, "stationary: no step along -D_M^+ e lowers the error (least-squares optimum)"
            break
        moved = float(np.max(np.abs(X_new[-1] - X[-1])))
        U, X, e = U_new, X_new, e_new
        norms.append(math.sqrt(E2_new))
        gammas.append(gamma)
        if norms[-1] <= atol:
            converged, reason = True, "error within atol"
            break
        if moved <= xtol:
            converged, reason = True, "final state moved less than xtol"
            break
    return NewtonPathResult(U, X, e, np.array(norms), np.array(gammas), it, converged, reason)


# =========================================================================== #
# Section 5.2: calibration in the velocity space (eqs 33-37)
# =========================================================================== #
def grid_state(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Stack grid poses into the state of eq 35, ``x = [p_1; q_1; ...; p_N; q_N]``.

    Parameters
    ----------
    p : (N, 3) float, mm
    q : (N, 4) float, ``[w, x, y, z]``

    Returns
    -------
    x : (7 N,) float
    """
    return np.hstack([np.asarray(p, float), np.asarray(q, float)]).ravel()


def grid_poses(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`grid_state`: ``(p (N, 3) mm, q (N, 4))``."""
    X = np.asarray(x, float).reshape(-1, 7)
    return X[:, :3].copy(), X[:, 3:].copy()


def _Jq_T(q: np.ndarray) -> np.ndarray:
    """``J_q^T(q)`` (4, 3) with ``q_dot = 1/2 J_q^T(q) omega`` for ``omega`` in the fixed frame."""
    w, x, y, z = q
    return np.array([[-x, -y, -z], [w, z, -y], [-z, w, x], [y, -x, w]])


def jbar(x: np.ndarray) -> np.ndarray:
    """The stacked Jacobian ``J-bar`` of eq 35: ``x_dot = J-bar(x) v_c``.

    ``v_c = [v_c; omega_c]``: the velocity of grid point 1 and the angular
    velocity (both in the fixed frame the state is expressed in) of the
    rigid grid motion; block i is ``[[I, (p_1 - p_i) x], [0, 1/2 J_q^T(q_i)]]``.

    Parameters
    ----------
    x : (7 N,) float

    Returns
    -------
    J : (7 N, 6) float
    """
    P, Q = grid_poses(x)
    N = len(P)
    J = np.zeros((7 * N, 6))
    for i in range(N):
        J[7 * i:7 * i + 3, :3] = np.eye(3)
        J[7 * i:7 * i + 3, 3:] = skew(P[0] - P[i])
        J[7 * i + 3:7 * i + 7, 3:] = 0.5 * _Jq_T(Q[i])
    return J


def _rodrigues(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For a rotation vector phi: ``R = exp(phi)``, the left Jacobian ``J_l(phi)``,
    the quaternion ``dq = [cos(t/2), sin(t/2) phi/t]`` and ``d dq / d phi`` (4, 3)."""
    t = float(np.linalg.norm(phi))
    K = skew(phi)
    K2 = K @ K
    if t < 1e-2:
        t2 = t * t
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0  # sin t / t
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0  # (1 - cos t) / t^2
        c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0  # (t - sin t) / t^3
        s = 0.5 - t2 / 48.0 + t2 * t2 / 3840.0  # sin(t/2) / t
        ds = -1.0 / 24.0 + t2 / 960.0 - t2 * t2 / 107520.0  # s'(t) / t
    else:
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t**2
        c = (t - math.sin(t)) / t**3
        s = math.sin(0.5 * t) / t
        ds = (0.5 * t * math.cos(0.5 * t) - math.sin(0.5 * t)) / t**3
    R = np.eye(3) + a * K + b * K2
    Jl = np.eye(3) + b * K + c * K2
    dq = np.concatenate([[math.cos(0.5 * t)], s * phi])
    ddq = np.empty((4, 3))
    ddq[0] = -0.5 * s * phi
    ddq[1:] = s * np.eye(3) + ds * np.outer(phi, phi)
    return R, Jl, dq, ddq


def velocity_space_step(x: np.ndarray, u: np.ndarray, h: float, jac: bool = True):
    """One interval of eq 35 with a constant ``v_c = u``, in closed form, with eq 28's matrices.

    The grid moves rigidly: point 1 by ``v h``, every point about it by
    ``R = exp(omega h)``, every orientation by ``dq = exp_q(omega h)``:
    ``p_i' = p_1 + v h + R (p_i - p_1)``, ``q_i' = dq * q_i``. The system is
    affine in ``x`` for a constant ``u`` (``A = d(J-bar v_c)/dx`` depends on
    ``omega`` only), so ``Psi = e^{A h}`` exactly (the paper's eq 28);
    ``Gamma`` is the exact derivative (``B = J-bar(x)`` varies along the
    interval as the points move, which the paper's ``int e^{A s} ds B(kh)``
    freezes).

    Parameters
    ----------
    x : (7 N,) float
    u : (6,) float
        ``[v_c (mm/s), omega_c (rad/s)]``.
    h : float, s
    jac : bool

    Returns
    -------
    x_next : (7 N,) float
    Psi : (7 N, 7 N) scipy sparse array (with ``jac``)
    Gamma : (7 N, 6) float (with ``jac``)
    """
    X = np.asarray(x, float).reshape(-1, 7)
    N = len(X)
    P, Q = X[:, :3], X[:, 3:]
    v, w = np.asarray(u[:3], float), np.asarray(u[3:], float)
    R, Jl, dq, ddq = _rodrigues(w * h)
    p1 = P[0]
    D = P - p1
    RD = D @ R.T
    Xn = np.empty_like(X)
    Xn[:, :3] = p1 + v * h + RD
    Lq = quat_left(dq)
    Xn[:, 3:] = Q @ Lq.T
    if not jac:
        return (Xn.ravel(),)
    nx = 7 * N
    Psi = _vs_psi(N, R, Lq)
    Gam = np.zeros((N, 7, 6))
    Gam[:, :3, :3] = h * np.eye(3)
    S = np.zeros((N, 3, 3))  # skew(R d_i)
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -RD[:, 2], RD[:, 1], -RD[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = RD[:, 2], -RD[:, 1], RD[:, 0]
    Gam[:, :3, 3:] = -h * (S @ Jl)
    w_, x_, y_, z_ = Q[:, 0], Q[:, 1], Q[:, 2], Q[:, 3]
    Rq = np.stack([np.stack([w_, -x_, -y_, -z_], 1), np.stack([x_, w_, z_, -y_], 1),
                   np.stack([y_, -z_, w_, x_], 1), np.stack([z_, y_, -x_, w_], 1)], 1)  # quat_right(q_i)
    Gam[:, 3:, 3:] = h * (Rq @ ddq)
    Gam = Gam.reshape(nx, 6)
    return Xn.ravel(), Psi, Gam


def _vs_psi(N: int, R: np.ndarray, Lq: np.ndarray):
    """``Psi`` of :func:`velocity_space_step` as a sparse (7 N, 7 N) matrix."""
    from scipy.sparse import csr_array

    rows, cols, vals = [], [], []
    b3 = np.arange(3)
    r3, c3 = np.repeat(b3, 3), np.tile(b3, 3)
    b4 = np.arange(4)
    r4, c4 = np.repeat(b4, 4), np.tile(b4, 4)
    IR = (np.eye(3) - R).ravel()
    for i in range(N):
        r = 7 * i
        if i == 0:
            rows.append(b3); cols.append(b3); vals.append(np.ones(3))  # noqa: E702
        else:
            rows += [r + r3, r + r3]
            cols += [r + c3, c3]
            vals += [R.ravel(), IR]
        rows.append(r + 3 + r4); cols.append(r + 3 + c4); vals.append(Lq.ravel())  # noqa: E702
    return csr_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(7 * N, 7 * N))


def _align_quats(q_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Flip the sign of rows of ``q`` (N, 4) to agree (positive dot) with ``q_ref`` (N, 4)."""
    q = np.array(q, float)
    s = np.sign(np.sum(q * q_ref, axis=1))
    s[s == 0] = 1.0
    return q * s[:, None]


def _kabsch(p0: np.ndarray, pd: np.ndarray) -> np.ndarray:
    """``G`` (4, 4) minimising ``sum |G p0_i - pd_i|^2`` (closed form)."""
    c0, cd = p0.mean(axis=0), pd.mean(axis=0)
    H = (p0 - c0).T @ (pd - cd)
    U, _, Vt = np.linalg.svd(H)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ S @ U.T
    return make_T(R, cd - R @ c0)


def velocity_space_problem(
    p_planned: np.ndarray,
    q_planned: np.ndarray,
    p_actual: np.ndarray,
    q_actual: np.ndarray,
    *,
    horizon: float = 5.0,
    n_intervals: int = 50,
    quat_weight: float = 1.0,
) -> PathProblem:
    """The velocity-space calibration as a :class:`PathProblem` (eqs 35-36).

    State ``x`` = the grid poses stacked (eq 35); ``x0 = x_{0,grid}`` the
    poses measured at the planned base, ``x_d = x_{d,grid}`` those measured
    at the actual base (quaternion signs aligned with the closed-form
    estimate so that the error is the short way round); input ``v_c``,
    piecewise constant over ``n_intervals`` of ``horizon / n_intervals`` s.

    Parameters
    ----------
    p_planned, p_actual : (N, 3) float, mm
        Grid points in the planned frame (robot at the planned base) and in
        the actual frame (robot at the actual base).
    q_planned, q_actual : (N, 4) float
        Tool orientations there, ``[w, x, y, z]``.
    horizon : float, s
        ``T`` of eqs 31-34.
    n_intervals : int
        ``M``.
    quat_weight : float
        Weight of the quaternion rows of the error (1: the paper's unweighted
        state, which mixes mm and unit quaternions; positions dominate).

    Returns
    -------
    PathProblem
    """
    p0 = np.asarray(p_planned, float)
    pd = np.asarray(p_actual, float)
    q0 = np.asarray(q_planned, float)
    qd = np.asarray(q_actual, float)
    N = len(p0)
    if N < 3 or p0.shape != (N, 3) or pd.shape != (N, 3) or q0.shape != (N, 4) or qd.shape != (N, 4):
        raise ValueError(f"need matching (N, 3) positions and (N, 4) quaternions with N >= 3; got "
                         f"{p0.shape}, {q0.shape}, {pd.shape}, {qd.shape}")
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    qd = qd / np.linalg.norm(qd, axis=1, keepdims=True)
    G = _kabsch(p0, pd)
    qG = R_to_quat(G[:3, :3])
    qd = _align_quats(np.array([quat_multiply(qG, q) for q in q0]), qd)
    weights = np.tile(np.r_[np.ones(3), np.full(4, math.sqrt(quat_weight))], N)
    return PathProblem(grid_state(p0, q0), grid_state(pd, qd), 6, int(n_intervals), float(horizon) / n_intervals,
                       velocity_space_step, weights)


def batch_grid_estimate(
    p_planned: np.ndarray,
    q_planned: np.ndarray,
    p_actual: np.ndarray,
    q_actual: np.ndarray,
    *,
    quat_weight: float = 1.0,
    max_iter: int = 100,
) -> tuple[np.ndarray, float, int]:
    """Batch least squares of the velocity-space cost: the rigid motion ``G`` minimising
    ``sum_i |G p0_i - pd_i|^2 + w |q_G * q0_i - qd_i|^2``.

    The same cost as the final error of :func:`velocity_space_problem` (which
    :func:`velocity_space_calibration` minimises through ``v_c``), solved
    directly by Gauss-Newton on SE(3) (left perturbations) from the
    closed-form (Kabsch) estimate.

    Parameters
    ----------
    p_planned, q_planned, p_actual, q_actual
        As in :func:`velocity_space_problem`.
    quat_weight : float
    max_iter : int

    Returns
    -------
    T_planned_actual : (4, 4) float
        ``G^{-1}``: the grid moves by ``G = T_actual_planned`` from its
        planned-frame poses to its actual-frame poses.
    cost : float
        The cost at the optimum, mm^2.
    iterations : int
    """
    p0 = np.asarray(p_planned, float)
    pd = np.asarray(p_actual, float)
    q0 = np.asarray(q_planned, float) / np.linalg.norm(q_planned, axis=1, keepdims=True)
    qd = np.asarray(q_actual, float) / np.linalg.norm(q_actual, axis=1, keepdims=True)
    G = _kabsch(p0, pd)
    qd = _align_quats(np.array([quat_multiply(R_to_quat(G[:3, :3]), q) for q in q0]), qd)
    sw = math.sqrt(quat_weight)
    N = len(p0)

    def resid(G):
        qG = R_to_quat(G[:3, :3])
        pp = p0 @ G[:3, :3].T + G[:3, 3]
        qq = np.array([quat_multiply(qG, q) for q in q0])
        return pp, qq, np.concatenate([(pp - pd).ravel(), sw * (qq - qd).ravel()])

    pp, qq, r = resid(G)
    it = 0
    for it in range(1, max_iter + 1):
        J = np.zeros((7 * N, 6))
        for i in range(N):
            J[3 * i:3 * i + 3, :3] = np.eye(3)
            J[3 * i:3 * i + 3, 3:] = -skew(pp[i])
            J[3 * N + 4 * i:3 * N + 4 * i + 4, 3:] = sw * 0.5 * quat_right(qq[i])[:, 1:]
        d = -np.linalg.lstsq(J, r, rcond=None)[0]
        G = make_T(exp_so3(d[3:]), d[:3]) @ G
        pp, qq, r = resid(G)
        if np.max(np.abs(d)) < 1e-15 * max(1.0, float(np.max(np.abs(G[:3, 3])))):
            break
    return invert_T(G), float(r @ r), it


@dataclass(frozen=True, eq=False)
class VelocitySpaceCalibration:
    """The calibration control signal and the frame ``T_c(t)`` it integrates to (eqs 31-37, 43).

    The grid state ``x(t) = G(t) x0`` moves rigidly with the twist ``v_c``
    (eq 35) from its planned-frame poses ``x0`` to its actual-frame poses
    ``x_d``; it is the grid seen from a calibration frame
    ``T_c(t) = G(t)^{-1}`` (``T_planned_c``) that travels from the planned
    base (``T_c(0) = I``) to the actual base (``T_c(T) = T_bb1``, eqs 31-34).

    Attributes
    ----------
    horizon_s : float
        ``T``, s.
    t_knots : (M + 1,) float, s
    U : (M, 6) float
        ``v_c`` on each interval: ``[v_c (mm/s), omega_c (rad/s)]``, the velocity
        of grid point 1 and the angular velocity of the grid motion.
    G : (M + 1, 4, 4) float
        ``G(t_k)``: ``x(t_k) = G(t_k) x0``.
    p_ref : (3,) float, mm
        Grid point 1 at t = 0 (the reference point of ``v_c``).
    problem : PathProblem
    newton : NewtonPathResult
    """

    horizon_s: float
    t_knots: np.ndarray
    U: np.ndarray
    G: np.ndarray
    p_ref: np.ndarray
    problem: PathProblem
    newton: NewtonPathResult

    @property
    def T_planned_actual(self) -> np.ndarray:
        """``T_c(T)`` (4, 4): the calibrated ``T_bb1``."""
        return invert_T(self.G[-1])

    def _index(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, float))
        tc = np.clip(t, 0.0, self.horizon_s)
        h = self.problem.h
        k = np.minimum((tc / h).astype(int), self.problem.M - 1)
        return k, tc - k * h

    def signal(self, t: np.ndarray) -> np.ndarray:
        """``v_c(t)`` (K, 6) (zero outside ``[0, T)``): the paper's Fig. 5 (a), (b)."""
        t = np.atleast_1d(np.asarray(t, float))
        k, _ = self._index(t)
        out = self.U[k].copy()
        out[(t < 0) | (t >= self.horizon_s)] = 0.0
        return out

    def grid_motion(self, t: np.ndarray, side: str = "right") -> tuple[np.ndarray, np.ndarray]:
        """``G(t)`` (K, 4, 4) and its spatial twist ``(dG/dt) G^{-1}`` (K, 6), planned frame.

        Parameters
        ----------
        t : (K,) float, s
        side : {"right", "left"}
            Which one-sided value of the (piecewise-constant) twist to return
            at a knot (``G`` itself is continuous).
        """
        t = np.atleast_1d(np.asarray(t, float))
        k, tau = self._index(t)
        Gk = self.G[k]
        U = self.U[k]
        p1k = np.einsum("kij,j->ki", Gk[:, :3, :3], self.p_ref) + Gk[:, :3, 3]
        R = _exp_so3_batch(U[:, 3:] * tau[:, None])
        p1 = p1k + U[:, :3] * tau[:, None]
        S = np.zeros((len(t), 4, 4))
        S[:, :3, :3] = R
        S[:, :3, 3] = p1 - np.einsum("kij,kj->ki", R, p1k)
        S[:, 3, 3] = 1.0
        G = S @ Gk
        # the twist: on [t_k, t_k+1) the interval's v_c; at a knot the side asked for
        h = self.problem.h
        kk = np.floor((t + (1e-9 * h if side == "right" else -1e-9 * h)) / h).astype(int)
        inside = (kk >= 0) & (kk < self.problem.M)
        Uv = np.where(inside[:, None], self.U[np.clip(kk, 0, self.problem.M - 1)], 0.0)
        V = np.concatenate([Uv[:, :3] - np.cross(Uv[:, 3:], p1), Uv[:, 3:]], axis=1)
        return G, V

    def T_c(self, t: np.ndarray) -> np.ndarray:
        """``T_c(t) = G(t)^{-1}`` (K, 4, 4), ``T_planned_c``."""
        G, _ = self.grid_motion(t)
        return _invert_T_batch(G)

    def twist_c(self, t: np.ndarray, side: str = "right") -> tuple[np.ndarray, np.ndarray]:
        """``T_c(t)`` (K, 4, 4) and its spatial twist ``(dT_c/dt) T_c^{-1}`` (K, 6), planned frame.

        ``(dT_c/dt) T_c^{-1} = -Ad_{T_c} ((dG/dt) G^{-1})``: the ``v_c`` of
        eqs 43-44 as the controller needs it (``side`` as in :meth:`grid_motion`).
        """
        G, VG = self.grid_motion(t, side)
        Tc = _invert_T_batch(G)
        return Tc, -np.einsum("kij,kj->ki", _adjoint_batch(Tc), VG)


def _exp_so3_batch(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) of rotation vectors (K, 3), rad (Rodrigues)."""
    t = np.linalg.norm(phi, axis=1)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t**2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t**2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    K = np.zeros((len(phi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _invert_T_batch(T: np.ndarray) -> np.ndarray:
    """Inverses (K, 4, 4) of rigid transforms (K, 4, 4)."""
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("kij,kj->ki", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _adjoint_batch(T: np.ndarray) -> np.ndarray:
    """:func:`cameras.transforms.adjoint` of (K, 4, 4) transforms: (K, 6, 6)."""
    R, p = T[:, :3, :3], T[:, :3, 3]
    P = np.zeros((len(T), 3, 3))
    P[:, 0, 1], P[:, 0, 2], P[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    P[:, 1, 0], P[:, 2, 0], P[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    Ad = np.zeros((len(T), 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, :3, 3:] = P @ R
    Ad[:, 3:, 3:] = R
    return Ad


def velocity_space_calibration(
    p_planned: np.ndarray,
    q_planned: np.ndarray,
    p_actual: np.ndarray,
    q_actual: np.ndarray,
    *,
    horizon: float = 5.0,
    n_intervals: int = 50,
    quat_weight: float = 1.0,
    **newton_kwargs,
) -> VelocitySpaceCalibration:
    """Calibrate ``T_bb1`` in the velocity space (eqs 33-37).

    Builds :func:`velocity_space_problem` and solves it with
    :func:`newton_path` from ``v_c = 0`` (eq 37 is eq 30 for this system);
    the grid motion at the knots is integrated alongside in closed form.

    Parameters
    ----------
    p_planned, q_planned, p_actual, q_actual
        As in :func:`velocity_space_problem`.
    horizon : float, s
    n_intervals : int
    quat_weight : float
    **newton_kwargs
        Passed to :func:`newton_path`.

    Returns
    -------
    VelocitySpaceCalibration
    """
    prob = velocity_space_problem(p_planned, q_planned, p_actual, q_actual, horizon=horizon,
                                  n_intervals=n_intervals, quat_weight=quat_weight)
    res = newton_path(prob, **newton_kwargs)
    p_ref = prob.x0[:3].copy()
    G = np.empty((prob.M + 1, 4, 4))
    G[0] = np.eye(4)
    for k in range(prob.M):
        u = res.U[k]
        p1k = G[k][:3, :3] @ p_ref + G[k][:3, 3]
        R = exp_so3(u[3:] * prob.h)
        G[k + 1] = make_T(R, p1k + u[:3] * prob.h - R @ p1k) @ G[k]
    t = np.arange(prob.M + 1) * prob.h
    return VelocitySpaceCalibration(float(horizon), t, res.U, G, p_ref, prob, res)


def virtual_grid(
    T_planned_actual: np.ndarray,
    p_planned: np.ndarray,
    R_planned_tool: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A virtual calibration grid (the paper's section 6.2): poses at both bases from a transform.

    Parameters
    ----------
    T_planned_actual : (4, 4) float
        The displacement that generates the actual-frame poses.
    p_planned : (N, 3) float, mm
        Grid points in the planned frame (e.g. ``pipeline.defaults.default_grid(18)``,
        the paper's 18 points, or a dataset's ``grid``).
    R_planned_tool : (3, 3) float, optional
        Tool orientation at every point (default identity, tool z up, as
        ``pipeline.defaults.DEFAULT_R_PLANNED_TOOL``).

    Returns
    -------
    p_planned : (N, 3) float, mm
    q_planned : (N, 4) float
    p_actual : (N, 3) float, mm
        ``T_bb1^{-1} p_planned``.
    q_actual : (N, 4) float
    """
    R_planned_tool = DEFAULT_R_PLANNED_TOOL if R_planned_tool is None else R_planned_tool
    p0 = np.asarray(p_planned, float)
    T_ap = invert_T(np.asarray(T_planned_actual, float))
    q0 = np.tile(R_to_quat(np.asarray(R_planned_tool, float)), (len(p0), 1))
    pd = p0 @ T_ap[:3, :3].T + T_ap[:3, 3]
    qd = np.tile(R_to_quat(T_ap[:3, :3] @ np.asarray(R_planned_tool, float)), (len(p0), 1))
    return p0, q0, pd, qd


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
    T_world_tool : (K, 4, 4) float
        The executed tool pose in the world, ``T_true @ fk_true(q)``.
    desired : TrajectorySamples
        The planned trajectory at ``t`` (world frame).
    error_mm : (K,) float
        World-frame position error ``|p_executed - p_bd|``, mm.
    orientation_error_rad : (K,) float
        Angle of ``R_executed R_bd^T``, rad.
    controller_error_mm : (K,) float
        The error the controller sees: ``|T_c p_b1e - p_bd|`` (position mode:
        ``|p_b1d - p_b1e|``), mm.
    cond : (K,) float
        Jacobian conditioning along the run (:func:`pipeline.replanning.trajectory.conditioning`).
    T_c : (K, 4, 4) float
        The base pose the controller used (``T_hat``, identity for ``"none"``,
        ``T_c(t)`` for ``"velocity-space"``).
    v_c : (K, 6) float
        The calibration control signal (``"velocity-space"``), else zeros.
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
    T_world_tool: np.ndarray
    desired: TrajectorySamples
    error_mm: np.ndarray
    orientation_error_rad: np.ndarray
    controller_error_mm: np.ndarray
    cond: np.ndarray
    T_c: np.ndarray
    v_c: np.ndarray
    T_planned_actual_est: np.ndarray
    T_planned_actual_true: np.ndarray
    dt: float
    Kp: float
    Ko: float
    calibration: VelocitySpaceCalibration | None = None
    notes: tuple = field(default_factory=tuple)

    def metrics(self, settle_mm: float = 1.0, steady_from: float | None = None) -> dict:
        """Tracking figures in the world frame.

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


def _rot_angles(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    # arccos loses precision near 0: use the antisymmetric part there
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = 0.5 * np.linalg.norm(v, axis=1)
    return np.arctan2(s, np.clip(c, -1.0, 1.0))


def simulate(
    robot: DHRobot,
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
    robot_true: DHRobot | None = None,
    precheck: bool = True,
    precheck_dt: float = 0.05,
    singular_cond: float = SINGULAR_COND,
    max_joint_rate: float = MAX_JOINT_RATE,
) -> Simulation:
    """Simulate the arm at its true actual base following a replanning scheme.

    The controller knows only the joint angles (encoders), the planned
    trajectory and its estimate of the base (``T_hat``, or ``T_c(t)``); the
    true base ``T_true`` only decides where the tool really is in the world.
    Joint rates are integrated by classical RK4 with step ``dt`` (1 ms or
    finer); the world-frame error is recorded at every step.

    Modes:

    * ``"none"``: no replanning, the planned program (pose control as if the
      arm stood at the planned base, ``T_hat = I``): the world error is the
      base displacement's effect on the tool;
    * ``"position"``: eqs 20-23 (``closed_loop=False``: eq 22), damped pseudo-inverse;
    * ``"pose"``: eqs 38-42 with ``T_hat``;
    * ``"velocity-space"``: eq 44 with ``T_c(t)`` and ``v_c(t)`` of ``calibration``.

    Parameters
    ----------
    robot : DHRobot
        The controller's model.
    traj : Trajectory
        The planned trajectory (planned / world frame).
    mode : str
    T_planned_actual_est : (4, 4) float, optional
        ``T_hat`` (modes position, pose; kept as the reference for ``"none"``,
        whose controller uses the identity); default identity. Ignored in
        ``"velocity-space"``, where it is ``calibration.T_planned_actual``.
    T_planned_actual_true : (4, 4) float, optional
        Where the arm really stands (default ``T_hat``, or ``T_c(T)``).
    calibration : VelocitySpaceCalibration, optional
        Required for ``"velocity-space"``.
    q0 : {"planned", "replanned"} or (n,) float, optional
        Initial joint angles: the planned program's first configuration (IK
        at the planned base; default for ``"none"`` and ``"velocity-space"``,
        whose calibration starts at ``T_c(0) = I``), the replanned one (IK of
        the first desired pose at the estimated actual base; default for
        ``"position"`` and ``"pose"``), or given.
    t_end : float, s, optional
        Default ``traj.duration``.
    dt : float, s
        Integration step, at most 1 ms.
    Kp, Ko : float, 1/s
    closed_loop : bool
        Position mode: eq 23 (True) or eq 22.
    robot_true : DHRobot, optional
        The real arm (default ``robot``): its forward kinematics gives the executed pose.
    precheck : bool
        Before integrating, follow the replanned path with IK every
        ``precheck_dt`` s (:func:`pipeline.replanning.trajectory.check_reachable`) and
        report unreachable poses and singularities with their time.
    singular_cond : float
        Conditioning below which the run stops as singular.
    max_joint_rate : float, rad/s
        Joint rate above which the run stops.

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
    Td = S.T
    Vd = np.hstack([S.v, S.w])
    if mode == "none":
        Tc_grid = np.broadcast_to(np.eye(4), (len(th), 4, 4))
        Vc_grid = None
    elif mode in ("position", "pose"):
        Tc_grid = np.broadcast_to(T_est, (len(th), 4, 4))
        Vc_grid = None
    else:
        Tc_grid, Vc_grid = calibration.twist_c(th, "right")
        Vc_left = calibration.twist_c(th, "left")[1]  # the last RK4 stage of a step ends an interval
    T_model = np.eye(4) if mode == "none" else T_est  # the base the replanned path is checked from

    # --- start configuration and the reachability / singularity pre-check -------
    seed = default_seed(robot)
    if q0 is None:
        q0 = "planned" if mode in ("none", "velocity-space") else "replanned"
    planned_check = None
    if isinstance(q0, str):
        if q0 not in ("planned", "replanned"):
            raise ValueError(f"q0 must be 'planned', 'replanned' or joint angles, got {q0!r}")
        if S.q is not None and q0 == "planned":
            q_start = np.array(S.q[0])
        else:
            base_T = np.eye(4) if q0 == "planned" else T_model
            planned_check = check_reachable(robot, traj.sample(np.array([0.0])), base_T, q0=seed,
                                            base="planned" if q0 == "planned" else "actual",
                                            position_only=False, singular_cond=singular_cond)
            q_start = planned_check.q[0]
    else:
        q_start = np.asarray(q0, float).reshape(n)
    if precheck:
        if mode == "velocity-space":
            check_reachable(robot, traj, calibration.T_c, dt=precheck_dt, t_end=t_end, q0=q_start, base="actual",
                            singular_cond=singular_cond)
        else:
            check_reachable(robot, traj, T_model, dt=precheck_dt, t_end=t_end, q0=q_start,
                            base="planned" if mode == "none" else "actual",
                            position_only=(mode == "position"), singular_cond=singular_cond)

    # --- the controller ---------------------------------------------------------
    L = max(0.5 * reach_mm(robot), 1.0)
    eps = DAMPING_EPS_REL * reach_mm(robot)
    W6 = np.array([1.0, 1.0, 1.0, L, L, L])
    if mode == "position":
        p_ad, v_ad = replan_position(T_est, S.p, S.v)  # eqs 20-21
    if Vc_grid is not None:
        AdInv = _adjoint_batch(_invert_T_batch(np.asarray(Tc_grid)))
    else:
        AdInv1 = adjoint(invert_T(Tc_grid[0]))

    def rate(q, j, left=False, lam2=None):
        """Joint rates at stage time index j; with ``lam2`` None an SVD gives the damping
        and the conditioning, else the damped normal equations are solved with ``lam2``."""
        T, J = fk_jacobian(robot, q)
        if mode == "position":
            u = v_ad[j] + (Kp * (p_ad[j] - T[:3, 3]) if closed_loop else 0.0)  # eq 23 (eq 22)
            A, b = J[:3], u
        else:
            Tc = Tc_grid[j]
            Rc, pc = Tc[:3, :3], Tc[:3, 3]
            p_be = Rc @ T[:3, 3] + pc
            R_be = Rc @ T[:3, :3]
            v_w = Vd[j, :3] + Kp * (Td[j, :3, 3] - p_be)  # eq 41
            w_w = Vd[j, 3:] - Ko * _quat_error_vec(R_be, Td[j, :3, :3])  # eq 42
            Vs = np.concatenate([v_w + _cross(p_be, w_w), w_w])  # spatial twist, planned frame
            if Vc_grid is not None:
                Vs_b1 = AdInv[j] @ (Vs - (Vc_left[j] if left else Vc_grid[j]))  # eq 44
            else:
                Vs_b1 = AdInv1 @ Vs  # eq 40
            Vh = np.concatenate([Vs_b1[:3] + _cross(Vs_b1[3:], T[:3, 3]), Vs_b1[3:]])
            A, b = W6[:, None] * J, W6 * Vh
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
        if k == n_steps:
            break
        k2 = rate(q + h2 * k1, j + 1, lam2=lam2)[0]  # the step keeps the damping of its first stage
        k3 = rate(q + h2 * k2, j + 1, lam2=lam2)[0]
        k4 = rate(q + dt * k3, j + 2, True, lam2=lam2)[0]
        q = q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    # --- world-frame evaluation ---------------------------------------------------
    t = np.arange(n_steps + 1) * dt
    rec = slice(0, 2 * n_steps + 1, 2)
    Sd = TrajectorySamples(t, S.p[rec], S.R[rec], S.v[rec], S.w[rec], None if S.q is None else S.q[rec])
    T_at = fk_batch(robot, Q)
    T_wt = T_true @ fk_batch(robot_true, Q)
    err = np.linalg.norm(T_wt[:, :3, 3] - Sd.p, axis=1)
    oerr = _rot_angles(np.einsum("kij,klj->kil", T_wt[:, :3, :3], Sd.R))
    Tc_rec = np.array(Tc_grid[rec])
    if mode == "position":
        cerr = np.linalg.norm(p_ad[rec] - T_at[:, :3, 3], axis=1)
    else:
        p_est = np.einsum("kij,kj->ki", Tc_rec[:, :3, :3], T_at[:, :3, 3]) + Tc_rec[:, :3, 3]
        cerr = np.linalg.norm(p_est - Sd.p, axis=1)
    vc = calibration.signal(t) if mode == "velocity-space" else np.zeros((len(t), 6))
    if mode == "position":
        notes.append("position replanning (eqs 20-23): J_p^+ is a damped pseudo-inverse (the 6R arm is "
                     "redundant for position); the orientation is not controlled")
    return Simulation(mode, t, Q, QD, T_at, T_wt, Sd, err, oerr, cerr, C, Tc_rec, vc, T_est, T_true, dt, Kp, Ko,
                      calibration if mode == "velocity-space" else None, tuple(notes))

