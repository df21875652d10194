"""basecal diagnose: the verdict on generated folders, blind to truth.json; the files; the report in a browser.

The folders come from basecal's generator on the diagnosis suite's wide-field
rig (``synth.diagnosis.suite.suite_config``), 2 x 16 frames, each effect at a
typical size (the middle of its realistic range).
"""

from __future__ import annotations

import builtins
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from synth.app.cli import main
from synth.diagnosis.diagnose import diagnose
from synth.diagnosis.suite import suite_config, typical
from synth.effects import VOCABULARY, load_effects_file
from synth.htmlpage import PLOT_SIZE_PX

from browser import require_chromium, shown_plots

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"
#: A typical camera tilt is recovered within this fraction of its size.
TILT_REL_TOL = 0.15

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def tilted(tmp_path_factory) -> Path:
    from synth.generate import generate_to_folder

    out = tmp_path_factory.mktemp("diag") / "tilted"
    generate_to_folder(out, suite_config([typical(VOCABULARY["camera_tilt"])], seed=5, n_points=16))
    return out


def test_the_demo_has_no_gap():
    d = diagnose(DEMO)
    assert d.first_stage is None and d.verdict == [] and d.unexplained == 0.0
    assert all(not g.significant for g in d.stages)
    assert {g.stage for g in d.stages} >= {"centroid", "area", "depth", "camera_point", "encoder_point", "transform"}


def test_verdict_without_truth_json(tilted, tmp_path, monkeypatch):
    blind = Path(shutil.copytree(tilted, tmp_path / "blind"))
    (blind / "truth.json").unlink()
    real_open = builtins.open

    def spy(file, *a, **kw):
        assert "truth.json" not in str(file), "the diagnosis opened truth.json"
        return real_open(file, *a, **kw)

    monkeypatch.setattr(builtins, "open", spy)
    d = diagnose(blind)
    assert d.verdict and d.verdict[0].fit.name == "camera_tilt" and d.first_stage == "centroid"
    fitted, true = d.verdict[0].fit.effects[0], typical(VOCABULARY["camera_tilt"])
    assert abs(fitted.tilt - true.tilt) < TILT_REL_TOL * true.tilt
    assert d.unexplained < 0.5 and d.verdict[0].shrink > 0.7
    # after: every per-frame stage on held-out points (the centroid's is the verdict's own held-out
    # gap), the two global rigid fits in-sample; unexplained is the first stage's remaining excess
    after = {g.stage: g for g in d.after}
    assert all(after[s].heldout for s in ("centroid", "area", "depth", "camera_point"))
    assert not after["encoder_point"].heldout and not after["transform"].heldout
    assert abs(after["centroid"].gap - d.verdict[0].gap_after) < 1e-9 * d.verdict[0].gap_after
    g0 = next(g for g in d.stages if g.stage == d.first_stage)
    excess = max(after[d.first_stage].gap - g0.noise_floor, 0.0) / (g0.gap - g0.noise_floor)
    assert abs(d.unexplained - min(1.0, excess)) < 1e-12
    # a truth.json put back, unreadable: the same diagnosis (nothing read it)
    monkeypatch.setattr(builtins, "open", real_open)
    (blind / "truth.json").write_text("{not json: the diagnosis must never read this")
    assert diagnose(blind).to_json() == d.to_json()


def test_cli_writes_json_report_and_a_usable_effects_file(tilted, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["diagnose", str(tilted), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "camera_tilt" in text and "gap lies in the camera chain" in text
    doc = json.loads((out / "diagnosis.json").read_text())
    for key in ("stages", "first_stage", "candidates", "verdict", "unexplained"):
        assert key in doc
    st = doc["stages"][0]
    assert set(st) >= {"stage", "chain", "gap", "unit", "noise_floor", "ratio", "significant"}
    c = doc["candidates"][0]
    assert set(c) >= {"effect", "params", "gap_before", "gap_after", "shrink", "score"}
    assert doc["verdict"] == ["camera_tilt"] and c["effect"] == "camera_tilt"
    assert abs(c["shrink"] - (1 - c["gap_after"] / c["gap_before"])) < 1e-12
    # best first: by score, a candidate that breaks a rule of physics (photometric) after the others
    keys = [(c["physics"] is not None, -c["score"]) for c in doc["candidates"]]
    assert keys == sorted(keys)
    effects = load_effects_file(out / "effects.json")
    assert [e.name for e in effects] == ["camera_tilt"]
    # the improved simulator is one command away
    assert main(["generate", str(tmp_path / "improved"), "--points", "4", "--effects", str(out / "effects.json")]) == 0
    truth = json.loads((tmp_path / "improved" / "truth.json").read_text())
    assert [e["effect"] for e in truth["effects"]] == ["camera_tilt"]


def test_cli_refuses_output_inside_the_dataset(tilted, capsys):
    assert main(["diagnose", str(tilted), "--out", str(tilted / "diag")]) == 2
    assert "inside the input" in capsys.readouterr().err and not (tilted / "diag").exists()


def test_report_in_a_browser(tilted, tmp_path):
    require_chromium()
    out = tmp_path / "out"
    assert main(["diagnose", str(tilted), "--out", str(out), "--quiet"]) == 0
    plots = shown_plots(out / "report.html", tmp_path, PLOT_SIZE_PX, min_colours=8)  # bar charts have few colours
    assert len(plots) == 4
    assert np.all(np.isfinite(json.loads((out / "diagnosis.json").read_text())["unexplained"]))
