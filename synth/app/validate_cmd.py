"""``basecal validate DATASET``: every check of ``basecal run`` without estimating.

The manifest (schema, unknown keys, plausibility bounds of
:mod:`pipeline.io.limits`), each image (readable, size, bit depth; the header
read before anything is decoded, then decoded as ``run`` decodes it), the
robot (:func:`pipeline.robot.robot_from_dataset`: the URDF chain, joint
counts), the noise figures and the pairs ``run`` needs. Prints a table of
problems (file, frame, field, problem) and exits 1 when there is any; exits 0
with a one-line summary otherwise. ``--json`` prints one object instead.
Every independent problem of the manifest is listed (``load_dataset``'s
``problems``), not only the first; the images, the robot and the pairs are
checked once the manifest is valid, and the summary says so.
"""

from __future__ import annotations

import argparse
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.io.dataset import DatasetError, DatasetWarning, load_dataset, read_image
from pipeline.robot import robot_from_dataset
from synth.app.common import (
    add_max_frames_flag,
    add_output_flags,
    dataset_root,
    emit_json,
    frame_cap_of,
    input_path,
    ProgressCallback,
    progress_bar,
    progress_enabled,
)

__all__ = ["Problem", "ValidationReport", "validate_dataset", "add_validate_parser", "cmd_validate", "EXIT_PROBLEMS"]

#: Exit status when the dataset has problems.
EXIT_PROBLEMS = 1
#: Pairs a sensor needs for an estimate (as ``basecal run``).
MIN_PAIRS = 3
#: A target the joints put further outside the image than this fraction of its size is implausible.
OUTSIDE_IMAGE_REL = 0.5

_MSG = re.compile(r"^(?P<file>[^:]+): (?:frames\[(?P<frame>\d+)\](?: \([^)]*\))?: )?(?:field '(?P<field>[^']*)': )?(?P<reason>.*)$")


@dataclass(frozen=True)
class Problem:
    """One problem: the file, the frame (index in ``frames[]``) and the field, and what is wrong."""

    file: str
    frame: int | None
    field: str | None
    reason: str
    message: str

    @classmethod
    def from_error(cls, err: Exception | str, frame: int | None = None) -> "Problem":
        if isinstance(err, DatasetError) and not isinstance(err, str):
            fld = err.field
            if err.frame is not None and fld and fld.startswith(f"frames[{err.frame}]"):
                fld = fld[len(f"frames[{err.frame}]"):].lstrip(".") or None
            return cls(err.file, err.frame, fld, err.reason, str(err))
        msg = str(err)
        m = _MSG.match(msg)
        if m is None:
            return cls("dataset.json", frame, None, msg, msg)
        fr = int(m["frame"]) if m["frame"] is not None else frame
        return cls(m["file"], fr, m["field"], m["reason"], msg)

    def to_json(self) -> dict:
        return {"file": self.file, "frame": self.frame, "field": self.field, "problem": self.reason,
                "message": self.message}


@dataclass
class ValidationReport:
    """What :func:`validate_dataset` found."""

    dataset: str
    problems: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    n_frames: int = 0
    n_images: int = 0
    n_joints: int = 0
    pairs: dict = field(default_factory=dict)
    #: False when the manifest was refused: the images, the robot and the pairs are then not checked.
    manifest_ok: bool = True

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        if not self.manifest_ok:
            return (f"{self.dataset}: {len(self.problems)} problem(s) in the manifest; the images, the robot and "
                    "the pairs are checked once it is valid (and a part that depends on a refused one, such as "
                    "the target on the camera, once that one is)")
        if not self.ok:
            return f"{self.dataset}: {len(self.problems)} problem(s)"
        pairs = ", ".join(f"{k} {v}" for k, v in self.pairs.items())
        return (f"{self.dataset}: valid: {self.n_frames} frames ({self.n_images} images, {self.n_joints} joint "
                f"readings), pairs: {pairs}" + (f"; {len(self.warnings)} warning(s)" if self.warnings else ""))

    def to_json(self) -> dict:
        return {"ok": self.ok, "dataset": self.dataset, "manifest_ok": self.manifest_ok, "frames": self.n_frames, "images": self.n_images,
                "joint_readings": self.n_joints, "pairs": self.pairs,
                "problems": [p.to_json() for p in self.problems], "warnings": list(self.warnings),
                "summary": self.summary()}


def _frustum_warnings(ds, robot) -> list[str]:
    """Frames whose joints put the target behind the camera or far outside the image."""
    from cameras.transforms import invert_T

    frames = [f for f in ds.frames if f.joints is not None and f.image is not None]
    if not frames:
        return []
    try:
        with np.errstate(all="ignore"):
            T = robot.fk_batch(np.array([f.joints for f in frames]))
    except (ValueError, AttributeError):
        return []
    p_cam = (invert_T(ds.camera.T_base_camera) @ T[:, :, 3].T).T[:, :3]
    K = ds.camera.K
    w, h = ds.camera.image_size
    bad = []
    for f, p in zip(frames, p_cam):
        if not p[2] > 0:
            bad.append((f, "behind the camera"))
            continue
        u, v = K[0, 0] * p[0] / p[2] + K[0, 1] * p[1] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
        if not (-OUTSIDE_IMAGE_REL * w <= u <= (1 + OUTSIDE_IMAGE_REL) * w
                and -OUTSIDE_IMAGE_REL * h <= v <= (1 + OUTSIDE_IMAGE_REL) * h):
            bad.append((f, f"at pixel ({u:.0f}, {v:.0f}), far outside the {w}x{h} image"))
    if not bad:
        return []
    f, why = bad[0]
    return [f"dataset.json: the joints of {len(bad)} of {len(frames)} frames put the target {why} (first: "
            f"frames[{f.index}]); check camera.T_base_camera (mm), the robot and the joints (rad)"]


