"""Replanning and kinematic control at a displaced base (paper sections 4 and 5.3, eqs 20-23 and 38-42).

The arm was planned at the ``planned`` base and stands at the ``actual`` base,
``T_planned_actual`` away (the paper's ``T_bb1``); the desired tool pose
``T_planned_desired(t)`` is given in the planned frame (the paper's
``p_bd``, ``R_bd``). With an estimate of ``T_planned_actual`` the controller
makes the tool follow it:

* **Position replanning** (section 4, eqs 20-23): the desired trajectory in the
  actual frame ``p_actual_desired = R^T (p_planned_desired - p)`` (eq 20, the
  paper's ``p_b1d``), its velocity ``R^T p_planned_desired_dot`` (eq 21), the
  open-loop joint rates (eq 22) and the closed-loop ones with ``K_p = 20 I 1/s``
  (eq 23). The 6R arm is redundant for a 3-D position, so ``J_p^{-1}`` is
  replaced by a **damped pseudo-inverse** (minimum-norm joint rates; the
  damping is zero away from singularities and rises smoothly near them), see
  :func:`damped_pinv`.
* **Full-pose kinematic control** (section 5.3, eqs 38-42): the desired twist in
  the planned frame (position loop ``K_p``, quaternion-error orientation loop
  ``K_o = 10``) carried into the actual frame with the adjoint
  ``Ad_{T_planned_c}^{-1}`` (eq 40); with a moving calibration frame
  ``T_planned_c(t)`` and its twist, eq 44.

Velocities called *hybrid* are ``[p_dot, omega]``, the tool-origin velocity and
the angular velocity in one frame's coordinates (what
:meth:`pipeline.robot.kinematics.SerialRobot.jacobian` gives); *spatial*
twists are ``[p_dot - omega x p, omega]``, the ones the adjoint
``Ad_T = [[R, skew(p) R], [0, R]]`` (eq 43) maps between frames. Glossary of
the paper's symbols: ``docs/replanning.md``.

Everything is a pure function of arrays (mm, rad, s); ``robot`` is any
:class:`pipeline.robot.kinematics.SerialRobot` (DH or URDF).
"""

from __future__ import annotations

import math

import numpy as np

from cameras.transforms import R_to_quat, adjoint, invert_T, quat_conjugate, quat_left, quat_multiply, quat_right
from pipeline.robot.kinematics import SerialRobot

__all__ = [
    "KP",
    "KO",
    "DAMPING_EPS_REL",
    "replan_position",
    "damped_pinv",
    "position_rates",
    "quat_left",
    "quat_right",
    "quaternion_error",
    "spatial_from_hybrid",
    "hybrid_from_spatial",
    "pose_rates",
]

#: Position gain K_p of eqs 23 and 41 (the paper's section 6), 1/s.
KP = 20.0
#: Orientation gain K_o of eq 42 (the paper's section 6), 1/s.
KO = 10.0
#: Damped pseudo-inverse: damping starts when the smallest singular value of
#: the (scaled) Jacobian falls below this fraction of the arm's reach (mm/rad).
DAMPING_EPS_REL = 0.02


