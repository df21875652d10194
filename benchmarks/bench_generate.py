"""How long `basecal generate` takes for a 2 x 32-frame dataset (target: under 30 s here).

Usage: .venv/bin/python benchmarks/bench_generate.py [--points 32] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from synth.generate import GeneratorConfig, generate_to_folder

    rows = []
    for k in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate_to_folder(Path(tmp) / "ds", GeneratorConfig(n_points=args.points, seed=k))
            dt = time.perf_counter() - t0
        rows.append({"run": k, "points": args.points, "frames": 2 * args.points, "seconds": dt,
                     "ms_per_frame": 1000 * dt / (2 * args.points)})
    report("generate", rows, ["run", "points", "frames", "seconds", "ms_per_frame"], {"target_s": 30.0})


if __name__ == "__main__":
    main()
