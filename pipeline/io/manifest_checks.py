"""The validator of a manifest: each section checked against the format and the plausibility bounds.

:func:`_build_dataset` checks a parsed manifest (format and version first,
then the top-level keys, ``camera`` with its ``port``, ``target``, ``robot``
with its URDF, ``grid``, ``noise`` and every frame) and builds the
:class:`pipeline.io.records.Dataset`, or refuses it with a
:class:`pipeline.io.records.DatasetError` naming the file, the frame and the
field; a problem confined to one frame (:func:`_frame`) is a
:class:`pipeline.io.records.BadFrameError`, which ``on_bad_frame='drop'``
turns into a dropped frame. :func:`frame_cap` sets the largest number of
frames within a ``with`` block; :data:`PORT_INDEX_RANGE` and
:data:`PORT_NORMAL_MAX_RAD` bound a refractive port, and :func:`port_json`
writes one back as ``camera.port``.

Part of :mod:`pipeline.io.dataset` until it was split by idea; it re-exports
these names (``from pipeline.io.dataset import frame_cap`` as before). The
images and the URDF are read through the source given (a folder or memory).
"""

from __future__ import annotations

import contextlib
import contextvars
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from cameras.refraction import CameraPort, FlatPort, unproject_port
from pipeline.io import limits
from pipeline.io.images import _DiskSource, _ImageProblem, _MemorySource
from pipeline.io.json_fields import _Checker, _find_nonfinite, _Gather, _is_number, _shape_str, _typename
from pipeline.io.records import (
    DIST_COUNTS,
    FORMAT,
    MANIFEST_NAME,
    SESSIONS,
    VERSION,
    AreaLaw,
    BadFrameError,
    CameraSpec,
    Dataset,
    Frame,
    RobotSpec,
    TargetSpec,
    _frame_context,
    _frozen_array,
)

__all__ = ["frame_cap", "PORT_INDEX_RANGE", "PORT_NORMAL_MAX_RAD", "port_json"]


_FRAME_CAP: contextvars.ContextVar[int] = contextvars.ContextVar("basecal_frame_cap", default=limits.MAX_FRAMES)


