"""``result.json``: the one place where a run's records become JSON.

:func:`result_to_json` turns a :class:`pipeline.run.RunResult` (its stage
records) into the document; :func:`write_result` writes the same document
atomically, byte for byte what ``json.dumps(result_to_json(run), indent=1)``
gives, but streamed: its per-frame and per-pair arrays (residuals, the
filter's steps, the frames used, the per-frame consistency) are written an
element at a time from the records, so that the document is never held
whole (at 10,000 frames it would be ~50 MiB of Python objects and its text
~100 MiB more while encoding). The document's shape is described field by
field in ``docs/conventions.md`` ("result.json").
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from cameras.transforms import R_to_quat, skew, vec6_from_T
from pipeline.estimation.consistency import CONSISTENCY_LEVEL, PARAMETERS
from pipeline.model import model_json

__all__ = ["RESULT_FORMAT", "RESULT_VERSION", "COVARIANCE_DOC", "pose_json", "estimate_json", "sensor_json",
           "fusion_json", "consistency_json", "sensors_json", "best_estimate", "result_to_json", "write_result",
           "Rows", "write_json"]

RESULT_FORMAT = "basecal-result"
RESULT_VERSION = 1

COVARIANCE_DOC = (
    "covariance of xi = [rho (mm), omega (rad)] with T = exp_se3(xi) @ T_hat, "
    "exp_se3(xi) = [[exp(omega), rho], [0, 1]]; order [x, y, z, rx, ry, rz]; "
    "translation_covariance_mm2 is the covariance of T's translation itself"
)


class Rows:
    """A JSON array whose elements are produced one at a time (by :func:`write_json`, never held together).

    ``Rows(iterable)`` stands where a list would be in a document;
    :func:`write_json` writes it as that list; it can be iterated once.
    """

    __slots__ = ("items",)

    def __init__(self, items: Iterable) -> None:
        self.items = items

    def __iter__(self) -> Iterator:
        return iter(self.items)


#: How a document builder makes an array: ``list`` (held) or :class:`Rows` (streamed).
MakeRows = Callable[[Iterable], "list | Rows"]


def pose_json(T: np.ndarray, cov: np.ndarray) -> dict:
    """A transform with its 6x6 covariance (of ``xi``) in every form ``result.json`` gives."""
    T = np.asarray(T, float)
    cov = np.asarray(cov, float)
    G = np.hstack([np.eye(3), -skew(T[:3, 3])])  # d t / d xi
    return {
        "T_planned_actual": T.tolist(),
        "translation_mm": T[:3, 3].tolist(),
        "euler_zyx_rad": vec6_from_T(T)[3:].tolist(),
        "quaternion_wxyz": R_to_quat(T[:3, :3]).tolist(),
        "covariance": cov.tolist(),
        "std": np.sqrt(np.clip(np.diag(cov), 0, None)).tolist(),
        "translation_covariance_mm2": (G @ cov @ G.T).tolist(),
    }


def _residual_rows(res, points) -> Iterator[dict]:
    for k, p in enumerate(points):
        yield {
            "point": int(p),
            "residual_mm": np.asarray(res.residuals_mm[k]).tolist(),
            "norm_mm": float(res.residual_norms_mm[k]),
            "mahalanobis": None if res.mahalanobis is None else float(res.mahalanobis[k]),
            "inlier": bool(res.inliers[k]),
        }


def estimate_json(res, points, source: str, rows: MakeRows = list) -> dict:
    """An :class:`~pipeline.estimation.estimators.EstimateResult` with its per-pair residuals
    (an array made by ``rows``: ``list``, or :class:`Rows` to stream them)."""
    out = pose_json(res.T_planned_actual, res.covariance)
    out.update(
        {
            "source": source,
            "method": res.method,
            "iterations": int(res.iterations),
            "converged": bool(res.converged),
            "n_pairs": len(points),
            "residuals": rows(_residual_rows(res, points)),
            "rms_residual_mm": float(np.sqrt(np.mean(np.square(res.residual_norms_mm)))),
            "history": [np.asarray(h).tolist() for h in res.history],
            "cost_history": [float(c) for c in res.cost_history],
        }
    )
    return out


def sensor_json(est, rows: MakeRows = list) -> dict:
    """A :class:`~pipeline.estimation.stages.SensorEstimate`: the estimate, and the paper's as ``paper``."""
    entry = estimate_json(est.result, est.pairs.points, est.sensor, rows)
    if est.reference is not None:
        ref = est.reference
        entry["paper"] = estimate_json(ref, est.pairs.points, f"{est.sensor} (paper's Gauss-Newton, eqs 4-6)", rows)
        entry["paper"]["iterations_practical"] = ref.info.get("iterations_practical")
    return entry


