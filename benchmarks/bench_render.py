"""Rendering: frames/s of `basecal generate` at 640 x 480 against pyrender's raw render (issue 9, item 5).

On the default rig (2 x ``--points`` frames, 640 x 480):

* ``basecal generate`` as a whole process (start-up, kinematics, EGL context,
  rendering, noise, PNG files) and :func:`synth.generate.generate` in this
  process (the same, in memory);
* the peer: pyrender's own ``OffscreenRenderer.render`` of the same scene
  (the renderer's mesh, material, light and camera) at the same target
  positions, nothing else;
* apart, a frame's cost of each addition: the silhouette pass
  (:data:`synth.render.MASK_SUPERSAMPLE`\\ ² samples a pixel over a window
  around the target), image effects (vignetting, defocus blur and turbidity
  at their default sizes), a camera warp (radial distortion: the pinhole
  render remapped), and writing the PNGs.

The existing target of ``bench_generate.py`` stands: 2 x 32 frames in under
30 s here; the ratio to the raw render is reported (no target).

Usage: .venv/bin/python benchmarks/bench_render.py [--points 25] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import basecal_command, figure, median, report, timed_process  # noqa: E402

TARGET_GENERATE_S = 30.0  # 2 x 32 frames (bench_generate.py)
TARGET_POINTS = 32

IMAGE_EFFECTS = ("vignetting", "defocus_blur", "turbidity")
WARP_EFFECT = "radial_distortion"


def raw_render_ms(cfg, truth_frames, repeat: int) -> tuple[float, float]:
    """ms a frame: pyrender's render of the renderer's scene alone, and the renderer's
    full render (that plus the silhouette pass), at the frames' target positions."""
    from cameras.transforms import make_T
    from synth.render import TargetRenderer

    K = np.asarray(cfg.K, float)
    poses = [make_T(np.eye(3), np.asarray(f["p_camera_true"], float)) for f in truth_frames]
    r = TargetRenderer(cfg.image_size, cfg.shape, cfg.radius, background_level=0.1)
    try:
        raw, full = [], []
        for _ in range(repeat + 1):  # the first pass warms up (shader compilation, buffers)
            t = time.perf_counter()
            for T in poses:
                r.render(K, T)
            full.append((time.perf_counter() - t) / len(poses))
            r.render(K, poses[0])  # the scene's camera and viewport, as the renderer sets them
            t = time.perf_counter()
            for T in poses:
                # the renderer's own pyrender scene and OffscreenRenderer, nothing of basecal's around them
                r._scene.set_pose(r._node, T)
                r._renderer.render(r._scene)
            raw.append((time.perf_counter() - t) / len(poses))
    finally:
        r.close()
    return 1000.0 * min(raw), 1000.0 * min(full)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=25, help="grid points (frames per session)")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from synth.effects import parse_effect
    from synth.generate import GeneratorConfig, generate, generate_to_folder

    n_frames = 2 * args.points
    cfg = GeneratorConfig(n_points=args.points, seed=0)
    variants = {"plain": cfg,
                "image effects": GeneratorConfig(n_points=args.points, seed=0,
                                                 effects=tuple(parse_effect(e) for e in IMAGE_EFFECTS)),
                "camera warp": GeneratorConfig(n_points=args.points, seed=0, effects=(parse_effect(WARP_EFFECT),))}
    ms = {k: [] for k in variants}
    write = []
    truth = None
    with tempfile.TemporaryDirectory() as tmp:
        generate(GeneratorConfig(n_points=3, seed=0))  # warm: pyrender's import, the first EGL context
        for k in range(args.repeat):
            for name, c in variants.items():
                t = time.perf_counter()
                ds = generate(c)
                ms[name].append(1000.0 * (time.perf_counter() - t) / n_frames)
                if name == "plain":
                    truth = ds.truth["frames"]
            t = time.perf_counter()
            generate_to_folder(Path(tmp) / f"w{k}", cfg)
            write.append(1000.0 * (time.perf_counter() - t) / n_frames)
        cli = timed_process([*basecal_command(), "generate", str(Path(tmp) / "cli"), "--points", str(args.points)])
        cli32 = timed_process([*basecal_command(), "generate", str(Path(tmp) / "cli32"), "--points", str(TARGET_POINTS)])
    raw_ms, render_ms = raw_render_ms(cfg, truth, args.repeat)
    plain = min(ms["plain"])
    rows = [{"what": "basecal generate (process, files written)", "ms_per_frame": 1000.0 * cli["wall_s"] / n_frames},
            {"what": "generate() to a folder (files written)", "ms_per_frame": min(write)},
            {"what": "generate() in memory", "ms_per_frame": plain},
            {"what": "TargetRenderer.render (colour + silhouette pass)", "ms_per_frame": render_ms},
            {"what": "pyrender OffscreenRenderer.render alone (peer)", "ms_per_frame": raw_ms},
            {"what": "silhouette pass (supersampled coverage)", "ms_per_frame": render_ms - raw_ms},
            {"what": f"image effects ({', '.join(IMAGE_EFFECTS)})", "ms_per_frame": min(ms["image effects"]) - plain},
            {"what": f"camera warp ({WARP_EFFECT})", "ms_per_frame": min(ms["camera warp"]) - plain},
            {"what": "PNG files", "ms_per_frame": min(write) - plain}]
    for r in rows:
        r["frames_per_s"] = 1000.0 / r["ms_per_frame"] if r["ms_per_frame"] > 0 else float("nan")
    fps = n_frames / cli["wall_s"]
    figures = [
        figure(f"render: basecal generate frames/s (process, {n_frames} frames, 640 x 480)", fps, "frames/s",
               peer="pyrender's raw render of the same scene", peer_value=1000.0 / raw_ms,
               note="ratio < 1: slower than the raw render"),
        figure("render: generate() in memory frames/s", 1000.0 / plain, "frames/s",
               peer="pyrender's raw render of the same scene", peer_value=1000.0 / raw_ms),
        figure("render: silhouette pass (supersampling) a frame", render_ms - raw_ms, "ms",
               peer="pyrender's raw render", peer_value=raw_ms),
        figure("render: image effects a frame", min(ms["image effects"]) - plain, "ms",
               peer="generate() a frame without them", peer_value=plain, note=", ".join(IMAGE_EFFECTS)),
        figure("render: camera warp a frame", min(ms["camera warp"]) - plain, "ms",
               peer="generate() a frame without it", peer_value=plain, note=WARP_EFFECT),
        figure(f"render: basecal generate, 2 x {TARGET_POINTS} frames", cli32["wall_s"], "s",
               target=("value", "<", TARGET_GENERATE_S)),
    ]
    report("render", rows, ["what", "ms_per_frame", "frames_per_s"], {"frames": n_frames}, figures=figures)


if __name__ == "__main__":
    main()
