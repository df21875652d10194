"""Stages 5 and 6 of ``basecal run``: one estimate a sensor, and the fused estimate.

:func:`estimate_sensor` turns a sensor's :class:`~pipeline.estimation.pairs.PointPairs`
into a :class:`SensorEstimate` (the covariance-weighted robust maximum
likelihood from a closed-form start, and the paper's Gauss-Newton, eqs 4-6,
as the reference). :func:`fuse_sensors` runs the Kalman filter over both
sensors' pairs in the order the frames arrived and returns a :class:`Fusion`
record (the online estimate after every update, and the batch weighted
estimate on the same data for comparison).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cameras.transforms import invert_T, log_se3
from pipeline.estimation.consistency import CONSISTENCY_LEVEL, Consistency
from pipeline.estimation.estimators import EstimateResult, estimate_paper_gauss_newton, estimate_weighted
from pipeline.estimation.fusion import FusionResult, KalmanFusion, Measurement, measurement_arrays, stack_measurements
from pipeline.estimation.ml import FALLBACK_RULE, SENSOR_ORDER, choose_fallback
from pipeline.estimation.pairs import PointPairs, check_observable, combine_pairs

__all__ = ["SensorEstimate", "Fusion", "estimate_sensor", "fuse_sensors", "BATCH_DISAGREEMENT_SIGMA", "SENSOR_ORDER",
           "FALLBACK_RULE"]

#: Filter-vs-batch difference (sigma) above which a run warns.
BATCH_DISAGREEMENT_SIGMA = 3.0

# SENSOR_ORDER (the order in which one frame's measurements enter the filter) and FALLBACK_RULE
# (which sensor the fused estimate falls back to) are pipeline.estimation.ml's: the accuracy
# sweeps' fused row (ml.FusedML) decides as this stage does.


@dataclass(frozen=True, eq=False)
class SensorEstimate:
    """One sensor's estimate of ``T_planned_actual``.

    Attributes
    ----------
    sensor : str
        ``"camera"`` or ``"encoders"``.
    pairs : PointPairs
        The data.
    result : EstimateResult
        Covariance-weighted robust maximum likelihood (the estimate).
    reference : EstimateResult or None
        The paper's Gauss-Newton (eqs 4-6) on the same pairs, unweighted.
    """

    sensor: str
    pairs: PointPairs
    result: EstimateResult
    reference: EstimateResult | None = None


@dataclass(frozen=True, eq=False)
class Fusion:
    """The fused estimate, and how it was decided.

    Attributes
    ----------
    result : FusionResult
        The Kalman filter over both sensors' measurements in arrival order (the
        online estimate after every update), with the measurements that the
        single-sensor robust fits flagged as outliers left out. Its last step
        starts :attr:`batch`, which is the fused estimate.
    measurements : tuple of Measurement
        In arrival order.
    excluded : tuple of (Measurement, str)
        The measurements left out, with why.
    combined : PointPairs
        Both sensors' pairs combined point by point (its geometry was checked).
    batch : EstimateResult
        Weighted least squares (no robust loss) on the measurements the
        filter kept: the filter's own objective, solved in one batch.
    batch_difference_sigma : (6,) float
        ``|log(T_filter T_batch^-1)|`` over the filter's one-sigma, per axis.
    consistency : Consistency or None
        Camera against encoders (None when one sensor has no estimate).
    decision : str
        ``"kalman"`` (the filter's, refined in one batch: :attr:`batch`), or ``"fallback"`` when the
        sensors disagree: then the estimate is ``fallback_sensor``'s, its
        covariance inflated by the disagreement (``docs/conventions.md``).
    fallback_sensor : str or None
    T_planned_actual : (4, 4) float
    covariance : (6, 6) float
        Of ``xi`` at ``T_planned_actual``.
    """

    result: FusionResult
    measurements: tuple
    excluded: tuple
    combined: PointPairs
    batch: EstimateResult
    batch_difference_sigma: np.ndarray
    consistency: Consistency | None
    decision: str
    fallback_sensor: str | None
    T_planned_actual: np.ndarray
    covariance: np.ndarray

    @property
    def gated(self) -> list[Measurement]:
        """The measurements the filter left out, in arrival order."""
        steps = self.result.steps
        return [m for m, g in zip(steps.measurements, steps.gated) if g]

    @property
    def trusted(self) -> bool:
        """The sensors agree (or only one was there to fuse)."""
        return self.decision == "kalman"

    @property
    def warnings(self) -> list[str]:
        """What a user should know about the fusion, one line each."""
        out = [f"fused: the {m.sensor} measurement of point {m.point} was left out: {why}" for m, why in self.excluded]
        worst = float(np.max(self.batch_difference_sigma))
        if worst > BATCH_DISAGREEMENT_SIGMA:
            out.append(f"fused: the filter's estimate is {worst:.1f} sigma from "
                       "the batch estimate on the same data; inspect the online steps")
        if self.decision == "fallback":
            out.append(f"fused: {self.consistency.summary()}; the fused estimate is the {self.fallback_sensor}' "
                       f"alone ({FALLBACK_RULE}), its covariance inflated by the disagreement")
        return out


def estimate_sensor(pairs: PointPairs, *, reference: bool = True) -> SensorEstimate:
    """One sensor's estimate from its pairs.

    Parameters
    ----------
    pairs : PointPairs
    reference : bool
        Also run the paper's Gauss-Newton (eqs 4-6).

    Returns
    -------
    SensorEstimate

    Raises
    ------
    pipeline.estimation.estimators.DegenerateGeometryError
        Fewer than 3 pairs, or points collinear within their noise.
    ValueError
        The estimator cannot proceed (the message says why).
    """
    check_observable(pairs)
    res = estimate_weighted(*pairs.arrays())
    ref = estimate_paper_gauss_newton(pairs.p_planned, pairs.p_actual) if reference else None
    return SensorEstimate(pairs.sensor, pairs, res, ref)


def _measurements(pairs: dict[str, PointPairs]) -> list[Measurement]:
    """Both sensors' pairs as filter measurements, in the order their second frame arrived."""
    rows = []
    for rank, sensor in enumerate(SENSOR_ORDER):
        pr = pairs.get(sensor)
        if pr is None:
            continue
        table = measurement_arrays(*pr.arrays())  # the pairs' own arrays, shared by the measurements
        frames = np.maximum(pr.frame_planned, pr.frame_actual).tolist()  # manifest order is arrival order
        for k, (frame, point) in enumerate(zip(frames, np.asarray(pr.points).tolist())):
            rows.append(((frame, rank), Measurement.from_arrays(table, k, sensor, point, frame)))
    rows.sort(key=lambda r: r[0])
    return [m for _, m in rows]


def _left_out(estimates: dict) -> dict[tuple[str, int], str]:
    """``{(sensor, point): why}`` of the pairs a single-sensor robust fit flagged as outliers."""
    out = {}
    for sensor, est in estimates.items():
        res = est.result
        for k, pt in enumerate(est.pairs.points):
            if not res.inliers[k]:
                d = "" if res.mahalanobis is None else f" (Mahalanobis {res.mahalanobis[k]:.1f})"
                out[(sensor, int(pt))] = f"an outlier in the {sensor}-only robust fit{d}"
    return out


def _fallback(estimates: dict, consistency: Consistency) -> tuple[str, np.ndarray, np.ndarray]:
    """The sensor to trust when the two disagree, its estimate and its inflated covariance
    (:func:`pipeline.estimation.ml.choose_fallback`, :data:`FALLBACK_RULE`)."""
    ok = {s: consistency.residual_p[s] >= 1.0 - CONSISTENCY_LEVEL for s in SENSOR_ORDER}
    return choose_fallback(ok, {s: estimates[s].result.T_planned_actual for s in SENSOR_ORDER},
                           {s: estimates[s].result.covariance for s in SENSOR_ORDER})


def fuse_sensors(pairs: dict[str, PointPairs], estimates: dict | None = None,
                 consistency: Consistency | None = None) -> Fusion:
    """The fused estimate of both sensors.

    Parameters
    ----------
    pairs : dict of str to PointPairs
        ``{"camera": ..., "encoders": ...}`` (either may be empty).
    estimates : dict of str to SensorEstimate, optional
        The single-sensor robust fits: the pairs they flag as outliers are
        left out of the filter (the filter has no gate of its own, so the
        result does not depend on the order of the frames).
    consistency : Consistency, optional
        :func:`pipeline.estimation.consistency.check_consistency` of the two
        estimates. When the sensors disagree, the fused estimate falls back
        to one sensor (:data:`FALLBACK_RULE`) with its covariance inflated by
        the disagreement, and says so.

    Returns
    -------
    Fusion

    Raises
    ------
    pipeline.estimation.estimators.DegenerateGeometryError
        Fewer than 3 grid points with a pair from any sensor, or collinear within the noise.
    ValueError
        The filter cannot reach an observable state.
    """
    estimates = estimates or {}
    combined = combine_pairs(*pairs.values())
    if len(combined) < 3:
        raise ValueError(f"only {len(combined)} grid point(s) with a usable pair of planned/actual frames; "
                         "need at least 3")
    check_observable(combined)
    ms = _measurements(pairs)
    left_out = _left_out(estimates)
    kf = KalmanFusion(gate=np.inf)
    excluded = []
    for m in ms:
        why = left_out.get((m.sensor, m.point))
        if why is None:
            kf.update(m)
        else:
            kf.refuse(m)
            excluded.append((m, why))
    fres = kf.result()
    kept = [m for m, g in zip(fres.steps.measurements, fres.steps.gated) if not g]
    # the same objective as the filter: plain weighted least squares, no robust loss
    batch = estimate_weighted(*stack_measurements(kept), T0=fres.T_planned_actual, loss="linear",
                              outlier_threshold=None)
    d = log_se3(fres.T_planned_actual @ invert_T(batch.T_planned_actual))
    # the estimate is the filter's objective solved in one batch from the filter's end point: every
    # measurement weighted at the final rotation (the filter weighs early ones at the rotation known
    # when they arrived), so the result depends neither on the frames' order nor on rounding in the path
    decision, chosen, T, C = "kalman", None, batch.T_planned_actual, batch.covariance
    if consistency is not None and not consistency.consistent:
        decision = "fallback"
        chosen, T, C = _fallback(estimates, consistency)
    return Fusion(fres, tuple(ms), tuple(excluded), combined, batch, np.abs(d) / np.sqrt(np.diag(fres.covariance)),
                  consistency, decision, chosen, T, C)
