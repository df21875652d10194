"""The rows of the accuracy sweeps: the registered estimators, each on the data it runs on.

Every estimator of :data:`pipeline.estimation.estimators.ESTIMATORS` contributes
its rows (:attr:`~pipeline.estimation.estimators.Estimator.sweep`); :func:`sweep_rows`
collects them in registration order as :class:`SweepRow` (name, estimator,
data, label, options), the data one of :data:`SENSOR_BOUNDS` (the bound each
data source is scored against) or ``baseline``. :func:`estimate_all_batch` runs
every row's estimator vectorised over the trials of
:class:`synth.accuracy.draws.MeasurementDraws`, :func:`estimate_all_library`
one trial at a time on its point pairs (``_draw_pairs`` takes one trial's pairs
from the draws).

Part of :mod:`synth.accuracy.montecarlo` until it was split by idea (which
re-exports these names; its ``ESTIMATORS`` and ``ESTIMATOR_INFO`` follow
:func:`sweep_rows`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.estimation.estimators import ESTIMATORS as REGISTRY
from pipeline.estimation.estimators import get_estimator
from synth.accuracy.draws import MeasurementDraws, _fuse_points

__all__ = ["SENSOR_BOUNDS", "SweepRow", "sweep_rows", "estimate_all_batch", "estimate_all_library"]

#: The bound each data source is scored against.
SENSOR_BOUNDS = {"camera": "camera", "encoders": "encoders", "both": "fused", "per_point": "fused"}


# =========================================================================== the estimators (the registry)
@dataclass(frozen=True)
class SweepRow:
    """One row of a sweep: a registered estimator on one kind of data.

    Attributes
    ----------
    name : str
        The row's name in the results (``camera``, ``fused``, ...).
    estimator : str
        The name in :data:`pipeline.estimation.estimators.ESTIMATORS`.
    data : str
        ``camera``, ``encoders``, ``both``, ``per_point`` or ``baseline``.
    label : str
    options : dict
        For the estimator's ``estimate_batch`` / ``estimate``.
    """

    name: str
    estimator: str
    data: str
    label: str
    options: dict = field(default_factory=dict)

    def source(self, baseline_sensor: str) -> str:
        """The data this row runs on, with ``baseline`` resolved."""
        return baseline_sensor if self.data == "baseline" else self.data


def sweep_rows() -> tuple[SweepRow, ...]:
    """The rows of the accuracy sweeps: every registered estimator's (:attr:`Estimator.sweep`), in
    registration order. Registering an estimator (one class) adds its rows."""
    rows = []
    for est in REGISTRY.values():
        for name, data, label, options in est.sweep_rows():
            if data not in SENSOR_BOUNDS and data != "baseline":
                raise ValueError(f"estimator {est.name!r}: sweep data {data!r} is not one of "
                                 f"{sorted(SENSOR_BOUNDS) + ['baseline']}")
            rows.append(SweepRow(name, est.name, data, label, dict(options)))
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise ValueError(f"two sweep rows share a name: {names}")
    return tuple(rows)

def estimate_all_batch(draws: MeasurementDraws, baseline_sensor: str = "camera", rows=None) -> dict:
    """Every sweep row's estimator on every trial of ``draws``, vectorised (``estimate_batch``).

    Returns
    -------
    dict
        row name -> ``(T (M, 4, 4), cov (M, 6, 6), ok (M,) bool, seconds)``.
    """
    out = {}
    for row in sweep_rows() if rows is None else rows:
        src = row.source(baseline_sensor)
        pp, pa, cp, ca = draws.sensor(src)
        est = get_estimator(row.estimator)
        opts = dict(row.options)
        if est.needs_sensors and src == "both":
            opts["sensors"] = draws.labels(src)
        t0 = time.perf_counter()
        res = est.estimate_batch(pp, pa, cp, ca, **opts)
        out[row.name] = (res.T_planned_actual, res.covariance, res.ok & draws.ok, time.perf_counter() - t0)
    return out


def estimate_all_library(pairs: dict, baseline_sensor: str = "camera", rows=None) -> dict:
    """Every sweep row's estimator on one trial, one problem at a time (``estimate``).

    Parameters
    ----------
    pairs : dict
        ``camera`` and ``encoders``: ``(pp (N, 3), pa (N, 3), cp (N, 3, 3), ca (N, 3, 3), points list)``;
        a sensor with fewer than 3 pairs makes its estimators fail.

    Returns
    -------
    dict
        row name -> ``(T (4, 4) or None, cov (6, 6) or None, seconds)``; None where the estimator raised.
    """
    cam, enc = pairs["camera"], pairs["encoders"]

    def both():
        # the arrival order of basecal run: the pair of point i completes with its actual frame,
        # camera measurement first, then the encoders'
        out = [[], [], [], []]
        labels.clear()
        for i in sorted(set(cam[4]) | set(enc[4])):
            for name, src in (("camera", cam), ("encoders", enc)):
                if i in src[4]:
                    k = src[4].index(i)
                    for j in range(4):
                        out[j].append(src[j][k])
                    labels.append(name)
        return tuple(np.array(o) for o in out)

    def per_point():
        # one pair a grid point: the information-weighted mean of the sensors that saw it
        out = [[], [], [], []]
        for i in sorted(set(cam[4]) | set(enc[4])):
            srcs = [src for src in (cam, enc) if i in src[4]]
            ks = [src[4].index(i) for src in srcs]
            for j, (pj, Cj) in enumerate(((0, 2), (1, 3))):
                p, C = srcs[0][pj][ks[0]], srcs[0][Cj][ks[0]]
                for src, k in zip(srcs[1:], ks[1:]):
                    p, C = _fuse_points(p, C, src[pj][k], src[Cj][k])
                out[pj].append(p)
                out[Cj].append(C)
        return tuple(np.array(o) for o in out)

    labels: list = []
    sources = {"camera": lambda: cam[:4], "encoders": lambda: enc[:4], "both": both, "per_point": per_point}
    out = {}
    for row in sweep_rows() if rows is None else rows:
        t0 = time.perf_counter()
        src = row.source(baseline_sensor)
        est = get_estimator(row.estimator)
        try:
            data = sources[src]()
            opts = dict(row.options)
            if est.needs_sensors and src == "both":
                opts["sensors"] = list(labels)
            r = est.estimate(*data, **opts)
            T, cov = r.T_planned_actual, r.covariance
        except (ValueError, np.linalg.LinAlgError):
            T, cov = None, None
        out[row.name] = (T, cov, time.perf_counter() - t0)
    return out


def _draw_pairs(draws: MeasurementDraws, m: int) -> dict:
    n = draws.cam_pp.shape[1]
    pts = list(range(n))
    return {
        "camera": (draws.cam_pp[m], draws.cam_pa[m], draws.cam_cp[m], draws.cam_ca[m], pts),
        "encoders": (draws.enc_pp[m], draws.enc_pa[m], draws.enc_cp[m], draws.enc_ca[m], pts),
    }
