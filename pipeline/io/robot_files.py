"""The robot from a source file: a DH table (CSV or YAML) or a URDF with its base and tip links.

:func:`read_dh` gives the manifest's ``robot.dh`` rows (mm, rad);
:func:`urdf_robot` the URDF's chain and the pose of its root link on the base.
"""

from __future__ import annotations

import csv
import io
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from cameras.transforms import invert_T
from pipeline.io.sources import SourceError, _load_structured, _number, _read_text
from pipeline.io.transform_files import rpy_to_R

__all__ = ["read_dh", "urdf_robot"]

def read_dh(path: str | os.PathLike) -> list[dict]:
    """Read a standard DH table: CSV (header ``a, alpha, d, offset``) or YAML.

    One row a joint, ``T = Rz(q + offset) Tz(d) Tx(a) Rx(alpha)``. Columns (or
    keys) may carry a unit: ``a_mm`` / ``a_m``, ``d_mm`` / ``d_m``,
    ``alpha_deg``, ``offset_deg`` (plain ``a``, ``d``: mm; ``alpha``,
    ``offset``: rad); ``offset`` is optional (0); ``name`` labels the joint.
    YAML: a list of rows, or ``{dh: [rows]}``.

    Returns
    -------
    list of dict
        ``{"a", "alpha", "d", "offset"[, "name"]}`` in mm and rad: the
        manifest's ``robot.dh``.

    Raises
    ------
    SourceError
    """
    p = Path(path)
    if p.suffix.lower() == ".csv":
        text = _read_text(p, "DH table")
        data = [(k + 1, r) for k, r in enumerate(csv.reader(io.StringIO(text)))
                if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
        if not data:
            raise SourceError(p, "no DH rows")
        header = [c.strip().lower() for c in data[0][1]]
        raw = []
        for no, r in data[1:]:
            if len(r) != len(header):
                raise SourceError(p, f"expected {len(header)} cells (as the header), got {len(r)}", row=no)
            raw.append((no, {h: c.strip() for h, c in zip(header, r) if c.strip() != ""}))
    else:
        doc = _load_structured(p, "DH table")
        if isinstance(doc, dict) and "dh" in doc:
            doc = doc["dh"]
        if not isinstance(doc, list):
            raise SourceError(p, "expected a list of DH rows (or {dh: [rows]})")
        raw = []
        for k, r in enumerate(doc):
            if not isinstance(r, dict):
                raise SourceError(p, f"expected a mapping of a, alpha, d, offset, got {type(r).__name__}", row=k + 1)
            raw.append((k + 1, {str(a).lower(): b for a, b in r.items()}))
    if not raw:
        raise SourceError(p, "no DH rows")
    length = {"": 1.0, "_mm": 1.0, "_m": 1000.0}
    angle = {"": 1.0, "_rad": 1.0, "_deg": math.pi / 180.0}
    rows = []
    for no, r in raw:
        out: dict[str, Any] = {}
        used = set()
        for key, units, required in (("a", length, True), ("alpha", angle, True), ("d", length, True),
                                     ("offset", angle, False)):
            found = [(key + s, f) for s, f in units.items() if key + s in r]
            if key == "offset" and not found:
                found = [(k, angle[s]) for k in ("theta", "theta_rad", "theta_deg") if k in r
                         for s in ("_deg" if k.endswith("deg") else "",)]
            if len(found) > 1:
                raise SourceError(p, f"{key!r} is given twice ({', '.join(k for k, _ in found)})", row=no, field=key)
            if not found:
                if required:
                    raise SourceError(p, "required column is missing", row=no, field=key)
                out[key] = 0.0
                continue
            k, f = found[0]
            used.add(k)
            out[key] = _number(r[k], p, k, no) * f
        if "name" in r:
            used.add("name")
            out["name"] = str(r["name"])
        unknown = [k for k in r if k not in used]
        if unknown:
            raise SourceError(p, f"unknown column {unknown[0]!r} (accepted: a, alpha, d, offset with optional "
                                 "unit suffixes _mm, _m, _rad, _deg, and name)", row=no, field=unknown[0])
        rows.append(out)
    return rows


def _urdf_fixed_pose(p: Path, root: ET.Element, link: str) -> tuple[str, np.ndarray]:
    """``(root link, T_root_link in mm)`` composing the fixed joints above ``link``."""
    parent_of = {}
    for j in root.findall("joint"):
        c, pa = j.find("child"), j.find("parent")
        if c is not None and pa is not None:
            parent_of[c.get("link")] = j
    T = np.eye(4)
    seen = {link}
    while link in parent_of:
        j = parent_of[link]
        if j.get("type") != "fixed":
            raise SourceError(p, f"joint {j.get('name')!r} between the URDF's root and the base link moves "
                                 f"(type {j.get('type')!r}); the base must be fixed to the root", field="--base")
        o = j.find("origin")
        Tj = np.eye(4)
        if o is not None:
            xyz = [float(v) for v in (o.get("xyz") or "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy") or "0 0 0").split()]
            Tj[:3, :3], Tj[:3, 3] = rpy_to_R(rpy), np.array(xyz) * 1000.0
        T = Tj @ T
        link = j.find("parent").get("link")
        if link in seen:
            raise SourceError(p, "the joints above the base link form a cycle", field="--base")
        seen.add(link)
    return link, T


def urdf_robot(path: str | os.PathLike, tip: str, base: str | None = None):
    """The chain of a URDF from ``base`` to ``tip``, as a dataset can describe it.

    Parameters
    ----------
    path : path-like
        The URDF file (lengths in metres).
    tip : str
        The link at the target centre (or the flange, with ``T_flange_tool``).
    base : str, optional
        The robot's base link (the frame the camera is fixed in); default the
        URDF's root link. Only fixed joints may lie between the root and it.

    Returns
    -------
    robot : pipeline.robot.urdf.URDFRobot
        The chain from the root link to ``tip``.
    T_base_link0 : (4, 4) float, mm
        Pose of the URDF's root link in the ``base`` link's frame (the
        manifest's ``robot.T_base_link0``).

    Raises
    ------
    SourceError
        Naming the URDF file and the field (``robot.tip``, ``--base``, ...).
    """
    from pipeline.robot.urdf import URDFError, load_urdf_robot

    p = Path(path)
    try:
        robot = load_urdf_robot(p, tip)
    except URDFError as e:
        field_ = {"robot.tip": "--tip"}.get(e.field, e.field)
        raise SourceError(p, e.reason, field=field_) from None
    T_base_link0 = np.eye(4)
    if base is not None and base != robot.root:
        if base not in robot.links:
            xml_root = ET.parse(p).getroot()
            if base not in {el.get("name") for el in xml_root.iter("link")}:
                raise SourceError(p, f"{base!r} is not a link of the URDF", field="--base")
            raise SourceError(p, f"{base!r} is not on the chain from the root {robot.root!r} to {tip!r}",
                              field="--base")
        _, T_root_base = _urdf_fixed_pose(p, ET.parse(p).getroot(), base)  # refuses a moving joint on the way
        T_base_link0 = invert_T(T_root_base)
    return robot, T_base_link0
