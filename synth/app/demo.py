"""``basecal demo``: the embedded default dataset through the whole pipeline.

Runs :func:`pipeline.run.run_pipeline` on ``datasets/demo/``, writes
``result.json``, and prints each sensor's estimate beside the truth (the demo
dataset is synthetic, so ``truth.json`` exists; reading it here is accuracy
reporting, not estimation).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cameras.transforms import rotation_angle, vec6_from_T
from pipeline.io.dataset import load_truth
from pipeline.run import run_pipeline, write_result
from synth.app.common import DEMO_DATASET, output_path, refuse_inside
from synth.app.run_cmd import format_summary
from synth.app.replan_cmd import format_replan_summary, replan, write_outputs

__all__ = ["run_demo", "accuracy_table", "add_demo_parser", "cmd_demo"]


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
    outcome = replan(path, dataset=dataset)
    write_outputs(outcome, Path(out) / "replan")
    print()
    print(format_replan_summary(outcome))
    print(f"replanned trajectory, tracking and plots written to {Path(out) / 'replan'}")
    return 0


def cmd_demo(args) -> int:
    """Handler of ``basecal demo``."""
    out = output_path(args.out)
    refuse_inside(out, DEMO_DATASET)
    return run_demo(DEMO_DATASET, out=out)


def add_demo_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``demo`` sub-command to an ``argparse`` sub-parsers object."""
    d = subparsers.add_parser("demo", help="the embedded default dataset through the pipeline")
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.set_defaults(func=cmd_demo)
    return d
