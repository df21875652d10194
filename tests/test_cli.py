"""The ``basecal`` command line: ``run`` end to end, ``demo``, and ``generate``'s refusals.

Each command runs as a subprocess (``python -m synth.app.cli``) on a copy of
the embedded demo dataset in ``tmp_path``. Success: exit status 0 and a
``result.json`` in ``--out``. Failure: non-zero exit status, exactly one line
on stderr starting with ``basecal: error:`` and no traceback.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cameras.transforms import invert_T, log_se3, rotation_angle, vec6_from_T
from pipeline.io.dataset import load_truth

from cli_helpers import TerminalStream

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "datasets" / "demo"

#: Frames and grid points of the demo dataset.
N_POINTS = 18
N_FRAMES = 2 * N_POINTS
#: Seconds one CLI call may take before the test fails instead of hanging.
CLI_TIMEOUT_S = 120
#: An estimate's error in its own reported sigmas (per component of xi and of the translation).
MAX_ERROR_SIGMA = 5.0
#: Absolute accuracy against truth.json: fused and encoders ...
FUSED_MAX_TRANSLATION_ERROR_MM = 0.3
FUSED_MAX_ROTATION_ERROR_DEG = 0.05
#: ... and camera only.
CAMERA_MAX_TRANSLATION_ERROR_MM = 3.0
CAMERA_MAX_ROTATION_ERROR_DEG = 0.5
#: Numerical tolerances on result.json's own consistency.
RIGID_ATOL = 1e-9
QUATERNION_NORM_ATOL = 1e-9
COVARIANCE_SYMMETRY_RTOL = 1e-9

MAX_ERRORS = {
    "camera": (CAMERA_MAX_TRANSLATION_ERROR_MM, CAMERA_MAX_ROTATION_ERROR_DEG),
    "encoders": (FUSED_MAX_TRANSLATION_ERROR_MM, FUSED_MAX_ROTATION_ERROR_DEG),
    "fused": (FUSED_MAX_TRANSLATION_ERROR_MM, FUSED_MAX_ROTATION_ERROR_DEG),
}
POSE_KEYS = ("T_planned_actual", "translation_mm", "euler_zyx_rad", "quaternion_wxyz", "covariance", "std")


# --------------------------------------------------------------------------- helpers


def basecal(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    env.pop("BASECAL_DEBUG", None)
    return subprocess.run(
        [sys.executable, "-m", "synth.app.cli", *map(str, args)],
        cwd=cwd or REPO, env=env, capture_output=True, text=True, timeout=CLI_TIMEOUT_S,
    )


def assert_clean_failure(p: subprocess.CompletedProcess, *needles: str) -> str:
    """Non-zero exit, one stderr line ``basecal: error: ...`` holding every needle; returns it."""
    assert p.returncode != 0, p.stdout
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("basecal: error: "), lines[0]
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def assert_ok(p: subprocess.CompletedProcess) -> None:
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr, p.stderr


def tree_hash(root: Path) -> dict[str, str]:
    return {
        q.relative_to(root).as_posix(): hashlib.sha256(q.read_bytes()).hexdigest()
        for q in sorted(root.rglob("*"))
        if q.is_file()
    }


def keep_points(d: Path, points) -> None:
    m = json.loads((d / "dataset.json").read_text())
    m["frames"] = [f for f in m["frames"] if f["point"] in set(points)]
    (d / "dataset.json").write_text(json.dumps(m, indent=1))


@pytest.fixture(scope="module", autouse=True)
def _demo_untouched():
    before = tree_hash(DEMO)
    yield
    assert tree_hash(DEMO) == before, "datasets/demo was modified by the tests"


@pytest.fixture(scope="module")
def truth() -> np.ndarray:
    return np.asarray(load_truth(DEMO)["T_planned_actual"], float)


@pytest.fixture
def ds(tmp_path) -> Path:
    return Path(shutil.copytree(DEMO, tmp_path / "ds"))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """``basecal run`` on a demo copy with all sensors: (process, result.json, out dir, hashes before/after)."""
    root = tmp_path_factory.mktemp("full")
    d = Path(shutil.copytree(DEMO, root / "ds"))
    before = tree_hash(d)
    out = root / "out"
    p = basecal("run", d, "--out", out)
    return {"proc": p, "out": out, "before": before, "after": tree_hash(d), "dataset": d}


# --------------------------------------------------------------------------- basecal run: the happy path


def test_run_writes_result_json(full_run):
    p, out = full_run["proc"], full_run["out"]
    assert_ok(p)
    assert p.stderr.strip() == ""
    assert "fused" in p.stdout and "result written to" in p.stdout
    res = json.loads((out / "result.json").read_text())
    assert res["format"] == "basecal-result" and res["version"] == 1
    assert res["source"] == "fused"
    for key in (*POSE_KEYS, "sensors", "frames", "online", "covariance_parameterisation"):
        assert key in res, key

    T = np.asarray(res["T_planned_actual"], float)
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1], atol=0)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=RIGID_ATOL)
    assert np.linalg.det(T[:3, :3]) > 0
    np.testing.assert_allclose(res["translation_mm"], T[:3, 3], atol=0)
    np.testing.assert_allclose(res["euler_zyx_rad"], vec6_from_T(T)[3:], atol=RIGID_ATOL)
    q = np.asarray(res["quaternion_wxyz"], float)
    assert q.shape == (4,) and abs(np.linalg.norm(q) - 1.0) < QUATERNION_NORM_ATOL and q[0] >= 0

    C = np.asarray(res["covariance"], float)
    assert C.shape == (6, 6)
    np.testing.assert_allclose(C, C.T, rtol=COVARIANCE_SYMMETRY_RTOL, atol=0)
    np.linalg.cholesky(C)  # positive definite
    np.testing.assert_allclose(res["std"], np.sqrt(np.diag(C)), rtol=1e-12)

    assert set(res["sensors"]) == {"camera", "encoders", "fused"}
    for name, e in res["sensors"].items():
        for key in POSE_KEYS:
            assert key in e, (name, key)
    assert res["sensors"]["fused"]["T_planned_actual"] == res["T_planned_actual"]

    assert len(res["frames"]["used"]) == N_FRAMES and res["frames"]["rejected"] == []
    # one online entry per fused update: every pair of each sensor, in arrival order
    online = res["online"]
    assert len(online) == res["sensors"]["fused"]["n_updates"] == 2 * N_POINTS
    assert sum(o["sensor"] == "camera" for o in online) == res["sensors"]["camera"]["n_pairs"] == N_POINTS
    assert sum(o["sensor"] == "encoders" for o in online) == res["sensors"]["encoders"]["n_pairs"] == N_POINTS
    # the filter ends at its frozen-weight fixed point, the fused estimate is the exact ML of the same
    # measurements (S(R) in the cost): apart by the dS/dR term, ~1e-4 of the fused one-sigma here
    assert online[-1]["translation_mm"] == pytest.approx(res["translation_mm"], abs=1e-3 * min(res["std"][:3]))


def test_run_estimates_match_truth(full_run, truth):
    assert_ok(full_run["proc"])
    res = json.loads((full_run["out"] / "result.json").read_text())
    for name, e in res["sensors"].items():
        T = np.asarray(e["T_planned_actual"], float)
        # xi with T_true = exp_se3(xi) @ T_hat: the error in the covariance's own parameterisation
        xi = log_se3(truth @ invert_T(T))
        std = np.asarray(e["std"], float)
        assert np.all(np.abs(xi) < MAX_ERROR_SIGMA * std), (name, (xi / std).round(2))
        dt = truth[:3, 3] - T[:3, 3]
        std_t = np.sqrt(np.diag(np.asarray(e["translation_covariance_mm2"], float)))
        assert np.all(np.abs(dt) < MAX_ERROR_SIGMA * std_t), (name, (dt / std_t).round(2))
        max_t, max_r = MAX_ERRORS[name]
        dr = np.degrees(rotation_angle(T[:3, :3] @ truth[:3, :3].T))
        assert np.linalg.norm(dt) < max_t and dr < max_r, (name, np.linalg.norm(dt), dr)


def test_run_leaves_input_unchanged(full_run):
    assert_ok(full_run["proc"])
    assert full_run["after"] == full_run["before"]


def test_run_result_written_atomically(full_run):
    assert_ok(full_run["proc"])
    assert sorted(os.listdir(full_run["out"])) == ["result.json"]  # no temporary file left


def test_run_sensors_camera_only(ds, tmp_path, truth):
    out = tmp_path / "out"
    p = basecal("run", ds, "--out", out, "--sensors", "camera")
    assert_ok(p)
    res = json.loads((out / "result.json").read_text())
    assert set(res["sensors"]) == {"camera"}
    assert res["source"] == "camera" and res["online"] == []
    dt = np.linalg.norm(np.asarray(res["translation_mm"]) - truth[:3, 3])
    assert dt < CAMERA_MAX_TRANSLATION_ERROR_MM
    assert "encoders" not in p.stdout and "fused" not in p.stdout


def test_run_depth_area_law(ds, tmp_path, truth):
    out = tmp_path / "out"
    p = basecal("run", ds, "--out", out, "--depth", "area-law")
    assert_ok(p)
    res = json.loads((out / "result.json").read_text())
    assert res["depth_model"] == "area-law" and set(res["sensors"]) == {"camera", "encoders", "fused"}
    T = np.asarray(res["sensors"]["camera"]["T_planned_actual"], float)
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < CAMERA_MAX_TRANSLATION_ERROR_MM
    assert np.degrees(rotation_angle(T[:3, :3] @ truth[:3, :3].T)) < CAMERA_MAX_ROTATION_ERROR_DEG


def test_run_with_rejected_frame_reports_it(ds, tmp_path, truth):
    (ds / "planned" / "003.png").write_bytes(b"")
    out = tmp_path / "out"
    p = basecal("run", ds, "--out", out)
    assert_ok(p)
    assert p.stderr.strip() == ""  # reported in the summary, not as Python warnings
    assert "of frame 3 " in p.stdout and "empty file" in p.stdout
    res = json.loads((out / "result.json").read_text())
    assert [r["frame"] for r in res["frames"]["rejected"]] == [3]
    assert "planned/003.png" in res["frames"]["rejected"][0]["reason"]
    assert res["frames"]["rejected"][0]["sensor"] == "camera"  # the joints of frame 3 still count
    assert len(res["frames"]["used"]) == N_FRAMES
    assert sum(f["camera"] for f in res["frames"]["used"]) == N_FRAMES - 1
    assert np.linalg.norm(np.asarray(res["translation_mm"]) - truth[:3, 3]) < FUSED_MAX_TRANSLATION_ERROR_MM


# --------------------------------------------------------------------------- basecal run: clean failures


def test_run_fewer_than_three_pairs_fails_cleanly(ds, tmp_path):
    keep_points(ds, [0, 4])
    p = basecal("run", ds, "--out", tmp_path / "out")
    assert_clean_failure(p, "at least 3")
    assert not (tmp_path / "out" / "result.json").exists()


def test_run_failure_after_dropped_frames_is_one_line(ds, tmp_path):
    keep_points(ds, [0, 4, 8])
    (ds / "planned" / "004.png").write_bytes(b"")  # dropped: the loader's warning must not reach stderr
    p = basecal("run", ds, "--out", tmp_path / "out")
    assert_clean_failure(p, "at least 3", "1 frame(s) rejected")


def test_run_collinear_grid_fails_cleanly(ds, tmp_path):
    grid = np.asarray(json.loads((ds / "dataset.json").read_text())["grid"], float)
    keep_points(ds, [k for k, q in enumerate(grid) if q[1] == -80.0 and q[2] == 100.0])
    p = basecal("run", ds, "--out", tmp_path / "out")
    assert_clean_failure(p, "collinear")


def test_run_unknown_session_fails_cleanly(ds, tmp_path):
    m = json.loads((ds / "dataset.json").read_text())
    m["frames"][7]["session"] = "elsewhere"
    (ds / "dataset.json").write_text(json.dumps(m))
    p = basecal("run", ds, "--out", tmp_path / "out")
    assert_clean_failure(p, "dataset.json", "frames[7]", "session", "'elsewhere'")


def test_run_missing_dataset_fails_cleanly(tmp_path):
    p = basecal("run", tmp_path / "nowhere", "--out", tmp_path / "out")
    assert_clean_failure(p, "nowhere")


def test_run_out_inside_dataset_refused(ds):
    before = tree_hash(ds)
    p = basecal("run", ds, "--out", ds / "results")
    assert_clean_failure(p, "inside the input dataset")
    assert tree_hash(ds) == before and not (ds / "results").exists()


def test_run_bad_sensor_fails_cleanly(ds, tmp_path):
    p = basecal("run", ds, "--out", tmp_path / "out", "--sensors", "camera,lidar")
    assert_clean_failure(p, "unknown sensor", "lidar")


# --------------------------------------------------------------------------- demo and generate


def test_demo(tmp_path):
    out = tmp_path / "demo"
    p = basecal("demo", "--out", out)
    assert_ok(p)
    assert "fused" in p.stdout and "truth:" in p.stdout and "translation error mm" in p.stdout
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("fused")]
    assert len(rows) >= 2  # the summary row and the accuracy row
    assert sorted(os.listdir(out)) == ["replan", "result.json"]
    assert json.loads((out / "result.json").read_text())["source"] == "fused"
    # the main job ends with the replanned circle and its tracking error
    assert "replan (velocity-space) of circle" in p.stdout and "steady state" in p.stdout
    summary = json.loads((out / "replan" / "summary.json").read_text())
    assert summary["metrics"]["steady_state_error_mm"] < 0.3
    assert {"path_world.png", "vc_error.png", "tracking.csv", "replanned_trajectory.csv"} <= set(os.listdir(out / "replan"))


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--points", "2"], ["--points", ">= 3"]),
        (["--effect", "unknown_effect"], ["--effect", "unknown_effect"]),
        (["--effect", "blur:nonsense=1"], ["--effect", "nonsense"]),
        (["--displacement", "1,2,3"], ["--displacement", "6"]),
        (["--radius", "-1"], ["radius"]),
    ],
)
def test_generate_bad_options_fail_in_one_line(tmp_path, args, needles):
    out = tmp_path / "gen"
    p = basecal("generate", out, *args)
    assert_clean_failure(p, *needles)
    assert not out.exists()


def test_generate_refuses_existing_folder(ds):
    before = tree_hash(ds)
    p = basecal("generate", ds)
    assert_clean_failure(p, "exists", "--overwrite")
    assert tree_hash(ds) == before


def test_run_given_the_manifest_path_still_refuses_out_inside(ds):
    p = basecal("run", ds / "dataset.json", "--out", ds / "res")
    assert_clean_failure(p, "inside the input dataset")
    assert not (ds / "res").exists()


def test_demo_out_inside_the_embedded_dataset_refused():
    demo = Path(__file__).resolve().parent.parent / "datasets" / "demo"
    p = basecal("demo", "--out", demo / "x")
    assert_clean_failure(p, "inside the input dataset")
    assert not (demo / "x").exists()


@pytest.mark.parametrize("argv", [["run", "{ds}", "--out", "{out}", "--json"], ["validate", "{ds}", "--json"],
                                  ["validate", "{ds}"]], ids=["run --json", "validate --json", "validate"])
def test_stdout_closed_by_its_reader_exits_quietly(ds, tmp_path, argv):
    """``basecal run DS --json | head -c 5``: the reader closes the pipe before basecal writes; exit 141
    (128 + SIGPIPE, as a shell reports it), nothing on stderr, no traceback."""
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    env.pop("BASECAL_DEBUG", None)
    args = [a.format(ds=ds, out=tmp_path / "out") for a in argv]
    p = subprocess.Popen([sys.executable, "-m", "synth.app.cli", *args], cwd=REPO, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()  # the reader goes away first
    err = p.stderr.read()
    rc = p.wait(timeout=CLI_TIMEOUT_S)
    assert rc == 141, (rc, err)
    assert err == "", err


@pytest.mark.parametrize("flags,bar", [([], True), (["--quiet"], False), (["--json"], False)],
                         ids=["terminal", "--quiet", "--json"])
def test_run_progress_bar_on_a_terminal_only_and_not_quiet(ds, tmp_path, flags, bar):
    """``basecal run``: a bar over the images' extraction on a terminal's stderr; none under --quiet or --json
    (and none when stderr is not a terminal: every other test of this file)."""
    from synth.app.cli import main

    out, err = io.StringIO(), TerminalStream()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["run", str(ds), "--out", str(tmp_path / "out"), *flags])
    assert rc == 0, err.getvalue()
    assert ("measuring targets" in err.getvalue() and f"/{N_FRAMES} " in err.getvalue()) if bar \
        else err.getvalue() == "", err.getvalue()
    if "--json" in flags:
        assert json.loads(out.getvalue())["ok"] is True
