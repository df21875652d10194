"""Headless Chromium for the report tests: a screenshot of a page as a person sees it.

Outside CI a missing Chromium skips the test; in CI (``CI=true``) it fails, since
``make test`` installs it (``.ci/install-chromium.sh``).
"""

from __future__ import annotations

import base64
import io
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
#: Outline colour injected around every plot to find it in the screenshot (no report uses it).
MARK = (255, 0, 255)
MARK_PX = 3


def require_chromium() -> None:
    if CHROMIUM is None:
        if IN_CI:
            pytest.fail("chromium is not installed in CI: .ci/install-chromium.sh should have installed it")
        pytest.skip("chromium is not installed (apt-get install chromium, or run .ci/install-chromium.sh)")


def screenshot(html_path: Path, png: Path, size=(1340, 6000)) -> None:
    """Render ``html_path`` headless at ``size`` (width, height) px into ``png``."""
    with tempfile.TemporaryDirectory() as profile:
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--hide-scrollbars", "--force-device-scale-factor=1", f"--user-data-dir={profile}",
               f"--screenshot={png}", f"--window-size={size[0]},{size[1]}", html_path.resolve().as_uri()]
        subprocess.run(cmd, check=True, timeout=120, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def shown_plots(html_path: Path, work: Path, plot_size: tuple[int, int], page_width: int = 1340,
                min_colours: int = 20) -> list:
    """Screenshot the page with every ``img.plot`` outlined; check each plot is drawn and is its embedded PNG.

    Returns
    -------
    list of (x0, y0, x1, y1)
        The plots' boxes in the screenshot, in reading order.
    """
    from PIL import Image
    from scipy import ndimage

    html = html_path.read_text()
    marked = work / "marked.html"
    style = f"<style>img.plot {{ outline: {MARK_PX}px solid rgb{MARK}; outline-offset: 0; }}</style></head>"
    marked.write_text(html.replace("</head>", style, 1))
    shot = work / "shot.png"
    screenshot(marked, shot, (page_width, 6000))
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    lab, _ = ndimage.label(np.all(img == MARK, axis=2))
    boxes = [(s[1].start, s[0].start, s[1].stop, s[0].stop) for s in ndimage.find_objects(lab)]
    w, h = plot_size
    plots = [b for b in boxes if abs(b[2] - b[0] - (w + 2 * MARK_PX)) <= 1 and abs(b[3] - b[1] - (h + 2 * MARK_PX)) <= 1]
    assert len(plots) == html.count("<img class=plot"), boxes
    assert all(b[3] < img.shape[0] - 2 for b in plots), "the page is taller than the screenshot"
    pngs = [Image.open(io.BytesIO(base64.b64decode(b))).convert("RGB")
            for b in re.findall(r'src="data:image/png;base64,([^"]+)"', html)]
    plots.sort(key=lambda b: (b[1] // 50, b[0]))
    for (x0, y0, x1, y1), ref in zip(plots, pngs):
        inner = img[y0 + MARK_PX: y1 - MARK_PX, x0 + MARK_PX: x1 - MARK_PX]
        assert inner.shape[:2] == (h, w)
        non_white = np.mean(np.any(inner < 245, axis=2))
        colours = len(np.unique(inner.reshape(-1, 3) // 16, axis=0))
        assert non_white > 0.03 and colours > min_colours, (non_white, colours)  # a drawn plot, not a blank box
        assert np.abs(inner - np.asarray(ref).astype(int)).mean() < 3.0  # and it is the embedded PNG
    return plots
