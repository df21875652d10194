"""The checks of a JSON value field by field, and the JSON text of a manifest.

:class:`_Checker` reads one field of a parsed manifest (or ``truth.json``) at a
time: a required key, an object, a number, an integer, a string, an array or
matrix of finite numbers, a rigid transform (one rounded to a few decimals
re-orthonormalised, within :data:`ROUNDED_RIGIDITY_TOL`, and noted), a path
that stays inside the dataset folder, the keys an object may hold; each
refusal is a :class:`pipeline.io.records.DatasetError` naming the file, the
frame and the field. :class:`_Gather` collects the problems of independent
parts (``basecal validate``). :func:`_find_nonfinite` finds the first NaN or
infinity in a value; :func:`_parse_json` parses JSON text, refusing a
duplicate key; :func:`_to_jsonable` turns numpy values and paths back into
JSON ones.

Part of :mod:`pipeline.io.dataset` until it was split by idea; it re-exports
:data:`ROUNDED_RIGIDITY_TOL`. No file I/O.
"""

from __future__ import annotations

import contextlib
import difflib
import json
import os
import posixpath
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Mapping

import numpy as np

from cameras.transforms import check_rigid, nearest_rotation
from pipeline.io.records import EXTENSION_PREFIX, MANIFEST_KEYS, DatasetError

__all__ = ["ROUNDED_RIGIDITY_TOL"]


#: A transform whose rotation is orthonormal to this but not to
#: ``cameras.transforms.RIGIDITY_TOL`` (a matrix written with 3 or 4 decimals)
#: is re-orthonormalised with a warning rather than refused.
ROUNDED_RIGIDITY_TOL = 2e-3


# --------------------------------------------------------------------------- validation helpers


def _typename(x: Any) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, (int, float)):
        return "a number"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, dict):
        return "an object"
    if isinstance(x, list):
        return "a list"
    return type(x).__name__


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _index_str(idx) -> str:
    return "".join(f"[{int(i)}]" for i in idx)


