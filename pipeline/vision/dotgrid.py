"""Grids of printed dots: detection in grid order, the PnP reference, and depth from area.

The target is a plane of ``rows x cols`` dark dots on white at a known spacing,
one of them larger than the others to mark the origin (ROS-Industrial's
"modified circle grid").  Each dot is a disc; its image is an ellipse whose
centre and area :mod:`pipeline.vision.blobs` measures with the same code as the
sphere target (``BlobParams(polarity='dark')``: the edge-based silhouette fit,
each dot in its own window, its neighbours left out).

Grid order and target frame
---------------------------
Dot ``(r, c)``, ``0 <= r < rows``, ``0 <= c < cols``, lies at
``p_target = (c s, r s, 0)`` mm (``s`` the spacing) and has index
``k = r cols + c``: the large dot is index 0, at the origin.  ``x`` runs along
the grid edge of ``cols`` dots that leaves the origin, ``y`` along the edge of
``rows`` dots.  For a square grid both edges qualify, and ``x`` is the one that
makes ``z = x cross y`` point towards the camera (seen on the screen, u right
and v down, the turn from ``x`` to ``y`` is anticlockwise).

Finding the grid (:func:`find_dot_grid`)
----------------------------------------
1. **Candidates.**  :func:`pipeline.vision.blobs.detect_blobs` (dark polarity):
   every component darker than the opened background, kept when compact
   (it fills at least ``_MIN_FILL`` of its bounding box, and that box is at
   most ``_MAX_ASPECT`` times as long as it is wide).  Clutter (carpet, cables,
   printed text) is most of the candidates; it is the grid's regularity that
   picks the dots.
2. **Seed.**  A candidate with two pairs of opposite neighbours (``p_j + p_l ~
   2 p_i``, to ``_SEED_SYMMETRY`` of their distance) in two directions at least
   30 deg apart, of similar size: the shortest such pairs, which on a lattice
   are its two axes.  Seeds are tried best first.
3. **Growth.**  From the seed's cross the grid grows node by node: each
   unassigned neighbour of an assigned node is predicted by an affine map
   fitted to the assigned nodes within 3 grid steps (so perspective and lens
   distortion bend the prediction along), and takes the nearest unused
   candidate within ``_MATCH_TOL`` of the local spacing whose area, divided
   by the local scale of the map (its determinant), is within a factor
   ``_AREA_SPREAD`` of the grid's median (``_BIG_AREA`` for the large dot).
4. **Window.**  The ``rows x cols`` (or ``cols x rows``) window of assigned
   nodes, fully populated, with the large dot (scaled area at least
   ``_BIG_MIN`` times the median) at a corner; nodes outside it (a printed
   letter that happened to sit on the lattice) are dropped.  The window fixes
   the grid order (above).
5. **Measurement.**  Each dot by :func:`pipeline.vision.blobs.measure_blob`;
   a dot whose measurement is rejected keeps its place (``rejected`` says
   why, and its figures are NaN where none was made).

Anything else is a :class:`GridNotFound` that names the image and says what
was found.

Reference and depth from area
-----------------------------
:func:`grid_pose`: ``cv2.solvePnP`` (IPPE, for a plane) refined by
``cv2.solvePnPRefineLM``, with the reprojection residual of every dot.
:func:`calibrate_intrinsics`: ``cv2.calibrateCamera`` over many images from a
nominal ``K``, with a chosen distortion model.  :func:`area_law_depth_mm`
(the paper's eq 17, written with the dot radius: a disc facing the camera
at depth ``z`` has area ``pi fx fy r^2 / z^2``) and :func:`disc_model_depth_mm`
(the tilted disc: :func:`cameras.silhouette.disc_from_ellipse_tilted`) give the
depth from a dot's area; :func:`calibrate_radius` fits the radius either model
needs on a set of dots whose depth is known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from cameras.pinhole import check_K
from cameras.silhouette import disc_ellipse, disc_from_ellipse_tilted
from pipeline.vision.blobs import Blob, BlobParams, BlobRejected, detect_blobs, measure_blob

__all__ = [
    "DOT_PARAMS",
    "GridSpec",
    "DotGrid",
    "GridNotFound",
    "GridPose",
    "Intrinsics",
    "DIST_MODELS",
    "find_dot_grid",
    "grid_pose",
    "calibrate_intrinsics",
    "area_law_depth_mm",
    "disc_model_depth_mm",
    "disc_model_area_px2",
    "calibrate_radius",
]

#: Blob tuning for printed dots: dark on light; a flat edge (no shading terms in the
#: limb fit); a dot whose black ink clips a colour channel is measured (and flagged),
#: not rejected.
DOT_PARAMS = BlobParams(polarity="dark", limb_model="flat", reject_saturated=False)

_MIN_AREA_PX = 4  # a candidate dot covers at least this many pixels above the threshold
_MIN_FILL = 0.4  # ... and this share of its bounding box
_MAX_ASPECT = 3.0  # ... whose sides differ at most this much (a 70 deg tilt: 2.9)
_SEED_K = 8  # neighbours looked at for a seed
_SEED_SYMMETRY = 0.15  # |p_j + p_l - 2 p_i| over the pair's length
_SEED_SIZE = 2.5  # the seed and its four neighbours: areas within this factor
_SEED_TRIES = 12  # seeds tried before giving up
_MATCH_TOL = 0.3  # a node takes a candidate within this share of the local spacing
_AREA_SPREAD = 2.5  # ... of scaled area within this factor of the grid's median
_BIG_AREA = (1.8, 12.0)  # the large dot: its scaled area over the median
_BIG_MIN = 1.8  # the origin dot is at least this much larger than the median
_LOCAL_STEPS = 3  # the affine prediction uses assigned nodes this close (grid steps)
_MIN_DOT_AREA_PX2 = 3.0  # least measured dot area


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class GridSpec:
    """A dot grid: ``rows x cols`` dots, ``spacing_mm`` between centres.

    Attributes
    ----------
    rows, cols : int
    spacing_mm : float
        Distance between neighbouring dot centres, mm.
    """

    rows: int
    cols: int
    spacing_mm: float

    def __post_init__(self) -> None:
        if not (int(self.rows) == self.rows and int(self.cols) == self.cols and self.rows >= 2 and self.cols >= 2):
            raise ValueError(f"a dot grid needs at least 2 x 2 dots, got rows={self.rows}, cols={self.cols}")
        if not (math.isfinite(self.spacing_mm) and self.spacing_mm > 0):
            raise ValueError(f"the grid spacing must be a positive length (mm), got {self.spacing_mm}")

    @property
    def n(self) -> int:
        """Number of dots."""
        return int(self.rows * self.cols)

    def points_target(self) -> np.ndarray:
        """Dot centres in the target frame, grid order.

        Returns
        -------
        p_target : (rows * cols, 3) float, mm
            ``(c s, r s, 0)`` for index ``r cols + c``.
        """
        r, c = np.divmod(np.arange(self.n), self.cols)
        return np.column_stack([c * self.spacing_mm, r * self.spacing_mm, np.zeros(self.n)]).astype(np.float64)


class GridNotFound(ValueError):
    """The dot grid is not in an image (the message names the image and what was seen)."""


@dataclass(frozen=True, eq=False)
class DotGrid:
    """The dots of one image, in grid order (index ``r cols + c``, the large dot first).

    Attributes
    ----------
    name : str
        The image's name (for messages and tables).
    grid : GridSpec
    image_size : tuple of int
        ``(width, height)``, px.
    centroid_uv : (N, 2) float, px
        Each dot's silhouette centre (the edge ellipse's centre; the detection
        component's centroid where no measurement was made).
    area_px2 : (N,) float, px^2
        Silhouette area (NaN where no measurement was made).
    semi_axes : (N, 2) float, px
        ``(major, minor)`` of the silhouette ellipse.
    angle_rad : (N,) float
        Direction of the major axis from +u towards +v.
    contrast, noise_std, edge_blur_px, area_std_px2, circularity, saturated_fraction : (N,) float
        From each dot's :class:`pipeline.vision.blobs.BlobQuality` (the edge
        quality: plateau over noise, the fitted PSF sigma, the formal area std).
    background : (N,) float
        Local paper level at the dot, grey levels of the inverted image (0 is
        white: a clipped paper reads 0).
    rejected : tuple of str
        Per dot, '' when measured and accepted, else the rejection reason of its
        measurement (its figures are kept where one was made).
    blobs : tuple
        The :class:`pipeline.vision.blobs.Blob` of each dot (None where none).
    """

    name: str
    grid: GridSpec
    image_size: tuple
    centroid_uv: np.ndarray
    area_px2: np.ndarray
    semi_axes: np.ndarray
    angle_rad: np.ndarray
    contrast: np.ndarray
    noise_std: np.ndarray
    edge_blur_px: np.ndarray
    area_std_px2: np.ndarray
    circularity: np.ndarray
    saturated_fraction: np.ndarray
    background: np.ndarray
    rejected: tuple
    blobs: tuple

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: the dots measured and accepted."""
        return np.array([r == "" for r in self.rejected]) & np.isfinite(self.area_px2)

    def points_target(self) -> np.ndarray:
        """(N, 3) float, mm: the dots' centres in the target frame (:meth:`GridSpec.points_target`)."""
        return self.grid.points_target()


