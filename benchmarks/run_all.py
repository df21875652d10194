"""Every benchmark, and one table of their figures: ``benchmarks/results.json`` (``make bench``).

Each benchmark script runs as a process of its own and writes
``benchmarks/results/NAME.json``; this script gathers their *figures* (each
with its unit, the peer or limit it is compared with, the ratio to it, and the
target, met or not), writes them all to ``benchmarks/results.json`` with the
machine, the commit and how long each benchmark took, and prints the table.
The scripts written before the table existed (accuracy, blob accuracy,
report, diagnose, model, blobs, generate) keep their own JSON; their figures
are read from it here (:data:`ADAPTERS`). A benchmark that fails or is absent
gets a row saying so; ``bench_estimators.py`` (the estimators against scipy's
``least_squares``, issue 9 item 3) is run when it exists.

The folders the speed benchmarks measure (2 x 50 frames, 640 x 480) are
generated once and shared. All figures are measured on this machine's CPU
cores (no GPU figure is required; one would be marked with its device).

Usage: .venv/bin/python benchmarks/run_all.py [--only a,b] [--skip a,b] [--quick] [--list]
       [--out benchmarks/results.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, ROOT, figure, machine, print_figures  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT = HERE / "results.json"


@dataclass(frozen=True)
class Bench:
    """A benchmark script: its results name, arguments (full and quick) and whether it takes ``--dataset``."""

    script: str
    result: str
    args: tuple = ()
    quick: tuple = ()
    dataset: bool = False
    timeout_s: float = 3600.0
    optional: bool = False
    extra: dict = field(default_factory=dict)


#: In the order they run (the speed figures first, on a quiet machine).
BENCHES = (
    Bench("bench_extract.py", "extract", dataset=True, quick=("--repeat", "2")),
    Bench("bench_run.py", "run", dataset=True, quick=("--repeat", "2")),
    Bench("bench_estimators.py", "estimators", optional=True, quick=("--quick",)),
    Bench("bench_scaling.py", "scaling", dataset=True, quick=("--frames", "100,400")),
    Bench("bench_render.py", "render", quick=("--points", "6", "--repeat", "1")),
    Bench("bench_blobs.py", "blobs", quick=("--repeat", "1")),
    Bench("bench_generate.py", "generate", quick=("--points", "6", "--repeat", "1")),
    Bench("bench_blob_accuracy.py", "blob_accuracy", quick=("--quick", "--draws", "3", "--repeat", "1")),
    Bench("accuracy.py", "accuracy", quick=("--seeds", "2")),
    Bench("bench_report.py", "report", quick=("--trials", "500", "--levels", "3", "--image-trials", "0",
                                             "--scheduler", "inprocess")),
    Bench("bench_diagnose.py", "diagnose", args=("--reduced",), quick=("--skip-suite",)),
    Bench("bench_model.py", "model", quick=("--points", "8", "--no-diagnose")),
)


# --------------------------------------------------------------------------- figures of the older scripts


def _blobs(d: dict) -> list[dict]:
    med = sorted(r["median_ms"] for r in d["rows"])[len(d["rows"]) // 2]
    return [figure("blobs: extraction of a demo image (thread CPU, median)", med, "ms",
                   target=("value", "<", d.get("target_ms", 10.0)))]


def _generate(d: dict) -> list[dict]:
    s = sorted(r["seconds"] for r in d["rows"])[len(d["rows"]) // 2]
    n = d["rows"][0]["frames"]
    return [figure(f"generate: a {n}-frame dataset in-process", s, "s", target=("value", "<", d.get("target_s", 30.0)))]


#: ``bench_blob_accuracy.py``'s figures at the start of issue 9's work (commit f4b149d): the issue asks
#: for them unchanged or better, so each is its own target.
BLOB_ACCURACY_BASELINE = {"flat": 0.09888463022694749, "spheres": 0.10473628375733622,
                          "renders": 0.3204861667832182, "renders_centroid": 0.024036017804656976}
#: "unchanged" is to rounding: the limb fit's compiled kernel (2234ef2) sums in another order than numpy
#: did, which moves these figures by ~1e-14 relative (the centroid's: 0.024036017804656976 ->
#: 0.02403601780465735); a worsening beyond 1e-9 relative is not rounding, and fails the target.
BLOB_ACCURACY_RTOL = 1e-9


def _blob_accuracy(d: dict) -> list[dict]:
    rows = d["rows"]
    base = {k: v * (1.0 + BLOB_ACCURACY_RTOL) for k, v in BLOB_ACCURACY_BASELINE.items()}

    def worst(sel, key):
        v = [abs(r[key]) for r in rows if sel(r) and r.get(key) is not None and math.isfinite(r[key])]
        return max(v) if v else math.nan

    flat = lambda r: r["look"].startswith("disc") and r["contrast"] == 100 and r["background"] == "flat"  # noqa: E731
    sph = lambda r: (r["look"] in ("sphere rim0", "sphere rim30", "sphere rim70") and r["R"] >= 12  # noqa: E731
                     and r["contrast"] == 100 and r["background"] == "flat")
    out = [
        figure("blob accuracy: flat discs, worst |area bias| (edge fit, contrast 100)", worst(flat, "edge_bias_pct"), "%",
               peer="the level area (the coverage moment)", peer_value=worst(flat, "level_bias_pct"),
               target=("value", "<=", base["flat"]), note="target: not worse than at f4b149d (to rounding, 1e-9 relative)"),
        figure("blob accuracy: Lambertian spheres R >= 12 px, worst |area bias| (edge fit)", worst(sph, "edge_bias_pct"),
               "%", peer="the level area", peer_value=worst(sph, "level_bias_pct"),
               target=("value", "<=", base["spheres"]), note="target: not worse than at f4b149d (to rounding, 1e-9 relative)"),
    ]
    for r in d.get("renders") or []:
        if r["method"] == "edge":
            lvl = next((x for x in d["renders"] if x["method"] == "level"), None)
            out.append(figure("blob accuracy: basecal renders, |area bias| (edge fit)", abs(r["area_bias_pct"]), "%",
                              peer="the level area", peer_value=abs(lvl["area_bias_pct"]) if lvl else None,
                              target=("value", "<=", base["renders"]), note="target: not worse than at f4b149d (to rounding, 1e-9 relative)"))
            out.append(figure("blob accuracy: basecal renders, centroid rms error (edge fit)", r["cen_rms_px"], "px",
                              peer="the half-level contour centroid",
                              peer_value=lvl["cen_rms_px"] if lvl else None,
                              target=("value", "<=", base["renders_centroid"]), note="target: not worse than at f4b149d (to rounding, 1e-9 relative)"))
    return out


def _accuracy(d: dict) -> list[dict]:
    by = {r["estimator"]: r for r in d["rows"]}
    t = d.get("targets", {})
    out = []
    if "fused [silhouette]" in by:
        f = by["fused [silhouette]"]
        out.append(figure("accuracy: fused median translation error", f["median_mm"], "mm",
                          target=("value", "<=", t.get("fused_mm", 0.3))))
        out.append(figure("accuracy: fused median rotation error", f["median_deg"], "deg",
                          target=("value", "<=", t.get("fused_deg", 0.05))))
    if "camera [silhouette]" in by:
        c = by["camera [silhouette]"]
        gn = by.get("camera [silhouette] paper GN")
        out.append(figure("accuracy: camera-only median translation error (silhouette depth)", c["median_mm"], "mm",
                          peer="the paper's Gauss-Newton", peer_value=gn["median_mm"] if gn else None,
                          target=("value", "<=", t.get("camera_mm", 3.0))))
        out.append(figure("accuracy: camera-only median rotation error (silhouette depth)", c["median_deg"], "deg",
                          peer="the paper's Gauss-Newton", peer_value=gn["median_deg"] if gn else None,
                          target=("value", "<=", t.get("camera_deg", 0.5))))
    return out


def _report(d: dict) -> list[dict]:
    out = [figure(f"report: sweep of {d['levels']} levels x {d['trials_per_level']} trials", d["wall_s"], "s",
                  target=("value", "<", d.get("target_s", 60.0)), note=f"scheduler {d.get('scheduler')}")]
    rows = d["rows"]
    for name in ("fused", "weighted"):
        key = f"{name}_t"
        if rows and key in rows[0]:
            worst = min(r[key] for r in rows)
            out.append(figure(f"report: {name} efficiency, translation (worst level)", worst, "CRLB/MSE",
                              peer="the Cramer-Rao bound", peer_value=1.0))
    return out


def _diagnose(d: dict) -> list[dict]:
    out = []
    if d.get("diagnose_2x32_wall_s") is not None:
        out.append(figure("diagnose: basecal diagnose on 2 x 32 frames", d["diagnose_2x32_wall_s"], "s",
                          target=("value", "<", d.get("diagnose_target_s", 180.0))))
    rows = [r for r in d.get("rows", []) if "ok" in r]
    if rows:
        ok = sum(bool(r["ok"]) for r in rows)
        out.append(figure("diagnose: withheld-effect suite cases meeting issue 13's targets", ok, "cases",
                          peer="cases", peer_value=len(rows), target=("ratio", ">=", 1.0)))
    return out


def _model(d: dict) -> list[dict]:
    rows = d.get("rows", [])
    t = d.get("targets", {})
    out = []
    if rows and "ok_true" in rows[0]:
        ok = sum(bool(r["ok_true"]) for r in rows)
        out.append(figure(f"model: effects brought back within {t.get('true', 1.5)}x by their true parameters", ok,
                          "effects", peer="effects", peer_value=len(rows), target=("ratio", ">=", 1.0)))
    fitted = [r for r in rows if "ok_fitted" in r]
    if fitted:
        ok = sum(bool(r["ok_fitted"]) for r in fitted)
        out.append(figure(f"model: effects brought back within {t.get('fitted', 2.0)}x by the diagnosis's fit", ok,
                          "effects", peer="effects", peer_value=len(fitted), target=("ratio", ">=", 1.0)))
    timing = d.get("timing") or {}
    port, pin = timing.get("port modelled"), timing.get("pinhole (nominal)")
    if port and pin and "total" in port and "total" in pin:
        # issue 15: the refractive model keeps basecal run under issue 9's 1 s (in-process: start-up excluded)
        out.append(figure("model: run_pipeline through a flat port, port modelled (2 x 50 frames, in-process)",
                          port["total"], "s", peer="the same folder, pinhole", peer_value=pin["total"],
                          target=("value", "<", 1.0)))
    return out


#: Figures of the scripts that do not write their own.
ADAPTERS = {"blobs": _blobs, "generate": _generate, "blob_accuracy": _blob_accuracy, "accuracy": _accuracy,
            "report": _report, "diagnose": _diagnose, "model": _model}


def figures_of(name: str, data: dict) -> list[dict]:
    """The figures of one benchmark's JSON: its own, else the adapter's; tagged with the benchmark."""
    figs = data.get("figures")
    if figs is None and name in ADAPTERS:
        figs = ADAPTERS[name](data)
    if figs is None:
        figs = [missing_figure(name, "ran, but its JSON has no figures")]
    return [{**f, "benchmark": name} for f in figs]


def missing_figure(name: str, why: str) -> dict:
    return {**figure(f"{name}: {why}", math.nan, ""), "benchmark": name}


# --------------------------------------------------------------------------- running


def run_bench(b: Bench, quick: bool, dataset: Path | None) -> tuple[dict, list[dict]]:
    """Run one script; its record (status, seconds) and its figures."""
    script = HERE / b.script
    rec = {"script": b.script, "args": list(b.quick if quick else b.args)}
    if not script.exists():
        why = f"see {b.script} (not yet written)" if b.optional else f"{b.script} missing"
        rec["status"] = "absent"
        return rec, [missing_figure(b.result, why)]
    if b.dataset and dataset is not None:
        rec["args"] += ["--dataset", str(dataset)]
    out = RESULTS / f"{b.result}.json"
    before = out.stat().st_mtime if out.exists() else None
    env = {**os.environ, "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}
    rec["load_average_before"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None  # a shared machine
    t0 = time.perf_counter()
    print(f"--- {b.script} {' '.join(rec['args'])}", flush=True)
    try:
        p = subprocess.run([sys.executable, str(script), *rec["args"]], cwd=str(ROOT), env=env, timeout=b.timeout_s)
        rc = p.returncode
    except subprocess.TimeoutExpired:
        rc = "timeout"
    rec["seconds"] = time.perf_counter() - t0
    fresh = out.exists() and (before is None or out.stat().st_mtime > before)
    if rc != 0 or not fresh:
        rec["status"] = f"failed ({rc})" if rc != 0 else "failed (no results written)"
        return rec, [missing_figure(b.result, rec["status"])]
    rec["status"] = "ok"
    return rec, figures_of(b.result, json.loads(out.read_text()))


def commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=str(ROOT), capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return None


def write_table(figs: list[dict], records: list[dict], path: Path, *, quick: bool, started: float) -> dict:
    """Write the one table (and what produced it) to ``path``; returns it."""
    body = {"benchmark": "all", "quick": quick, "commit": commit(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
            "seconds": time.time() - started, "machine": machine(), "benchmarks": records,
            "summary": {"figures": len(figs), "with_target": sum(f["met"] is not None for f in figs),
                        "met": sum(f["met"] is True for f in figs), "not_met": sum(f["met"] is False for f in figs)},
            "figures": figs}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(body, indent=1) + "\n")
    tmp.replace(path)
    return body


def merged(old: dict, records: list[dict], figs: list[dict]) -> tuple[list[dict], list[dict]]:
    """An earlier table's records and figures with those of the benchmarks run now put in their
    place (in :data:`BENCHES` order)."""
    ran = {r["script"] for r in records}
    by_script = {r["script"]: r for r in old.get("benchmarks", []) if r["script"] not in ran}
    by_script.update({r["script"]: r for r in records})
    results = {b.script: b.result for b in BENCHES}
    order = [b.script for b in BENCHES if b.script in by_script]
    new_figs = {}
    for f in figs:
        new_figs.setdefault(f.get("benchmark"), []).append(f)
    out_figs = []
    for script in order:
        name = results[script]
        out_figs += new_figs.get(name) if script in ran else [f for f in old.get("figures", [])
                                                             if f.get("benchmark") == name]
    return [by_script[s] for s in order], out_figs


def retable(chosen: list[Bench], out: Path) -> int:
    """The table from the benchmarks' JSON already written (after a change to the figures
    read from them); each benchmark's record is kept from ``out`` where it is there."""
    old = json.loads(out.read_text()) if out.exists() else {}
    recs = {r["script"]: r for r in old.get("benchmarks", [])}
    records, figs = [], []
    for b in chosen:
        path = RESULTS / f"{b.result}.json"
        rec = recs.get(b.script, {"script": b.script, "status": "not run here"})
        records.append(rec)
        if rec.get("status") == "ok" and path.exists():
            figs += figures_of(b.result, json.loads(path.read_text()))
        else:
            figs += [f for f in old.get("figures", []) if f.get("benchmark") == b.result] or \
                [missing_figure(b.result, rec.get("status", "absent"))]
    started = time.mktime(time.strptime(old["started"], "%Y-%m-%dT%H:%M:%S")) if "started" in old else time.time()
    body = write_table(figs, records, out, quick=bool(old.get("quick")), started=started)
    body["seconds"] = old.get("seconds", body["seconds"])
    out.write_text(json.dumps(body, indent=1) + "\n")
    print_figures(figs)
    s = body["summary"]
    print(f"{s['met']} of {s['with_target']} targets met; written {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", help="comma-separated results names (extract, run, ...) to run")
    ap.add_argument("--skip", help="comma-separated results names to leave out")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run; the figures are not the targets')")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    ap.add_argument("--update", action="store_true",
                    help="keep the other benchmarks' records and figures of --out, replacing those run now")
    ap.add_argument("--no-run", action="store_true",
                    help="run nothing: the table again from benchmarks/results/*.json (records kept from --out)")
    args = ap.parse_args(argv)
    if args.list:
        for b in BENCHES:
            print(f"{b.result:<14} {b.script:<24} {' '.join(b.args)}")
        return 0
    only = set(args.only.split(",")) if args.only else None
    skip = set(args.skip.split(",")) if args.skip else set()
    chosen = [b for b in BENCHES if (only is None or b.result in only) and b.result not in skip]
    started = time.time()
    records, figs = [], []
    if args.no_run:
        return retable(chosen, args.out)
    old = json.loads(args.out.read_text()) if args.update and args.out.exists() else {}
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    sys.path.insert(0, str(ROOT))
    with tempfile.TemporaryDirectory(prefix="basecal-bench-") as tmp:
        dataset = None
        if any(b.dataset for b in chosen):
            from synth.generate import GeneratorConfig, generate_to_folder

            dataset = Path(tmp) / "ds"
            generate_to_folder(dataset, GeneratorConfig(n_points=50, seed=11))
        for b in chosen:
            rec, f = run_bench(b, args.quick, dataset)
            records.append(rec)
            figs += f
            recs, fs = merged(old, records, figs)
            write_table(fs, recs, args.out, quick=args.quick, started=started)  # a partial table survives
    recs, fs = merged(old, records, figs)
    body = write_table(fs, recs, args.out, quick=args.quick, started=started)
    print()
    print(f"=== basecal benchmarks ({'quick' if args.quick else 'full'}; {body['machine']['cores_usable']} cores, "
          f"commit {(body['commit'] or '?')[:10]})")
    print_figures(body["figures"])
    s = body["summary"]
    print(f"{s['met']} of {s['with_target']} targets met; written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
