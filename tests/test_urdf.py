"""URDF robots (pipeline.robot.urdf): FK and Jacobians against the DH robot, prismatic joints,
refusals, encoder points, and a whole run on a URDF copy of the demo dataset."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cameras.transforms import log_so3
from pipeline.robot import kinematics as kin
from pipeline.io.dataset import DatasetError, load_dataset
from pipeline.robot.encoders import encoder_points
from pipeline.robot.urdf import URDFError, URDFRobot, load_urdf_robot
from rig_helpers import dh_to_urdf  # shared with the import tests

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "datasets" / "demo"

#: FK of a URDF robot vs the same arm's DH FK: position, mm, and rotation entries.
FK_TOL_MM = 1e-9
FK_TOL_ROT = 1e-12
#: Analytic Jacobian vs the DH robot's geometric Jacobian (mm/rad, rad/rad).
JAC_TOL = 1e-9
#: Analytic Jacobian vs central finite differences of the FK (step FD_STEP rad / mm).
FD_STEP = 1e-6
FD_TOL = 1e-5
#: Run on the URDF copy of the demo vs the DH original. The encoder points agree to ~1e-13 mm, so
#: the encoder estimate does too: translation (mm), rotation entries, covariance (relative).
RUN_TOL_MM = 1e-9
RUN_TOL_ROT = 1e-12
RUN_TOL_COV_REL = 1e-6
#: The fused (Kalman) estimate stops iterating at a step of fusion.ITER_TOL (1e-9) and freezes its
#: weights at an intermediate rotation, so equal-to-1e-13 inputs agree only to that level
#: (seen: 7e-7 mm, 3e-9 rad on the demo): translation (mm), rotation entries.
RUN_TOL_FUSED_MM = 1e-5
RUN_TOL_FUSED_ROT = 1e-7


# --------------------------------------------------------------------------- helpers
def write(tmp_path: Path, text: str, name: str = "robot.urdf") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def random_T(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-200, 200, 3)
    return T


def random_dh(rng, n: int = 6) -> kin.DHRobot:
    rows = tuple(kin.DHRow(a=rng.uniform(-300, 300), alpha=rng.uniform(-np.pi, np.pi), d=rng.uniform(-200, 200),
                           offset=rng.uniform(-np.pi, np.pi)) for _ in range(n))
    return kin.DHRobot(name="random", rows=rows, T_base_link0=random_T(rng), T_flange_tool=random_T(rng))


def assert_poses_close(T1, T2):
    assert np.max(np.abs(T1[..., :3, 3] - T2[..., :3, 3])) < FK_TOL_MM
    assert np.max(np.abs(T1[..., :3, :3] - T2[..., :3, :3])) < FK_TOL_ROT
    assert np.array_equal(T1[..., 3, :], T2[..., 3, :])


# --------------------------------------------------------------------------- FK and Jacobians
def test_zebra_zero_fk_equals_dh(tmp_path):
    dh = kin.zebra_zero_like()
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(dh)), "flange")
    assert r.n_joints == 6 and r.joint_names == tuple(f"joint{i}" for i in range(1, 7))
    assert r.root == "link0" and r.tip == "flange" and r.links[0] == "link0" and r.links[-1] == "flange"
    Q = np.random.default_rng(0).uniform(-np.pi, np.pi, (200, 6))
    assert_poses_close(r.fk_batch(Q), kin.fk_batch(dh, Q))
    assert_poses_close(r.fk(Q[3]), kin.fk(dh, Q[3]))
    np.testing.assert_allclose(r.fk(np.zeros(6))[:3, 3], [568.0, 0.0, 0.0], atol=FK_TOL_MM)
    assert r.fk_points(Q).shape == (200, 3) and r.fk_points(Q[0]).shape == (3,)
    assert np.max(np.abs(r.fk_points(Q) - kin.fk_points(dh, Q))) < FK_TOL_MM
    assert np.max(np.abs(r.jacobian_batch(Q) - kin.jacobian_batch(dh, Q))) < JAC_TOL
    assert r.jacobian(Q[0]).shape == (6, 6) and r.position_jacobian_batch(Q).shape == (200, 3, 6)


def test_joint_limits_recorded_not_enforced(tmp_path):
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(kin.zebra_zero_like())), "flange")
    lim = r.joint_limits
    assert lim.shape == (6, 2)
    np.testing.assert_allclose(lim[0], [-2.9, 2.9])
    assert lim[3, 0] == -np.inf and lim[3, 1] == np.inf  # continuous
    assert r.joint_types[3] == "continuous"
    q = np.full(6, 5.0)  # beyond every limit: still computed
    assert np.all(np.isfinite(r.fk(q)))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_generic_arm_with_fixed_joints_branches_and_base_tool(tmp_path, seed):
    rng = np.random.default_rng(seed)
    dh = random_dh(rng)
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(dh, split=True, branches=True)), "flange",
                        T_base_link0=dh.T_base_link0, T_flange_tool=dh.T_flange_tool)
    assert r.n_joints == 6  # the fixed, mimic and floating joints are not counted
    Q = rng.uniform(-np.pi, np.pi, (100, 6))
    assert_poses_close(r.fk_batch(Q), kin.fk_batch(dh, Q))
    assert np.max(np.abs(r.jacobian_batch(Q) - kin.jacobian_batch(dh, Q))) < JAC_TOL


def fd_jacobian(robot: URDFRobot, q: np.ndarray) -> np.ndarray:
    J = np.empty((6, robot.n_joints))
    for i in range(robot.n_joints):
        d = np.zeros(robot.n_joints)
        d[i] = FD_STEP
        Tp, Tm = robot.fk(q + d), robot.fk(q - d)
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * FD_STEP)
        J[3:, i] = log_so3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * FD_STEP)
    return J


def test_jacobian_matches_finite_differences(tmp_path):
    rng = np.random.default_rng(4)
    dh = random_dh(rng)
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(dh, split=True)), "flange",
                        T_base_link0=dh.T_base_link0, T_flange_tool=dh.T_flange_tool)
    for q in rng.uniform(-np.pi, np.pi, (5, 6)):
        np.testing.assert_allclose(r.jacobian(q), fd_jacobian(r, q), atol=FD_TOL, rtol=0)
        np.testing.assert_allclose(r.position_jacobian(q), r.jacobian(q)[:3], atol=0, rtol=0)


PRISMATIC = """<?xml version="1.0"?>
<robot name="slider">
  <link name="base"/><link name="arm"/><link name="carriage"/><link name="tool"/>
  <joint name="turn" type="continuous"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/></joint>
  <joint name="slide" type="prismatic"><parent link="arm"/><child link="carriage"/>
    <origin xyz="0.1 0 0.05" rpy="0 0 0"/><axis xyz="2 0 0"/>
    <limit lower="0" upper="0.3" effort="10" velocity="0.5"/></joint>
  <joint name="tcp" type="fixed"><parent link="carriage"/><child link="tool"/><origin xyz="0 0 -0.02"/></joint>