# --------------------------------------------------------------------------- grid order
def _seeds(uv: np.ndarray, area: np.ndarray) -> list[tuple]:
    """Candidates with a cross of four neighbours, best first: (score, i, j, l, k, m) with
    j, l opposite along one axis and k, m along the other."""
    n = len(uv)
    if n < 5:
        return []
    from scipy.spatial import cKDTree  # here: scipy.spatial is slow to import, and only the dot grid needs it

    tree = cKDTree(uv)
    dist, nb = tree.query(uv, k=min(_SEED_K + 1, n))
    out = []
    for i in range(n):
        js, ds = nb[i, 1:], dist[i, 1:]
        nn = ds[0]
        pairs = []
        for a in range(len(js)):
            va = uv[js[a]] - uv[i]
            la = ds[a]
            if la > 1.8 * nn:
                break
            for b in range(a + 1, len(js)):
                lb = ds[b]
                if lb > 1.8 * nn:
                    break
                vb = uv[js[b]] - uv[i]
                res = float(np.hypot(*(va + vb))) / max(la, lb)
                sizes = area[[i, js[a], js[b]]]
                if res < _SEED_SYMMETRY and la / lb > 0.6 and sizes.max() < _SEED_SIZE * sizes.min():
                    pairs.append((la + lb, res, int(js[a]), int(js[b]), va))
        pairs.sort(key=lambda t: t[0])  # the shortest pairs: on a lattice, its two axes
        best = None
        for p in range(len(pairs)):
            for q in range(p + 1, len(pairs)):
                v1, v2 = pairs[p][4], pairs[q][4]
                sin = abs(v1[0] * v2[1] - v1[1] * v2[0]) / (np.hypot(*v1) * np.hypot(*v2))
                if sin > 0.5:
                    sizes = area[[i, pairs[p][2], pairs[p][3], pairs[q][2], pairs[q][3]]]
                    if sizes.max() < _SEED_SIZE * sizes.min():
                        best = (pairs[p][1] + pairs[q][1], i, pairs[p][2], pairs[p][3], pairs[q][2], pairs[q][3])
                    break
            if best is not None:
                break
        if best is not None:
            out.append(best)
    out.sort(key=lambda t: t[0])
    return out


