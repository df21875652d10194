"""Stage 2 of ``basecal run``: the target in every frame's image.

:func:`extract_targets` runs :func:`pipeline.vision.blobs.extract_blob` on
every frame of a dataset that has an image and returns a :class:`Blobs`
record: one :class:`FrameTarget` a frame, with the blob or the reason it was
refused. A refused image costs the camera that frame only; the frame's joints
still serve the encoders.

A folder of :data:`PARALLEL_MIN_IMAGES` images or more is spread over one
forked worker a core: each worker decodes its frames' files and measures them,
so decoding runs in parallel too, and the images stream through the workers
(one at a time each; none is held), only the small per-frame records coming
back, in frame order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import numpy as np

from pipeline.io.dataset import Dataset, DatasetError, Frame, read_image
from pipeline.vision.blobs import Blob, BlobParams, BlobRejected, build_tables, extract_blob

__all__ = ["FrameTarget", "Blobs", "extract_targets", "PARALLEL_MIN_IMAGES", "DEFAULT_BLOB_PARAMS"]

#: Images from which extraction is spread over worker processes.
PARALLEL_MIN_IMAGES = 24

#: Extraction settings of ``basecal run``: images as stored (OpenCV's BGR order).
DEFAULT_BLOB_PARAMS = BlobParams(channel_order="bgr")


@dataclass(frozen=True, eq=False, slots=True)
class FrameTarget:
    """The target in one frame's image, or why there is none.

    Attributes
    ----------
    frame : int
        Index in the manifest's ``frames[]``.
    session : str
        ``"planned"`` or ``"actual"``.
    point : int
        Grid point.
    image : str
        The image path as the manifest gives it.
    blob : Blob or None
        The measured target; None when refused.
    reason : str or None
        Why it was refused: one of :data:`pipeline.vision.blobs.REJECT_REASONS`,
        or ``"image"`` when the file itself is unusable (missing, corrupt,
        wrong size).
    message : str or None
        The refusal in full, naming the file, the frame and the field.
    """

    frame: int
    session: str
    point: int
    image: str
    blob: Blob | None = None
    reason: str | None = None
    message: str | None = None

    @property
    def ok(self) -> bool:
        """A target was measured."""
        return self.blob is not None


@dataclass(frozen=True, eq=False)
class Blobs:
    """The record of the extraction stage: one entry a frame with an image, in manifest order.

    Attributes
    ----------
    targets : tuple of FrameTarget
    params : BlobParams
        The extraction settings used.
    """

    targets: tuple[FrameTarget, ...]
    params: BlobParams = DEFAULT_BLOB_PARAMS

    @property
    def accepted(self) -> tuple[FrameTarget, ...]:
        """The frames whose image gave a target, in manifest order."""
        return tuple(t for t in self.targets if t.ok)

    @property
    def rejected(self) -> tuple[FrameTarget, ...]:
        """The frames whose image was refused, in manifest order."""
        return tuple(t for t in self.targets if not t.ok)

    def by_frame(self) -> dict[int, Blob]:
        """``{frame index: Blob}`` of the accepted frames."""
        return {t.frame: t.blob for t in self.targets if t.ok}

    @property
    def frames(self) -> np.ndarray:
        """(N,) int: frame indices of the accepted targets."""
        return np.array([t.frame for t in self.accepted], dtype=int)

    @property
    def centroid_uv(self) -> np.ndarray:
        """(N, 2) float, px: centroids of the accepted targets, as measured (distorted)."""
        return np.array([t.blob.centroid_uv for t in self.accepted], dtype=float).reshape(-1, 2)

    @property
    def area_px2(self) -> np.ndarray:
        """(N,) float, px²: silhouette areas of the accepted targets."""
        return np.array([t.blob.area_px2 for t in self.accepted], dtype=float)


def _label(f: Frame, **kw) -> FrameTarget:
    return FrameTarget(frame=int(f.index), session=f.session, point=int(f.point), image=f.image, **kw)


def _measure(ds: Dataset, f: Frame, params: BlobParams, images: Mapping | None) -> FrameTarget:
    try:
        img = images[f.image] if images is not None else read_image(ds, f)
        return _label(f, blob=extract_blob(img, params=params))
    except BlobRejected as exc:
        return _label(f, reason=exc.reason,
                      message=f"{f.image}: frames[{f.index}]: image rejected ({exc.reason}): {exc.message}")
    except DatasetError as exc:
        return _label(f, reason="image", message=str(exc))


_WORK: tuple | None = None  # (dataset, frames, params) inherited by forked workers


def _measure_one(i: int) -> FrameTarget:
    ds, frames, params = _WORK
    return _measure(ds, frames[i], params, None)


def _chunk(n_frames: int, n_workers: int) -> int:
    """Frames a worker takes at a time: enough to keep the messages few, small enough
    that the workers finish together (and that a long folder streams)."""
    return max(1, min(16, n_frames // (8 * n_workers)))


def _n_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def extract_targets(
    ds: Dataset,
    *,
    params: BlobParams = DEFAULT_BLOB_PARAMS,
    images: Mapping[str, np.ndarray] | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Blobs:
    """The target in every image of a dataset.

    Parameters
    ----------
    ds : Dataset
        Loaded (images need not have been checked: a bad file refuses its frame only).
    params : BlobParams
        Extraction settings (default: OpenCV channel order, as files are read).
    images : mapping of str to (H, W) or (H, W, C) ndarray, optional
        In-memory images by the manifest's image path (for example a generated
        dataset not yet written); default: read each file.
    workers : int, optional
        Worker processes; default all cores for :data:`PARALLEL_MIN_IMAGES`
        images or more (forked, so they inherit the loaded dataset), else 1.
        Each worker reads and measures its frames, a few at a time; results
        come back in frame order whatever the scheduling.
    progress : callable, optional
        Called as ``progress(done, total)`` in this process as each frame's
        result arrives (``done`` frames of ``total`` measured; a progress bar's update).

    Returns
    -------
    Blobs
        One :class:`FrameTarget` a frame that has an image, in manifest order.
    """
    global _WORK
    import multiprocessing as mp

    frames = [f for f in ds.frames if f.image is not None]
    n = _n_workers() if workers is None else int(workers)
    if images is not None or len(frames) < PARALLEL_MIN_IMAGES and workers is None or n <= 1 \
            or "fork" not in mp.get_all_start_methods():
        return Blobs(_reported((_measure(ds, f, params, images) for f in frames), len(frames), progress), params)
    n = min(n, 8, len(frames))
    build_tables()  # once, here: the forked workers share them
    _WORK = (ds, frames, params)
    try:
        with mp.get_context("fork").Pool(n) as pool:
            out = _reported(pool.imap(_measure_one, range(len(frames)), chunksize=_chunk(len(frames), n)),
                            len(frames), progress)
    finally:
        _WORK = None
    return Blobs(out, params)


def _reported(results: Iterable[FrameTarget], total: int, progress) -> tuple[FrameTarget, ...]:
    """The results as a tuple, ``progress(done, total)`` called as each arrives."""
    if progress is None:
        return tuple(results)
    out = []
    for t in results:
        out.append(t)
        progress(len(out), total)
    return tuple(out)
