"""Rigid transforms with named frames: ``T_a_b`` maps points of frame b into frame a.

Conventions (see ``docs/conventions.md``):

* ``T_a_b`` is a (4, 4) float64 homogeneous matrix, ``p_a = T_a_b @ p_b``.
* Points are (N, 3) arrays in mm; a single point may be given as shape (3,).
* ZYX Euler angles ``phi_zyx = [phi, theta, psi]`` (rad) are the paper's
  roll-pitch-yaw parameterisation: ``R = Rz(phi) @ Ry(theta) @ Rx(psi)``.
  The first angle is the rotation about z (the paper's experiment: pi/9).
* Unit quaternions are scalar first, ``q = [w, x, y, z]`` (the paper's
  ``q(0) = [1, 0, 0, 0]``), and kept with ``w >= 0``.
* Twists and 6-vectors of small motions are ordered ``[v, omega]``
  (translation first, mm then rad), as in the paper's eq 43.
* The 6-parameter pose vector ``x = [x, y, z, phi, theta, psi]`` is the
  paper's eq 2: translation (mm) then ZYX angles (rad).

**Batches.** Every function except :func:`is_rigid` and :func:`check_rigid`
works on leading batch dimensions, as kornia does: rotations ``(..., 3, 3)``,
transforms ``(..., 4, 4)``, vectors ``(..., 3)`` / ``(..., 6)``, quaternions
``(..., 4)``; the leading dimensions broadcast. A single transform is the
batch of none (shape (4, 4)), so there is one implementation of each piece
of math for single and batched use.

Everything here is pure numpy/scipy on arrays.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "RIGIDITY_TOL",
    "make_T",
    "invert_T",
    "apply_T",
    "is_rigid",
    "check_rigid",
    "skew",
    "euler_zyx_to_R",
    "R_to_euler_zyx",
    "quat_to_R",
    "R_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "quat_left",
    "quat_right",
    "T_from_vec6",
    "vec6_from_T",
    "exp_so3",
    "log_so3",
    "left_jacobian_so3",
    "exp_se3",
    "log_se3",
    "adjoint",
    "rotation_angle",
    "nearest_rotation",
    "kabsch",
]

#: Tolerance on ``R^T R - I`` and ``det R - 1`` for a matrix to count as rigid.
RIGIDITY_TOL = 1e-6

#: Below this squared angle (rad^2) the Rodrigues coefficients are taken from
#: their Taylor series (truncation error below 1e-24; the closed forms lose
#: relative precision there through ``1 - cos``).
_SMALL_ANGLE2 = 1e-8


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build homogeneous transforms.

    Parameters
    ----------
    R : (..., 3, 3) float
        Rotation matrices.
    t : (..., 3) float, mm
        Translations; the leading dimensions broadcast with ``R``'s.

    Returns
    -------
    T : (..., 4, 4) float64
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if R.ndim == 2 and t.size == 3:  # one transform
        T = np.zeros((4, 4))
        T[:3, :3] = R
        T[:3, 3] = t.reshape(3)
        T[3, 3] = 1.0
        return T
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms: returns ``T_b_a``.

    Parameters
    ----------
    T_a_b : (..., 4, 4) float

    Returns
    -------
    T_b_a : (..., 4, 4) float64
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    Rt = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    return make_T(Rt, -(Rt @ T_a_b[..., :3, 3, None])[..., 0])


def apply_T(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map points of frame b into frame a.

    Parameters
    ----------
    T_a_b : (..., 4, 4) float
    p_b : (..., N, 3) or (..., 3) float, mm
        Points: with one more dimension than ``T_a_b`` has batch dimensions
        plus one, a set of N points per transform (``(4, 4)`` with ``(N, 3)``,
        ``(M, 4, 4)`` with ``(M, N, 3)``); otherwise one point per transform
        (``(4, 4)`` with ``(3,)``, ``(M, 4, 4)`` with ``(M, 3)``).

    Returns
    -------
    p_a : same shape as ``p_b`` (broadcast), mm
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    p_b = np.asarray(p_b, dtype=float)
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    if p_b.ndim >= T_a_b.ndim:  # (..., N, 3): a set of points per transform
        return p_b @ np.swapaxes(R, -1, -2) + t[..., None, :]
    return (p_b[..., None, :] @ np.swapaxes(R, -1, -2))[..., 0, :] + t


def is_rigid(T: np.ndarray, tol: float = RIGIDITY_TOL) -> bool:
    """True when ``T`` is a (4, 4) finite rigid transform (rotation, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def check_rigid(T: np.ndarray, name: str = "T", tol: float = RIGIDITY_TOL) -> np.ndarray:
    """Return ``T`` as float64 or raise ``ValueError`` saying how it fails to be rigid."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or infinity")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        raise ValueError(f"{name} is not rigid: its rotation is not orthonormal (|R^T R - I| = {err:.3g})")
    if abs(np.linalg.det(R) - 1.0) > tol:
        raise ValueError(f"{name} is not rigid: det(R) = {np.linalg.det(R):.6g}, expected +1 (a reflection?)")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise ValueError(f"{name} is not rigid: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    return T


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices: ``skew(a) @ b == np.cross(a, b)``.

    Parameters
    ----------
    v : (..., 3) float

    Returns
    -------
    (..., 3, 3) float
    """
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:  # one vector: a literal is several times faster than the indexed writes
        x, y, z = v.tolist()
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _rotation():
    """scipy's ``Rotation``, imported on first use (``scipy.spatial`` takes a tenth of a
    second to import, and most commands never convert a rotation)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def _scipy(R: np.ndarray):
    """A scipy Rotation of (3, 3) or (..., 3, 3) matrices (flattened batch)."""
    return _rotation().from_matrix(R if R.ndim == 2 else R.reshape(-1, 3, 3))


def _unflatten(x: np.ndarray, lead: tuple, tail: tuple) -> np.ndarray:
    return x.reshape(lead + tail)


def euler_zyx_to_R(phi_zyx: np.ndarray) -> np.ndarray:
    """Rotations from the paper's ZYX Euler angles ``[phi, theta, psi]`` (rad), (..., 3) -> (..., 3, 3).

    ``R = Rz(phi) @ Ry(theta) @ Rx(psi)``.
    """
    a = np.asarray(phi_zyx, dtype=float)
    if a.ndim <= 1:
        return _rotation().from_euler("ZYX", a.reshape(3)).as_matrix()
    return _unflatten(_rotation().from_euler("ZYX", a.reshape(-1, 3)).as_matrix(), a.shape[:-1], (3, 3))


def R_to_euler_zyx(R: np.ndarray) -> np.ndarray:
    """ZYX Euler angles ``[phi, theta, psi]`` (rad) of rotations, (..., 3, 3) -> (..., 3); ``theta`` in [-pi/2, pi/2]."""
    import warnings

    R = np.asarray(R, dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: scipy warns and picks psi = 0
        if R.shape == (3, 3) and _is_rotation(Rl := R.tolist()):  # one: scipy's arithmetic in floats
            return np.array(_euler_zyx_one(Rl))
        return _unflatten(_scipy(R).as_euler("ZYX"), R.shape[:-2], (3,))


def _canon(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_R(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions ``[w, x, y, z]`` (normalised first), (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.ndim <= 2:
        return _rotation().from_quat(q[..., [1, 2, 3, 0]]).as_matrix()
    return _unflatten(_rotation().from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix(), q.shape[:-1], (3, 3))


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[w, x, y, z]`` with ``w >= 0`` of rotation matrices, (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3) and _is_rotation(Rl := R.tolist()):  # one: scipy's arithmetic in floats
        x, y, z, w = _quat_one(Rl)
        return _canon(np.array([w, x, y, z]))
    q = _unflatten(_scipy(R).as_quat(), R.shape[:-2], (4,))
    return _canon(q[..., [3, 0, 1, 2]])


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton products ``q1 * q2`` of ``[w, x, y, z]`` quaternions (no normalisation), (..., 4)."""
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    w1, v1 = q1[..., :1], q1[..., 1:]
    w2, v2 = q2[..., :1], q2[..., 1:]
    w = w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    return np.concatenate([np.broadcast_to(w, v.shape[:-1] + (1,)), v], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugates (the inverse of a unit quaternion) ``[w, -x, -y, -z]``, (..., 4)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_left(a: np.ndarray) -> np.ndarray:
    """Matrices of the left product, ``quat_left(a) @ b == a * b`` (Hamilton, ``[w, x, y, z]``), (..., 4) -> (..., 4, 4)."""
    a = np.asarray(a, dtype=float)
    w, x, y, z = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, -z, y], -1),
                     np.stack([y, z, w, -x], -1), np.stack([z, -y, x, w], -1)], -2)


