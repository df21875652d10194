"""``result.json``: the one place where a run's records become JSON.

:func:`result_to_json` turns a :class:`pipeline.run.RunResult` (its stage
records) into the document; :func:`write_result` writes it atomically. The
document's shape is described field by field in ``docs/conventions.md``
("result.json").
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from cameras.transforms import R_to_quat, skew, vec6_from_T
from pipeline.estimation.consistency import CONSISTENCY_LEVEL, PARAMETERS
from pipeline.model import model_json

__all__ = ["RESULT_FORMAT", "RESULT_VERSION", "COVARIANCE_DOC", "pose_json", "estimate_json", "sensor_json",
           "fusion_json", "consistency_json", "result_to_json", "write_result"]

RESULT_FORMAT = "basecal-result"
RESULT_VERSION = 1

COVARIANCE_DOC = (
    "covariance of xi = [rho (mm), omega (rad)] with T = exp_se3(xi) @ T_hat, "
    "exp_se3(xi) = [[exp(omega), rho], [0, 1]]; order [x, y, z, rx, ry, rz]; "
    "translation_covariance_mm2 is the covariance of T's translation itself"
)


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


def estimate_json(res, points, source: str) -> dict:
    """An :class:`~pipeline.estimation.estimators.EstimateResult` with its per-pair residuals."""
    out = pose_json(res.T_planned_actual, res.covariance)
    out.update(
        {
            "source": source,
            "method": res.method,
            "iterations": int(res.iterations),
            "converged": bool(res.converged),
            "n_pairs": len(points),
            "residuals": [
                {
                    "point": int(p),
                    "residual_mm": np.asarray(res.residuals_mm[k]).tolist(),
                    "norm_mm": float(res.residual_norms_mm[k]),
                    "mahalanobis": None if res.mahalanobis is None else float(res.mahalanobis[k]),
                    "inlier": bool(res.inliers[k]),
                }
                for k, p in enumerate(points)
            ],
            "rms_residual_mm": float(np.sqrt(np.mean(np.square(res.residual_norms_mm)))),
            "history": [np.asarray(h).tolist() for h in res.history],
            "cost_history": [float(c) for c in res.cost_history],
        }
    )
    return out


def sensor_json(est) -> dict:
    """A :class:`~pipeline.estimation.stages.SensorEstimate`: the estimate, and the paper's as ``paper``."""
    entry = estimate_json(est.result, est.pairs.points, est.sensor)
    if est.reference is not None:
        ref = est.reference
        entry["paper"] = estimate_json(ref, est.pairs.points, f"{est.sensor} (paper's Gauss-Newton, eqs 4-6)")
        entry["paper"]["iterations_practical"] = ref.info.get("iterations_practical")
    return entry


def fusion_json(fusion) -> dict:
    """A :class:`~pipeline.estimation.stages.Fusion`: the decided estimate, what was left out, the batch check."""
    entry = pose_json(fusion.T_planned_actual, fusion.covariance)
    entry.update({"source": "fused", "method": fusion.decision, "trusted": fusion.trusted,
                  "fallback_sensor": fusion.fallback_sensor, "n_updates": fusion.result.n_updates,
                  "gated": [{"sensor": m.sensor, "point": int(m.point), "frame": int(m.frame), "reason": why}
                            for m, why in fusion.excluded]})
    if fusion.decision != "kalman":
        entry["filter"] = pose_json(fusion.result.T_planned_actual, fusion.result.covariance)
    kept = [st.measurement for st in fusion.result.steps if not st.gated]
    entry["batch"] = estimate_json(fusion.batch, [m.point for m in kept], "batch weighted, both sensors")
    entry["batch_difference_sigma"] = np.asarray(fusion.batch_difference_sigma, float).tolist()
    return entry


def consistency_json(c) -> dict | None:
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
            "frames": [{"frame": int(f), "difference_mm": np.asarray(p.difference_mm[k]).tolist(),
                        "chi2": float(p.mahalanobis2[k])} for k, f in enumerate(p.frames)],
        },
        "summary": c.summary(),
    }


def result_to_json(run) -> dict:
    """The ``result.json`` document of a :class:`pipeline.run.RunResult`.

    The top-level transform is the best estimate (fused, else encoders, else
    camera); every sensor's estimate is under ``sensors``.
    """
    sensors = run.sensors
    best = run.best()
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
        "consistency": consistency_json(run.consistency),
        "frames": {"used": run.frames_used, "rejected": run.frames_rejected},
        "depth_model": run.depth_model,
        "model": model_json(getattr(run, "model", None)),
        "area_law": run.area_law,
        "noise": run.noise.to_json(),
        "online": run.online,
        "warnings": run.warnings,
        "timing_s": run.timing_s,
    }


def write_result(run, out_dir: str | os.PathLike) -> Path:
    """Write ``out_dir/result.json`` atomically (temporary file, then rename); returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result_to_json(run), indent=1)
    fd, tmp = tempfile.mkstemp(prefix=".result-", suffix=".json", dir=out)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; a result is an ordinary file
        with os.fdopen(fd, "w") as fh:
            fh.write(text + "\n")
        os.replace(tmp, out / "result.json")
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out / "result.json"
