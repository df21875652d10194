"""The estimators against ``scipy.optimize.least_squares`` on the same cost, and the exact ML's statistics.

Issue 9 item 3 and issue 14's "done when" (b)-(d), on the default rig's
measurement-level draws (``synth.accuracy.montecarlo``: noise on centroids,
areas and joints, points and covariances as ``basecal run`` makes them):

* **Speed.** Every estimator the accuracy sweeps score, one estimate and
  batched, at N = 18, 50 and 500 pairs, side by side with
  ``scipy.optimize.least_squares`` minimising *the same cost from the same
  start* with analytic Jacobians (the faster of its ``trf`` and ``lm``
  methods, default tolerances, ``x_scale="jac"``):

  - ``weighted`` (each sensor's robust ML): the Huber cost on the squared
    Mahalanobis distances written as one residual a pair,
    ``f sqrt(rho(d_i^2 / f^2))``, with ``S(R)`` inside (scipy's own losses act
    on each of the 3N whitened components, another cost); ours also runs its
    outlier test (and re-solve where a pair is flagged), scipy does not;
  - ``weighted-gaussian``: the whitened residual ``L(R)^-1 r`` with its exact
    Jacobian (:func:`pipeline.estimation.normal_equations.whitened_residuals_and_jacobian`);
  - ``fused``: the two sensors' robust solves and the Gaussian solve on both
    sensors' pairs (scipy: the same three solves);
  - ``paper``: the paper's residual (eq 4) and Jacobian (eq 5) on the ZYX
    pose vector from ``x = 0``;
  - ``closed-form``: the unweighted residual from the identity (scipy
    iterates to what Kabsch computes in closed form).

  The time of one estimate is the median over problems of the best of
  ``--repeat`` runs; a batch's is the best of ``--repeat`` wall times over its
  trials (on a shared machine one run can be slowed by the others' load). Targets: each
  at most 1.0x scipy's time; the weighted ML batched >= 20,000 trials/s and
  the closed form batched >= 200,000 trials/s at N = 50.
* **(b)** consistent sensors: ``basecal run``'s consistency test (its own
  stages, ``estimate_sensor`` and ``check_consistency``) flags no more than 1 %
  of 1,000 trials at its 99.9 % level.
* **(c)** the ML estimator's bias at N = 500 with anisotropic covariances on
  both sides (camera against camera): 10,000 trials as 5,000 antithetic pairs
  (the noise ``+z`` and ``-z``: the error's linear part cancels, so the bias is
  resolved far below the 0.02-sigma target); the plain Monte-Carlo mean with
  its standard error too, and the frozen-``S`` root of the equations the
  estimator solved before, for contrast.
* **(d)** 1,000 seeded anisotropic draws (camera pairs, N = 6, 18, 50, the
  default robust settings): no ``converged=True`` more than 1e-3 sigma from
  the cost's stationary point, measured with a central-difference gradient of
  the cost written out here.

Writes ``benchmarks/results/estimators.json`` (rows and figures).

Usage: .venv/bin/python benchmarks/bench_estimators.py [--quick] [--repeat 3] [--batch 2000]
       [--bias-trials 10000] [--draws 1000] [--consistency-trials 1000] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import as_basecal_process, figure, median, report  # noqa: E402

#: Targets (issue 9 item 3, issue 14 (b)-(d)).
SCIPY_RATIO_MAX = 1.0
WEIGHTED_BATCH_RATE = 20_000.0
CLOSED_FORM_BATCH_RATE = 200_000.0
CONSISTENT_SHARE_MIN = 0.99
BIAS_SIGMA_MAX = 0.02
STATIONARY_SIGMA_MAX = 1e-3
SIZES = (18, 50, 500)


# --------------------------------------------------------------------------- scipy on the same costs
def _left(x, T0):
    """``T = exp_se3(x) @ T0`` and ``d xi / d x`` (the left perturbation of T as x moves)."""
    from cameras.transforms import exp_se3, left_jacobian_so3, skew

    Jl = left_jacobian_so3(x[3:])
    D = np.eye(6)
    D[3:, 3:] = Jl
    D[:3, 3:] = skew(x[:3]) @ Jl
    return exp_se3(x) @ T0, D


def _ls(fun_jac, x0):
    """``least_squares`` with the faster of 'trf' and 'lm'... is chosen by the caller; here one method."""
    from scipy.optimize import least_squares

    cache = {}

    def f(x, method):
        k = x.tobytes()
        if k not in cache:
            cache.clear()
            cache[k] = fun_jac(x)
        return cache[k]

    def run(method):
        return least_squares(lambda x: f(x, method)[0], x0, jac=lambda x: f(x, method)[1], method=method,
                             x_scale="jac")

    return run


def scipy_whitened(pp, pa, cp, ca, T0):
    """The Gaussian ML: ``e = L(R)^-1 r`` with its exact Jacobian."""
    from pipeline.estimation.normal_equations import _residual_cholesky, whitened_residuals_and_jacobian

    def fun_jac(x):
        T, D = _left(x, T0)
        L = _residual_cholesky(T[:3, :3], cp, ca)
        e, A = whitened_residuals_and_jacobian(T, pp, pa, L, ca)
        return e.ravel(), A.reshape(-1, 6) @ D

    return _ls(fun_jac, np.zeros(6))


def scipy_robust(pp, pa, cp, ca, T0, f_scale):
    """The Huber cost on the pairs' squared Mahalanobis distances: one residual a pair, ``f sqrt(rho(d^2/f^2))``."""
    from pipeline.estimation.normal_equations import _residual_cholesky, _rho, whitened_residuals_and_jacobian

    f2 = f_scale**2

    def fun_jac(x):
        T, D = _left(x, T0)
        L = _residual_cholesky(T[:3, :3], cp, ca)
        e, A = whitened_residuals_and_jacobian(T, pp, pa, L, ca)
        z = np.einsum("ni,ni->n", e, e) / f2
        rho, drho = _rho(z, "huber")
        s = np.sqrt(np.maximum(rho, 1e-300))
        g = np.einsum("ni,nij->nj", e, A)  # 0.5 d(d^2)/dxi
        return f_scale * s, ((drho / (f_scale * s))[:, None] * g) @ D

    return _ls(fun_jac, np.zeros(6))