@contextlib.contextmanager
def frame_cap(n: int):
    """Raise (or lower) the largest number of frames a dataset may hold, within a ``with`` block.

    Every :func:`load_dataset` in the block that is not given ``max_frames``
    uses ``n`` instead of :data:`pipeline.io.limits.MAX_FRAMES` (what
    ``--max-frames`` of the commands sets).

    Parameters
    ----------
    n : int
        At least 1.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"the frame cap must be an integer >= 1, got {n!r}")
    token = _FRAME_CAP.set(n)
    try:
        yield
    finally:
        _FRAME_CAP.reset(token)


# --------------------------------------------------------------------------- the validator


def _build_dataset(
    m: Any,
    root: Path,
    source: _DiskSource | _MemorySource,
    on_bad_frame: str,
    file: str = MANIFEST_NAME,
    max_frames: int | None = None,
    progress=None,
    problems: list | None = None,
) -> tuple[Dataset, list[str]]:
    """Validate a parsed manifest; return the Dataset and its warnings.

    With ``problems`` (a list), every independent problem is gathered there
    and the first raised at the end (:class:`_Gather`), not only the first."""
    if on_bad_frame not in ("raise", "drop"):
        raise ValueError(f"on_bad_frame must be 'raise' or 'drop', got {on_bad_frame!r}")
    notes: list[str] = []
    c = _Checker(file, notes=notes)
    if not isinstance(m, dict):
        raise c.error(None, f"the manifest must be a JSON object, got {_typename(m)}")

    # format / version first: a future version may legitimately differ everywhere else
    fmt = c.require(m, "format", "format")
    if fmt != FORMAT:
        raise c.error("format", f"unknown format {fmt!r}; expected {FORMAT!r}")
    ver = c.require(m, "version", "version")
    if not (isinstance(ver, int) and not isinstance(ver, bool) and ver == VERSION):
        raise c.error("version", f"unsupported version {ver!r}; this basecal reads version {VERSION}")
    g = _Gather(problems)
    with g.part():
        c.keys(m, "", "")

    # NaN / infinity anywhere outside frames[] (frames are checked one by one)
    bad = _find_nonfinite({k: v for k, v in m.items() if k != "frames"}, "")
    if bad:
        with g.part():
            raise c.error(bad[0], "contains NaN or infinity" + (f" (at {bad[1]})" if bad[1] else ""))

    name = root.name
    if m.get("name") is not None:
        with g.part():
            name = c.string(m["name"], "name")

    camera = target = None
    with g.part():
        camera = _camera(c, c.obj(c.require(m, "camera", "camera"), "camera"))
    if camera is not None:  # the target is checked against the camera
        with g.part():
            target = _target(c, c.obj(c.require(m, "target", "target"), "target"), camera)
    robot, joint_bounds, joints_from, bounds_from = None, None, None, None
    with g.part():
        robot, joint_bounds, joints_from, bounds_from = _robot(c, c.obj(c.require(m, "robot", "robot"), "robot"),
                                                               source)

    # grid
    grid = None
    if m.get("grid") is not None:
        with g.part():
            grid = _grid(c, m["grid"])

    noise = None
    with g.part():
        noise = _noise(c, m.get("noise"))

    # frames
    frames_raw: list = []
    with g.part():
        raw = c.require(m, "frames", "frames")
        if not isinstance(raw, list):
            raise c.error("frames", f"expected a list of frames, got {_typename(raw)}")
        frames_raw = raw
    cap = _FRAME_CAP.get() if max_frames is None else max_frames
    if len(frames_raw) > cap:
        raise c.error("frames", f"{len(frames_raw)} frames exceed the cap of {cap} (a guard against runaway "
                                "input; raise it with --max-frames N)")
    # a URDF's joint count is checked when its robot is built (pipeline.robot.urdf names the chain)
    n_joints = len(robot.dh) if robot is not None and robot.dh is not None else None
    seen: dict[tuple[str, int], int] = {}
    frames: list[Frame] = []
    rejected: list[tuple[int, str]] = []
    rejected_joints: list[tuple[int, str]] = []
    for i, fr in enumerate(frames_raw):
        if progress is not None and i % 1000 == 0:
            progress(i, len(frames_raw))
        with g.part():  # a frame's problems: the next frame is still checked (validate)
            n_joints, joints_from = _frame(c, i, fr, frames, seen, rejected, rejected_joints, notes, n_joints,
                                           joints_from, grid, camera, joint_bounds, bounds_from, source, on_bad_frame)

    js = None if noise is None else noise["joint_std"]
    if isinstance(js, np.ndarray) and n_joints is not None and js.shape[0] != n_joints:
        with g.part():
            raise c.error("noise.joint_std", f"expected {n_joints} numbers ({joints_from}), got {js.shape[0]}")
    g.done()

    # pairing
    by_session = {s: {f.point: f.index for f in frames if f.session == s} for s in SESSIONS}
    for s, other in (("planned", "actual"), ("actual", "planned")):
        lonely = sorted(p for p in by_session[s] if p not in by_session[other])
        if lonely:
            where = ", ".join(f"{p} (frames[{by_session[s][p]}])" for p in lonely)
            notes.append(f"{file}: unpaired: point(s) {where} have a {s} frame but no {other} frame; left out of pairs()")
    if not frames:
        notes.append(f"{file}: the dataset has no usable frames")

    ds = Dataset(
        root=root,
        name=name,
        camera=camera,
        target=target,
        robot=robot,
        grid=grid,
        noise=noise,
        frames=tuple(frames),
        warnings=tuple(notes),
        manifest=m,
        rejected_frames=tuple(rejected),
        rejected_joints=tuple(rejected_joints),
    )
    return ds, notes


def _frame(c: _Checker, i: int, fr: Any, frames: list, seen: dict, rejected: list, rejected_joints: list,
           notes: list, n_joints: int | None, joints_from: str | None, grid, camera, joint_bounds, bounds_from,
           source, on_bad_frame: str) -> tuple[int | None, str | None]:
    """Check ``frames[i]``: append its :class:`Frame` to ``frames`` (or, with ``on_bad_frame='drop'``,
    a droppable problem to ``rejected``); return the joint count (``n_joints``, and where it came from)."""
    fp = f"frames[{i}]"
    raw_session = fr.get("session") if isinstance(fr, dict) else None
    raw_point = fr.get("point") if isinstance(fr, dict) else None
    if isinstance(raw_point, float) and np.isfinite(raw_point) and raw_point == int(raw_point):
        raw_point = int(raw_point)
    fc = c.for_frame(i, _frame_context(raw_session, raw_point))
    if not isinstance(fr, dict):
        raise fc.error(fp, f"expected an object, got {_typename(fr)}")
    fc.keys(fr, "frames[]", fp)
    session = fc.require(fr, "session", f"{fp}.session")
    if session not in SESSIONS:
        raise fc.error(f"{fp}.session", f"unknown session {session!r}; expected 'planned' or 'actual'")
    session = SESSIONS[SESSIONS.index(session)]  # the one string (the parser makes one a frame)
    point = fc.integer(fc.require(fr, "point", f"{fp}.point"), f"{fp}.point", minimum=0)
    if point > limits.MAX_POINT_INDEX:
        raise fc.error(f"{fp}.point", f"point {point} is beyond the largest index {limits.MAX_POINT_INDEX}")
    if grid is not None and point >= grid.shape[0]:
        raise fc.error(f"{fp}.point", f"point {point} is beyond the grid ({grid.shape[0]} points: 0..{grid.shape[0] - 1})")
    if (session, point) in seen:
        raise fc.error(
            f"{fp}.point", f"duplicate (session, point) = ({session}, {point}): also frames[{seen[(session, point)]}]"
        )
    seen[(session, point)] = i
    image = fr.get("image")
    image_norm = None
    if image is not None:
        image_norm = fc.relpath(image, f"{fp}.image")
        if not source.contained(image_norm):
            raise fc.error(f"{fp}.image", f"path {image!r} resolves outside the dataset folder (a symlink?)")
    joints_raw = fr.get("joints")
    if joints_raw is not None:
        if not isinstance(joints_raw, list) or not all(_is_number(q) for q in joints_raw):
            raise fc.error(f"{fp}.joints", "expected a list of numbers, one a joint")
        if n_joints is None:
            n_joints, joints_from = len(joints_raw), f"as in frames[{i}]"
        if len(joints_raw) != n_joints:
            raise fc.error(f"{fp}.joints", f"expected {n_joints} numbers ({joints_from}), got {len(joints_raw)}")
    if image is None and joints_raw is None:
        raise fc.error(f"{fp}.image", "the frame has neither an image nor joints: it needs at least one")
    # per-frame (droppable) problems
    try:
        bad = _find_nonfinite(fr, fp)
        if (bad and on_bad_frame == "drop" and bad[0] == f"{fp}.joints" and image_norm is not None
                and _find_nonfinite({k: v for k, v in fr.items() if k != "joints"}, fp) is None):
            # only the joints are bad: the frame keeps its image for the camera
            e = fc.error(bad[0], "contains NaN or infinity" + (f" (at {bad[1]})" if bad[1] else ""), BadFrameError)
            rejected_joints.append((i, str(e)))
            notes.append(f"{e} (joints dropped, image kept)")
            joints_raw, bad = None, None
        if bad:
            raise fc.error(bad[0], "contains NaN or infinity" + (f" (at {bad[1]})" if bad[1] else ""), BadFrameError)
        if image_norm is not None and source.check_images and camera is not None:
            try:
                w, h = source.image_size(image_norm, camera.image_size)
            except _ImageProblem as e:
                raise fc.error(f"{fp}.image", str(e), BadFrameError, file=image_norm) from None
            if (w, h) != camera.image_size:
                raise fc.error(
                    f"{fp}.image",
                    f"image is {w}x{h}, expected {camera.image_size[0]}x{camera.image_size[1]} (camera.image_size)",
                    BadFrameError,
                    file=image_norm,
                )
    except BadFrameError as e:
        if on_bad_frame == "raise":
            raise
        rejected.append((i, str(e)))
        notes.append(f"{e} (frame dropped)")
        return n_joints, joints_from
    try:
        joints = None if joints_raw is None else np.array(joints_raw, dtype=float)
    except OverflowError:
        raise fc.error(f"{fp}.joints", "number too large") from None
    if joints is not None:
        bounds = joint_bounds
        if bounds is None or len(bounds) != len(joints):
            bounds = limits.joint_bounds(["revolute"] * len(joints), None)
        out = limits.joint_problem(joints, bounds, bounds_from or "no limits stated: |q| <= 2 pi rad")
        if out is not None:
            raise fc.error(f"{fp}.joints", out[1])
    frames.append(Frame(index=i, session=session, point=point, image=image, joints=joints))
    return n_joints, joints_from


def _grid(c: _Checker, raw: Any) -> np.ndarray:
    grid = c.array(raw, "grid", "an (M, 3) list of points")
    if grid.ndim != 2 or grid.shape[1] != 3 or grid.shape[0] == 0:
        raise c.error("grid", f"expected an (M, 3) list of points, got {_shape_str(grid)}")
    with np.errstate(over="ignore"):
        far = np.flatnonzero(~(np.linalg.norm(grid, axis=1) <= limits.WORKSPACE_MM))
    if far.size:
        c.bounded(f"point {int(far[0])}: " + limits.translation_problem(grid[far[0]]), "grid")
    return grid


def _camera(c: _Checker, cam: dict) -> CameraSpec:
    c.keys(cam, "camera", "camera")
    size_raw = c.require(cam, "image_size", "camera.image_size")
    if not (isinstance(size_raw, list) and len(size_raw) == 2):
        raise c.error("camera.image_size", f"expected [width, height], got {size_raw!r}")
    image_size = tuple(c.integer(v, "camera.image_size", minimum=1) for v in size_raw)
    c.bounded(limits.image_size_problem(*image_size), "camera.image_size")
    K = c.matrix(c.require(cam, "K", "camera.K"), "camera.K", (3, 3))
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise c.error("camera.K", f"not a camera matrix: fx = {float(K[0, 0])!r} and fy = {float(K[1, 1])!r} must be > 0")
    if not (np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-9) and abs(K[1, 0]) <= 1e-9):
        raise c.error(
            "camera.K", f"not a camera matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    c.bounded(limits.intrinsics_problem(K, image_size), "camera.K")
    if cam.get("dist") is None:
        dist = np.zeros(5)
    else:
        dist = c.array(cam["dist"], "camera.dist", "a list of numbers")
        if dist.ndim != 1 or dist.shape[0] not in DIST_COUNTS:
            raise c.error(
                "camera.dist", f"expected 4, 5, 8, 12 or 14 distortion coefficients, got {_shape_str(dist)}"
            )
        c.bounded(limits.distortion_problem(K, dist, image_size), "camera.dist")
    T_base_camera = c.rigid(c.require(cam, "T_base_camera", "camera.T_base_camera"), "camera.T_base_camera")
    c.bounded(limits.translation_problem(T_base_camera[:3, 3]), "camera.T_base_camera")
    port = None if cam.get("port") is None else _port(c, cam["port"], K, image_size)
    return CameraSpec(image_size=image_size, K=K, dist=dist, T_base_camera=T_base_camera, port=port)


#: Refractive indices accepted for a port's media (``camera.port``): vacuum 1 to dense flint glass 2.
PORT_INDEX_RANGE = (1.0, 2.0)
#: Largest angle between a port's normal and the optical axis (``camera.port.normal``), rad (20 deg).
PORT_NORMAL_MAX_RAD = 0.35


def _port(c: _Checker, raw: Any, K: np.ndarray, image_size: tuple[int, int]) -> CameraPort:
    """``camera.port``: a flat port, its indices in :data:`PORT_INDEX_RANGE`, every image corner's ray through it."""
    p = c.obj(raw, "camera.port")
    c.keys(p, "camera.port", "camera.port")
    lengths = {}
    for key in ("distance_mm", "glass_mm"):
        path = f"camera.port.{key}"
        lengths[key] = c.number(c.require(p, key, path), path, positive=True)
        c.bounded(limits.length_problem(lengths[key]), path)
    lo, hi = PORT_INDEX_RANGE
    n = {"n_air": 1.0}
    for key in ("n_glass", "n_water", "n_air"):
        path = f"camera.port.{key}"
        if key == "n_air" and p.get(key) is None:
            continue
        n[key] = c.number(c.require(p, key, path), path)
        if not lo <= n[key] <= hi:
            raise c.error(path, f"refractive index {n[key]:g} is outside [{lo:g}, {hi:g}]")
    normal = (0.0, 0.0)
    if p.get("normal") is not None:
        a = c.array(p["normal"], "camera.port.normal", "[rx, ry] (rad)")
        if a.shape != (2,):
            raise c.error("camera.port.normal", f"expected [rx, ry] (rad), got {_shape_str(a)}")
        if not float(np.hypot(*a)) <= PORT_NORMAL_MAX_RAD:
            raise c.error("camera.port.normal", f"the normal is {float(np.hypot(*a)):.4g} rad off the optical axis; "
                          f"expected a small rotation, at most {PORT_NORMAL_MAX_RAD:g} rad")
        normal = (float(a[0]), float(a[1]))
    port = CameraPort(FlatPort(d=lengths["distance_mm"], t=lengths["glass_mm"], **n), normal)
    w, h = image_size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    try:
        unproject_port(K, port, corners)
    except ValueError as exc:
        raise c.error("camera.port", f"the rays of the image corners do not pass the port ({exc})") from None
    return port