def validate_dataset(path, *, progress: bool = False) -> ValidationReport:
    """Every check of ``basecal run`` on a dataset folder, without estimating.

    Parameters
    ----------
    path : path-like
        The dataset folder (or its ``dataset.json``).
    progress : bool
        A progress bar over the images on stderr.

    Returns
    -------
    ValidationReport
    """
    rep = ValidationReport(dataset=str(dataset_root(Path(path))))
    found: list = []  # every independent problem of the manifest, not only the first
    try:
        with warnings.catch_warnings(), ProgressCallback("checking the manifest", progress, "frame", 1001) as loading:
            warnings.simplefilter("ignore", DatasetWarning)
            ds = load_dataset(path, check_images=False, on_bad_frame="drop", progress=loading,  # images below
                              problems=found)
    except DatasetError as exc:
        rep.problems += [Problem.from_error(e) for e in (found if exc in found else [*found, exc])]
        rep.manifest_ok = False
        return rep
    rep.n_frames = len(ds.manifest.get("frames", []))
    for i, reason in ds.rejected_frames:
        rep.problems.append(Problem.from_error(reason, i))
    rep.warnings += [w for w in ds.warnings if not w.endswith("(frame dropped)")]
    with_image = [f for f in ds.frames if f.image is not None]
    bar = progress_bar(len(with_image), "checking images", progress, unit="image")
    bad_images = set()
    try:
        for f in with_image:
            try:
                read_image(ds, f)
            except DatasetError as exc:
                rep.problems.append(Problem.from_error(exc))
                bad_images.add(f.index)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    robot = None
    if any(f.joints is not None for f in ds.frames):
        try:
            robot = robot_from_dataset(ds)
        except (DatasetError, ValueError) as exc:
            rep.problems.append(Problem.from_error(exc))
    rep.n_images = sum(1 for f in with_image if f.index not in bad_images)
    rep.n_joints = sum(1 for f in ds.frames if f.joints is not None)
    pairs = ds.pairs()
    rep.pairs = {
        "camera": sum(1 for p, a in pairs if p.image and a.image and not {p.index, a.index} & bad_images),
        "encoders": sum(1 for p, a in pairs if p.joints is not None and a.joints is not None),
    }
    if max(rep.pairs.values(), default=0) < MIN_PAIRS:
        rep.problems.append(Problem("dataset.json", None, "frames",
                                    f"only {rep.pairs['camera']} camera and {rep.pairs['encoders']} encoder pair(s) "
                                    f"of planned/actual frames; basecal run needs at least {MIN_PAIRS} of one sensor",
                                    ""))
    if robot is not None:
        rep.warnings += _frustum_warnings(ds, robot)
    return rep


def format_table(problems: list) -> str:
    """The problems as an aligned table: file, frame, field, problem."""
    head = ("file", "frame", "field", "problem")
    rows = [(p.file, "" if p.frame is None else str(p.frame), p.field or "", p.reason) for p in problems]
    w = [max(len(r[k]) for r in [head, *rows]) for k in range(3)]
    return "\n".join(f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:<{w[2]}}  {r[3]}" for r in [head, *rows])


def cmd_validate(args) -> int:
    """Handler of ``basecal validate``: 0 valid, 1 problems."""
    path = input_path(args.dataset, "DATASET")
    with frame_cap_of(args):
        rep = validate_dataset(path, progress=progress_enabled(args.quiet or args.json))
    if args.json:
        emit_json(rep.to_json())
    elif not args.quiet or not rep.ok:
        if rep.problems:
            print(format_table(rep.problems))
        for w in rep.warnings:
            print(f"warning: {w}")
        print(rep.summary())
    return 0 if rep.ok else EXIT_PROBLEMS


def add_validate_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``validate`` sub-command to an ``argparse`` sub-parsers object."""
    r = subparsers.add_parser(
        "validate", help="check a dataset folder as basecal run would, without estimating",
        description="Every check of basecal run without estimating: the manifest, each image, the robot, joint "
                    "counts, noise figures, plausibility bounds. Prints a table of problems (file, frame, field) "
                    f"and exits {EXIT_PROBLEMS} on any; exits 0 with a one-line summary otherwise.")
    r.add_argument("dataset", metavar="DATASET", help="dataset folder (dataset.json inside)")
    add_max_frames_flag(r)
    add_output_flags(r, "the table")
    r.set_defaults(func=cmd_validate)
    return r
