"""``basecal replan``: replan a trajectory from an estimated base displacement and simulate it.

``basecal replan RESULT.json [--dataset DIR] [--trajectory circle|FILE.csv]
[--mode position|pose|velocity-space|none] [--out DIR]`` reads
``T_planned_actual`` from ``result.json`` (of ``basecal run``), replans the
trajectory (the paper's circle by default) for the arm at the actual base,
simulates the arm at its *true* actual base (``truth.json`` of the dataset
when present; without it the arm is simulated at the estimated base, and the
error is then only the tracking error against that base: the world error is
not measurable, and the summary says so) and writes into ``--out``:

* ``replanned_trajectory.csv``: ``t, q1..qn`` (rad) and the tool pose in the
  actual frame ``x, y, z`` (mm), ``qw, qx, qy, qz`` (the replanned joint
  trajectory and its forward kinematics);
* ``tracking.csv``: desired and executed tool positions in the world
  (planned) frame, the world error (mm, rad), the controller's own error and
  the calibration signal ``v_c`` (velocity-space mode);
* ``summary.json``: steady-state and peak world-frame error, settling time,
  the estimate, the truth used, Newton iterations, ...;
* ``path_world.png`` (the paper's Fig. 6) and ``vc_error.png`` (Fig. 5).

An unreachable trajectory or one through a singularity fails with a one-line
message naming the time and the reason (:class:`ReplanError`). The lead wires
:func:`add_replan_parser` into :mod:`synth.app.cli`; ``python -m
synth.app.replan_cmd`` runs the command on its own. matplotlib is imported
inside the plotting functions only.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cameras.transforms import R_to_quat, invert_T, log_se3, rotation_angle, vec6_from_T
from pipeline.defaults import default_grid
from pipeline.io.dataset import Dataset, DatasetError, load_dataset, load_truth
from pipeline.io.export import ResultError, load_result
from pipeline.replanning.replan import TrajectoryError, simulate, velocity_space_calibration, virtual_grid
from pipeline.replanning.trajectory import Trajectory, default_circle, load_trajectory_csv
from pipeline.robot import robot_from_dataset
from pipeline.robot.kinematics import DHRobot, fk_batch
from synth.app.common import (ProgressCallback, add_quiet_flag, dataset_root, input_path, number, output_path,
                              parse_position, progress_enabled, refuse_inside)

__all__ = [
    "ReplanError",
    "ReplanOutcome",
    "add_replan_parser",
    "cmd_replan",
    "load_result_transform",
    "dataset_of",
    "grid_from_dataset",
    "replan",
    "write_outputs",
    "plot_path_world",
    "plot_vc_error",
    "format_replan_summary",
]

MODES_CLI = ("position", "pose", "velocity-space", "none")


#: Bounds of ``--t-end``, ``--horizon`` and ``--intervals``: a 1 ms simulation runs about 1 s of
#: simulated time a second, 1000 intervals take some 20 s; beyond, a typing slip would hang the command.
MAX_T_END_S = 600.0
MAX_HORIZON_S = 600.0
MAX_INTERVALS = 1000

#: ``summary.json``'s ``truth.source`` without a ``truth.json``.
NO_TRUTH = "none (no truth.json): the arm simulated at the estimated base"


class ReplanError(RuntimeError):
    """A user-facing failure of ``basecal replan`` (one line: what and, for a trajectory, when)."""


@dataclass
class ReplanOutcome:
    """What :func:`replan` produced.

    Attributes
    ----------
    simulation : pipeline.replanning.replan.Simulation
    metrics : dict
        :meth:`pipeline.replanning.replan.Simulation.metrics`.
    summary : dict
        The content of ``summary.json``.
    files : dict
        Output name to path (filled by :func:`write_outputs`).
    """

    simulation: object
    metrics: dict
    summary: dict
    files: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- #
# Inputs
# --------------------------------------------------------------------------- #
def load_result_transform(path: str | os.PathLike, sensor: str | None = None) -> tuple[np.ndarray, dict]:
    """``T_planned_actual`` (and its entry) from a ``result.json``.

    Parameters
    ----------
    path : path-like
        ``result.json`` of ``basecal run`` (or its folder).
    sensor : {"fused", "encoders", "camera"}, optional
        Which estimate; default the file's top-level (best) one.

    Returns
    -------
    T_planned_actual : (4, 4) float
    entry : dict
        The JSON entry it came from (``covariance``, ``translation_covariance_mm2``, ...),
        plus ``"dataset"`` (the run's dataset path) and ``"source"``.

    Raises
    ------
    ReplanError
    """

    try:  # checks every estimate's transform and covariance, names the field
        res = load_result(path, sensor)
    except ResultError as exc:
        raise ReplanError(str(exc)) from None
    doc = res.doc
    entry = doc if sensor is None else doc["sensors"][sensor]
    info = dict(entry)
    info["dataset"] = doc.get("dataset")
    info["dataset_resolved"] = None if res.dataset is None else str(res.dataset)
    info["source"] = entry.get("source", sensor or doc.get("source"))
    info["file"] = str(res.path)
    info["warnings"] = list(res.warnings)
    return res.T_planned_actual, info


def dataset_of(info: dict, dataset: str | os.PathLike | None) -> Path:
    """The dataset a replan needs (its robot, grid and truth): ``dataset`` when given, else the one
    the result names (absolute, or relative to the result's folder); never a preset in its place.

    Raises
    ------
    ReplanError
        When neither is given or found.
    """
    if dataset is not None:
        if not str(dataset).strip():
            raise ReplanError("--dataset is empty; give the dataset folder the result was estimated from")
        return Path(dataset)
    if info.get("dataset_resolved"):
        return Path(info["dataset_resolved"])
    named = info.get("dataset")
    raise ReplanError(f"{info['file']}: field 'dataset': the dataset this result was estimated from "
                      + (f"({named!r}) cannot be found (absolute, or relative to the result's folder)" if named
                         else "is not named")
                      + "; pass --dataset DIR: the replanner takes its robot from it (there is no preset fallback)")


def grid_from_dataset(dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The measured calibration grid of a dataset: tool poses by forward kinematics of the joints.

    Parameters
    ----------
    dataset : path-like or pipeline.io.dataset.Dataset

    Returns
    -------
    p_planned : (N, 3) float, mm
    q_planned : (N, 4) float, ``[w, x, y, z]``
    p_actual : (N, 3) float, mm
    q_actual : (N, 4) float
        For the N grid points with joints in both sessions, by point.

    Raises
    ------
    ReplanError
        Fewer than 3 points with joints in both sessions.
    """

    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_images=False, on_bad_frame="drop")
    if ds.robot.dh is None:
        raise ReplanError("the dataset's robot has no DH table (robot.dh); the replanner needs one")
    robot = robot_from_dataset(ds)
    pairs = [(a, b) for a, b in ds.pairs() if a.joints is not None and b.joints is not None]
    if len(pairs) < 3:
        raise ReplanError(f"the dataset has {len(pairs)} grid point(s) with joints at both bases; "
                          "the velocity-space calibration needs at least 3")
    Tp = fk_batch(robot, np.array([a.joints for a, _ in pairs]))
    Ta = fk_batch(robot, np.array([b.joints for _, b in pairs]))
    return Tp[:, :3, 3], R_to_quat(Tp[:, :3, :3]), Ta[:, :3, 3], R_to_quat(Ta[:, :3, :3])


# --------------------------------------------------------------------------- #
# The job
# --------------------------------------------------------------------------- #
def replan(
    result: str | os.PathLike,
    *,
    dataset: str | os.PathLike | None = None,
    trajectory="circle",
    mode: str = "velocity-space",
    sensor: str | None = None,
    centre: np.ndarray | None = None,
    t_end: float | None = None,
    horizon: float = 5.0,
    n_intervals: int = 50,
    grid: str = "virtual",
    dt: float = 1e-3,
    progress=None,
) -> ReplanOutcome:
    """Replan a trajectory from ``result.json`` and simulate it at the true base.

    Parameters
    ----------
    result : path-like
        ``result.json``.
    dataset : path-like, optional
        The dataset: its robot, its grid (``grid="measured"``) and its
        ``truth.json`` (the true actual base). Default: the result's own
        ``dataset`` entry (absolute, or relative to the result's folder);
        refused when neither is found (no preset robot stands in).
    trajectory : str or pipeline.replanning.trajectory.Trajectory
        ``"circle"`` (the paper's, :func:`pipeline.replanning.trajectory.default_circle`),
        a CSV file (:func:`pipeline.replanning.trajectory.load_trajectory_csv`) or a
        trajectory object.
    mode : {"velocity-space", "pose", "position", "none"}
    sensor : str, optional
        Which estimate of the result (default its best).
    centre : (3,) float, mm, optional
        Circle centre.
    t_end : float, s, optional
        Length of the simulation (default the trajectory's).
    horizon : float, s
        Velocity-space horizon T.
    n_intervals : int
        Velocity-space intervals M.
    grid : {"virtual", "measured"}
        Velocity-space grid: generated from the estimate (the paper's
        section 6.2) or the dataset's measured one (encoders).
    dt : float, s
        Simulation step (at most 1 ms).
    progress : callable, optional
        ``progress(done, total)`` over the simulation's steps (a progress bar's update).

    Returns
    -------
    ReplanOutcome

    Raises
    ------
    ReplanError
        Bad inputs, or an unreachable / singular trajectory (with its time and reason).
    """

    t0 = time.perf_counter()
    if mode not in MODES_CLI:
        raise ReplanError(f"unknown mode {mode!r}; choose from {', '.join(MODES_CLI)}")
    T_est, info = load_result_transform(result, sensor)
    ds_path = dataset_of(info, dataset)
    try:
        ds = load_dataset(ds_path, check_images=False, on_bad_frame="drop")
        robot = robot_from_dataset(ds)  # the dataset's own robot: no preset stands in for it
    except DatasetError as exc:
        raise ReplanError(f"--dataset {ds_path}: {str(exc).splitlines()[0]}") from None
    robot_source = f"dataset {ds_path}"
    T_true, robot_true, truth_source = T_est, None, NO_TRUTH
    notes = []
    if ds_path is not None and (ds_path / "truth.json").is_file():
        tr = load_truth(ds_path)
        T_true = np.asarray(tr["T_planned_actual"], float)
        truth_source = str(ds_path / "truth.json")
        if isinstance(tr.get("robot_true"), dict) and tr["robot_true"].get("dh"):
            robot_true = DHRobot.from_manifest(tr["robot_true"])
        bias = tr.get("encoder_bias")
        if bias is not None and np.any(np.abs(np.asarray(bias, float)) > 0):
            notes.append("truth.json has a non-zero encoder bias; the simulation does not model it")
    if isinstance(trajectory, Trajectory):
        traj = trajectory
        traj_desc = {"kind": type(traj).__name__, "duration_s": traj.duration}
    elif trajectory == "circle":
        traj = default_circle(centre) if centre is not None else default_circle()
        traj_desc = {"kind": "circle", "centre_mm": traj.centre.tolist(), "radius_mm": traj.radius,
                     "omega_rad_s": traj.omega, "duration_s": traj.duration}
    else:
        try:
            traj = load_trajectory_csv(trajectory, robot)
        except TrajectoryError as exc:
            raise ReplanError(str(exc)) from None
        traj_desc = {"kind": type(traj).__name__, "file": str(trajectory), "duration_s": traj.duration}
    calibration = None
    if mode == "velocity-space":
        if grid == "measured":
            if ds is None:
                raise ReplanError("--grid measured needs --dataset (the grid's joint angles)")
            p0, q0, pd, qd = grid_from_dataset(ds)
        elif grid == "virtual":
            if ds is not None and ds.grid is not None and len(ds.grid) >= 3:
                pts = np.asarray(ds.grid, float)
            else:

                pts = default_grid(18)
            p0, q0, pd, qd = virtual_grid(T_est, pts)
        else:
            raise ReplanError(f"unknown grid {grid!r}; choose virtual or measured")
        calibration = velocity_space_calibration(p0, q0, pd, qd, horizon=horizon, n_intervals=n_intervals)
    try:
        sim = simulate(robot, traj, mode, T_est, T_planned_actual_true=T_true, calibration=calibration,
                       t_end=t_end, dt=dt, robot_true=robot_true, progress=progress)
    except TrajectoryError as exc:
        raise ReplanError(str(exc)) from None
    except ValueError as exc:
        raise ReplanError(str(exc)) from None
    metrics = sim.metrics()
    # the error without replanning: the planned program played at the true base
    p_bd = sim.desired.p
    no_rep = np.linalg.norm(p_bd @ T_true[:3, :3].T + T_true[:3, 3] - p_bd, axis=1)
    T_used = sim.T_planned_actual_est
    est_err = None
    if truth_source.endswith("truth.json"):
        d = log_se3(T_used @ invert_T(T_true))
        est_err = {
            "translation_error_mm": float(np.linalg.norm(T_used[:3, 3] - T_true[:3, 3])),
            "rotation_error_rad": float(rotation_angle(T_used[:3, :3] @ T_true[:3, :3].T)),
            "xi_error": d.tolist(),
        }
    summary = {
        "format": "basecal-replan",
        "version": 1,
        "mode": mode,
        "result": info["file"],
        "estimate": {
            "source": info.get("source"),
            "T_planned_actual": T_est.tolist(),
            "pose_vec6": vec6_from_T(T_est).tolist(),
        },
        "T_planned_actual_used": T_used.tolist(),
        "truth": {"source": truth_source, "known": truth_source != NO_TRUTH, "T_planned_actual": T_true.tolist()},
        "estimate_error": est_err,
        "robot": robot_source,
        "trajectory": traj_desc,
        "simulation": {"dt_s": sim.dt, "integrator": "rk4", "t_end_s": float(sim.t[-1]), "Kp": sim.Kp, "Ko": sim.Ko,
                       "world_frame": "planned"},
        "metrics": metrics,
        "no_replanning": {"peak_error_mm": float(no_rep.max()), "mean_error_mm": float(no_rep.mean())},
        "notes": list(sim.notes) + notes,
    }
    if calibration is not None:
        nr = calibration.newton
        summary["velocity_space"] = {
            "grid": grid,
            "n_points": int(len(calibration.problem.x0) // 7),
            "horizon_s": calibration.horizon_s,
            "n_intervals": calibration.problem.M,
            "newton_iterations": int(nr.iterations),
            "newton_converged": bool(nr.converged),
            "newton_reason": nr.reason,
            "newton_error_norms": nr.error_norms.tolist(),
            "gammas": nr.gammas.tolist(),
            "T_c_final": calibration.T_planned_actual.tolist(),
        }
    summary["timing_s"] = time.perf_counter() - t0
    return ReplanOutcome(sim, metrics, summary)


# --------------------------------------------------------------------------- #
# Outputs
# --------------------------------------------------------------------------- #
def _decimate(t: np.ndarray, sample_dt: float) -> np.ndarray:
    if sample_dt <= 0:
        return np.arange(len(t))
    step = max(1, int(round(sample_dt / (t[1] - t[0])))) if len(t) > 1 else 1
    idx = np.arange(0, len(t), step)
    if idx[-1] != len(t) - 1:
        idx = np.append(idx, len(t) - 1)
    return idx


def write_outputs(outcome: ReplanOutcome, out_dir: str | os.PathLike, *, sample_dt: float = 0.01,
                  plots: bool = True) -> dict:
    """Write the CSVs, ``summary.json`` and the plots of a :class:`ReplanOutcome`.

    Parameters
    ----------
    outcome : ReplanOutcome
    out_dir : path-like
    sample_dt : float, s
        Row spacing of the CSVs (0: every simulation step).
    plots : bool

    Returns
    -------
    dict
        Output name to path (also stored in ``outcome.files`` and the summary).
    """

    sim = outcome.simulation
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    idx = _decimate(sim.t, sample_dt)
    files = {}
    n = sim.q.shape[1]
    path = out / "replanned_trajectory.csv"
    qa = R_to_quat(sim.T_actual_tool[idx, :3, :3])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s"] + [f"q{j + 1}_rad" for j in range(n)] + ["x_actual_mm", "y_actual_mm", "z_actual_mm",
                                                                    "qw_actual", "qx_actual", "qy_actual", "qz_actual"])
        for r, k in enumerate(idx):
            w.writerow([f"{sim.t[k]:.6f}"] + [f"{x:.12g}" for x in sim.q[k]]
                       + [f"{x:.9f}" for x in sim.T_actual_tool[k, :3, 3]] + [f"{x:.12g}" for x in qa[r]])
    files["replanned_trajectory"] = str(path)
    path = out / "tracking.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "x_desired_mm", "y_desired_mm", "z_desired_mm", "x_executed_mm", "y_executed_mm",
                    "z_executed_mm", "error_mm", "orientation_error_rad", "controller_error_mm",
                    "vc_x_mm_s", "vc_y_mm_s", "vc_z_mm_s", "wc_x_rad_s", "wc_y_rad_s", "wc_z_rad_s"])
        for k in idx:
            w.writerow([f"{sim.t[k]:.6f}"] + [f"{x:.9f}" for x in sim.desired.p[k]]
                       + [f"{x:.9f}" for x in sim.T_planned_tool[k, :3, 3]]
                       + [f"{sim.error_mm[k]:.6e}", f"{sim.orientation_error_rad[k]:.6e}",
                          f"{sim.controller_error_mm[k]:.6e}"] + [f"{x:.9g}" for x in sim.calibration_signal[k]])
    files["tracking"] = str(path)
    if plots:
        what = error_name(outcome.summary)
        files["path_world_png"] = str(plot_path_world(sim, out / "path_world.png", error=what))
        files["vc_error_png"] = str(plot_vc_error(sim, out / "vc_error.png", error=what))
    outcome.files.update(files)
    outcome.summary["files"] = dict(outcome.files) | {"summary": str(out / "summary.json")}
    tmp = out / ".summary.json.tmp"
    tmp.write_text(json.dumps(outcome.summary, indent=1) + "\n")
    os.replace(tmp, out / "summary.json")
    files["summary"] = str(out / "summary.json")
    outcome.files["summary"] = files["summary"]
    return files


