"""Stage 5b: do the camera and the encoders agree?

Two sensors exist so that each can check the other. :func:`check_consistency`
compares

* the camera-only and the encoder-only ``T_planned_actual``: the Mahalanobis
  distance of their difference with both covariances (6 DoF, the sensors'
  noises are independent), its p-value, and how much of it each parameter
  carries (``x, y, z`` of the translation in mm, ``rx, ry, rz`` in rad);
* every frame seen by both sensors: the camera's and the encoders' 3-D point
  of the same target centre, in the same base frame (3 DoF each).

A :class:`Consistency` record says whether the two agree at
:data:`CONSISTENCY_LEVEL`; :func:`pipeline.estimation.stages.fuse_sensors`
decides from it what the fused estimate is (``docs/conventions.md``,
"When the sensors disagree").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cameras.transforms import log_so3, skew
from pipeline.estimation.chi2 import chi2_ppf, chi2_sf

__all__ = ["Consistency", "PointConsistency", "check_consistency", "disagreement", "residual_consistency",
           "residual_p_value", "CONSISTENCY_LEVEL", "PARAMETERS"]

#: The sensors are called inconsistent when their disagreement is beyond this
#: quantile of its distribution under agreement (a false alarm in 1 of 1000 runs).
CONSISTENCY_LEVEL = 0.999

#: Names of the six compared parameters: the translation of ``T_planned_actual``
#: (mm, planned frame) and the rotation vector of the relative rotation (rad).
PARAMETERS = ("x", "y", "z", "rx", "ry", "rz")


def _chi2_sf(x: float, dof: int) -> float:
    return float(chi2_sf(x, dof))


@functools.lru_cache(maxsize=256)
def _chi2_ppf(p: float, dof: int) -> float:
    """A quantile (cached: a handful of levels and dofs, asked for at every check)."""
    return float(chi2_ppf(p, dof))


@dataclass(frozen=True, eq=False)
class PointConsistency:
    """Camera against encoders, frame by frame.

    Attributes
    ----------
    frames : (M,) int
        Frames (manifest ``frames[]``) seen by both sensors.
    difference_mm : (M, 3) float, mm, base frame of the frame's session
        Camera point minus encoder point.
    mahalanobis2 : (M,) float
        ``r^T (C_camera + C_encoders)^-1 r``, chi-square with 3 dof under agreement.
    threshold : float
        Its :data:`CONSISTENCY_LEVEL` quantile.
    """

    frames: np.ndarray
    difference_mm: np.ndarray
    mahalanobis2: np.ndarray
    threshold: float

    @property
    def n_beyond(self) -> int:
        """Frames whose two points disagree beyond the threshold."""
        return int(np.sum(self.mahalanobis2 > self.threshold))


@dataclass(frozen=True, eq=False)
class Consistency:
    """The camera-only against the encoder-only estimate.

    Attributes
    ----------
    difference : (6,) float
        ``[t_camera - t_encoders (mm), log(R_camera R_encoders^T) (rad)]``.
    covariance : (6, 6) float
        Covariance of ``difference`` (the sum of both estimates' covariances).
    mahalanobis2 : float
        ``difference^T covariance^-1 difference``: chi-square with 6 dof under agreement.
    p_value : float
        Probability of a disagreement at least this large when the sensors agree.
    threshold : float
        The :data:`CONSISTENCY_LEVEL` quantile of chi-square(6).
    contributions : (6,) float
        Each parameter's share of ``mahalanobis2``: ``d_i (covariance^-1 d)_i``;
        they sum to ``mahalanobis2`` (a share can be negative when parameters
        are correlated).
    z_scores : (6,) float
        ``difference_i / sqrt(covariance_ii)``.
    points : PointConsistency
    residual_p : dict of str to float
        Each sensor's own residual test: the p-value of the sum of its inlier
        pairs' squared Mahalanobis residuals (chi-square, ``3 n - 6`` dof).
    """

    difference: np.ndarray
    covariance: np.ndarray
    mahalanobis2: float
    p_value: float
    threshold: float
    contributions: np.ndarray
    z_scores: np.ndarray
    points: PointConsistency
    residual_p: dict

    @property
    def consistent(self) -> bool:
        return bool(self.mahalanobis2 <= self.threshold)

    @property
    def sigma(self) -> float:
        """The Mahalanobis distance ``sqrt(mahalanobis2)``."""
        return float(np.sqrt(self.mahalanobis2))

    @property
    def carried_by(self) -> list[str]:
        """The parameters that carry most of the disagreement (largest shares first, together >= 80 %)."""
        order = np.argsort(-self.contributions)
        total = max(float(np.sum(np.clip(self.contributions, 0, None))), 1e-300)
        out, acc = [], 0.0
        for i in order:
            if self.contributions[i] <= 0:
                break
            out.append(PARAMETERS[i])
            acc += float(self.contributions[i])
            if acc >= 0.8 * total:
                break
        return out

    def summary(self) -> str:
        """One line for the terminal."""
        if self.consistent:
            return (f"camera and encoders agree: {self.sigma:.1f} sigma apart (p = {self.p_value:.2g}; "
                    f"threshold {np.sqrt(self.threshold):.1f} sigma at {CONSISTENCY_LEVEL:.1%})")
        return (f"camera and encoders disagree: {self.sigma:.1f} sigma (p = {self.p_value:.2g}), mostly "
                f"{', '.join(self.carried_by)}; {self.points.n_beyond} of {len(self.points.frames)} frames disagree "
                "point by point; the fused estimate is not trustworthy until the cause is found; see basecal diagnose")


def residual_consistency(result) -> float:
    """p-value of an estimate's own residuals against its stated noise.

    Parameters
    ----------
    result : pipeline.estimation.estimators.EstimateResult
        With ``mahalanobis`` (a weighted estimate).

    Returns
    -------
    float
        ``P(chi2(3 n - 6) >= sum of the inliers' squared Mahalanobis residuals)``; 1 without covariances.
    """
    if result.mahalanobis is None:
        return 1.0
    m = np.asarray(result.mahalanobis, float)[np.asarray(result.inliers, bool)]
    return float(residual_p_value(np.sum(m**2), len(m)))


def residual_p_value(m2_sum, n_pairs):
    """``P(chi2(3 n - 6) >= m2_sum)``: the residual test of :func:`residual_consistency` on arrays.

    Parameters
    ----------
    m2_sum : float or (...,) float
        Sum of the inlier pairs' squared Mahalanobis residuals.
    n_pairs : int or (...,) int
        Number of inlier pairs.

    Returns
    -------
    float or (...,) float
        1 where ``3 n - 6 <= 0``.
    """
    dof = 3 * np.asarray(n_pairs) - 6
    return np.where(dof > 0, chi2_sf(m2_sum, np.maximum(dof, 1)), 1.0)


def _relative(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``d = [t_a - t_b, log(R_a R_b^T)]`` and ``G``, the map from the left perturbation ``xi`` to it
    ((..., 4, 4) transforms: (..., 6) and (..., 6, 6)).

    An estimate ``T = exp_se3(xi) @ T_true`` has translation ``exp(omega) t + rho``,
    so to first order ``d t = rho - skew(t) omega``: ``G = [[I, -skew(t)], [0, I]]``.
    """
    d = np.concatenate([T_a[..., :3, 3] - T_b[..., :3, 3],
                        log_so3(T_a[..., :3, :3] @ np.swapaxes(T_b[..., :3, :3], -1, -2))], axis=-1)
    G = np.broadcast_to(np.eye(6), d.shape[:-1] + (6, 6)).copy()
    G[..., :3, 3:] = -skew(T_b[..., :3, 3])
    return d, G


def disagreement(T_a: np.ndarray, cov_a: np.ndarray, T_b: np.ndarray, cov_b: np.ndarray):
    """Two independent estimates of ``T_planned_actual`` against each other.

    Parameters
    ----------
    T_a, T_b : (4, 4) or (M, 4, 4) float
    cov_a, cov_b : (6, 6) or (M, 6, 6) float
        Covariances of their left perturbations ``xi``.

    Returns
    -------
    d : (6,) or (M, 6) float
        ``[t_a - t_b (mm), log(R_a R_b^T) (rad)]``.
    S : (6, 6) or (M, 6, 6) float
        Its covariance.
    m2 : float or (M,) float
        ``d^T S^-1 d``, chi-square with 6 dof when both are right.
    """
    d, G = _relative(np.asarray(T_a, float), np.asarray(T_b, float))
    S = G @ (np.asarray(cov_a, float) + np.asarray(cov_b, float)) @ np.swapaxes(G, -1, -2)
    m2 = np.einsum("...i,...i->...", d, np.linalg.solve(S, d[..., None])[..., 0])
    return d, S, (float(m2) if d.ndim == 1 else m2)


def check_consistency(camera, encoders, camera_points=None, encoder_points=None) -> Consistency:
    """Compare the camera-only and the encoder-only estimates, and their points frame by frame.

    Parameters
    ----------
    camera, encoders : pipeline.estimation.stages.SensorEstimate
    camera_points : pipeline.vision.points.CameraPoints, optional
    encoder_points : pipeline.robot.encoders.EncoderPoints, optional
        For the frame-by-frame comparison (empty without them).

    Returns
    -------
    Consistency
    """
    d, S, m2 = disagreement(camera.result.T_planned_actual, camera.result.covariance,
                            encoders.result.T_planned_actual, encoders.result.covariance)
    Si_d = np.linalg.solve(S, d)
    frames, diff, pm2 = np.zeros(0, int), np.zeros((0, 3)), np.zeros(0)
    if camera_points is not None and encoder_points is not None:
        # the frames with both points, in order (by index: no per-frame objects on a long folder)
        both, ic, ie = np.intersect1d(np.asarray(camera_points.frames, int), np.asarray(encoder_points.frames, int),
                                      return_indices=True)
        if len(both):
            frames = both
            diff = camera_points.p_base[ic] - encoder_points.p_base[ie]
            Sp = camera_points.cov_base[ic] + encoder_points.cov_base[ie]
            pm2 = np.einsum("ni,ni->n", diff, np.linalg.solve(Sp, diff[..., None])[..., 0])
    return Consistency(
        difference=d, covariance=S, mahalanobis2=m2, p_value=_chi2_sf(m2, 6),
        threshold=_chi2_ppf(CONSISTENCY_LEVEL, 6), contributions=d * Si_d, z_scores=d / np.sqrt(np.diag(S)),
        points=PointConsistency(frames, diff, pm2, _chi2_ppf(CONSISTENCY_LEVEL, 3)),
        residual_p={"camera": residual_consistency(camera.result), "encoders": residual_consistency(encoders.result)},
    )
