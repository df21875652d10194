"""How long a `basecal report` sweep takes: 10 levels x 10,000 trials, six estimators (target < 60 s here).

The measurement level (noise on centroids, areas and joints; the vectorised
estimators) over ``pixel_std=0.1:3:10`` on the default rig, on a Dask
``LocalCluster`` over all cores (``--scheduler local``, the default) or in this
process (``--scheduler inprocess``). Prints the efficiency table (CRLB / MSE,
translation and rotation traces), whether fusion beats both sensors and which
NEES fall outside their 95 % band, then the image level's cost per trial
(render both sessions + extraction + the library estimators; skipped without
headless EGL), and the fused row's worst efficiency (``basecal run``'s fused
estimate: the consistency test, then the fused ML or the fallback; target
>= 0.95 at every level). Writes ``benchmarks/results/report.json``.

Usage: .venv/bin/python benchmarks/bench_report.py [--trials 10000] [--levels 10]
       [--scheduler local|inprocess|tcp://HOST:PORT] [--image-trials 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

TARGET_S = 60.0
#: basecal run's fused estimate on consistent data: efficiency (translation and rotation) at every level.
FUSED_EFFICIENCY_MIN = 0.95


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--levels", type=int, default=10)
    ap.add_argument("--scheduler", default="local")
    ap.add_argument("--image-trials", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from synth.accuracy import montecarlo as mc

    rig = mc.preset_rig("default")
    sweep = mc.parse_sweep(f"pixel_std=0.1:3:{args.levels}")
    scheduler = None if args.scheduler in ("inprocess", "none") else args.scheduler
    t0 = time.perf_counter()
    res = mc.run_sweeps(rig, [sweep], trials=args.trials, seed=args.seed, scheduler=scheduler)
    wall = time.perf_counter() - t0
    data = res.data
    rows = []
    for lv in data["sweeps"][0]["levels"]:
        row = {"pixel_std": lv["value"]}
        for name in mc.ESTIMATORS:
            e = lv["estimators"][name]
            row[f"{name}_t"] = e["efficiency_t"]
            row[f"{name}_r"] = e["efficiency_r"]
        row["fused<both"] = bool(lv["checks"]["fused_below_single_t"] and lv["checks"]["fused_below_single_r"])
        row["nees_out"] = ",".join(n for n in mc.ESTIMATORS if not lv["estimators"][n]["nees"]["ok"]) or "-"
        rows.append(row)
        for n in mc.ESTIMATORS:
            row[f"nees_{n}"] = lv["estimators"][n]["nees"]["mean"]
    cols = ["pixel_std"] + [f"{n}_{w}" for n in mc.ESTIMATORS for w in ("t", "r")] + [
        "fused<both"] + [f"nees_{n}" for n in mc.ESTIMATORS] + ["nees_out"]
    fused_worst = min(min(r["fused_t"], r["fused_r"]) for r in rows)
    n_trials = args.trials * args.levels
    verdict = "PASS" if wall < TARGET_S else "FAIL"
    timing_line = (f"measurement level: {args.levels} levels x {args.trials} trials x {len(mc.ESTIMATORS)} "
                   f"estimators in {wall:.1f} s wall ({args.scheduler}, {os.cpu_count()} cores; target < "
                   f"{TARGET_S:.0f} s: {verdict}); {1e6 * data['timing']['per_trial_s']:.0f} us of compute a trial")

    image, image_line = {}, "image level: not run (--image-trials 0)"
    if args.image_trials > 0:
        from synth.render import egl_available

        if egl_available():
            t1 = time.perf_counter()
            ri = mc.run_sweeps(rig, [mc.Sweep("pixel_std", (0.3,))], trials=args.image_trials, level="image",
                               seed=args.seed, reference_trials=0)
            dt = time.perf_counter() - t1
            per = dt / args.image_trials
            sim = ri.data["timing"]["simulate_s"] / args.image_trials
            image = {"trials": args.image_trials, "wall_s": dt, "per_trial_s": per, "render_and_extract_s": sim}
            image_line = (f"image level: {per:.2f} s a trial ({2 * rig.n_points} frames rendered and extracted "
                          f"{sim:.2f} s, six library estimators {per - sim:.2f} s): {300 * per / 60:.0f} min for "
                          "300 trials a level")
        else:
            image_line = "image level: skipped (no headless EGL here)"
    print(f"efficiency = CRLB / MSE (_t translation, _r rotation), {args.trials} trials a level, "
          "default rig, measurement level; nees_*: mean NEES (6 is honest); nees_out: outside the 95 % band")
    report("report", rows, cols, {
        "target_s": TARGET_S, "wall_s": wall, "trials": n_trials, "levels": args.levels,
        "trials_per_level": args.trials, "scheduler": args.scheduler, "timing": data["timing"],
        "image_level": image, "verdict": verdict, "fused_efficiency_min": fused_worst,
        "fused_efficiency_target": FUSED_EFFICIENCY_MIN,
    })
    print(timing_line)
    print(f"fused (basecal run's estimate) efficiency at every level >= {fused_worst:.3f} "
          f"(target >= {FUSED_EFFICIENCY_MIN}: {'PASS' if fused_worst >= FUSED_EFFICIENCY_MIN else 'FAIL'})")
    print(image_line)


if __name__ == "__main__":
    main()
