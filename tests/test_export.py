"""``basecal export``: result.json as URDF, tf, YAML and CSV, each parsed back with a standard parser.

Round trips: export, parse with yourdfpy / PyYAML / csv, rebuild the
transform: the same to 1e-12 (m; rotation entries), for the demo's estimate
and for rotations near 0 and pi. The covariance conversion to ROS order is
checked against finite differences of its definition.
"""

from __future__ import annotations

import csv
import io
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from cameras.transforms import T_from_vec6, exp_se3, log_so3, quat_to_R
from cli_helpers import DEMO, assert_ok, assert_refused, basecal
from pipeline.io import export as ex
from pipeline.io.dataset import DatasetWarning
from pipeline.io.importers import rpy_to_R

#: Transform rebuilt from an export vs the original: metres and rotation entries.
ROUND_TRIP_TOL = 1e-12
#: ROS covariance vs J cov J^T from finite differences (relative to its largest entry).
COV_FD_REL = 1e-6
FD_STEP = 1e-6


@pytest.fixture(scope="module")
def demo_result(tmp_path_factory) -> Path:
    from pipeline.run import run_pipeline, write_result

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        r = run_pipeline(DEMO)
    return write_result(r, tmp_path_factory.mktemp("run"))


def _result_file(folder: Path, T: np.ndarray, cov: np.ndarray | None = None, **extra) -> Path:
    cov = np.diag([0.04, 0.09, 0.16, 1e-6, 4e-6, 9e-6]) if cov is None else cov
    doc = {"format": "basecal-result", "version": 1, "dataset": str(DEMO), "source": "fused",
           "T_planned_actual": T.tolist(), "covariance": cov.tolist(),
           "sensors": {"fused": {"T_planned_actual": T.tolist(), "covariance": cov.tolist()}}, **extra}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "result.json").write_text(json.dumps(doc))
    return folder / "result.json"


EDGE = {
    "demo-like": T_from_vec6([-10.0, -60.0, 0.5, np.pi / 9, 0.001, -0.002]),
    "identity": np.eye(4),
    "near pi about z": T_from_vec6([123.4, -5.0, 77.0, np.pi - 1e-9, 0.0, 0.0]),
    "pi about x": T_from_vec6([1.0, 2.0, 3.0, 0.0, 0.0, np.pi]),
    "near pi about a skew axis": np.block([[quat_to_R(np.array([1e-9, 0.6, 0.0, 0.8])), np.array([[5.0], [6.0], [7.0]])],
                                           [np.zeros((1, 3)), np.ones((1, 1))]]),
    "tiny rotation": T_from_vec6([0.0, 0.0, 1e-6, 1e-12, -1e-12, 1e-12]),
    "pitch exactly pi/2": T_from_vec6([10.0, 20.0, 30.0, 0.3, np.pi / 2, -0.2]),
}


def _T_mm(R, t_m) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t_m, float) * 1000.0
    return T


def _close(A, B, tol=ROUND_TRIP_TOL):
    A, B = np.asarray(A, float), np.asarray(B, float)
    assert np.abs(A[:3, 3] - B[:3, 3]).max() / 1000.0 < tol, (A, B)
    assert np.abs(A[:3, :3] - B[:3, :3]).max() < tol, (A, B)


