"""Write a dataset folder (format version 1): validated, atomic, byte-for-byte deterministic.

:func:`write_dataset` validates a manifest with the loader's own code
(:mod:`pipeline.io.dataset`), writes the folder into a temporary sibling and
renames it into place, so a failure never leaves a half-written dataset; the
same manifest and images always give the same bytes.
:func:`manifest_from_dataset` turns a loaded :class:`~pipeline.io.dataset.Dataset`
back into its manifest (the round trip ``load -> manifest -> write -> load``
gives the same dataset). Nothing here modifies an input folder.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import posixpath
import secrets
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from pipeline.io.dataset import (
    FORMAT,
    IMAGE_EXTENSIONS,
    MANIFEST_NAME,
    TRUTH_NAME,
    VERSION,
    Dataset,
    DatasetError,
    DatasetWarning,
    Frame,
    _build_dataset,
    _Checker,
    _parse_json,
    _parse_truth,
    _to_jsonable,
    load_dataset,
    port_json,
)
from pipeline.io.images import _MemorySource

__all__ = ["write_dataset", "manifest_from_dataset"]

# Fixed encoder settings: the same array always gives the same bytes.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]
_JPEG_PARAMS = [cv2.IMWRITE_JPEG_QUALITY, 95]
_TIFF_PARAMS = [cv2.IMWRITE_TIFF_COMPRESSION, 1]  # 1: no compression


def _json_bytes(obj: Any) -> bytes:
    # key order as given, floats by repr (json uses float.__repr__), no NaN
    return (json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=False) + "\n").encode("utf-8")


def _encode_image(rel: str, img: Any, field: str) -> tuple[bytes, tuple[int, int]]:
    def err(reason: str) -> DatasetError:
        return DatasetError(rel, reason, field=field)

    ext = posixpath.splitext(rel)[1].lower()
    if ext not in IMAGE_EXTENSIONS:
        raise err(f"unsupported image extension {ext!r}; use one of {', '.join(IMAGE_EXTENSIONS)}")
    a = np.asarray(img)
    if a.dtype not in (np.uint8, np.uint16):
        raise err(f"expected a uint8 or uint16 array, got {a.dtype}")
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 3, 4))):
        raise err(f"expected an (H, W) or (H, W, 1|3|4) array, got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise err(f"empty image, shape {a.shape}")
    if ext in (".jpg", ".jpeg") and (a.dtype != np.uint8 or (a.ndim == 3 and a.shape[2] == 4)):
        raise err("JPEG holds 8-bit grey or colour only")
    params = {".png": _PNG_PARAMS, ".jpg": _JPEG_PARAMS, ".jpeg": _JPEG_PARAMS}.get(ext, _TIFF_PARAMS)
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(a), params)
    if not ok:
        raise err("OpenCV could not encode the image")
    return buf.tobytes(), (int(a.shape[1]), int(a.shape[0]))


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False when unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(e, os.strerror(e), str(a))


def _sibling(path: Path, tag: str) -> Path:
    while True:
        p = path.parent / f".{path.name}.{tag}-{secrets.token_hex(4)}"
        if not os.path.lexists(p):
            return p


def write_dataset(
    path: str | os.PathLike,
    manifest: Mapping,
    images: Mapping[str, np.ndarray] | None = None,
    truth: Mapping | None = None,
    *,
    overwrite: bool = False,
    files: Mapping[str, bytes | str] | None = None,
    sources: Mapping[str, str | os.PathLike] | None = None,
    link: bool = False,
    progress=None,
) -> Path:
    """Write a dataset folder atomically and deterministically.

    The manifest is validated first with the same code as :func:`load_dataset`
    (images checked against the ``images`` given); nothing is written when it
    fails. Everything is then written into a temporary sibling folder, loaded
    back as a check, and renamed into place.

    Parameters
    ----------
    path : str or path-like
        The dataset folder to create. Its parent is created when missing.
    manifest : dict
        The content of ``dataset.json``. numpy arrays and scalars become
        nested lists and Python numbers; key order is kept; floats are written
        by ``repr`` so they read back exactly; ``indent=1``.
    images : dict of str to ndarray, optional
        Image arrays by path relative to the folder (``"planned/000.png"``);
        uint8 or uint16, (H, W) or (H, W, C) in OpenCV channel order. Encoded
        by extension (PNG with fixed compression; TIFF uncompressed; JPEG
        quality 95). Every image a frame references must be here.
    truth : dict, optional
        The content of ``truth.json`` (synthetic data only); must hold a rigid
        ``T_planned_actual``.
    overwrite : bool
        Replace an existing folder (default False: refuse). As a safeguard only
        a folder that is empty or holds a ``dataset.json`` is replaced. On
        Linux the swap is a single atomic ``renameat2``; elsewhere two renames.
    files : dict of str to bytes or str, optional
        Other files by relative path, e.g. the URDF named by ``robot.urdf``.
    sources : dict of str to path-like, optional
        Files to copy as they are (images already encoded, a URDF) by relative
        path in the new folder: the path of each source file. Images among
        them are checked like any other (header, size, integrity). The
        sources are only read.
    link : bool
        Hard-link the ``sources`` instead of copying them (the same file
        system is needed; a dataset then shares those files with their
        source, so that editing one edits the other).
    progress : callable, optional
        Called with the number of files written so far, after each file.

    Returns
    -------
    Path
        The dataset folder.

    Raises
    ------
    DatasetError
        When the manifest, an image or the truth breaks the format.
    FileExistsError
        When ``path`` exists and ``overwrite`` is False (or it is not a
        dataset folder).
    """
    path = Path(path).absolute()
    if os.path.lexists(path):
        if not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        if path.is_symlink() or not path.is_dir():
            raise FileExistsError(f"{path} exists and is not a folder; refusing to replace it")
        if any(path.iterdir()) and not (path / MANIFEST_NAME).is_file():
            raise FileExistsError(f"{path} is a non-empty folder without {MANIFEST_NAME}; refusing to replace it")

    # ---- everything is prepared in memory before anything is written
    m = _to_jsonable(manifest, MANIFEST_NAME, "")
    manifest_bytes = json.dumps(m, allow_nan=True)  # NaN survives to the validator, which names it
    m = _parse_json(manifest_bytes.encode("utf-8"), MANIFEST_NAME)

    c = _Checker(MANIFEST_NAME)
    blobs: dict[str, bytes] = {}
    sizes: dict[str, tuple[int, int]] = {}
    for rel, img in (images or {}).items():
        rel_s = Path(rel).as_posix() if isinstance(rel, os.PathLike) else rel
        norm = c.relpath(rel_s, "images")
        if norm in blobs:
            raise DatasetError(norm, "given twice in `images`", field="images")
        blobs[norm], sizes[norm] = _encode_image(norm, img, "images")
    others: dict[str, bytes] = {}
    for rel, content in (files or {}).items():
        rel_s = Path(rel).as_posix() if isinstance(rel, os.PathLike) else rel
        norm = c.relpath(rel_s, "files")
        if norm in blobs or norm in others:
            raise DatasetError(norm, "given twice in `images`/`files`", field="files")
        others[norm] = content.encode("utf-8") if isinstance(content, str) else bytes(content)
    copies: dict[str, Path] = {}
    for rel, src in (sources or {}).items():
        rel_s = Path(rel).as_posix() if isinstance(rel, os.PathLike) else rel
        norm = c.relpath(rel_s, "sources")
        if norm in blobs or norm in others or norm in copies:
            raise DatasetError(norm, "given twice in `images`/`files`/`sources`", field="sources")
        copies[norm] = Path(src)
    for reserved in (MANIFEST_NAME, TRUTH_NAME):
        if reserved in blobs or reserved in others or reserved in copies:
            raise DatasetError(reserved, "is written by write_dataset itself; not allowed in `images`/`files`")

    ds, notes = _build_dataset(m, path, _MemorySource(sizes, others, copies), "raise")
    for note in notes:
        warnings.warn(note, DatasetWarning, stacklevel=2)
    out_files = {MANIFEST_NAME: _json_bytes(m)}
    if truth is not None:
        t = _parse_json(json.dumps(_to_jsonable(truth, TRUTH_NAME, "")).encode("utf-8"), TRUTH_NAME)
        _parse_truth(t, TRUTH_NAME)
        out_files[TRUTH_NAME] = _json_bytes(t)
    out_files.update(blobs)
    out_files.update(others)

    # ---- write into a temporary sibling, check it, rename it into place
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(path, "tmp")
    os.mkdir(tmp)
    try:
        for k, rel in enumerate(sorted(out_files)):
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            with open(target, "wb") as fh:
                fh.write(out_files[rel])
                fh.flush()
                os.fsync(fh.fileno())
            if progress is not None:
                progress(k + 1)
        for k, rel in enumerate(sorted(copies)):
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            _copy_or_link(copies[rel], target, link)
            if progress is not None:
                progress(len(out_files) + k + 1)
        for d in sorted({str((tmp / rel).parent) for rel in (*out_files, *copies)}, key=len, reverse=True):
            _fsync_dir(Path(d))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DatasetWarning)
            load_dataset(tmp, check_images=True)  # what was written must load
        _rename_into_place(tmp, path, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(path.parent)
    return path


def _copy_or_link(src: Path, target: Path, link: bool) -> None:
    """Copy (contents only, then fsync) or hard-link one source file; the source is only read."""
    if link:
        try:
            os.link(src, target)
            return
        except OSError as e:
            raise DatasetError(str(src), f"cannot be hard-linked into {target.parent} ({e.strerror or e}); "
                                         "links need the same file system: copy instead") from None
    with open(src, "rb") as fin, open(target, "wb") as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)
        fout.flush()
        os.fsync(fout.fileno())


def _rename_into_place(tmp: Path, path: Path, overwrite: bool) -> None:
    if not os.path.lexists(path):
        os.rename(tmp, path)  # fails (ENOTEMPTY/EEXIST) if someone created a non-empty folder meanwhile
        return
    if not overwrite:
        raise FileExistsError(f"{path} appeared while writing; pass overwrite=True to replace it")
    if _exchange(tmp, path):  # tmp now holds the old dataset
        shutil.rmtree(tmp, ignore_errors=True)
        return
    old = _sibling(path, "old")
    os.rename(path, old)
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(old, path)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _frame_extras(ds: Dataset, f: Frame) -> dict:
    raw_frames = ds.manifest.get("frames") if isinstance(ds.manifest, dict) else None
    if isinstance(raw_frames, list) and 0 <= f.index < len(raw_frames) and isinstance(raw_frames[f.index], dict):
        raw = raw_frames[f.index]
        if raw.get("session") == f.session:
            return {k: v for k, v in raw.items() if k not in ("session", "point", "image", "joints")}
    return {}


def manifest_from_dataset(dataset: Dataset) -> dict:
    """A manifest describing a :class:`Dataset`, ready for :func:`write_dataset`.

    Built from the typed fields (so a dataset changed with
    ``dataclasses.replace`` is described as changed); keys of the original
    manifest that basecal does not interpret are carried over. Dropped frames
    are left out. Arrays are converted to nested lists.

    Parameters
    ----------
    dataset : Dataset

    Returns
    -------
    dict
    """
    ds = dataset
    raw = ds.manifest if isinstance(ds.manifest, dict) else {}
    known = {"format", "version", "name", "camera", "target", "robot", "grid", "noise", "frames"}
    m: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": ds.name}
    cam = ds.camera
    raw_cam = raw.get("camera") if isinstance(raw.get("camera"), dict) else {}
    m["camera"] = {
        "image_size": [int(v) for v in cam.image_size],
        "K": cam.K.tolist(),
        "dist": cam.dist.tolist(),
        "T_base_camera": cam.T_base_camera.tolist(),
        **({} if cam.port is None else {"port": port_json(cam.port)}),
        **{k: v for k, v in raw_cam.items() if k not in ("image_size", "K", "dist", "T_base_camera", "port")},
    }
    raw_tgt = raw.get("target") if isinstance(raw.get("target"), dict) else {}
    tgt: dict[str, Any] = {"shape": ds.target.shape, "radius": float(ds.target.radius)}
    if ds.target.area_law is not None:
        tgt["area_law"] = {"A0": float(ds.target.area_law.A0), "z0": float(ds.target.area_law.z0)}
    tgt.update({k: v for k, v in raw_tgt.items() if k not in ("shape", "radius", "area_law")})
    m["target"] = tgt
    r = ds.robot
    rob: dict[str, Any] = {}
    if r.name is not None:
        rob["name"] = r.name
    rob["T_base_link0"] = r.T_base_link0.tolist()
    if r.dh is not None:
        rob["dh"] = [dict(row) for row in r.dh]
    if r.urdf is not None:
        rob["urdf"] = r.urdf
    if r.tip is not None:
        rob["tip"] = r.tip
    rob["T_flange_tool"] = r.T_flange_tool.tolist()
    robot_known = ("name", "T_base_link0", "dh", "urdf", "tip", "T_flange_tool")
    rob.update({k: v for k, v in (r.raw or {}).items() if k not in robot_known})
    m["robot"] = rob
    if ds.grid is not None:
        m["grid"] = ds.grid.tolist()
    noise = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in ds.noise.items() if v is not None}
    if noise:
        m["noise"] = noise
    frames = []
    for f in ds.frames:
        fr: dict[str, Any] = {"session": f.session, "point": int(f.point)}
        if f.image is not None:
            fr["image"] = f.image
        if f.joints is not None:
            fr["joints"] = f.joints.tolist()
        fr.update(_frame_extras(ds, f))
        frames.append(fr)
    m["frames"] = frames
    m.update({k: v for k, v in raw.items() if k not in known})
    return m