def plot_path_world(sim, path: str | os.PathLike, title: str | None = None, error: str = "world error") -> Path:
    """The paper's Fig. 6: planned vs executed tool path in the world (planned) frame.

    Two panels, the xz-plane (the circle's) and the xy-plane; the planned
    path dash-dotted, the executed one solid, the path without replanning
    (the planned program at the true base) dotted.

    Parameters
    ----------
    sim : pipeline.replanning.replan.Simulation
    path : path-like
        PNG file.
    title : str, optional
    error : str
        What the error is called (:func:`error_name`).

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pd = sim.desired.p
    pe = sim.T_planned_tool[:, :3, 3]
    T = sim.T_planned_actual_true
    pn = pd @ T[:3, :3].T + T[:3, 3]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    for ax, (i, j, lab) in zip(axes, ((0, 2, "x-z plane"), (0, 1, "x-y plane"))):
        ax.plot(pn[:, i], pn[:, j], ":", color="0.6", lw=1.2, label="without replanning")
        ax.plot(pd[:, i], pd[:, j], "-.", color="k", lw=1.6, label="planned $p_{bd}(t)$")
        ax.plot(pe[:, i], pe[:, j], "-", color="C3", lw=1.1, label="executed (world)")
        ax.plot(pe[0, i], pe[0, j], "o", color="C3", ms=4)
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
        ax.set_title(lab)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    m = sim.metrics()
    ts = m["settling_time_s"]
    settle = f"{ts:.2f} s" if ts is not None else "never"
    fig.suptitle(title or f"{sim.mode}: steady-state {error} {m['steady_state_error_mm']:.3g} mm, settling {settle}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_vc_error(sim, path: str | os.PathLike, title: str | None = None, error: str = "world error") -> Path:
    """The paper's Fig. 5: the calibration signal ``v_c(t)`` and the world error over time.

    Panels: (a) linear part ``v_c`` (mm/s) and (b) angular part ``omega_c``
    (rad/s) over the horizon plus 1 s (velocity-space mode only), (c) the
    world position error (mm) and (d) the same on a log scale.

    Parameters
    ----------
    sim : pipeline.replanning.replan.Simulation
    path : path-like
    title : str, optional
    error : str
        What the error is called (:func:`error_name`).

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_vc = sim.calibration is not None
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.4))
    ax = axes.ravel()
    if has_vc:
        tv = sim.t <= sim.calibration.horizon_s + 1.0
        for c, lab in enumerate(("x", "y", "z")):
            ax[0].plot(sim.t[tv], sim.calibration_signal[tv, c], label=f"$v_{{c,{lab}}}$")
            ax[1].plot(sim.t[tv], sim.calibration_signal[tv, 3 + c], label=rf"$\omega_{{c,{lab}}}$")
        ax[0].set_ylabel("mm/s")
        ax[1].set_ylabel("rad/s")
        ax[0].set_title("(a) calibration signal, linear part")
        ax[1].set_title("(b) calibration signal, angular part")
        for a in ax[:2]:
            a.legend(fontsize=8)
            a.set_xlabel("t (s)")
            a.grid(alpha=0.3)
    else:
        for a in ax[:2]:
            a.text(0.5, 0.5, f"no calibration signal\n(mode {sim.mode})", ha="center", va="center",
                   transform=a.transAxes)
            a.set_axis_off()
    ax[2].plot(sim.t, sim.error_mm, color="C3")
    ax[2].set_title(f"(c) {error}, position")
    ax[2].set_ylabel("mm")
    ax[3].semilogy(sim.t, np.maximum(sim.error_mm, 1e-12), color="C3", label="position (mm)")
    ax[3].semilogy(sim.t, np.maximum(sim.orientation_error_rad, 1e-15), color="C0", lw=0.8, label="orientation (rad)")
    ax[3].set_title(f"(d) {error}, log scale")
    ax[3].legend(fontsize=8)
    for a in ax[2:]:
        a.set_xlabel("t (s)")
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def error_name(summary: dict) -> str:
    """What the simulation's error measures: the world error with a known true base (``truth.json``),
    else only the tracking of the arm simulated at the estimated base."""
    return "world error" if summary["truth"].get("known", True) else "tracking error against the estimated base"


