"""Test helpers: ``basecal`` in-process with its output captured, refusal checks, folder hashes."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "datasets" / "demo"

#: Exit status of a refusal (bad input).
EXIT_REFUSED = 2


#: Files larger than this are fingerprinted by size, modification time and their first and last MiB.
LARGE_FILE_BYTES = 64 * 2**20


def _fingerprint(q: Path) -> str:
    st = q.stat()
    if st.st_size <= LARGE_FILE_BYTES:
        return hashlib.sha256(q.read_bytes()).hexdigest()
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}".encode())
    with open(q, "rb") as fh:
        h.update(fh.read(2**20))
        fh.seek(-(2**20), os.SEEK_END)
        h.update(fh.read(2**20))
    return h.hexdigest()


def tree_hash(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (and of every symlink's target path), by relative path."""
    root = Path(root)
    out = {}
    for q in sorted(root.rglob("*")):
        if q.is_symlink():
            out[q.relative_to(root).as_posix()] = "link:" + os.readlink(q)
        elif q.is_file():
            out[q.relative_to(root).as_posix()] = _fingerprint(q)
    return out


def basecal(*args, cwd: Path | None = None) -> tuple[int, str, str]:
    """Run ``basecal ARGS`` in this process: ``(exit status, stdout, stderr)``."""
    from synth.app.cli import main

    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    env = os.environ.pop("BASECAL_DEBUG", None)
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main([str(a) for a in args])
            except SystemExit as e:  # argparse
                rc = e.code if isinstance(e.code, int) else 2
    finally:
        os.chdir(old)
        if env is not None:
            os.environ["BASECAL_DEBUG"] = env
    return rc, out.getvalue(), err.getvalue()


def assert_refused(res: tuple[int, str, str], *needles: str) -> str:
    """Exit status 2, exactly one stderr line ``basecal: error: ...`` holding every needle, no traceback."""
    rc, out, err = res
    assert "Traceback" not in err and "Traceback" not in out, err
    assert rc == EXIT_REFUSED, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("basecal: error: "), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def assert_ok(res: tuple[int, str, str]) -> str:
    rc, out, err = res
    assert rc == 0 and "Traceback" not in err, (rc, out, err)
    return out


class TerminalStream(io.StringIO):
    """A captured stream that says it is a terminal (progress bars are drawn on one only)."""

    def isatty(self) -> bool:
        return True


def packages_loaded_by(code: str, packages) -> list[str]:
    """Which of ``packages`` (top-level names, or dotted ones) a fresh Python has imported after
    running ``code``: what a command's path costs in imports, measured in its own process."""
    import json
    import subprocess
    import sys

    probe = (code + "\nimport json as _j, sys as _s\n"
             f"print(_j.dumps(sorted(p for p in {list(packages)!r} if p in _s.modules)))\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])