def port_json(port: CameraPort) -> dict:
    """``camera.port`` of a :class:`cameras.refraction.CameraPort` (``n_air`` and ``normal`` only when not the default)."""
    f = port.flat
    out = {"distance_mm": float(f.d), "glass_mm": float(f.t), "n_glass": float(f.n_glass), "n_water": float(f.n_water)}
    if f.n_air != 1.0:
        out["n_air"] = float(f.n_air)
    if port.tilted:
        out["normal"] = [float(x) for x in port.normal]
    return out


def _target(c: _Checker, tgt: dict, camera: CameraSpec) -> TargetSpec:
    c.keys(tgt, "target", "target")
    shape = c.require(tgt, "shape", "target.shape")
    if shape not in ("sphere", "disc"):
        raise c.error("target.shape", f"unknown shape {shape!r}; expected 'sphere' or 'disc'")
    radius = c.number(c.require(tgt, "radius", "target.radius"), "target.radius", positive=True)
    c.bounded(limits.length_problem(radius, limits.TARGET_RADIUS_MAX_MM), "target.radius")
    area_law = None
    if tgt.get("area_law") is not None:
        al = c.obj(tgt["area_law"], "target.area_law")
        c.keys(al, "target.area_law", "target.area_law")
        A0 = c.number(c.require(al, "A0", "target.area_law.A0"), "target.area_law.A0", positive=True)
        z0 = c.number(c.require(al, "z0", "target.area_law.z0"), "target.area_law.z0", positive=True)
        c.bounded(limits.length_problem(z0), "target.area_law.z0")
        if shape == "sphere" and not z0 > radius:
            raise c.error("target.area_law.z0", f"z0 = {z0:g} mm must exceed the sphere's radius {radius:g} mm")
        c.bounded(limits.area_law_problem(camera.K, shape, radius, A0, z0), "target.area_law.A0")
        area_law = AreaLaw(A0=A0, z0=z0)
    return TargetSpec(shape=shape, radius=radius, area_law=area_law)


