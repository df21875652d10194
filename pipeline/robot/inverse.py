"""Inverse kinematics of any :class:`pipeline.robot.serial.SerialRobot`: damped least squares with restarts.

:func:`ik` (a tool pose) and :func:`ik_position` (a tool origin, with or
without an orientation) run one solver (:func:`_ik`): a Levenberg-Marquardt
descent on the pose error (:func:`pose_error`, :func:`_lm_solve`), kept inside
the joint limits by an active set (:func:`_damped_step`) where a free descent
leaves them, from ``q0`` and then from restarts drawn in the limits; the
outcome is an :class:`IKResult`, or an :class:`IKError` carrying the best
attempt. :func:`wrap_angles` wraps joint angles into ``(-pi, pi]``. Only the
robot interface is used (``fk``, ``fk_points``, ``jacobian``,
``joint_limits``, ``revolute``, ``reach_mm``), so DH and URDF arms alike.

Part of :mod:`pipeline.robot.kinematics` until it was split by idea; it
re-exports these names (``from pipeline.robot.kinematics import ik`` as
before). Pure numpy; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cameras.transforms import check_rigid, log_so3
from pipeline.robot.serial import SerialRobot

__all__ = [
    "IKResult",
    "IKError",
    "wrap_angles",
    "pose_error",
    "ik",
    "ik_position",
]

#: IK: extra damped steps taken once within tolerance (a margin against rounding).
_POLISH_STEPS = 2
#: IK: a start is abandoned after this many accepted steps in a row that each
#: lowered the squared residual by less than ``_STALL_REL`` (relative).
_STALL_STEPS = 8
_STALL_REL = 1e-6


def wrap_angles(q: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) into ``(-pi, pi]``, element-wise; any shape."""
    q = np.asarray(q, dtype=float)
    w = np.pi - np.mod(np.pi - q, 2.0 * np.pi)
    # rounding can land exactly on -pi (e.g. q just above -pi): send it to +pi
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`ik`.

    Attributes
    ----------
    q : (n,) float, rad
        Joint angles, wrapped into ``(-pi, pi]`` (unless a joint limit needs
        otherwise).
    position_error_mm : float
        ``|p_target - p(q)|`` of the tool origin, mm.
    orientation_error_rad : float
        Angle of ``R_target @ R(q)^T``, rad (0 for a position-only solve).
    iterations : int
        Damped-least-squares iterations spent, over all starts.
    converged : bool
        Both errors within tolerance (always True unless
        ``raise_on_failure=False``).
    """

    q: np.ndarray
    position_error_mm: float
    orientation_error_rad: float
    iterations: int
    converged: bool


class IKError(RuntimeError):
    """The IK found no joint configuration reaching the target.

    Attributes
    ----------
    result : IKResult
        The best attempt (``converged`` False): how far it stayed.
    """

    def __init__(self, message: str, result: IKResult):
        super().__init__(message)
        self.result = result


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """6-vector ``[p_target - p, log(R_target @ R^T)]`` (mm, rad), base frame.

    Its derivative along a joint motion ``dq`` is ``-J @ dq`` to first order
    (``J`` from :func:`jacobian`), which the IK uses.
    """
    T_target = np.asarray(T_target, dtype=float)
    T = np.asarray(T, dtype=float)
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T[:3, 3]
    e[3:] = log_so3(T_target[:3, :3] @ T[:3, :3].T)
    return e


def _limits(robot: SerialRobot) -> np.ndarray | None:
    """The robot's joint limits for the IK: None when there are none (or none is finite)."""
    lim = robot.joint_limits
    if lim is None or not np.any(np.isfinite(lim)):
        return None
    return np.asarray(lim, dtype=float)


