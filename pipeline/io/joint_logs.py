"""A log of joint readings: CSV (header row of joint names, or positional) or JSON lines.

:func:`read_joints` reads it into a :class:`JointTable` of :class:`JointRow`
(rad, as the robot's joints; with the image, session, index or time a row
carries).
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.io import limits
from pipeline.io.dataset import SESSIONS
from pipeline.io.sources import _ANGLE_UNITS, SourceError, _number, _read_text, _unit

__all__ = ["JointRow", "JointTable", "read_joints"]

#: Column names (lower case) with a meaning of their own in a joints table.
_IMAGE_COLS = ("image", "file", "filename", "image_file", "path")
_SESSION_COLS = ("session",)
_INDEX_COLS = ("index", "frame", "idx", "seq")
_TIME_COLS = ("time", "timestamp", "stamp", "t", "time_s")
_POINT_COLS = ("point",)


@dataclass(frozen=True)
class JointRow:
    """One joint reading of a log.

    Attributes
    ----------
    row : int
        Line (CSV, counting the header) or line number (JSON lines), from 1.
    q : (n,) float64 or None
        Readings, rad (mm for prismatic joints); None: the row has none (empty cells).
    image, session : str or None
    index : int or None
    time : float or None
        s.
    """

    row: int
    q: np.ndarray | None
    image: str | None = None
    session: str | None = None
    index: int | None = None
    time: float | None = None


@dataclass(frozen=True)
class JointTable:
    """A log of joint readings.

    Attributes
    ----------
    file : str
    rows : tuple of JointRow
    joint_names : tuple of str or None
        The joint columns' names (None: positional).
    """

    file: str
    rows: tuple[JointRow, ...]
    joint_names: tuple[str, ...] | None = None

    @property
    def has(self) -> dict:
        """Which keys every row carries: ``{"image": bool, "session": bool, "index": bool, "time": bool}``."""
        return {k: bool(self.rows) and all(getattr(r, k) is not None for r in self.rows)
                for k in ("image", "session", "index", "time")}


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def read_joints(path: str | os.PathLike, *, n_joints: int | None = None, joint_names: Sequence[str] | None = None,
                unit: str = "rad", session: str | None = None, bounds: np.ndarray | None = None) -> JointTable:
    """Read a log of joint readings: CSV or JSON lines (``.jsonl`` / ``.ndjson``).

    CSV: a header row (any cell not a number) names the columns; columns
    ``image`` (or ``file``, ``filename``, ``path``), ``session``, ``index``
    (or ``frame``, ``seq``), ``time`` (or ``timestamp``, ``stamp``, ``t``,
    ``time_s``; seconds) have those meanings, the others are joints: those
    named in ``joint_names`` when all are present (in that order), else every
    remaining column in order. Without a header every column is a joint.
    A row whose joint cells are all empty has no reading. Lines starting with
    ``#`` are comments.

    JSON lines: one object a line with ``joints`` (or ``q``, or ``position``
    with ``name``, as ``sensor_msgs/JointState``; reordered by
    ``joint_names``), and optionally ``image``, ``session``, ``index``,
    ``time`` (or ``stamp``: seconds, or ``{sec(s), nanosec / nsecs}``).

    Parameters
    ----------
    path : path-like
    n_joints : int, optional
        Expected joint count (from the robot).
    joint_names : sequence of str, optional
        The robot's joint names, in order (from the URDF).
    unit : {"rad", "deg"}
        Unit of the readings of revolute joints (converted to rad).
    session : {"planned", "actual"}, optional
        The session of every row (a joints file a session).
    bounds : (n, 2) float, optional
        Accepted range of each reading (``pipeline.io.limits.joint_bounds``
        of the robot); a reading beyond it is refused naming its row.

    Returns
    -------
    JointTable

    Raises
    ------
    SourceError
        Naming the file, the row and the field (column).
    """
    p = Path(path)
    scale = _unit(unit, _ANGLE_UNITS, p, "--joint-unit")
    if session is not None and session not in SESSIONS:
        raise ValueError(f"session must be one of {SESSIONS}, got {session!r}")
    text = _read_text(p, "joints")
    if p.suffix.lower() in (".jsonl", ".ndjson", ".json"):
        table = _joints_jsonl(p, text, n_joints, joint_names)
    else:
        table = _joints_csv(p, text, n_joints, joint_names)
    if not table.rows:
        raise SourceError(p, "no joint readings (the file holds no data rows)")
    rows = []
    for r in table.rows:
        if r.session is not None and r.session not in SESSIONS:
            raise SourceError(p, f"unknown session {r.session!r}; expected 'planned' or 'actual'", row=r.row,
                              field="session")
        q = None if r.q is None else r.q * scale
        if q is not None and bounds is not None and len(q) == len(bounds):
            out = limits.joint_problem(q, bounds, "the robot's limits; 2 pi rad where none are stated")
            if out is not None:
                j, why = out
                name = table.joint_names[j] if table.joint_names else f"joint {j + 1}"
                raise SourceError(p, why + (" (or pass --joint-unit deg)" if unit == "rad" and "degrees?" in why else ""),
                                  row=r.row, field=name)
        rows.append(JointRow(r.row, q, r.image, session or r.session, r.index, r.time))
    return JointTable(table.file, tuple(rows), table.joint_names)


def _check_count(p, n: int, n_joints: int | None, row: int, field: str, names=None) -> None:
    if n_joints is not None and n != n_joints:
        named = f" ({', '.join(names)})" if names else ""
        raise SourceError(p, f"expected {n_joints} joint values (the robot's joints{named}), got {n}", row=row,
                          field=field)


def _joints_csv(p: Path, text: str, n_joints, joint_names) -> JointTable:
    lines = [(k + 1, row) for k, row in enumerate(csv.reader(io.StringIO(text)))
             if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        return JointTable(str(p), ())
    first_no, first = lines[0]
    header = None
    if any(c.strip() and not _is_float(c.strip()) for c in first):
        header = [c.strip() for c in first]
        lines = lines[1:]
    special: dict[str, int] = {}
    if header is None:
        joint_cols = list(range(len(first)))
        names = None
        _check_count(p, len(joint_cols), n_joints, first_no, "columns")
    else:
        low = [h.lower() for h in header]
        if len(set(low)) != len(low):
            dup = next(h for h in low if low.count(h) > 1)
            raise SourceError(p, f"column {dup!r} appears twice", row=first_no, field="header")
        for key, cands in (("image", _IMAGE_COLS), ("session", _SESSION_COLS), ("index", _INDEX_COLS),
                           ("time", _TIME_COLS), ("point", _POINT_COLS)):
            for c in cands:
                if c in low:
                    special[key] = low.index(c)
                    break
        rest = [i for i in range(len(header)) if i not in special.values()]
        if joint_names and all(n in header for n in joint_names):
            joint_cols = [header.index(n) for n in joint_names]
            ignored = [header[i] for i in rest if i not in joint_cols]
            if ignored:
                raise SourceError(p, f"column(s) {', '.join(map(repr, ignored))} are neither joints of the robot "
                                     f"({', '.join(joint_names)}) nor image, session, index or time",
                                  row=first_no, field="header")
        else:
            joint_cols = rest
        names = [header[i] for i in joint_cols]
        _check_count(p, len(joint_cols), n_joints, first_no, "header", names)
        if not joint_cols:
            raise SourceError(p, "no joint columns", row=first_no, field="header")
    width = len(header) if header is not None else len(first)
    rows = []
    for no, row in lines:
        if len(row) != width:
            raise SourceError(p, f"expected {width} cells (as the {'header' if header else 'first row'}), "
                                 f"got {len(row)}", row=no)
        cells = [row[i].strip() for i in joint_cols]
        label = (lambda i: names[i]) if names else (lambda i: f"column {joint_cols[i] + 1}")
        if all(c == "" for c in cells):
            q = None
        else:
            q = np.array([_number(c, p, label(i), no) if c != "" else _empty(p, no, label(i))
                          for i, c in enumerate(cells)])
        extra: dict[str, Any] = {}
        for key, i in special.items():
            v = row[i].strip()
            if v == "":
                continue
            if key in ("index", "point"):
                x = _number(v, p, header[i], no)
                if x != int(x) or x < 0:
                    raise SourceError(p, f"expected a whole number >= 0, got {v!r}", row=no, field=header[i])
                extra[key] = int(x)
            elif key == "time":
                extra[key] = _number(v, p, header[i], no)
            else:
                extra[key] = v
        extra.pop("point", None)
        rows.append(JointRow(no, q, **extra))
    return JointTable(str(p), tuple(rows), tuple(names) if names else None)


def _empty(p, no, label):
    raise SourceError(p, "empty cell (a row has all its joints, or none)", row=no, field=label)


def _stamp(v: Any, p, no, field: str) -> float:
    if isinstance(v, dict):
        s = v.get("secs", v.get("sec"))
        ns = v.get("nsecs", v.get("nanosec", 0))
        if s is None:
            raise SourceError(p, "expected seconds, or {sec, nanosec}", row=no, field=field)
        return _number(s, p, f"{field}.sec", no) + 1e-9 * _number(ns, p, f"{field}.nanosec", no)
    return _number(v, p, field, no)


def _joints_jsonl(p: Path, text: str, n_joints, joint_names) -> JointTable:
    rows = []
    names_seen = None
    for no, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise SourceError(p, f"invalid JSON: {e.msg} (column {e.colno})", row=no) from None
        if not isinstance(obj, dict):
            raise SourceError(p, f"expected a JSON object, got {type(obj).__name__}", row=no)
        key = next((k for k in ("joints", "q", "position") if k in obj), None)
        if key is None:
            raise SourceError(p, "required key is missing (the readings: 'joints', 'q' or 'position')", row=no,
                              field="joints")
        vals = obj[key]
        if vals is None:
            q = None
        else:
            if not isinstance(vals, list):
                raise SourceError(p, f"expected a list of numbers, got {type(vals).__name__}", row=no, field=key)
            q = np.array([_number(v, p, f"{key}[{i}]", no) for i, v in enumerate(vals)])
            nm = obj.get("name")
            if nm is not None:
                if not (isinstance(nm, list) and len(nm) == len(vals) and all(isinstance(s, str) for s in nm)):
                    raise SourceError(p, f"expected {len(vals)} joint names, one a value of {key!r}", row=no,
                                      field="name")
                if joint_names:
                    missing = [n for n in joint_names if n not in nm]
                    if missing:
                        raise SourceError(p, f"joint {missing[0]!r} of the robot has no reading", row=no,
                                          field="name")
                    q = np.array([q[nm.index(n)] for n in joint_names])
                names_seen = tuple(joint_names or nm)
            _check_count(p, len(q), n_joints, no, key)
        extra: dict[str, Any] = {}
        for k, cands in (("image", _IMAGE_COLS), ("session", _SESSION_COLS), ("index", _INDEX_COLS)):
            c = next((c for c in cands if obj.get(c) is not None), None)
            if c is None:
                continue
            v = obj[c]
            if k == "index":
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise SourceError(p, f"expected a whole number >= 0, got {v!r}", row=no, field=c)
            elif not isinstance(v, str):
                raise SourceError(p, f"expected a string, got {type(v).__name__}", row=no, field=c)
            extra[k] = v
        tk = next((c for c in _TIME_COLS if obj.get(c) is not None), None)
        if tk is None and isinstance(obj.get("header"), dict) and obj["header"].get("stamp") is not None:
            extra["time"] = _stamp(obj["header"]["stamp"], p, no, "header.stamp")
        elif tk is not None:
            extra["time"] = _stamp(obj[tk], p, no, tk)
        rows.append(JointRow(no, q, **extra))
    return JointTable(str(p), tuple(rows), names_seen)
