"""Calibration and replanning in the velocity space (paper sections 5.1-5.2, eqs 24-37 and 43-44).

* **The continuous-Newton path solver** (section 5.1, eqs 25-30): a two-point
  problem ``x_dot = f(x, u)``, ``x(0) = x0``, find a piecewise-constant input
  ``u`` with ``x(T) = x_d`` (:class:`PathProblem`); its discretised
  linearisation ``Psi``, ``Gamma`` (eq 28, :func:`linearise`), ``D_M`` (eq 29,
  :func:`assemble_DM`) and the pseudo-inverse update of eq 30 with a line
  search for ``gamma_k`` (:func:`newton_path`).
* **The velocity-space calibration** (section 5.2, eqs 33-37) on it:
  :func:`velocity_space_calibration` finds the calibration control signal
  ``v_c(t) = (v_c, omega_c)`` over a horizon ``T`` that carries the grid poses
  ``[p; q]`` (eq 35's state) from their planned-frame values to their
  actual-frame values. The grid seen moving is the grid seen from a
  calibration frame ``c`` whose pose ``T_planned_c(t)`` (the paper's ``T_c(t)``)
  travels from the planned base to the actual base, ``T_planned_c(T) =
  T_planned_actual``; it and its twist feed the control law of eq 44
  (:func:`pipeline.replanning.control.pose_rates`).
* :func:`batch_grid_estimate`: the same cost solved directly (a reference);
  :func:`virtual_grid`: grid poses at both bases from a transform (section 6.2).

Frames, units and names follow ``docs/conventions.md`` (mm, rad, s;
``T_a_b`` maps frame b into frame a; twists ``[v, omega]``); the glossary of
the paper's symbols is in ``docs/replanning.md``. Pure functions and frozen
result objects; nothing here reads or writes files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cameras.transforms import (
    R_to_quat,
    adjoint,
    apply_T,
    exp_se3,
    exp_so3,
    invert_T,
    kabsch,
    left_jacobian_so3,
    make_T,
    quat_left,
    quat_multiply,
    quat_right,
    skew,
)
from pipeline.replanning.trajectory import DEFAULT_R_PLANNED_TOOL

__all__ = [
    "BETA",
    "PathProblem",
    "NewtonPathResult",
    "propagate",
    "linearise",
    "assemble_DM",
    "newton_path",
    "grid_state",
    "grid_poses",
    "jbar",
    "velocity_space_step",
    "velocity_space_problem",
    "VelocitySpaceCalibration",
    "velocity_space_calibration",
    "batch_grid_estimate",
    "virtual_grid",
]

#: The paper's continuous-Newton gain beta (section 6); the first trial step
#: of the line search for gamma_k (eq 30) is 1 (a full Gauss-Newton step),
#: halved until the error norm falls.
BETA = 0.75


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


def _quat_exp_and_derivative(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit quaternion of a rotation vector phi, ``dq = [cos(t/2), sin(t/2) phi/t]``, and
    ``d dq / d phi`` (4, 3) (the rotation itself and its left Jacobian: :func:`cameras.transforms.exp_so3`,
    :func:`cameras.transforms.left_jacobian_so3`)."""
    t = float(np.linalg.norm(phi))
    if t < 1e-2:
        t2 = t * t
        s = 0.5 - t2 / 48.0 + t2 * t2 / 3840.0  # sin(t/2) / t
        ds = -1.0 / 24.0 + t2 / 960.0 - t2 * t2 / 107520.0  # s'(t) / t
    else:
        s = math.sin(0.5 * t) / t
        ds = (0.5 * t * math.cos(0.5 * t) - math.sin(0.5 * t)) / t**3
    dq = np.concatenate([[math.cos(0.5 * t)], s * phi])
    ddq = np.empty((4, 3))
    ddq[0] = -0.5 * s * phi
    ddq[1:] = s * np.eye(3) + ds * np.outer(phi, phi)
    return dq, ddq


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
    R, Jl = exp_so3(w * h), left_jacobian_so3(w * h)
    dq, ddq = _quat_exp_and_derivative(w * h)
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
    Gam[:, :3, 3:] = -h * (skew(RD) @ Jl)
    Gam[:, 3:, 3:] = h * (quat_right(Q) @ ddq)
    Gam = Gam.reshape(nx, 6)
    return Xn.ravel(), Psi, Gam