def _local_affine(keys: np.ndarray, uv_nodes: np.ndarray, node: np.ndarray):
    """Affine map grid (r, c) -> (u, v) from the assigned nodes within _LOCAL_STEPS of ``node``:
    (3, 2) matrix M with uv = [r, c, 1] @ M, or None where they do not span the plane."""
    dist = np.max(np.abs(keys - node), axis=1)
    near = np.flatnonzero(dist <= _LOCAL_STEPS)
    if near.size < 3:
        return None
    near = near[np.argsort(dist[near], kind="stable")[:16]]
    A = np.column_stack([keys[near], np.ones(near.size)]).astype(np.float64)
    if np.linalg.matrix_rank(A) < 3:
        return None
    return np.linalg.lstsq(A, uv_nodes[near], rcond=None)[0]


def _grow(uv: np.ndarray, area: np.ndarray, seed: tuple) -> dict:
    """Assign candidates to grid nodes from a seed cross (see the module notes, step 3)."""
    _, i, j, l, k, m = seed
    assigned = {(0, 0): i, (0, 1): j, (0, -1): l, (1, 0): k, (-1, 0): m}
    scaled = {}  # node -> area over the local affine scale
    from scipy.spatial import cKDTree

    tree = cKDTree(uv)
    used = set(assigned.values())
    misses: dict = {}
    while True:
        keys = np.array(list(assigned), dtype=np.int64)
        pts = uv[[assigned[tuple(x)] for x in keys]]
        front = sorted({(r + dr, c + dc) for (r, c) in assigned for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                        if (r + dr, c + dc) not in assigned and misses.get((r + dr, c + dc), 0) < 2})
        if not front:
            break
        grown = 0
        for node in front:
            M = _local_affine(keys, pts, np.array(node))
            if M is None:
                misses[node] = misses.get(node, 0) + 1
                continue
            p = np.array([node[0], node[1], 1.0]) @ M
            spacing = min(np.hypot(*M[0]), np.hypot(*M[1]))
            det = abs(M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0])
            near = [q for q in tree.query_ball_point(p, _MATCH_TOL * spacing) if q not in used]
            q = min(near, key=lambda q: np.hypot(*(uv[q] - p))) if near else None
            if q is not None and det > 0:
                ref = np.median(list(scaled.values())) if len(scaled) >= 3 else None
                s = area[q] / det
                big_seen = ref is not None and any(v > _BIG_AREA[0] * ref for v in scaled.values())
                fits = ref is None or 1.0 / _AREA_SPREAD < s / ref < _AREA_SPREAD or (
                    not big_seen and _BIG_AREA[0] < s / ref < _BIG_AREA[1])
                if fits:
                    assigned[node] = q
                    used.add(q)
                    scaled[node] = s
                    grown += 1
                    keys = np.array(list(assigned), dtype=np.int64)
                    pts = uv[[assigned[tuple(x)] for x in keys]]
                    continue
            misses[node] = misses.get(node, 0) + 1
        if grown == 0:
            break
    return assigned


