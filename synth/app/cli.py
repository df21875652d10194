"""The ``basecal`` command line.

The CLI is where basecal's layers are composed. ``run`` and ``demo`` use
``pipeline`` (and ``cameras``) only; ``generate`` reaches into ``synth``,
imported inside its handler, so that ``basecal run`` starts fast and the
import flow ``cameras <- pipeline <- synth`` holds for every library module.

Every command exits 0 on success and non-zero with a one-line reason on
failure (``basecal: error: ...`` on stderr); no traceback reaches the user
unless ``BASECAL_DEBUG=1`` is set.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "DEMO_DATASET"]

#: The embedded default dataset.
DEMO_DATASET = Path(__file__).resolve().parents[2] / "datasets" / "demo"


class CLIError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


def _parse_vec(text: str, n: int, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")], dtype=float)
    except ValueError:
        raise CLIError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if v.shape != (n,):
        raise CLIError(f"{what} must be {n} comma-separated numbers, got {len(v)}")
    return v


def _cmd_generate(args) -> int:
    from cameras.transforms import T_from_vec6
    from synth.effects import parse_effect
    from synth.generate import GeneratorConfig, generate_to_folder
    from synth import scene

    kwargs = {}
    if args.displacement is not None:
        kwargs["T_planned_actual"] = T_from_vec6(_parse_vec(args.displacement, 6, "--displacement"))
    if args.intrinsics is not None:
        fx, fy, cx, cy = _parse_vec(args.intrinsics, 4, "--intrinsics")
        kwargs["K"] = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif args.image_size is not None:
        # keep the focal length, centre the principal point in the new image
        w, h = args.image_size
        K = scene.DEFAULT_K.copy()
        K[0, 2], K[1, 2] = (w - 1) / 2.0, (h - 1) / 2.0
        kwargs["K"] = K
    if args.image_size is not None:
        kwargs["image_size"] = tuple(args.image_size)
    try:
        effects = tuple(parse_effect(s) for s in args.effect)
    except ValueError as exc:
        raise CLIError(f"--effect: {exc}") from None
    cfg = GeneratorConfig(
        n_points=args.points,
        seed=args.seed,
        pixel_std=args.pixel_std,
        joint_std=args.joint_std,
        image_noise_std=args.image_noise_std,
        shape=args.shape,
        radius=args.radius,
        bit_depth=args.bit_depth,
        effects=effects,
        name=args.name or Path(args.out).name,
        write_area_law=not args.no_area_law,
        **kwargs,
    )
    try:
        cfg.validate()
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    ds, seconds = generate_to_folder(out, cfg, overwrite=args.overwrite, progress=sys.stderr.isatty())
    n = len(ds.manifest["frames"])
    print(f"wrote {out}: {n} frames ({n // 2} points x 2 sessions) in {seconds:.2f} s")
    if effects:
        print("effects: " + ", ".join(e.name for e in effects))
    return 0


def _cmd_run(args) -> int:
    from pipeline.io.dataset import DatasetError, DatasetWarning
    from synth.app.demo import format_summary
    from pipeline.run import RunError, run_pipeline, write_result

    sensors = tuple(s.strip() for s in args.sensors.split(",") if s.strip())
    dataset = Path(args.dataset)
    root = _dataset_root(dataset)
    out = Path(args.out) if args.out else Path("out") / (root.name or "run")
    _refuse_inside(out, root)
    try:
        with warnings.catch_warnings():  # dropped frames are reported in the summary, not as Python warnings
            warnings.simplefilter("ignore", DatasetWarning)
            result = run_pipeline(dataset, sensors=sensors, depth=args.depth, self_calibrate=args.self_calibrate)
    except (DatasetError, RunError) as exc:
        raise CLIError(str(exc)) from None
    path = write_result(result, out)
    print(format_summary(result))
    print(f"result written to {path}")
    return 0


def _cmd_demo(args) -> int:
    from synth.app.demo import run_demo

    _refuse_inside(Path(args.out), DEMO_DATASET)
    return run_demo(DEMO_DATASET, out=Path(args.out))


def _dataset_root(path: Path) -> Path:
    """The dataset folder, whether given as the folder or as its dataset.json."""
    p = path.resolve()
    return p.parent if p.is_file() or p.name == "dataset.json" else p


def _refuse_inside(out: Path, root: Path) -> None:
    """The input folder is never written to: refuse an output inside it."""
    o, r = out.resolve(), root.resolve()
    if o == r or r in o.parents:
        raise CLIError(f"--out {out} lies inside the input dataset {root}; the input folder is never written to")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``basecal``."""
    p = argparse.ArgumentParser(prog="basecal", description="Calibrate a manipulator's base displacement T_planned_actual.")
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="make a synthetic dataset folder (renders with pyrender; needs EGL)")
    g.add_argument("out", help="output dataset folder (must not exist unless --overwrite)")
    g.add_argument("--points", type=int, default=18, help="grid points, frames per session (default 18)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--pixel-std", type=float, default=0.3, help="centroid noise, px (default 0.3)")
    g.add_argument("--joint-std", type=float, default=2.0e-4, help="encoder noise, rad (default 2e-4)")
    g.add_argument("--image-noise-std", type=float, default=0.01, help="sensor noise, fraction of full scale")
    g.add_argument(
        "--displacement",
        help="true T_planned_actual as x,y,z,phi,theta,psi (mm, rad, ZYX); default the paper's -10,-60,0,pi/9,0,0",
    )
    g.add_argument("--shape", choices=["sphere", "disc"], default="sphere")
    g.add_argument("--radius", type=float, default=12.0, help="target radius, mm")
    g.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"))
    g.add_argument("--intrinsics", help="fx,fy,cx,cy in px (OpenCV convention)")
    g.add_argument("--bit-depth", type=int, choices=[8, 16], default=8)
    g.add_argument("--effect", action="append", default=[], metavar="NAME:key=value,...",
                   help="turn an unmodelled effect on (repeatable), e.g. lens_distortion:k1=-0.2")
    g.add_argument("--no-area-law", action="store_true", help="leave target.area_law out of the manifest")
    g.add_argument("--name", help="dataset name (default: the folder name)")
    g.add_argument("--overwrite", action="store_true")
    g.set_defaults(func=_cmd_generate)

    r = sub.add_parser("run", help="estimate T_planned_actual from a dataset folder")
    r.add_argument("dataset", help="dataset folder (dataset.json inside)")
    r.add_argument("--out", help="output folder for result.json (default out/<dataset name>)")
    r.add_argument("--sensors", default="camera,encoders,fused", help="comma-separated: camera, encoders, fused")
    r.add_argument("--depth", choices=["silhouette", "area-law"], default="silhouette",
                   help="camera depth model: the exact sphere/disc silhouette (default) or the paper's area law (eq 17)")
    r.add_argument("--self-calibrate", action="store_true",
                   help="fit the area-law constant from the planned frames' encoder points")
    r.set_defaults(func=_cmd_run)

    from synth.app.replan_cmd import add_replan_parser
    from synth.app.report_cmd import add_report_parser

    add_replan_parser(sub)
    add_report_parser(sub)

    d = sub.add_parser("demo", help="the embedded default dataset through the pipeline")
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``basecal`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("basecal: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one line for the user; BASECAL_DEBUG=1 shows the traceback
        if os.environ.get("BASECAL_DEBUG"):
            raise
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"basecal: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
