"""Monte-Carlo accuracy sweeps of the base-displacement estimators.

A sweep varies one figure of a *rig* (camera, robot, grid, displacement and
noise; :mod:`synth.accuracy.rig`, whose names are re-exported here) over levels and, at every level, runs many trials of the whole
measurement chain, each estimator on the same draws (the measurement level's draws are
:mod:`synth.accuracy.draws`, the estimators' rows :mod:`synth.accuracy.rows`; their names are
re-exported here too). Two levels of realism:

``measurement``
    Noise is drawn directly on what the sensors report, from the rig's exact
    geometry: each blob's centroid ``(u, v)`` (``N(0, pixel_std)`` px) and
    area (``N(0, area_std_rel * A)`` px², the depth-from-area noise) around the
    exact silhouette of :mod:`cameras.silhouette`, and each encoder reading
    (``N(0, joint_std)`` rad) around the true joints. Points and covariances
    follow as in :mod:`pipeline.vision.points`; everything is vectorised over the
    trials (10,000 trials, all six estimators: about 4 s on one core here).
``image``
    Every trial renders both sessions' images with :func:`synth.generate.generate`
    (pyrender) and runs ``basecal run``'s own stages on them (the manifest
    validated, :func:`pipeline.vision.targets.extract_targets` on the in-memory
    images, :func:`pipeline.vision.points.measure_camera_points`,
    :func:`pipeline.robot.encoders.measure_encoder_points`,
    :func:`pipeline.estimation.pairs.pair_points`), then the library
    estimators. About 2.2 s a trial here (36 frames), so a few hundred trials
    a level; the difference from the measurement level is what the images and
    the extraction add.

The estimators are the registered ones (:data:`pipeline.estimation.estimators.ESTIMATORS`):
each contributes its rows (:attr:`~pipeline.estimation.estimators.Estimator.sweep`:
which data it runs on), collected by :func:`sweep_rows` in registration order;
an estimator registered later (one class) appears in the sweeps too. The six
rows of the built-in ones (:data:`ESTIMATORS` lists the current rows), as
``basecal run`` reports them:

``camera``, ``encoders``
    ``"weighted"``, :func:`pipeline.estimation.estimators.estimate_weighted` (the
    exact robust ML, library defaults) on one sensor's pairs.
``fused``
    ``"fused"`` (:class:`pipeline.estimation.ml.FusedML`): what ``basecal run``
    reports as the fused estimate, by the same code: both sensors' robust
    fits, their consistency test (:mod:`pipeline.estimation.consistency`), then
    the Gaussian ML over both sensors' pairs less the pairs those fits flagged,
    or, where the sensors disagree (one draw in a thousand on consistent
    data), the fallback to one sensor (tested against
    :func:`pipeline.estimation.stages.fuse_sensors` on the same pairs).
``weighted``
    ``"weighted-gaussian"``, the Gaussian maximum-likelihood estimate from both
    sensors: the weighted estimator with ``loss="linear"`` and no outlier
    rejection (the noise is Gaussian by construction) on one pair a grid
    point, each the information-weighted mean of the two sensors' points
    (what both sensors say about the same point; the fused row instead
    takes the two sensors' pairs as independent measurements).
``paper``
    ``"paper"``, :func:`pipeline.estimation.estimators.estimate_paper_gauss_newton`
    (eqs 4-6), unweighted, on the baseline sensor's pairs (the camera by
    default); its covariance the sandwich under the points' covariances.
``closed_form``
    ``"closed-form"``, unweighted Kabsch (:func:`pipeline.estimation.estimators.estimate_closed_form`;
    scipy's ``Rotation.align_vectors`` is the peer implementation, tested
    equal) on the baseline sensor's pairs; its covariance the sandwich too.

At the measurement level every row runs its estimator's vectorised
``estimate_batch`` over the trials: the same estimator as the single
estimate (the weighted ML's single estimate is its batch of one; tested on
draws to 1e-6 sigma for every row); ``backend="library"`` runs ``estimate``
trial by trial instead.

Each estimator is scored against the Cramér-Rao bound (:mod:`synth.accuracy.crlb`)
of the data it uses: camera, encoders, or both (fused).

Reproducibility and scale-out
-----------------------------
Level ``l`` of sweep ``s`` is split into chunks of ``chunk_size`` trials; chunk
``c`` draws from ``np.random.SeedSequence(seed).spawn(...)[s].spawn(...)[l].spawn(...)[c]``.
A chunk is a pure function of ``(rig, level, trials, seed sequence)``, so the
results depend on ``seed`` and ``chunk_size`` only: not on the scheduler
(in-process, a ``dask.distributed`` ``LocalCluster`` with ``scheduler='local'``,
or a cluster at ``'tcp://HOST:PORT'``), the number of workers or the order
chunks finish in.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from cameras.transforms import log_se3
from pipeline import defaults
from pipeline.estimation.pairs import pair_points
from pipeline.io.dataset import validate_manifest
from pipeline.robot import robot_from_dataset
from pipeline.robot.encoders import measure_encoder_points
from pipeline.robot.kinematics import zebra_zero_like
from pipeline.run import noise_from_dataset
from pipeline.vision.points import CameraModel, measure_camera_points
from pipeline.vision.targets import extract_targets
from synth.accuracy import crlb
from synth.accuracy.draws import MeasurementDraws, camera_points_batch, draw_measurements, rig_bounds, true_blobs
from synth.accuracy.rig import PRESETS, SWEEP_PARAMS, Rig, _canonical, preset_rig, rig_at, rig_from_dataset
from synth.accuracy.rows import SENSOR_BOUNDS, SweepRow, _draw_pairs, estimate_all_batch, estimate_all_library, sweep_rows
from synth.generate import GeneratorConfig, generate

__all__ = [
    "ESTIMATORS",
    "ESTIMATOR_INFO",
    "SENSOR_BOUNDS",
    "SWEEP_PARAMS",
    "PRESETS",
    "LEVELS",
    "DEFAULT_CHUNK_SIZE",
    "Rig",
    "Sweep",
    "SweepResults",
    "preset_rig",
    "rig_from_dataset",
    "rig_at",
    "parse_sweep",
    "parse_points",
    "true_blobs",
    "rig_bounds",
    "MeasurementDraws",
    "draw_measurements",
    "camera_points_batch",
    "SweepRow",
    "sweep_rows",
    "estimate_all_batch",
    "estimate_all_library",
    "ChunkTask",
    "simulate_chunk",
    "summarise_level",
    "run_sweeps",
    "client_for",
]


LEVELS = ("measurement", "image")

#: Trials a chunk (the unit of work and of seeding).
DEFAULT_CHUNK_SIZE = 1000
#: Trials a chunk at the image level.
DEFAULT_IMAGE_CHUNK_SIZE = 4


def __getattr__(name: str):
    # ESTIMATORS and ESTIMATOR_INFO follow the registry (an estimator registered later appears)
    if name == "ESTIMATORS":
        return tuple(r.name for r in sweep_rows())
    if name == "ESTIMATOR_INFO":
        return {r.name: {"label": r.label, "data": r.data, "estimator": r.estimator} for r in sweep_rows()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# =========================================================================== sweep specs
@dataclass(frozen=True)
class Sweep:
    """One figure swept over levels.

    Attributes
    ----------
    param : str
        A key of :data:`SWEEP_PARAMS`.
    values : tuple of float (int for ``n_points``)
    """

    param: str
    values: tuple

    @property
    def unit(self) -> str:
        return SWEEP_PARAMS[self.param][0]

    @property
    def description(self) -> str:
        return SWEEP_PARAMS[self.param][2]


def parse_sweep(spec: str) -> Sweep:
    """Parse ``NAME=LO:HI:N`` (N log-spaced levels), ``NAME=LO:HI:N:lin`` or ``NAME=V1,V2,...``.

    Examples
    --------
    ``pixel_std=0.1:3:8`` is 8 levels from 0.1 to 3 px, log-spaced;
    ``joint_std=1e-4,3e-4,1e-3``; ``n_points=6,12,18,50``; ``displacement=0.5:2:4``.

    Raises
    ------
    ValueError
        A malformed spec, an unknown figure, non-positive log-spaced bounds.
    """
    if "=" not in spec:
        raise ValueError(f"a sweep is NAME=LO:HI:N or NAME=V1,V2,...; got {spec!r}")
    name, _, rhs = spec.partition("=")
    param = _canonical(name)
    kind = SWEEP_PARAMS[param][1]
    rhs = rhs.strip()
    try:
        if ":" in rhs:
            parts = rhs.split(":")
            if len(parts) not in (3, 4):
                raise ValueError
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            scale = parts[3].strip().lower() if len(parts) == 4 else "log"
            if n < 1 or scale not in ("log", "lin"):
                raise ValueError
            if scale == "log":
                if not (lo > 0 and hi > 0):
                    raise ValueError(f"log-spaced levels need LO, HI > 0 in {spec!r}")
                vals = np.geomspace(lo, hi, n) if n > 1 else np.array([lo])
            else:
                vals = np.linspace(lo, hi, n) if n > 1 else np.array([lo])
        else:
            vals = np.array([float(v) for v in rhs.split(",") if v.strip()])
            if len(vals) == 0:
                raise ValueError
    except ValueError as exc:
        msg = str(exc) or f"a sweep is NAME=LO:HI:N[:lin] or NAME=V1,V2,...; got {spec!r}"
        raise ValueError(msg) from None
    if kind is int:
        out = tuple(dict.fromkeys(int(round(v)) for v in vals))
    else:
        out = tuple(float(v) for v in vals)
    if param != "image_noise_std" and any(v <= 0 for v in out):
        raise ValueError(f"{param} levels must be > 0, got {list(out)}")
    return Sweep(param, out)


def parse_points(text: str) -> Sweep:
    """``"6,12,18,50"`` as a sweep of the number of grid points."""
    return parse_sweep(f"n_points={text}")



# =========================================================================== image level
def _image_trial_pairs(rig: Rig, seed: int) -> dict:
    """Render one trial (both sessions) and extract its point pairs with ``basecal run``'s own stages.

    The generated manifest is validated (:func:`pipeline.io.dataset.validate_manifest`)
    and read as ``basecal run`` reads a folder: noise figures
    (:func:`pipeline.run.noise_from_dataset`), camera model and robot from it,
    targets in the in-memory images (:func:`pipeline.vision.targets.extract_targets`,
    one process: a trial may run in a worker already), camera and encoder points
    (:func:`pipeline.vision.points.measure_camera_points`,
    :func:`pipeline.robot.encoders.measure_encoder_points`) and their pairs
    (:func:`pipeline.estimation.pairs.pair_points`).
    """
    if rig.robot != zebra_zero_like():
        raise ValueError("the image level renders with the generator's robot (zebra-zero-like) only")
    if not np.allclose(rig.R_planned_tool, defaults.DEFAULT_R_PLANNED_TOOL):
        raise ValueError("the image level needs the generator's tool orientation (target facing the camera)")
    cfg = GeneratorConfig(
        n_points=rig.n_points, seed=int(seed), pixel_std=rig.pixel_std, joint_std=rig.joint_std,
        image_noise_std=rig.image_noise_std, T_planned_actual=rig.T_planned_actual, shape=rig.shape,
        radius=rig.radius, image_size=tuple(rig.image_size), K=rig.K, T_base_camera=rig.T_base_camera,
        grid=rig.grid, write_area_law=True, area_law_z0=rig.z0, name="montecarlo",
    )
    gen = generate(cfg)
    ds = validate_manifest(gen.manifest, ".", check_images=False, on_bad_frame="drop")
    noise = noise_from_dataset(ds)
    blobs = extract_targets(ds, images=gen.images, workers=1)
    points = {"camera": measure_camera_points(CameraModel.from_dataset(ds), blobs, pixel_std=noise.pixel_std),
              "encoders": measure_encoder_points(robot_from_dataset(ds), ds, joint_std=noise.joint_std)}
    out = {}
    for sensor, pts in points.items():
        pr = pair_points(ds, pts)
        out[sensor] = (pr.p_planned, pr.p_actual, pr.cov_planned, pr.cov_actual, [int(i) for i in pr.points])
    return out


# =========================================================================== chunks
@dataclass(frozen=True)
class ChunkTask:
    """One unit of work: ``n_trials`` trials of one level drawn from ``seed``."""

    rig: Rig
    n_trials: int
    seed: np.random.SeedSequence
    level: str = "measurement"
    baseline_sensor: str = "camera"
    backend: str = "batch"
    key: tuple = ()
    rows: tuple = field(default_factory=lambda: sweep_rows())


def simulate_chunk(task: ChunkTask) -> dict:
    """Run one chunk of trials: a pure function of the task (so any scheduler gives the same numbers).

    Returns
    -------
    dict
        ``key``; ``e`` (M, E, 6): ``[t_hat - t_true (mm), log(R_true R_hat^T) (rad)]``
        per trial and sweep row (``task.rows`` order); ``nees`` (M, E);
        ``ok`` (M, E) bool; ``seconds`` (E,) estimator time; ``simulate_s``.
    """
    rig = task.rig
    M, E = task.n_trials, len(task.rows)
    e = np.full((M, E, 6), np.nan)
    nv = np.full((M, E), np.nan)
    okm = np.zeros((M, E), bool)
    secs = np.zeros(E)
    t0 = time.perf_counter()
    sim_s = 0.0
    if task.level == "measurement":
        rng = np.random.default_rng(task.seed)
        draws = draw_measurements(rig, M, rng)
        sim_s = time.perf_counter() - t0
        if task.backend == "batch":
            res = estimate_all_batch(draws, task.baseline_sensor, task.rows)
            for j, row in enumerate(task.rows):
                T, cov, ok, s = res[row.name]
                e_t, e_r, xi = crlb.pose_errors(rig.T_planned_actual, T)
                e[:, j, :3], e[:, j, 3:] = e_t, e_r
                nv[:, j] = crlb.nees(xi, cov)
                okm[:, j] = ok & np.all(np.isfinite(e[:, j]), axis=1)
                secs[j] = s
        else:
            for m in range(M):
                _fill_library(task, _draw_pairs(draws, m), m, e, nv, okm, secs, ok_draw=bool(draws.ok[m]))
    elif task.level == "image":
        seeds = task.seed.generate_state(M, dtype=np.uint32)
        for m in range(M):
            ts = time.perf_counter()
            pairs = _image_trial_pairs(rig, int(seeds[m]))
            sim_s += time.perf_counter() - ts
            _fill_library(task, pairs, m, e, nv, okm, secs)
    else:
        raise ValueError(f"level must be one of {LEVELS}, got {task.level!r}")
    e[~okm] = np.nan
    nv[~okm] = np.nan
    return {"key": task.key, "e": e, "nees": nv, "ok": okm, "seconds": secs, "simulate_s": sim_s,
            "wall_s": time.perf_counter() - t0}


def _fill_library(task, pairs, m, e, nv, okm, secs, ok_draw=True):
    res = estimate_all_library(pairs, task.baseline_sensor, task.rows)
    for j, row in enumerate(task.rows):
        T, cov, s = res[row.name]
        secs[j] += s
        if T is None or not ok_draw:
            continue
        e_t, e_r, xi = crlb.pose_errors(task.rig.T_planned_actual, T)
        e[m, j, :3], e[m, j, 3:] = e_t[0], e_r[0]
        nv[m, j] = crlb.nees(xi, cov[None])[0]
        okm[m, j] = bool(np.all(np.isfinite(e[m, j])))


# =========================================================================== statistics
def _bound_key(row: SweepRow, baseline_sensor: str) -> str:
    return SENSOR_BOUNDS[row.source(baseline_sensor)]


def _se(eff: float, s: np.ndarray) -> float:
    """Monte-Carlo standard error of ``eff = bound / mean(s)``."""
    if len(s) < 2 or not s.mean() > 0:
        return float("nan")
    return float(eff * s.std(ddof=1) / (s.mean() * math.sqrt(len(s))))


def summarise_level(rig: Rig, e: np.ndarray, nees_values: np.ndarray, ok: np.ndarray, bounds: dict,
                    baseline_sensor: str = "camera", seconds: np.ndarray | None = None, rows=None) -> dict:
    """Statistics of one level: RMSE, bias, CRLB, efficiency, NEES for every estimator.

    Parameters
    ----------
    rig : Rig
    e : (M, E, 6) float
        Errors (translation mm, rotation rad) of :func:`simulate_chunk`.
    nees_values : (M, E) float
    ok : (M, E) bool
    bounds : dict
        :func:`rig_bounds`.
    baseline_sensor : str
    seconds : (E,) float, optional
    rows : tuple of SweepRow, optional
        The rows of ``e``'s second axis (default :func:`sweep_rows`).

    Returns
    -------
    dict
        ``crlb`` (per bound: ``cov_xi``, ``var_t_mm2``, ``var_r_rad2``, ``rmse_t_mm``,
        ``rmse_r_rad``) and ``estimators`` (per estimator: ``n_ok``, ``n_failed``,
        ``bound``, ``bias_*``, ``mse_*``, ``rmse_t_mm``, ``rmse_r_rad``,
        ``crlb_rmse_*``, ``efficiency_t``, ``efficiency_r`` (traces) with
        Monte-Carlo standard errors ``*_se``, ``efficiency_axes`` (6), ``nees``
        (:func:`synth.accuracy.crlb.nees_consistency`)), ``checks``.
    """
    out_b = {}
    var = {}
    for key, C in bounds.items():
        ct, cr = crlb.error_bounds(C, rig.T_planned_actual)
        v = np.concatenate([np.diag(ct), np.diag(cr)])
        var[key] = v
        out_b[key] = {"cov_xi": np.asarray(C).tolist(), "var_t_mm2": v[:3].tolist(), "var_r_rad2": v[3:].tolist(),
                      "rmse_t_mm": float(np.sqrt(v[:3].sum())), "rmse_r_rad": float(np.sqrt(v[3:].sum()))}
    ests = {}
    rows = sweep_rows() if rows is None else rows
    for j, row in enumerate(rows):
        name = row.name
        good = ok[:, j]
        x = e[good, j]
        n = int(good.sum())
        bkey = _bound_key(row, baseline_sensor)
        v = var[bkey]
        d = {"label": row.label, "bound": bkey, "n_ok": n, "n_failed": int(len(good) - n)}
        if n >= 1:
            mse = np.mean(x**2, axis=0)
            st, sr = np.sum(x[:, :3] ** 2, axis=1), np.sum(x[:, 3:] ** 2, axis=1)
            mt, mr = float(st.mean()), float(sr.mean())
            eff_t = float(v[:3].sum() / mt) if mt > 0 else float("nan")
            eff_r = float(v[3:].sum() / mr) if mr > 0 else float("nan")
            d.update({
                "bias_t_mm": np.mean(x[:, :3], axis=0).tolist(), "bias_r_rad": np.mean(x[:, 3:], axis=0).tolist(),
                "mse_t_mm2": mse[:3].tolist(), "mse_r_rad2": mse[3:].tolist(),
                "rmse_t_mm": math.sqrt(mt), "rmse_r_rad": math.sqrt(mr),
                "crlb_rmse_t_mm": float(np.sqrt(v[:3].sum())), "crlb_rmse_r_rad": float(np.sqrt(v[3:].sum())),
                "efficiency_t": eff_t, "efficiency_r": eff_r,
                "efficiency_t_se": _se(eff_t, st),
                "efficiency_r_se": _se(eff_r, sr),
                "efficiency_axes": crlb.efficiency(v, mse).tolist(),
                "nees": crlb.nees_consistency(nees_values[good, j]),
            })
        else:
            d.update({"rmse_t_mm": float("nan"), "rmse_r_rad": float("nan"), "efficiency_t": float("nan"),
                      "efficiency_r": float("nan"), "nees": crlb.nees_consistency(np.array([]))})
        if seconds is not None:
            d["seconds"] = float(seconds[j])
        ests[name] = d
    if not all(k in ests for k in ("fused", "camera", "encoders")):
        return {"crlb": out_b, "estimators": ests, "checks": {}}
    f, c, en = ests["fused"], ests["camera"], ests["encoders"]
    checks = {
        "fused_below_single_t": bool(f["rmse_t_mm"] < min(c["rmse_t_mm"], en["rmse_t_mm"])),
        "fused_below_single_r": bool(f["rmse_r_rad"] < min(c["rmse_r_rad"], en["rmse_r_rad"])),
        "fused_over_best_single_t": f["rmse_t_mm"] / min(c["rmse_t_mm"], en["rmse_t_mm"]),
        "fused_over_best_single_r": f["rmse_r_rad"] / min(c["rmse_r_rad"], en["rmse_r_rad"]),
    }
    return {"crlb": out_b, "estimators": ests, "checks": checks}


# =========================================================================== running sweeps
@dataclass
class SweepResults:
    """What :func:`run_sweeps` produced.

    Attributes
    ----------
    data : dict
        JSON-able results (``setup``, ``sweeps``, optional ``reference``,
        ``timing``): what :mod:`synth.accuracy.report` writes.
    raw : dict
        ``(sweep index, level index)`` -> ``{"e", "nees", "ok"}`` arrays of every
        trial (and ``("reference", s, l)`` for the image level's measurement reference).
    """

    data: dict
    raw: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return self.data


def client_for(scheduler):
    """``(client, close)`` for a scheduler spec (``"local"``: a LocalCluster on all cores; ``"tcp://..."``;
    a ``distributed.Client``); ``(None, None)`` in-process. ``close()`` shuts down what was started here."""
    if scheduler is None or scheduler in ("sync", "inprocess", "none", "synchronous"):
        return None, None
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask is a dependency
        raise ValueError(f"scheduler {scheduler!r} needs dask.distributed: {exc}") from None
    if isinstance(scheduler, Client):
        return scheduler, None
    if scheduler == "local":
        import logging

        import dask

        # distributed's default MALLOC_TRIM_THRESHOLD_ (64 KiB) hands every large temporary back to
        # the OS and page-faults it in again: workers ran at half speed. Keep freed memory instead.
        environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}),
                   "MALLOC_TRIM_THRESHOLD_": 1 << 30, "MALLOC_MMAP_THRESHOLD_": 1 << 28}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
            # the workers' own log is silenced to CRITICAL: a task's failure reaches the client (and the
            # user) as its exception; what else they log at ERROR is their heartbeat failing while an
            # interrupted run shuts the scheduler down (a traceback on the terminal after "interrupted")
            cluster = LocalCluster(n_workers=os.cpu_count() or 1, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.CRITICAL)
        client = Client(cluster)

        def close():
            client.close()
            cluster.close()

        return client, close
    if isinstance(scheduler, str) and scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
        client = Client(scheduler)
        return client, client.close
    raise ValueError(f"scheduler must be 'local', 'tcp://HOST:PORT' or None (in-process), got {scheduler!r}")


def _execute(tasks: list, scheduler, on_done: Callable[[dict, ChunkTask], None]) -> list:
    """Run every task; results in task order."""
    client, close = client_for(scheduler)
    results: list = [None] * len(tasks)
    try:
        if client is None:
            for k, tk in enumerate(tasks):
                results[k] = simulate_chunk(tk)
                on_done(results[k], tk)
        else:
            from distributed import as_completed

            futs = client.map(simulate_chunk, tasks, pure=False)
            index = {f.key: k for k, f in enumerate(futs)}
            for fut in as_completed(futs):
                k = index[fut.key]
                results[k] = fut.result()
                on_done(results[k], tasks[k])
    finally:
        if close is not None:
            close()
    return results


def _progress_bar(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="trial", file=sys.stderr, leave=False)


def run_sweeps(
    rig: Rig,
    sweeps: Sequence[Sweep],
    *,
    trials: int = 10_000,
    level: str = "measurement",
    seed: int = 0,
    scheduler=None,
    chunk_size: int | None = None,
    baseline_sensor: str = "camera",
    backend: str = "batch",
    reference_trials: int | None = None,
    progress: bool = False,
) -> SweepResults:
    """Run Monte-Carlo sweeps and summarise every level.

    Parameters
    ----------
    rig : Rig
        The base rig (:func:`preset_rig` or :func:`rig_from_dataset`).
    sweeps : sequence of Sweep
        Each varies one figure of ``rig``, the others held.
    trials : int
        Trials a level.
    level : {"measurement", "image"}
    seed : int
    scheduler : None, "local", "tcp://HOST:PORT" or a distributed.Client
        None runs in this process; the numbers do not depend on it.
    chunk_size : int, optional
        Trials a chunk (default :data:`DEFAULT_CHUNK_SIZE`, or
        :data:`DEFAULT_IMAGE_CHUNK_SIZE` at the image level); part of the seeding.
    baseline_sensor : {"camera", "encoders", "both", "per_point"}
        The data of the unweighted baselines (``paper``, ``closed_form``).
    backend : {"batch", "library"}
        Measurement level: the vectorised estimators or the library ones trial by trial.
    reference_trials : int, optional
        Image level: also run the measurement level at every level with this
        many trials (default 2,000; 0 for none), so the report can show what
        extraction adds.
    progress : bool
        A progress bar (tqdm) on stderr.

    Returns
    -------
    SweepResults
    """
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
    if baseline_sensor not in SENSOR_BOUNDS:
        raise ValueError(f"baseline_sensor must be one of {tuple(SENSOR_BOUNDS)}, got {baseline_sensor!r}")
    if backend not in ("batch", "library"):
        raise ValueError(f"backend must be 'batch' or 'library', got {backend!r}")
    trials = int(trials)
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    for sw in sweeps:
        if level == "measurement" and sw.param == "image_noise_std":
            raise ValueError("image_noise_std is swept at the image level only (--level image)")
        if level == "image" and sw.param == "area_std_rel":
            raise ValueError("area_std_rel is a measurement-level figure; at the image level the area noise "
                             "comes from the images (sweep image_noise_std)")
    cs = int(chunk_size or (DEFAULT_CHUNK_SIZE if level == "measurement" else DEFAULT_IMAGE_CHUNK_SIZE))
    if cs < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if reference_trials is None:
        reference_trials = 2000 if level == "image" else 0
    t_start = time.perf_counter()
    rows = sweep_rows()

    # ---- levels (rigs and bounds) and tasks
    root = np.random.SeedSequence(seed)
    sweep_seqs = root.spawn(len(sweeps) + 1)  # the last: the image level's measurement reference
    ref_roots = sweep_seqs[-1].spawn(len(sweeps))
    plans = []  # (tag, s, l, rig, n, level, seed sequence)
    for s, sw in enumerate(sweeps):
        lvl_seqs = sweep_seqs[s].spawn(len(sw.values))
        ref_seqs = ref_roots[s].spawn(len(sw.values))
        for l, v in enumerate(sw.values):
            r = rig_at(rig, sw.param, v)
            plans.append(("main", s, l, r, trials, level, lvl_seqs[l]))
            if level == "image" and reference_trials > 0:
                plans.append(("reference", s, l, r, int(reference_trials), "measurement", ref_seqs[l]))
    tasks = []
    for tag, s, l, r, n, lev, sq in plans:
        size = cs if lev == level else DEFAULT_CHUNK_SIZE
        n_chunks = -(-n // size)
        for c, cseq in enumerate(sq.spawn(n_chunks)):
            m = min(size, n - c * size)
            tasks.append(ChunkTask(rig=r, n_trials=m, seed=cseq, level=lev, baseline_sensor=baseline_sensor, rows=rows,
                                   backend=backend if lev == "measurement" else "library", key=(tag, s, l, c)))
    bar = _progress_bar(sum(t.n_trials for t in tasks), progress, f"{level} trials")

    def on_done(res, task):
        if bar is not None:
            bar.update(task.n_trials)

    try:
        results = _execute(tasks, scheduler, on_done)
    finally:
        if bar is not None:
            bar.close()

    # ---- gather per level (chunk order)
    by_level: dict = {}
    for tk, res in zip(tasks, results):
        by_level.setdefault(tk.key[:3], []).append(res)
    sweeps_json, ref_json, raw = [], [], {}
    tot_est = np.zeros(len(rows))
    tot_sim = 0.0
    n_main = 0
    for tag in ("main", "reference"):
        for s, sw in enumerate(sweeps):
            levels = []
            for l, v in enumerate(sw.values):
                parts = by_level.get((tag, s, l))
                if not parts:
                    continue
                r = next(p[3] for p in plans if p[0] == tag and p[1] == s and p[2] == l)
                e = np.concatenate([p["e"] for p in parts])
                nv = np.concatenate([p["nees"] for p in parts])
                ok = np.concatenate([p["ok"] for p in parts])
                secs = np.sum([p["seconds"] for p in parts], axis=0)
                sim = float(sum(p["simulate_s"] for p in parts))
                if tag == "main":
                    tot_est += secs
                    tot_sim += sim
                    n_main += len(e)
                summ = summarise_level(r, e, nv, ok, rig_bounds(r), baseline_sensor, secs, rows)
                summ.update({"index": l, "value": v, "n_trials": int(len(e)), "rig": _level_rig_json(r),
                             "simulate_s": sim})
                levels.append(summ)
                raw[(tag, s, l) if tag == "reference" else (s, l)] = {"e": e, "nees": nv, "ok": ok}
            entry = {"param": sw.param, "unit": sw.unit, "description": sw.description, "values": list(sw.values),
                     "level": level if tag == "main" else "measurement", "levels": levels}
            if levels:
                (sweeps_json if tag == "main" else ref_json).append(entry)
    wall = time.perf_counter() - t_start
    data = {
        "format": "basecal-accuracy",
        "version": 1,
        "setup": {
            "rig": rig.to_json(),
            "level": level,
            "trials": trials,
            "seed": int(seed),
            "chunk_size": cs,
            "scheduler": _scheduler_name(scheduler),
            "backend": backend if level == "measurement" else "library",
            "baseline_sensor": baseline_sensor,
            "estimators": {r.name: {"label": r.label, "data": r.data, "estimator": r.estimator,
                                    "bound": _bound_key(r, baseline_sensor)} for r in rows},
            "reference_trials": int(reference_trials) if level == "image" else 0,
        },
        "sweeps": sweeps_json,
        "timing": {
            "wall_s": wall,
            "trials": n_main,
            "simulate_s": tot_sim,
            "estimators_s": {r.name: float(tot_est[j]) for j, r in enumerate(rows)},
            "per_trial_s": (tot_sim + float(tot_est.sum())) / max(n_main, 1),
        },
    }
    if ref_json:
        data["reference"] = ref_json
    return SweepResults(data=data, raw=raw)


def _scheduler_name(scheduler) -> str:
    if scheduler is None or isinstance(scheduler, str):
        return scheduler or "in-process"
    return f"client:{getattr(scheduler, 'scheduler_info', lambda: {})().get('address', '?')}"


def _level_rig_json(r: Rig) -> dict:
    return {"n_points": r.n_points, "pixel_std": r.pixel_std, "joint_std": r.joint_std,
            "area_std_rel": r.area_std_rel, "image_noise_std": r.image_noise_std,
            "displacement_angle_rad": float(np.linalg.norm(log_se3(r.T_planned_actual)[3:])),
            "displacement_mm": float(np.linalg.norm(r.T_planned_actual[:3, 3]))}