def _window(assigned: dict, uv: np.ndarray, area: np.ndarray, grid: GridSpec):
    """The grid order (candidate indices, index r cols + c) from the assigned nodes, or a
    reason why there is none."""
    keys = np.array(list(assigned), dtype=np.int64)
    # scaled areas: area over the local affine scale at each node
    pts = uv[[assigned[tuple(x)] for x in keys]]
    scaled = np.empty(len(keys))
    for n, node in enumerate(keys):
        M = _local_affine(keys, pts, node)
        det = abs(M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) if M is not None else math.nan
        scaled[n] = area[assigned[tuple(node)]] / det if det > 0 else math.nan
    med = float(np.nanmedian(scaled))
    big = int(np.nanargmax(scaled))
    if not scaled[big] >= _BIG_MIN * med:
        return None, (f"no large origin dot among the {len(keys)} grid dots found (largest {scaled[big] / med:.2f} "
                      f"times the median area, need {_BIG_MIN:g})")
    o = keys[big]
    found = {tuple(x) for x in keys}
    orders = []
    for sr in (1, -1):
        for sc in (1, -1):
            for transpose in (False, True):
                # candidate axes in node space: x along d_x, y along d_y
                d_x = np.array([0, sc]) if not transpose else np.array([sr, 0])
                d_y = np.array([sr, 0]) if not transpose else np.array([0, sc])
                nodes = [tuple(o + c * d_x + r * d_y) for r in range(grid.rows) for c in range(grid.cols)]
                if all(n in found for n in nodes):
                    orders.append((d_x, d_y, [assigned[n] for n in nodes]))
    if not orders:
        return None, (f"{len(keys)} grid dots found, but no complete {grid.rows} x {grid.cols} grid with the large "
                      f"dot at a corner")
    # x is the edge of cols dots; of the orders left (both, for a square grid) the one whose z points at
    # the camera: seen on the screen, x turns anticlockwise into y (cross product < 0, v pointing down)
    def cross(idx):
        vx, vy = uv[idx[1]] - uv[idx[0]], uv[idx[grid.cols]] - uv[idx[0]]
        return float(vx[0] * vy[1] - vx[1] * vy[0])

    towards = [o for o in orders if cross(o[2]) < 0] or orders
    if len(towards) > 1:
        return None, (f"{len(keys)} grid dots found: the large dot is a corner of more than one complete "
                      f"{grid.rows} x {grid.cols} grid")
    return np.array(towards[0][2], dtype=np.int64), None