def _robot(c: _Checker, rob: dict, source) -> tuple[RobotSpec, np.ndarray | None, str | None, str | None]:
    """The robot, the accepted range of each joint's reading (None: joint count not known
    from the robot), where the joint count and where that range come from."""
    c.keys(rob, "robot", "robot")
    rname = rob.get("name")
    if rname is not None:
        rname = c.string(rname, "robot.name")
    if rob.get("dh") is None and rob.get("urdf") is None:
        raise c.error("robot.dh", "required field is missing: the robot needs 'dh' rows or a 'urdf' file")
    dh = None
    bounds = None
    count_from = bounds_from = None
    if rob.get("dh") is not None:
        rows = rob["dh"]
        if not isinstance(rows, list) or not rows:
            raise c.error("robot.dh", f"expected a non-empty list of DH rows, got {_typename(rows) if not isinstance(rows, list) else 'an empty list'}")
        dh = []
        for j, row in enumerate(rows):
            p = f"robot.dh[{j}]"
            c.obj(row, p)
            c.keys(row, "robot.dh[]", p)
            out = {k: c.number(c.require(row, k, f"{p}.{k}"), f"{p}.{k}") for k in ("a", "alpha", "d")}
            out["offset"] = 0.0 if row.get("offset") is None else c.number(row["offset"], f"{p}.offset")
            for k in ("a", "d"):
                c.bounded(limits.length_problem(out[k]), f"{p}.{k}")
            for k in ("alpha", "offset"):
                if abs(out[k]) > limits.JOINT_MAX_RAD:
                    raise c.error(f"{p}.{k}", f"{out[k]:.6g} rad is beyond +-2 pi (angles are radians: degrees?)")
            if row.get("name") is not None:
                out["name"] = c.string(row["name"], f"{p}.name")
            dh.append(out)
        bounds = limits.joint_bounds(["revolute"] * len(dh), None)
        count_from = "one per robot.dh row"
        bounds_from = "no robot.joint_limits: |q| <= 2 pi rad"
    urdf = tip = None
    if rob.get("urdf") is not None:
        urdf_norm = c.relpath(rob["urdf"], "robot.urdf")
        urdf = rob["urdf"]
        if not source.contained(urdf_norm):
            raise c.error("robot.urdf", f"path {urdf!r} resolves outside the dataset folder (a symlink?)")
        tip = c.string(c.require(rob, "tip", "robot.tip"), "robot.tip")
        if not tip:
            raise c.error("robot.tip", "empty link name")
        try:
            text = source.urdf_text(urdf_norm)
        except _ImageProblem as e:
            raise c.error("robot.urdf", f"URDF file {urdf!r}: {e}") from None
        chain = _check_urdf(c, urdf, text, tip)
        if dh is None and chain is not None:
            types = [t for t, _ in chain]
            bounds = limits.joint_bounds(types, np.array([lim for _, lim in chain]).reshape(-1, 2))
            count_from = f"one per actuated joint of {urdf!r} from its root link to {tip!r}"
            bounds_from = f"the limits of {urdf!r}; 2 pi rad where it states none"
    elif rob.get("tip") is not None:
        c.string(rob["tip"], "robot.tip")
        tip = rob["tip"]
    if rob.get("joint_limits") is not None:
        lim = c.array(rob["joint_limits"], "robot.joint_limits", "an (n, 2) list of [lower, upper], rad")
        if lim.ndim != 2 or lim.shape[1] != 2 or not np.all(lim[:, 0] < lim[:, 1]):
            raise c.error("robot.joint_limits", "expected an (n, 2) list of [lower, upper] with lower < upper, rad")
        if dh is None:
            raise c.error("robot.joint_limits", "applies to robot.dh only (a URDF states its own limits)")
        if lim.shape[0] != len(dh):
            raise c.error("robot.joint_limits", f"expected {len(dh)} rows (one per robot.dh row), got {lim.shape[0]}")
        if np.abs(lim).max() > limits.JOINT_MAX_RAD * 4:
            raise c.error("robot.joint_limits", "limits beyond +-8 pi rad (radians expected: degrees?)")
        bounds = limits.joint_bounds(["revolute"] * len(dh), lim)
        bounds_from = "robot.joint_limits"
    T_base_link0 = np.eye(4) if rob.get("T_base_link0") is None else c.rigid(rob["T_base_link0"], "robot.T_base_link0")
    T_flange_tool = (
        np.eye(4) if rob.get("T_flange_tool") is None else c.rigid(rob["T_flange_tool"], "robot.T_flange_tool")
    )
    c.bounded(limits.translation_problem(T_base_link0[:3, 3]), "robot.T_base_link0")
    c.bounded(limits.translation_problem(T_flange_tool[:3, 3]), "robot.T_flange_tool")
    spec = RobotSpec(
        name=rname, dh=dh, urdf=urdf, tip=tip, T_base_link0=T_base_link0, T_flange_tool=T_flange_tool, raw=rob
    )
    return spec, bounds, count_from, bounds_from