def _wrap_joints(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """Revolute joints wrapped into ``(-pi, pi]``; prismatic ones (mm) as they are."""
    return np.where(robot.revolute, wrap_angles(q), q)


def _joint_distance(robot: SerialRobot, q: np.ndarray, q0: np.ndarray) -> float:
    return float(np.linalg.norm(_wrap_joints(robot, q - q0)))


def _finish_angles(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """Wrap into (-pi, pi]; where that leaves a joint's limits, try the 2pi shifts."""
    qw = _wrap_joints(robot, q)
    lim = _limits(robot)
    if lim is None:
        return qw
    out = qw.copy()
    for i in range(len(q)):
        for cand in (qw[i], qw[i] + 2 * np.pi, qw[i] - 2 * np.pi, q[i]):
            if lim[i, 0] <= cand <= lim[i, 1]:
                out[i] = cand
                break
    return out


def _within_limits(robot: SerialRobot, q: np.ndarray) -> bool:
    lim = _limits(robot)
    return lim is None or bool(np.all((q >= lim[:, 0]) & (q <= lim[:, 1])))


def _start_range(lim: np.ndarray | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the IK draws its restarts: the joint limits, ``(-pi, pi)`` where a joint has none."""
    if lim is None:
        return np.full(n, -np.pi), np.full(n, np.pi)
    return np.where(np.isfinite(lim[:, 0]), lim[:, 0], -np.pi), np.where(np.isfinite(lim[:, 1]), lim[:, 1], np.pi)


def _damped_step(JtJ: np.ndarray, g: np.ndarray, damping: float, q: np.ndarray, lim: np.ndarray | None) -> np.ndarray:
    """Solve ``(J^T J + damping I) dq = J^T r``; joints at a limit that the step
    would push further out are frozen (an active set) and the rest re-solved."""
    n = len(g)
    free = np.ones(n, dtype=bool)
    dq = np.zeros(n)
    for _ in range(n):
        idx = np.flatnonzero(free)
        if idx.size == 0:
            return np.zeros(n)
        dq = np.zeros(n)
        dq[idx] = np.linalg.solve(JtJ[np.ix_(idx, idx)] + damping * np.eye(idx.size), g[idx])
        if lim is None:
            return dq
        out = free & (((q <= lim[:, 0]) & (dq < 0)) | ((q >= lim[:, 1]) & (dq > 0)))
        if not out.any():
            return dq
        free &= ~out
    return dq


def _lm_solve(
    robot: SerialRobot,
    T_target: np.ndarray,
    q_start: np.ndarray,
    use_rot: bool,
    w_rot: float,
    tol_mm: float,
    tol_rad: float,
    max_iter: int,
    use_limits: bool = True,
) -> tuple[np.ndarray, float, float, int]:
    """One Levenberg-Marquardt descent; returns (q, pos_err_mm, rot_err_rad, iterations).

    With ``use_limits`` the iterates are kept inside the joint limits (a
    projected, active-set descent); without, the limits are ignored.
    """
    lim = _limits(robot) if use_limits else None
    n = robot.n_joints
    rows = slice(0, 6) if use_rot else slice(0, 3)
    W = np.array([1.0, 1.0, 1.0, w_rot, w_rot, w_rot])[rows]

    def residual(q: np.ndarray) -> tuple[np.ndarray, float, float]:
        e = pose_error(T_target, robot.fk(q)) if use_rot else np.concatenate(
            [T_target[:3, 3] - robot.fk_points(q), np.zeros(3)]
        )
        pe = float(np.linalg.norm(e[:3]))
        re = float(np.linalg.norm(e[3:]))
        return e[rows] * W, pe, re

    q = np.clip(q_start, lim[:, 0], lim[:, 1]) if lim is not None else q_start.copy()
    r, pe, re = residual(q)
    cost = float(r @ r)
    mu = 1e-3
    it = 0
    polish = 0  # steps taken after reaching the tolerance, for a safety margin
    slow = 0  # consecutive accepted steps that hardly lowered the cost
    while it < max_iter:
        if pe <= tol_mm and re <= tol_rad:
            if polish >= _POLISH_STEPS or (pe <= 1e-3 * tol_mm and re <= 1e-3 * tol_rad):
                break
            polish += 1
        if slow >= _STALL_STEPS:
            break
        J = robot.jacobian(q)[rows] * W[:, None]
        JtJ = J.T @ J
        g = J.T @ r
        scale = max(float(np.trace(JtJ)) / n, 1e-12)
        improved = False
        while it < max_iter:
            it += 1
            dq = _damped_step(JtJ, g, mu * scale, q, lim)
            q_new = q + dq
            if lim is not None:
                q_new = np.clip(q_new, lim[:, 0], lim[:, 1])
            r_new, pe_new, re_new = residual(q_new)
            cost_new = float(r_new @ r_new)
            if cost_new < cost:
                slow = slow + 1 if cost_new > (1.0 - _STALL_REL) * cost else 0
                q, r, pe, re, cost = q_new, r_new, pe_new, re_new, cost_new
                mu = max(mu / 3.0, 1e-12)
                improved = True
                break
            mu *= 4.0
            if mu > 1e8 or (polish and mu > 1.0):
                break
        if not improved:
            break  # stalled: a local minimum of the residual (or out of iterations)
    return q, pe, re, it


def ik(
    robot: SerialRobot,
    T_base_tool_target: np.ndarray,
    q0: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-6,
    tol_rad: float = 1e-8,
    max_iter: int = 200,
    restarts: int = 12,
    rng: np.random.Generator | int | None = None,
    raise_on_failure: bool = True,
) -> IKResult:
    """Numerical inverse kinematics for a tool pose.

    Damped least squares (Levenberg-Marquardt) on the 6-D pose error
    ``[p_target - p(q), log(R_target R(q)^T)]``, with the rotation part
    weighted by a length (half the arm's reach) so that mm and rad balance.
    The first start is ``q0`` (or, without it, zero / the middle of the
    joint limits); when it fails, ``restarts`` further starts drawn uniformly
    from the joint limits (or ``(-pi, pi]``) with ``rng`` are tried and, of
    those that converge, the one closest to ``q0`` (in wrapped joint
    distance) is returned (without ``q0``: the first that converges). With
    joint limits each start descends freely first and, when that lands
    outside the limits, again within them (projected, active-set steps).

    Without ``q0`` the branch (shoulder, elbow, wrist flip) is whichever the
    descent falls into, and may differ between neighbouring targets; pass the
    previous solution as ``q0`` for a consistent branch along a path.

    Parameters
    ----------
    robot : SerialRobot
        A DH or URDF robot.
    T_base_tool_target : (4, 4) float, mm
        The wanted tool pose in the robot's base frame.
    q0 : (n,) float, rad, optional
        Start and preferred solution (e.g. the current configuration).
    tol_mm : float
        Tolerance on the tool-origin position error, mm.
    tol_rad : float
        Tolerance on the tool orientation error, rad.
    max_iter : int
        Iterations per start.
    restarts : int
        Extra starts tried when the first one fails.
    rng : numpy.random.Generator or int or None
        Source of the restart configurations; ``None`` means a fixed seed
        (0), so that the result is deterministic.
    raise_on_failure : bool
        When False, return the best attempt with ``converged=False``
        instead of raising.

    Returns
    -------
    IKResult
        ``q`` (n,) rad wrapped into ``(-pi, pi]``; errors of ``fk(robot, q)``.

    Raises
    ------
    IKError
        No start reached the target; the message gives how far the best
        attempt stayed (mm and rad), the error carries it as ``.result``.
    ValueError
        ``T_base_tool_target`` is not rigid, or ``q0`` has the wrong shape.
    """
    return _ik(robot, T_base_tool_target, q0, False, tol_mm, tol_rad, max_iter, restarts, rng, raise_on_failure)


def _ik(
    robot: SerialRobot,
    T_base_tool_target: np.ndarray,
    q0: np.ndarray | None,
    position_only: bool,
    tol_mm: float,
    tol_rad: float,
    max_iter: int,
    restarts: int,
    rng: np.random.Generator | int | None,
    raise_on_failure: bool,
) -> IKResult:
    """The solver behind :func:`ik` and :func:`ik_position` (``position_only``: 3-D error)."""
    T_target = check_rigid(T_base_tool_target, "T_base_tool_target")
    n = robot.n_joints
    if q0 is not None:
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (n,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0 must be a finite array of shape ({n},), got {q0.shape}")
    if tol_mm <= 0 or tol_rad <= 0:
        raise ValueError("tol_mm and tol_rad must be positive")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(0 if rng is None else rng)
    use_rot = not position_only
    w_rot = max(0.5 * robot.reach_mm, 1.0)
    lim = _limits(robot)
    lo, hi = _start_range(lim, n)

    def descend(q_start: np.ndarray, use_limits: bool) -> tuple[np.ndarray, float, float, int, bool]:
        q, pe, re, it = _lm_solve(robot, T_target, q_start, use_rot, w_rot, tol_mm, tol_rad, max_iter, use_limits)
        q = _finish_angles(robot, q)
        # re-measure after wrapping (a 2pi shift changes fk by rounding only)
        T = robot.fk(q)
        pe = float(np.linalg.norm(T_target[:3, 3] - T[:3, 3]))
        re = float(np.linalg.norm(log_so3(T_target[:3, :3] @ T[:3, :3].T))) if use_rot else 0.0
        ok = pe <= tol_mm and re <= tol_rad and _within_limits(robot, q)
        return q, pe, re, it, ok

    def attempt(q_start: np.ndarray) -> tuple[np.ndarray, float, float, int, bool]:
        if lim is None:
            return descend(q_start, False)
        # a free descent is faster and often lands inside the limits anyway;
        # when it does not, descend again from the same start within them
        q, pe, re, it, ok = descend(q_start, False)
        if ok:
            return q, pe, re, it, ok
        q, pe, re, it2, ok = descend(q_start, True)
        return q, pe, re, it + it2, ok

    first = q0 if q0 is not None else 0.5 * (lo + hi)
    q, pe, re, total, ok = attempt(first)
    if ok:
        return IKResult(q, pe, re, total, True)
    best = (q, pe, re)
    solutions = []
    for _ in range(restarts):
        start = rng.uniform(lo, hi) if lim is not None else rng.uniform(-np.pi, np.pi, size=n)
        q, pe, re, it, ok = attempt(start)
        total += it
        if ok:
            solutions.append((q, pe, re))
            if q0 is None:
                break
        elif pe + w_rot * re < best[1] + w_rot * best[2]:
            best = (q, pe, re)
    if solutions:
        ref = q0 if q0 is not None else np.zeros(n)
        q, pe, re = min(solutions, key=lambda s: _joint_distance(robot, s[0], ref))
        return IKResult(q, pe, re, total, True)
    q, pe, re = best
    result = IKResult(q, pe, re, total, False)
    if raise_on_failure:
        what = "point" if position_only else "pose"
        raise IKError(
            f"IK did not reach the target {what} at p_base = {np.round(T_target[:3, 3], 3).tolist()} mm: "
            f"best attempt stayed {pe:.6g} mm and {re:.3g} rad away "
            f"(tolerances {tol_mm:g} mm, {tol_rad:g} rad) after {1 + restarts} starts and {total} iterations "
            f"(the arm reaches at most {robot.reach_mm:.1f} mm from its link0 origin)",
            result,
        )
    return result


def ik_position(
    robot: SerialRobot,
    p_base: np.ndarray,
    q0: np.ndarray | None = None,
    R_base_tool: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-6,
    tol_rad: float = 1e-8,
    max_iter: int = 200,
    restarts: int = 12,
    rng: np.random.Generator | int | None = None,
    raise_on_failure: bool = True,
) -> IKResult:
    """IK for a tool-origin position, with or without a tool orientation.

    Parameters
    ----------
    robot : SerialRobot
        A DH or URDF robot.
    p_base : (3,) float, mm
        Wanted tool origin in the base frame.
    q0 : (n,) float, rad, optional
        Start and preferred solution.
    R_base_tool : (3, 3) float, optional
        Wanted tool orientation in the base frame; ``None``: position only
        (the orientation is left free, ``orientation_error_rad`` is 0).
    tol_mm, tol_rad, max_iter, restarts, rng, raise_on_failure
        As in :func:`ik` (``tol_rad`` applies only with ``R_base_tool``).

    Returns
    -------
    IKResult

    Raises
    ------
    IKError
        The point (or pose) is unreachable.
    """
    p = np.asarray(p_base, dtype=float).reshape(3)
    T = np.eye(4)
    T[:3, 3] = p
    if R_base_tool is not None:
        T[:3, :3] = np.asarray(R_base_tool, dtype=float)
    return _ik(robot, T, q0, R_base_tool is None, tol_mm, tol_rad, max_iter, restarts, rng, raise_on_failure)
