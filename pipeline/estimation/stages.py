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
from pipeline.estimation.estimators import EstimateResult, estimate_paper_gauss_newton, estimate_weighted
from pipeline.estimation.fusion import FusionResult, Measurement, kalman_fuse
from pipeline.estimation.pairs import PointPairs, check_observable, combine_pairs

__all__ = ["SensorEstimate", "Fusion", "estimate_sensor", "fuse_sensors", "BATCH_DISAGREEMENT_SIGMA", "SENSOR_ORDER"]

#: Filter-vs-batch difference (sigma) above which a run warns.
BATCH_DISAGREEMENT_SIGMA = 3.0

#: Order in which one frame's measurements enter the filter.
SENSOR_ORDER = ("camera", "encoders")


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
    """The fused estimate.

    Attributes
    ----------
    result : FusionResult
        The filter's final estimate, covariance and online steps.
    measurements : tuple of Measurement
        In arrival order.
    combined : PointPairs
        Both sensors' pairs combined point by point (its geometry was checked).
    batch : EstimateResult
        Weighted least squares (no robust loss) on the measurements the
        filter kept: the filter's own objective, solved in one batch.
    batch_difference_sigma : (6,) float
        ``|log(T_filter T_batch^-1)|`` over the filter's one-sigma, per axis.
    """

    result: FusionResult
    measurements: tuple
    combined: PointPairs
    batch: EstimateResult
    batch_difference_sigma: np.ndarray

    @property
    def T_planned_actual(self) -> np.ndarray:
        return self.result.T_planned_actual

    @property
    def covariance(self) -> np.ndarray:
        return self.result.covariance

    @property
    def gated(self) -> list[Measurement]:
        """The measurements the filter left out, in arrival order."""
        return [st.measurement for st in self.result.steps if st.gated]

    @property
    def warnings(self) -> list[str]:
        """What a user should know about the fusion, one line each."""
        out = [f"fused: the {m.sensor} measurement of point {m.point} is an outlier against the "
               "others (innovation beyond the filter's gate) and was left out" for m in self.gated]
        worst = float(np.max(self.batch_difference_sigma))
        if worst > BATCH_DISAGREEMENT_SIGMA:
            out.append(f"fused: the filter's estimate is {worst:.1f} sigma from "
                       "the batch estimate on the same data; inspect the online steps")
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
        for k in range(len(pr)):
            frame = int(max(pr.frame_planned[k], pr.frame_actual[k]))  # manifest order is arrival order
            rows.append(((frame, rank), Measurement(pr.p_planned[k], pr.p_actual[k], pr.cov_planned[k],
                                                    pr.cov_actual[k], sensor, int(pr.points[k]), frame=frame)))
    rows.sort(key=lambda r: r[0])
    return [m for _, m in rows]


def fuse_sensors(pairs: dict[str, PointPairs]) -> Fusion:
    """The Kalman filter over both sensors' pairs, in arrival order.

    Parameters
    ----------
    pairs : dict of str to PointPairs
        ``{"camera": ..., "encoders": ...}`` (either may be empty).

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
    combined = combine_pairs(*pairs.values())
    if len(combined) < 3:
        raise ValueError(f"only {len(combined)} grid point(s) with a usable pair of planned/actual frames; "
                         "need at least 3")
    check_observable(combined)
    ms = _measurements(pairs)
    fres = kalman_fuse(ms)
    kept = [st.measurement for st in fres.steps if not st.gated]
    # the same objective as the filter: plain weighted least squares, no robust loss
    batch = estimate_weighted(np.array([m.p_planned for m in kept]), np.array([m.p_actual for m in kept]),
                              np.array([m.cov_planned for m in kept]), np.array([m.cov_actual for m in kept]),
                              T0=fres.T_planned_actual, loss="linear", outlier_threshold=None)
    d = log_se3(fres.T_planned_actual @ invert_T(batch.T_planned_actual))
    return Fusion(fres, tuple(ms), combined, batch, np.abs(d) / np.sqrt(np.diag(fres.covariance)))
