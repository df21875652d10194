"""What every ``basecal`` command shares: the one-line user error, the refusal to
write into an input, output paths, machine-readable output and progress bars."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

__all__ = ["CLIError", "DEMO_DATASET", "parse_vec", "parse_position", "number", "dataset_root", "refuse_inside", "refuse_overlap",
           "output_path", "input_path", "emit_json", "progress_enabled", "progress_bar", "ProgressCallback",
           "add_quiet_flag", "add_output_flags",
           "add_max_frames_flag", "frame_cap_of"]

#: The embedded default dataset.
DEMO_DATASET = Path(__file__).resolve().parents[2] / "datasets" / "demo"


class CLIError(ValueError):
    """A user-facing failure (bad input): printed as one line, exit status 2."""


def parse_vec(text: str, n: int, what: str) -> np.ndarray:
    """``n`` comma-separated finite numbers from a flag's text, or a :class:`CLIError` naming the flag."""
    try:
        v = np.array([float(x) for x in text.split(",")], dtype=float)
    except ValueError:
        raise CLIError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if v.shape != (n,):
        raise CLIError(f"{what} must be {n} comma-separated numbers, got {len(v)}")
    if not np.all(np.isfinite(v)):
        raise CLIError(f"{what} must be {n} finite numbers, got {text!r}")
    return v


def parse_position(text: str, flag: str) -> np.ndarray:
    """A point x,y,z (mm) from a flag's text, within the workspace bound of :mod:`pipeline.io.limits`,
    or a :class:`CLIError` naming the flag."""
    from pipeline.io import limits

    v = parse_vec(text, 3, flag)
    problem = limits.translation_problem(v)
    if problem is not None:
        raise CLIError(f"{flag} {text}: {problem}")
    return v


