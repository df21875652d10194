"""``basecal import``: a dataset folder from what a real rig records.

Example (the worked example of ``docs/your-rig.md``)::

    basecal import out/my-rig \\
        --planned datasets/rig-example/planned --actual datasets/rig-example/actual \\
        --joints datasets/rig-example/joints.csv \\
        --camera datasets/rig-example/camera.yaml --camera-pose datasets/rig-example/camera_pose.yaml \\
        --urdf datasets/rig-example/robot.urdf --tip flange \\
        --target sphere --radius 12

Every source is validated (one-line errors naming the file, the row and the
field) and the folder is written atomically by
:func:`pipeline.io.importers.import_dataset`; sources are only read.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipeline.io import importers as imp
from pipeline.io.dataset import DatasetError
from pipeline.io import limits
from pipeline.io.limits import joint_bounds
from synth.app.common import (
    CLIError,
    add_max_frames_flag,
    add_output_flags,
    emit_json,
    frame_cap_of,
    input_path,
    number,
    output_path,
    parse_position,
    parse_vec,
    progress_bar,
    progress_enabled,
    refuse_overlap,
)

__all__ = ["add_import_parser", "cmd_import"]


def _opt(args, name: str, flag: str) -> Path | None:
    v = getattr(args, name)
    return None if v is None else input_path(v, flag)


def cmd_import(args) -> int:
    """Handler of ``basecal import``."""
    out = output_path(args.out, "OUT")
    planned, actual = _opt(args, "planned", "--planned"), _opt(args, "actual", "--actual")
    images_dir, table = _opt(args, "images", "--images"), _opt(args, "table", "--table")
    if (planned is None) != (actual is None):
        raise CLIError("--planned and --actual go together (one image folder a session)")
    if (images_dir is None) != (table is None):
        raise CLIError("--images and --table go together (one image folder and its table of session and point)")
    if (planned is None) == (images_dir is None):
        raise CLIError("give the images as --planned DIR --actual DIR, or as --images DIR --table FILE.csv")
    joints_one = _opt(args, "joints", "--joints")
    jp, ja = _opt(args, "planned_joints", "--planned-joints"), _opt(args, "actual_joints", "--actual-joints")
    if (jp is None) != (ja is None):
        raise CLIError("--planned-joints and --actual-joints go together (one joints file a session)")
    if joints_one is not None and jp is not None:
        raise CLIError("give --joints, or --planned-joints and --actual-joints, not both")
    urdf, dh = _opt(args, "urdf", "--urdf"), _opt(args, "dh", "--dh")
    if (urdf is None) == (dh is None):
        raise CLIError("give the robot as --urdf FILE --tip LINK, or as --dh FILE (a DH table)")
    if urdf is not None and not args.tip:
        raise CLIError("--urdf needs --tip LINK (the link at the target centre, or the flange with --tool-offset)")
    if dh is not None and (args.tip or args.base):
        raise CLIError("--tip and --base apply to --urdf only")
    camera_file = input_path(args.camera, "--camera")
    pose_file = input_path(args.camera_pose, "--camera-pose")
    refuse_overlap(out, folders=[planned, actual, images_dir],
                   files=[camera_file, pose_file, joints_one, jp, ja, urdf, dh, table], flag="OUT")
    if out.exists() and not args.overwrite:
        raise CLIError(f"OUT {out} exists; pass --overwrite to replace it")

    try:
        camera = imp.read_camera(camera_file)
        T_base_camera = imp.read_transform(pose_file, unit=args.pose_unit)
        joint_names, n_joints, T_base_link0, dh_rows, robot_name = None, None, None, None, None
        if urdf is not None:
            robot, T_base_link0 = imp.urdf_robot(urdf, args.tip, args.base)
            joint_names, n_joints, robot_name = list(robot.joint_names), robot.n_joints, robot.name
            bounds = joint_bounds(list(robot.joint_types), robot.joint_limits)
        else:
            dh_rows = imp.read_dh(dh)
            n_joints = len(dh_rows)
            bounds = joint_bounds(["revolute"] * n_joints, None)
        if planned is not None:
            images, notes = imp.session_images(planned, actual)
        else:
            images, notes = imp.table_images(images_dir, table)
        tables = []
        if joints_one is not None:
            tables = [imp.read_joints(joints_one, n_joints=n_joints, joint_names=joint_names, unit=args.joint_unit,
                                      bounds=bounds)]
        elif jp is not None:
            tables = [imp.read_joints(f, n_joints=n_joints, joint_names=joint_names, unit=args.joint_unit, session=s,
                                      bounds=bounds) for f, s in ((jp, "planned"), (ja, "actual"))]
        joints, how = (None, "none")
        if tables:
            joints, how = imp.match_joints(images, tables, how=args.match, tolerance_s=args.time_tolerance)
            notes.append(f"joint readings matched to images by {how}")
        T_flange_tool = None
        if args.tool_offset is not None:
            T_flange_tool = np.eye(4)
            T_flange_tool[:3, 3] = parse_position(args.tool_offset, "--tool-offset")
        bar = progress_bar(len(images) + 2 + (urdf is not None), "importing", progress_enabled(args.quiet or args.json))
        try:
            with frame_cap_of(args):
                report = imp.import_dataset(
                    out, images=images, camera=camera, T_base_camera=T_base_camera, target_shape=args.target,
                    target_radius=args.radius, joints=joints, matched_by=how, dh=dh_rows, urdf=urdf, tip=args.tip,
                    T_base_link0=T_base_link0, T_flange_tool=T_flange_tool, name=args.name, robot_name=robot_name,
                    noise={"pixel_std": args.pixel_std, "joint_std": args.joint_std}, link=args.link,
                    overwrite=args.overwrite, notes=notes, progress=(lambda n: bar.update(n - bar.n)) if bar else None)
        finally:
            if bar is not None:
                bar.close()
    except DatasetError as exc:
        raise CLIError(str(exc)) from None
    except FileExistsError as exc:
        raise CLIError(f"OUT: {exc}") from None
    if args.json:
        emit_json({"ok": True, **report.to_json()})
    elif not args.quiet:
        print(f"wrote {report.path}: {report.n_frames} frames ({report.n_images} images, {report.n_joints} joint "
              f"readings; camera {camera.source_format} {camera.image_size[0]}x{camera.image_size[1]})")
        for n in report.notes:
            print(f"note: {n}")
        print(f"next: basecal validate {report.path} && basecal run {report.path}")
    return 0


def add_import_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``import`` sub-command to an ``argparse`` sub-parsers object."""
    r = subparsers.add_parser(
        "import", help="build a dataset folder from a rig's images, joint log, calibration files and URDF",
        description="Build a dataset folder (dataset.json and the images) from what a real rig records; "
                    "every source is validated with the checks of basecal run. Sources are only read; the folder "
                    "is written atomically. See docs/your-rig.md.")
    r.add_argument("out", metavar="OUT", help="the dataset folder to create")
    g = r.add_argument_group("images (PNG, JPEG or TIFF, 8 or 16 bit)")
    g.add_argument("--planned", metavar="DIR", help="the images taken at the planned base")
    g.add_argument("--actual", metavar="DIR", help="the images taken at the actual base")
    g.add_argument("--images", metavar="DIR", help="one folder of images, with --table")
    g.add_argument("--table", metavar="CSV", help="columns image (relative to --images), session, point[, time]")
    g = r.add_argument_group("joint readings (CSV with a header of joint names, or positional; or JSON lines)")
    g.add_argument("--joints", metavar="FILE", help="one log for both sessions")
    g.add_argument("--planned-joints", metavar="FILE", help="the planned session's log (with --actual-joints)")
    g.add_argument("--actual-joints", metavar="FILE", help="the actual session's log")
    g.add_argument("--match", choices=imp.MATCH_MODES, default="auto",
                   help="how readings are matched to images: name (an image column), index (rows in order), time "
                        "(nearest timestamp); auto (default): name, else time, else index")
    g.add_argument("--time-tolerance", type=number(minimum=0, unit="s"), default=imp.DEFAULT_TIME_TOLERANCE_S, metavar="S",
                   help=f"--match time: largest image-to-reading gap, s (default {imp.DEFAULT_TIME_TOLERANCE_S:g})")
    g.add_argument("--joint-unit", choices=("rad", "deg"), default="rad", help="unit of the readings (default rad)")
    g = r.add_argument_group("camera")
    g.add_argument("--camera", required=True, metavar="FILE",
                   help="intrinsics: OpenCV FileStorage YAML/XML or a ROS camera_info YAML")
    g.add_argument("--camera-pose", required=True, metavar="FILE",
                   help="T_base_camera: YAML/JSON matrix, xyz + quaternion, or xyz + rpy (ROS convention)")
    g.add_argument("--pose-unit", choices=("m", "mm"), default=None,
                   help="unit of --camera-pose lengths when the file does not say (default m, as ROS)")
    g = r.add_argument_group("robot")
    g.add_argument("--urdf", metavar="FILE", help="the robot's URDF (copied into the dataset)")
    g.add_argument("--tip", metavar="LINK", help="the URDF link at the target centre (or the flange)")
    g.add_argument("--base", metavar="LINK", help="the URDF link the camera is fixed to (default the root link)")
    g.add_argument("--dh", metavar="FILE", help="a DH table instead: CSV (a, alpha, d, offset) or YAML")
    g.add_argument("--tool-offset", metavar="X,Y,Z", help="the target centre in the tip (flange) frame, mm")
    g = r.add_argument_group("target")
    g.add_argument("--target", required=True, choices=("sphere", "disc"), help="the target's shape")
    g.add_argument("--radius", required=True, type=number(above=0, maximum=limits.TARGET_RADIUS_MAX_MM, unit="mm"),
                   help="the target's radius, mm")
    g = r.add_argument_group("dataset")
    g.add_argument("--name", help="the dataset's name (default the folder name)")
    g.add_argument("--pixel-std", type=number(minimum=0, maximum=limits.PIXEL_STD_MAX_PX, unit="px"),
                   help="centroid one-sigma, px (noise.pixel_std)")
    g.add_argument("--joint-std", type=number(minimum=0, maximum=limits.JOINT_STD_MAX_RAD, unit="rad"),
                   help="encoder one-sigma, rad (noise.joint_std)")
    g.add_argument("--link", action="store_true", help="hard-link the images instead of copying them "
                                                      "(same file system; the dataset then shares those files)")
    g.add_argument("--overwrite", action="store_true", help="replace OUT if it is a dataset folder")
    add_max_frames_flag(r)
    add_output_flags(r)
    r.set_defaults(func=cmd_import)
    return r