</robot>
"""


def test_prismatic_joint(tmp_path):
    r = load_urdf_robot(write(tmp_path, PRISMATIC), "tool")
    assert r.joint_names == ("turn", "slide") and r.joint_types == ("continuous", "prismatic")
    np.testing.assert_allclose(r.joint_limits[1], [0.0, 300.0])  # mm
    rng = np.random.default_rng(5)
    Q = np.column_stack([rng.uniform(-np.pi, np.pi, 20), rng.uniform(0, 300, 20)])  # rad, mm
    c, s = np.cos(Q[:, 0]), np.sin(Q[:, 0])
    x = 100.0 + Q[:, 1]
    p_expected = np.column_stack([c * x, s * x, np.full(20, 30.0)])
    assert np.max(np.abs(r.fk_points(Q) - p_expected)) < FK_TOL_MM
    J = r.jacobian_batch(Q)
    np.testing.assert_allclose(J[:, :3, 0], np.column_stack([-p_expected[:, 1], p_expected[:, 0], np.zeros(20)]),
                               atol=JAC_TOL)
    np.testing.assert_allclose(J[:, :3, 1], np.column_stack([c, s, np.zeros(20)]), atol=JAC_TOL)
    np.testing.assert_allclose(J[:, 3:, 1], 0.0, atol=0)
    np.testing.assert_allclose(J[:, 3:, 0], np.tile([0.0, 0.0, 1.0], (20, 1)), atol=JAC_TOL)
    np.testing.assert_allclose(r.jacobian(Q[0]), fd_jacobian(r, Q[0]), atol=FD_TOL, rtol=0)
    # encoder points: one mm of slide sigma moves the point 1 mm along the slide
    p, C = encoder_points(r, Q[:1], [0.0, 1.0])
    np.testing.assert_allclose(C[0], np.outer([c[0], s[0], 0], [c[0], s[0], 0]), atol=1e-12)


def test_urdf_unit_mm(tmp_path):
    dh = kin.zebra_zero_like()
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(dh, unit_mm=1.0)), "flange", urdf_unit_mm=1.0)
    Q = np.random.default_rng(7).uniform(-np.pi, np.pi, (20, 6))
    assert_poses_close(r.fk_batch(Q), kin.fk_batch(dh, Q))


def test_encoder_points_urdf_equals_dh(tmp_path):
    rng = np.random.default_rng(6)
    dh = random_dh(rng)
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(dh)), "flange", T_base_link0=dh.T_base_link0,
                        T_flange_tool=dh.T_flange_tool)
    Q = rng.uniform(-np.pi, np.pi, (30, 6))
    s = np.array([1e-3, 2e-3, 5e-4, 1e-3, 3e-3, 1e-4])
    p_u, C_u = encoder_points(r, Q, s)
    p_d, C_d = encoder_points(dh, Q, s)
    assert np.max(np.abs(p_u - p_d)) < FK_TOL_MM
    np.testing.assert_allclose(C_u, C_d, rtol=1e-9, atol=1e-15)


# --------------------------------------------------------------------------- refusals
def _robot(body: str) -> str:
    return f'<?xml version="1.0"?>\n<robot name="r">{body}</robot>\n'


TWO_LINKS = '<link name="base"/><link name="tool"/>'


@pytest.mark.parametrize(
    "case, text, tip, match",
    [
        ("not xml", "<robot name='r'><link name='base'>", "base", "not valid XML"),
        ("not urdf", '<?xml version="1.0"?><model name="r"/>', "base", "root element is <model>"),
        ("no parent", _robot(TWO_LINKS + '<joint name="j" type="revolute"><child link="tool"/></joint>'), "tool",
         "joint 'j' has no <parent"),
        ("bad number", _robot(TWO_LINKS + '<joint name="j" type="revolute"><parent link="base"/><child link="tool"/>'
                              '<origin xyz="0 0 x"/></joint>'), "tool", "cannot be parsed as URDF"),
        ("tip not a link", _robot(TWO_LINKS + '<joint name="j" type="revolute"><parent link="base"/>'
                                  '<child link="tool"/></joint>'), "hand", "'hand' is not a link"),
        ("unknown link", _robot(TWO_LINKS + '<joint name="j" type="revolute"><parent link="base"/>'
                                '<child link="nowhere"/></joint>'), "tool", "'nowhere' is not a link"),
        ("two roots", _robot(TWO_LINKS + '<link name="other"/><link name="x"/><joint name="j" type="revolute">'
                             '<parent link="other"/><child link="tool"/></joint><joint name="k" type="revolute">'
                             '<parent link="base"/><child link="x"/></joint>'), "tool",
         "not reachable from the root link 'base'"),
        ("two parents", _robot(TWO_LINKS + '<joint name="j" type="revolute"><parent link="base"/><child link="tool"/>'
                               '</joint><joint name="k" type="fixed"><parent link="base"/><child link="tool"/>'
                               '</joint>'), "tool", "child of two joints"),
        ("floating", _robot(TWO_LINKS + '<joint name="j" type="floating"><parent link="base"/><child link="tool"/>'
                            '</joint>'), "tool", "type 'floating'"),
        ("planar", _robot(TWO_LINKS + '<joint name="j" type="planar"><parent link="base"/><child link="tool"/>'
                          '</joint>'), "tool", "type 'planar'"),
        ("mimic", _robot(TWO_LINKS + '<link name="mid"/><joint name="j" type="revolute"><parent link="base"/>'
                         '<child link="mid"/></joint><joint name="k" type="revolute"><parent link="mid"/>'
                         '<child link="tool"/><mimic joint="j"/></joint>'), "tool", "mimic joints are not supported"),
        ("zero axis", _robot(TWO_LINKS + '<joint name="j" type="revolute"><parent link="base"/><child link="tool"/>'
                             '<axis xyz="0 0 0"/></joint>'), "tool", "not a usable direction"),
        ("only fixed", _robot(TWO_LINKS + '<joint name="j" type="fixed"><parent link="base"/><child link="tool"/>'
                              '</joint>'), "tool", "no actuated joint"),
        ("tip is root", _robot(TWO_LINKS + '<joint name="j" type="revolute"><parent link="base"/>'
                               '<child link="tool"/></joint>'), "base", "no actuated joint"),
    ],
)
def test_refusals(tmp_path, case, text, tip, match):
    path = write(tmp_path, text)
    with pytest.raises(URDFError, match=match) as info:
        load_urdf_robot(path, tip)
    assert isinstance(info.value, ValueError) and str(path) in str(info.value)


def test_refuses_missing_file(tmp_path):
    with pytest.raises(ValueError, match="no such file") as info:
        load_urdf_robot(tmp_path / "absent.urdf", "tool")
    assert "absent.urdf" in str(info.value)
    with pytest.raises(ValueError, match="not a regular file"):
        load_urdf_robot(tmp_path, "tool")


def test_off_chain_unsupported_joints_are_ignored(tmp_path):
    r = load_urdf_robot(write(tmp_path, dh_to_urdf(kin.zebra_zero_like(), branches=True)), "flange")
    assert r.n_joints == 6
    with pytest.raises(URDFError, match="mimic"):  # but asking for the mimic finger as tip is refused
        load_urdf_robot(write(tmp_path, dh_to_urdf(kin.zebra_zero_like(), branches=True)), "finger_b")


# --------------------------------------------------------------------------- datasets and runs
def urdf_copy_of_demo(tmp_path: Path, tip: str = "flange", n_keep: int | None = None) -> Path:
    """The demo dataset with its DH robot replaced by an equivalent URDF."""
    folder = tmp_path / "demo-urdf"
    shutil.copytree(DEMO, folder)
    m = json.loads((folder / "dataset.json").read_text())
    dh = kin.DHRobot.from_manifest(m["robot"])
    if n_keep is not None:
        dh = kin.DHRobot(name=dh.name, rows=dh.rows[:n_keep])
    (folder / "robot.urdf").write_text(dh_to_urdf(dh))
    m["robot"] = {"name": m["robot"]["name"], "urdf": "robot.urdf", "tip": tip}
    (folder / "dataset.json").write_text(json.dumps(m, indent=1))
    return folder


def test_from_dataset_and_joint_count_mismatch(tmp_path):
    ds = load_dataset(urdf_copy_of_demo(tmp_path), check_images=False)
    r = URDFRobot.from_dataset(ds)
    assert r.n_joints == 6 and r.name == "zebra-zero-like"
    short = load_dataset(urdf_copy_of_demo(tmp_path / "short", n_keep=5), check_images=False)
    with pytest.raises(DatasetError, match="has 5 actuated joints") as info:
        URDFRobot.from_dataset(short)
    assert info.value.file == "robot.urdf" and info.value.field.endswith(".joints")
    from pipeline.run import run_pipeline

    with pytest.raises(DatasetError, match="robot.urdf"):
        run_pipeline(short.root, sensors=("encoders",))


def test_from_dataset_errors_name_the_file_and_field(tmp_path):
    folder = urdf_copy_of_demo(tmp_path)
    (folder / "robot.urdf").write_text(_robot(TWO_LINKS + '<link name="flange"/><joint name="j" type="floating">'
                                              '<parent link="base"/><child link="flange"/></joint>'))
    with pytest.raises(DatasetError, match="type 'floating'") as info:
        URDFRobot.from_dataset(load_dataset(folder, check_images=False))
    assert info.value.file == "robot.urdf" and info.value.field == "robot.urdf"
    assert str(info.value).startswith("robot.urdf")


def _T_close(a, b, tol_mm=RUN_TOL_MM, tol_rot=RUN_TOL_ROT):
    a, b = np.asarray(a), np.asarray(b)
    assert np.max(np.abs(a[:3, 3] - b[:3, 3])) < tol_mm
    assert np.max(np.abs(a[:3, :3] - b[:3, :3])) < tol_rot


def test_run_pipeline_on_urdf_demo_equals_dh(tmp_path):
    from pipeline.run import run_pipeline

    ref = run_pipeline(DEMO)
    got = run_pipeline(urdf_copy_of_demo(tmp_path))
    for sensor, tol_mm, tol_rot in (("encoders", RUN_TOL_MM, RUN_TOL_ROT),
                                    ("fused", RUN_TOL_FUSED_MM, RUN_TOL_FUSED_ROT)):
        a, b = got.sensors[sensor], ref.sensors[sensor]
        _T_close(a["T_planned_actual"], b["T_planned_actual"], tol_mm, tol_rot)
        ca, cb = np.array(a["covariance"]), np.array(b["covariance"])
        assert np.max(np.abs(ca - cb)) <= RUN_TOL_COV_REL * np.max(np.abs(cb))
    _T_close(got.sensors["camera"]["T_planned_actual"], ref.sensors["camera"]["T_planned_actual"])
    assert [f["encoders"] for f in got.frames_used] == [f["encoders"] for f in ref.frames_used]


def test_dh_run_does_not_import_yourdfpy():
    code = ("import sys, pipeline.run, pipeline.robot.urdf, pipeline.vision.points; "
            "sys.exit(1 if 'yourdfpy' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO).returncode == 0


# --------------------------------------------------------------------------- one robot interface
#: A URDF robot through the IK, the replanning and the sweeps against the same arm as DH rows: the
#: kinematics agree to ~1e-13 mm, the IK solutions (mm / rad) and the simulated tracking to this.
IFACE_TOL = 1e-7


def _zebra_urdf(tmp_path, limits: bool = True) -> URDFRobot:
    text = dh_to_urdf(kin.zebra_zero_like())
    if not limits:  # continuous joints: no limits, as the DH arm
        text = text.replace('type="revolute"', 'type="continuous"')
    return load_urdf_robot(write(tmp_path, text), "flange")


def test_urdf_robot_through_the_inverse_kinematics(tmp_path):
    from pipeline.defaults import DEFAULT_R_PLANNED_TOOL, default_grid

    r, dh = _zebra_urdf(tmp_path), kin.zebra_zero_like()
    assert r.reach_mm == pytest.approx(dh.reach_mm, abs=1e-9)
    for p in default_grid()[:6]:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = DEFAULT_R_PLANNED_TOOL, p
        a = kin.ik(r, T, q0=np.array([0.0, 1.2, -1.6, 3.0, -1.5, 0.0]))
        b = kin.ik(dh, T, q0=np.array([0.0, 1.2, -1.6, 3.0, -1.5, 0.0]))
        lim = r.joint_limits
        assert a.converged and np.all(a.q >= lim[:, 0]) and np.all(a.q <= lim[:, 1])  # the URDF's limits hold
        np.testing.assert_allclose(r.fk(a.q), T, atol=1e-6)
        if np.all(b.q >= lim[:, 0]) and np.all(b.q <= lim[:, 1]):  # the DH arm (no limits) found the same branch
            np.testing.assert_allclose(a.q, b.q, atol=IFACE_TOL)


def test_urdf_robot_replans_and_simulates_as_the_dh_one(tmp_path):
    from pipeline.defaults import DEFAULT_T_PLANNED_ACTUAL
    from pipeline.replanning.replan import simulate
    from pipeline.replanning.trajectory import check_reachable, default_circle, default_seed

    r, dh = _zebra_urdf(tmp_path, limits=False), kin.zebra_zero_like()
    np.testing.assert_array_equal(default_seed(r), default_seed(dh))  # recognised by its kinematics
    circle = default_circle()
    a = check_reachable(r, circle, DEFAULT_T_PLANNED_ACTUAL, dt=0.5)
    b = check_reachable(dh, circle, DEFAULT_T_PLANNED_ACTUAL, dt=0.5)
    np.testing.assert_allclose(a.q, b.q, atol=IFACE_TOL)
    sa = simulate(r, circle, "pose", DEFAULT_T_PLANNED_ACTUAL, t_end=0.5, precheck=False)
    sb = simulate(dh, circle, "pose", DEFAULT_T_PLANNED_ACTUAL, t_end=0.5, precheck=False)
    np.testing.assert_allclose(sa.q, sb.q, atol=IFACE_TOL)
    np.testing.assert_allclose(sa.error_mm, sb.error_mm, atol=IFACE_TOL)


def test_urdf_rig_runs_the_accuracy_sweeps_as_the_dh_one(tmp_path):
    from synth.accuracy import montecarlo as mc

    ru = mc.rig_from_dataset(urdf_copy_of_demo(tmp_path))
    rd = mc.rig_from_dataset(DEMO)
    assert isinstance(ru.robot, URDFRobot)
    np.testing.assert_allclose(ru.q_actual, rd.q_actual, atol=IFACE_TOL)
    sw = [mc.Sweep("pixel_std", (0.3,))]
    a = mc.run_sweeps(ru, sw, trials=30, seed=2).raw[(0, 0)]
    b = mc.run_sweeps(rd, sw, trials=30, seed=2).raw[(0, 0)]
    assert a["ok"].all() and b["ok"].all()
    np.testing.assert_allclose(a["e"], b["e"], atol=1e-6)