def _order(uv: np.ndarray, area: np.ndarray, grid: GridSpec):
    """Candidate indices in grid order, or (None, the best reason)."""
    seeds = _seeds(uv, area)
    if not seeds:
        return None, f"no candidate with four grid neighbours among {len(uv)} dot-like blobs"
    reason, best_n = None, -1
    for seed in seeds[:_SEED_TRIES]:
        assigned = _grow(uv, area, seed)
        if len(assigned) < grid.n:
            if len(assigned) > best_n:
                best_n = len(assigned)
                reason = f"only {len(assigned)} of the {grid.n} dots of a {grid.rows} x {grid.cols} grid found"
            continue
        idx, why = _window(assigned, uv, area, grid)
        if idx is not None:
            return idx, None
        if len(assigned) > best_n:
            best_n, reason = len(assigned), why
    return None, reason


def find_dot_grid(image: np.ndarray, grid: GridSpec, *, name: str = "image",
                  params: BlobParams = DOT_PARAMS) -> DotGrid:
    """Find every dot of a dot grid in an image and measure it, in grid order.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3|4)
        As for :func:`pipeline.vision.blobs.extract_blob` (RGB order by default).
    grid : GridSpec
    name : str
        The image's name, for the messages.
    params : BlobParams
        Blob tuning (default :data:`DOT_PARAMS`: dark dots).

    Returns
    -------
    DotGrid

    Raises
    ------
    GridNotFound
        The grid is not in the image (or not all of it): the message names the
        image and says what was found.
    """
    a = np.asarray(image)
    try:
        det = detect_blobs(a, params=params)
    except BlobRejected as exc:
        raise GridNotFound(f"{name}: no {grid.rows} x {grid.cols} dot grid found ({exc})") from None
    idx, reason = _grid_candidates(det, grid)
    if idx is None:
        raise GridNotFound(f"{name}: no {grid.rows} x {grid.cols} dot grid found: {reason}")
    size = int(det.bbox[idx, 2:].max())
    if size > 0.6 * params.background_scale_px:  # a target nearly as large as the opening: again, larger
        det = detect_blobs(a, background_scale_px=2.5 * size, params=params)
        idx, reason = _grid_candidates(det, grid)
        if idx is None:
            raise GridNotFound(f"{name}: no {grid.rows} x {grid.cols} dot grid found: {reason}")
    return _measure(det, idx, grid, name, (a.shape[1], a.shape[0]))


def _grid_candidates(det, grid: GridSpec):
    bw, bh = det.bbox[:, 2], det.bbox[:, 3]
    plausible = np.flatnonzero((det.area_px >= _MIN_AREA_PX) & (det.area_px >= _MIN_FILL * bw * bh)
                               & (np.maximum(bw, bh) <= _MAX_ASPECT * np.minimum(bw, bh)))
    if plausible.size < grid.n:
        return None, f"only {plausible.size} dot-like blobs among {len(det)} dark components"
    sel, reason = _order(det.centroid_uv[plausible], det.area_px[plausible].astype(np.float64), grid)
    return (plausible[sel] if sel is not None else None), reason


