"""``basecal generate``: a synthetic dataset folder from the renderer, with unmodelled effects."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pipeline import defaults
from pipeline.io import limits
from synth.app.common import CLIError, number, output_path, parse_vec

__all__ = ["add_generate_parser", "cmd_generate"]


#: Largest image side the headless renderer is asked for, px.
MAX_RENDER_SIDE_PX = 8192
#: The smallest image side the generator renders (synth.generate refuses smaller), px.
MIN_RENDER_SIDE_PX = 16


def _check_flags(args) -> None:
    """Numbers on the command line refused, naming the flag, before anything is rendered."""
    output_path(args.out, "OUT")  # an empty path is refused, never a default; each number by its parser
    if 2 * args.points > limits.MAX_FRAMES:
        raise CLIError(f"--points {args.points}: {2 * args.points} frames exceed the dataset cap of "
                       f"{limits.MAX_FRAMES} (basecal run refuses more)")
    if args.image_size is not None and max(args.image_size) > MAX_RENDER_SIDE_PX:
        raise CLIError(f"--image-size {args.image_size[0]} {args.image_size[1]}: beyond the renderer's largest "
                       f"image side of {MAX_RENDER_SIDE_PX} px")


def _displacement(text: str) -> np.ndarray:
    """``--displacement`` x,y,z (mm, within the workspace bound), phi,theta,psi (rad, within 2 pi)."""
    v = parse_vec(text, 6, "--displacement")
    problem = limits.translation_problem(v[:3])
    if problem is None and np.abs(v[3:]).max() > limits.JOINT_MAX_RAD:
        problem = f"an angle of {np.abs(v[3:]).max():g} rad is beyond 2 pi (angles are radians: degrees?)"
    if problem is not None:
        raise CLIError(f"--displacement {text}: {problem}")
    return v


def cmd_generate(args) -> int:
    _check_flags(args)
    from cameras.transforms import T_from_vec6
    from synth.effects import EffectError, load_effects_file, parse_effect
    from synth.generate import GeneratorConfig, generate_to_folder

    kwargs = {}
    if args.displacement is not None:
        kwargs["T_planned_actual"] = T_from_vec6(_displacement(args.displacement))
    if args.intrinsics is not None:
        fx, fy, cx, cy = parse_vec(args.intrinsics, 4, "--intrinsics")
        kwargs["K"] = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        size = tuple(args.image_size) if args.image_size is not None else defaults.DEFAULT_IMAGE_SIZE
        problem = limits.intrinsics_problem(kwargs["K"], size)
        if problem is not None:
            raise CLIError(f"--intrinsics {args.intrinsics}: {problem}")
    elif args.image_size is not None:
        # keep the focal length, centre the principal point in the new image
        w, h = args.image_size
        K = defaults.DEFAULT_K.copy()
        K[0, 2], K[1, 2] = (w - 1) / 2.0, (h - 1) / 2.0
        kwargs["K"] = K
    if args.image_size is not None:
        kwargs["image_size"] = tuple(args.image_size)
    effects = ()
    if args.effects is not None:
        try:
            effects = load_effects_file(args.effects)
        except EffectError as exc:
            raise CLIError(f"--effects {exc}") from None
    for spec in args.effect:
        try:
            effects += (parse_effect(spec),)
        except EffectError as exc:
            raise CLIError(f"--effect {spec}: {exc}") from None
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
    for e in effects:
        print(f"effect {e.name}: " + ", ".join(f"{k}={v:g}" for k, v in e.values().items()))
    return 0


def add_generate_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``generate`` sub-command to an ``argparse`` sub-parsers object."""
    g = subparsers.add_parser("generate", help="make a synthetic dataset folder (renders with pyrender; needs EGL)")
    g.add_argument("out", help="output dataset folder (must not exist unless --overwrite)")
    g.add_argument("--points", type=number(int, minimum=3), default=18,
                   help="grid points, frames per session (default 18)")
    g.add_argument("--seed", type=number(int, minimum=0), default=0)
    g.add_argument("--pixel-std", type=number(minimum=0, maximum=limits.PIXEL_STD_MAX_PX, unit="px"),
                   default=defaults.PIXEL_STD, help=f"centroid noise, px (default {defaults.PIXEL_STD})")
    g.add_argument("--joint-std", type=number(minimum=0, maximum=limits.JOINT_STD_MAX_RAD, unit="rad"),
                   default=defaults.JOINT_STD, help=f"encoder noise, rad (default {defaults.JOINT_STD:g})")
    g.add_argument("--image-noise-std", type=number(minimum=0, maximum=1), default=defaults.IMAGE_NOISE_STD,
                   help="sensor noise, fraction of full scale")
    g.add_argument(
        "--displacement",
        help="true T_planned_actual as x,y,z,phi,theta,psi (mm, rad, ZYX); default the paper's -10,-60,0,pi/9,0,0",
    )
    g.add_argument("--shape", choices=["sphere", "disc"], default="sphere")
    g.add_argument("--radius", type=number(above=0, maximum=limits.TARGET_RADIUS_MAX_MM, unit="mm"),
                   default=defaults.DEFAULT_TARGET_RADIUS, help="target radius, mm")
    g.add_argument("--image-size", type=number(int, minimum=MIN_RENDER_SIDE_PX), nargs=2, metavar=("W", "H"))
    g.add_argument("--intrinsics", help="fx,fy,cx,cy in px (OpenCV convention)")
    g.add_argument("--bit-depth", type=int, choices=[8, 16], default=8)
    g.add_argument("--effect", action="append", default=[], metavar="NAME:key=value,...",
                   help="turn an unmodelled effect on (repeatable), e.g. radial_distortion:k1=-0.2 or "
                        "camera_tilt:rx_deg=0.5; names and parameters: docs/effects.md")
    g.add_argument("--effects", metavar="FILE",
                   help='effects from a JSON file {"effects": [{"effect": NAME, "params": {...}}, ...]} '
                        "(what basecal diagnose writes); applied before any --effect")
    g.add_argument("--no-area-law", action="store_true", help="leave target.area_law out of the manifest")
    g.add_argument("--name", help="dataset name (default: the folder name)")
    g.add_argument("--overwrite", action="store_true")
    g.set_defaults(func=cmd_generate)
    return g
