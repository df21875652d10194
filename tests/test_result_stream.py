"""``result.json`` is streamed from the records: the same bytes as the document dumped whole, in bounded memory."""

from __future__ import annotations

import io
import json
import math
import shutil
import stat
import tracemalloc
from pathlib import Path

import pytest

from pipeline.io.result import Rows, result_to_json, write_json, write_result
from pipeline.run import run_pipeline

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"


def _held(value):
    """``value`` with every :class:`Rows` made a list (what ``json.dumps`` is given)."""
    if isinstance(value, Rows):
        return [_held(v) for v in value]
    if isinstance(value, dict):
        return {k: _held(v) for k, v in value.items()}
    return value


def _doc():
    """A document with streamed arrays at every depth, empty ones, and the awkward leaves."""
    return {
        "a": 1, "nan": math.nan, "inf": -math.inf, "text": "ünïcode \"quoted\"\n\ttabbed", "none": None,
        "empty_list": [], "empty_dict": {}, "nested": {"x": [1.5, [2, {"y": True}]], "z": {}},
        "rows": Rows({"k": i, "v": [i, i / 3], "d": {"deep": [[]]}} for i in range(3)),
        "no_rows": Rows(iter(())),
        "scalars": Rows(iter([0.1, "s", None, False])),
        "inner": {"plain": [1, 2], "more": {"rows": Rows([[1, 2], [], {}])}, "after": "x"},
        "last": Rows(iter([{"only": 1}])),
    }


def test_write_json_writes_what_json_dumps_writes():
    fh = io.StringIO()
    write_json(fh, _doc())
    assert fh.getvalue() == json.dumps(_held(_doc()), indent=1)
    for make in (lambda: Rows(iter(())), lambda: Rows(iter([1])), lambda: {"r": Rows(iter(()))},
                 lambda: [1, {"a": 2}], lambda: "x", lambda: 3.25):  # (a Rows is iterated once)
        fh = io.StringIO()
        write_json(fh, make())
        assert fh.getvalue() == json.dumps(_held(make()), indent=1)


def test_write_json_holds_one_row_at_a_time():
    n = 10_000

    def rows():
        return Rows({"frame": i, "difference_mm": [i * 0.1, i * 0.2, i * 0.3], "chi2": i / 7} for i in range(n))

    tracemalloc.start()
    try:
        write_json(io.TextIOWrapper(io.BufferedWriter(_Null())), {"frames": rows()})
        _, streamed = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        held = json.dumps(_held({"frames": rows()}), indent=1)
        _, whole = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(held) > 1_000_000
    assert streamed < 1_000_000 < 10_000_000 < whole  # a few rows and the file buffer, against the document and its text


class _Null(io.RawIOBase):
    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        return len(b)


@pytest.fixture(scope="module")
def damaged_demo(tmp_path_factory) -> Path:
    """The demo folder with one image unreadable: a rejected frame in ``frames.rejected``."""
    ds = tmp_path_factory.mktemp("damaged") / "demo"
    shutil.copytree(DEMO, ds)
    frames = json.loads((ds / "dataset.json").read_text())["frames"]
    (ds / frames[3]["image"]).write_bytes(b"not a png")
    return ds


@pytest.mark.parametrize("kw", [{}, {"sensors": ("camera",)}, {"sensors": ("encoders", "fused"), "reference": False},
                                {"depth": "area-law", "self_calibrate": True}])
def test_write_result_is_the_document_dumped_whole(tmp_path, damaged_demo, kw):
    run = run_pipeline(damaged_demo, **kw)
    path = write_result(run, tmp_path / "out")
    assert path.read_text() == json.dumps(result_to_json(run), indent=1) + "\n"
    assert path.read_text() == json.dumps(run.to_json(), indent=1) + "\n"
    assert any(r["sensor"] == "camera" for r in run.frames_rejected) == ("camera" in run.requested or
                                                                         "fused" in run.requested)
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]  # the temporary file was renamed
    assert stat.S_IMODE(path.stat().st_mode) & 0o644 == 0o644


def test_write_result_keeps_the_old_file_when_writing_fails(tmp_path):
    run = run_pipeline(DEMO, sensors=("encoders",), reference=False)
    path = write_result(run, tmp_path)
    before = path.read_bytes()
    run.warnings.append(object())  # not JSON: the encoder fails half-way through the file
    with pytest.raises(TypeError):
        write_result(run, tmp_path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["result.json"]