def format_replan_summary(outcome: ReplanOutcome) -> str:
    """A few lines for the terminal (what ``basecal replan`` prints)."""
    s = outcome.summary
    m = outcome.metrics
    st = m["settling_time_s"]
    known = s["truth"].get("known", True)
    lines = [
        f"replan ({s['mode']}) of {s['trajectory']['kind']} over {s['simulation']['t_end_s']:.2f} s "
        f"at dt = {s['simulation']['dt_s'] * 1e3:g} ms; truth: {s['truth']['source']}",
        f"{error_name(s)}: steady state {m['steady_state_error_mm']:.4g} mm (from t = {m['steady_state_from_s']:.2f} s), "
        f"peak {m['peak_error_mm']:.4g} mm, settling (< {m['settling_band_mm']:g} mm) "
        + (f"{st:.3f} s" if st is not None else "never"),
    ]
    if not known:
        lines.append("world error: not measurable without truth.json (the true base is unknown; the arm was "
                     "simulated at the estimated base)")
    lines.append(f"without replanning: peak {s['no_replanning']['peak_error_mm']:.4g} mm"
                 + ("" if known else " (the estimated displacement's effect on the tool)"))
    if s.get("estimate_error"):
        lines.append(f"estimate error: {s['estimate_error']['translation_error_mm']:.4g} mm, "
                     f"{s['estimate_error']['rotation_error_rad']:.3g} rad")
    if "velocity_space" in s:
        v = s["velocity_space"]
        lines.append(f"velocity-space calibration: {v['n_points']} grid points ({v['grid']}), "
                     f"T = {v['horizon_s']:g} s, "
                     f"M = {v['n_intervals']}, {v['newton_iterations']} Newton iterations "
                     f"(error {v['newton_error_norms'][0]:.3g} -> {v['newton_error_norms'][-1]:.3g})")
    for n in s.get("notes", []):
        lines.append(f"note: {n}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- #
# argparse
# --------------------------------------------------------------------------- #
def add_replan_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``replan`` sub-command to an ``argparse`` sub-parsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``parser.add_subparsers()``.

    Returns
    -------
    argparse.ArgumentParser
        The ``replan`` parser (its ``func`` default is :func:`cmd_replan`).
    """
    r = subparsers.add_parser(
        "replan",
        help="replan a trajectory for the actual base from result.json and simulate it",
        description="Replan the planned trajectory (default the paper's circle) for the arm at the actual base, "
                    "simulate it at the true base and write CSVs, summary.json and plots.",
    )
    r.add_argument("result", help="result.json of `basecal run` (or its folder)")
    r.add_argument("--dataset", help="dataset folder: robot, grid and truth.json (default: the result's dataset)")
    r.add_argument("--trajectory", default="circle", help="'circle' (the paper's, default) or a CSV file: "
                   "t,x,y,z[,qw,qx,qy,qz] in the planned frame, or t,q1..qn planned at the planned base")
    r.add_argument("--mode", choices=MODES_CLI, default="velocity-space",
                   help="velocity-space (eqs 33-37, 44; default), pose (eqs 38-42), position (eqs 20-23), "
                        "none (no replanning)")
    r.add_argument("--out", default=None, help="output folder (default out/replan)")
    r.add_argument("--sensor", choices=("fused", "encoders", "camera"), help="which estimate of result.json")
    r.add_argument("--centre", help="circle centre x,y,z in mm (planned frame)")
    r.add_argument("--t-end", type=number(above=0, maximum=MAX_T_END_S, unit="s"),
                   help=f"simulated time, s (default the trajectory's duration; at most {MAX_T_END_S:g})")
    r.add_argument("--horizon", type=number(above=0, maximum=MAX_HORIZON_S, unit="s"), default=5.0,
                   help=f"velocity-space horizon T, s (default 5; at most {MAX_HORIZON_S:g})")
    r.add_argument("--intervals", type=number(int, minimum=1, maximum=MAX_INTERVALS), default=50,
                   help=f"velocity-space intervals M (default 50; at most {MAX_INTERVALS})")
    r.add_argument("--grid", choices=("virtual", "measured"), default="virtual",
                   help="velocity-space grid: generated from the estimate (default, the paper's section 6.2) "
                        "or measured (the dataset's joints)")
    r.add_argument("--dt", type=number(above=0, maximum=1e-3, unit="s"), default=1e-3, help="simulation step, s (at most 0.001)")
    r.add_argument("--sample-dt", type=number(minimum=0, unit="s"), default=0.01, help="CSV row spacing, s (0: every step)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_quiet_flag(r)
    r.set_defaults(func=cmd_replan)
    return r


def cmd_replan(args) -> int:
    """Handler of ``basecal replan`` (``args`` from :func:`add_replan_parser`).

    Returns
    -------
    int
        0.

    Raises
    ------
    ReplanError
        One-line reason (``synth.app.cli.main`` prints it as ``basecal: error: ...``).
    """
    centre = parse_position(args.centre, "--centre") if args.centre else None
    if args.trajectory != "circle" and centre is not None:
        raise ReplanError("--centre applies to --trajectory circle only")
    out = output_path(args.out, "--out", Path("out") / "replan")
    T_est, info = load_result_transform(input_path(args.result, "RESULT"), args.sensor)
    ds_path = dataset_of(info, args.dataset)
    refuse_inside(out, dataset_root(ds_path))  # the input dataset is never written to
    show = progress_enabled(args.quiet)
    with ProgressCallback("simulating", show, "step") as bar:
        outcome = replan(
            args.result,
            dataset=args.dataset,
            trajectory=args.trajectory,
            mode=args.mode,
            sensor=args.sensor,
            centre=centre,
            t_end=args.t_end,
            horizon=args.horizon,
            n_intervals=args.intervals,
            grid=args.grid,
            dt=args.dt,
            progress=bar if show else None,
        )
    files = write_outputs(outcome, out, sample_dt=args.sample_dt, plots=not args.no_plots)
    if not args.quiet:
        print(format_replan_summary(outcome))
        print(f"outputs written to {out}: " + ", ".join(Path(p).name for p in files.values()))
    return 0
