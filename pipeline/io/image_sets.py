"""The images to import and each image's joint reading.

:func:`session_images` (one folder a session) and :func:`table_images` (one
folder with a table of session and grid point) list them as :class:`ImageRef`;
:func:`match_joints` gives each its reading from the joint logs, by file name,
index or timestamp (:data:`MATCH_MODES`).
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.dataset import IMAGE_EXTENSIONS, SESSIONS
from pipeline.io.joint_logs import _IMAGE_COLS, _POINT_COLS, _SESSION_COLS, _TIME_COLS, JointTable
from pipeline.io.sources import SourceError, _natural_key, _number, _read_text

__all__ = ["ImageRef", "MATCH_MODES", "DEFAULT_TIME_TOLERANCE_S", "session_images", "table_images", "match_joints"]

#: How joint readings are matched to images.
MATCH_MODES = ("auto", "name", "index", "time")
#: Largest time between an image and its joint reading with ``match="time"``, s.
DEFAULT_TIME_TOLERANCE_S = 0.05


# --------------------------------------------------------------------------- images


@dataclass(frozen=True)
class ImageRef:
    """One image to import.

    Attributes
    ----------
    session : {"planned", "actual"}
    point : int
    source : Path
        The file to copy or link.
    rel : str
        Its path in the new dataset folder.
    keys : tuple of str
        Names a joint log may give it by (its path relative to its folder, with
        and without the folder name, and its file name).
    time : float or None
        s.
    """

    session: str
    point: int
    source: Path
    rel: str
    keys: tuple[str, ...]
    time: float | None = None


def _list_images(folder: Path, flag: str) -> tuple[list[Path], list[str]]:
    if not folder.exists():
        raise SourceError(folder, "no such folder", field=flag)
    if not folder.is_dir():
        raise SourceError(folder, "not a folder of images", field=flag)
    images, ignored = [], []
    for q in sorted(folder.iterdir(), key=lambda x: _natural_key(x.name)):
        if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS and not q.name.startswith("."):
            images.append(q)
        else:
            ignored.append(q.name)
    if not images:
        raise SourceError(folder, f"no images (files ending {', '.join(IMAGE_EXTENSIONS)})", field=flag)
    return images, ignored


def _stem_time(q: Path) -> float | None:
    stem = q.name[: -len(q.suffix)] if q.suffix else q.name
    try:
        v = float(stem)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def session_images(planned: str | os.PathLike, actual: str | os.PathLike) -> tuple[list[ImageRef], list[str]]:
    """The images of one folder a session, paired into grid points.

    Images are taken in natural file-name order. When both folders hold the
    same file names, a name is one grid point; otherwise the k-th image of
    each folder is point k, and the folders must hold as many images.

    Returns
    -------
    images : list of ImageRef
        Planned first; stored as ``planned/<name>`` and ``actual/<name>``.
    notes : list of str
        Ignored files and how the points were paired.
    """
    lists, notes = {}, []
    for session, folder, flag in (("planned", Path(planned), "--planned"), ("actual", Path(actual), "--actual")):
        imgs, ignored = _list_images(folder, flag)
        lists[session] = imgs
        if ignored:
            notes.append(f"{folder}: {len(ignored)} file(s) ignored (not images): {', '.join(ignored[:5])}"
                         + (" ..." if len(ignored) > 5 else ""))
    pn, an = [q.name for q in lists["planned"]], [q.name for q in lists["actual"]]
    if pn == an:
        notes.append(f"points paired by file name ({len(pn)} in both sessions)")
    elif len(pn) == len(an):
        notes.append(f"the sessions' file names differ: points paired by order ({len(pn)} images each)")
    else:
        raise SourceError(planned, f"{len(pn)} planned and {len(an)} actual images with different file names: "
                                   "they cannot be paired into grid points; name each pair alike (000.png in both "
                                   "folders) or give one folder with --table", field="--planned")
    out = []
    for session, folder in (("planned", Path(planned)), ("actual", Path(actual))):
        for k, q in enumerate(lists[session]):
            keys = (q.name, f"{folder.name}/{q.name}", f"{session}/{q.name}")
            out.append(ImageRef(session, k, q, f"{session}/{q.name}", keys, _stem_time(q)))
    return out, notes


def table_images(folder: str | os.PathLike, table: str | os.PathLike) -> tuple[list[ImageRef], list[str]]:
    """The images of one folder with a CSV table of ``image, session, point[, time]``.

    ``image`` is relative to ``folder``; stored as ``images/<image>``.

    Returns
    -------
    images : list of ImageRef
    notes : list of str
    """
    folder, tp = Path(folder), Path(table)
    if not folder.is_dir():
        raise SourceError(folder, "no such folder" if not folder.exists() else "not a folder", field="--images")
    text = _read_text(tp, "image table")
    data = [(k + 1, r) for k, r in enumerate(csv.reader(io.StringIO(text)))
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not data:
        raise SourceError(tp, "empty table (expected a header image, session, point[, time])")
    header = [c.strip().lower() for c in data[0][1]]
    col = {}
    for key, cands in (("image", _IMAGE_COLS), ("session", _SESSION_COLS), ("point", _POINT_COLS),
                       ("time", _TIME_COLS)):
        c = next((c for c in cands if c in header), None)
        if c is None and key != "time":
            raise SourceError(tp, "required column is missing", row=data[0][0], field=key)
        if c is not None:
            col[key] = header.index(c)
    unknown = [h for i, h in enumerate(header) if i not in col.values()]
    if unknown:
        raise SourceError(tp, f"unknown column {unknown[0]!r} (accepted: image, session, point, time)",
                          row=data[0][0], field=unknown[0])
    out, seen, used = [], {}, set()
    real = folder.resolve()
    for no, r in data[1:]:
        if len(r) != len(header):
            raise SourceError(tp, f"expected {len(header)} cells (as the header), got {len(r)}", row=no)
        rel = r[col["image"]].strip()
        if not rel:
            raise SourceError(tp, "empty image path", row=no, field="image")
        q = folder / rel
        try:
            q.resolve().relative_to(real)
        except ValueError:
            raise SourceError(tp, f"image {rel!r} lies outside {folder}", row=no, field="image") from None
        if not q.is_file():
            raise SourceError(tp, f"no such image {rel!r} in {folder}", row=no, field="image")
        if q.suffix.lower() not in IMAGE_EXTENSIONS:
            raise SourceError(tp, f"{rel!r} is not a PNG, TIFF or JPEG file name", row=no, field="image")
        session = r[col["session"]].strip()
        if session not in SESSIONS:
            raise SourceError(tp, f"unknown session {session!r}; expected 'planned' or 'actual'", row=no,
                              field="session")
        pv = _number(r[col["point"]].strip(), tp, "point", no)
        if pv != int(pv) or pv < 0:
            raise SourceError(tp, f"expected a whole number >= 0, got {r[col['point']]!r}", row=no, field="point")
        key = (session, int(pv))
        if key in seen:
            raise SourceError(tp, f"({session}, point {int(pv)}) is also row {seen[key]}", row=no, field="point")
        seen[key] = no
        norm = Path(rel).as_posix()
        if norm in used:
            raise SourceError(tp, f"image {rel!r} is listed twice", row=no, field="image")
        used.add(norm)
        t = None
        if "time" in col and r[col["time"]].strip():
            t = _number(r[col["time"]].strip(), tp, header[col["time"]], no)
        out.append(ImageRef(session, int(pv), q, f"images/{norm}", (norm, q.name), t))
    if not out:
        raise SourceError(tp, "no rows (expected one a image)")
    out.sort(key=lambda im: (SESSIONS.index(im.session), im.point))
    return out, [f"{len(out)} images from {tp.name}"]


# --------------------------------------------------------------------------- matching


def match_joints(images: list[ImageRef], tables: list[JointTable], *, how: str = "auto",
                 tolerance_s: float = DEFAULT_TIME_TOLERANCE_S) -> tuple[list[np.ndarray | None], str]:
    """Each image's joint reading.

    Parameters
    ----------
    images : list of ImageRef
    tables : list of JointTable
        One log for both sessions, or one a session (rows carry ``session``).
    how : {"auto", "name", "index", "time"}
        ``name``: a row's ``image`` names the image (its file name, or its path
        relative to its folder); ``index``: rows in order (a row's ``index``
        when given), within each session when rows carry one, else planned
        images first then actual, counts equal; ``time``: the nearest reading
        (same session when rows carry one) within ``tolerance_s``, the images'
        times from the table or from file names that are a number of seconds.
        ``auto``: name if every row has an image, else time if every row and
        image has a time, else index.
    tolerance_s : float, s

    Returns
    -------
    joints : list of (n,) float or None
        One per image (None: no reading for it).
    how : str
        The mode used.

    Raises
    ------
    SourceError
        Unmatched names, mismatched counts, timestamps beyond the tolerance.
    """
    if how not in MATCH_MODES:
        raise ValueError(f"how must be one of {MATCH_MODES}, got {how!r}")
    rows = [(t, r) for t in tables for r in t.rows]
    if how == "auto":
        if rows and all(r.image is not None for _, r in rows):
            how = "name"
        elif rows and all(r.time is not None for _, r in rows) and all(im.time is not None for im in images):
            how = "time"
        else:
            how = "index"
    out: list[np.ndarray | None] = [None] * len(images)
    if how == "name":
        by_key: dict[str, list[int]] = {}
        for k, im in enumerate(images):
            for key in dict.fromkeys(im.keys):
                by_key.setdefault(key, []).append(k)
        taken: dict[int, tuple[str, int]] = {}
        for t, r in rows:
            if r.image is None:
                raise SourceError(t.file, "no image name (every row needs one with --match name)", row=r.row,
                                  field="image")
            cand = [k for k in by_key.get(Path(r.image).as_posix(), []) if r.session in (None, images[k].session)]
            if not cand:
                raise SourceError(t.file, f"no imported image is called {r.image!r}", row=r.row, field="image")
            if len(cand) > 1:
                raise SourceError(t.file, f"{r.image!r} names {len(cand)} images (in both sessions); give a "
                                          "session column or the path with its folder", row=r.row, field="image")
            k = cand[0]
            if k in taken:
                raise SourceError(t.file, f"image {r.image!r} also has row {taken[k][1]}", row=r.row, field="image")
            taken[k] = (t.file, r.row)
            out[k] = r.q
        return out, how
    if how == "index":
        sessions_known = bool(rows) and all(r.session is not None for _, r in rows)
        groups = ([(s, [k for k, im in enumerate(images) if im.session == s], [(t, r) for t, r in rows if r.session == s])
                   for s in SESSIONS] if sessions_known else [("both sessions", list(range(len(images))), rows)])
        for label, ks, rs in groups:
            explicit = rs and all(r.index is not None for _, r in rs)
            if explicit:
                for t, r in rs:
                    if r.index >= len(ks):
                        raise SourceError(t.file, f"index {r.index} is beyond the {len(ks)} images of {label}",
                                          row=r.row, field="index")
                    if out[ks[r.index]] is not None:
                        raise SourceError(t.file, f"index {r.index} is given twice", row=r.row, field="index")
                    out[ks[r.index]] = r.q
                continue
            if len(rs) != len(ks):
                file = rs[0][0].file if rs else tables[0].file
                order = "" if sessions_known else " (planned images first, then actual, in file-name order)"
                raise SourceError(file, f"{len(rs)} joint readings for {len(ks)} images of {label}: with --match "
                                        f"index each image needs one row{order}", field="rows")
            for k, (_, r) in zip(ks, rs):
                out[k] = r.q
        return out, how
    # time
    if not rows or any(r.time is None for _, r in rows):
        t, r = next(((t, r) for t, r in rows if r.time is None), (tables[0], None))
        raise SourceError(t.file, "no time (every row needs one with --match time)",
                          row=None if r is None else r.row, field="time")
    for k, im in enumerate(images):
        if im.time is None:
            raise SourceError(im.source, "no timestamp: with --match time, name images by their time in seconds "
                                         "(1712345678.250.png) or give --table with a time column", field="time")
        cand = [(abs(r.time - im.time), t, r) for t, r in rows if r.session in (None, im.session)]
        if not cand:
            raise SourceError(im.source, f"no joint reading of the {im.session} session", field="time")
        dt, t, r = min(cand, key=lambda c: c[0])
        if not dt <= tolerance_s:
            raise SourceError(im.source, f"no joint reading within {tolerance_s:g} s of the image's time {im.time:.6f} s "
                                         f"(nearest: {t.file} row {r.row} at {r.time:.6f} s, {dt:.3g} s away); raise "
                                         "--time-tolerance or check the clocks", field="time")
        out[k] = r.q
    return out, how
