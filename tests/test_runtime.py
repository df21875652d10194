"""The process settings basecal's applications start with (synth.app.runtime): freed image buffers stay in
the process, so the next image does not fault its pages in again. Each case runs in a fresh interpreter (the
setting is the process's, and cannot be undone)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: A frame's buffers: four 640 x 480 float32 images (1.2 MB each, 300 pages of 4 KiB), allocated and freed
#: together as an extraction does; the minor page faults a frame after the first, with the setting, at most
#: this share of the pages the frame touches (0 measured; glibc's default trims the heap and faults ~all again).
FAULT_SHARE_MAX = 0.05
PAGES_A_FRAME = 4 * 480 * 640 * 4 // 4096

_FRAMES = """
import resource, sys
sys.path.insert(0, {root!r})
import numpy as np
{setup}
def frame():
    bufs = [np.ones((480, 640), np.float32) for _ in range(4)]
    return float(sum(b[::64, ::64].sum() for b in bufs))
frame()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    frame()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 20)
"""


def _faults_a_frame(setup: str) -> float:
    code = _FRAMES.format(root=str(ROOT), setup=setup)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    return float(out.stdout.strip().splitlines()[-1])


def _glibc() -> bool:
    import platform

    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not _glibc(), reason="mallopt is glibc's")
def test_freed_frame_buffers_are_not_faulted_in_again():
    setup = ("from synth.app.runtime import retain_freed_memory\n"
             "assert retain_freed_memory() is True\nassert retain_freed_memory() is True")
    assert _faults_a_frame(setup) <= FAULT_SHARE_MAX * PAGES_A_FRAME


@pytest.mark.skipif(not _glibc(), reason="mallopt is glibc's")
def test_the_command_line_sets_it_when_it_starts():
    setup = ("import synth.app.cli as cli, synth.app.runtime as rt\n"
             "assert rt._DONE is None\n"
             "try:\n    cli.main(['run', '--help'])\nexcept SystemExit:\n    pass\n"
             "assert rt._DONE is True")
    assert _faults_a_frame(setup) <= FAULT_SHARE_MAX * PAGES_A_FRAME


def test_elsewhere_it_does_nothing(monkeypatch):
    import synth.app.runtime as rt

    monkeypatch.setattr(rt, "_DONE", None)
    monkeypatch.setattr(rt.sys, "platform", "darwin")
    assert rt.retain_freed_memory() is False
    assert rt.retain_freed_memory() is False  # decided once a process
