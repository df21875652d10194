"""Decode + extraction of a folder against decode alone (issue 9, item 1; target: at most 1.3x).

On one 2 x 50-frame folder of 640 x 480 PNGs, in this process, repeated and
interleaved (the median of each; the ratio is the median of each repeat's
ratio, which cancels the machine's drift in speed between repeats):

* **decode alone** (the peer): every image of the folder read and decoded in
  turn, ``cv2.imread(path, IMREAD_UNCHANGED)``, one process;
* **decode + extraction**: :func:`pipeline.vision.targets.extract_targets`
  on the loaded dataset, as ``basecal run`` calls it (every core: forked
  workers that each read, decode and measure their frames). basecal decodes
  a plain PNG itself (:mod:`pipeline.io.png`: libdeflate's inflate and a
  compiled unfilter, OpenCV's pixels, ~0.4x cv2.imread's time), which is
  reported as a figure of its own.

Also per image (thread CPU time, best of the repeats: this machine is shared)
decode and extraction alone, which bound the ratio whatever the scheduling:
with ``n`` cores it is at least ``(decode + extraction) / (n decode)``; the
decode of the folder on every core (for reference); and the extraction's
stages. Everything is timed under the process settings ``basecal`` starts
with (``synth.app.runtime``: freed image buffers stay in the process).

Usage: .venv/bin/python benchmarks/bench_extract.py [--dataset DIR] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import as_basecal_process, add_dataset_flag, bench_dataset, figure, median, report  # noqa: E402

TARGET_RATIO = 1.3


def _read_all(paths):
    import cv2

    for p in paths:
        cv2.imread(p, cv2.IMREAD_UNCHANGED)


def _read_one(p):
    import cv2

    cv2.imread(p, cv2.IMREAD_UNCHANGED)


def stage_times(images, params) -> dict:
    """Thread CPU ms an image of the extraction's stages (detection, background, edge, limb fits)."""
    import pipeline.vision.blob_refine as R
    import pipeline.vision.blobs as B
    import pipeline.vision.limb as L

    # each stage wrapped where its caller looks it up: the stages extract_blob calls (in blobs),
    # the background fit and the edge fit the refinement calls (in blob_refine), the rays and
    # the limb fit inside the edge fit (in limb)
    where = {"_prepare": B, "_detect_once": B, "_refine": B, "_fit_background": R, "_ray_edges": L,
             "_edge_silhouette": R, "_limb_fit": L}
    names = list(where)
    acc = dict.fromkeys(names, 0.0)
    saved = {n: getattr(where[n], n) for n in names}

    def timed(n):
        f = saved[n]

        def w(*a, **k):
            t = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                acc[n] += time.thread_time() - t
        return w

    try:
        for n in names:
            setattr(where[n], n, timed(n))
        for img in images:
            B.extract_blob(img, params=params)
    finally:
        for n, f in saved.items():
            setattr(where[n], n, f)
    return {n.strip("_"): 1000.0 * v / len(images) for n, v in acc.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataset_flag(ap)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    as_basecal_process()
    import multiprocessing as mp

    import cv2

    from pipeline.io.dataset import load_dataset, read_image
    from pipeline.io.png import fast_path_available
    from pipeline.vision.blobs import build_tables, extract_blob
    from pipeline.vision.targets import DEFAULT_BLOB_PARAMS, extract_targets

    with bench_dataset(args.dataset, args.points) as root:
        ds = load_dataset(root, check_images=False)
        paths = [str(ds.image_path(f)) for f in ds.frames if f.image is not None]
        n = len(paths)
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        build_tables()
        extract_targets(ds)  # warm: page cache, tables
        rows, dec, full, dec_par = [], [], [], []
        with mp.get_context("fork").Pool(cores) as pool:
            for k in range(args.repeat):
                t0 = time.perf_counter()
                _read_all(paths)
                t1 = time.perf_counter()
                blobs = extract_targets(ds)
                t2 = time.perf_counter()
                pool.map(_read_one, paths, chunksize=max(1, n // (8 * cores)))
                t3 = time.perf_counter()
                dec.append(t1 - t0)
                full.append(t2 - t1)
                dec_par.append(t3 - t2)
                rows.append({"run": k, "images": n, "decode_s": t1 - t0, "decode_extract_s": t2 - t1,
                             "ratio": (t2 - t1) / (t1 - t0), "decode_all_cores_s": t3 - t2,
                             "accepted": len(blobs.accepted)})
        images = [cv2.imread(p, cv2.IMREAD_UNCHANGED) for p in paths]
        framed = [f for f in ds.frames if f.image is not None]
        t_dec, t_ext, t_own = [], [], []
        for _ in range(max(3, args.repeat)):
            t = time.thread_time()
            _read_all(paths)
            t_dec.append(time.thread_time() - t)
            t = time.thread_time()
            for f in framed:
                read_image(ds, f)
            t_own.append(time.thread_time() - t)
            t = time.thread_time()
            for img in images:
                extract_blob(img, params=DEFAULT_BLOB_PARAMS)
            t_ext.append(time.thread_time() - t)
        dec_ms, ext_ms, own_ms = 1000.0 * min(t_dec) / n, 1000.0 * min(t_ext) / n, 1000.0 * min(t_own) / n
        stages = stage_times(images, DEFAULT_BLOB_PARAMS)

    d, f = median(dec), median(full)
    bound = (dec_ms + ext_ms) / (cores * dec_ms)
    figures = [
        figure("extraction: decode + extraction of a folder (2 x 50 frames, 640 x 480)", f, "s",
               peer="decode alone (cv2.imread, one process)", peer_value=d, ratio=median(r["ratio"] for r in rows),
               target=("ratio", "<=", TARGET_RATIO),
               note=f"{cores} cores; medians of {args.repeat}; ratio: the median of the repeats' ratios, each to the "
                    f"decode beside it (the ratio of the medians: {f / d:.3f})"),
        figure("extraction: CPU an image (thread time)", ext_ms, "ms", peer="decode an image (thread time)",
               peer_value=dec_ms,
               note=f"on {cores} cores the folder ratio is at least (decode + extraction) / ({cores} decode) = "
                    f"{bound:.2f}"),
        figure("extraction: basecal's read of an image (thread time)", own_ms, "ms",
               peer="decode an image, cv2.imread (thread time)", peer_value=dec_ms,
               note="read_image: the file's checks, and a plain PNG decoded by pipeline.io.png (libdeflate and "
                    + ("a compiled unfilter" if fast_path_available() else "OpenCV: the unfilter is not built")
                    + "), OpenCV's pixels; part of the extraction's time above"),
        figure("extraction: decode of the folder on every core", median(dec_par), "s",
               peer="decode alone (one process)", peer_value=d, note="reference: the parallel decode alone"),
    ]
    report("extract", rows, ["run", "images", "decode_s", "decode_extract_s", "ratio", "decode_all_cores_s", "accepted"],
           {"target_ratio": TARGET_RATIO, "cores": cores, "decode_ms_per_image": dec_ms,
            "extract_ms_per_image": ext_ms, "stages_ms_per_image": stages},
           figures=figures)
    print("stages, thread CPU ms an image: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))


if __name__ == "__main__":
    main()
