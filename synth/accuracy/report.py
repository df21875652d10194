"""The accuracy report: ``report.html``, ``results.csv``, ``results.json`` and PNG plots.

Input is the JSON-able result of a Monte-Carlo sweep
(:func:`synth.accuracy.montecarlo.run_sweeps`, ``SweepResults.data``): its ``setup``,
``sweeps`` (each with ``param``, ``unit``, ``values`` and per-level
statistics of every estimator and the Cramér-Rao bounds), an optional
``reference`` (the measurement level behind an image-level run) and
``timing``. This module only formats; it does not simulate.

``report.html`` is one self-contained page (the plots are embedded as base64
PNG, no scripts, no external resources): the set-up; for every swept figure
the translation and rotation RMSE against the figure on log-log axes with
each estimator's CRLB, the efficiency (CRLB / MSE), the NEES with its 95 %
chi-square band; a table of figures; and a summary of the findings (how far
the unweighted baselines fall short of the bound, whether fusion beats both
sensors, which covariances are honest).

matplotlib is imported inside the plotting functions (object-oriented API on
the Agg canvas; pyplot's global state is not touched).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

from synth.htmlpage import PLOT_DPI, PLOT_SIZE_PX, canvas, esc, img_tag, num, page, png_bytes, table

__all__ = [
    "PLOT_SIZE_PX",
    "PLOT_DPI",
    "write_report",
    "results_rows",
    "make_plots",
    "render_html",
    "summary_lines",
    "summary_table",
    "efficiency_table",
]

#: Estimator colours and markers (matplotlib's tab10), by estimator name.
_STYLE = {
    "camera": ("#1f77b4", "o"),
    "encoders": ("#2ca02c", "s"),
    "fused": ("#d62728", "D"),
    "weighted": ("#9467bd", "^"),
    "paper": ("#ff7f0e", "v"),
    "closed_form": ("#8c564b", "x"),
}
_BOUND_STYLE = {"camera": "#1f77b4", "encoders": "#2ca02c", "fused": "#d62728"}

#: Columns of ``results.csv``.
CSV_COLUMNS = [
    "sweep", "param", "unit", "level", "index", "value", "estimator", "label", "bound", "n_trials", "n_ok",
    "n_failed", "rmse_t_mm", "crlb_rmse_t_mm", "efficiency_t", "efficiency_t_se", "rmse_r_rad", "crlb_rmse_r_rad",
    "efficiency_r", "efficiency_r_se", "eff_x", "eff_y", "eff_z", "eff_rx", "eff_ry", "eff_rz", "bias_x_mm",
    "bias_y_mm", "bias_z_mm", "bias_rx_rad", "bias_ry_rad", "bias_rz_rad", "nees_mean", "nees_lo", "nees_hi",
    "nees_ok", "seconds",
]


# --------------------------------------------------------------------------- tables
def _f(x):
    return float("nan") if x is None else float(x)


def results_rows(results: dict) -> list[dict]:
    """One row per (sweep, level, estimator), main sweeps then the measurement reference.

    Returns
    -------
    list of dict
        Keys :data:`CSV_COLUMNS`.
    """
    rows = []
    groups = [("main", s) for s in results.get("sweeps", [])] + [("reference", s) for s in results.get("reference", [])]
    for k, (tag, sw) in enumerate(groups):
        for lv in sw["levels"]:
            for name, e in lv["estimators"].items():
                axes = e.get("efficiency_axes") or [float("nan")] * 6
                bias = (e.get("bias_t_mm") or [float("nan")] * 3) + (e.get("bias_r_rad") or [float("nan")] * 3)
                n = e.get("nees") or {}
                rows.append({
                    "sweep": f"{tag}:{sw['param']}", "param": sw["param"], "unit": sw.get("unit", ""),
                    "level": sw.get("level", ""), "index": lv["index"], "value": lv["value"], "estimator": name,
                    "label": e.get("label", name), "bound": e.get("bound", ""), "n_trials": lv["n_trials"],
                    "n_ok": e.get("n_ok"), "n_failed": e.get("n_failed"),
                    "rmse_t_mm": _f(e.get("rmse_t_mm")), "crlb_rmse_t_mm": _f(e.get("crlb_rmse_t_mm")),
                    "efficiency_t": _f(e.get("efficiency_t")), "efficiency_t_se": _f(e.get("efficiency_t_se")),
                    "rmse_r_rad": _f(e.get("rmse_r_rad")), "crlb_rmse_r_rad": _f(e.get("crlb_rmse_r_rad")),
                    "efficiency_r": _f(e.get("efficiency_r")), "efficiency_r_se": _f(e.get("efficiency_r_se")),
                    **{c: _f(v) for c, v in zip(["eff_x", "eff_y", "eff_z", "eff_rx", "eff_ry", "eff_rz"], axes)},
                    **{c: _f(v) for c, v in zip(["bias_x_mm", "bias_y_mm", "bias_z_mm", "bias_rx_rad", "bias_ry_rad",
                                                  "bias_rz_rad"], bias)},
                    "nees_mean": _f(n.get("mean")), "nees_lo": _f(n.get("lo")), "nees_hi": _f(n.get("hi")),
                    "nees_ok": bool(n.get("ok", False)), "seconds": _f(e.get("seconds")),
                })
    return rows


def efficiency_table(results: dict, sweep_index: int = 0, which: str = "t") -> tuple[list[str], list[list[str]]]:
    """Efficiency of every estimator at every level of one sweep, as text.

    Parameters
    ----------
    results : dict
    sweep_index : int
    which : {"t", "r"}
        Translation or rotation trace.

    Returns
    -------
    header : list of str
    rows : list of list of str
    """
    sw = results["sweeps"][sweep_index]
    names = list(results["setup"]["estimators"])
    header = [f"{sw['param']} ({sw.get('unit') or '-'})"] + names
    rows = []
    for lv in sw["levels"]:
        row = [f"{lv['value']:.4g}"]
        for n in names:
            e = lv["estimators"][n]
            v = e.get(f"efficiency_{which}")
            row.append("-" if v is None or not math.isfinite(v) else f"{v:.3f}")
        rows.append(row)
    return header, rows


def _at(v, u: str) -> str:
    return f"{v:.4g} {u}".rstrip()


def _range(vals):
    v = [x for x in vals if x is not None and math.isfinite(x)]
    return (min(v), max(v)) if v else (math.nan, math.nan)


def summary_table(results: dict, sweep_index: int) -> tuple[list[str], list[list[str]]]:
    """Per estimator over the levels of one sweep: efficiency ranges and NEES passes.

    Returns
    -------
    header : list of str
    rows : list of list of str
    """
    sw = results["sweeps"][sweep_index]
    lv = sw["levels"]
    header = ["estimator", "data", "efficiency t (min-max)", "efficiency r (min-max)", "RMSE t / CRLB (max)",
              "NEES in 95 % band", "NEES mean (min-max)"]
    rows = []
    for name, info in results["setup"]["estimators"].items():
        es = [x["estimators"][name] for x in lv]
        et = _range([e.get("efficiency_t") for e in es])
        er = _range([e.get("efficiency_r") for e in es])
        nm = _range([e["nees"].get("mean") for e in es])
        ok = sum(bool(e["nees"].get("ok")) for e in es)
        rows.append([name, info["data"], f"{et[0]:.3f}-{et[1]:.3f}", f"{er[0]:.3f}-{er[1]:.3f}",
                     f"{1 / math.sqrt(et[0]):.2f}" if et[0] > 0 else "-", f"{ok} of {len(es)}",
                     f"{nm[0]:.3f}-{nm[1]:.3f}"])
    return header, rows


def summary_lines(results: dict) -> list[str]:
    """The findings in words, a few lines a sweep (also the report's summary)."""
    out = []
    est = results["setup"]["estimators"]
    for sw in results.get("sweeps", []):
        p, u = sw["param"], sw.get("unit") or ""
        lv = sw["levels"]
        if not lv:
            continue
        for group in (("weighted", "fused"), ("camera", "encoders")):
            parts = []
            for name in group:
                effs = [(min(x["estimators"][name].get("efficiency_t", math.nan),
                             x["estimators"][name].get("efficiency_r", math.nan)), x["value"]) for x in lv]
                effs = [e for e in effs if math.isfinite(e[0])]
                if effs:
                    lo = min(effs)
                    parts.append(f"{est[name]['label']} >= {lo[0]:.3f} (lowest at {_at(lo[1], u)})")
            if parts:
                out.append(f"{p}: efficiency at every level: " + "; ".join(parts) + ".")
        name = "closed_form"
        effs = [(x["estimators"][name].get("efficiency_t", math.nan), x["value"]) for x in lv]
        effs = [e for e in effs if math.isfinite(e[0])]
        if effs:
            lo, hi = min(effs), max(effs)
            same = all(abs(x["estimators"]["paper"].get("rmse_t_mm", math.nan)
                           - x["estimators"][name].get("rmse_t_mm", math.nan))
                       <= 1e-6 * x["estimators"][name].get("rmse_t_mm", 1.0) for x in lv)
            tail = ("; the paper's Gauss-Newton converges to the same unweighted least-squares solution and "
                    "scores the same." if same else ".")
            if lo[0] < 0.9:
                out.append(
                    f"{p}: the unweighted closed form on the {est[name]['bound']} data falls short: translation "
                    f"efficiency {lo[0]:.3f} (at {_at(lo[1], u)}) to {hi[0]:.3f} (at {_at(hi[1], u)}), an RMSE up "
                    f"to {1 / math.sqrt(lo[0]):.2f}x the bound, where the camera's depth noise is largest against "
                    "its lateral noise" + tail)
            else:
                out.append(f"{p}: the unweighted closed form on the {est[name]['bound']} data reaches translation "
                           f"efficiency >= {lo[0]:.3f} here" + tail)
        below = [x["checks"]["fused_below_single_t"] and x["checks"]["fused_below_single_r"] for x in lv]
        ratio = [x["checks"]["fused_over_best_single_t"] for x in lv]
        out.append(f"{p}: fused RMSE below both single sensors' at {sum(below)} of {len(lv)} levels "
                   f"(translation RMSE {min(ratio):.3f}-{max(ratio):.3f} x the better sensor's).")
        bad = [f"{n} ({sum(not x['estimators'][n]['nees']['ok'] for x in lv)} of {len(lv)})" for n in est
               if any(not x["estimators"][n]["nees"]["ok"] for x in lv)]
        out.append(f"{p}: NEES outside its 95 % band: " + (", ".join(bad) if bad else "none") + ".")
    return out


# --------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> bytes:
    data = png_bytes(fig)
    path.write_bytes(data)
    return data


def _xlabel(sw) -> str:
    u = sw.get("unit") or ""
    return f"{sw['param']}" + (f" ({u})" if u else "")


def _log_x(ax, xs) -> None:
    """Log x axis labelled at the swept values."""
    from matplotlib.ticker import FixedLocator, NullLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator(xs))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xticklabels([f"{x:.3g}" for x in xs], fontsize=8)


