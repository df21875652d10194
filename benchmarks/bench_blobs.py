"""Blob extraction speed on 640x480 images of the demo dataset (target: well under 10 ms an image).

Thread CPU time (this machine is shared: wall time there measures the other users);
``benchmarks/bench_extract.py`` has the wall time of a folder against its decoding.

Usage: .venv/bin/python benchmarks/bench_blobs.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import as_basecal_process, report  # noqa: E402

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    as_basecal_process()
    from pipeline.vision.blobs import BlobParams, extract_blob
    from pipeline.io.dataset import load_dataset, read_image

    ds = load_dataset(DEMO)
    images = [read_image(ds, f) for f in ds.frames if f.image]
    params = BlobParams(channel_order="bgr")
    rows = []
    for k in range(args.repeat):
        times = []
        for img in images:
            t0 = time.thread_time()
            extract_blob(img, params=params)
            times.append(1000 * (time.thread_time() - t0))
        rows.append({"run": k, "images": len(images), "median_ms": float(np.median(times)),
                     "max_ms": float(np.max(times))})
    report("blobs", rows, ["run", "images", "median_ms", "max_ms"], {"target_ms": 10.0})


if __name__ == "__main__":
    main()
