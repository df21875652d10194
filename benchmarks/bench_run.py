"""How long `basecal run` takes on a 2 x 50-frame 640x480 dataset (target: under 2 s here).

Times the CLI end to end in a fresh process (start-up and imports included)
and the pipeline's stages in-process.

Usage: .venv/bin/python benchmarks/bench_run.py [--points 50] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from pipeline.run import run_pipeline
    from synth.generate import GeneratorConfig, generate_to_folder

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "ds"
        generate_to_folder(ds, GeneratorConfig(n_points=args.points, seed=11))
        for k in range(args.repeat):
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "synth.app.cli", "run", str(ds), "--out", str(Path(tmp) / "out")],
                               capture_output=True, text=True, env={**os.environ})
            wall = time.perf_counter() - t0
            if p.returncode != 0:
                raise SystemExit(p.stderr)
            res = run_pipeline(ds)
            rows.append({"run": k, "frames": 2 * args.points, "cli_wall_s": wall, **{f"{s}_s": v for s, v in res.timing_s.items()}})
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import synth.app.cli"], check=True)
        import_s = time.perf_counter() - t0
    cols = ["run", "frames", "cli_wall_s", "load_s", "blobs_s", "points_s", "estimation_s", "total_s"]
    report("run", rows, cols, {"target_s": 2.0, "cli_import_s": import_s})
    print(f"python -c 'import synth.app.cli': {import_s:.3f} s")


if __name__ == "__main__":
    main()