def _bounds_for(results) -> dict:
    """bound name -> estimators scored against it."""
    out: dict = {}
    for name, info in results["setup"]["estimators"].items():
        out.setdefault(info["bound"], []).append(name)
    return out


def _rmse_plot(results, sw, ref, which: str, path: Path) -> bytes:
    fig = canvas()
    ax = fig.add_subplot(111)
    xs = [lv["value"] for lv in sw["levels"]]
    scale, unit = (1.0, "mm") if which == "t" else (1e3, "mrad")
    key = f"rmse_{which}_mm" if which == "t" else "rmse_r_rad"
    bkey = "rmse_t_mm" if which == "t" else "rmse_r_rad"
    for bound, names in _bounds_for(results).items():
        ys = [lv["crlb"][bound][bkey] * scale for lv in sw["levels"]]
        ax.plot(xs, ys, "--", color=_BOUND_STYLE.get(bound, "k"), lw=1.5, alpha=0.8,
                label=f"CRLB {bound} ({', '.join(names)})")
    for name in results["setup"]["estimators"]:
        c, m = _STYLE.get(name, ("k", "o"))
        ys = [lv["estimators"][name].get(key, math.nan) * scale for lv in sw["levels"]]
        ax.plot(xs, ys, "-", color=c, marker=m, ms=5, lw=1.2, label=name)
        if ref is not None:
            yr = [lv["estimators"][name].get(key, math.nan) * scale for lv in ref["levels"]]
            ax.plot([lv["value"] for lv in ref["levels"]], yr, ":", color=c, lw=1.0)
    _log_x(ax, xs)
    ax.set_yscale("log")
    ax.set_xlabel(_xlabel(sw))
    ax.set_ylabel(("translation" if which == "t" else "rotation") + f" RMSE ({unit})")
    title = f"{'Translation' if which == 't' else 'Rotation'} error vs {sw['param']} ({sw.get('level')} level)"
    if ref is not None:
        title += "; dotted: measurement level"
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def _efficiency_plot(results, sw, path: Path) -> bytes:
    fig = canvas()
    ax = fig.add_subplot(111)
    xs = [lv["value"] for lv in sw["levels"]]
    for name in results["setup"]["estimators"]:
        c, m = _STYLE.get(name, ("k", "o"))
        ax.plot(xs, [lv["estimators"][name].get("efficiency_t", math.nan) for lv in sw["levels"]], "-",
                color=c, marker=m, ms=5, label=f"{name} (translation)")
        ax.plot(xs, [lv["estimators"][name].get("efficiency_r", math.nan) for lv in sw["levels"]], "--",
                color=c, marker=m, ms=4, mfc="none", alpha=0.8)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.9, color="k", lw=0.8, ls=":")
    _log_x(ax, xs)
    ax.set_ylim(0.0, 1.15)
    ax.set_xlabel(_xlabel(sw))
    ax.set_ylabel("efficiency = CRLB / MSE")
    ax.set_title(f"Efficiency vs {sw['param']} (solid: translation, dashed: rotation)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


def _nees_plot(results, sw, path: Path) -> bytes:
    fig = canvas()
    ax = fig.add_subplot(111)
    xs = [lv["value"] for lv in sw["levels"]]
    lo = [min(lv["estimators"][n]["nees"]["lo"] for n in lv["estimators"]) for lv in sw["levels"]]
    hi = [max(lv["estimators"][n]["nees"]["hi"] for n in lv["estimators"]) for lv in sw["levels"]]
    ax.fill_between(xs, lo, hi, color="0.8", alpha=0.7, label="95 % chi-square band of the mean")
    ax.axhline(6.0, color="k", lw=0.8)
    for name in results["setup"]["estimators"]:
        c, m = _STYLE.get(name, ("k", "o"))
        ax.plot(xs, [lv["estimators"][name]["nees"]["mean"] for lv in sw["levels"]], "-", color=c, marker=m,
                ms=5, label=name)
    _log_x(ax, xs)
    vals = [lv["estimators"][n]["nees"]["mean"] for lv in sw["levels"] for n in lv["estimators"]]
    vals = [v for v in vals if v is not None and math.isfinite(v)] + lo + hi
    ax.set_ylim(max(0.0, min(vals) - 0.3), min(max(vals) + 0.3, 60.0))
    ax.set_xlabel(_xlabel(sw))
    ax.set_ylabel("mean NEES (6 dof)")
    ax.set_title(f"Covariance consistency vs {sw['param']}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def make_plots(results: dict, out_dir: str | os.PathLike) -> list[dict]:
    """Draw every plot as a PNG in ``out_dir``.

    Returns
    -------
    list of dict
        ``sweep`` (index), ``kind`` (``rmse_t``, ``rmse_r``, ``efficiency``,
        ``nees``), ``file`` (name in ``out_dir``), ``caption``, ``png`` (bytes).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    refs = {r["param"]: r for r in results.get("reference", [])}
    plots = []
    for k, sw in enumerate(results.get("sweeps", [])):
        if not sw["levels"]:
            continue
        tag = f"{k}_{sw['param']}"
        ref = refs.get(sw["param"])
        specs = [
            ("rmse_t", f"translation RMSE vs {sw['param']}", lambda p: _rmse_plot(results, sw, ref, "t", p)),
            ("rmse_r", f"rotation RMSE vs {sw['param']}", lambda p: _rmse_plot(results, sw, ref, "r", p)),
            ("efficiency", f"efficiency vs {sw['param']}", lambda p: _efficiency_plot(results, sw, p)),
            ("nees", f"NEES vs {sw['param']}", lambda p: _nees_plot(results, sw, p)),
        ]
        for kind, cap, fn in specs:
            name = f"{kind}_{tag}.png"
            png = fn(out / name)
            plots.append({"sweep": k, "kind": kind, "file": name, "caption": cap, "png": png})
    return plots


# --------------------------------------------------------------------------- html
def _setup_html(results: dict) -> str:
    s = results["setup"]
    rig = s["rig"]
    K = rig["camera"]["K"]
    Tbc = rig["camera"]["T_base_camera"]
    d = rig["displacement"]
    nz = rig["noise"]
    rows = [
        ("rig", f"{rig['name']} ({rig['source']})"),
        ("camera", f"fx {K[0][0]:.1f}, fy {K[1][1]:.1f}, cx {K[0][2]:.1f}, cy {K[1][2]:.1f} px; "
                   f"image {rig['camera']['image_size'][0]} x {rig['camera']['image_size'][1]} px; "
                   f"at ({Tbc[0][3]:.0f}, {Tbc[1][3]:.0f}, {Tbc[2][3]:.0f}) mm in the base"),
        ("target", f"{rig['target']['shape']}, radius {rig['target']['radius_mm']:.1f} mm"),
        ("robot", rig["robot"]),
        ("grid", f"{rig['n_points']} points"),
        ("displacement", "translation (" + ", ".join(f"{v:.1f}" for v in d["translation_mm"]) + ") mm, "
                         "ZYX (" + ", ".join(f"{math.degrees(v):.2f}" for v in d["euler_zyx_rad"]) + ") deg"),
        ("noise", f"pixel {nz['pixel_std_px']:.3g} px, joints {nz['joint_std_rad']:.3g} rad, area "
                  f"{100 * nz['area_std_rel']:.3g} % of the area, image noise {nz['image_noise_std']:.3g}"),
        ("run", f"{s['level']} level, {s['trials']} trials a level, seed {s['seed']}, chunks of {s['chunk_size']}, "
                f"scheduler {s['scheduler']}, backend {s['backend']}"),
    ]
    t = results.get("timing", {})
    if t:
        rows.append(("time", f"{t.get('wall_s', math.nan):.1f} s wall for {t.get('trials', 0)} trials "
                             f"({1e3 * t.get('per_trial_s', math.nan):.3g} ms a trial, all estimators)"))
    body = "".join(f"<tr><th class=l>{esc(k)}</th><td class=l>{esc(v)}</td></tr>" for k, v in rows)
    est = "".join(
        f"<tr><td class=l>{esc(n)}</td><td class=l>{esc(e['label'])}</td><td class=l>{esc(e['data'])}</td>"
        f"<td class=l>{esc(e['bound'])}</td></tr>" for n, e in s["estimators"].items())
    return (f"<h2>Set-up</h2><table>{body}</table>"
            f"<table><tr><th class=l>estimator</th><th class=l>what</th><th class=l>data</th>"
            f"<th class=l>scored against the CRLB of</th></tr>{est}</table>"
            "<p class=note>Errors: translation <i>t&#770; - t</i> (mm) and rotation "
            "<i>log(R R&#770;<sup>T</sup>)</i> (rad, planned frame). CRLB: Fisher information of the "
            "measurement model (centroid and area noise through the exact silhouette, joint noise through the "
            "kinematics), true points eliminated as nuisance; fused = both sensors' information on each point. "
            "Efficiency = CRLB / MSE (traces). NEES = error<sup>T</sup> P<sup>-1</sup> error with the covariance "
            "P the estimator reports; the band is the 95 % chi-square interval of its mean.</p>")


def _figures_table(results: dict, sw: dict) -> str:
    names = list(results["setup"]["estimators"])
    head = ("<tr><th>" + esc(_xlabel(sw)) + "</th><th class=l>estimator</th><th>RMSE t (mm)</th>"
            "<th>CRLB t (mm)</th><th>eff. t</th><th>RMSE r (mrad)</th><th>CRLB r (mrad)</th><th>eff. r</th>"
            "<th>NEES</th><th>95 % band</th><th>failed</th></tr>")
    rows = []
    for lv in sw["levels"]:
        for n in names:
            e = lv["estimators"][n]
            ne = e["nees"]
            cls = "ok" if ne.get("ok") else "bad"
            rows.append(
                f"<tr><td>{num(lv['value'])}</td><td class=l>{esc(n)}</td>"
                f"<td>{num(e.get('rmse_t_mm'))}</td><td>{num(e.get('crlb_rmse_t_mm'))}</td>"
                f"<td>{num(e.get('efficiency_t'), '{:.3f}')}</td>"
                f"<td>{num(1e3 * e.get('rmse_r_rad', math.nan))}</td>"
                f"<td>{num(1e3 * e.get('crlb_rmse_r_rad', math.nan))}</td>"
                f"<td>{num(e.get('efficiency_r'), '{:.3f}')}</td>"
                f"<td class={cls}>{num(ne.get('mean'), '{:.3f}')}</td>"
                f"<td>{num(ne.get('lo'), '{:.3f}')}-{num(ne.get('hi'), '{:.3f}')}</td>"
                f"<td>{e.get('n_failed', 0)}</td></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def render_html(results: dict, plots: list[dict]) -> str:
    """The self-contained page (plots embedded as base64 PNG ``<img class="plot">``)."""
    parts = [
        "<h1>basecal accuracy report: T_planned_actual vs sensor noise</h1>",
        _setup_html(results),
        "<h2>Findings</h2><ul>" + "".join(f"<li>{esc(s)}</li>" for s in summary_lines(results)) + "</ul>",
    ]
    if results["setup"].get("level") == "image":
        parts.append(
            "<p class=note><b>Image level.</b> Every trial rendered both sessions and ran the real extraction. "
            "The CRLB and the efficiencies use the measurement-level noise model (centroid one-sigma pixel_std, "
            "area one-sigma area_std_rel of the area); the extraction's own area error differs from it (more or "
            "less noise, and a bias), so efficiencies away from 1 measure the difference. Dotted lines: the "
            "measurement level at the same settings; the gap between the two is what the images and the "
            "extraction add.</p>")
    for k, sw in enumerate(results.get("sweeps", [])):
        parts.append(f"<h2>Sweep {k + 1}: {esc(sw.get('description', sw['param']))} "
                     f"({esc(sw['param'])}, {esc(sw.get('level'))} level)</h2>")
        head, rows = summary_table(results, k)
        parts.append(table(head, rows, left=len(head)) + "<div class=plots>")
        for p in (p for p in plots if p["sweep"] == k):
            parts.append(img_tag(p["png"], p["caption"]))
        parts.append("</div><h3>Table of figures</h3>")
        parts.append(_figures_table(results, sw))
    for sw in results.get("reference", []):
        parts.append(f"<h3>Measurement-level reference: {esc(sw['param'])}</h3>")
        parts.append(_figures_table(results, sw))
    return page("basecal accuracy report", parts)


def _strict(x):
    """NaN and infinities as null (strict JSON); tuples as lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        return _strict(x.item())
    return x


def write_report(results: dict, out_dir: str | os.PathLike) -> dict:
    """Write ``report.html``, ``results.csv``, ``results.json`` and the PNG plots.

    Parameters
    ----------
    results : dict
        ``SweepResults.data`` of :func:`synth.accuracy.montecarlo.run_sweeps`.
    out_dir : path-like
        Created when missing; files in it are replaced.

    Returns
    -------
    dict
        ``html``, ``csv``, ``json`` paths and ``plots`` (list of paths).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = make_plots(results, out)
    (out / "results.json").write_text(json.dumps(_strict(results), indent=1, allow_nan=False) + "\n")
    rows = results_rows(results)
    with open(out / "results.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in r.items()})
    (out / "report.html").write_text(render_html(results, plots), encoding="utf-8")
    return {"html": out / "report.html", "csv": out / "results.csv", "json": out / "results.json",
            "plots": [out / p["file"] for p in plots]}
