"""The dot-grid diagnosis as files: ``dotgrid.json`` and a self-contained ``report.html``.

The page embeds its plots as base64 PNG (no scripts, nothing fetched): the
held-out centroid residuals in the image before and after the camera model,
the area residual against the field radius, the depth error per image for
each model, the depth error against the target's tilt, and the gaps as each
effect of the verdict is added.  matplotlib is imported inside the plotting
functions (object-oriented API on the Agg canvas).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from pathlib import Path

import numpy as np

__all__ = ["PLOT_SIZE_PX", "PLOT_DPI", "summary_lines", "make_plots", "render_html", "write_report", "strict_json"]

#: Size of every plot, (width, height) px; the page shows them at this size.
PLOT_SIZE_PX = (640, 420)
PLOT_DPI = 80
_QUIVER_GAIN = 40.0  # residual arrows drawn this many times their length

_CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 24px; color: #222; max-width: 1320px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 28px; } h3 { font-size: 15px; }
table { border-collapse: collapse; margin: 8px 0 16px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th.l, td.l { text-align: left; }
tr.sel td { background: #eef6ee; }
td.yes { color: #a00; font-weight: 600; } td.no { color: #080; }
.plots { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0; } figcaption { font-size: 12px; color: #555; max-width: 640px; }
.note { color: #555; font-size: 13px; }
"""


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def strict_json(x):
    """NaN and infinities as null, numpy values as Python ones (strict JSON)."""
    return json.loads(json.dumps(x, default=_plain), parse_constant=lambda c: None)


def _f(x, fmt="{:.3g}") -> str:
    try:
        return fmt.format(x) if x is not None and math.isfinite(float(x)) else "-"
    except (TypeError, ValueError):
        return html.escape(str(x))


def _esc(x) -> str:
    return html.escape(str(x))


# --------------------------------------------------------------------------- findings
def summary_lines(d: dict) -> list[str]:
    """The findings in a few sentences (also printed by ``basecal dotgrid``)."""
    out = []
    st = {r["stage"]: r for r in d["stages"] if "gap" in r}
    imgs = d["images"]
    nom = [i["pnp_rms_px"]["nominal"] for i in imgs]
    out.append(f"{len(imgs)} image(s), {sum(i['dots_measured'] for i in imgs)} dots measured of "
               f"{sum(i['dots_found'] for i in imgs)} found"
               + (f"; {len(d['images_without_grid'])} image(s) without the grid" if d["images_without_grid"] else "")
               + ".")
    out.append(f"PnP reprojection RMS with the nominal camera: {min(nom):.2f} to {max(nom):.2f} px per image; "
               f"held-out over all images {st['centroid']['gap']:.3f} px (noise floor "
               f"{st['centroid']['noise_floor']:.3f} px).")
    dm = d["depth_models"]
    out.append(f"Depth from area against the PnP depth (nominal camera, radius fitted on other images): eq 17 "
               f"{dm['area_law']['depth_rms_mm']:.1f} mm RMS ({dm['area_law']['depth_rms_pct']:.1f} %), the tilted "
               f"disc {dm['disc']['depth_rms_mm']:.1f} mm ({dm['disc']['depth_rms_pct']:.1f} %).")
    fs = d.get("first_stage")
    out.append(f"The gap first shows at the {fs} stage." if fs else "No stage departs from its noise floor.")
    if d["verdict"]:
        steps = [s for s in d["steps"] if s["added"] and not s["added"].startswith("(")]
        parts = ", ".join(f"{s['added']} (depth {s['depth']:.1f} mm)" for s in steps)
        out.append(f"Modelled, in order: {parts}; depth RMS {d['steps'][0]['depth']:.1f} -> "
                   f"{d['steps'][-1]['depth']:.1f} mm on held-out data.")
    else:
        out.append("No candidate effect reduces the held-out gap enough to be kept.")
    un = d["unexplained"]
    out.append("Unexplained (share of the gap above the floor that remains): " + ", ".join(
        f"{k} {100 * v:.0f} %" for k, v in un.items()) + ".")
    pc = d.get("pose_consistency") or {}
    if pc.get("nominal") and pc.get("reference"):
        out.append(f"Robot poses (hand-eye): the target's position spreads {pc['nominal']['target_position_spread_mm']['rms']:.1f}"
                   f" mm RMS with the nominal camera, {pc['reference']['target_position_spread_mm']['rms']:.1f} mm with the "
                   f"reference camera.")
    return out


