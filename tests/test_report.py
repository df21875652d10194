"""The accuracy report: files, CLI, and the page as a person sees it (headless Chromium)."""

import argparse
import base64
import csv
import io
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from synth.accuracy import report
from synth.app.report_cmd import add_report_parser
from synth.accuracy import montecarlo as mc

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
#: Outline colour injected around every plot to find it in the screenshot (not used by the report).
MARK = (255, 0, 255)
MARK_PX = 3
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
def _screenshot(html_path: Path, png: Path, size=(1340, 6000)) -> None:
    with tempfile.TemporaryDirectory() as profile:
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--hide-scrollbars", "--force-device-scale-factor=1", f"--user-data-dir={profile}",
               f"--screenshot={png}", f"--window-size={size[0]},{size[1]}", html_path.resolve().as_uri()]
        subprocess.run(cmd, check=True, timeout=120, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _rings(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Bounding boxes (x0, y0, x1, y1) of the connected outlines in a boolean image."""
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    return [(s[1].start, s[0].start, s[1].stop, s[0].stop) for s in ndimage.find_objects(lab)]


def test_chromium_screenshot_shows_every_plot(written, tmp_path):
    if CHROMIUM is None:
        if IN_CI:
            pytest.fail("chromium is not installed in CI: .ci/install-chromium.sh should have installed it")
        pytest.skip("chromium is not installed (apt-get install chromium, or run .ci/install-chromium.sh)")
    from PIL import Image

    out, paths = written
    html = paths["html"].read_text()
    # a test-only outline (it takes no layout space) to find the <img> regions in the screenshot
    marked = out / "marked.html"
    style = (f"<style>img.plot {{ outline: {MARK_PX}px solid rgb{MARK}; outline-offset: 0; }}</style></head>")
    marked.write_text(html.replace("</head>", style, 1))
    shot = tmp_path / "shot.png"
    _screenshot(marked, shot)
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert img.shape[1] == 1340
    boxes = _rings(np.all(img == MARK, axis=2))
    w, h = report.PLOT_SIZE_PX
    plots = [b for b in boxes if abs(b[2] - b[0] - (w + 2 * MARK_PX)) <= 1 and abs(b[3] - b[1] - (h + 2 * MARK_PX)) <= 1]
    n_img = html.count("<img class=plot")
    assert len(plots) == n_img == 4 * len(SWEEPS), boxes
    assert all(b[3] < img.shape[0] - 2 for b in plots), "the page is taller than the screenshot"
    pngs = [Image.open(io.BytesIO(base64.b64decode(b))).convert("RGB")
            for b in re.findall(r'src="data:image/png;base64,([^"]+)"', html)]
    # document order = reading order (two columns)
    plots.sort(key=lambda b: (b[1] // 50, b[0]))
    for (x0, y0, x1, y1), ref in zip(plots, pngs):
        inner = img[y0 + MARK_PX: y1 - MARK_PX, x0 + MARK_PX: x1 - MARK_PX]
        assert inner.shape[:2] == (h, w)
        non_white = np.mean(np.any(inner < 245, axis=2))
        colours = len(np.unique(inner.reshape(-1, 3) // 16, axis=0))
        assert non_white > 0.03 and colours > 20, (non_white, colours)  # a drawn plot, not a blank box
        diff = np.abs(inner - np.asarray(ref).astype(int)).mean()
        assert diff < 3.0, diff  # and it is the embedded PNG, pixel for pixel
