"""The measurement level of the accuracy sweeps: exact sensor readings, their noisy draws, the point pairs.

:func:`true_blobs` is what the sensors of a rig (:class:`synth.accuracy.rig.Rig`)
would report without noise: each blob's centroid and area from the exact
silhouette of :mod:`cameras.silhouette`, and the true joints; :func:`rig_bounds`
the Cramér-Rao bounds of its noise model (:mod:`synth.accuracy.crlb`).
:func:`draw_measurements` draws noisy readings of both sensors for many trials
at once and turns them into point pairs (:class:`MeasurementDraws`), by
:func:`camera_points_batch` (vectorised :func:`pipeline.vision.points.camera_points`)
and :func:`pipeline.robot.encoders.encoder_points`; ``_fuse_points`` is the
information-weighted mean of two sensors' points.

Part of :mod:`synth.accuracy.montecarlo` until it was split by idea (which
re-exports these names).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cameras.silhouette import disc_ellipse, disc_from_ellipse, sphere_ellipse, sphere_from_ellipse
from cameras.transforms import apply_T, invert_T
from pipeline.estimation.estimators import inverse_sym3
from pipeline.robot.encoders import encoder_points
from synth.accuracy import crlb
from synth.accuracy.rig import Rig

__all__ = ["true_blobs", "rig_bounds", "MeasurementDraws", "draw_measurements", "camera_points_batch"]


# =========================================================================== exact sensor readings
def true_blobs(rig: Rig) -> dict:
    """The noiseless blobs and joints of a rig.

    Returns
    -------
    dict
        ``uv`` (2, N, 2) px and ``area`` (2, N) px² of the exact silhouettes,
        session 0 planned and 1 actual; ``c_camera`` (2, N, 3) mm; ``q`` (2, N, n) rad.
    """
    T_cb = invert_T(rig.T_base_camera)
    x_actual = apply_T(invert_T(rig.T_planned_actual), rig.grid)
    c = np.stack([apply_T(T_cb, rig.grid), apply_T(T_cb, x_actual)])
    ell = (sphere_ellipse if rig.shape == "sphere" else disc_ellipse)(rig.K, c.reshape(-1, 3), rig.radius)
    n = rig.n_points
    return {"uv": ell.centre_uv.reshape(2, n, 2), "area": ell.area.reshape(2, n), "c_camera": c,
            "q": np.stack([rig.q_planned, rig.q_actual])}


def rig_bounds(rig: Rig) -> dict:
    """Cramér-Rao bounds (6, 6) of ``xi`` for the camera, the encoders and both (fused).

    The measurement-level noise model of the rig (:mod:`synth.accuracy.crlb`).
    """
    tb = true_blobs(rig)
    info = {}
    for s in (0, 1):
        info[("camera", s)] = crlb.camera_point_information(
            rig.K, rig.T_base_camera, tb["c_camera"][s], rig.radius, rig.shape, rig.pixel_std,
            area_std_rel=rig.area_std_rel)
        info[("encoders", s)] = crlb.encoder_point_information(rig.robot, tb["q"][s], rig.joint_std)
    out = {}
    for sensor in ("camera", "encoders"):
        out[sensor] = crlb.pose_crlb(rig.grid, rig.T_planned_actual, info[(sensor, 0)], info[(sensor, 1)])
    out["fused"] = crlb.pose_crlb(
        rig.grid, rig.T_planned_actual,
        crlb.fused_point_information(info[("camera", 0)], info[("encoders", 0)]),
        crlb.fused_point_information(info[("camera", 1)], info[("encoders", 1)]))
    return out


def _sym(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


# =========================================================================== points (vectorised pipeline.vision.points)
def _soa_inv3(H):
    """Inverse of a 3x3 matrix given as nested lists of (P,) component arrays."""
    (a, b, c), (d, e, f), (g, h, i) = H
    A, B, C = e * i - f * h, c * h - b * i, b * f - c * e
    D, E, F = f * g - d * i, a * i - c * g, c * d - a * f
    G, Hh, I = d * h - e * g, b * g - a * h, a * e - b * d
    inv_det = 1.0 / (a * A + b * D + c * G)
    return [[A * inv_det, B * inv_det, C * inv_det], [D * inv_det, E * inv_det, F * inv_det],
            [G * inv_det, Hh * inv_det, I * inv_det]]


def _soa_cov(J, s2) -> np.ndarray:
    """``J diag(s2) J^T`` (P, 3, 3) from a 3 x k nested list of (P,) arrays and k variances."""
    P = len(J[0][0])
    k = len(J[0])
    out = np.empty((P, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            acc = J[i][0] * J[j][0] * s2[0]
            for l in range(1, k):
                acc = acc + J[i][l] * J[j][l] * s2[l]
            out[:, i, j] = acc
            if j != i:
                out[:, j, i] = acc
    return out


def camera_points_batch(rig: Rig, uv: np.ndarray, area: np.ndarray, pixel_std: float, area_std: np.ndarray):
    """Vectorised :func:`pipeline.vision.points.camera_points` (silhouette depth, no distortion).

    The centre is :func:`cameras.silhouette.sphere_from_ellipse` (or
    ``disc_from_ellipse``); the covariance uses the inverse of the analytic
    Jacobian of the silhouette (the library differentiates numerically; they
    agree to about 1e-6 relative, tested).

    Parameters
    ----------
    rig : Rig
    uv : (P, 2) float, px
    area : (P,) float, px²
    pixel_std : float, px
    area_std : (P,) float, px²

    Returns
    -------
    p_base : (P, 3) float, mm
    cov_base : (P, 3, 3) float, mm²
    """
    K = rig.K
    fx, sk, fy = K[0, 0], K[0, 1], K[1, 1]
    R0 = float(rig.radius)
    if rig.shape == "sphere":
        c = sphere_from_ellipse(K, uv, area, R0)
        X, Y, Z = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
        q = Z * Z - R0 * R0
        s = X * X + Y * Y + q
        a_n = np.pi * R0 * R0 * np.sqrt(s) / (q * np.sqrt(q))
        zq = Z / q
        w = (Z * Z + R0 * R0) / (q * q)
        m0 = [zq, 0.0 * zq, -X * w]  # d m_x / d(X, Y, Z)
        m1 = [0.0 * zq, zq, -Y * w]
        ff = fx * fy * a_n
        hA = [ff * X / s, ff * Y / s, ff * (Z / s - 3.0 * zq)]
    else:
        c = disc_from_ellipse(K, uv, area, R0)
        X, Y, Z = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
        iz = 1.0 / Z
        m0 = [iz, 0.0 * iz, -X * iz * iz]
        m1 = [0.0 * iz, iz, -Y * iz * iz]
        hA = [0.0 * iz, 0.0 * iz, -2.0 * np.pi * fx * fy * R0 * R0 * iz**3]
    H = [[fx * m0[k] + sk * m1[k] for k in range(3)], [fy * m1[k] for k in range(3)], hA]
    J = _soa_inv3(H)  # d c / d(u, v, A), camera frame
    Rb = rig.T_base_camera[:3, :3]
    JR = [[Rb[i, 0] * J[0][j] + Rb[i, 1] * J[1][j] + Rb[i, 2] * J[2][j] for j in range(3)] for i in range(3)]
    sA2 = np.asarray(area_std, float) ** 2
    cov = _soa_cov(JR, [pixel_std**2, pixel_std**2, sA2])
    return c @ Rb.T + rig.T_base_camera[:3, 3], cov


def _fuse_points(p1, C1, p2, C2):
    """Information-weighted mean of two independent measurements of the same points.

    Parameters
    ----------
    p1, p2 : (..., 3) float, mm
    C1, C2 : (..., 3, 3) float, mm²

    Returns
    -------
    p : (..., 3) float, mm
    C : (..., 3, 3) float, mm²
        ``(C1^-1 + C2^-1)^-1``.
    """
    I1, I2 = inverse_sym3(C1), inverse_sym3(C2)
    C = inverse_sym3(I1 + I2)
    b = (I1 @ p1[..., None] + I2 @ p2[..., None])
    return (C @ b)[..., 0], _sym(C)


@dataclass
class MeasurementDraws:
    """Point pairs of M trials, both sensors (planned-session points in the planned frame,
    actual-session points in the actual frame).

    Attributes
    ----------
    cam_pp, cam_pa, enc_pp, enc_pa : (M, N, 3) float, mm
    cam_cp, cam_ca, enc_cp, enc_ca : (M, N, 3, 3) float, mm²
    ok : (M,) bool
        False where a draw is unusable (a non-positive area).
    """

    cam_pp: np.ndarray
    cam_pa: np.ndarray
    cam_cp: np.ndarray
    cam_ca: np.ndarray
    enc_pp: np.ndarray
    enc_pa: np.ndarray
    enc_cp: np.ndarray
    enc_ca: np.ndarray
    ok: np.ndarray

    def __len__(self) -> int:
        return len(self.ok)

    def trial(self, m: int) -> "MeasurementDraws":
        """Trial ``m`` alone (batch of one)."""
        return MeasurementDraws(*(getattr(self, f.name)[m : m + 1] for f in dataclasses.fields(self)))

    def labels(self, name: str) -> list[str]:
        """The sensor of every pair of :meth:`sensor` ``(name)`` (``both``: the camera's, then the encoders')."""
        n = self.cam_pp.shape[1]
        if name == "both":
            return ["camera"] * n + ["encoders"] * n
        return [name] * n if name in ("camera", "encoders") else ["both"] * n

    def sensor(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(pp, pa, cp, ca)`` of ``camera``, ``encoders`` or ``both`` (stacked along the points)."""
        if name == "camera":
            return self.cam_pp, self.cam_pa, self.cam_cp, self.cam_ca
        if name == "encoders":
            return self.enc_pp, self.enc_pa, self.enc_cp, self.enc_ca
        if name == "both":
            return (np.concatenate([self.cam_pp, self.enc_pp], 1), np.concatenate([self.cam_pa, self.enc_pa], 1),
                    np.concatenate([self.cam_cp, self.enc_cp], 1), np.concatenate([self.cam_ca, self.enc_ca], 1))
        if name == "per_point":
            pp, cp = _fuse_points(self.cam_pp, self.cam_cp, self.enc_pp, self.enc_cp)
            pa, ca = _fuse_points(self.cam_pa, self.cam_ca, self.enc_pa, self.enc_ca)
            return pp, pa, cp, ca
        raise ValueError(f"unknown sensor {name!r}")