def _parse_all(res: ex.ResultDoc, tmp_path: Path, **kw) -> dict:
    """Every export parsed back: ``{format: [(parent, child, T mm), ...]}``."""
    import yourdfpy

    out = {}
    urdf = tmp_path / "base.urdf"
    urdf.write_text(ex.export_result(res, "urdf", **kw))
    model = yourdfpy.URDF.load(str(urdf), build_scene_graph=True, load_meshes=False)
    Ts = []
    for j in model.robot.joints:
        T = np.array(j.origin, float)
        T[:3, 3] *= 1000.0
        Ts.append((j.parent, j.child, T))
        T_sg = np.array(model.get_transform(j.child, j.parent), float)  # the scene graph agrees
        T_sg[:3, 3] *= 1000.0
        _close(T_sg, T)
    out["urdf"] = Ts
    doc = yaml.safe_load(ex.export_result(res, "tf", **kw))
    Ts, Ta = [], []
    for tr in doc["transforms"]:
        t, q = tr["transform"]["translation"], tr["transform"]["rotation"]
        Ts.append((tr["header"]["frame_id"], tr["child_frame_id"],
                   _T_mm(quat_to_R([q["w"], q["x"], q["y"], q["z"]]), [t["x"], t["y"], t["z"]])))
        a = tr["static_transform_publisher_args"]
        v = {a[i].lstrip("-"): a[i + 1] for i in range(0, len(a), 2)}
        Ta.append((v["frame-id"], v["child-frame-id"],
                   _T_mm(quat_to_R([float(v[k]) for k in ("qw", "qx", "qy", "qz")]), [float(v[k]) for k in "xyz"])))
    out["tf"], out["tf-args"] = Ts, Ta
    doc = yaml.safe_load(ex.export_result(res, "yaml", **kw))
    assert doc["units"] == {"length": "m", "angle": "rad"} and doc["covariance_order"][3:] == ["roll", "pitch", "yaw"]
    out["yaml"] = [(t["parent_frame"], t["child_frame"], _T_mm(np.array(t["matrix"])[:3, :3], np.array(t["matrix"])[:3, 3]))
                   for t in doc["transforms"]]
    out["yaml-quaternion"] = [(t["parent_frame"], t["child_frame"],
                               _T_mm(quat_to_R(np.array(t["quaternion_xyzw"])[[3, 0, 1, 2]]), t["translation"]))
                              for t in doc["transforms"]]
    out["yaml-rpy"] = [(t["parent_frame"], t["child_frame"], _T_mm(rpy_to_R(t["rpy"]), t["translation"]))
                       for t in doc["transforms"]]
    rows = list(csv.DictReader(io.StringIO(ex.export_result(res, "csv", **kw))))
    out["csv"] = [(r["parent_frame"], r["child_frame"],
                   _T_mm(quat_to_R([float(r[k]) for k in ("qw", "qx", "qy", "qz")]), [float(r[k]) for k in ("x_m", "y_m", "z_m")]))
                  for r in rows]
    out["csv-rpy"] = [(r["parent_frame"], r["child_frame"],
                       _T_mm(rpy_to_R([float(r[k]) for k in ("roll_rad", "pitch_rad", "yaw_rad")]), [float(r[k]) for k in ("x_m", "y_m", "z_m")]))
                      for r in rows]
    return out


@pytest.mark.parametrize("name", list(EDGE))
def test_every_format_round_trips(tmp_path, name):
    T = EDGE[name]
    res = ex.load_result(_result_file(tmp_path, T))
    for fmt, items in _parse_all(res, tmp_path).items():
        assert [(p, c) for p, c, _ in items] == [("planned_base", "actual_base")], fmt
        _close(items[0][2], T)


def test_demo_result_and_the_corrected_base_pose(tmp_path, demo_result):
    res = ex.load_result(demo_result)
    T = res.T_planned_actual
    T_wp = T_from_vec6([1500.0, -200.0, 10.0, 0.5, 0.0, 0.0])
    parsed = _parse_all(res, tmp_path, T_world_planned=T_wp)
    for fmt, items in parsed.items():
        got = {(p, c): M for p, c, M in items}
        _close(got[("planned_base", "actual_base")], T)
        _close(got[("world", "planned_base")], T_wp)
        if ("world", "actual_base") in got:  # yaml and csv give the corrected pose itself
            _close(got[("world", "actual_base")], T_wp @ T)
    # the URDF tree composes to the corrected pose, and its comment gives it ready to paste
    text = ex.export_result(res, "urdf", T_world_planned=T_wp)
    assert "world -> actual_base: <origin xyz=" in text