def fusion_json(fusion, rows: MakeRows = list) -> dict:
    """A :class:`~pipeline.estimation.stages.Fusion`: the decided estimate, what was left out, the batch check."""
    entry = pose_json(fusion.T_planned_actual, fusion.covariance)
    entry.update({"source": "fused", "method": fusion.decision, "trusted": fusion.trusted,
                  "fallback_sensor": fusion.fallback_sensor, "n_updates": fusion.result.n_updates,
                  "gated": rows({"sensor": m.sensor, "point": int(m.point), "frame": int(m.frame), "reason": why}
                                for m, why in fusion.excluded)})
    if fusion.decision != "kalman":
        entry["filter"] = pose_json(fusion.result.T_planned_actual, fusion.result.covariance)
    steps = fusion.result.steps
    kept = [m for m, g in zip(steps.measurements, steps.gated) if not g]
    entry["batch"] = estimate_json(fusion.batch, [m.point for m in kept], "batch weighted, both sensors", rows)
    entry["batch_difference_sigma"] = np.asarray(fusion.batch_difference_sigma, float).tolist()
    return entry


def consistency_json(c, rows: MakeRows = list) -> dict | None:
    """A :class:`~pipeline.estimation.consistency.Consistency` (None when one sensor has no estimate)."""
    if c is None:
        return None
    p = c.points
    return {
        "consistent": c.consistent,
        "level": CONSISTENCY_LEVEL,
        "mahalanobis": c.sigma,
        "chi2": c.mahalanobis2,
        "dof": 6,
        "p_value": c.p_value,
        "threshold_chi2": c.threshold,
        "parameters": list(PARAMETERS),
        "difference": np.asarray(c.difference).tolist(),
        "difference_units": ["mm", "mm", "mm", "rad", "rad", "rad"],
        "covariance": np.asarray(c.covariance).tolist(),
        "z_scores": np.asarray(c.z_scores).tolist(),
        "contributions": np.asarray(c.contributions).tolist(),
        "carried_by": c.carried_by,
        "residual_p": {k: float(v) for k, v in c.residual_p.items()},
        "points": {
            "threshold_chi2": p.threshold, "dof": 3, "n": int(len(p.frames)), "n_beyond": p.n_beyond,
            "frames": rows({"frame": int(f), "difference_mm": np.asarray(p.difference_mm[k]).tolist(),
                            "chi2": float(p.mahalanobis2[k])} for k, f in enumerate(p.frames)),
        },
        "summary": c.summary(),
    }


def sensors_json(run, rows: MakeRows = list) -> dict:
    """``result.json``'s ``sensors`` of a :class:`pipeline.run.RunResult`: every requested estimate, by sensor."""
    out = {s: sensor_json(e, rows) for s, e in run.estimates.items() if s in run.requested}
    if run.fusion is not None:
        out["fused"] = fusion_json(run.fusion, rows)
    return out


def best_estimate(sensors: dict, requested) -> dict | None:
    """The best of ``sensors`` (:func:`sensors_json`): fused, else encoders, else camera; None if none was requested."""
    for key in ("fused", "encoders", "camera"):
        if key in sensors and key in requested:
            return sensors[key]
    return None


