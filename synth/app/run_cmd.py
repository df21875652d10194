"""``basecal run``: a dataset folder in, ``result.json`` out."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from pipeline.io.dataset import DatasetError, DatasetWarning
from pipeline.run import RunError, run_pipeline, write_result
from synth.app.common import (CLIError, ProgressCallback, add_max_frames_flag, add_output_flags, dataset_root, emit_json,
                              frame_cap_of, input_path, output_path, progress_enabled, refuse_inside)

__all__ = ["add_run_parser", "cmd_run", "format_summary", "EXIT_INCONSISTENT"]

#: Exit status of ``basecal run`` when result.json was written but the camera and the
#: encoders disagree (``result.json``: ``"trusted": false``); 2 is a failure, 0 success.
EXIT_INCONSISTENT = 3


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
    lines += model_lines(result.model)
    if result.consistency is not None:
        lines.append(("" if result.trusted else "WARNING: ") + result.consistency.summary())
    for w in result.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def model_lines(model) -> list[str]:
    """What ``--model`` applied and what it left out, for the summary."""
    if model is None:
        return []
    applied = ", ".join(e["effect"] for e in model.effects) or "nothing"
    lines = [f"model {model.source}: {applied} applied ({', '.join(model.changes) or 'no parameter changed'})"]
    lines += [f"model: {name} not applicable to estimation: {why}" for name, why in model.not_applicable]
    return lines


def cmd_run(args) -> int:
    """Handler of ``basecal run``."""
    sensors = tuple(s.strip() for s in args.sensors.split(",") if s.strip())
    dataset = input_path(args.dataset, "DATASET")
    root = dataset_root(dataset)
    out = output_path(args.out, "--out", Path("out") / (root.name or "run"))
    refuse_inside(out, root)
    model = None
    refused: tuple = (DatasetError, RunError)
    if args.model is not None:  # (synth.effects, ~25 ms of import, only with a model file)
        from synth.effects import EffectError
        from synth.model_from_effects import load_model

        model_file = input_path(args.model, "--model")
        model = lambda ds: load_model(model_file, ds)  # noqa: E731 - built from the loaded dataset
        refused += (EffectError,)
    try:
        show = progress_enabled(args.quiet or args.json)
        with warnings.catch_warnings(), frame_cap_of(args), ProgressCallback("measuring targets", show, "image") as bar:
            warnings.simplefilter("ignore", DatasetWarning)  # dropped frames: in the summary, not as warnings
            result = run_pipeline(root, sensors=sensors, depth=args.depth, self_calibrate=args.self_calibrate,
                                  model=model, progress=bar if show else None)
    except refused as exc:
        raise CLIError(str(exc)) from None
    except np.linalg.LinAlgError as exc:  # numerically unusable input that the plausibility bounds let through
        raise CLIError(f"{root / 'dataset.json'}: the estimation did not converge (numpy: {exc}); check "
                       "camera.T_base_camera, camera.K and the joints for values off by orders of magnitude "
                       "(basecal validate lists what it finds)") from None
    if args.no_timing:
        result.timing_s = {}  # result.json then depends on the inputs only: compare runs byte for byte
    path = write_result(result, out)
    if args.json:
        emit_json(run_json(result, path))
    elif not args.quiet:
        print(format_summary(result))
        print(f"result written to {path}")
    return 0 if result.trusted else EXIT_INCONSISTENT


def run_json(result, path) -> dict:
    """The one JSON object ``basecal run --json`` prints: the best estimate, what was used and refused."""
    best = result.best()
    return {
        "ok": True,
        "trusted": bool(result.trusted),
        "result": str(path),
        "dataset": result.dataset,
        "source": best["source"],
        "T_planned_actual": best["T_planned_actual"],
        "translation_mm": best["translation_mm"],
        "euler_zyx_rad": best["euler_zyx_rad"],
        "std": best["std"],
        "sensors": {k: {"T_planned_actual": v["T_planned_actual"], "std": v["std"]} for k, v in result.sensors.items()},
        "frames_used": len(result.frames_used),
        "frames_rejected": [{k: r.get(k) for k in ("frame", "sensor", "reason")} for r in result.frames_rejected],
        "model": None if result.model is None else {"source": result.model.source,
                                                     "applied": [e["effect"] for e in result.model.effects],
                                                     "not_applicable": [e for e, _ in result.model.not_applicable]},
        "warnings": list(result.warnings),
    }


def add_run_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``run`` sub-command to an ``argparse`` sub-parsers object."""
    r = subparsers.add_parser(
        "run", help="estimate T_planned_actual from a dataset folder",
        description="Estimate T_planned_actual from a dataset folder and write result.json. Exit status: 0 done; "
                    f"{EXIT_INCONSISTENT} done, but the camera and the encoders disagree (result.json has "
                    '"trusted": false and the fused estimate falls back to one sensor; see basecal diagnose); '
                    "2 no estimate (the one-line reason on stderr).")
    r.add_argument("dataset", help="dataset folder (dataset.json inside)")
    r.add_argument("--out", help="output folder for result.json (default out/<dataset name>)")
    r.add_argument("--sensors", default="camera,encoders,fused", help="comma-separated: camera, encoders, fused")
    r.add_argument("--depth", choices=["silhouette", "area-law"], default="silhouette",
                   help="camera depth model: the exact sphere/disc silhouette (default) or the paper's area law (eq 17)")
    r.add_argument("--self-calibrate", action="store_true",
                   help="fit the area-law constant from the planned frames' encoder points")
    r.add_argument("--model", metavar="FILE",
                   help="estimate with a corrected rig model: an effects file ({\"effects\": [{\"effect\": NAME, "
                        "\"params\": {...}}]}, as basecal diagnose writes and generate --effects reads) applied to "
                        "the manifest's camera, target and robot; recorded in result.json")
    r.add_argument("--no-timing", action="store_true",
                   help="leave timings out of result.json (timing_s empty), so that two runs compare byte for byte")
    add_max_frames_flag(r)
    add_output_flags(r)
    r.set_defaults(func=cmd_run)
    return r