def test_ros_covariance_is_the_first_order_map_of_xi():
    """d[t (m), dtheta] / d xi at 0 by central differences, for T = exp_se3(xi) T_hat."""
    T_hat = EDGE["demo-like"]
    J = np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = FD_STEP
        Tp, Tm = exp_se3(e) @ T_hat, exp_se3(-e) @ T_hat
        J[:3, k] = (Tp[:3, 3] - Tm[:3, 3]) / 1000.0 / (2 * FD_STEP)
        J[3:, k] = (log_so3(Tp[:3, :3] @ T_hat[:3, :3].T) - log_so3(Tm[:3, :3] @ T_hat[:3, :3].T)) / (2 * FD_STEP)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    C = A @ A.T
    expect = J @ C @ J.T
    got = ex.ros_covariance(T_hat, C)
    assert np.abs(got - expect).max() < COV_FD_REL * np.abs(expect).max()
    np.testing.assert_array_equal(got, got.T)


def test_cli_writes_stdout_and_files(tmp_path, demo_result):
    out = assert_ok(basecal("export", demo_result, "--format", "tf"))
    assert yaml.safe_load(out)["transforms"][0]["child_frame_id"] == "actual_base"
    rc, _, err = basecal("export", demo_result.parent, "--format", "urdf", "--out", tmp_path / "x" / "base.urdf",
                         "--parent", "base_link", "--child", "base_link_corrected")
    assert rc == 0 and "urdf written to" in err
    assert '<joint name="base_link_to_base_link_corrected" type="fixed">' in (tmp_path / "x" / "base.urdf").read_text()


def test_cli_refusals(tmp_path, demo_result):
    assert_refused(basecal("export", demo_result, "--format", "yaml", "--out", demo_result), "--out", "result file itself")
    assert_refused(basecal("export", demo_result, "--format", "yaml", "--out", DEMO / "x.yaml"), "inside the input dataset")
    assert_refused(basecal("export", tmp_path / "none.json", "--format", "csv"), "none.json", "no such result file")
    assert_refused(basecal("export", demo_result, "--format", "xml"), "--format", "invalid choice")
    assert_refused(basecal("export", demo_result, "--format", "csv", "--parent", "a b"), "--parent", "frame name")
    assert_refused(basecal("export", demo_result, "--format", "csv", "--out", ""), "--out is empty")
    assert not (DEMO / "x.yaml").exists()


BAD_RESULTS = [
    ({"sensors": {"fused": "yes"}}, "field 'sensors.fused'", "expected an object"),
    ({"sensors": {"fusion": {}}}, "field 'sensors.fusion'", "unknown sensor"),
    ({"T_planned_actual": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "field 'T_planned_actual'", "4x4"),
    ({"T_planned_actual": (2 * np.eye(4)).tolist()}, "field 'T_planned_actual'", ""),
    ({"covariance": np.diag([1, 1, 1, 1, 1, -1.0]).tolist()}, "field 'covariance'", "positive semi-definite"),
    ({"covariance": [[1.0] * 6] * 5}, "field 'covariance'", "6x6"),
    ({"format": "basecal-dataset"}, "field 'format'", "not 'basecal-result'"),
    ({"version": 2}, "field 'version'", "unsupported version 2"),
    ({"dataset": ""}, "field 'dataset'", "expected the dataset folder"),
]


@pytest.mark.parametrize("change,field,says", BAD_RESULTS)
def test_bad_result_refused_naming_the_field(tmp_path, change, field, says):
    p = _result_file(tmp_path, EDGE["demo-like"])
    doc = json.loads(p.read_text())
    doc.update(change)
    p.write_text(json.dumps(doc))
    assert_refused(basecal("export", p, "--format", "yaml"), "result.json", field, says)


def test_unknown_result_key_is_warned_with_its_path(tmp_path):
    p = _result_file(tmp_path, EDGE["demo-like"], extra_stuff=1)
    rc, out, err = basecal("export", p, "--format", "csv")
    assert rc == 0 and "unknown key 'extra_stuff' ignored" in err and out.startswith("parent_frame,")