def draw_measurements(rig: Rig, n_trials: int, rng: np.random.Generator, *, truth: dict | None = None) -> MeasurementDraws:
    """Draw ``n_trials`` noisy readings of both sensors and turn them into point pairs.

    Draw order (fixed): centroid noise (M, 2, N, 2), area noise (M, 2, N),
    joint noise (M, 2, N, n), all standard normal and scaled.

    Parameters
    ----------
    rig : Rig
    n_trials : int
    rng : numpy.random.Generator
    truth : dict, optional
        :func:`true_blobs` of the rig (computed when absent).

    Returns
    -------
    MeasurementDraws
    """
    tb = true_blobs(rig) if truth is None else truth
    M, N = int(n_trials), rig.n_points
    nj = rig.robot.n_joints
    z_uv = rng.standard_normal((M, 2, N, 2))
    z_a = rng.standard_normal((M, 2, N))
    z_q = rng.standard_normal((M, 2, N, nj))
    uv = tb["uv"][None] + rig.pixel_std * z_uv
    area = tb["area"][None] * (1.0 + rig.area_std_rel * z_a)
    ok = np.all(area > 0, axis=(1, 2))
    area = np.where(area > 0, area, tb["area"][None])  # unusable draws are flagged, kept finite
    s_A = rig.area_std_rel * area  # what the pipeline assumes: a fraction of the measured area
    p_c, C_c = camera_points_batch(rig, uv.reshape(-1, 2), area.reshape(-1), rig.pixel_std, s_A.reshape(-1))
    Q = tb["q"][None] + rig.joint_std * z_q
    p_e, C_e = encoder_points(rig.robot, Q.reshape(-1, nj), rig.joint_std)
    p_c, C_c = p_c.reshape(M, 2, N, 3), C_c.reshape(M, 2, N, 3, 3)
    p_e, C_e = p_e.reshape(M, 2, N, 3), C_e.reshape(M, 2, N, 3, 3)
    return MeasurementDraws(
        cam_pp=p_c[:, 0], cam_pa=p_c[:, 1], cam_cp=C_c[:, 0], cam_ca=C_c[:, 1],
        enc_pp=p_e[:, 0], enc_pa=p_e[:, 1], enc_cp=C_e[:, 0], enc_ca=C_e[:, 1], ok=ok,
    )
