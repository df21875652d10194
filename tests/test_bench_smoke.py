"""The benchmark table's writer (benchmarks/_common.py, benchmarks/run_all.py): figures, ratios,
targets met or not, the older scripts' figures read from their JSON, absent benchmarks. No timing
is asserted here: speed targets live in the benchmarks themselves."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import _common  # noqa: E402
import run_all  # noqa: E402


def test_figure_ratio_and_targets():
    f = _common.figure("x", 2.6, "s", peer="decode", peer_value=2.0, target=("ratio", "<=", 1.3))
    assert f["ratio"] == pytest.approx(1.3)
    assert f["met"] is True
    assert f["target"]["text"] == "ratio <= 1.3"
    g = _common.figure("y", 1.2, "s", target=("value", "<", 1.0))
    assert g["met"] is False and g["ratio"] is None and g["target"]["text"] == "< 1 s"
    h = _common.figure("z", 3.0, "cases", peer_value=3.0, target=("ratio", ">=", 1.0))
    assert h["met"] is True
    assert _common.figure("r", 5.0, "ms")["met"] is None  # reported only


def test_figure_unmeasured_is_neither_met_nor_missed():
    f = _common.figure("n", math.nan, "s", target=("value", "<", 1.0))
    assert f["met"] is None
    f = _common.figure("n", 1.0, "s", peer_value=0.0, target=("ratio", "<=", 1.0))
    assert f["ratio"] is None and f["met"] is None


def test_figure_refuses_a_bad_target():
    with pytest.raises(ValueError, match="target"):
        _common.figure("x", 1.0, "s", target=("speed", "<=", 1.0))
    with pytest.raises(ValueError, match="target"):
        _common.figure("x", 1.0, "s", target=("value", "=<", 1.0))


def test_adapters_read_the_older_scripts_json():
    acc = {"rows": [{"estimator": "fused [silhouette]", "median_mm": 0.05, "median_deg": 0.01},
                    {"estimator": "camera [silhouette]", "median_mm": 0.8, "median_deg": 0.2},
                    {"estimator": "camera [silhouette] paper GN", "median_mm": 1.0, "median_deg": 0.25}],
           "targets": {"fused_mm": 0.3, "fused_deg": 0.05, "camera_mm": 3.0, "camera_deg": 0.5}}
    figs = run_all.figures_of("accuracy", acc)
    assert [f["met"] for f in figs] == [True, True, True, True]
    assert figs[2]["ratio"] == pytest.approx(0.8) and all(f["benchmark"] == "accuracy" for f in figs)
    model = {"rows": [{"ok_true": True, "ok_fitted": False}, {"ok_true": True, "ok_fitted": True}],
             "targets": {"true": 1.5, "fitted": 2.0}}
    true, fitted = run_all.figures_of("model", model)
    assert true["met"] is True and fitted["met"] is False and fitted["ratio"] == pytest.approx(0.5)


def test_own_figures_win_and_unknown_json_is_flagged():
    own = [_common.figure("a", 1.0, "s")]
    assert run_all.figures_of("extract", {"figures": own})[0]["name"] == "a"
    (flag,) = run_all.figures_of("mystery", {"rows": []})
    assert "no figures" in flag["name"] and flag["met"] is None


def test_absent_benchmark_gets_a_row(tmp_path):
    rec, (fig,) = run_all.run_bench(run_all.Bench("bench_not_there.py", "estimators", optional=True), False, None)
    assert rec["status"] == "absent"
    assert fig["name"] == "estimators: see bench_not_there.py (not yet written)"


def test_table_written_with_summary(tmp_path, capsys):
    figs = [{**_common.figure("a", 1.0, "s", target=("value", "<", 2.0)), "benchmark": "x"},
            {**_common.figure("b", 3.0, "s", target=("value", "<", 2.0)), "benchmark": "x"},
            {**_common.figure("c", 3.0, "ms"), "benchmark": "y"}]
    out = tmp_path / "results.json"
    body = run_all.write_table(figs, [{"script": "x", "status": "ok"}], out, quick=True, started=0.0)
    assert body["summary"] == {"figures": 3, "with_target": 2, "met": 1, "not_met": 1}
    again = json.loads(out.read_text())
    assert again["figures"] == figs and again["quick"] is True
    _common.print_figures(figs)
    text = capsys.readouterr().out
    assert "NO" in text and "yes" in text and "reported" in text


def test_update_replaces_only_the_benchmarks_run():
    old = {"benchmarks": [{"script": "bench_extract.py", "status": "ok", "seconds": 1.0},
                          {"script": "bench_run.py", "status": "ok", "seconds": 2.0}],
           "figures": [{**_common.figure("e", 1.0, "s"), "benchmark": "extract"},
                       {**_common.figure("r", 2.0, "s"), "benchmark": "run"}]}
    recs, figs = run_all.merged(old, [{"script": "bench_run.py", "status": "ok", "seconds": 3.0}],
                                [{**_common.figure("r2", 3.0, "s"), "benchmark": "run"}])
    assert [r["seconds"] for r in recs] == [1.0, 3.0]
    assert [f["name"] for f in figs] == ["e", "r2"]


def test_main_writes_and_updates_the_table(tmp_path, monkeypatch):
    # only an absent script is chosen: nothing runs, the table still gets its row
    monkeypatch.setattr(run_all, "BENCHES", (run_all.Bench("bench_not_there.py", "estimators", optional=True),))
    out = tmp_path / "results.json"
    out.write_text(json.dumps({"benchmarks": [{"script": "bench_run.py", "status": "ok"}],
                               "figures": [{**_common.figure("r", 2.0, "s"), "benchmark": "run"}]}))
    assert run_all.main(["--only", "estimators", "--out", str(out), "--update"]) == 0
    body = json.loads(out.read_text())
    assert [r["status"] for r in body["benchmarks"]] == ["absent"]  # bench_run.py is no longer a benchmark here
    assert body["figures"][0]["name"].startswith("estimators: see bench_not_there.py")
    assert run_all.main(["--out", str(out)]) == 0
    assert json.loads(out.read_text())["summary"]["figures"] == 1
