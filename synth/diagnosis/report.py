"""The diagnosis report: ``report.html`` (self-contained), ``diagnosis.json`` and the fitted effects file.

The page: the verdict in one paragraph; the stage table (gap, noise floor,
ratio, significance, before and after the verdict's effects); the image
residuals as quiver plots before and after; the area residuals against the
field radius; the candidates' ranking; the camera-only transform before and
after against the encoder-only one.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from synth.diagnosis.forward import RigModel, predict_blobs
from synth.effects import effects_to_json
from synth.htmlpage import canvas, esc, img_tag, num, page, png_bytes, table

__all__ = ["write_diagnosis", "summary_lines", "render_html", "make_plots"]


def _strict(x):
    """NaN and infinities as null (strict JSON); numpy scalars and arrays as Python."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    if isinstance(x, np.ndarray):
        return _strict(x.tolist())
    if isinstance(x, np.generic):
        return _strict(x.item())
    return x


def summary_lines(d) -> list[str]:
    """The diagnosis in a few lines (what ``basecal diagnose`` prints)."""
    if d.first_stage is None:
        return ["no gap: every stage agrees with the nominal simulator within its noise floor"]
    g = next(s for s in d.stages if s.stage == d.first_stage)
    out = [f"the gap lies in the {g.chain} chain, first at stage '{g.stage}': {g.gap:.3g} {g.unit} against a noise "
           f"floor of {g.noise_floor:.3g} {g.unit} ({g.ratio:.1f}x)"]
    if d.verdict:
        v = d.verdict[0]
        params = ", ".join(f"{k}={val:.4g}" for e in v.fit.effects for k, val in e.values().items())
        out.append(f"cause: {v.fit.name} ({params}); held-out {v.stage} gap {v.gap_before:.3g} -> {v.gap_after:.3g} "
                   f"(shrink {v.shrink:.0%}); unexplained {d.unexplained:.0%}")
    else:
        best = d.candidates[0] if d.candidates else None
        out.append("no candidate of the vocabulary explains it: unexplained" +
                   (f" (best: {best.fit.name}, shrink {best.shrink:.0%}, score {best.fit.score:.1f})" if best else ""))
    t = d.transform
    if t.get("camera_after") is not None:
        out.append(f"camera-only against encoder-only: {t['camera_before_sigma']:.1f} sigma before, "
                   f"{t['camera_after_sigma']:.1f} sigma after the verdict's effects")
    return out


def _quiver(ax, uv, d, title, scale):
    ax.quiver(uv[:, 0], uv[:, 1], d[:, 0], d[:, 1], angles="xy", scale_units="xy", scale=1.0 / scale, width=0.004,
              color="#d62728")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("u px", fontsize=9)
    ax.set_ylabel("v px", fontsize=9)
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")