def _measure(det, idx: np.ndarray, grid: GridSpec, name: str, size: tuple) -> DotGrid:
    n = grid.n
    cols = {k: np.full(n, np.nan) for k in ("area", "contrast", "noise", "blur", "astd", "circ", "sat", "bg")}
    uv = np.array(det.centroid_uv[idx], dtype=np.float64)
    axes = np.full((n, 2), np.nan)
    ang = np.full(n, np.nan)
    rejected, blobs = [], []
    for k, ci in enumerate(idx):
        blob: Blob | None
        try:
            blob, why = measure_blob(det, int(ci), min_area_px2=_MIN_DOT_AREA_PX2), ""
        except BlobRejected as exc:
            blob, why = exc.blob, exc.reason
        rejected.append(why)
        blobs.append(blob)
        if blob is None:
            continue
        q = blob.quality
        uv[k] = blob.centroid_uv
        axes[k] = blob.ellipse.semi_axes
        ang[k] = blob.ellipse.angle_rad
        for key, v in (("area", blob.area_px2), ("contrast", q.contrast), ("noise", q.noise_std),
                       ("blur", q.edge_blur_px), ("astd", q.area_std_px2), ("circ", q.circularity),
                       ("sat", q.saturated_fraction), ("bg", q.background)):
            cols[key][k] = v
    out = {k: _ro(v) for k, v in cols.items()}
    return DotGrid(name=name, grid=grid, image_size=tuple(int(s) for s in size), centroid_uv=_ro(uv),
                   area_px2=out["area"], semi_axes=_ro(axes), angle_rad=_ro(ang), contrast=out["contrast"],
                   noise_std=out["noise"], edge_blur_px=out["blur"], area_std_px2=out["astd"],
                   circularity=out["circ"], saturated_fraction=out["sat"], background=out["bg"],
                   rejected=tuple(rejected), blobs=tuple(blobs))


def _ro(x) -> np.ndarray:
    x = np.array(x, dtype=np.float64)
    x.setflags(write=False)
    return x


# --------------------------------------------------------------------------- the PnP reference
@dataclass(frozen=True, eq=False)
class GridPose:
    """The target's pose in one image from its dots (PnP).

    Attributes
    ----------
    T_camera_target : (4, 4) float
        Pose of the target frame in the camera frame, mm.
    p_camera : (N, 3) float, mm
        The dot centres in the camera frame; ``p_camera[:, 2]`` is the
        reference depth of every dot.
    normal_camera : (3,) float
        The target's z axis in the camera frame (the dots' normal).
    residual_uv : (N, 2) float, px
        Measured minus projected centre (NaN for dots left out).
    rms_px : float
        Root mean square of the residual's length over the dots used.
    used : (N,) bool
        The dots the pose was fitted to.
    """

    T_camera_target: np.ndarray
    p_camera: np.ndarray
    normal_camera: np.ndarray
    residual_uv: np.ndarray
    rms_px: float
    used: np.ndarray


def _pose_record(rvec, tvec, p_target, uv, K, dist, used) -> GridPose:
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(tvec)
    p_camera = p_target @ R.T + T[:3, 3]
    proj, _ = cv2.projectPoints(p_target, rvec, tvec, K, dist)
    res = np.full_like(uv, np.nan)
    res[used] = (uv - proj[:, 0, :])[used]
    rms = float(np.sqrt(np.mean(np.sum(res[used] ** 2, axis=1))))
    return GridPose(T_camera_target=T, p_camera=p_camera, normal_camera=R[:, 2].copy(), residual_uv=res,
                    rms_px=rms, used=used.copy())


def _dist(dist) -> np.ndarray:
    return np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()