# =========================================================================== #
# Section 4: position replanning (eqs 20-23)
# =========================================================================== #
def replan_position(T_planned_actual: np.ndarray, p_planned: np.ndarray, v_planned: np.ndarray | None = None):
    """The new desired trajectory in the actual frame (eqs 20-21).

    Parameters
    ----------
    T_planned_actual : (4, 4) float
        The (estimated) base displacement (the paper's ``T_bb1``).
    p_planned : (K, 3) or (3,) float, mm
        Desired tool origin in the planned frame (``p_bd``).
    v_planned : (K, 3) or (3,) float, mm/s, optional
        Its velocity (``p_bd_dot = J_p(theta_bd) theta_bd_dot``, eq 19).

    Returns
    -------
    p_actual : same shape as ``p_planned``, mm
        ``R^T (p_planned - p)`` with ``R``, ``p`` of ``T_planned_actual``
        (eq 20, ``p_b1d``).
    v_actual : same shape as ``v_planned``, mm/s, or None
        ``R^T v_planned`` (eq 21).
    """
    T = np.asarray(T_planned_actual, float)
    R, p = T[:3, :3], T[:3, 3]
    p_actual = (np.asarray(p_planned, float) - p) @ R
    v_actual = None if v_planned is None else np.asarray(v_planned, float) @ R
    return p_actual, v_actual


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
    robot: SerialRobot,
    q: np.ndarray,
    p_actual_desired: np.ndarray,
    v_actual_desired: np.ndarray,
    *,
    Kp: float = KP,
    closed_loop: bool = True,
    eps: float | None = None,
) -> np.ndarray:
    """Joint rates of the position replanning schemes (eq 22 open loop, eq 23 closed loop).

    ``q_dot = J_p^+(q) [v_actual_desired + K_p (p_actual_desired - p_actual_tool)]``
    (eq 23, the paper's ``theta_dot = J_p^-1 [p_b1d_dot + K_p (p_b1d - p_b1e)]``;
    without the bracket's second term: eq 22), with ``J_p^+`` the damped
    pseudo-inverse (:func:`damped_pinv`): the arm is redundant for position.

    Parameters
    ----------
    robot : SerialRobot
    q : (n,) float, rad
        Measured joint angles (encoders) at the actual base.
    p_actual_desired : (3,) float, mm
        The desired tool origin in the actual frame (eq 20, ``p_b1d``).
    v_actual_desired : (3,) float, mm/s
        Its velocity (eq 21, ``p_b1d_dot``).
    Kp : float, 1/s
    closed_loop : bool
        Eq 23 (True) or eq 22 (False).
    eps : float, optional
        Damping threshold, mm/rad (default 2 % of the reach).

    Returns
    -------
    q_dot : (n,) float, rad/s
    """
    T_actual_tool, J = robot.fk_jacobian(np.asarray(q, float))
    u = np.asarray(v_actual_desired, float).copy()
    if closed_loop:
        u += Kp * (np.asarray(p_actual_desired, float) - T_actual_tool[:3, 3])
    eps = DAMPING_EPS_REL * robot.reach_mm if eps is None else eps
    Jp, _, _ = damped_pinv(J[:3], eps=eps)
    return Jp @ u