def make_plots(d, obs, rig: RigModel) -> list[dict]:
    """The report's plots as ``{"caption", "png"}``."""
    nominal = predict_blobs(rig, obs.joints)
    after = predict_blobs(rig.with_effects(d.effects()), obs.joints) if d.verdict else None
    d0 = obs.uv - nominal.centroid_uv
    mx = float(np.percentile(np.linalg.norm(d0, axis=1), 90)) or 1.0
    scale = 40.0 / mx  # the 90th percentile residual is drawn 40 px long
    plots = []
    fig = canvas()
    ax = fig.add_subplot(1, 2, 1)
    _quiver(ax, obs.uv, d0, f"before: measured - nominal (x{scale:.0f})", scale)
    ax2 = fig.add_subplot(1, 2, 2)
    if after is not None:
        _quiver(ax2, obs.uv, obs.uv - after.centroid_uv, f"after {d.verdict[0].fit.name} (x{scale:.0f})", scale)
    else:
        ax2.text(0.5, 0.5, "no verdict", ha="center", va="center", transform=ax2.transAxes)
        ax2.set_axis_off()
    fig.tight_layout()
    plots.append({"caption": "Centroid residuals in the image, arrows magnified by the factor in each title",
                  "png": png_bytes(fig)})
    fig = canvas()
    ax = fig.add_subplot(1, 1, 1)
    K = rig.camera.K
    r = np.hypot(obs.uv[:, 0] - K[0, 2], obs.uv[:, 1] - K[1, 2])
    ax.plot(r, 100 * (obs.area / nominal.area_px2 - 1), "o", ms=4, label="before (nominal)", color="#1f77b4")
    if after is not None:
        ax.plot(r, 100 * (obs.area / after.area_px2 - 1), "s", ms=4, label="after", color="#2ca02c")
    ax.axhline(0, color="#888", lw=0.8)
    ax.set_xlabel("distance from the principal point, px")
    ax.set_ylabel("area residual, %")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    plots.append({"caption": "Area residuals (measured / predicted - 1) against the field radius", "png": png_bytes(fig)})
    fig = canvas()
    ax = fig.add_subplot(1, 1, 1)
    names = [g.stage for g in d.stages]
    ax.bar(np.arange(len(names)) - 0.2, [g.ratio for g in d.stages], 0.4, label="before", color="#1f77b4")
    if d.after:
        ax.bar(np.arange(len(d.after)) + 0.2, [g.ratio for g in d.after], 0.4, label="after", color="#2ca02c")
    ax.axhline(1.0, color="#888", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(names)))
    ax.set_xticklabels(names, fontsize=8, rotation=20)
    ax.set_ylabel("gap / noise floor")
    ax.legend(fontsize=8)
    fig.tight_layout()
    plots.append({"caption": "Each stage's gap over its noise floor (1: as the nominal simulator predicts)",
                  "png": png_bytes(fig)})
    fig = canvas()
    ax = fig.add_subplot(1, 1, 1)
    cands = d.candidates[:10]
    ax.barh(np.arange(len(cands))[::-1], [max(c.fit.score, 1e-3) for c in cands],
            color=["#2ca02c" if c.credible else "#bbb" for c in cands])
    ax.set_yticks(np.arange(len(cands))[::-1])
    ax.set_yticklabels([c.fit.name for c in cands], fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("held-out score (cost saved beyond the BIC penalty); green: credible")
    fig.tight_layout()
    plots.append({"caption": "Candidates ranked by held-out score", "png": png_bytes(fig)})
    return plots


def render_html(d, plots: list[dict]) -> str:
    body = ["<h1>basecal diagnosis: where the model and the recording disagree</h1>",
            f"<p class=note>dataset: {esc(d.run.dataset)}</p>",
            "<h2>Verdict</h2><ul>" + "".join(f"<li>{esc(s)}</li>" for s in summary_lines(d)) + "</ul>"]
    after = {g.stage: g for g in d.after}
    rows = []
    for g in d.stages:
        a = after.get(g.stage)
        rows.append([g.stage, g.chain, g.unit, num(g.gap), num(g.noise_floor), num(g.ratio, "{:.2f}"),
                     "yes" if g.significant else "no", num(a.gap) if a else "-", num(a.ratio, "{:.2f}") if a else "-",
                     ("held out" if a.heldout else "in-sample") if a else "-"])
    body.append("<h2>Stages</h2>" + table(["stage", "chain", "unit", "gap", "noise floor", "ratio", "significant",
                                            "gap after", "ratio after", "after measured"], rows, left=3))
    body.append("<div class=plots>" + "".join(img_tag(p["png"], p["caption"]) for p in plots) + "</div>")
    rows = [[c.fit.name, ", ".join(f"{k}={v:.4g}" for e in c.fit.effects for k, v in e.values().items()), c.stage,
             num(c.gap_before), num(c.gap_after), num(c.shrink, "{:.2f}"), num(c.fit.score, "{:.1f}"),
             "yes" if c.credible else "no"] for c in d.candidates]
    body.append("<h2>Candidates (held-out, best first)</h2>" + table(
        ["effect", "fitted parameters", "stage", "gap before", "gap after", "shrink", "score", "credible"], rows, 2))
    t = d.transform
    trows = [[k, num(v)] for k, v in t.items() if isinstance(v, (int, float))]
    if trows:
        body.append("<h2>Camera-only transform against the encoder-only one</h2>" + table(["figure", "value"], trows))
    if d.notes:
        body.append("<h2>Notes</h2><ul>" + "".join(f"<li>{esc(n)}</li>" for n in d.notes) + "</ul>")
    return page("basecal diagnosis", body)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_diagnosis(d, obs, rig: RigModel, out_dir: str | os.PathLike) -> dict:
    """Write ``diagnosis.json``, ``report.html`` and ``effects.json`` (the verdict's fitted effects,
    for ``basecal generate --effects`` and ``basecal run --model``); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "diagnosis.json", "html": out / "report.html", "effects": out / "effects.json"}
    _atomic_write(paths["json"], (json.dumps(_strict(d.to_json()), indent=1, allow_nan=False) + "\n").encode())
    _atomic_write(paths["effects"], (json.dumps(effects_to_json(d.effects()), indent=1) + "\n").encode())
    _atomic_write(paths["html"], render_html(d, make_plots(d, obs, rig)).encode("utf-8"))
    return paths