def _noise(c: _Checker, nz: Any) -> dict:
    noise: dict = {"pixel_std": None, "joint_std": None}
    if nz is None:
        return noise
    nz = c.obj(nz, "noise")
    c.keys(nz, "noise", "noise")
    if nz.get("pixel_std") is not None:
        noise["pixel_std"] = c.number(nz["pixel_std"], "noise.pixel_std", nonneg=True)
        if noise["pixel_std"] > limits.PIXEL_STD_MAX_PX:
            raise c.error("noise.pixel_std", f"{noise['pixel_std']:g} px is beyond {limits.PIXEL_STD_MAX_PX:g} px "
                                             "(the one-sigma of a target centroid)")
    js = nz.get("joint_std")
    if js is not None:
        if isinstance(js, list):
            arr = c.array(js, "noise.joint_std", "a number or a list of numbers, one a joint")
            if arr.ndim != 1 or (arr < 0).any():
                raise c.error("noise.joint_std", "expected a list of numbers >= 0, one a joint")
            noise["joint_std"] = _frozen_array(arr)
        else:
            noise["joint_std"] = c.number(js, "noise.joint_std", nonneg=True)
        if np.max(noise["joint_std"]) > limits.JOINT_STD_MAX_RAD:
            raise c.error("noise.joint_std", f"{float(np.max(noise['joint_std'])):g} is beyond "
                                             f"{limits.JOINT_STD_MAX_RAD:g} rad (an encoder's one-sigma; radians: degrees?)")
    return noise