class _Checker:
    """Raises :class:`DatasetError` about one file; optionally about one frame."""

    def __init__(self, file: str, frame: int | None = None, context: str | None = None,
                 notes: list | None = None) -> None:
        self.file = file
        self.frame = frame
        self.context = context
        self.notes: list[str] = [] if notes is None else notes  # non-fatal findings, shared with for_frame

    def for_frame(self, index: int, context: str | None) -> "_Checker":
        return _Checker(self.file, index, context, self.notes)

    def error(self, field: str | None, reason: str, cls: type = DatasetError, file: str | None = None) -> DatasetError:
        return cls(file or self.file, reason, frame=self.frame, field=field, context=self.context)

    # -- fields
    def keys(self, obj: dict, schema: str, path: str) -> None:
        """Refuse a key of ``obj`` that the format does not define (``x-`` keys excepted)."""
        allowed = MANIFEST_KEYS[schema]
        for k in obj:
            if k in allowed or k.startswith(EXTENSION_PREFIX):
                continue
            near = [a for a in allowed if a.lower() == k.lower()] or difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise self.error(f"{path}.{k}" if path else k,
                             f"unknown key {k!r}{hint} (accepted here: {', '.join(allowed)}; "
                             f"or a key starting with {EXTENSION_PREFIX!r} for your own notes)")

    def bounded(self, problem: str | None, path: str) -> None:
        """Refuse a value that :mod:`pipeline.io.limits` found implausible."""
        if problem is not None:
            raise self.error(path, problem)

    def require(self, obj: dict, key: str, path: str) -> Any:
        if key not in obj:
            raise self.error(path, "required field is missing")
        if obj[key] is None:
            raise self.error(path, "required field is null")
        return obj[key]

    def obj(self, v: Any, path: str) -> dict:
        if not isinstance(v, dict):
            raise self.error(path, f"expected an object, got {_typename(v)}")
        return v

    def number(self, v: Any, path: str, *, positive: bool = False, nonneg: bool = False) -> float:
        if not _is_number(v):
            raise self.error(path, f"expected a number, got {_typename(v)}")
        try:
            x = float(v)
        except OverflowError:
            raise self.error(path, "number too large") from None
        if not np.isfinite(x):
            raise self.error(path, f"expected a finite number, got {x!r}")
        if positive and not x > 0:
            raise self.error(path, f"must be > 0, got {v!r}")
        if nonneg and not x >= 0:
            raise self.error(path, f"must be >= 0, got {v!r}")
        return x

    def integer(self, v: Any, path: str, *, minimum: int | None = None) -> int:
        if not _is_number(v):
            raise self.error(path, f"expected an integer, got {_typename(v)}")
        if isinstance(v, float):
            if not np.isfinite(v) or v != int(v):
                raise self.error(path, f"expected an integer, got {v!r}")
            v = int(v)
        if minimum is not None and v < minimum:
            raise self.error(path, f"must be >= {minimum}, got {v}")
        return int(v)

    def string(self, v: Any, path: str) -> str:
        if not isinstance(v, str):
            raise self.error(path, f"expected a string, got {_typename(v)}")
        return v

    def array(self, v: Any, path: str, what: str) -> np.ndarray:
        """Nested lists of numbers -> float64 array (finite)."""
        if not isinstance(v, list):
            raise self.error(path, f"expected {what}, got {_typename(v)}")

        def walk(x: Any, idx: tuple) -> None:
            if isinstance(x, list):
                for i, y in enumerate(x):
                    walk(y, idx + (i,))
            elif not _is_number(x):
                raise self.error(path, f"expected {what}, found {_typename(x)} at {_index_str(idx)}")

        walk(v, ())
        try:
            a = np.array(v, dtype=float)
        except OverflowError:
            raise self.error(path, "number too large") from None
        except ValueError:
            raise self.error(path, f"expected {what}, got nested lists of unequal lengths") from None
        bad = ~np.isfinite(a)
        if bad.any():
            raise self.error(path, f"contains NaN or infinity (at {_index_str(np.argwhere(bad)[0])})")
        return a

    def matrix(self, v: Any, path: str, shape: tuple[int, int]) -> np.ndarray:
        what = f"a {shape[0]}x{shape[1]} matrix (nested lists of numbers)"
        a = self.array(v, path, what)
        if a.shape != shape:
            raise self.error(path, f"expected {what}, got {_shape_str(a)}")
        return a

    def rigid(self, v: Any, path: str) -> np.ndarray:
        """A rigid 4x4 transform. One written with few decimals (its rotation
        orthonormal only to :data:`ROUNDED_RIGIDITY_TOL`) is accepted, replaced by
        the nearest rotation (SVD), and noted; anything further off is refused."""
        T = self.matrix(v, path, (4, 4))
        try:
            return check_rigid(T, name=path.rsplit(".", 1)[-1])
        except ValueError as strict:
            try:
                check_rigid(T, name=path.rsplit(".", 1)[-1], tol=ROUNDED_RIGIDITY_TOL)
            except ValueError:
                raise self.error(path, str(strict)) from None
        R = nearest_rotation(T[:3, :3])
        err = float(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max())
        self.notes.append(f"{self.file}: field '{path}': rotation orthonormal only to {err:.2g} (rounded?); "
                          "replaced by the nearest rotation")
        out = np.eye(4)
        out[:3, :3] = R
        out[:3, 3] = T[:3, 3]
        return out

    def relpath(self, v: Any, path: str) -> str:
        """A path that stays inside the dataset folder (lexically); returns it normalised."""
        rel = self.string(v, path)
        if rel == "":
            raise self.error(path, "empty path")
        if "\0" in rel:
            raise self.error(path, "path contains a NUL character")
        if "\\" in rel:
            raise self.error(path, f"path {rel!r} uses '\\'; use '/' as the separator")
        if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).drive:
            raise self.error(path, f"path {rel!r} is absolute; paths are relative to the dataset folder")
        norm = posixpath.normpath(rel)
        if norm == ".." or norm.startswith("../"):
            raise self.error(path, f"path {rel!r} leaves the dataset folder through '..'")
        if norm == ".":
            raise self.error(path, f"path {rel!r} names the dataset folder itself, not a file")
        return norm