def _vs_psi(N: int, R: np.ndarray, Lq: np.ndarray):
    """``Psi`` of :func:`velocity_space_step` as a sparse (7 N, 7 N) matrix."""
    from scipy.sparse import csr_array  # here: scipy.sparse is not needed to start basecal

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


def _grid_motion_estimate(p0: np.ndarray, pd: np.ndarray) -> np.ndarray:
    """``T_c_planned`` (4, 4) minimising ``sum |T p0_i - pd_i|^2`` (closed form, :func:`cameras.transforms.kabsch`)."""
    R, t, _ = kabsch(pd, p0)
    return make_T(R, t)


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
    T_c_planned = _grid_motion_estimate(p0, pd)
    qd = _align_quats(quat_multiply(R_to_quat(T_c_planned[:3, :3]), q0), qd)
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
    """Batch least squares of the velocity-space cost: the rigid motion ``T = T_actual_planned`` minimising
    ``sum_i |T p0_i - pd_i|^2 + w |q_T * q0_i - qd_i|^2``.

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
        The inverse of the grid motion ``T_actual_planned``, which takes the
        grid from its planned-frame poses to its actual-frame poses.
    cost : float
        The cost at the optimum, mm^2.
    iterations : int
    """
    p0 = np.asarray(p_planned, float)
    pd = np.asarray(p_actual, float)
    q0 = np.asarray(q_planned, float) / np.linalg.norm(q_planned, axis=1, keepdims=True)
    qd = np.asarray(q_actual, float) / np.linalg.norm(q_actual, axis=1, keepdims=True)
    T_actual_planned = _grid_motion_estimate(p0, pd)
    qd = _align_quats(quat_multiply(R_to_quat(T_actual_planned[:3, :3]), q0), qd)
    sw = math.sqrt(quat_weight)
    N = len(p0)

    def resid(T):
        pp = p0 @ T[:3, :3].T + T[:3, 3]
        qq = quat_multiply(R_to_quat(T[:3, :3]), q0)
        return pp, qq, np.concatenate([(pp - pd).ravel(), sw * (qq - qd).ravel()])

    pp, qq, r = resid(T_actual_planned)
    it = 0
    for it in range(1, max_iter + 1):
        J = np.zeros((7 * N, 6))
        J[:3 * N, :3] = np.tile(np.eye(3), (N, 1))
        J[:3 * N, 3:] = -skew(pp).reshape(3 * N, 3)
        J[3 * N:, 3:] = (sw * 0.5 * quat_right(qq)[:, :, 1:]).reshape(4 * N, 3)
        d = -np.linalg.lstsq(J, r, rcond=None)[0]
        T_actual_planned = exp_se3(d) @ T_actual_planned
        pp, qq, r = resid(T_actual_planned)
        if np.max(np.abs(d)) < 1e-15 * max(1.0, float(np.max(np.abs(T_actual_planned[:3, 3])))):
            break
    return invert_T(T_actual_planned), float(r @ r), it


