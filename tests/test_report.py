"""The accuracy report: files, CLI, and the page as a person sees it (headless Chromium)."""

import argparse
import base64
import csv
import json
import re
from pathlib import Path

import pytest
from browser import require_chromium, shown_plots

from synth.accuracy import report
from synth.app.report_cmd import add_report_parser
from synth.accuracy import montecarlo as mc

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"

SWEEPS = [mc.parse_sweep("pixel_std=0.1:3:3"), mc.parse_points("6,18")]


@pytest.fixture(scope="module")
def results():
    return mc.run_sweeps(mc.preset_rig("default"), SWEEPS, trials=300, seed=1).data


@pytest.fixture(scope="module")
def written(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, report.write_report(results, out)


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_files_tables_and_self_contained_page(results, written):
    out, paths = written
    n_plots = 4 * len(SWEEPS)
    assert len(paths["plots"]) == n_plots and all(p.is_file() for p in paths["plots"])
    for p in paths["plots"]:
        assert _png_size(p.read_bytes()) == report.PLOT_SIZE_PX
    # CSV: every level of every sweep, every estimator
    rows = list(csv.DictReader(open(paths["csv"])))
    assert len(rows) == sum(len(s.values) for s in SWEEPS) * len(mc.ESTIMATORS)
    assert set(rows[0]) == set(report.CSV_COLUMNS)
    assert {r["estimator"] for r in rows} == set(mc.ESTIMATORS)
    # strict JSON, same content
    data = json.loads(paths["json"].read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert data["setup"]["trials"] == 300 and len(data["sweeps"]) == len(SWEEPS)
    # one self-contained page: every plot embedded, nothing fetched
    html = paths["html"].read_text()
    imgs = re.findall(r'<img class=plot width=(\d+) height=(\d+) alt="[^"]*" src="data:image/png;base64,([^"]+)"',
                      html)
    assert len(imgs) == n_plots
    for w, h, b64 in imgs:
        assert (int(w), int(h)) == report.PLOT_SIZE_PX == _png_size(base64.b64decode(b64))
    assert not re.search(r'(src|href)="(https?:|//|file:)', html)
    for needle in ("Set-up", "Findings", "Table of figures", "CRLB", "NEES", "closed form"):
        assert needle in html


def test_findings_quote_the_shortfall_of_the_closed_form(results):
    lines = report.summary_lines(results)
    assert any("unweighted closed form" in s and "falls short" in s for s in lines)
    assert any("fused RMSE below both" in s for s in lines)
    head, rows = report.efficiency_table(results, 0, "t")
    assert head[1:] == list(mc.ESTIMATORS) and len(rows) == 3


def _parser():
    p = argparse.ArgumentParser(prog="basecal")
    add_report_parser(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_writes_the_report_and_is_quiet_off_a_terminal(tmp_path, capsys):
    out = tmp_path / "r"
    args = _parser().parse_args(["report", "--sweep", "pixel_std=0.3,1", "--points", "6,18", "--trials", "60",
                                 "--scheduler", "inprocess", "--seed", "3", "--out", str(out)])
    assert args.func(args) == 0
    cap = capsys.readouterr()
    assert cap.err == ""  # no progress bar when stderr is not a terminal
    assert "efficiency" in cap.out and "report written to" in cap.out
    for f in ("report.html", "results.csv", "results.json"):
        assert (out / f).is_file()
    args = _parser().parse_args(["report", "--sweep", "joint_std=1e-4,1e-3", "--trials", "30", "--quiet",
                                 "--scheduler", "inprocess", "--out", str(tmp_path / "q")])
    assert args.func(args) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    for bad in (["--sweep", "pixel_std=0:1:3"], ["--preset", "nope"], ["--sweep", "image_noise_std=0.01"]):
        a = _parser().parse_args(["report", *bad, "--trials", "5", "--scheduler", "inprocess",
                                  "--out", str(tmp_path / "x")])
        with pytest.raises(ValueError):
            a.func(a)


def test_cli_progress_bar_on_a_terminal_only(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    argv = ["report", "--sweep", "pixel_std=0.5", "--trials", "40", "--chunk-size", "10", "--scheduler",
            "inprocess", "--out", str(tmp_path / "p")]
    args = _parser().parse_args(argv)
    assert args.func(args) == 0
    assert "measurement trials" in capsys.readouterr().err
    args = _parser().parse_args(argv + ["--quiet"])
    assert args.func(args) == 0
    assert capsys.readouterr().err == ""


def test_cli_dataset_rig(tmp_path):
    args = _parser().parse_args(["report", "--dataset", str(DEMO), "--sweep", "pixel_std=0.3", "--trials",
                                 "50", "--quiet", "--scheduler", "inprocess", "--out", str(tmp_path / "d")])
    assert args.func(args) == 0
    data = json.loads((tmp_path / "d" / "results.json").read_text())
    assert data["setup"]["rig"]["source"].startswith("dataset:")
    bad = _parser().parse_args(["report", "--dataset", str(DEMO), "--trials", "5", "--quiet",
                                "--out", str(DEMO / "out")])
    with pytest.raises(ValueError, match="inside the input dataset"):
        bad.func(bad)


# --------------------------------------------------------------------------- the page in a browser
def test_chromium_screenshot_shows_every_plot(written, tmp_path):
    """Every plot drawn where the page puts it, and it is the embedded PNG (tests/browser.py)."""
    require_chromium()
    out, paths = written
    plots = shown_plots(paths["html"], tmp_path, report.PLOT_SIZE_PX)
    assert len(plots) == 4 * len(SWEEPS)