# --------------------------------------------------------------------------- plots
def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = PLOT_SIZE_PX
    fig = Figure(figsize=(w / PLOT_DPI, h / PLOT_DPI), dpi=PLOT_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _finish(fig, ax, xlabel: str, ylabel: str, title: str, zero: bool = True) -> bytes:
    if zero:
        ax.axhline(0.0, color="#888", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.legend(fontsize=9)
    return _png(fig)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=PLOT_DPI, metadata={"Software": None})
    return buf.getvalue()


def _quiver_plot(d: dict) -> bytes:
    fig = _figure()
    W, H = d["image_size"]
    axs = fig.subplots(1, 2, sharey=True)
    for ax, key, title in ((axs[0], "nominal", "nominal camera"), (axs[1], "final", "after the verdict")):
        v = np.asarray(d["residuals"][key]["centroid_uv_duv"], float).reshape(-1, 4)
        rms = float(np.sqrt(np.mean(np.sum(v[:, 2:] ** 2, axis=1)))) if len(v) else math.nan
        ax.quiver(v[:, 0], v[:, 1], v[:, 2], -v[:, 3], angles="xy", scale_units="xy", scale=1.0 / _QUIVER_GAIN,
                  width=0.003, color="#1f77b4")
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{title}: {rms:.3f} px RMS", fontsize=10)
        ax.set_xlabel("u (px)")
    axs[0].set_ylabel("v (px)")
    fig.suptitle(f"held-out PnP residuals, arrows x{_QUIVER_GAIN:g}", fontsize=11)
    return _png(fig)


def _area_plot(d: dict) -> bytes:
    fig = _figure()
    ax = fig.subplots()
    r = np.asarray(d["residuals"]["field_radius_px"], float)
    for key, colour, label in (("nominal", "#ff7f0e", "nominal (eq 17)"), ("final", "#1f77b4", "after the verdict")):
        a = 100.0 * np.asarray(d["residuals"][key]["area_log"], float)
        ax.scatter(r, a, s=6, alpha=0.5, color=colour, label=f"{label}: {np.sqrt(np.mean(a ** 2)):.2f} % RMS")
    return _finish(fig, ax, "distance of the dot from the image centre (px)", "log(A measured / A model) (%)",
                   "area residual of the held-out dots against the field radius")


def _depth_bars(d: dict) -> bytes:
    fig = _figure()
    ax = fig.subplots()
    names = [i["image"].split("/")[-1] for i in d["images"]]
    x = np.arange(len(names))
    series = (("area_law", "eq 17 (nominal camera)", "#ff7f0e"), ("disc", "tilted disc (nominal camera)", "#2ca02c"),
              ("final", "after the verdict", "#1f77b4"))
    w = 0.27
    for j, (key, label, colour) in enumerate(series):
        ax.bar(x + (j - 1) * w, [i["depth_error_mm"][key]["rms"] for i in d["images"]], w, label=label, color=colour)
    ax.set_xticks(x, names, rotation=60, fontsize=8)
    return _finish(fig, ax, "", "depth error RMS (mm)", "depth from area against the PnP depth, per image (held out)",
                   zero=False)


def _tilt_plot(d: dict) -> bytes:
    fig = _figure()
    ax = fig.subplots()
    tilt = np.array([i["tilt_deg"] for i in d["images"]])
    for key, label, colour, m in (("area_law", "eq 17", "#ff7f0e", "o"), ("disc", "tilted disc", "#2ca02c", "s"),
                                  ("final", "after the verdict", "#1f77b4", "D")):
        ax.scatter(tilt, [i["depth_error_mm"][key]["mean"] for i in d["images"]], label=label, color=colour, marker=m)
    return _finish(fig, ax, "tilt of the target from facing the camera (deg)", "mean depth error of the image (mm)",
                   "depth bias against tilt: eq 17 ignores the foreshortening")


def _steps_plot(d: dict) -> bytes:
    fig = _figure()
    axs = fig.subplots(1, 3)
    steps = d["steps"]
    labels = ["nominal"] + [(s["added"] if not s["added"].startswith("(") else "reference") for s in steps[1:]]
    x = np.arange(len(steps))
    floors = d["noise_floors"]
    for ax, key, unit in ((axs[0], "centroid", "px"), (axs[1], "area", "%"), (axs[2], "depth", "mm")):
        ax.plot(x, [s[key] for s in steps], "o-", color="#1f77b4")
        ax.axhline(floors[key], color="#d62728", lw=0.8, ls="--", label="noise floor")
        ax.set_xticks(x, labels, rotation=70, fontsize=7)
        ax.set_title(f"{key} ({unit})", fontsize=10)
        ax.set_ylim(bottom=0)
    axs[0].legend(fontsize=8)
    fig.suptitle("held-out gap as each effect is modelled", fontsize=11)
    return _png(fig)


def make_plots(d: dict) -> list[dict]:
    """The plots: ``[{file, caption, png}]``."""
    return [
        {"file": "centroid_residuals.png", "png": _quiver_plot(d),
         "caption": "Held-out PnP residuals (each image's pose its own, the camera fitted on the other images): "
                    "the nominal camera, and the camera of the verdict."},
        {"file": "area_vs_field.png", "png": _area_plot(d),
         "caption": "Area residual of every held-out dot against its distance from the image centre."},
        {"file": "depth_per_image.png", "png": _depth_bars(d),
         "caption": "Depth error RMS per image: eq 17 and the tilted disc with the nominal camera (against the "
                    "nominal PnP depth), and the model of the verdict (against the reference)."},
        {"file": "depth_vs_tilt.png", "png": _tilt_plot(d),
         "caption": "Mean depth error of each image against the target's tilt."},
        {"file": "gap_steps.png", "png": _steps_plot(d),
         "caption": "The held-out gap at each stage as the verdict's effects are added (dashed: noise floor)."},
    ]


# --------------------------------------------------------------------------- the page
def _table(head: list[str], rows: list[list[str]], left=1, classes: list[str] | None = None) -> str:
    """An HTML table; ``left``: the number of leading left-aligned columns, or a set of their indices."""
    lefts = set(range(left)) if isinstance(left, int) else set(left)
    th = "".join(f"<th class=l>{_esc(h)}</th>" if j in lefts else f"<th>{_esc(h)}</th>" for j, h in enumerate(head))
    body = []
    for k, r in enumerate(rows):
        cls = f" class={classes[k]}" if classes and classes[k] else ""
        tds = "".join(f"<td class=l>{c}</td>" if j in lefts else f"<td>{c}</td>" for j, c in enumerate(r))
        body.append(f"<tr{cls}>{tds}</tr>")
    return f"<table><tr>{th}</tr>{''.join(body)}</table>"


def _stage_table(d: dict) -> str:
    rows = []
    for r in d["stages"]:
        if "gap" in r:
            sig = "yes" if r["significant"] else "no"
            rows.append([_esc(r["stage"]), "held-out RMS", _f(r["gap"], "{:.4g}"), _esc(r["unit"]),
                         _f(r["noise_floor"], "{:.3g}"), _f(r["ratio"], "{:.1f}"), f"<span class={sig}>{sig}</span>",
                         _f(r["gap_after"], "{:.4g}"), _f(100 * d["unexplained"][r["stage"]], "{:.0f} %"),
                         _esc(_STAGE_NOTES.get(r["stage"], ""))])
        else:
            sig = "-" if r.get("significant") is None else ("yes" if r["significant"] else "no")
            rows.append([_esc(r["stage"]), _esc(r["statistic"]), _f(r["value"], "{:.4g}"), _esc(r["unit"]),
                         "-" if r.get("nominal") is None else _f(r["nominal"]), "-", sig, "-", "-", _esc(r["note"])])
    return _table(["stage", "statistic", "gap / value", "unit", "noise floor / nominal", "ratio", "significant",
                   "after the verdict", "unexplained", "what"], rows, left={0, 1, 9})


_STAGE_NOTES = {
    "centroid": "PnP reprojection residual length of the held-out images (each its own pose)",
    "area": "log(A measured / A model) of the held-out dots, the model at the reference pose",
    "depth": "depth from area minus the reference depth, held-out dots",
}


def _params(p: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in p.items())


def _candidates_table(d: dict) -> str:
    rows, cls = [], []
    for c in d["candidates"]:
        own = {k: v for k, v in c["params"].items() if k in c.get("fits", ()) or k == "radius_mm"}
        rows.append([_esc(c["effect"]), _esc(c["stage"]), _esc(_params(own)), _f(c["gap_before"], "{:.4g}"),
                     _f(c["gap_after"], "{:.4g}"), _f(100 * c["shrink"], "{:.0f} %"), _f(c["score"], "{:.1f}")])
        cls.append("sel" if c["effect"] in d["verdict"] else "")
    return _table(["effect (alone, on the nominal model)", "stage", "fitted (median over folds)", "gap before",
                   "gap after", "held-out shrink", "score"], rows, left=3, classes=cls)


def _steps_table(d: dict) -> str:
    rows = [[_esc(s["added"] or "nominal model"), _f(s["centroid"], "{:.3f}"), _f(s["area"], "{:.2f}"),
             _f(s["depth"], "{:.1f}"), _f(s["depth_relative_pct"], "{:.2f}"), _esc(_params(s["params"]))]
            for s in d["steps"]]
    return _table(["modelled (cumulative)", "centroid (px)", "area (%)", "depth (mm)", "depth (%)", "fitted"], rows,
                  left=1)


def _images_table(d: dict) -> str:
    rows = []
    for i in d["images"]:
        de = i["depth_error_mm"]
        rej = ", ".join(f"{k} {v}" for k, v in i["rejected"].items()) or "-"
        rows.append([_esc(i["image"]), f"{i['dots_measured']}/{i['dots_found']}", _esc(rej), _f(i["tilt_deg"], "{:.1f}"),
                     _f(i["depth_mm"], "{:.0f}"), _f(i["dot_radius_px"], "{:.2f}"), _f(i["edge_blur_px"], "{:.2f}"),
                     _f(i["pnp_rms_px"]["nominal"], "{:.3f}"), _f(i["pnp_rms_px"]["distortion"], "{:.3f}"),
                     _f(i["pnp_rms_px"]["reference"], "{:.3f}"), _f(de["area_law"]["rms"], "{:.1f}"),
                     _f(de["disc"]["rms"], "{:.1f}"), _f(de["final"]["rms"], "{:.1f}")])
    return _table(["image", "dots", "rejected", "tilt (deg)", "depth (mm)", "dot radius (px)", "edge blur (px)",
                   "PnP RMS nominal (px)", "PnP RMS + distortion (px)", "PnP RMS reference (px)",
                   "depth err. eq 17 (mm)", "depth err. disc (mm)", "depth err. verdict (mm)"], rows, left=3)


def _setup(d: dict) -> str:
    K = np.asarray(d["camera"]["nominal"]["K"])
    ref = d["camera"]["reference"]
    Kr, dr = np.asarray(ref["K"]), ref["dist"]
    g = d["grid"]
    rows = [
        ("folder", d["folder"]),
        ("grid", f"{g['rows']} x {g['cols']} dots, {g['spacing_mm']:g} mm apart; the large dot is the origin"),
        ("images", f"{d['n_images']} of {d['image_size'][0]} x {d['image_size'][1]} px; held out: {d['held_out']}"),
        ("nominal camera", f"fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f} px, distortion "
                           + ", ".join(f"{v:.3g}" for v in d["camera"]["nominal"]["dist"])),
        ("reference camera", f"{ref['label']}: fx {Kr[0, 0]:.1f}, fy {Kr[1, 1]:.1f}, cx {Kr[0, 2]:.1f}, cy "
                             f"{Kr[1, 2]:.1f} px; k1, k2, p1, p2, k3 = " + ", ".join(f"{v:.4g}" for v in dr)),
        ("noise floors", ", ".join(f"{k} {v:.3g}" for k, v in d["noise_floors"].items())
         + " (px, %, mm: the extractor on synthetic dots of each image's size, blur, contrast and noise)"),
    ]
    return "<table>" + "".join(f"<tr><th class=l>{_esc(k)}</th><td class=l>{_esc(v)}</td></tr>" for k, v in rows) + \
        "</table>"


def render_html(d: dict, plots: list[dict]) -> str:
    """The self-contained page (plots embedded as base64 PNG ``<img class=plot>``)."""
    w, h = PLOT_SIZE_PX
    dm = d["depth_models"]
    parts = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8>",
        "<title>basecal dotgrid: the camera stage on real photographs</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>basecal dotgrid: dots, PnP reference, depth from area, and where the model departs</h1>",
        "<h2>Findings</h2><ul>" + "".join(f"<li>{_esc(s)}</li>" for s in summary_lines(d)) + "</ul>",
        "<h2>Set-up</h2>", _setup(d),
        "<h2>Stages</h2>", _stage_table(d),
        "<p class=note>Gaps are held-out RMS over all dots of all images (leave one image out; one image: two folds "
        "of alternate dots). Significant: the ratio passes a 0.1 % chi-square test and 1.5. Unexplained: the share "
        "of the stage's gap above its floor that remains after the verdict's effects.</p>",
        "<h2>Candidate effects</h2>", _candidates_table(d),
        "<p class=note>Each candidate alone on the nominal model, fitted on the training images and scored on the "
        "held-out ones; score = n ln(gap before<sup>2</sup> / gap after<sup>2</sup>) - k ln(n train). Shaded: in the "
        "verdict (built greedily, stage by stage, while a candidate removes at least 5 % of the remaining excess).</p>",
        "<h2>As each effect is modelled</h2>", _steps_table(d),
        "<h2>Depth from area (item 3: nominal camera, against the nominal PnP depth)</h2>",
        _table(["model", "depth RMS (mm)", "depth mean (mm)", "depth RMS (%)", "area RMS (%)", "radius (mm)"],
               [[_esc(name), _f(m["depth_rms_mm"], "{:.1f}"), _f(m["depth_mean_mm"], "{:+.1f}"),
                 _f(m["depth_rms_pct"], "{:.2f}"), _f(m["area_rms_pct"], "{:.2f}"), _f(m["radius_mm"], "{:.3f}")]
                for name, m in (("eq 17 (area law)", dm["area_law"]), ("tilted disc", dm["disc"]))]),
        "<h2>Per image</h2>", _images_table(d),
        "<h2>Plots</h2><div class=plots>",
    ]
    for p in plots:
        b64 = base64.b64encode(p["png"]).decode("ascii")
        parts.append(f"<figure><img class=plot width={w} height={h} alt=\"{_esc(p['caption'])}\" "
                     f"src=\"data:image/png;base64,{b64}\"><figcaption>{_esc(p['caption'])}</figcaption></figure>")
    parts.append("</div>")
    pc = d.get("pose_consistency") or {}
    if pc.get("nominal"):
        parts.append("<h2>Robot poses</h2><p>Hand-eye (cv2.calibrateHandEye, Park) from the flange poses and each "
                     "image's PnP pose; the spread of the target's position in the base frame measures how well "
                     "camera, PnP and robot agree.</p>")
        parts.append(_table(["camera", "images", "spread RMS (mm)", "spread max (mm)"], [
            [_esc(k), str(v["n_images"]), _f(v["target_position_spread_mm"]["rms"], "{:.2f}"),
             _f(v["target_position_spread_mm"]["max"], "{:.2f}")] for k, v in pc.items() if v]))
    if d["images_without_grid"]:
        parts.append("<h2>Images without the grid</h2><ul>" + "".join(
            f"<li>{_esc(x['reason'])}</li>" for x in d["images_without_grid"]) + "</ul>")
    if d.get("notes"):
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{_esc(n)}</li>" for n in d["notes"]) + "</ul>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(d: dict, out_dir: str | os.PathLike) -> dict:
    """Write ``dotgrid.json``, ``report.html`` and the plots' PNG files.

    Parameters
    ----------
    d : dict
        :func:`synth.diagnosis.dotgrid.diagnose`'s result.
    out_dir : path-like
        Created when missing; files in it are replaced.

    Returns
    -------
    dict
        ``json``, ``html`` and ``plots`` paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = make_plots(d)
    for p in plots:
        (out / p["file"]).write_bytes(p["png"])
    (out / "dotgrid.json").write_text(json.dumps(strict_json(d), indent=1, allow_nan=False) + "\n")
    (out / "report.html").write_text(render_html(d, plots), encoding="utf-8")
    return {"json": out / "dotgrid.json", "html": out / "report.html", "plots": [out / p["file"] for p in plots]}