def quat_right(b: np.ndarray) -> np.ndarray:
    """Matrices of the right product, ``quat_right(b) @ a == a * b``, (..., 4) -> (..., 4, 4)."""
    b = np.asarray(b, dtype=float)
    w, x, y, z = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, z, -y], -1),
                     np.stack([y, -z, w, x], -1), np.stack([z, y, -x, w], -1)], -2)


def T_from_vec6(x: np.ndarray) -> np.ndarray:
    """Transforms from the paper's pose vectors ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX), (..., 6) -> (..., 4, 4)."""
    x = np.asarray(x, dtype=float)
    if x.ndim <= 1:
        x = x.reshape(6)
    return make_T(euler_zyx_to_R(x[..., 3:]), x[..., :3])


def vec6_from_T(T: np.ndarray) -> np.ndarray:
    """The paper's pose vectors ``[x, y, z, phi, theta, psi]`` (mm, rad, ZYX) of transforms, (..., 4, 4) -> (..., 6)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], R_to_euler_zyx(T[..., :3, :3])], axis=-1)


def _series(t2):
    """Taylor series of the three Rodrigues coefficients in ``t^2`` (floats or arrays)."""
    return 1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0


def _closed(t2, xp):
    """The closed forms of the three coefficients, with ``xp`` = math (floats) or numpy (arrays)."""
    t = xp.sqrt(t2)
    s, c = xp.sin(t), xp.cos(t)
    return s / t, (1.0 - c) / t2, (t - s) / (t2 * t)


def _rodrigues_coefficients(th2):
    """``sin(t)/t``, ``(1 - cos t)/t^2`` and ``(t - sin t)/t^3`` of ``t = sqrt(th2)`` (series near 0).

    One rotation (a 0-d ``th2``) is computed on Python floats: the estimators'
    and the filter's inner loops call this once a step, where numpy's
    per-call overhead on 0-d arrays would dominate.
    """
    if np.ndim(th2) == 0:
        t2 = float(th2)
        return _series(t2) if t2 < _SMALL_ANGLE2 else _closed(t2, math)
    small = th2 < _SMALL_ANGLE2
    closed = _closed(np.where(small, 1.0, th2), np)
    return tuple(np.where(small, a, b) for a, b in zip(_series(th2), closed))


def _mat(c):
    """A per-rotation coefficient (float or (...,) array) ready to scale (..., 3, 3) matrices."""
    return c if isinstance(c, float) else c[..., None, None]


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors (rad), by Rodrigues' formula, (..., 3) -> (..., 3, 3).

    ``R = I + sin(t)/t W + (1 - cos t)/t^2 W^2`` with ``W = skew(w)``,
    ``t = |w|`` (Taylor series of the coefficients for ``t < 1e-4``). Plain
    numpy: this sits in the estimators' inner loops, where scipy's
    ``Rotation.from_rotvec`` costs ten times more per call.
    """
    w = np.asarray(w, dtype=float)
    if w.ndim <= 1:  # one rotation: Python floats (numpy's per-call cost dominates a 3x3)
        x, y, z = w.reshape(3).tolist()
        A, B, _ = _rodrigues_coefficients(x * x + y * y + z * z)
        xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z  # W^2 = w w^T - |w|^2 I
        return np.array([[1.0 - B * (yy + zz), B * xy - A * z, B * xz + A * y],
                         [B * xy + A * z, 1.0 - B * (xx + zz), B * yz - A * x],
                         [B * xz - A * y, B * yz + A * x, 1.0 - B * (xx + yy)]])
    W = skew(w)
    A, B, _ = _rodrigues_coefficients(np.einsum("...i,...i->...", w, w))
    return np.eye(3) + _mat(A) * W + _mat(B) * (W @ W)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (rad, norm in [0, pi]) of rotation matrices, (..., 3, 3) -> (..., 3).

    scipy's conversion, accurate near 0 and near pi (where the rotation
    vector's sign is arbitrary: both ``w`` and ``-w`` give the same rotation).
    """
    R = np.asarray(R, dtype=float)
    if R.ndim == 2 and R.shape == (3, 3):  # one rotation: scipy's arithmetic in floats (no 0.3 s import)
        Rl = R.tolist()
        if _is_rotation(Rl):  # else scipy's handling: a projection onto SO(3), or its refusal
            return np.array(_log_so3_one(Rl))
    return _unflatten(_scipy(R).as_rotvec(), R.shape[:-2], (3,))


def _is_rotation(R: list) -> bool:
    """Whether a 3x3 matrix (nested lists) is a rotation as scipy's ``from_matrix`` tests it: its Gram
    matrix within 1e-12 of the identity (atol + rtol * |I|: rtol 1e-5, numpy's isclose) and det > 0."""
    (a, b, c), (d, e, f), (g, h, i) = R
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    rows = (R[0], R[1], R[2])
    for m in range(3):
        for n in range(m, 3):
            dot = rows[m][0] * rows[n][0] + rows[m][1] * rows[n][1] + rows[m][2] * rows[n][2]
            want = 1.0 if m == n else 0.0
            if not abs(dot - want) <= 1e-12 + 1e-5 * want:
                return False
    return det > 0.0


def _quat_one(R: list) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of one rotation matrix (nested lists) as scipy's ``from_matrix``
    computes it: Shepperd's method (the largest of the diagonal and the trace picks the stable formula;
    numpy's argmax: the first of equal ones, the diagonal before the trace), normalised."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    diag = (r00, r11, r22)
    i = max(range(3), key=diag.__getitem__)
    if tr > diag[i]:
        q = [r21 - r12, r02 - r20, r10 - r01, 1.0 + tr]
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0, 0.0, 0.0, R[k][j] - R[j][k]]
        q[i] = 1.0 - tr + 2.0 * diag[i]
        q[j] = R[j][i] + R[i][j]
        q[k] = R[k][i] + R[i][k]
    n = math.sqrt(sum(c * c for c in q))
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def _log_so3_one(R: list) -> tuple[float, float, float]:
    """The rotation vector of one rotation matrix (nested lists) as scipy's ``as_rotvec`` computes it:
    the quaternion with w >= 0, then 2 atan2(|v|, w) with a series below 1e-3 rad."""
    x, y, z, w = _quat_one(R)
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    a2 = angle * angle
    scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0 if angle <= 1e-3 else angle / math.sin(angle / 2.0)
    return scale * x, scale * y, scale * z