class _Gather:
    """Where the checks of a manifest's independent parts report: the first problem raised
    (``sink`` None: :func:`load_dataset`), or every one gathered into ``sink`` and checking
    going on with the next part (``basecal validate``); :meth:`done` then raises the first.

    A part that depends on a refused one (the target on the camera) is not checked; a problem
    in a field already refused (NaN found once by the whole-manifest scan, again by its part)
    is not listed twice."""

    def __init__(self, sink: list | None) -> None:
        self.sink = sink

    @contextlib.contextmanager
    def part(self):
        """Checks of one part: with a sink, a :class:`DatasetError` raised inside is gathered."""
        if self.sink is None:
            yield
            return
        try:
            yield
        except DatasetError as e:
            self.add(e)

    def add(self, e: DatasetError) -> None:
        def nested(a: str | None, b: str | None) -> bool:
            return a is not None and b is not None and (a == b or b.startswith((a + ".", a + "[")))
        if not any(o.file == e.file and (nested(o.field, e.field) or nested(e.field, o.field)) for o in self.sink):
            self.sink.append(e)

    def done(self) -> None:
        """Raise the first gathered problem, if any."""
        if self.sink:
            raise self.sink[0]


def _shape_str(a: np.ndarray) -> str:
    if a.ndim == 1:
        return f"a list of {a.shape[0]} numbers"
    if a.ndim == 2:
        return f"{a.shape[0]}x{a.shape[1]}"
    if a.ndim == 0:
        return "a number"
    return f"an array of shape {a.shape}"


def _find_nonfinite(x: Any, path: str, idx: str = "") -> tuple[str, str] | None:
    """First non-finite float in a JSON value: ``(field path, list index suffix)`` or None.

    ``{"robot": {"dh": [{"a": nan}]}}`` gives ``("robot.dh[0].a", "")``;
    ``{"camera": {"K": [[nan, ...]]}}`` gives ``("camera.K", "[0][0]")``.
    """
    if isinstance(x, float):
        return None if np.isfinite(x) else (path, idx)
    if isinstance(x, dict):
        for k, v in x.items():
            r = _find_nonfinite(v, f"{path}{idx}.{k}" if (path or idx) else str(k))
            if r:
                return r
    elif isinstance(x, list):
        for i, v in enumerate(x):
            r = _find_nonfinite(v, path, f"{idx}[{i}]")
            if r:
                return r
    return None


# --------------------------------------------------------------------------- JSON text


def _parse_json(data: bytes, file: str) -> Any:
    def no_duplicates(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise DatasetError(file, f"invalid JSON: duplicate key {k!r} in an object", field=k)
            out[k] = v
        return out

    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DatasetError(file, f"not UTF-8 text (bad byte at offset {e.start})") from None
    try:
        return json.loads(text, object_pairs_hook=no_duplicates)
    except json.JSONDecodeError as e:
        raise DatasetError(file, f"invalid JSON: {e.msg}", line=e.lineno, column=e.colno) from None
    except RecursionError:
        raise DatasetError(file, "invalid JSON: nested too deeply") from None


# --------------------------------------------------------------------------- JSON values


def _to_jsonable(x: Any, file: str, path: str) -> Any:
    """numpy arrays/scalars -> lists/Python numbers, tuples -> lists, paths -> str; key order kept."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, float)):
        return x
    if isinstance(x, np.ndarray):
        return _to_jsonable(x.tolist(), file, path)
    if isinstance(x, np.generic):
        return _to_jsonable(x.item(), file, path)
    if isinstance(x, os.PathLike):
        return Path(x).as_posix()
    if isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            if not isinstance(k, str):
                raise DatasetError(file, f"object keys must be strings, got {k!r}", field=path or None)
            out[k] = _to_jsonable(v, file, f"{path}.{k}" if path else k)
        return out
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v, file, path) for v in x]
    raise DatasetError(file, f"cannot be written to JSON: {type(x).__name__}", field=path or None)