def grid_pose(p_target: np.ndarray, uv: np.ndarray, K: np.ndarray, dist=None, used=None) -> GridPose:
    """The pose of a planar dot grid from its dots' image centres.

    ``cv2.solvePnP`` with ``SOLVEPNP_IPPE`` (exact for a plane), then
    ``cv2.solvePnPRefineLM`` (the reprojection error's least squares).

    Parameters
    ----------
    p_target : (N, 3) float, mm, target frame (z = 0)
    uv : (N, 2) float, px
    K : (3, 3) float, px
    dist : sequence of float, optional
        OpenCV distortion coefficients; default none.
    used : (N,) bool, optional
        The dots to fit (default: those with a finite centre).

    Returns
    -------
    GridPose

    Raises
    ------
    ValueError
        Fewer than 4 usable dots, or a pose that puts the target behind the camera.
    """
    K = check_K(K)
    p_target = np.asarray(p_target, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    used = np.isfinite(uv).all(axis=1) if used is None else (np.asarray(used, bool) & np.isfinite(uv).all(axis=1))
    if used.sum() < 4:
        raise ValueError(f"a grid pose needs at least 4 dots, got {int(used.sum())}")
    d = _dist(dist)
    obj, img = p_target[used], uv[used]
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("cv2.solvePnP found no pose for the grid")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, d, rvec, tvec)
    pose = _pose_record(rvec, tvec, p_target, uv, K, d, used)
    if not np.all(pose.p_camera[:, 2] > 0):
        raise ValueError("the grid pose puts dots behind the camera")
    return pose


#: Distortion models of :func:`calibrate_intrinsics`: the OpenCV coefficients each fits.
DIST_MODELS = {
    "none": (),
    "k1": ("k1",),
    "k1k2": ("k1", "k2"),
    "k1k2p1p2": ("k1", "k2", "p1", "p2"),
    "k1k2k3p1p2": ("k1", "k2", "p1", "p2", "k3"),
}


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """A camera calibrated on dot grids (:func:`calibrate_intrinsics`).

    Attributes
    ----------
    K : (3, 3) float, px
    dist : (5,) float
        OpenCV ``[k1, k2, p1, p2, k3]``.
    model : str
        Key of :data:`DIST_MODELS`.
    fit_focal, fit_centre : bool
        Whether ``fx, fy`` and ``cx, cy`` were fitted (else held at the guess).
    rms_px : float
        Reprojection RMS over all dots of all images.
    poses : tuple of GridPose
        Each image's pose and residuals under this camera.
    """

    K: np.ndarray
    dist: np.ndarray
    model: str
    fit_focal: bool
    fit_centre: bool
    rms_px: float
    poses: tuple


def calibrate_intrinsics(p_target: Sequence[np.ndarray], uv: Sequence[np.ndarray], image_size, K_guess,
                         *, model: str = "k1k2", fit_focal: bool = True, fit_centre: bool = True,
                         used=None) -> Intrinsics:
    """Camera matrix and distortion from dot grids seen in many images (``cv2.calibrateCamera``).

    Parameters
    ----------
    p_target : sequence of (N_i, 3) float, mm
    uv : sequence of (N_i, 2) float, px
    image_size : (2,) int
        ``(width, height)``, px.
    K_guess : (3, 3) float, px
        The nominal camera matrix, the start (``CALIB_USE_INTRINSIC_GUESS``).
    model : str
        Which distortion coefficients are fitted (:data:`DIST_MODELS`); the
        others are held at zero.
    fit_focal, fit_centre : bool
        Fit ``fx, fy`` (``cx, cy``); else hold them at ``K_guess``.
    used : sequence of (N_i,) bool, optional
        Dots to use per image (default: finite centres).

    Returns
    -------
    Intrinsics
    """
    if model not in DIST_MODELS:
        raise ValueError(f"model must be one of {sorted(DIST_MODELS)}, got {model!r}")
    K0 = check_K(K_guess).astype(np.float64)
    if used is None:
        used = [np.isfinite(np.asarray(x)).all(axis=1) for x in uv]
    obj = [np.asarray(p, np.float32)[u] for p, u in zip(p_target, used)]
    img = [np.asarray(x, np.float32)[u] for x, u in zip(uv, used)]
    terms = DIST_MODELS[model]
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    for name, flag in (("k1", cv2.CALIB_FIX_K1), ("k2", cv2.CALIB_FIX_K2), ("k3", cv2.CALIB_FIX_K3)):
        if name not in terms:
            flags |= flag
    if "p1" not in terms:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if not fit_focal:
        flags |= cv2.CALIB_FIX_FOCAL_LENGTH
    if not fit_centre:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(int(s) for s in image_size), K0.copy(),
                                                     np.zeros(5), flags=flags, criteria=crit)
    dist = np.ravel(dist)[:5].astype(np.float64)
    poses = tuple(_pose_record(r, t, np.asarray(p, np.float64), np.asarray(x, np.float64), K, dist, np.asarray(u))
                  for r, t, p, x, u in zip(rvecs, tvecs, p_target, uv, used))
    return Intrinsics(K=np.asarray(K, np.float64), dist=dist, model=model, fit_focal=bool(fit_focal),
                      fit_centre=bool(fit_centre), rms_px=float(rms), poses=poses)


