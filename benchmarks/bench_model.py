"""`basecal run --model`: does modelling an effect bring the estimate back? (issue 15's "done when" table)

For each geometric effect of the diagnosis vocabulary, a folder is generated
on the wide-field rig (``synth.diagnosis.suite.suite_config``: the camera 600
mm above the base plane looking down, a 4 x 4 x 2 grid over most of the
image) with the effect at a typical size (the middle of its realistic range),
and one with no effect, same seed (same noise draws). Each folder is run

* as it is (the manifest's nominal model),
* with ``--model`` the true effects file (the effect and its parameters),
* with ``--model`` the diagnosis's fitted effects (``synth.diagnosis.diagnose.diagnose(path).effects()``),

and the error against truth.json of the sensor the effect acts on (camera-only
for camera and target effects, encoder-only for robot effects) is compared
with the no-effect folder's: ``ratio = max(mm ratio, deg ratio)``; the targets
are 1.5 (true parameters) and 2 (fitted).

It also times the pipeline's stages on a 2 x 50-frame folder of the default
rig rendered through a flat port, with the port modelled (the refractive
back-projection) and without (the pinhole), in-process (``timing_s``).

Usage: .venv/bin/python benchmarks/bench_model.py [--points 32] [--seed 5] [--keep DIR] [--no-diagnose] [--no-timing]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import as_basecal_process, report  # noqa: E402

#: The geometric effects of the vocabulary, and the sensor each one biases.
GEOMETRIC = {
    "radial_distortion": "camera", "flat_port_refraction": "camera", "camera_tilt": "camera",
    "camera_misalignment": "camera", "focal_error": "camera", "target_radius_error": "camera",
    "encoder_offset": "encoders", "link_length_error": "encoders",
}
TARGET_TRUE, TARGET_FITTED = 1.5, 2.0


def sensor_error(run, truth: dict, sensor: str) -> tuple[float, float]:
    """(mm, deg): the sensor's ``T_planned_actual`` against the truth."""
    from cameras.transforms import invert_T, log_so3

    T = run.estimates[sensor].result.T_planned_actual
    T_true = np.asarray(truth["T_planned_actual"], float)
    dR = (invert_T(T_true) @ T)[:3, :3]
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])), float(np.degrees(np.linalg.norm(log_so3(dR))))


def run_with(path: Path, effects_file: Path | None):
    """``basecal run`` in-process, with ``--model effects_file`` when given (the CLI's own loader)."""
    from pipeline.run import run_pipeline
    from synth.model_from_effects import load_model

    model = None if effects_file is None else (lambda ds: load_model(effects_file, ds))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_pipeline(path, model=model, reference=False)


def port_timing(root: Path, repeat: int = 3) -> dict:
    """Median stage times (s) of run_pipeline on a 2 x 50-frame port folder, the port modelled or not."""
    from synth.effects import FlatPortRefraction, effects_to_json
    from synth.generate import GeneratorConfig, generate_to_folder

    path = root / "timing-port-50"
    generate_to_folder(path, GeneratorConfig(n_points=50, seed=11, effects=(FlatPortRefraction(),)), overwrite=True)
    port_file = root / "timing-port.json"
    port_file.write_text(json.dumps(effects_to_json([FlatPortRefraction()])))
    out = {}
    for key, model in (("pinhole (nominal)", None), ("port modelled", port_file)):
        runs = [run_with(path, model).timing_s for _ in range(repeat)]
        out[key] = {s: float(np.median([r[s] for r in runs])) for s in runs[0]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--keep", help="write the folders here (default: a temporary folder)")
    ap.add_argument("--no-diagnose", action="store_true", help="leave out the fitted-parameters column")
    ap.add_argument("--effects", help="comma-separated subset of the effects")
    ap.add_argument("--no-timing", action="store_true", help="leave out the 2 x 50-frame timing")
    args = ap.parse_args()
    as_basecal_process()
    from synth.diagnosis.suite import suite_config, typical
    from synth.effects import VOCABULARY, effects_to_json
    from synth.generate import generate_to_folder

    names = [n for n in GEOMETRIC if not args.effects or n in args.effects.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep) if args.keep else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        generate_to_folder(root / "none", suite_config((), args.seed, args.points, "none"), overwrite=True)
        base_run = run_with(root / "none", None)
        base_truth = json.loads((root / "none" / "truth.json").read_text())
        base = {s: sensor_error(base_run, base_truth, s) for s in ("camera", "encoders")}
        rows = []
        for name in names:
            sensor = GEOMETRIC[name]
            effect = typical(VOCABULARY[name])
            path = root / name
            generate_to_folder(path, suite_config((effect,), args.seed, args.points, name), overwrite=True)
            truth = json.loads((path / "truth.json").read_text())
            true_file = root / f"{name}.true.json"
            true_file.write_text(json.dumps(effects_to_json([effect])))
            none_mm, none_deg = base[sensor]
            row = {"effect": name, "sensor": sensor, "none_mm": none_mm, "none_deg": none_deg}
            row["nominal_mm"], row["nominal_deg"] = sensor_error(run_with(path, None), truth, sensor)
            row["true_mm"], row["true_deg"] = sensor_error(run_with(path, true_file), truth, sensor)
            row["ratio_true"] = max(row["true_mm"] / none_mm, row["true_deg"] / none_deg)
            row["ok_true"] = row["ratio_true"] <= TARGET_TRUE
            if not args.no_diagnose:
                from synth.diagnosis.diagnose import diagnose

                t_d = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    d = diagnose(path)
                row["diagnose_s"] = time.perf_counter() - t_d
                fitted = d.effects()
                row["verdict"] = "+".join(c.fit.name for c in d.verdict) or "-"
                row["fitted"] = [e.to_json() for e in fitted]
                if fitted:
                    fit_file = root / f"{name}.fitted.json"
                    fit_file.write_text(json.dumps(effects_to_json(fitted)))
                    row["fitted_mm"], row["fitted_deg"] = sensor_error(run_with(path, fit_file), truth, sensor)
                    row["ratio_fitted"] = max(row["fitted_mm"] / none_mm, row["fitted_deg"] / none_deg)
                    row["ok_fitted"] = row["ratio_fitted"] <= TARGET_FITTED
                else:
                    row["ok_fitted"] = False
            rows.append(row)
            print(f"{name}: done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        timing = None if args.no_timing else port_timing(root)
    cols = ["effect", "sensor", "none_mm", "none_deg", "nominal_mm", "nominal_deg", "true_mm", "true_deg",
            "ratio_true", "ok_true"]
    if not args.no_diagnose:
        cols += ["verdict", "fitted_mm", "fitted_deg", "ratio_fitted", "ok_fitted", "diagnose_s"]
    report("model", rows, cols, {"points": args.points, "seed": args.seed, "timing": timing,
                                 "targets": {"true": TARGET_TRUE, "fitted": TARGET_FITTED}})
    if timing is not None:
        for key, t in timing.items():
            print(f"2 x 50 frames through a port, {key}: " + ", ".join(f"{s} {v:.3f} s" for s, v in t.items()))
    print(f"true parameters within {TARGET_TRUE}x: {sum(r['ok_true'] for r in rows)}/{len(rows)}")
    if not args.no_diagnose:
        print(f"fitted parameters within {TARGET_FITTED}x: {sum(r['ok_fitted'] for r in rows)}/{len(rows)}")


if __name__ == "__main__":
    main()