# =========================================================================== #
# Section 5.3: full-pose kinematic control (eqs 38-42)
# =========================================================================== #
def quaternion_error(
    q_planned_actual: np.ndarray, q_actual_tool: np.ndarray, q_planned_desired: np.ndarray
) -> np.ndarray:
    """The error quaternion of eq 42, ``e_q = q_planned_actual * q_actual_tool * q_planned_desired^{-1}``
    (the paper's ``q_bb1 * q_b1e * q_bd^{-1}``).

    Parameters
    ----------
    q_planned_actual : (4,) float
        The base estimate's rotation (``q_bb1``, or ``q_c``), ``[w, x, y, z]``.
    q_actual_tool : (4,) float
        The measured tool orientation at the actual base (``q_b1e``).
    q_planned_desired : (4,) float
        The desired tool orientation in the planned frame (``q_bd``).

    Returns
    -------
    e_q : (4,) float
        Unit quaternion with ``w >= 0`` (the short way round). Its vector part
        ``e_qv = sin(a / 2) n`` where the estimated tool orientation in the
        planned frame is the desired one rotated by angle ``a`` about ``n``:
        ``R_planned_tool = exp(a n) R_planned_desired``.

    Notes
    -----
    With this (Hamilton) product order, ``omega = omega_desired - K_o e_qv``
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


def _quat_error_vec(R_planned_tool: np.ndarray, R_planned_desired: np.ndarray) -> np.ndarray:
    """Vector part of :func:`quaternion_error` from rotation matrices (w >= 0), fast."""
    E = R_planned_tool @ R_planned_desired.T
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
    robot: SerialRobot,
    q: np.ndarray,
    T_planned_c: np.ndarray,
    T_planned_desired: np.ndarray,
    V_planned_desired: np.ndarray,
    *,
    V_planned_c: np.ndarray | None = None,
    Kp: float = KP,
    Ko: float = KO,
    eps: float | None = None,
) -> np.ndarray:
    """Joint rates of the full-pose kinematic control (eqs 38-42; with ``V_planned_c`` eq 44).

    With ``T_planned_c`` the (estimated) base pose (the paper's ``T_bb1`` or
    ``T_c``), the tool pose the controller estimates in the planned frame is
    ``T_planned_tool = T_planned_c @ T_actual_tool`` (``T_be = T_c T_b1e``); the
    desired velocity in the planned frame is

    * ``v = p_desired_dot + K_p (p_desired - p_planned_tool)`` (eq 41),
    * ``omega = omega_desired - K_o e_qv`` with ``e_q`` of :func:`quaternion_error`
      (eq 42; for the sign see there);

    as a spatial twist it is carried into the actual frame by the adjoint,
    ``V_actual = Ad_{T_planned_c}^{-1} (V - V_planned_c)`` (eqs 40, 43-44;
    ``V_planned_c = 0`` when ``T_planned_c`` is constant), and
    ``q_dot = J^+(q) V_actual`` with the geometric Jacobian (hybrid
    velocities) and the damped pseudo-inverse.

    Parameters
    ----------
    robot : SerialRobot
    q : (n,) float, rad
        Measured joint angles at the actual base.
    T_planned_c : (4, 4) float
        The estimate ``T_planned_actual`` (eq 40) or the calibration frame ``T_c(t)`` (eq 44).
    T_planned_desired : (4, 4) float
        The desired tool pose in the planned frame (``T_bd``).
    V_planned_desired : (6,) float
        ``[p_dot (mm/s), omega (rad/s)]`` of the desired pose, planned frame (hybrid).
    V_planned_c : (6,) float, optional
        Spatial twist of the calibration frame, ``(d T_planned_c / dt) T_planned_c^{-1}``
        in the planned frame (eq 43, the paper's ``v_c``).
    Kp, Ko : float, 1/s
    eps : float, optional
        Damping threshold of the scaled Jacobian, mm/rad.

    Returns
    -------
    q_dot : (n,) float, rad/s
    """
    T_actual_tool, J = robot.fk_jacobian(np.asarray(q, float))
    T_planned_c = np.asarray(T_planned_c, float)
    T_planned_desired = np.asarray(T_planned_desired, float)
    V_desired = np.asarray(V_planned_desired, float)
    T_planned_tool = T_planned_c @ T_actual_tool
    v = V_desired[:3] + Kp * (T_planned_desired[:3, 3] - T_planned_tool[:3, 3])
    w = V_desired[3:] - Ko * _quat_error_vec(T_planned_tool[:3, :3], T_planned_desired[:3, :3])
    V_spatial = spatial_from_hybrid(T_planned_tool[:3, 3], np.concatenate([v, w]))
    if V_planned_c is not None:
        V_spatial = V_spatial - np.asarray(V_planned_c, float)
    V_actual = adjoint(invert_T(T_planned_c)) @ V_spatial  # Ad_{T_planned_c}^{-1} = Ad_{T_c_planned}
    V_actual_hybrid = hybrid_from_spatial(T_actual_tool[:3, 3], V_actual)
    L = max(0.5 * robot.reach_mm, 1.0)
    eps = DAMPING_EPS_REL * robot.reach_mm if eps is None else eps
    Jp, _, _ = damped_pinv(J, scale=np.array([1, 1, 1, L, L, L], float), eps=eps)
    return Jp @ V_actual_hybrid