# --------------------------------------------------------------------------- depth from area
def _ff(K) -> float:
    K = check_K(K)
    return float(K[0, 0] * K[1, 1])


def area_law_depth_mm(area_px2, radius_mm: float, K) -> np.ndarray:
    """Depth from area by the paper's eq 17 for a disc of known radius.

    ``z = r sqrt(pi fx fy / A)``: eq 17's ``z0 sqrt(A0 / A)`` with the facing
    disc's ``A0 = pi fx fy r^2 / z0^2`` (any ``z0``).

    Parameters
    ----------
    area_px2 : (N,) float, px^2
    radius_mm : float
    K : (3, 3) float, px

    Returns
    -------
    z : (N,) float, mm
    """
    a = np.asarray(area_px2, dtype=np.float64)
    return radius_mm * np.sqrt(math.pi * _ff(K) / a)


def disc_model_area_px2(K, p_camera: np.ndarray, normal_camera, radius_mm: float) -> np.ndarray:
    """Image area of discs at known positions and normals (the tilted-disc silhouette).

    Parameters
    ----------
    K : (3, 3) float, px
    p_camera : (N, 3) float, mm, camera frame
    normal_camera : (3,) or (N, 3) float
    radius_mm : float

    Returns
    -------
    area : (N,) float, px^2
    """
    return disc_ellipse(K, p_camera, radius_mm, normal_camera).area


def disc_model_depth_mm(centroid_uv: np.ndarray, area_px2, radius_mm: float, K, normal_camera) -> np.ndarray:
    """Depth from area for discs of known radius and normal (a tilted disc images to an ellipse).

    Parameters
    ----------
    centroid_uv : (N, 2) float, px
        The ellipses' centres.
    area_px2 : (N,) float, px^2
    radius_mm : float
    K : (3, 3) float, px
    normal_camera : (3,) or (N, 3) float
        The discs' normal in the camera frame (e.g. :attr:`GridPose.normal_camera`).

    Returns
    -------
    z : (N,) float, mm
        Depth of each disc's centre (:func:`cameras.silhouette.disc_from_ellipse_tilted`).
    """
    return disc_from_ellipse_tilted(K, centroid_uv, area_px2, radius_mm, normal_camera)[:, 2]


def calibrate_radius(area_px2, predicted_unit_px2) -> float:
    """The disc radius (mm) that best fits measured areas, given the areas a unit radius predicts.

    Both depth models predict an area proportional to ``r^2`` for a disc at a
    known place (exactly for the area law; to ``O(r^2 / z^2)`` for the tilted
    disc, whose ``predicted_unit_px2`` is then taken at a radius near the answer
    and scaled), so ``r = sqrt(median(A / A_1))``: robust to a few bad dots.

    Parameters
    ----------
    area_px2 : (N,) float, px^2
        Measured areas.
    predicted_unit_px2 : (N,) float, px^2
        The areas the model predicts for these dots with a radius of 1 mm.

    Returns
    -------
    radius : float, mm
    """
    a = np.asarray(area_px2, np.float64)
    p = np.asarray(predicted_unit_px2, np.float64)
    ok = np.isfinite(a) & np.isfinite(p) & (a > 0) & (p > 0)
    if not ok.any():
        raise ValueError("no dot with a finite measured and predicted area to calibrate the radius on")
    return float(math.sqrt(np.median(a[ok] / p[ok])))
