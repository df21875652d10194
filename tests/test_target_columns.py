"""The extraction's per-frame records stored by column (``pipeline.vision.targets.FrameTargets``).

The columns must give back every record as packed, field by field and type by
type, must cover every field of the blob records (a field added later without
a column fails here), must refuse a value they cannot hold, and must take a
fraction of the memory of the records as Python objects.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import pickle
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from pipeline.io.dataset import load_dataset, read_image
from pipeline.vision.blobs import Blob, BlobEllipse, BlobQuality, extract_blob
from pipeline.vision.targets import (
    BLOB_LAYOUT,
    DEFAULT_BLOB_PARAMS,
    Blobs,
    FrameTarget,
    FrameTargets,
    _blob_layout,
    extract_targets,
)

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"

#: Frames of the demo measured in the real-extraction tests: the first and last few (both sessions).
N_EACH_END = 3
#: Copies of a real record in the memory test.
N_MEMORY_FRAMES = 2000
#: Most bytes a frame the columns may hold (176 of them the blob's 22 float64 numbers, about 75 the image path).
MAX_BYTES_A_FRAME = 400
#: The records as Python objects take more than this many times the columns' memory.
MIN_OBJECTS_OVER_COLUMNS = 3.0


# ------------------------------------------------------------------ helpers


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def assert_same(a, b, where: str = "record") -> None:
    """``a`` and ``b`` equal field by field: same types, floats to the bit (NaN is NaN), arrays float64 (2,)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__}"
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert b.dtype == np.float64 and b.shape == a.shape == (2,), f"{where}: {b.dtype} {b.shape}"
        assert not b.flags.writeable, f"{where}: writeable"
        assert [_bits(x) for x in a.tolist()] == [_bits(x) for x in b.tolist()], f"{where}: {a} != {b}"
    elif isinstance(a, float):
        assert _bits(a) == _bits(b), f"{where}: {a!r} != {b!r}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _uv(u: float, v: float) -> np.ndarray:
    a = np.array([u, v], dtype=np.float64)
    a.setflags(write=False)
    return a


def _blob(k: int, *, edge: bool) -> Blob:
    """A hand-made blob whose every number is distinct (k apart from another's); the edge fields NaN unless ``edge``."""
    x = 100.0 + 37.0 * k
    extra = dict(area_method="edge", edge_blur_px=0.8 + k, limb_shading=0.25 + k / 10, area_std_px2=1.5 + k) \
        if edge else {}
    q = BlobQuality(contrast=x + 0.1, noise_std=x + 0.2, background=x + 0.3, plateau=x + 0.4, circularity=0.9 + k / 100,
                    touches_border=bool(k % 2), saturated=not k % 2, saturated_fraction=k / 1000,
                    n_candidates=k + 1, second_best_ratio=k / 7, edge_width_px=x / 50, **extra)
    return Blob(centroid_uv=_uv(x + 1 / 3, x + 2 / 3), area_px2=x * 4.5,
                ellipse=BlobEllipse(_uv(x + 1 / 7, x + 2 / 7), _uv(x / 9, x / 11), -0.0 if k == 0 else k / 13),
                quality=q)


