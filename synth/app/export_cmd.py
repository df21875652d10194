"""``basecal export RESULT --format urdf|tf|yaml|csv``: the estimate in the formats robot stacks read.

Writes ``T_planned_actual`` of a ``result.json`` (and, with
``--planned-pose``, the base's corrected pose ``T_world_actual``) as a URDF
with ``<origin xyz rpy>``, a tf2 YAML with ``static_transform_publisher``
arguments, a plain YAML with the 6x6 covariance in ROS order, or CSV
(:mod:`pipeline.io.export`; conventions in ``docs/your-rig.md``). Lengths in
metres. Prints to stdout, or writes ``--out FILE`` atomically.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from pipeline.io import export as ex
from pipeline.io.importers import SourceError, read_transform
from synth.app.common import CLIError, input_path, output_path, refuse_inside

__all__ = ["add_export_parser", "cmd_export"]

_FRAME_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-/.")


def _frame_name(text: str, flag: str) -> str:
    if not text or not set(text) <= _FRAME_NAME_CHARS:
        raise CLIError(f"{flag} {text!r}: a frame name is letters, digits and _ - / . (non-empty)")
    return text


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def cmd_export(args) -> int:
    """Handler of ``basecal export``."""
    src = input_path(args.result, "RESULT")
    parent, child = _frame_name(args.parent, "--parent"), _frame_name(args.child, "--child")
    world = _frame_name(args.world, "--world")
    if len({parent, child, world}) < 3:
        raise CLIError("--parent, --child and --world must be three different frame names")
    try:
        res = ex.load_result(src, args.sensor)
        T_wp = None
        if args.planned_pose is not None:
            T_wp = read_transform(input_path(args.planned_pose, "--planned-pose"), unit=args.pose_unit)
    except (ex.ResultError, SourceError) as exc:
        raise CLIError(str(exc)) from None
    for w in res.warnings:
        print(f"basecal: warning: {w}", file=sys.stderr)
    text = ex.export_result(res, args.format, parent=parent, child=child, T_world_planned=T_wp, world=world)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = output_path(args.out, folder=False)
    if out.resolve() == res.path.resolve():
        raise CLIError(f"--out {out} is the result file itself; it is never overwritten")
    if out.is_dir():
        raise CLIError(f"--out {out} is a folder; give a file name (e.g. {out / ('base.' + args.format)})")
    if res.dataset is not None:
        refuse_inside(out, res.dataset)
    _write_atomic(out, text)
    print(f"{args.format} written to {out}", file=sys.stderr)
    return 0


def add_export_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``export`` sub-command to an ``argparse`` sub-parsers object."""
    r = subparsers.add_parser(
        "export", help="write result.json's T_planned_actual as URDF, tf, YAML or CSV",
        description="Write the estimated T_planned_actual (and with --planned-pose the base's corrected pose) "
                    "as a URDF <origin xyz rpy>, tf2 YAML with static_transform_publisher arguments, a YAML with "
                    "the 6x6 covariance (ROS order x y z roll pitch yaw) or CSV. Lengths in metres; rpy is ROS's "
                    "fixed-axis X-Y-Z (R = Rz(yaw) Ry(pitch) Rx(roll)).")
    r.add_argument("result", metavar="RESULT", help="result.json of basecal run (or its folder)")
    r.add_argument("--format", required=True, choices=ex.FORMATS)
    r.add_argument("--out", metavar="FILE", help="write to FILE (default stdout)")
    r.add_argument("--sensor", choices=ex.SENSOR_NAMES, help="which estimate (default the result's best)")
    r.add_argument("--parent", default="planned_base", help="frame name of the planned base (default planned_base)")
    r.add_argument("--child", default="actual_base", help="frame name of the actual base (default actual_base)")
    r.add_argument("--planned-pose", metavar="FILE",
                   help="T_world_planned (YAML/JSON, as for import's --camera-pose): also export the corrected "
                        "base pose T_world_actual")
    r.add_argument("--pose-unit", choices=("m", "mm"), default=None,
                   help="unit of --planned-pose lengths when the file does not say (default m)")
    r.add_argument("--world", default="world", help="frame name of --planned-pose's parent (default world)")
    r.set_defaults(func=cmd_export)
    return r
