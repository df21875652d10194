"""What every ``basecal`` command shares: the one-line user error and the
refusal to write into an input folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["CLIError", "DEMO_DATASET", "parse_vec", "dataset_root", "refuse_inside"]

#: The embedded default dataset.
DEMO_DATASET = Path(__file__).resolve().parents[2] / "datasets" / "demo"


class CLIError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


def parse_vec(text: str, n: int, what: str) -> np.ndarray:
    """``n`` comma-separated numbers from a flag's text, or a :class:`CLIError` naming the flag."""
    try:
        v = np.array([float(x) for x in text.split(",")], dtype=float)
    except ValueError:
        raise CLIError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if v.shape != (n,):
        raise CLIError(f"{what} must be {n} comma-separated numbers, got {len(v)}")
    return v


def dataset_root(path: Path) -> Path:
    """The dataset folder, whether given as the folder or as its dataset.json."""
    p = Path(path).resolve()
    return p.parent if p.is_file() or p.name == "dataset.json" else p


def refuse_inside(out: Path, root: Path, flag: str = "--out") -> None:
    """The input folder is never written to: refuse an output inside it."""
    o, r = Path(out).resolve(), Path(root).resolve()
    if o == r or r in o.parents:
        raise CLIError(f"{flag} {out} lies inside the input dataset {root}; the input folder is never written to")