def _records() -> list[FrameTarget]:
    """Accepted and refused frames of both sessions, the accepted ones with and without the edge fields."""
    out = []
    for k in range(7):
        session = ("planned", "actual")[k % 2]
        image = f"{session}/frame_{k:04d}.png"
        if k in (2, 5):
            out.append(FrameTarget(frame=10 + k, session=session, point=k // 2, image=image, reason="no_target",
                                   message=f"{image}: frames[{10 + k}]: image rejected (no_target): nothing"))
        else:
            out.append(FrameTarget(frame=10 + k, session=session, point=k // 2, image=image, blob=_blob(k, edge=k % 3 != 1)))
    return out


def _expected(records):
    """What :class:`Blobs` gave when its targets were a tuple of records."""
    acc = [t for t in records if t.ok]
    return dict(
        accepted=tuple(acc), rejected=tuple(t for t in records if not t.ok),
        by_frame={t.frame: t.blob for t in acc},
        frames=np.array([t.frame for t in acc], dtype=int),
        centroid_uv=np.array([t.blob.centroid_uv for t in acc], dtype=float).reshape(-1, 2),
        area_px2=np.array([t.blob.area_px2 for t in acc], dtype=float),
    )


def _assert_blobs_match(blobs: Blobs, records) -> None:
    exp = _expected(records)
    for name in ("accepted", "rejected"):
        got = getattr(blobs, name)
        assert type(got) is tuple and len(got) == len(exp[name]), name
        for g, e in zip(got, exp[name]):
            assert_same(e, g, name)
    got = blobs.by_frame()
    assert type(got) is dict and list(got) == list(exp["by_frame"])
    for f, blob in exp["by_frame"].items():
        assert_same(blob, got[f], f"by_frame()[{f}]")
    for name in ("frames", "centroid_uv", "area_px2"):
        got = getattr(blobs, name)
        assert got.dtype == exp[name].dtype and got.shape == exp[name].shape, (name, got.dtype, got.shape)
        np.testing.assert_array_equal(got, exp[name])


def _leaf_paths(record, prefix: str = "") -> list[str]:
    """Dotted paths of a record's leaf values, found from the values themselves (not from the annotations)."""
    out = []
    for f in dataclasses.fields(record):
        v = getattr(record, f.name)
        out += _leaf_paths(v, f"{prefix}{f.name}.") if dataclasses.is_dataclass(v) else [prefix + f.name]
    return out


# ------------------------------------------------------------------ round trip


def test_round_trip_by_index_negative_index_slice_and_iteration():
    recs = _records()
    ft = FrameTargets(iter(recs))  # a stream, as from the workers
    assert len(ft) == len(recs)
    for i, r in enumerate(recs):
        assert_same(r, ft[i], f"[{i}]")
        assert_same(r, ft[i - len(recs)], f"[{i - len(recs)}]")
        assert_same(r, ft[np.int64(i)], f"[np.int64({i})]")
    for got, r in zip(ft, recs, strict=True):
        assert_same(r, got, "iter")
    for s in (slice(None), slice(1, None), slice(None, None, -2), slice(2, 5), slice(9, 20)):
        got = ft[s]
        assert type(got) is tuple and len(got) == len(recs[s])
        for g, r in zip(got, recs[s]):
            assert_same(r, g, f"[{s}]")
    assert len((recs[0],) + ft[1:]) == len(recs)  # as code that replaces one record does
    for bad in (len(recs), -len(recs) - 1):
        with pytest.raises(IndexError):
            ft[bad]
    with pytest.raises(TypeError):
        ft["0"]
    assert repr(ft) == f"FrameTargets({len(recs)} frames, {sum(t.ok for t in recs)} accepted)"


def test_the_nan_defaults_and_the_types_come_back():
    ft = FrameTargets(_records())
    level, edge = ft[1].blob.quality, ft[0].blob.quality
    assert level.area_method == "level" and math.isnan(level.edge_blur_px) and math.isnan(level.area_std_px2)
    assert edge.area_method == "edge" and edge.edge_blur_px == 0.8
    assert type(edge.touches_border) is bool and type(edge.saturated) is bool and type(edge.n_candidates) is int
    assert math.copysign(1.0, ft[0].blob.ellipse.angle_rad) == -1.0  # -0.0 stays -0.0
    assert ft[2].blob is None and ft[2].reason == "no_target" and "frames[12]" in ft[2].message
    assert type(ft[0].frame) is int and type(ft[0].point) is int


def test_column_accessors_of_the_accepted_rows():
    recs = _records()
    ft = FrameTargets(recs)
    acc = [t for t in recs if t.ok]
    np.testing.assert_array_equal(ft.frames_ok, [t.frame for t in acc])
    assert ft.frames_ok.dtype == np.int64 and ft.frame.dtype == np.int64 and ft.ok.dtype == bool
    np.testing.assert_array_equal(ft.ok, [t.ok for t in recs])
    np.testing.assert_array_equal(ft.column("ellipse.semi_axes"), [t.blob.ellipse.semi_axes for t in acc])
    np.testing.assert_array_equal(ft.column("quality.noise_std"), [t.blob.quality.noise_std for t in acc])
    n_cand = ft.column("quality.n_candidates")
    assert n_cand.dtype == np.int64 and n_cand.tolist() == [t.blob.quality.n_candidates for t in acc]
    assert ft.column("quality.saturated").tolist() == [t.blob.quality.saturated for t in acc]
    assert ft.column("quality.area_method") == tuple(t.blob.quality.area_method for t in acc)
    with pytest.raises(KeyError):
        ft.column("quality.no_such_field")


# ------------------------------------------------------------------ Blobs


@pytest.mark.parametrize("which", ["mixed", "empty", "refused only", "accepted only"])
def test_blobs_properties_as_from_a_tuple_of_records(which):
    recs = _records()
    recs = {"mixed": recs, "empty": [], "refused only": [t for t in recs if not t.ok],
            "accepted only": [t for t in recs if t.ok]}[which]
    for targets in (tuple(recs), iter(recs), FrameTargets(recs)):
        blobs = Blobs(targets, DEFAULT_BLOB_PARAMS)
        assert isinstance(blobs.targets, FrameTargets) and len(blobs.targets) == len(recs)
        _assert_blobs_match(blobs, recs)
    ft = FrameTargets(recs)
    assert Blobs(ft).targets is ft


def test_blobs_pickle_round_trip():
    recs = _records()
    blobs = Blobs(recs, DEFAULT_BLOB_PARAMS)
    back = pickle.loads(pickle.dumps(blobs))
    assert back.params == blobs.params and isinstance(back.targets, FrameTargets)
    for r, g in zip(recs, back.targets, strict=True):
        assert_same(r, g, "unpickled")
    _assert_blobs_match(back, recs)
    for name in ("frame", "point", "ok"):  # the columns handed out stay read-only
        with pytest.raises(ValueError, match="read-only"):
            getattr(back.targets, name)[0] = 1


# ------------------------------------------------------------------ every field has a column


def test_every_field_of_the_blob_records_has_a_column():
    blob = _blob(3, edge=True)
    paths = _leaf_paths(blob)
    assert len(paths) == len(set(paths)) == len(dataclasses.fields(BlobQuality)) + len(dataclasses.fields(BlobEllipse)) + 2
    assert [p for p, _ in BLOB_LAYOUT] == paths
    assert all(k is not None for _, k in BLOB_LAYOUT), [p for p, k in BLOB_LAYOUT if k is None]
    assert_same(blob, FrameTargets([FrameTarget(0, "planned", 0, "a.png", blob=blob)])[0].blob, "blob")


def test_a_field_no_column_can_hold_is_found():
    @dataclasses.dataclass(frozen=True)
    class Extended:
        quality: BlobQuality
        note: object = None
        late: float = dataclasses.field(init=False, default=0.0)

    layout = dict(_blob_layout(Extended))
    assert layout["note"] is None and layout["late"] is None and layout["quality.contrast"] == "float"


@pytest.mark.parametrize("change", [
    ("quality", "contrast", "high"), ("quality", "contrast", None), ("quality", "n_candidates", 2.5),
    ("quality", "n_candidates", True), ("quality", "touches_border", 1), ("quality", "area_method", 3),
    ("blob", "area_px2", np.array([1.0, 2.0])), ("blob", "centroid_uv", np.zeros(3)),
    ("blob", "centroid_uv", (1.0, 2.0)), ("ellipse", "angle_rad", "0"),
    ("quality", "n_candidates", 2 ** 60),
])
def test_packing_refuses_a_value_no_column_holds(change):
    record, name, value = change
    blob = _blob(1, edge=True)
    q, e = blob.quality, blob.ellipse
    if record == "quality":
        object.__setattr__(q := dataclasses.replace(q), name, value)
        blob = dataclasses.replace(blob, quality=q)
    elif record == "ellipse":
        object.__setattr__(e := dataclasses.replace(e), name, value)
        blob = dataclasses.replace(blob, ellipse=e)
    else:
        object.__setattr__(blob := dataclasses.replace(blob), name, value)
    with pytest.raises(TypeError, match=name):
        FrameTargets([FrameTarget(0, "planned", 0, "a.png", blob=blob)])


def test_packing_refuses_other_records():
    blob = _blob(1, edge=True)

    @dataclasses.dataclass(frozen=True)
    class MoreQuality(BlobQuality):
        note: str = ""

    q = MoreQuality(**{f.name: getattr(blob.quality, f.name) for f in dataclasses.fields(BlobQuality)}, note="x")
    with pytest.raises(TypeError, match="BlobQuality"):
        FrameTargets([FrameTarget(0, "planned", 0, "a.png", blob=dataclasses.replace(blob, quality=q))])
    with pytest.raises(TypeError, match="FrameTarget"):
        FrameTargets([("not", "a", "record")])
    with pytest.raises(TypeError, match="frame"):
        FrameTargets([FrameTarget(1.0, "planned", 0, "a.png")])


# ------------------------------------------------------------------ a real extraction


@pytest.fixture(scope="module")
def small_ds():
    """A few demo frames of both sessions, one pointing at a missing file (refused: ``"image"``)."""
    ds = load_dataset(DEMO, check_images=False, on_bad_frame="drop")
    frames = ds.frames[:N_EACH_END] + ds.frames[-N_EACH_END:]
    frames = frames[:1] + (dataclasses.replace(frames[1], image="planned/no_such_image.png"),) + frames[2:]
    return dataclasses.replace(ds, frames=frames)


@pytest.fixture(scope="module")
def one_by_one(small_ds):
    """The blob of each frame measured alone (None where the file is missing)."""
    return [extract_blob(read_image(small_ds, f), params=DEFAULT_BLOB_PARAMS) if "no_such" not in f.image else None
            for f in small_ds.frames]


@pytest.mark.parametrize("workers", [1, 2])
def test_real_extraction_matches_the_blobs_measured_one_by_one(small_ds, one_by_one, workers):
    calls = []
    out = extract_targets(small_ds, workers=workers, progress=lambda done, total: calls.append((done, total)))
    n = len(small_ds.frames)
    assert isinstance(out.targets, FrameTargets) and len(out.targets) == n
    assert calls == [(k, n) for k in range(1, n + 1)]
    for f, t, blob in zip(small_ds.frames, out.targets, one_by_one, strict=True):
        assert (t.frame, t.session, t.point, t.image) == (f.index, f.session, f.point, f.image)
        if blob is None:
            assert t.blob is None and t.reason == "image" and "no_such_image" in t.message
        else:
            assert t.reason is None and t.message is None
            assert_same(blob, t.blob, f"frames[{f.index}].blob")
    assert len(out.accepted) == n - 1 and [t.frame for t in out.rejected] == [small_ds.frames[1].index]
    np.testing.assert_array_equal(out.centroid_uv, [b.centroid_uv for b in one_by_one if b is not None])


# ------------------------------------------------------------------ memory


def _bytes_a_frame(make) -> float:
    """Bytes a frame that what ``make()`` returns holds (the free lists emptied: what they keep is not held)."""
    gc.collect()
    tracemalloc.start()
    try:
        kept = make()
        gc.collect()
        held, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    del kept
    return held / N_MEMORY_FRAMES


def test_the_columns_take_a_fraction_of_the_objects_memory(small_ds, one_by_one):
    real = FrameTarget(frame=0, session="planned", point=0, image="planned/frame_0000.png", blob=one_by_one[0])
    wire = pickle.dumps(real)  # each copy its own objects, as a worker's record arrives

    def copies():
        for i in range(N_MEMORY_FRAMES):
            t = pickle.loads(wire)
            yield dataclasses.replace(t, frame=i, point=i // 2, image=f"planned/frame_{i:06d}.png")

    objects = _bytes_a_frame(lambda: tuple(copies()))
    columns = _bytes_a_frame(lambda: FrameTargets(copies()))
    print(f"bytes a frame: objects {objects:.0f}, columns {columns:.0f}")
    assert columns <= MAX_BYTES_A_FRAME, columns
    assert objects > MIN_OBJECTS_OVER_COLUMNS * columns, (objects, columns)
