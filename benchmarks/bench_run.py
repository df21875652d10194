"""`basecal run` on 2 x 50 frames as a whole process, against the yardstick (issue 9, item 2).

Targets: under 1 s wall, and at most 1.5x the yardstick "start Python, import
numpy, scipy and OpenCV, decode the same 100 PNGs" on the same folder.

Both run as fresh processes, interleaved, ``--repeat`` times (the median of
each; the ratio is the median of each run's ratio to the yardstick run beside
it, which cancels the machine's drift in speed between runs); each with its CPU time (user + system, its workers included) and peak
memory. Also the start-up alone (``python -c "import synth.app.cli"``), and
the pipeline's own stage timings (``timing_s`` of result.json: what the run
spends after start-up). Python's bytecode is cached, as after an install
(this workplace sets ``PYTHONDONTWRITEBYTECODE``; see
``_common.bench_env``), and one untimed run of each warms the page cache.

Usage: .venv/bin/python benchmarks/bench_run.py [--dataset DIR] [--points 50] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_dataset_flag, basecal_command, bench_dataset, figure, median, report, timed_process  # noqa: E402

TARGET_S = 1.0
TARGET_RATIO = 1.5

YARDSTICK = ("import sys, numpy, scipy, cv2\n"
             "for p in sys.argv[1:]:\n"
             "    cv2.imread(p, cv2.IMREAD_UNCHANGED)\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataset_flag(ap)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    rows = []
    with bench_dataset(args.dataset, args.points) as ds, tempfile.TemporaryDirectory() as tmp:
        manifest = json.loads((ds / "dataset.json").read_text())
        paths = [str(ds / f["image"]) for f in manifest["frames"] if f.get("image")]
        out = Path(tmp) / "out"
        run_cmd = [*basecal_command(), "run", str(ds), "--out", str(out), "--quiet"]
        timed_process(run_cmd)  # warm: the page cache, compiled bytecode
        timed_process([sys.executable, "-c", YARDSTICK, *paths])
        for k in range(args.repeat):
            run = timed_process(run_cmd)
            timing = json.loads((out / "result.json").read_text()).get("timing_s", {})
            yard = timed_process([sys.executable, "-c", YARDSTICK, *paths])
            start = timed_process([sys.executable, "-c", "import synth.app.cli"])
            rows.append({"run": k, "frames": len(paths), "run_wall_s": run["wall_s"], "run_cpu_s": run["cpu_s"],
                         "run_peak_mib": run["peak_rss_mib"], "yardstick_wall_s": yard["wall_s"],
                         "yardstick_cpu_s": yard["cpu_s"], "ratio": run["wall_s"] / yard["wall_s"],
                         "startup_s": start["wall_s"], **{f"{s}_s": v for s, v in timing.items()}})
    wall = median(r["run_wall_s"] for r in rows)
    yard = median(r["yardstick_wall_s"] for r in rows)
    cpu = median(r["run_cpu_s"] for r in rows)
    ycpu = median(r["yardstick_cpu_s"] for r in rows)
    startup = median(r["startup_s"] for r in rows)
    paired = median(r["ratio"] for r in rows)
    n = rows[0]["frames"]
    figures = [
        figure(f"basecal run, whole process ({n} frames)", wall, "s", target=("value", "<", TARGET_S),
               note=f"median of {args.repeat}"),
        figure(f"basecal run against the yardstick ({n} frames)", wall, "s",
               peer="python + import numpy/scipy/cv2 + decode the same PNGs", peer_value=yard,
               ratio=paired, target=("ratio", "<=", TARGET_RATIO),
               note=f"ratio: the median of the {len(rows)} runs' ratios, each run's to the yardstick run beside it "
                    f"(this machine's speed drifts between runs; the ratio of the medians: {wall / yard:.3f})"),
        figure(f"basecal run CPU time, workers included ({n} frames)", cpu, "s", peer="the yardstick's CPU time",
               peer_value=ycpu, note="user + system: what the wall times are made of, whatever the machine's load"),
        figure("basecal start-up (python -c 'import synth.app.cli')", startup, "s",
               peer="the yardstick", peer_value=yard),
    ]
    cols = ["run", "frames", "run_wall_s", "run_cpu_s", "yardstick_wall_s", "ratio", "startup_s", "load_s", "blobs_s",
            "points_s", "estimation_s", "total_s", "run_peak_mib"]
    report("run", rows, cols, {"target_s": TARGET_S, "target_ratio": TARGET_RATIO}, figures=figures)


if __name__ == "__main__":
    main()
