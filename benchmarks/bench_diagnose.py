"""How good and how fast ``basecal diagnose`` is: the withheld-effect suite, and one full diagnosis.

The suite (``synth.diagnosis.suite``): every effect of the vocabulary at 3
random sizes in its realistic range, 6 pairs, 5 folders without an effect and
4 with an effect outside the vocabulary, each generated on the wide-field rig
(2 x 32 frames) and diagnosed blind; the table and issue 13's targets. Then
the wall time of ``basecal diagnose`` on one 2 x 32-frame folder, as a whole
process (target: under 3 minutes).

Usage: .venv/bin/python benchmarks/bench_diagnose.py [--reduced] [--seed 0] [--skip-suite] [--workers 2]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

#: The time a full diagnosis of a 2 x 32-frame folder may take, s.
TARGET_DIAGNOSE_S = 180.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reduced", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-suite", action="store_true")
    ap.add_argument("--workers", type=int, default=2, help="cases in parallel (default 2: this machine's cores)")
    args = ap.parse_args()
    from synth.diagnosis.suite import format_table, run_suite, suite_config, typical
    from synth.effects import VOCABULARY
    from synth.generate import generate_to_folder

    extra = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "tilt"
        generate_to_folder(folder, suite_config([typical(VOCABULARY["camera_tilt"])], seed=1, n_points=32))
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "synth.app.cli", "diagnose", str(folder), "--out", str(Path(tmp) / "d"),
                        "--quiet"], check=True)
        wall = time.perf_counter() - t0
        extra["diagnose_2x32_wall_s"] = wall
        extra["diagnose_target_s"] = TARGET_DIAGNOSE_S
        print(f"basecal diagnose on 2 x 32 frames: {wall:.1f} s (target < {TARGET_DIAGNOSE_S:.0f} s)")
        rows = []
        if not args.skip_suite:
            t0 = time.perf_counter()
            doc = run_suite(Path(tmp) / "suite", seed=args.seed, reduced=args.reduced, workers=args.workers,
                            progress=lambda r: print(f"  {r['case']}: {'ok' if r['ok'] else 'MISS'}", flush=True))
            extra["suite_s"] = time.perf_counter() - t0
            extra["summary"] = doc["summary"]
            print(format_table(doc["rows"], doc["summary"]))
            rows = [{"case": r["case"], "kind": r["kind"], "verdict": "+".join(r["verdict"]) or "-",
                     "first_stage": r["first_stage"], "shrink": r["shrink"], "unexplained": r["unexplained"],
                     "ok": r["ok"], "diagnose_s": r["diagnose_s"]} for r in doc["rows"]]
    report("diagnose", rows, ["case", "kind", "verdict", "first_stage", "shrink", "unexplained", "ok", "diagnose_s"],
           extra)


if __name__ == "__main__":
    main()
