"""Accuracy of the blob area and centroid, per look and method, and the time an image takes.

Looks.  Flat discs (sharp, and with a Gaussian PSF of sigma 0.5, 1, 2 px applied before
the pixels integrate); Lambertian spheres lit from the camera, ``ambient + (1 - ambient)
cos(theta)``, with the rim at 0, 30 and 70 % of the centre, sharp and blurred; a light 25
deg off the axis (a visible terminator); a specular highlight; gamma-encoded output (as a
renderer writes it); a textured sphere.  Each target is rendered by 8 x 8 supersampling
of the analytic model and block averaging, so its silhouette area (pi R^2) and centre
are exact; then a background (flat, a gradient, or smooth texture), noise (contrast 100
or 20 sigma) and 8-bit quantisation.  Radii 8, 12, 20, 30 px.

Methods.  ``level``: the half-plateau coverage area with the half-level contour centroid
(the previous default); ``gradient``: radial max-gradient rays; ``edge``: the limb-model
fit (the default; ellipse centre as centroid).

Also basecal's own renders (pyrender; skipped where EGL is missing): the area against
``mask_area_px2`` and the centroid against ``mask_centroid_uv``; and the time a 640 x 480
image takes (thread CPU time, median and best of the repeats: this machine is shared).

Usage: .venv/bin/python benchmarks/bench_blob_accuracy.py [--draws 10] [--quick]
Prints the tables and writes benchmarks/results/blob_accuracy.json.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import as_basecal_process, report  # noqa: E402

SS = 8
BG = 40.0
METHODS = ("level", "gradient", "edge")

# name: (kind, sphere shading keywords, PSF sigma px)
LOOKS = {
    "disc sharp": ("disc", {}, 0.0),
    "disc psf0.5": ("disc", {}, 0.5),
    "disc psf1": ("disc", {}, 1.0),
    "disc psf2": ("disc", {}, 2.0),
    "sphere rim0": ("sphere", {"ambient": 0.0}, 0.0),
    "sphere rim30": ("sphere", {"ambient": 0.3}, 0.0),
    "sphere rim70": ("sphere", {"ambient": 0.7}, 0.0),
    "sphere rim0 psf1": ("sphere", {"ambient": 0.0}, 1.0),
    "sphere rim30 psf1": ("sphere", {"ambient": 0.3}, 1.0),
    "sphere rim70 psf1": ("sphere", {"ambient": 0.7}, 1.0),
    "rim30 light 25deg off": ("sphere", {"ambient": 0.3, "light": (math.radians(25.0), 0.7)}, 0.0),
    "rim30 specular": ("sphere", {"ambient": 0.3, "spec": 0.6}, 0.0),
    "rim30 gamma 2.2": ("sphere", {"ambient": 0.3, "gamma": 2.2}, 0.0),
    "rim0 gamma 2.2": ("sphere", {"ambient": 0.0, "gamma": 2.2}, 0.0),
    "rim30 textured": ("sphere", {"ambient": 0.3, "texture": 0.05}, 0.0),
}


def render(shape, cx, cy, R, look):
    """Target term in [0, ~1] (supersampled, PSF before the pixels) and its exact area."""
    kind, kw, psf = LOOKS[look]
    h, w = shape
    ext = R + 4.0 * psf + 2.0
    x0, x1 = max(0, int(cx - ext)), min(w, int(cx + ext) + 2)
    y0, y1 = max(0, int(cy - ext)), min(h, int(cy + ext) + 2)
    xs = x0 - 0.5 + (np.arange((x1 - x0) * SS) + 0.5) / SS - cx
    ys = y0 - 0.5 + (np.arange((y1 - y0) * SS) + 0.5) / SS - cy
    X, Y = xs[None, :], ys[:, None]
    r2 = (X * X + Y * Y) / (R * R)
    inside = r2 <= 1.0
    if kind == "disc":
        val = inside.astype(float)
    else:
        amb = kw.get("ambient", 0.0)
        tilt, az = kw.get("light", (0.0, 0.0))
        nx, ny, nz = X / R, Y / R, np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
        lx, ly, lz = math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)
        val = amb + (1.0 - amb) * np.maximum(0.0, nx * lx + ny * ly + nz * lz)
        if kw.get("spec"):
            hx, hy, hz = lx, ly, lz + 1.0
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            val = val + kw["spec"] * np.maximum(0.0, (nx * hx + ny * hy + nz * hz) / hn) ** 20
        if kw.get("texture"):
            val = val * (1.0 + kw["texture"] * np.sin(0.9 * X + 0.3) * np.cos(0.7 * Y - 0.2))
        if kw.get("gamma"):
            val = val ** (1.0 / kw["gamma"])
        val = np.where(inside, val, 0.0)
    if psf > 0:
        val = cv2.GaussianBlur(val, (0, 0), psf * SS, borderType=cv2.BORDER_CONSTANT)
    img = np.zeros(shape)
    img[y0:y1, x0:x1] = val.reshape(y1 - y0, SS, x1 - x0, SS).mean(axis=(1, 3))
    return img, math.pi * R * R


def background(shape, kind, rng):
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    if kind == "flat":
        return np.full(shape, BG)
    if kind == "gradient":
        return BG * (0.5 + uu / w + 0.5 * vv / h)
    t = cv2.GaussianBlur(rng.standard_normal(shape), (0, 0), 3.0)
    return BG + 2.0 * t / t.std()


def measure(img, method):
    from pipeline.vision.blobs import BlobParams, BlobRejected, extract_blob

    params = BlobParams(area_method=method, centroid_method="contour" if method == "level" else "edge",
                        min_circularity=0.0)
    try:
        return extract_blob(img, params=params)
    except BlobRejected:
        return None


def accuracy_rows(looks, radii, contrasts, backgrounds, draws, contrast_level=150.0):
    rows = []
    for look in looks:
        for R in radii:
            for csig in contrasts:
                for bgk in backgrounds:
                    rng = np.random.default_rng(int(1000 * R + csig))
                    err = {m: [] for m in METHODS}
                    cen = {m: [] for m in METHODS}
                    fail = {m: 0 for m in METHODS}
                    for _ in range(draws):
                        n = int(3 * R + 40)
                        shape = (n, n + 8)
                        cx, cy = shape[1] / 2 + rng.uniform(-1, 1), shape[0] / 2 + rng.uniform(-1, 1)
                        target, area = render(shape, cx, cy, R, look)
                        img = background(shape, bgk, rng) + contrast_level * target
                        img = img + rng.normal(0.0, contrast_level / csig, shape)
                        img = np.clip(np.round(img), 0, 255).astype(np.uint8)
                        for m in METHODS:
                            b = measure(img, m)
                            if b is None:
                                fail[m] += 1
                                continue
                            err[m].append(b.area_px2 / area - 1.0)
                            cen[m].append(math.hypot(*(b.centroid_uv - (cx, cy))))
                    row = {"look": look, "R": R, "contrast": csig, "background": bgk}
                    for m in METHODS:
                        e = np.array(err[m]) if err[m] else np.array([np.nan])
                        row[f"{m}_bias_pct"] = float(100 * e.mean())
                        row[f"{m}_spread_pct"] = float(100 * e.std())
                        row[f"{m}_cen_rms_px"] = float(np.sqrt(np.mean(np.square(cen[m])))) if cen[m] else math.nan
                        if fail[m]:
                            row[f"{m}_failed"] = fail[m]
                    rows.append(row)
                    print(".", end="", flush=True)
    print()
    return rows


def render_rows():
    """basecal's own renders: area and centroid per method, or [] without EGL."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        from synth.generate import GeneratorConfig, generate
        from synth.render import egl_available
    except Exception:
        return [], None
    if not egl_available():
        return [], None
    ds = generate(GeneratorConfig(n_points=6, seed=1))
    frames = ds.truth["frames"]
    imgs = list(ds.images.values())
    rows = []
    for m in METHODS:
        e, c = [], []
        for img, fr in zip(imgs, frames):
            b = measure(img, m)
            if b is None:
                continue
            e.append(b.area_px2 / fr["mask_area_px2"] - 1.0)
            c.append(b.centroid_uv - np.array(fr["mask_centroid_uv"]))
        e, c = np.array(e), np.array(c)
        rows.append({"method": m, "images": len(e), "area_bias_pct": float(100 * e.mean()),
                     "area_spread_pct": float(100 * e.std()), "area_max_abs_pct": float(100 * np.abs(e).max()),
                     "cen_bias_u_px": float(c[:, 0].mean()), "cen_bias_v_px": float(c[:, 1].mean()),
                     "cen_rms_px": float(np.sqrt((c**2).sum(axis=1).mean()))})
    return rows, imgs


