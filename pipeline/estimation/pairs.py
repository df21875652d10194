"""Stage 4: planned/actual point pairs, the input of every estimator.

A grid point measured at both bases by one sensor is a pair
``(p_planned, p_actual)`` with covariances. :func:`pair_points` builds them
from :meth:`pipeline.io.dataset.Dataset.pairs` and a sensor's points record;
:func:`combine_pairs` merges several sensors' pairs point by point
(information weighting); :func:`check_observable` refuses point sets whose
geometry cannot fix a rotation given their noise.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from pipeline.estimation.chi2 import chi2_ppf
from pipeline.estimation.estimators import DegenerateGeometryError

__all__ = ["PointPairs", "pair_points", "combine_pairs", "check_observable", "COLLINEAR_NOISE_P"]

#: Chi-square tail probability below which a point set is "collinear within its
#: noise": the perpendicular scatter about its best-fit line is no larger than
#: the points' own covariances explain, so the rotation about that line is
#: fixed by noise alone (the estimators' purely geometric test passes noisy
#: points that are nominally collinear).
COLLINEAR_NOISE_P = 1.0e-3


@functools.lru_cache(maxsize=1024)
def _chi2_quantile(dof: int) -> float:
    """The chi-square quantile at 1 - :data:`COLLINEAR_NOISE_P` for ``dof`` degrees of freedom."""
    return float(chi2_ppf(1.0 - COLLINEAR_NOISE_P, dof))


@dataclass(frozen=True, eq=False)
class PointPairs:
    """Grid points seen from both bases, by increasing point.

    Attributes
    ----------
    sensor : str
        ``"camera"``, ``"encoders"`` or ``"combined"`` (:func:`combine_pairs`).
    points : (K,) int
        Grid-point indices.
    frame_planned, frame_actual : (K,) int
        The frames (manifest ``frames[]``) each pair came from; -1 for combined pairs.
    p_planned : (K, 3) float, mm, planned frame
    p_actual : (K, 3) float, mm, actual frame
    cov_planned, cov_actual : (K, 3, 3) float, mm²
    """

    sensor: str
    points: np.ndarray
    frame_planned: np.ndarray
    frame_actual: np.ndarray
    p_planned: np.ndarray
    p_actual: np.ndarray
    cov_planned: np.ndarray
    cov_actual: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(p_planned, p_actual, cov_planned, cov_actual)``, the estimators' arguments."""
        return self.p_planned, self.p_actual, self.cov_planned, self.cov_actual


def _make(sensor, points, fp, fa, pp, pa, cp, ca) -> PointPairs:
    return PointPairs(sensor, np.asarray(points, int).reshape(-1), np.asarray(fp, int).reshape(-1),
                      np.asarray(fa, int).reshape(-1), np.asarray(pp, float).reshape(-1, 3),
                      np.asarray(pa, float).reshape(-1, 3), np.asarray(cp, float).reshape(-1, 3, 3),
                      np.asarray(ca, float).reshape(-1, 3, 3))


def pair_points(ds, pts) -> PointPairs:
    """The pairs of one sensor's points.

    Parameters
    ----------
    ds : pipeline.io.dataset.Dataset
    pts : pipeline.vision.points.CameraPoints or pipeline.robot.encoders.EncoderPoints
        Anything with ``sensor`` and ``by_frame()``.

    Returns
    -------
    PointPairs
        Every grid point whose planned and actual frames both have a point.
    """
    have = pts.by_frame()
    rows = [(a, b) for a, b in ds.pairs() if a.index in have and b.index in have]
    return _make(pts.sensor, [a.point for a, _ in rows], [a.index for a, _ in rows], [b.index for _, b in rows],
                 [have[a.index][0] for a, _ in rows], [have[b.index][0] for _, b in rows],
                 [have[a.index][1] for a, _ in rows], [have[b.index][1] for _, b in rows])


def combine_pairs(*pairs: PointPairs) -> PointPairs:
    """Each grid point's measurements over several sensors, combined by information weighting.

    Returns
    -------
    PointPairs
        ``sensor="combined"``, one pair a point seen by any of them, by point.
    """
    acc: dict[int, list] = {}
    for pr in pairs:
        for k, pt in enumerate(pr.points):
            acc.setdefault(int(pt), []).append((pr.p_planned[k], pr.p_actual[k], pr.cov_planned[k], pr.cov_actual[k]))
    out = []
    for j in (0, 1):  # planned, actual
        P, C = [], []
        for pt in sorted(acc):
            Ck = np.linalg.inv(sum(np.linalg.inv(m[2 + j]) for m in acc[pt]))
            P.append(Ck @ sum(np.linalg.inv(m[2 + j]) @ m[j] for m in acc[pt]))
            C.append(Ck)
        out += [P, C]
    n = len(acc)
    return _make("combined", sorted(acc), [-1] * n, [-1] * n, out[0], out[2], out[1], out[3])


def _noise_degeneracy(p: np.ndarray, C: np.ndarray, name: str) -> str | None:
    """Why points ``p`` (N, 3) with covariances ``C`` (N, 3, 3) cannot fix a rotation
    given their noise (collinear within the noise), or None."""
    n = len(p)
    w = 1.0 / np.maximum(np.trace(C, axis1=1, axis2=2), 1e-12)  # precise points steer the line
    c = p - (w @ p) / w.sum()
    u = np.linalg.svd(np.sqrt(w)[:, None] * c, full_matrices=False)[2][0]
    P = np.eye(3) - np.outer(u, u)
    r = c @ P
    M = np.linalg.pinv(P @ C @ P, hermitian=True)  # (n, 3, 3)
    stat = float(np.einsum("ni,nij,nj->", r, M, r))
    dof = 2 * (n - 2)
    if dof <= 0 or stat < _chi2_quantile(dof):
        return (f"need at least 3 non-collinear grid points; the {n} points in {name} lie on a line "
                f"within their noise (chi-square {stat:.3g} on {dof} dof): the rotation about it is undetermined "
                "(degenerate geometry); add grid points off that line")
    return None


def check_observable(pairs: PointPairs, *, min_pairs: int = 3) -> None:
    """Refuse pairs that cannot determine ``T_planned_actual``.

    Raises
    ------
    DegenerateGeometryError
        Fewer than ``min_pairs`` pairs, or either side collinear within its
        noise (a chi-square test of the scatter about the best-fit line at
        :data:`COLLINEAR_NOISE_P`).
    """
    if len(pairs) < min_pairs:
        raise DegenerateGeometryError(
            f"only {len(pairs)} usable pair(s) of planned/actual frames; need at least {min_pairs}")
    why = _noise_degeneracy(pairs.p_planned, pairs.cov_planned, "p_planned") or \
        _noise_degeneracy(pairs.p_actual, pairs.cov_actual, "p_actual")
    if why:
        raise DegenerateGeometryError(why)
