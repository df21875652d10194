"""Test helpers shared by the URDF and the import tests: a DH arm written as a URDF,
and a dataset folder written out in the formats a real rig records."""

from __future__ import annotations

import numpy as np

from pipeline.robot import kinematics as kin


def _f(x: float) -> str:
    return repr(float(x))


def _origin(xyz_m, rpy=(0.0, 0.0, 0.0)) -> str:
    return f'<origin xyz="{" ".join(map(_f, xyz_m))}" rpy="{" ".join(map(_f, rpy))}"/>'


def dh_to_urdf(robot: kin.DHRobot, *, split: bool = False, branches: bool = False, tip: str = "flange",
               unit_mm: float = 1000.0) -> str:
    """A URDF (metres) of a DH arm: ``A_i = Rz(q_i) C_i`` with ``C_i = Rz(offset) Tz(d) Tx(a) Rx(alpha)``.

    Joint i turns about z of link{i-1}; its origin is ``C_{i-1}`` (identity for
    the first); a fixed joint carries ``C_n`` to ``tip``. ``split`` puts the
    translation of each ``C`` in a fixed joint of its own before the revolute
    one; ``branches`` adds links off the chain (a mimic finger, a floating
    body) that must be ignored. Lengths in units of ``unit_mm`` mm (metres).
    """
    n = robot.n_joints

    def C(row):  # (xyz in metres, rpy) of Rz(offset) Tz(d) Tx(a) Rx(alpha)
        xyz = (row.a * np.cos(row.offset) / unit_mm, row.a * np.sin(row.offset) / unit_mm, row.d / unit_mm)
        return xyz, (row.alpha, 0.0, row.offset)

    parts = ['<?xml version="1.0"?>', '<robot name="dh-arm">', '<link name="link0"/>']
    for i in range(1, n + 1):
        parent = f"link{i - 1}"
        xyz, rpy = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) if i == 1 else C(robot.rows[i - 2])
        if split and i > 1:
            parts.append(f'<link name="pre{i}"/>')
            parts.append(f'<joint name="fix{i}" type="fixed"><parent link="{parent}"/><child link="pre{i}"/>'
                         f'{_origin(xyz)}</joint>')
            parent, xyz = f"pre{i}", (0.0, 0.0, 0.0)
        parts.append(f'<link name="link{i}"/>')
        kind = "continuous" if i == 4 else "revolute"
        limit = '' if kind == "continuous" else f'<limit lower="{-3.0 + 0.1 * i}" upper="{3.0 - 0.1 * i}" effort="1" velocity="1"/>'
        parts.append(f'<joint name="joint{i}" type="{kind}"><parent link="{parent}"/><child link="link{i}"/>'
                     f'{_origin(xyz, rpy)}<axis xyz="0 0 1"/>{limit}</joint>')
    xyz, rpy = C(robot.rows[-1])
    parts.append(f'<link name="{tip}"/>')
    parts.append(f'<joint name="flange_fixed" type="fixed"><parent link="link{n}"/><child link="{tip}"/>'
                 f'{_origin(xyz, rpy)}</joint>')
    if branches:
        parts += [
            '<link name="finger_a"/><link name="finger_b"/><link name="probe"/>',
            f'<joint name="finger_a" type="prismatic"><parent link="{tip}"/><child link="finger_a"/>'
            '<axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/></joint>',
            f'<joint name="finger_b" type="prismatic"><parent link="{tip}"/><child link="finger_b"/>'
            '<axis xyz="0 -1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/>'
            '<mimic joint="finger_a" multiplier="1" offset="0"/></joint>',
            '<joint name="probe" type="floating"><parent link="link2"/><child link="probe"/></joint>',
        ]
    parts.append("</robot>")
    return "\n".join(parts)