def result_to_json(run, rows: MakeRows = list) -> dict:
    """The ``result.json`` document of a :class:`pipeline.run.RunResult`.

    The top-level transform is the best estimate (fused, else encoders, else
    camera); every sensor's estimate is under ``sensors``. With ``rows=Rows``
    the per-frame and per-pair arrays are left as :class:`Rows`, to be
    written by :func:`write_json` straight from the records.
    """
    sensors = sensors_json(run, rows)
    best = best_estimate(sensors, run.requested)
    if best is None:
        run.best()  # raises RunError: no estimate
    return {
        "format": RESULT_FORMAT,
        "version": RESULT_VERSION,
        "dataset": run.dataset,
        "name": run.name,
        "source": best["source"],
        "T_planned_actual": best["T_planned_actual"],
        "translation_mm": best["translation_mm"],
        "euler_zyx_rad": best["euler_zyx_rad"],
        "quaternion_wxyz": best["quaternion_wxyz"],
        "covariance": best["covariance"],
        "covariance_parameterisation": COVARIANCE_DOC,
        "std": best["std"],
        "trusted": run.trusted,
        "sensors": sensors,
        "consistency": consistency_json(run.consistency, rows),
        "frames": {"used": rows(run.iter_frames_used()), "rejected": run.frames_rejected},
        "depth_model": run.depth_model,
        "model": model_json(getattr(run, "model", None)),
        "area_law": run.area_law,
        "noise": run.noise.to_json(),
        "online": rows(() if run.fusion is None else (st.to_json() for st in run.fusion.result.steps)),
        "warnings": run.warnings,
        "timing_s": run.timing_s,
    }


def _streams(value) -> bool:
    """Whether ``value`` is, or is a dict holding at any depth, a :class:`Rows`."""
    return isinstance(value, Rows) or isinstance(value, dict) and any(_streams(v) for v in value.values())


def _dumps(value, level: int) -> str:
    """``value`` as ``json.dumps(..., indent=1)`` writes it nested ``level`` deep."""
    text = json.dumps(value, indent=1)
    return text.replace("\n", "\n" + " " * level) if level else text  # (JSON text has no raw newline in a string)


def write_json(fh, value, level: int = 0) -> None:
    """Write ``value`` to the text file ``fh`` as ``json.dumps(value, indent=1)`` would, its :class:`Rows`
    element by element (each encoded, written and dropped; dicts holding them are walked)."""
    pad = " " * (level + 1)
    if isinstance(value, Rows):
        first = True
        for item in value:
            fh.write(("[\n" if first else ",\n") + pad + _dumps(item, level + 1))
            first = False
        fh.write("[]" if first else "\n" + " " * level + "]")
    elif _streams(value):
        for k, (key, v) in enumerate(value.items()):
            if not isinstance(key, str):
                raise TypeError(f"write_json: a dict holding Rows needs str keys, got {key!r}")
            fh.write(("{\n" if k == 0 else ",\n") + pad + json.dumps(key) + ": ")
            write_json(fh, v, level + 1)
        fh.write("\n" + " " * level + "}")
    else:
        fh.write(_dumps(value, level))


def write_result(run, out_dir: str | os.PathLike) -> Path:
    """Write ``out_dir/result.json`` atomically (temporary file in ``out_dir``, then rename); returns its path.

    The text is ``json.dumps(result_to_json(run), indent=1)`` and a newline,
    streamed from the records (:func:`write_json`): the memory it takes does
    not grow with the number of frames.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = result_to_json(run, Rows)
    fd, tmp = tempfile.mkstemp(prefix=".result-", suffix=".json", dir=out)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; a result is an ordinary file
        with os.fdopen(fd, "w") as fh:
            write_json(fh, doc)
            fh.write("\n")
        os.replace(tmp, out / "result.json")
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out / "result.json"
