"""What every import reader shares: :class:`SourceError` and the helpers that read a source file.

:class:`SourceError` names the file, the row (or line) and the field of a
malformed source (it pickles, for worker processes); the helpers read a file
as text (size-capped, UTF-8) or as YAML / JSON, and a number, a list of
numbers or a unit out of it, refusing with a :class:`SourceError`. The
readers are :mod:`pipeline.io.camera_files`, :mod:`pipeline.io.transform_files`,
:mod:`pipeline.io.joint_logs`, :mod:`pipeline.io.robot_files` and
:mod:`pipeline.io.image_sets`; :mod:`pipeline.io.importers` re-exports them.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.io.dataset import DatasetError

__all__ = ["SourceError"]

#: Millimetres a unit.
_UNITS_MM = {"m": 1000.0, "mm": 1.0}
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}


class SourceError(DatasetError):
    """An import source is malformed; the message names the file, the row and the field.

    ``str(err)`` reads ``joints.csv: row 5: field 'q3': expected a number, got 'abc'``.
    """

    def __init__(self, file: str | os.PathLike, reason: str, *, row: int | None = None,
                 field: str | None = None) -> None:
        self.row = row
        super().__init__(str(file), reason, field=field)

    def _format(self) -> str:
        parts = [self.file]
        if self.row is not None:
            parts.append(f"row {self.row}")
        if self.field:
            parts.append(f"field '{self.field}'")
        parts.append(self.reason)
        return ": ".join(parts)

    def __reduce__(self):
        return (_rebuild_source_error, (self.file, self.reason, self.row, self.field))


def _rebuild_source_error(file, reason, row, field):
    return SourceError(file, reason, row=row, field=field)


def _name(path: str | os.PathLike) -> str:
    return os.fspath(path)


def _read_text(path: Path, what: str) -> str:
    if not path.exists():
        raise SourceError(path, f"no such {what} file")
    if not path.is_file():
        raise SourceError(path, f"not a regular file (expected the {what} file)")
    try:
        if path.stat().st_size > 256 * 2**20:
            raise SourceError(path, f"larger than 256 MiB; not a {what} file")
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SourceError(path, f"not UTF-8 text (bad byte at offset {e.start})") from None
    except OSError as e:
        raise SourceError(path, f"cannot be read ({e.strerror or e})") from None


def _load_structured(path: Path, what: str) -> Any:
    """A YAML or JSON file (by extension; YAML otherwise) as Python objects."""
    text = _read_text(path, what)
    if path.suffix.lower() == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise SourceError(path, f"invalid JSON: {e.msg} (line {e.lineno}, column {e.colno})") from None
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SourceError(path, f"invalid YAML: {problem}{where}") from None


def _number(x: Any, file, field: str, row: int | None = None) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, str)):
        raise SourceError(file, f"expected a number, got {type(x).__name__}", row=row, field=field)
    try:
        v = float(x)
    except (ValueError, OverflowError):
        raise SourceError(file, f"expected a number, got {x!r}", row=row, field=field) from None
    if not math.isfinite(v):
        raise SourceError(file, f"expected a finite number, got {x!r}", row=row, field=field)
    return v


def _numbers(x: Any, n: int | Sequence[int], file, field: str) -> np.ndarray:
    """A flat list of numbers of one of the lengths ``n``."""
    counts = (n,) if isinstance(n, int) else tuple(n)
    if isinstance(x, (list, tuple)) and x and all(isinstance(r, (list, tuple)) for r in x):
        x = [v for r in x for v in r]  # nested rows
    if not isinstance(x, (list, tuple)):
        raise SourceError(file, f"expected a list of {' or '.join(map(str, counts))} numbers, got "
                                f"{type(x).__name__}", field=field)
    if len(x) not in counts:
        raise SourceError(file, f"expected {' or '.join(map(str, counts))} numbers, got {len(x)}", field=field)
    return np.array([_number(v, file, f"{field}[{i}]") for i, v in enumerate(x)], dtype=float)


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _unit(value: Any, table: dict, file, field: str) -> float:
    if value not in table:
        raise SourceError(file, f"unknown unit {value!r}; expected one of {', '.join(table)}", field=field)
    return table[value]