def number(kind: type = float, *, minimum=None, maximum=None, above=None, unit: str = ""):
    """An argparse ``type=`` for a numeric flag: a finite number within the bounds, or a refusal at
    parsing that argparse prefixes with the flag (``argument --seed: must be a whole number >= 0, got '-1'``).

    Parameters
    ----------
    kind : {float, int}
    minimum, maximum : number, optional
        Inclusive bounds.
    above : number, optional
        Exclusive lower bound (``--dt`` > 0).
    unit : str
        Named after the bounds in the refusal (``s``, ``mm``).
    """
    what = "a whole number" if kind is int else "a number"
    lo = f"({above:g}" if above is not None else (f"[{minimum:g}" if minimum is not None else None)
    if lo is not None and maximum is not None:
        bounds = f" in {lo}, {maximum:g}]"
    elif lo is not None:
        bounds = f" {'>' if above is not None else '>='} {lo[1:]}"
    else:
        bounds = f" <= {maximum:g}" if maximum is not None else ""
    bounds += f" {unit}" if unit else ""

    def parse(text: str):
        try:
            v = kind(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {what}{bounds}, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number{bounds}, got {text!r}")
        if ((above is not None and not v > above) or (minimum is not None and v < minimum)
                or (maximum is not None and v > maximum)):
            raise argparse.ArgumentTypeError(f"must be {what}{bounds}, got {text!r}")
        return v

    parse.__name__ = kind.__name__
    return parse


def dataset_root(path: Path) -> Path:
    """The dataset folder, whether given as the folder or as its dataset.json."""
    p = Path(path).resolve()
    return p.parent if p.name == "dataset.json" else p


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies inside it (both resolved, symlinks followed)."""
    a, b = Path(a).resolve(), Path(b).resolve()
    return a == b or b in a.parents


def refuse_inside(out: Path, root: Path, flag: str = "--out", what: str = "dataset") -> None:
    """The input folder is never written to: refuse an output inside it (the one
    check every command makes, symlinks followed)."""
    if _inside(out, root):
        raise CLIError(f"{flag} {out} lies inside the input {what} {root}; the input folder is never written to "
                       "(choose an output folder outside it)")


def refuse_overlap(out: Path, folders=(), files=(), flag: str = "--out") -> None:
    """For a command that writes a folder of its own from inputs: refuse an output inside
    an input folder, and one that is or holds any input (replacing it would delete it)."""
    for src in folders:
        if src is not None:
            refuse_inside(out, src, flag, "folder")
    for src in (*folders, *files):
        if src is not None and _inside(src, out):
            raise CLIError(f"{flag} {out} is or holds the input {src}; writing there could destroy the input "
                           "(choose an output folder elsewhere)")


def output_path(text: str | None, flag: str = "--out", default: Path | None = None, folder: bool = True) -> Path:
    """An output path given on the command line: empty refused (never silently a default); an output
    folder (``folder``) that is, or lies under, an existing file refused, naming the flag."""
    if text is None:
        if default is None:
            raise CLIError(f"{flag} is required")
        out = Path(default)
    elif not text.strip():
        raise CLIError(f"{flag} is empty; give a path" + (f" (e.g. {flag} out/mine)" if flag.startswith("--") else ""))
    elif "\0" in text:
        raise CLIError(f"{flag} contains a NUL character")
    else:
        out = Path(text)
    if folder:
        existing = next((q for q in (out, *out.parents) if q.exists() or q.is_symlink()), None)
        if existing is not None and not existing.is_dir():
            where = "is" if existing == out else f"lies under {existing}, which is"
            raise CLIError(f"{flag} {out} {where} an existing file; {flag} must be a folder (the outputs are "
                           "written inside it)")
    return out


def input_path(text: str, flag: str) -> Path:
    """An input path given on the command line: empty refused."""
    if text is None or not str(text).strip():
        raise CLIError(f"{flag} is empty; give a path")
    if "\0" in str(text):
        raise CLIError(f"{flag} contains a NUL character")
    return Path(text)


def emit_json(obj) -> None:
    """Print one JSON object on stdout (``--json``)."""
    print(json.dumps(obj, allow_nan=False, default=_jsonable))


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def progress_enabled(quiet: bool = False) -> bool:
    """Progress bars: on a terminal only, and never under ``--quiet`` or ``--json``."""
    return (not quiet) and sys.stderr.isatty()


def progress_bar(total: int, desc: str, enabled: bool, unit: str = "file"):
    """A tqdm bar on stderr, or None."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False)


class ProgressCallback:
    """A ``progress(done, total)`` callback that opens a :func:`progress_bar` at its first
    call (when the total is known, and only from ``min_total``) and closes it at the end of
    its ``with`` block; does nothing when not ``enabled``."""

    def __init__(self, desc: str, enabled: bool, unit: str = "file", min_total: int = 0) -> None:
        self.desc, self.enabled, self.unit, self.min_total = desc, enabled, unit, min_total
        self.bar = None

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None and self.enabled and total >= self.min_total:
            self.bar = progress_bar(total, self.desc, True, unit=self.unit)
        if self.bar is not None:
            self.bar.update(done - self.bar.n)

    def __enter__(self) -> "ProgressCallback":
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def add_quiet_flag(p) -> None:
    """``--quiet`` on a sub-command."""
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary (errors still on stderr)")


def add_output_flags(p, what: str = "the summary") -> None:
    """``--json`` and ``--quiet`` on a sub-command."""
    p.add_argument("--json", action="store_true", help=f"print one JSON object instead of {what} (for scripts)")
    add_quiet_flag(p)


def add_max_frames_flag(p) -> None:
    """``--max-frames`` on a sub-command that loads a dataset."""
    from pipeline.io.limits import MAX_FRAMES

    p.add_argument("--max-frames", type=number(int, minimum=1), default=None, metavar="N",
                   help=f"refuse datasets of more frames (default {MAX_FRAMES}; a guard against runaway input)")


def frame_cap_of(args):
    """The ``with`` context of ``--max-frames`` (:func:`pipeline.io.dataset.frame_cap`)."""
    import contextlib

    from pipeline.io.dataset import frame_cap

    n = getattr(args, "max_frames", None)  # >= 1: checked by its parser
    return contextlib.nullcontext() if n is None else frame_cap(n)