def _euler_zyx_one(R: list) -> tuple[float, float, float]:
    """ZYX Euler angles of one rotation matrix (nested lists) as scipy's ``as_euler("ZYX")`` computes
    them (Bernardes and Viollet's quaternion method; at gimbal lock the third angle, psi, is 0)."""
    q0, q1, q2, q3 = _quat_one(R)
    a, b, c, d = q3 - q1, q0 + q2, q1 + q3, q2 - q0  # the intrinsic ZYX permutation (sign +1)
    half_sum, half_diff = math.atan2(b, a), math.atan2(d, c)
    theta = 2.0 * math.atan2(math.hypot(c, d), math.hypot(a, b))
    if abs(theta) <= 1e-7:
        phi, psi = 0.0, 2.0 * half_sum
    elif abs(theta - math.pi) <= 1e-7:
        phi, psi = 0.0, 2.0 * half_diff
    else:
        phi, psi = half_sum - half_diff, half_sum + half_diff
    return tuple(x + 2.0 * math.pi if x < -math.pi else x - 2.0 * math.pi if x > math.pi else x
                 for x in (psi, theta - math.pi / 2.0, phi))  # into [-pi, pi], as scipy's numpy backend


def left_jacobian_so3(w: np.ndarray) -> np.ndarray:
    """Left Jacobians of SO(3): ``exp(w + dw) = exp(J_l(w) dw) exp(w)`` to first order, (..., 3) -> (..., 3, 3).

    ``J_l = I + (1 - cos t)/t^2 W + (t - sin t)/t^3 W^2`` with ``W = skew(w)``, ``t = |w|``.
    """
    w = np.asarray(w, dtype=float)
    if w.ndim <= 1:
        w = w.reshape(3)
    W = skew(w)
    _, B, C = _rodrigues_coefficients(np.einsum("...i,...i->...", w, w))
    return np.eye(3) + _mat(B) * W + _mat(C) * (W @ W)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Transforms of small motions ``xi = [rho, omega]`` taken as *decoupled* increments, (..., 6) -> (..., 4, 4).

    ``exp_se3(xi) = make_T(exp_so3(omega), rho)``: the rotation part is the
    exponential of ``omega`` and the translation is ``rho`` itself. This is the
    retraction used by the estimators and the Kalman filter (see
    ``docs/conventions.md``); it agrees with the group exponential to first
    order, which is all an error-state needs, and keeps covariances of the
    translation directly in mm.
    """
    xi = np.asarray(xi, dtype=float)
    if xi.ndim <= 1:
        xi = xi.reshape(6)
    return make_T(exp_so3(xi[..., 3:]), xi[..., :3])


def log_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp_se3`: ``[t, log_so3(R)]``, (..., 4, 4) -> (..., 6)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], log_so3(T[..., :3, :3])], axis=-1)


def adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """Adjoints of ``T_a_b`` acting on twists ordered ``[v, omega]`` (paper's eq 43), (..., 4, 4) -> (..., 6, 6).

    ``Ad = [[R, skew(p) @ R], [0, R]]``, so that a spatial twist of frame b maps
    to frame a as ``V_a = Ad @ V_b``.
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    R, p = T_a_b[..., :3, :3], T_a_b[..., :3, 3]
    Ad = np.zeros(T_a_b.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., :3, 3:] = skew(p) @ R
    Ad[..., 3:, 3:] = R
    return Ad


def rotation_angle(R: np.ndarray) -> float | np.ndarray:
    """Angles (rad, in [0, pi]) of rotations: the geodesic distance to identity.

    Parameters
    ----------
    R : (3, 3) or (..., 3, 3) float

    Returns
    -------
    float, or (...,) float for a batch
    """
    # the norm of the rotation vector: arccos of the trace loses precision near 0
    a = np.linalg.norm(log_so3(R), axis=-1)
    return float(a) if np.ndim(a) == 0 else a


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to each (..., 3, 3) matrix in the Frobenius norm (its polar factor, by SVD).

    ``R = U diag(1, 1, d) V^T`` with ``M = U S V^T`` and ``d = sign(det(U V^T))``
    (a reflection is turned into the nearest proper rotation; ``det = 0`` counts as +1).
    """
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(d.shape + (3,))
    D[..., 2] = np.where(d == 0, 1.0, d)
    return (U * D[..., None, :]) @ Vt


def kabsch(p_a: np.ndarray, p_b: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transform between paired points (Kabsch / Umeyama, no scale).

    Finds ``R_a_b``, ``t_a_b`` minimising ``sum_i w_i |p_a_i - R p_b_i - t|^2``,
    i.e. the rotation and translation of ``T_a_b`` with ``p_a ~ T_a_b @ p_b``.
    With weighted centroids ``c_a``, ``c_b`` and the cross-covariance
    ``H = sum_i w_i (p_b_i - c_b)(p_a_i - c_a)^T = U S V^T``:
    ``R = V diag(1, 1, d) U^T`` with ``d = sign(det(V U^T))`` and ``t = c_a - R c_b``.

    **Reflections.** When the best orthogonal matrix ``V U^T`` is a reflection
    (``det = -1``: planar sets with noise, or nearly degenerate ones), ``d = -1``
    flips the singular direction of the smallest singular value, which gives
    the best *proper* rotation (Umeyama 1991); ``det = 0`` (rank <= 1) counts as
    ``d = +1``. The result is always a rotation; whether it is *determined* is
    the caller's test on the returned singular values (rank 2 suffices, e.g.
    ``s[1] > tol * s[0]``).

    Parameters
    ----------
    p_a : (..., N, 3) float, mm, frame a
    p_b : (..., N, 3) float, mm, frame b
    w : (..., N) float, optional
        Non-negative weights (only their ratios matter); uniform by default.

    Returns
    -------
    R_a_b : (..., 3, 3) float
    t_a_b : (..., 3) float, mm
    singular_values : (..., 3) float
        ``S`` of the (normalised-weight) cross-covariance, descending, mm^2.
    """
    p_a = np.asarray(p_a, dtype=float)
    p_b = np.asarray(p_b, dtype=float)
    n = p_a.shape[-2]
    ws = np.full(p_a.shape[:-1], 1.0 / n) if w is None else np.asarray(w, dtype=float)
    ws = ws / ws.sum(axis=-1, keepdims=True)
    c_b = (ws[..., None, :] @ p_b)[..., 0, :]
    c_a = (ws[..., None, :] @ p_a)[..., 0, :]
    H = _cross_covariance(p_a, p_b, c_a, c_b, None if w is None else ws)
    R, S = _kabsch_rotation(H)
    t = c_a - (R @ c_b[..., None])[..., 0]
    return R, t, S


#: :func:`kabsch`'s cross-covariance of a batch from the raw moments, ``sum w p_b p_a^T - c_b c_a^T``, unless the
#: centroids are this much larger than the spread (``|c_a| |c_b| > _RAW_MOMENT_RATIO |H|``: the rounding of
#: the difference is then above ~1e-13 relative), where the points are centred first.
_RAW_MOMENT_RATIO = 1e3


def _cross_covariance(p_a, p_b, c_a, c_b, ws=None) -> np.ndarray:
    """``H = sum_i w_i (p_b_i - c_b)(p_a_i - c_a)^T`` (..., 3, 3) with normalised weights ``ws`` (uniform: None)."""
    n = p_a.shape[-2]
    if p_a.size < 3 * n * _KABSCH_POLAR_MIN:  # few problems: centred points (fewer numpy calls)
        Y = p_a - c_a[..., None, :]
        Y *= (1.0 / n) if ws is None else ws[..., None]
        return np.swapaxes(p_b - c_b[..., None, :], -1, -2) @ Y
    Pa = p_a if ws is None else ws[..., None] * p_a
    H = np.swapaxes(p_b, -1, -2) @ Pa
    if ws is None:
        H *= 1.0 / n
    H -= c_b[..., :, None] * c_a[..., None, :]
    big = (np.linalg.norm(c_a, axis=-1) * np.linalg.norm(c_b, axis=-1)
           > _RAW_MOMENT_RATIO * np.sqrt((H * H).sum(axis=(-2, -1))))
    if np.any(big):  # centred: the rounding of the points' spread, not of their distance from the origin
        k = np.nonzero(big) if big.ndim else ...
        Y = p_a[k] - c_a[k][..., None, :]
        Y *= (1.0 / n) if ws is None else ws[k][..., None]
        H[k] = np.swapaxes(p_b[k] - c_b[k][..., None, :], -1, -2) @ Y
    return H


#: Batches of at least this many cross-covariances take :func:`kabsch`'s polar iteration (fewer: the SVD).
_KABSCH_POLAR_MIN = 32
#: The polar iteration's trials must end orthogonal to this, and their singular values (from the
#: closed-form eigenvalues of ``R H``) be apart and above ``_KABSCH_POLAR_RCOND s1`` (else: the SVD).
_KABSCH_POLAR_ORTHO_TOL = 1e-13
_KABSCH_POLAR_RCOND = 1e-3
_KABSCH_POLAR_SEPARATION = 1e-6


def _kabsch_rotation(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch's ``R = V diag(1, 1, d) U^T`` of cross-covariances ``H = U S V^T`` (..., 3, 3), and ``S``.

    One or a few: the SVD. A batch: the rotation is the orthogonal polar factor of ``H^T``
    (``H^T = (V U^T)(U S U^T)``) where ``det H > 0``, by Newton's scaled iteration
    ``X <- (zeta X + X^-T / zeta) / 2``, ``zeta = |det X|^(-1/3)`` (quadratic; a few 3x3
    cofactor steps on all trials at once), and ``S`` the eigenvalues of the symmetric ``R H = V S V^T``
    in closed form; a trial that is a reflection, near rank deficient, with close singular values
    or not converged takes the SVD (the same numbers to rounding, tested).
    """
    lead = H.shape[:-2]
    M = int(np.prod(lead, dtype=int))
    if M < _KABSCH_POLAR_MIN:
        return _kabsch_svd(H)
    H = H.reshape(M, 3, 3)
    R, S, good = _kabsch_polar(H)
    slow = np.flatnonzero(~good)
    if len(slow):
        R[slow], S[slow] = _kabsch_svd(H[slow])
    return R.reshape(lead + (3, 3)), S.reshape(lead + (3,))


def _kabsch_svd(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    U, S, Vt = np.linalg.svd(H)
    R = np.ascontiguousarray(np.swapaxes(U @ Vt, -1, -2))  # V U^T (C order: later products round as before)
    flip = np.linalg.det(R) < 0  # +-1: flip the last singular direction where V U^T is a reflection
    if flip.any():
        V = np.swapaxes(Vt, -1, -2).copy()
        V[..., :, 2] = np.where(flip[..., None], -V[..., :, 2], V[..., :, 2])
        R = V @ np.swapaxes(U, -1, -2)
    return R, S


def _cofactor_det(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cofactor matrix (rows ``x1 x x2``, ``x2 x x0``, ``x0 x x1``) and determinant of (3, 3, M) matrices
    (component first: every operation on contiguous rows of the batch)."""
    a, b, c = X
    C = np.empty_like(X)
    for k, (u, v) in enumerate(((b, c), (c, a), (a, b))):
        np.multiply(u[1], v[2], out=C[k, 0])
        C[k, 0] -= u[2] * v[1]
        np.multiply(u[2], v[0], out=C[k, 1])
        C[k, 1] -= u[0] * v[2]
        np.multiply(u[0], v[1], out=C[k, 2])
        C[k, 2] -= u[1] * v[0]
    det = a[0] * C[0, 0]
    det += a[1] * C[0, 1]
    det += a[2] * C[0, 2]
    return C, det


def _kabsch_polar(H: np.ndarray, max_iter: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polar factor of ``H^T`` (M, 3, 3) by Newton's scaled iteration, ``S`` and where both are trusted."""
    X = np.ascontiguousarray(np.moveaxis(H, 0, -1).swapaxes(0, 1))  # H^T as (3, 3, M)
    with np.errstate(all="ignore"):
        C, det = _cofactor_det(X)
        good = det > 0
        scaled = True
        for _ in range(max_iter):
            if scaled:  # far from the factor: det scaling (the step of X / det(X)^(1/3))
                zeta = np.abs(det) ** (-1.0 / 3.0)
                Xn = X * (0.5 * zeta)
                Xn += C * (0.5 / (zeta * det))
            else:
                Xn = X * 0.5
                Xn += C * (0.5 / det)
            change = np.abs(Xn - X).max(axis=(0, 1))
            X = Xn
            C, det = _cofactor_det(X)
            worst = change[good].max() if good.any() else 0.0
            scaled = scaled and worst > 1e-3
            if not worst > 1e-9:  # quadratic: one more step is to rounding
                X = 0.5 * (X + C / det)
                break
        X = np.ascontiguousarray(np.moveaxis(X, -1, 0))  # (M, 3, 3)
        ortho = np.abs(np.swapaxes(X, 1, 2) @ X - np.eye(3)).max(axis=(1, 2))
        good &= ortho < _KABSCH_POLAR_ORTHO_TOL
        S = _sym3_eigenvalues_desc(X @ H)
        sep = S[:, 3]
        S = S[:, :3]
        good &= (sep > _KABSCH_POLAR_SEPARATION) & (S[:, 2] > _KABSCH_POLAR_RCOND * S[:, 0])
    return X, S, good


def _sym3_eigenvalues_desc(P: np.ndarray) -> np.ndarray:
    """Eigenvalues of the symmetric parts of (M, 3, 3) matrices, descending (the trigonometric closed form),
    and a 4th column ``1 - |r|`` (how far from two equal eigenvalues: the formula's accuracy)."""
    a, e, i = P[:, 0, 0], P[:, 1, 1], P[:, 2, 2]
    b, c, f = 0.5 * (P[:, 0, 1] + P[:, 1, 0]), 0.5 * (P[:, 0, 2] + P[:, 2, 0]), 0.5 * (P[:, 1, 2] + P[:, 2, 1])
    q = (a + e + i) / 3.0
    A, E, I = a - q, e - q, i - q
    p2 = A * A + E * E + I * I + 2.0 * (b * b + c * c + f * f)
    p = np.sqrt(p2 / 6.0)
    r = (A * (E * I - f * f) - b * (b * I - f * c) + c * (b * f - E * c)) / (2.0 * p**3)
    r = np.clip(r, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    out = np.empty((len(P), 4))
    out[:, 0] = q + 2.0 * p * np.cos(phi)
    out[:, 2] = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    out[:, 1] = 3.0 * q - out[:, 0] - out[:, 2]
    out[:, 3] = 1.0 - np.abs(r)
    return out