def write_rig_files(dataset, out, *, camera: str = "opencv", joints: str = "csv", robot: str = "urdf",
                    points=None, pose_form: str = "quaternion", pose_unit: str = "mm") -> dict:
    """Write a dataset folder out as a real rig records it; returns the files by role.

    ``out/planned/*.png``, ``out/actual/*.png`` (the dataset's images, copied
    byte for byte), a joints log (``joints.csv`` with a header ``image,
    joint1..jointN``, or ``joints.jsonl`` in ``sensor_msgs/JointState`` style),
    the intrinsics (``camera.yaml`` as OpenCV's ``FileStorage`` writes it, or a
    ROS ``camera_info.yaml``), ``camera_pose.yaml`` (T_base_camera, xyz +
    quaternion or xyz + rpy, in ``pose_unit``: mm keeps the numbers exact) and the robot (``robot.urdf`` from the DH
    rows, tip ``flange``, or ``dh.csv``). ``points``: the grid points to keep.
    """
    import csv
    import json
    import shutil
    from pathlib import Path

    import cv2

    from cameras.transforms import R_to_quat
    from pipeline.io.dataset import load_dataset

    ds = load_dataset(dataset, check_images=False)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keep = [f for f in ds.frames if points is None or f.point in set(points)]
    for f in keep:
        (out / f.session).mkdir(exist_ok=True)
        shutil.copyfile(ds.image_path(f), out / f.session / Path(f.image).name)
    n = ds.n_joints
    names = [f"joint{j + 1}" for j in range(n)]
    files = {"planned": out / "planned", "actual": out / "actual"}
    if joints == "csv":
        files["joints"] = out / "joints.csv"
        with open(files["joints"], "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["image", *names])
            for f in keep:
                w.writerow([f"{f.session}/{Path(f.image).name}", *map(repr, map(float, f.joints))])
    else:
        files["joints"] = out / "joints.jsonl"
        with open(files["joints"], "w") as fh:
            for f in keep:  # names in reverse order: the reader reorders them by the robot's joint names
                fh.write(json.dumps({"image": f"{f.session}/{Path(f.image).name}", "name": names[::-1],
                                     "position": [float(v) for v in f.joints[::-1]]}) + "\n")
    cam = ds.camera
    if camera == "opencv":
        files["camera"] = out / "camera.yaml"
        fs = cv2.FileStorage(str(files["camera"]), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(cam.image_size[0]))
        fs.write("image_height", int(cam.image_size[1]))
        fs.write("camera_matrix", np.asarray(cam.K, float))
        fs.write("distortion_coefficients", np.asarray(cam.dist, float).reshape(1, -1))
        fs.release()
    else:
        files["camera"] = out / "camera_info.yaml"
        K = [repr(float(v)) for v in np.asarray(cam.K).ravel()]
        D = [repr(float(v)) for v in cam.dist]
        files["camera"].write_text(
            "header:\n  frame_id: camera_optical\n"
            f"height: {cam.image_size[1]}\nwidth: {cam.image_size[0]}\ndistortion_model: plumb_bob\n"
            f"D: [{', '.join(D)}]\nK: [{', '.join(K)}]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
            "P: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0]\nbinning_x: 0\nbinning_y: 0\n")
    T = np.asarray(cam.T_base_camera, float)
    files["camera_pose"] = out / "camera_pose.yaml"
    t = [repr(float(v) / (1000.0 if pose_unit == "m" else 1.0)) for v in T[:3, 3]]
    head = f"# T_base_camera\nunit: {pose_unit}\n"
    if pose_form == "quaternion":
        w_, x, y, z = R_to_quat(T[:3, :3])
        files["camera_pose"].write_text(
            f"{head}translation: {{x: {t[0]}, y: {t[1]}, z: {t[2]}}}\n"
            f"rotation: {{x: {float(x)!r}, y: {float(y)!r}, z: {float(z)!r}, w: {float(w_)!r}}}\n")
    else:
        from pipeline.io.export import R_to_rpy

        rpy = [repr(float(v)) for v in R_to_rpy(T[:3, :3])]
        files["camera_pose"].write_text(f"{head}xyz: [{', '.join(t)}]\nrpy: [{', '.join(rpy)}]\n")
    if robot == "urdf":
        dh = kin.DHRobot(name=ds.robot.name or "robot", rows=tuple(kin.DHRow(*map(float, r)) for r in ds.robot.dh_table),
                         T_base_link0=ds.robot.T_base_link0, T_flange_tool=ds.robot.T_flange_tool)
        files["urdf"] = out / "robot.urdf"
        files["urdf"].write_text(dh_to_urdf(dh))
    else:
        files["dh"] = out / "dh.csv"
        with open(files["dh"], "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["a", "alpha", "d", "offset"])
            for r in ds.robot.dh_table:
                w.writerow([repr(float(v)) for v in r])
    return files