def scipy_unweighted(pp, pa):
    """``sum |p_planned - T p_actual|^2`` from the identity (the closed form's cost)."""
    from cameras.transforms import apply_T
    from pipeline.estimation.normal_equations import residual_jacobian_xi

    T0 = np.eye(4)

    def fun_jac(x):
        T, D = _left(x, T0)
        return (pp - apply_T(T, pa)).ravel(), residual_jacobian_xi(T, pa).reshape(-1, 6) @ D

    return _ls(fun_jac, np.zeros(6))


def scipy_paper(pp, pa):
    """The paper's residual (eq 4) and Jacobian (eq 5) on the ZYX pose vector, from x = 0."""
    from pipeline.estimation.normal_equations import paper_residual_and_jacobian

    return _ls(lambda x: paper_residual_and_jacobian(x, pp, pa), np.zeros(6))


def _best(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _scipy_time(run, repeat):
    """The faster of 'trf' and 'lm' (best of ``repeat`` each)."""
    return min(_best(lambda: run("trf"), repeat)[0], _best(lambda: run("lm"), repeat)[0])


# --------------------------------------------------------------------------- the speed table
def _start(pp, pa, cp, ca):
    from cameras.transforms import kabsch, make_T

    tr = np.einsum("nii->n", cp) + np.einsum("nii->n", ca)
    R, t, _ = kabsch(pp[None], pa[None], (1.0 / tr)[None])
    return make_T(R[0], t[0])


def speed_rows(rig0, n_batch: int, n_single: int, repeat: int, seed: int) -> list[dict]:
    from pipeline.estimation.estimators import DEFAULT_F_SCALE, get_estimator
    from synth.accuracy import montecarlo as mc

    rows = []
    for N in SIZES:
        rig = mc.rig_at(rig0, "n_points", N)
        M = n_batch if N < 500 else max(n_batch // 10, 20)
        d = mc.draw_measurements(rig, M, np.random.default_rng(seed + N))
        cases = {
            "weighted (camera)": ("weighted", "camera"), "weighted (encoders)": ("weighted", "encoders"),
            "weighted-gaussian (per point)": ("weighted-gaussian", "per_point"), "fused": ("fused", "both"),
            "paper (camera)": ("paper", "camera"), "closed-form (camera)": ("closed-form", "camera"),
        }
        for label, (name, data) in cases.items():
            est = get_estimator(name)
            pp, pa, cp, ca = d.sensor(data)
            opts = {"sensors": d.labels(data)} if est.needs_sensors else {}
            if name == "closed-form":
                opts = {"weight_by_covariance": False}
            batch_s = _best(lambda: est.estimate_batch(pp, pa, cp, ca, **opts), repeat)[0] / M
            ours, peer = [], []
            for m in range(min(n_single, M)):
                args = (pp[m], pa[m], cp[m], ca[m])
                ours.append(_best(lambda: est.estimate(*args, **opts), repeat)[0])
                peer.append(_scipy_peer(name, d, data, m, repeat, DEFAULT_F_SCALE))
            o, s = median(ours), median(peer)
            rows.append({"estimator": label, "N": N, "single_ms": 1e3 * o, "scipy_ms": 1e3 * s, "single_ratio": o / s,
                         "batch_us": 1e6 * batch_s, "batch_per_s": 1.0 / batch_s, "batch_ratio": batch_s / s,
                         "trials": M})
            print(f"  N={N:4d} {label:32s} one {1e3 * o:7.3f} ms, scipy {1e3 * s:7.3f} ms ({o / s:.2f}x); "
                  f"batched {1e6 * batch_s:8.1f} us a trial ({1 / batch_s:9.0f}/s, {batch_s / s:.3f}x)", flush=True)
    return rows


def _scipy_peer(name, d, data, m, repeat, f_scale) -> float:
    pp, pa, cp, ca = (a[m] for a in d.sensor(data))
    if name == "weighted":
        return _scipy_time(scipy_robust(pp, pa, cp, ca, _start(pp, pa, cp, ca), f_scale), repeat)
    if name == "weighted-gaussian":
        return _scipy_time(scipy_whitened(pp, pa, cp, ca, _start(pp, pa, cp, ca)), repeat)
    if name == "fused":  # the three solves of the fused estimate: each sensor's robust one, then the Gaussian
        total = 0.0
        for s in ("camera", "encoders"):
            q = [a[m] for a in d.sensor(s)]
            total += _scipy_time(scipy_robust(*q, _start(*q), f_scale), repeat)
        return total + _scipy_time(scipy_whitened(pp, pa, cp, ca, _start(pp, pa, cp, ca)), repeat)
    if name == "paper":
        return _scipy_time(scipy_paper(pp, pa), repeat)
    return _scipy_time(scipy_unweighted(pp, pa), repeat)


# --------------------------------------------------------------------------- (b) consistency
def consistency_share(rig, trials: int, seed: int) -> dict:
    from pipeline.estimation.consistency import check_consistency
    from pipeline.estimation.pairs import PointPairs
    from pipeline.estimation.stages import estimate_sensor
    from synth.accuracy import montecarlo as mc

    d = mc.draw_measurements(rig, trials, np.random.default_rng(seed))
    n = rig.n_points
    idx = np.arange(n)
    flags = 0
    for m in range(trials):
        est = {s: estimate_sensor(PointPairs(s, idx, idx, idx + n, *(a[m] for a in d.sensor(s))), reference=False)
               for s in ("camera", "encoders")}
        flags += not check_consistency(est["camera"], est["encoders"]).consistent
    return {"trials": trials, "flagged": int(flags), "share_not_flagged": 1.0 - flags / trials}


# --------------------------------------------------------------------------- (c) bias at N = 500
def bias_at_500(rig0, trials: int, seed: int, chunk: int = 500) -> dict:
    """Camera against camera at 500 pairs: Gaussian noise with the camera's covariances at the true points."""
    from cameras.transforms import invert_T, kabsch, log_se3, make_T
    from pipeline.estimation.estimators import get_estimator
    from pipeline.estimation.ml_solver import MLProblem, ml_terms
    from pipeline.estimation.normal_equations import _apply_step
    from synth.accuracy import montecarlo as mc

    rig = mc.rig_at(rig0, "n_points", 500)
    tb = mc.true_blobs(rig)
    A = tb["area"]
    cov = [mc.camera_points_batch(rig, tb["uv"][s], A[s], rig.pixel_std, rig.area_std_rel * A[s]) for s in (0, 1)]
    (x_p, Cp), (x_a, Ca) = cov
    Lp, La = np.linalg.cholesky(Cp), np.linalg.cholesky(Ca)
    rng = np.random.default_rng(seed)
    errs, errs_frozen, covs = [], [], []
    est = get_estimator("weighted-gaussian")
    for a in range(0, trials // 2, chunk // 2):
        P = min(chunk // 2, trials // 2 - a)
        zp = np.einsum("nij,mnj->mni", Lp, rng.standard_normal((P, 500, 3)))
        za = np.einsum("nij,mnj->mni", La, rng.standard_normal((P, 500, 3)))
        pp = np.stack([x_p + zp, x_p - zp], axis=1).reshape(-1, 500, 3)
        pa = np.stack([x_a + za, x_a - za], axis=1).reshape(-1, 500, 3)
        M = len(pp)
        cps, cas = np.broadcast_to(Cp, (M, 500, 3, 3)), np.broadcast_to(Ca, (M, 500, 3, 3))
        res = est.estimate_batch(pp, pa, cps, cas)
        errs.append(log_se3(rig.T_planned_actual @ invert_T(res.T_planned_actual)))
        covs.append(res.covariance)
        tr = np.einsum("mnii->mn", cps) + np.einsum("mnii->mn", cas)
        R, t, _ = kabsch(pp, pa, 1.0 / tr)
        prob, mask = MLProblem(pp, pa, cps, cas), np.ones((500, M))
        for _ in range(8):  # the frozen-S root by plain Gauss-Newton (no cost has it as its gradient)
            _, g, H, *_ = ml_terms(prob, R, t, mask, exact=False)
            R, t = _apply_step(R, t, -np.linalg.solve(H, g[..., None])[..., 0])
        errs_frozen.append(log_se3(rig.T_planned_actual @ invert_T(make_T(R, t))))
    e, ef = np.concatenate(errs), np.concatenate(errs_frozen)
    sd = np.sqrt(np.diag(np.concatenate(covs).mean(axis=0)))
    anti = 0.5 * (e[0::2] + e[1::2])
    anti_f = 0.5 * (ef[0::2] + ef[1::2])
    return {"trials": len(e), "sigma": sd.tolist(),
            "bias_sigma": (anti.mean(0) / sd).tolist(),
            "bias_se_sigma": (anti.std(0, ddof=1) / np.sqrt(len(anti)) / sd).tolist(),
            "plain_bias_sigma": (e.mean(0) / sd).tolist(),
            "plain_bias_se_sigma": (e.std(0, ddof=1) / np.sqrt(len(e)) / sd).tolist(),
            "frozen_bias_sigma": (anti_f.mean(0) / sd).tolist(),
            "rmse_over_crlb": float(np.sqrt(np.mean(np.sum((e / sd) ** 2, axis=1)) / 6))}


# --------------------------------------------------------------------------- (d) converged => stationary
def stationarity(rig0, draws: int, seed: int) -> dict:
    from cameras.transforms import apply_T, exp_se3
    from pipeline.estimation.estimators import DEFAULT_F_SCALE, estimate_weighted
    from synth.accuracy import montecarlo as mc

    f2 = DEFAULT_F_SCALE**2

    def cost(T, pp, pa, cp, ca, mask):
        R = T[:3, :3]
        r = (pp - apply_T(T, pa))[mask]
        z = np.einsum("ni,nij,nj->n", r, np.linalg.inv(cp[mask] + R @ ca[mask] @ R.T), r) / f2
        return 0.5 * f2 * np.where(z <= 1, z, 2 * np.sqrt(z) - 1).sum()

    worst, n_conv, n = 0.0, 0, 0
    per = {}
    rng = np.random.default_rng(seed)
    for N in (6, 18, 50):
        rig = mc.rig_at(rig0, "n_points", N)
        k = draws // 3 + (1 if N == 6 and draws % 3 else 0)
        d = mc.draw_measurements(rig, k, rng)
        w = 0.0
        for m in range(k):
            pp, pa, cp, ca = (a[m] for a in d.sensor("camera"))
            res = estimate_weighted(pp, pa, cp, ca)
            n += 1
            if not res.converged:
                continue
            n_conv += 1
            T, C, mk = res.T_planned_actual, res.covariance, res.inliers
            g = np.zeros(6)
            for j in range(6):
                h = 1e-4 if j < 3 else 1e-7
                dx = np.zeros(6)
                dx[j] = h
                g[j] = (cost(exp_se3(dx) @ T, pp, pa, cp, ca, mk) - cost(exp_se3(-dx) @ T, pp, pa, cp, ca, mk)) / (2 * h)
            w = max(w, float(np.sqrt(g @ C @ g)))
        per[N] = w
        worst = max(worst, w)
    return {"draws": n, "converged": n_conv, "worst_sigma": worst, "worst_sigma_by_N": per}


# --------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run; not the targets' sizes)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch", type=int, default=2000, help="trials of a timed batch (N = 500: a tenth)")
    ap.add_argument("--single", type=int, default=15, help="problems timed one by one, each N")
    ap.add_argument("--bias-trials", type=int, default=10_000)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--consistency-trials", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    as_basecal_process()
    if args.quick:
        args.batch, args.single, args.repeat = 200, 3, 1
        args.bias_trials, args.draws, args.consistency_trials = 200, 30, 50
    from synth.accuracy import montecarlo as mc

    rig0 = mc.preset_rig("default")
    t0 = time.perf_counter()
    print("speed: ours against scipy.optimize.least_squares on the same cost, same start", flush=True)
    rows = speed_rows(rig0, args.batch, args.single, args.repeat, args.seed)
    print("(b) consistency of the sensors on consistent data ...", flush=True)
    cons = consistency_share(rig0, args.consistency_trials, args.seed + 1)
    print("(c) bias of the ML at N = 500 ...", flush=True)
    bias = bias_at_500(rig0, args.bias_trials, args.seed + 2)
    print("(d) converged only at the stationary point ...", flush=True)
    stat = stationarity(rig0, args.draws, args.seed + 3)

    figs = []
    for label in dict.fromkeys(r["estimator"] for r in rows):
        rs = [r for r in rows if r["estimator"] == label]
        w1 = max(rs, key=lambda r: r["single_ratio"])
        figs.append(figure(f"estimators: {label}, one estimate, worst of N = 18/50/500", w1["single_ms"], "ms",
                           peer=f"scipy least_squares, same cost (N = {w1['N']})", peer_value=w1["scipy_ms"],
                           target=("ratio", "<=", SCIPY_RATIO_MAX)))
        wb = max(rs, key=lambda r: r["batch_ratio"])
        figs.append(figure(f"estimators: {label}, batched, worst of N = 18/50/500", wb["batch_us"] / 1e3, "ms",
                           peer=f"scipy least_squares, same cost, one problem (N = {wb['N']})",
                           peer_value=wb["scipy_ms"], target=("ratio", "<=", SCIPY_RATIO_MAX),
                           note="per trial"))
    by = {(r["estimator"], r["N"]): r for r in rows}
    figs.append(figure("estimators: weighted ML (camera, robust) batched at N = 50",
                       by[("weighted (camera)", 50)]["batch_per_s"], "trials/s",
                       target=("value", ">=", WEIGHTED_BATCH_RATE)))
    figs.append(figure("estimators: weighted ML (encoders, robust) batched at N = 50",
                       by[("weighted (encoders)", 50)]["batch_per_s"], "trials/s",
                       target=("value", ">=", WEIGHTED_BATCH_RATE)))
    figs.append(figure("estimators: closed form batched at N = 50 (with its sandwich covariance)",
                       by[("closed-form (camera)", 50)]["batch_per_s"], "trials/s",
                       target=("value", ">=", CLOSED_FORM_BATCH_RATE)))
    figs.append(figure(f"consistency: consistent draws not flagged at 99.9 % ({cons['trials']} trials)",
                       cons["share_not_flagged"], "share", peer="the test's level", peer_value=0.999,
                       target=("value", ">=", CONSISTENT_SHARE_MIN)))
    worst_b = float(np.max(np.abs(bias["bias_sigma"])))
    figs.append(figure(f"exact ML: bias at N = 500, camera against camera ({bias['trials']} trials, antithetic)",
                       worst_b, "sigma", peer="the frozen-S root it replaced",
                       peer_value=float(np.max(np.abs(bias["frozen_bias_sigma"]))),
                       target=("value", "<", BIAS_SIGMA_MAX),
                       note=f"worst axis; standard error {max(bias['bias_se_sigma']):.2g} sigma; plain mean "
                            f"{np.max(np.abs(bias['plain_bias_sigma'])):.3f} +- {max(bias['plain_bias_se_sigma']):.3f}"))
    figs.append(figure(f"exact ML: converged estimates' distance from the stationary point ({stat['draws']} draws)",
                       stat["worst_sigma"], "sigma", target=("value", "<=", STATIONARY_SIGMA_MAX),
                       note=f"{stat['converged']} of {stat['draws']} converged; N = 6, 18, 50, default robust loss"))
    cols = ["estimator", "N", "single_ms", "scipy_ms", "single_ratio", "batch_us", "batch_per_s", "batch_ratio"]
    report("estimators", rows, cols, {"consistency": cons, "bias_n500": bias, "stationarity": stat,
                                      "wall_s": time.perf_counter() - t0, "quick": args.quick}, figures=figs)


if __name__ == "__main__":
    main()
