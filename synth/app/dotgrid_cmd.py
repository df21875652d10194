"""``basecal dotgrid``: the camera stage on real photographs of a dot grid.

Example::

    basecal dotgrid datasets/real/rct-circle-grid-10x10 --out out/dotgrid

Reads a folder in ROS-Industrial ``industrial_calibration``'s layout
(:func:`synth.diagnosis.dotgrid.load_cal_folder`), finds and orders every dot,
takes PnP as the reference depth, compares depth from area (eq 17 and the
tilted disc) with it, diagnoses where and why the model departs (held-out
images), and writes ``DIR/dotgrid.json``, ``DIR/report.html`` (self-contained)
with its PNG plots, and ``DIR/basecal/`` (the camera, target and observations
in basecal's formats, the images copied).  The input folder is only read.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from synth.app.common import (
    CLIError,
    add_output_flags,
    emit_json,
    input_path,
    number,
    output_path,
    progress_bar,
    progress_enabled,
    refuse_overlap,
)

__all__ = ["add_dotgrid_parser", "cmd_dotgrid"]

_LAYOUT = """\
FOLDER layout (ROS-Industrial industrial_calibration):
  cal_data.yaml   data: [{image: images/0.png, pose: poses/0.yaml}, ...]   (or the list itself)
                  intrinsics: {fx, fy, cx, cy}                             (px; or camera_intr.yaml)
                  target_finder: {type: ModifiedCircleGridTargetFinder,
                                  rows, cols, spacing}                     (spacing in m; or target_finder.yaml)
  images/         the photographs (PNG, JPEG, TIFF)
  poses/          optional: the flange pose of each image (x, y, z in m; qx, qy, qz, qw)
A folder of one image works too (its held-out figures come from alternate dots).

Writes DIR/dotgrid.json, DIR/report.html (+ PNG plots) and DIR/basecal/ (camera.json, target.json,
observations.json, images/).
"""


def add_dotgrid_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``dotgrid`` sub-command to an ``argparse`` sub-parsers object."""
    p = subparsers.add_parser(
        "dotgrid",
        help="real photographs of a dot grid: dots, PnP reference, depth from area, diagnosis, HTML report",
        description="Find and order every dot of a modified circle grid in each photograph, take PnP as the\n"
                    "reference depth, compare depth from area (the paper's eq 17 and the tilted disc) with it,\n"
                    "and diagnose where the model departs from the photographs and which effect explains how\n"
                    "much (on held-out images).",
        epilog=_LAYOUT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("folder", metavar="FOLDER", help="the calibration folder (or its cal_data.yaml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (outside FOLDER)")
    p.add_argument("--seed", type=number(int, minimum=0), default=0, help="seed of the synthetic dots behind the noise floors")
    p.add_argument("--no-export", action="store_true", help="do not write DIR/basecal/")
    add_output_flags(p)
    p.set_defaults(func=cmd_dotgrid)
    return p


def cmd_dotgrid(args) -> int:
    """Run ``basecal dotgrid``."""
    from synth.diagnosis import dotgrid as dg
    from synth.diagnosis import dotgrid_report as rep

    t0 = time.perf_counter()
    src = input_path(args.folder, "FOLDER")
    out = output_path(args.out)
    root = src.parent if src.is_file() else src
    refuse_overlap(out, folders=[root])
    try:
        folder = dg.load_cal_folder(src)
    except dg.FolderError as exc:
        raise CLIError(str(exc)) from None
    show = progress_enabled(args.quiet or args.json)
    bar = progress_bar(len(folder.images), "dots", show, unit="image")
    try:
        measured = dg.measure_folder(folder, progress=(lambda k, n: bar.update(1)) if bar else None)
    except dg.FolderError as exc:
        raise CLIError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    for name, why in measured.failed:
        print(f"basecal: warning: {why}", file=sys.stderr)
    say = (lambda s: print(f"  {s}", file=sys.stderr)) if show else None
    result = dg.diagnose(measured, rng=np.random.default_rng(args.seed), progress=say)
    paths = rep.write_report(result, out)
    exported = None if args.no_export else dg.export_basecal(measured, result, out / "basecal")
    secs = time.perf_counter() - t0
    if args.json:
        emit_json({"report": str(paths["html"]), "json": str(paths["json"]),
                   "basecal": str(out / "basecal") if exported else None, "verdict": result["verdict"],
                   "first_stage": result["first_stage"], "unexplained": result["unexplained"], "seconds": secs})
    elif not args.quiet:
        for line in rep.summary_lines(result):
            print(line)
        print(f"report written to {paths['html']} ({secs:.1f} s)")
    return 0
