"""Accuracy of `basecal run` on generated datasets with default noise, over seeds.

For each seed: generate the default dataset (2 x 18 frames, default noise),
run the pipeline with the silhouette depth model and with the paper's area
law, and compare every estimate with truth.json. Prints the median and 90th
percentile of the translation (mm) and rotation (deg) errors per estimator,
and the median ratio of the error to the estimate's own reported 1-sigma.

Targets (issue 3): fused median <= 0.3 mm and <= 0.05 deg; camera-only with
the silhouette depth <= 3 mm and <= 0.5 deg.

Usage: .venv/bin/python benchmarks/accuracy.py [--seeds 20] [--points 18]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def errors(entry: dict, T_true: np.ndarray) -> tuple[float, float, float]:
    from cameras.transforms import rotation_angle

    T = np.asarray(entry["T_planned_actual"])
    dt = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    dr = float(np.degrees(rotation_angle(T[:3, :3] @ T_true[:3, :3].T)))
    s = float(np.sqrt(np.trace(np.asarray(entry["translation_covariance_mm2"]))))
    return dt, dr, dt / s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--points", type=int, default=18)
    ap.add_argument("--first-seed", type=int, default=100)
    args = ap.parse_args()
    from pipeline.io.dataset import load_truth
    from pipeline.run import run_pipeline
    from synth.generate import GeneratorConfig, generate_to_folder

    data: dict[str, list] = {}
    for k in range(args.seeds):
        seed = args.first_seed + k
        with tempfile.TemporaryDirectory() as tmp:
            ds = Path(tmp) / "ds"
            generate_to_folder(ds, GeneratorConfig(n_points=args.points, seed=seed))
            T_true = np.asarray(load_truth(ds)["T_planned_actual"])
            for depth in ("silhouette", "area-law"):
                res = run_pipeline(ds, depth=depth)
                for sensor, entry in res.sensors.items():
                    if sensor == "encoders" and depth != "silhouette":
                        continue  # the depth model does not touch the encoders
                    label = sensor if sensor == "encoders" else f"{sensor} [{depth}]"
                    data.setdefault(label, []).append(errors(entry, T_true))
                    if "paper" in entry:
                        data.setdefault(f"{label} paper GN", []).append(errors(entry["paper"], T_true))
        print(f"seed {seed} done", file=sys.stderr)
    rows = []
    for label, e in data.items():
        a = np.array(e)
        rows.append({"estimator": label, "n": len(a),
                     "median_mm": float(np.median(a[:, 0])), "p90_mm": float(np.percentile(a[:, 0], 90)),
                     "median_deg": float(np.median(a[:, 1])), "p90_deg": float(np.percentile(a[:, 1], 90)),
                     "median_err_over_sigma": float(np.median(a[:, 2]))})
    report("accuracy", rows, ["estimator", "n", "median_mm", "p90_mm", "median_deg", "p90_deg", "median_err_over_sigma"],
           {"seeds": args.seeds, "points": args.points,
            "targets": {"fused_mm": 0.3, "fused_deg": 0.05, "camera_mm": 3.0, "camera_deg": 0.5}})


if __name__ == "__main__":
    main()