def _check_urdf(c: _Checker, urdf: str, text: bytes, tip: str) -> list[tuple[str, list[float]]] | None:
    """Check the URDF's XML and tip; return the actuated joints from its root to ``tip``
    as ``(type, [lower, upper])`` (mm for prismatic joints), or None when the chain is
    not a plain one (``pipeline.robot.urdf`` then says why when the robot is built)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise c.error("robot.urdf", f"URDF file {urdf!r} is not valid XML ({e})") from None
    if root.tag != "robot":
        raise c.error("robot.urdf", f"URDF file {urdf!r}: root element is <{root.tag}>, expected <robot>")
    links = {el.get("name") for el in root.iter("link")}
    if tip not in links:
        raise c.error("robot.tip", f"{tip!r} is not a link of {urdf!r}")
    parent_of: dict[str, ET.Element] = {}
    for j in root.findall("joint"):
        child = j.find("child")
        if child is None or child.get("link") in parent_of:
            return None
        parent_of[child.get("link")] = j
    chain: list[tuple[str, list[float]]] = []
    link, seen = tip, {tip}
    while link in parent_of:
        j = parent_of[link]
        kind = j.get("type")
        if kind in ("revolute", "continuous", "prismatic"):
            scale = 1000.0 if kind == "prismatic" else 1.0  # URDF lengths are metres (REP 103)
            lim = j.find("limit")
            bounds = [-np.inf, np.inf]
            for k, attr in enumerate(("lower", "upper")):
                try:
                    v = float(lim.get(attr)) * scale if lim is not None and lim.get(attr) is not None else None
                except ValueError:
                    v = None
                if v is not None and np.isfinite(v):
                    bounds[k] = v
            chain.append((kind, bounds))
        elif kind != "fixed":
            return None
        parent = j.find("parent")
        link = parent.get("link") if parent is not None else None
        if link is None or link in seen:
            return None
        seen.add(link)
    chain.reverse()
    return chain or None
