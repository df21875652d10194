"""`basecal run` on 100, 1,000 and 10,000 frames: time linear in frames, memory bounded (issue 9, item 4).

The folders reuse the images and joints of one generated 2 x 50-frame folder:
grid point ``p`` of an N-frame folder is point ``p mod 50`` of the source
(its image hard-linked, so the files are real and the page cache is shared;
the estimate sees every point repeated). Each folder is run by ``basecal run``
as a whole process: wall time, CPU time (workers included), peak resident
memory of any of its processes; the time a frame and how it grows from 1,000
to 10,000 frames (target: at most 1.2x, linear) and the peak memory at 10,000
frames against 100 (target: at most 1.5x, bounded: images stream through the
workers, none is held, and ``result.json`` is streamed from the records), and
what is left of its growth: the memory a frame between the two largest sizes
(the per-frame records: blobs, points, pairs, the filter's steps; reported).

The Kalman filter's update is timed at the measurement level: the fused
measurements of the source folder's run repeated to 100, 1,000 and 10,000
updates of one :class:`pipeline.estimation.fusion.KalmanFusion`; the mean time
an update at each size, and the last tenth's against the first tenth's
(target: the time an update at 10,000 at most 1.2x that at 100).

Usage: .venv/bin/python benchmarks/bench_scaling.py [--dataset DIR] [--frames 100,1000,10000] [--no-run]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import as_basecal_process, add_dataset_flag, basecal_command, bench_dataset, figure, report, timed_process  # noqa: E402

TARGET_LINEAR = 1.2  # time a frame at the largest size over that at the one before
TARGET_MEMORY = 1.5  # peak memory at the largest size over that at the smallest
TARGET_UPDATE = 1.2  # Kalman update time at the largest size over that at the smallest


def replicate(src: Path, dst: Path, n_frames: int) -> Path:
    """A dataset folder of ``n_frames`` frames (half a session) built from ``src``'s by reuse."""
    m = json.loads((src / "dataset.json").read_text())
    by_key = {(f["session"], f["point"]): f for f in m["frames"]}
    points = sorted({p for _, p in by_key})
    n_src = len(points)
    dst.mkdir(parents=True)
    for f in m["frames"]:
        if f.get("image"):
            (dst / f["image"]).parent.mkdir(parents=True, exist_ok=True)
            if not (dst / f["image"]).exists():
                os.link(src / f["image"], dst / f["image"])
    frames = []
    for session in ("planned", "actual"):
        for p in range(n_frames // 2):
            f = by_key[(session, points[p % n_src])]
            frames.append({**f, "point": p})
    grid = m.get("grid")
    out = {**m, "name": f"{m.get('name', 'bench')}-x{n_frames}", "frames": frames}
    if grid is not None:
        out["grid"] = [grid[points[p % n_src]] for p in range(n_frames // 2)]
    (dst / "dataset.json").write_text(json.dumps(out))
    return dst


def kalman_rows(src: Path, sizes: list[int]) -> list[dict]:
    """Mean time a Kalman update over ``n`` repeated measurements, for each n."""
    from pipeline.estimation.fusion import KalmanFusion
    from pipeline.run import run_pipeline

    ms = list(run_pipeline(src, reference=False).fusion.measurements)
    rows = []
    for n in sizes:
        seq = [ms[i % len(ms)] for i in range(n)]
        kf = KalmanFusion(gate=np.inf)
        dt = np.empty(n)
        for i, m in enumerate(seq):
            t = time.perf_counter()
            kf.update(m)
            dt[i] = time.perf_counter() - t
        tenth = max(1, n // 10)
        rows.append({"updates": n, "mean_us": 1e6 * float(dt.mean()), "median_us": 1e6 * float(np.median(dt)),
                     "first_tenth_us": 1e6 * float(np.median(dt[:tenth])),
                     "last_tenth_us": 1e6 * float(np.median(dt[-tenth:]))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataset_flag(ap)
    ap.add_argument("--frames", default="100,1000,10000", help="comma-separated frame counts (even)")
    ap.add_argument("--no-run", action="store_true", help="the Kalman updates only")
    args = ap.parse_args()
    as_basecal_process()
    sizes = [int(x) for x in args.frames.split(",")]

    rows = []
    with bench_dataset(args.dataset, args.points) as src, tempfile.TemporaryDirectory() as tmp:
        if not args.no_run:
            for n in sizes:
                ds = replicate(src, Path(tmp) / f"x{n}", n)
                out = Path(tmp) / f"out{n}"
                r = timed_process([*basecal_command(), "run", str(ds), "--out", str(out), "--quiet",
                                   "--max-frames", str(max(n, 50000))], ok=(0, 3))
                # (3: written, but the sensors disagree: repeated points shrink the noise, not the biases)
                timing = json.loads((out / "result.json").read_text()).get("timing_s", {})
                rows.append({"frames": n, "wall_s": r["wall_s"], "cpu_s": r["cpu_s"],
                             "ms_per_frame": 1000.0 * r["wall_s"] / n, "peak_rss_mib": r["peak_rss_mib"],
                             **{f"{s}_s": v for s, v in timing.items()}})
                print(f"{n} frames: {r['wall_s']:.2f} s, peak {r['peak_rss_mib']:.0f} MiB", flush=True)
        krows = kalman_rows(src, sizes)

    figures = []
    if len(rows) >= 2:
        a, b = rows[-2], rows[-1]
        figures.append(figure(f"scaling: basecal run time a frame at {b['frames']} frames", b["ms_per_frame"], "ms",
                              peer=f"the same at {a['frames']} frames", peer_value=a["ms_per_frame"],
                              target=("ratio", "<=", TARGET_LINEAR), note=f"{b['wall_s']:.1f} s in all"))
        figures.append(figure(f"scaling: peak memory at {rows[-1]['frames']} frames", rows[-1]["peak_rss_mib"], "MiB",
                              peer=f"the same at {rows[0]['frames']} frames", peer_value=rows[0]["peak_rss_mib"],
                              target=("ratio", "<=", TARGET_MEMORY)))
        figures.append(figure(f"scaling: peak memory a frame from {a['frames']} to {b['frames']} frames",
                              1024.0 * (b["peak_rss_mib"] - a["peak_rss_mib"]) / (b["frames"] - a["frames"]), "KiB",
                              note="the per-frame records held to the end of the run; no image is held"))
    figures.append(figure(f"scaling: Kalman update at {krows[-1]['updates']} updates", krows[-1]["mean_us"], "us",
                          peer=f"the same at {krows[0]['updates']} updates", peer_value=krows[0]["mean_us"],
                          target=("ratio", "<=", TARGET_UPDATE),
                          note=f"last tenth {krows[-1]['last_tenth_us']:.1f} us, first tenth "
                               f"{krows[-1]['first_tenth_us']:.1f} us"))
    cols = ["frames", "wall_s", "cpu_s", "ms_per_frame", "peak_rss_mib", "load_s", "blobs_s", "points_s",
            "estimation_s", "total_s"]
    print("Kalman updates:")
    from _common import print_table

    print_table(krows, ["updates", "mean_us", "median_us", "first_tenth_us", "last_tenth_us"])
    report("scaling", rows, cols, {"kalman": krows, "targets": {"linear": TARGET_LINEAR, "memory": TARGET_MEMORY,
                                                                "update": TARGET_UPDATE}}, figures=figures)


if __name__ == "__main__":
    main()