@dataclass(frozen=True, eq=False)
class VelocitySpaceCalibration:
    """The calibration control signal and the calibration frame it integrates to (eqs 31-37, 43).

    The grid state ``x(t) = T_c_planned(t) x0`` moves rigidly with the twist
    ``v_c`` (eq 35) from its planned-frame poses ``x0`` to its actual-frame
    poses ``x_d``: it is the grid seen from a calibration frame ``c`` whose pose
    ``T_planned_c(t) = T_c_planned(t)^{-1}`` (the paper's ``T_c(t)``) travels
    from the planned base (``T_planned_c(0) = I``) to the actual base
    (``T_planned_c(T) = T_planned_actual``, the paper's ``T_bb1``, eqs 31-34).

    Attributes
    ----------
    horizon_s : float
        ``T``, s.
    t_knots : (M + 1,) float, s
    U : (M, 6) float
        ``v_c`` on each interval: ``[v_c (mm/s), omega_c (rad/s)]``, the velocity
        of grid point 1 and the angular velocity of the grid motion.
    T_c_planned : (M + 1, 4, 4) float
        The grid motion at the knots: ``x(t_k) = T_c_planned[k] x0``.
    p_ref : (3,) float, mm
        Grid point 1 at t = 0 (the reference point of ``v_c``).
    problem : PathProblem
    newton : NewtonPathResult
    """

    horizon_s: float
    t_knots: np.ndarray
    U: np.ndarray
    T_c_planned: np.ndarray
    p_ref: np.ndarray
    problem: PathProblem
    newton: NewtonPathResult

    @property
    def T_planned_actual(self) -> np.ndarray:
        """``T_planned_c(T)`` (4, 4): the calibrated base displacement."""
        return invert_T(self.T_c_planned[-1])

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
        """``T_c_planned(t)`` (K, 4, 4) and its spatial twist ``(dT/dt) T^{-1}`` (K, 6), planned frame.

        Parameters
        ----------
        t : (K,) float, s
        side : {"right", "left"}
            Which one-sided value of the (piecewise-constant) twist to return
            at a knot (the motion itself is continuous).
        """
        t = np.atleast_1d(np.asarray(t, float))
        k, tau = self._index(t)
        T_k = self.T_c_planned[k]
        U = self.U[k]
        p1k = np.einsum("kij,j->ki", T_k[:, :3, :3], self.p_ref) + T_k[:, :3, 3]
        R = exp_so3(U[:, 3:] * tau[:, None])
        p1 = p1k + U[:, :3] * tau[:, None]
        step = make_T(R, p1 - np.einsum("kij,kj->ki", R, p1k))  # the motion since t_k
        # the twist: on [t_k, t_k+1) the interval's v_c; at a knot the side asked for
        h = self.problem.h
        kk = np.floor((t + (1e-9 * h if side == "right" else -1e-9 * h)) / h).astype(int)
        inside = (kk >= 0) & (kk < self.problem.M)
        Uv = np.where(inside[:, None], self.U[np.clip(kk, 0, self.problem.M - 1)], 0.0)
        V = np.concatenate([Uv[:, :3] - np.cross(Uv[:, 3:], p1), Uv[:, 3:]], axis=1)
        return step @ T_k, V

    def T_planned_c(self, t: np.ndarray) -> np.ndarray:
        """The calibration frame ``T_planned_c(t) = T_c_planned(t)^{-1}`` (K, 4, 4) (the paper's ``T_c(t)``)."""
        return invert_T(self.grid_motion(t)[0])

    def twist_planned_c(self, t: np.ndarray, side: str = "right") -> tuple[np.ndarray, np.ndarray]:
        """``T_planned_c(t)`` (K, 4, 4) and its spatial twist ``(dT_planned_c/dt) T_planned_c^{-1}`` (K, 6), planned frame.

        ``(dT_planned_c/dt) T_planned_c^{-1} = -Ad_{T_planned_c} ((dT_c_planned/dt) T_c_planned^{-1})``:
        the ``v_c`` of eqs 43-44 as the controller needs it (``side`` as in :meth:`grid_motion`).
        """
        T_c_planned, V = self.grid_motion(t, side)
        T_planned_c = invert_T(T_c_planned)
        return T_planned_c, -np.einsum("kij,kj->ki", adjoint(T_planned_c), V)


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
    """Calibrate ``T_planned_actual`` (the paper's ``T_bb1``) in the velocity space (eqs 33-37).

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
    T_c_planned = np.empty((prob.M + 1, 4, 4))
    T_c_planned[0] = np.eye(4)
    for k in range(prob.M):
        u = res.U[k]
        p1k = T_c_planned[k][:3, :3] @ p_ref + T_c_planned[k][:3, 3]
        R = exp_so3(u[3:] * prob.h)
        T_c_planned[k + 1] = make_T(R, p1k + u[:3] * prob.h - R @ p1k) @ T_c_planned[k]
    t = np.arange(prob.M + 1) * prob.h
    return VelocitySpaceCalibration(float(horizon), t, res.U, T_c_planned, p_ref, prob, res)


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
        ``T_actual_planned @ p_planned``.
    q_actual : (N, 4) float
    """
    R_planned_tool = DEFAULT_R_PLANNED_TOOL if R_planned_tool is None else R_planned_tool
    p0 = np.asarray(p_planned, float)
    T_actual_planned = invert_T(np.asarray(T_planned_actual, float))
    q0 = np.tile(R_to_quat(np.asarray(R_planned_tool, float)), (len(p0), 1))
    pd = apply_T(T_actual_planned, p0)
    qd = np.tile(R_to_quat(T_actual_planned[:3, :3] @ np.asarray(R_planned_tool, float)), (len(p0), 1))
    return p0, q0, pd, qd
