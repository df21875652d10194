"""One robot for every command (issue 8 item 3): run, replan and report build it with
``pipeline.robot.robot_from_dataset`` from the same manifest, so a DH row the format
allows runs through all three, and one it does not is refused by all three with the
loader's own message (file, row and field named).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from synth.app.cli import main

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"


def _dataset(tmp_path: Path, edit) -> Path:
    ds = Path(shutil.copytree(DEMO, tmp_path / "ds"))
    m = json.loads((ds / "dataset.json").read_text())
    for k, row in enumerate(m["robot"]["dh"]):
        edit(k, row)
    (ds / "dataset.json").write_text(json.dumps(m))
    return ds


def _commands(ds: Path, tmp_path: Path) -> dict[str, list[str]]:
    result = tmp_path / "run"
    return {
        "run": ["run", str(ds), "--out", str(result), "--quiet"],
        "replan": ["replan", str(result), "--dataset", str(ds), "--mode", "pose", "--t-end", "0.2", "--no-plots",
                   "--out", str(tmp_path / "replan")],
        "report": ["report", "--dataset", str(ds), "--sweep", "pixel_std=0.3", "--trials", "20", "--quiet",
                   "--scheduler", "inprocess", "--out", str(tmp_path / "report")],
    }


def test_a_dh_row_with_a_name_runs_through_run_replan_and_report(tmp_path):
    ds = _dataset(tmp_path, lambda k, row: row.update(name=f"joint {k + 1}"))
    cmds = _commands(ds, tmp_path)
    for name in ("run", "replan", "report"):  # in this order: replan reads run's result.json
        assert main(cmds[name]) == 0, name


def test_an_unknown_dh_key_is_refused_by_run_replan_and_report_alike(tmp_path, capsys):
    ds = _dataset(tmp_path, lambda k, row: row.update(theta=0.0) if k == 2 else None)
    # replan needs a result.json: one from the untouched demo
    good = Path(shutil.copytree(DEMO, tmp_path / "good"))
    assert main(["run", str(good), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    capsys.readouterr()
    expected = "field 'robot.dh[2].theta': unknown key 'theta'"
    for name, argv in _commands(ds, tmp_path).items():
        if name == "run":
            argv = ["run", str(ds), "--out", str(tmp_path / "run2"), "--quiet"]
        assert main(argv) != 0, name
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("basecal: error:"), (name, err)
        assert "dataset.json" in lines[0] and expected in lines[0], (name, lines[0])


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(pytest.main([__file__, "-q"]))
