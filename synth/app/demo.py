"""``basecal demo``: the embedded default dataset through the whole pipeline.

Runs :func:`pipeline.run.run_pipeline` on ``datasets/demo/``, writes
``result.json``, and prints each sensor's estimate beside the truth (the demo
dataset is synthetic, so ``truth.json`` exists; reading it here is accuracy
reporting, not estimation).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cameras.transforms import rotation_angle, vec6_from_T
from pipeline.io.dataset import load_truth
from pipeline.run import run_pipeline, write_result

__all__ = ["run_demo", "format_summary", "accuracy_table"]


def format_summary(result) -> str:
    """A short human summary of a run (what ``basecal run`` prints)."""
    n_cam = sum(1 for f in result.frames_used if f["camera"])
    n_enc = sum(1 for f in result.frames_used if f["encoders"])
    lines = [f"dataset {result.name}: {len(result.frames_used)} frames used ({n_cam} images, {n_enc} joint readings), "
             f"{len(result.frames_rejected)} rejected"]
    for r in result.frames_rejected:
        what = {"camera": "the image", "encoders": "the joints"}.get(r.get("sensor"), "the whole frame")
        lines.append(f"  rejected {what} of frame {r['frame']} ({r.get('session')}, point {r.get('point')}): {r['reason']}")
    lines.append(f"{'sensor':<10} {'x mm':>9} {'y mm':>9} {'z mm':>9} {'phi deg':>9} {'theta deg':>9} {'psi deg':>9}  "
                 f"{'std xyz mm':>22}  iters")
    for key in ("camera", "encoders", "fused"):
        e = result.sensors.get(key)
        if e is None:
            continue
        t = e["translation_mm"]
        a = np.degrees(e["euler_zyx_rad"])
        s = e["std"][:3]
        it = e.get("iterations", e.get("n_updates", ""))
        lines.append(f"{key:<10} {t[0]:9.3f} {t[1]:9.3f} {t[2]:9.3f} {a[0]:9.4f} {a[1]:9.4f} {a[2]:9.4f}  "
                     f"{s[0]:6.3f} {s[1]:6.3f} {s[2]:6.3f}  {it}")
    for w in result.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def accuracy_table(result, T_true: np.ndarray) -> str:
    """Each sensor's (and the paper's reference) error against a known transform."""
    rows = [f"{'estimate':<34} {'translation error mm':>21} {'rotation error deg':>19} {'3-sigma mm':>11}"]
    for key in ("camera", "encoders", "fused"):
        e = result.sensors.get(key)
        if e is None:
            continue
        for label, entry in ((key, e), (f"{key}: paper's Gauss-Newton", e.get("paper"))):
            if entry is None:
                continue
            T = np.asarray(entry["T_planned_actual"])
            dt = np.linalg.norm(T[:3, 3] - T_true[:3, 3])
            dr = np.degrees(rotation_angle(T[:3, :3] @ T_true[:3, :3].T))
            s3 = 3 * np.sqrt(np.trace(np.asarray(entry["translation_covariance_mm2"])))
            rows.append(f"{label:<34} {dt:21.4f} {dr:19.5f} {s3:11.3f}")
    return "\n".join(rows)


def run_demo(dataset: Path, out: Path) -> int:
    """Run the main job on the embedded dataset; returns the exit status."""
    if not (Path(dataset) / "dataset.json").exists():
        raise FileNotFoundError(f"the embedded demo dataset is missing: {dataset}/dataset.json")
    result = run_pipeline(dataset)
    path = write_result(result, out)
    print(format_summary(result))
    truth_file = Path(dataset) / "truth.json"
    if truth_file.exists():
        T_true = np.asarray(load_truth(dataset)["T_planned_actual"], float)
        x = vec6_from_T(T_true)
        print()
        print(f"truth: translation {np.round(x[:3], 3).tolist()} mm, ZYX angles {np.round(np.degrees(x[3:]), 4).tolist()} deg")
        print(accuracy_table(result, T_true))
    print()
    print(f"result written to {path}")
    # the main job ends with the replanned circle and its tracking error
    from synth.app.replan_cmd import format_replan_summary, replan, write_outputs

    outcome = replan(path, dataset=dataset)
    write_outputs(outcome, Path(out) / "replan")
    print()
    print(format_replan_summary(outcome))
    print(f"replanned trajectory, tracking and plots written to {Path(out) / 'replan'}")
    return 0