def timing_rows(render_imgs, repeat):
    """CPU time of one 640 x 480 image per method and radius (and on the renders)."""
    from pipeline.vision.blobs import BlobParams, extract_blob

    rng = np.random.default_rng(7)
    shape = (480, 640)
    sets = {}
    for R in (8, 12, 20, 30):
        t, _ = render(shape, 320.3, 240.6, R, "sphere rim70")
        sets[f"synthetic R={R}"] = [np.clip(np.round(background(shape, "flat", rng) + 150 * t
                                                      + rng.normal(0, 2.0, shape)), 0, 255).astype(np.uint8)]
    if render_imgs:
        sets["basecal renders"] = render_imgs
    rows = []
    for name, imgs in sets.items():
        for m in METHODS:
            params = BlobParams(area_method=m, centroid_method="contour" if m == "level" else "edge")
            extract_blob(imgs[0], params=params)
            ts = []
            for _ in range(repeat):
                for img in imgs:
                    t0 = time.thread_time()
                    extract_blob(img, params=params)
                    ts.append(1000.0 * (time.thread_time() - t0))
            rows.append({"images": name, "method": m, "median_ms": float(np.median(ts)), "best_ms": float(np.min(ts))})
    return rows


def _print_table(rows, columns):
    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    widths = [max(len(c), *(len(fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for r in rows:
        print("  ".join(fmt(r.get(c)).rjust(w) for c, w in zip(columns, widths)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=10, help="images per look, radius and contrast")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats")
    ap.add_argument("--quick", action="store_true", help="fewer looks and radii")
    args = ap.parse_args()
    as_basecal_process()
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

    looks = list(LOOKS) if not args.quick else ["disc sharp", "disc psf1", "sphere rim0", "sphere rim30",
                                                "sphere rim70", "rim30 light 25deg off"]
    radii = (8, 12, 20, 30) if not args.quick else (8, 12, 30)
    rows = accuracy_rows(looks, radii, (100, 20), ("flat",), args.draws)
    # uneven backgrounds, a few looks
    rows += accuracy_rows(["disc sharp", "sphere rim30", "sphere rim70"], (12,), (100,), ("gradient", "texture"),
                          args.draws)
    cols = ["look", "R", "contrast", "background"]
    for m in METHODS:
        cols += [f"{m}_bias_pct", f"{m}_spread_pct", f"{m}_cen_rms_px"]

    rrows, render_imgs = render_rows()
    trows = timing_rows(render_imgs, args.repeat)
    print("\nbasecal renders (GeneratorConfig(n_points=6, seed=1)):")
    if rrows:
        _print_table(rrows, ["method", "images", "area_bias_pct", "area_spread_pct", "area_max_abs_pct",
                             "cen_bias_u_px", "cen_bias_v_px", "cen_rms_px"])
    else:
        print("  (no EGL here: not rendered)")
    print("\ntime of one 640 x 480 image (thread CPU ms):")
    _print_table(trows, ["images", "method", "median_ms", "best_ms"])
    print("\narea bias / spread (% of the true silhouette) and centroid rms error (px), per look:")
    report("blob_accuracy", rows, cols, {"renders": rrows, "timing": trows, "draws": args.draws,
                                         "note": "contrast = plateau / noise sigma; 8-bit images"})


if __name__ == "__main__":
    main()
