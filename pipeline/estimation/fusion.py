"""Kalman fusion of camera and encoder point pairs into ``T_planned_actual``.

The state is the transform ``T = T_planned_actual``; its uncertainty is the
covariance of the left error state ``xi = [rho, omega]`` (mm, rad),
``T = exp_se3(xi) @ T_hat`` (the retraction of ``docs/conventions.md``). The
base does not move during calibration, so there is no process model (the
prediction step is the identity) and the filter is a sequence of measurement
updates, one for each paired measurement, in the order the frames arrive.

A measurement is a grid point seen from both bases by one sensor: the point
in the planned frame ``z = p_planned`` and in the actual frame ``p_actual``,
with covariances ``Sigma_planned`` and ``Sigma_actual``. The model is
``z = R p_actual + t + noise``, noise covariance
``S = Sigma_planned + R Sigma_actual R^T`` (both points are noisy).

The filter, and why it is an equivalent of the error-state EKF that we prefer:
the measurement is *linear* in the 12 numbers ``theta = [vec(R), t]``:
``z = Phi theta`` with ``Phi = [p_actual^T kron I_3, I_3]``. So an information
filter on ``theta`` (``A += Phi^T W Phi``, ``b += Phi^T W z``,
``W = S^-1``) is exact: its information is the batch cost of every
measurement so far, with no linearisation error carried from one update to the
next. The estimate after each update is that cost minimised over SE(3)
(Gauss-Newton on ``xi``, started from the previous estimate and from the
linear solution projected onto SO(3), whichever is lower), and its covariance
is the inverse Gauss-Newton Hessian ``(M^T A M)^-1`` with
``M = d theta / d xi``. An EKF that linearises each update at the current
estimate would bake the first updates' linearisation errors into the state:
the filter starts knowing nothing (the paper's yaw is 20 degrees), and those
errors reach tens of sigma at the end. Here the final estimate agrees with
the batch weighted estimate of all the data (tested).

The only quantity fixed once folded in is the weight ``W``, which depends on
the rotation through ``R Sigma_actual R^T``; measurements are held, and
re-weighted at every update, until the rotation is known to
:data:`FREEZE_ROT_STD`, and then folded in with their weights fixed.
"""

from __future__ import annotations

import operator
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cameras.transforms import exp_so3, left_jacobian_so3, make_T, nearest_rotation, skew, vec6_from_T

__all__ = ["Measurement", "measurement_arrays", "stack_measurements", "FilterStep", "FilterSteps", "FusionResult",
           "KalmanFusion", "kalman_fuse", "so3_left_jacobian"]

#: Gauss-Newton stopping rule: step below 1e-9 mm / 1e-12 rad, or a cost
#: decrease below COST_RTOL of the cost (the floating-point floor of the
#: accumulated quadratic form).
ITER_TOL = 1.0e-9
COST_RTOL = 1.0e-13
MAX_ITER = 30

#: Innovation gate: chi-square with 3 dof at 1 - 1e-4 (a true measurement is
#: refused once in 10,000).
NIS_GATE = 21.108

#: Passes of :func:`kalman_fuse`'s final consistency re-check.
MAX_RECHECK = 4

#: Updates after the state first becomes observable during which every solve
#: also starts from the projected linear solution.
SETTLE_UPDATES = 6

#: Measurements are held (and re-weighted at every update) until the rotation's
#: largest one-sigma falls below this, rad; then their weights are frozen.
#: The weights depend on R through ``R Sigma_actual R^T``, and a camera's
#: depth variance is ~100x its lateral one, so weights frozen at a rotation
#: that is still uncertain would pull the estimate away from the batch one.
FREEZE_ROT_STD = 1.0e-4


#: Left Jacobian of SO(3), ``exp(w + dw) = exp(J_l(w) dw) exp(w)`` (:func:`cameras.transforms.left_jacobian_so3`).
so3_left_jacobian = left_jacobian_so3


#: A measurement's numbers, by name: the index of its array in a table of
#: :func:`measurement_arrays` and the shape of one measurement's entry.
_M_FIELDS = {"p_planned": (0, (3,)), "p_actual": (1, (3,)), "cov_planned": (2, (3, 3)), "cov_actual": (3, (3, 3))}


def _read_only(a: np.ndarray) -> np.ndarray:
    if not a.flags.writeable:
        return a
    v = a.view()
    v.flags.writeable = False
    return v


def measurement_arrays(p_planned, p_actual, cov_planned, cov_actual) -> tuple[np.ndarray, ...]:
    """The table of N measurements' numbers that :class:`Measurement` objects share: the four arrays,
    float64, as read-only views (no copy of arrays already float64: a sensor's point pairs are the table
    of its measurements, not copied again; so the arrays given must not be changed afterwards: pass
    copies of arrays that will be).

    Parameters
    ----------
    p_planned, p_actual : (N, 3) float, mm
    cov_planned, cov_actual : (N, 3, 3) float, mm²

    Returns
    -------
    tuple of (N, 3), (N, 3), (N, 3, 3), (N, 3, 3) read-only float arrays
    """
    parts = [np.asarray(a, dtype=float) for a in (p_planned, p_actual, cov_planned, cov_actual)]
    n = len(parts[0])
    for name, a in zip(_M_FIELDS, parts):
        shape = (n,) + _M_FIELDS[name][1]
        if a.shape != shape:
            raise ValueError(f"measurement {name} must have shape {shape}, got {a.shape}")
    return tuple(_read_only(a) for a in parts)


def stack_measurements(ms) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The numbers of a list of measurements as arrays, in order (gathered by table; no per-field objects).

    Returns
    -------
    p_planned, p_actual : (N, 3) float, mm
    cov_planned, cov_actual : (N, 3, 3) float, mm²
    """
    n = len(ms)
    out = (np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3)))
    groups: dict[int, tuple[tuple, list, list]] = {}
    for j, m in enumerate(ms):
        g = groups.get(id(m._src))
        if g is None:
            g = groups[id(m._src)] = (m._src, [], [])
        g[1].append(j)
        g[2].append(m._k)
    for src, js, ks in groups.values():
        for o, a in zip(out, src):
            o[js] = a[ks]
    return out


class Measurement:
    """One grid point seen from both bases by one sensor.

    Immutable. Its numbers are entry ``k`` of a table of four arrays
    (:func:`measurement_arrays`): a run's thousands of measurements share their
    sensor's point pairs' arrays, where each of its own arrays would cost a
    numpy object (~0.6 KiB a measurement), and a table of their own a copy.

    Attributes
    ----------
    p_planned : (3,) float, mm, planned frame
    p_actual : (3,) float, mm, actual frame
    cov_planned : (3, 3) float, mm²
    cov_actual : (3, 3) float, mm²
        Read-only views of the table's entry.
    sensor : str
        ``"camera"`` or ``"encoders"``.
    point : int
        Grid point index.
    frame : int
        Index in the manifest's ``frames[]`` of the frame whose arrival completed the pair.
    """

    __slots__ = ("_src", "_k", "sensor", "point", "frame")

    def __init__(self, p_planned, p_actual, cov_planned, cov_actual, sensor: str, point: int, frame: int = -1):
        src = measurement_arrays(*(np.array(a, dtype=float)[None] for a in (p_planned, p_actual, cov_planned,
                                                                            cov_actual)))
        self._set(src, 0, sensor, point, frame)

    @classmethod
    def from_arrays(cls, arrays: tuple, k: int, sensor: str, point: int, frame: int = -1) -> "Measurement":
        """The measurement of entry ``k`` of a table of :func:`measurement_arrays` (shared, not copied)."""
        m = object.__new__(cls)
        m._set(arrays, k, sensor, point, frame)
        return m

    def _set(self, src, k, sensor, point, frame) -> None:
        for name, value in (("_src", src), ("_k", int(k)), ("sensor", sensor), ("point", int(point)),
                            ("frame", int(frame))):
            object.__setattr__(self, name, value)

    def __setattr__(self, name, value):
        raise AttributeError(f"Measurement is immutable (cannot set {name!r})")

    def __delattr__(self, name):
        raise AttributeError(f"Measurement is immutable (cannot delete {name!r})")

    def _view(self, name: str) -> np.ndarray:
        return self._src[_M_FIELDS[name][0]][self._k]

    p_planned = property(lambda self: self._view("p_planned"), doc="(3,) float, mm, planned frame")
    p_actual = property(lambda self: self._view("p_actual"), doc="(3,) float, mm, actual frame")
    cov_planned = property(lambda self: self._view("cov_planned"), doc="(3, 3) float, mm²")
    cov_actual = property(lambda self: self._view("cov_actual"), doc="(3, 3) float, mm²")

    def __reduce__(self):  # its own numbers only (through the constructor: a read-only table of its own)
        return (Measurement, (self.p_planned, self.p_actual, self.cov_planned, self.cov_actual, self.sensor,
                              self.point, self.frame))

    def __repr__(self) -> str:
        return (f"Measurement(sensor={self.sensor!r}, point={self.point}, frame={self.frame}, "
                f"p_planned={self.p_planned.tolist()}, p_actual={self.p_actual.tolist()})")


@dataclass(frozen=True, slots=True)
class FilterStep:
    """The online estimate after one measurement update.

    Attributes
    ----------
    measurement : Measurement
    T_planned_actual : (4, 4) float
    covariance : (6, 6) float or None
        Covariance of ``xi`` (None while the state is not yet observable).
    innovation_mm : (3,) float
        ``z - T_prior @ p_actual`` before the update.
    nis : float or None
        Normalised innovation squared (chi-square, 3 dof), None while not observable.
    iterations : int
    observable : bool
        True once the information matrix is well conditioned (>= 3 non-collinear points).
    gated : bool
        The measurement was refused as an outlier (NIS above the gate) and not fused.
    """

    measurement: Measurement
    T_planned_actual: np.ndarray
    covariance: np.ndarray | None
    innovation_mm: np.ndarray
    nis: float | None
    iterations: int
    observable: bool
    gated: bool = False

    def to_json(self) -> dict:
        x = vec6_from_T(self.T_planned_actual)
        return {
            "sensor": self.measurement.sensor,
            "point": int(self.measurement.point),
            "frame": int(self.measurement.frame),
            "translation_mm": x[:3].tolist(),
            "euler_zyx_rad": x[3:].tolist(),
            "std": None if self.covariance is None else np.sqrt(np.diag(self.covariance)).tolist(),
            "innovation_mm": self.innovation_mm.tolist(),
            "nis": self.nis,
            "iterations": int(self.iterations),
            "observable": bool(self.observable),
            "gated": bool(self.gated),
        }


#: :class:`FilterSteps`' float row: ``T_planned_actual`` (16), ``covariance`` (36, NaN when None),
#: ``innovation_mm`` (3), ``nis`` (NaN when None); its flags: observable, gated, has covariance, has nis.
_S_T, _S_COV, _S_INNOV, _S_NIS = slice(0, 16), slice(16, 52), slice(52, 55), 55
STEP_ROW = 56
#: Rows a block of :class:`FilterSteps` holds.
STEP_BLOCK = 256


class FilterSteps(Sequence):
    """The filter's steps, in arrival order, stored by column: a sequence of :class:`FilterStep`.

    Each step's numbers are a row of a float table (``T``, covariance,
    innovation, NIS: 56 numbers), its flags and iteration count rows of small
    columns, its measurement a reference; the tables grow by blocks of
    :data:`STEP_BLOCK` rows (no copy, at most a block unused). Indexing makes
    the :class:`FilterStep` (copies of its arrays), a slice a tuple of them.
    A 10,000-frame run keeps ~0.5 KiB a step instead of ~0.9 KiB of objects.
    A row once written never changes, so :meth:`frozen` shares the full blocks.
    """

    __slots__ = ("_blocks", "_m")

    def __init__(self, steps: Iterable[FilterStep] = ()):
        self._blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (floats, iterations, flags)
        self._m: list[Measurement] = []
        for st in steps:
            self.append(st)

    def append(self, step: FilterStep) -> None:
        """Add a step at the end."""
        b, k = divmod(len(self._m), STEP_BLOCK)
        if b == len(self._blocks):
            self._blocks.append((np.empty((STEP_BLOCK, STEP_ROW)), np.empty(STEP_BLOCK, dtype=np.int64),
                                 np.empty((STEP_BLOCK, 4), dtype=bool)))
        f, i, flags = self._blocks[b]
        row = f[k]
        row[_S_T] = np.asarray(step.T_planned_actual, dtype=float).reshape(16)
        row[_S_COV] = np.nan if step.covariance is None else np.asarray(step.covariance, dtype=float).reshape(36)
        row[_S_INNOV] = np.asarray(step.innovation_mm, dtype=float).reshape(3)
        row[_S_NIS] = np.nan if step.nis is None else float(step.nis)
        i[k] = int(step.iterations)
        flags[k] = (bool(step.observable), bool(step.gated), step.covariance is not None, step.nis is not None)
        self._m.append(step.measurement)

    def frozen(self) -> "FilterSteps":
        """The steps so far: later appends to either do not show in the other (the full blocks, never
        written again, are shared; the partly written last one is copied)."""
        out = object.__new__(FilterSteps)
        blocks = list(self._blocks)
        if len(self._m) % STEP_BLOCK:
            blocks[-1] = tuple(c.copy() for c in blocks[-1])
        out._blocks, out._m = blocks, list(self._m)
        return out

    def _column(self, c: int) -> np.ndarray:
        """Column ``c`` (0 floats, 1 iterations, 2 flags) of every step, one array."""
        if not self._blocks:
            return (np.empty((0, STEP_ROW)), np.empty(0, dtype=np.int64), np.empty((0, 4), dtype=bool))[c]
        return np.concatenate([blk[c] for blk in self._blocks])[:len(self._m)]

    def __len__(self) -> int:
        return len(self._m)

    def _step(self, k: int) -> FilterStep:
        b, j = divmod(k, STEP_BLOCK)
        f, i, flags = self._blocks[b]
        row, (observable, gated, has_cov, has_nis) = f[j], flags[j]
        return FilterStep(
            measurement=self._m[k],
            T_planned_actual=row[_S_T].reshape(4, 4).copy(),
            covariance=row[_S_COV].reshape(6, 6).copy() if has_cov else None,
            innovation_mm=row[_S_INNOV].copy(),
            nis=float(row[_S_NIS]) if has_nis else None,
            iterations=int(i[j]),
            observable=bool(observable),
            gated=bool(gated),
        )

    def __getitem__(self, k):
        if isinstance(k, slice):
            return tuple(self._step(j) for j in range(*k.indices(len(self))))
        n = len(self)
        k = operator.index(k)
        if not -n <= k < n:
            raise IndexError(f"step {k} out of range for {n} steps")
        return self._step(k % n)

    def __iter__(self):
        return (self._step(k) for k in range(len(self)))

    @property
    def gated(self) -> np.ndarray:
        """(n,) bool: the refused steps (no step made)."""
        return self._column(2)[:, 1].copy()

    @property
    def iterations(self) -> np.ndarray:
        """(n,) int: Gauss-Newton iterations of every step (no step made)."""
        return self._column(1)

    @property
    def measurements(self) -> tuple:
        """The steps' measurements, in order."""
        return tuple(self._m)

    def __getstate__(self):
        n = len(self._m)
        blocks = [tuple(c[:min(STEP_BLOCK, n - b * STEP_BLOCK)].copy() for c in blk)
                  for b, blk in enumerate(self._blocks) if b * STEP_BLOCK < n]
        return blocks, list(self._m)

    def __setstate__(self, state):
        blocks, self._m = state
        self._blocks = []
        for blk in blocks:  # full-size blocks again (appends write into the last)
            full = (np.empty((STEP_BLOCK, STEP_ROW)), np.empty(STEP_BLOCK, dtype=np.int64),
                    np.empty((STEP_BLOCK, 4), dtype=bool))
            for dst, src in zip(full, blk):
                dst[:len(src)] = src
            self._blocks.append(full)

    def __repr__(self) -> str:
        return f"FilterSteps({len(self)} steps, {int(self.gated.sum())} gated)"


@dataclass(frozen=True)
class FusionResult:
    """Result of the Kalman fusion.

    Attributes
    ----------
    T_planned_actual : (4, 4) float
    covariance : (6, 6) float
        Covariance of ``xi`` at the final estimate, order ``[x, y, z, rx, ry, rz]``.
    steps : FilterSteps
        The online estimate after every update, in arrival order (a sequence
        of :class:`FilterStep`; any iterable of them given is stored so).
    """

    T_planned_actual: np.ndarray
    covariance: np.ndarray
    steps: FilterSteps = field(default_factory=FilterSteps)

    def __post_init__(self) -> None:
        if not isinstance(self.steps, FilterSteps):
            object.__setattr__(self, "steps", FilterSteps(self.steps))

    @property
    def n_updates(self) -> int:
        return len(self.steps)


def _phi(p_actual: np.ndarray) -> np.ndarray:
    """(3, 12) design matrix: ``R @ p + t == _phi(p) @ [vec(R) column-major, t]``."""
    return np.hstack([np.kron(p_actual.reshape(1, 3), np.eye(3)), np.eye(3)])


def _theta(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, :3].reshape(-1, order="F"), T[:3, 3]])


def _dtheta_dxi(T: np.ndarray) -> np.ndarray:
    """(12, 6) derivative of ``theta`` under ``T = exp_se3(xi) @ T`` at ``xi = 0``."""
    M = np.zeros((12, 6))
    # the blocks -skew of R's columns and of t, one batched call
    M[:, 3:] = skew(-T[:3, :].T).reshape(12, 3)
    M[9, 0] = M[10, 1] = M[11, 2] = 1.0
    return M


class KalmanFusion:
    """Information filter on the linear embedding ``[vec(R), t]`` of ``T_planned_actual``.

    See the module docstring for the model and why it is exact.

    Parameters
    ----------
    T0 : (4, 4) float
        Starting point of the first Gauss-Newton solve; default identity (the
        robot stands where planned). It carries no information.
    gate : float, optional
        NIS above which an update is refused as an outlier, once the state is
        observable; default :data:`NIS_GATE`; ``np.inf`` fuses everything.
    """

    #: Relative eigenvalue floor of the 6x6 information for "observable".
    OBSERVABLE_RCOND = 1.0e-10

    def __init__(self, T0: np.ndarray | None = None, gate: float | None = None):
        self.T = np.eye(4) if T0 is None else np.asarray(T0, dtype=float).copy()
        self.gate = NIS_GATE if gate is None else (None if gate == np.inf else float(gate))
        self.A = np.zeros((12, 12))
        self.b = np.zeros(12)
        self.c = 0.0
        self.n_added = 0
        self._pending: list[Measurement] = []
        # the held measurements' numbers, in order, in arrays that grow by doubling (rows 0..len(_pending)):
        # every update re-weights them all, which gathering them from the objects made the filter's
        # largest cost
        self._held = (np.empty((16, 3)), np.empty((16, 3)), np.empty((16, 3, 3)), np.empty((16, 3, 3)))
        self._frozen = (self.A.copy(), self.b.copy(), 0.0, 0)
        self._settled_after = 0
        self._observable = False
        self.steps = FilterSteps()

    # -- the accumulated cost -------------------------------------------------
    def _hold(self, m: Measurement) -> None:
        """Add ``m`` to the held measurements (their list and their numbers' arrays)."""
        n = len(self._pending)
        if n == len(self._held[0]):
            self._held = tuple(np.concatenate([a, np.empty_like(a)]) for a in self._held)
        for a, v in zip(self._held, (m.p_planned, m.p_actual, m.cov_planned, m.cov_actual)):
            a[n] = v
        self._pending.append(m)

    def _add_held(self, R: np.ndarray) -> None:
        """Add the held measurements weighted at rotation ``R``."""
        n = len(self._pending)
        if n:
            self._add_arrays(*(a[:n] for a in self._held), R)

    def _add_many(self, ms: list, R: np.ndarray) -> None:
        """Add measurements weighted at rotation ``R`` (vectorised; :meth:`_add_arrays`)."""
        if ms:
            self._add_arrays(*stack_measurements(ms), R)

    def _add_arrays(self, z, pa, cp, ca, R: np.ndarray) -> None:
        """Add measurements of numbers ``z`` (planned points), ``pa``, ``cp``, ``ca`` weighted at ``R``.

        With ``c = [p_actual, 1]``, ``Phi = kron(c^T, I_3)``, so
        ``Phi^T W Phi = kron(c c^T, W)`` and ``Phi^T W z = kron(c, W z)``.
        """
        k = len(z)
        S = cp + R @ ca @ R.T
        W = np.linalg.inv(S)
        c = np.hstack([pa, np.ones((k, 1))])
        Wz = (W @ z[:, :, None])[:, :, 0]
        # sum_k kron(c c^T, W) as one product: (16, k) @ (k, 9), blocks reordered
        cc = (c[:, :, None] * c[:, None, :]).reshape(k, 16)
        self.A += (cc.T @ W.reshape(k, 9)).reshape(4, 4, 3, 3).transpose(0, 2, 1, 3).reshape(12, 12)
        self.b += (c.T @ Wz).reshape(12)
        self.c += float((z * Wz).sum())
        self.n_added += k

    def cost(self, T: np.ndarray) -> float:
        """Sum of squared Mahalanobis residuals of all fused measurements at ``T``."""
        th = _theta(T)
        return float(th @ self.A @ th - 2.0 * self.b @ th + self.c)

    def _hessian(self, T: np.ndarray) -> np.ndarray:
        M = _dtheta_dxi(T)
        return M.T @ self.A @ M

    def _is_observable(self, T: np.ndarray) -> bool:
        ev = np.linalg.eigvalsh(self._hessian(T))
        return bool(ev[-1] > 0 and ev[0] > self.OBSERVABLE_RCOND * ev[-1])

    def _solve(self, T_start: np.ndarray) -> tuple[np.ndarray, int, float]:
        """Gauss-Newton (with Levenberg damping when needed) of the cost over SE(3).

        Returns the estimate, the iterations and the cost there. A step's cost
        change is computed as ``dtheta^T (A (theta' + theta) - 2 b)``, accurate to
        the change's own precision (the difference of the two quadratic forms
        loses that of ``c``, many orders larger near the minimum); the solve
        stops where the Gauss-Newton model's decrease falls below
        :data:`COST_RTOL` of the cost, so no trial steps are spent at the floor.
        """
        A, b = self.A, self.b
        T = T_start.copy()
        th = _theta(T)
        f = self.cost(T)
        lam = 1e-9
        it = 0
        diag = np.arange(6)
        for it in range(1, MAX_ITER + 1):
            M = _dtheta_dxi(T)
            g = M.T @ (A @ th - b)  # half the cost's gradient in xi
            H = M.T @ A @ M  # half its Gauss-Newton Hessian
            scale = np.maximum(H.diagonal(), 1e-12)
            floor = COST_RTOL * max(1.0, abs(f))
            accepted = converged = False
            for _ in range(12):
                Hl = H.copy()
                Hl[diag, diag] += lam * scale
                step = -np.linalg.solve(Hl, g)
                if -(2.0 * float(g @ step) + float(step @ H @ step)) <= floor:
                    converged = True  # the model's decrease is at the floor: at the minimum
                    break
                Rs = exp_so3(step[3:])
                T_new = make_T(Rs @ T[:3, :3], Rs @ T[:3, 3] + step[:3])
                th_new = _theta(T_new)
                df = float((th_new - th) @ (A @ (th_new + th) - 2.0 * b))
                if df <= 1e-12 * max(1.0, abs(f)):
                    accepted = True
                    break
                lam *= 10.0
            if converged or not accepted:
                break  # no step lowers the cost: at the minimum to rounding
            T, th, f = T_new, th_new, f + df
            lam = max(lam / 10.0, 1e-12)
            small = np.linalg.norm(step[:3]) < ITER_TOL and np.linalg.norm(step[3:]) < ITER_TOL * 1e-3
            if small or -df <= floor:
                break
        return T, it, f

    def _estimate(self, global_start: bool = True) -> int:
        """Re-solve from the previous estimate and (``global_start``) from the
        linear solution projected onto SO(3), keeping the lower cost."""
        starts = [self.T]
        if global_start:
            th, *_ = np.linalg.lstsq(self.A, self.b, rcond=None)
            Rm = th[:9].reshape(3, 3, order="F")
            if np.all(np.isfinite(Rm)) and np.linalg.norm(Rm) > 0:
                starts.append(make_T(nearest_rotation(Rm), th[9:]))
        best, best_it, best_f = None, 0, np.inf
        for T0 in starts:
            T, it, f = self._solve(T0)
            if f < best_f - 1e-9 * max(1.0, abs(best_f)) if np.isfinite(best_f) else True:
                best, best_it, best_f = T, it, f
        self.T = best
        return best_it

    def covariance(self) -> np.ndarray:
        """Covariance of ``xi`` at the current estimate, (6, 6) (inverse Gauss-Newton Hessian)."""
        return np.linalg.inv(self._hessian(self.T))

    # -- the update ---------------------------------------------------------------
    def update(self, m: Measurement) -> FilterStep:
        """Fuse one measurement; returns the online estimate after it."""
        for name in ("p_planned", "p_actual", "cov_planned", "cov_actual"):
            if not np.all(np.isfinite(np.asarray(getattr(m, name), float))):
                raise ValueError(f"measurement of point {m.point} ({m.sensor}): {name} contains NaN or infinity")
        z = np.asarray(m.p_planned, float)
        pa = np.asarray(m.p_actual, float)
        R_hat = self.T[:3, :3]
        innovation = z - (R_hat @ pa + self.T[:3, 3])
        nis = None
        if self._observable:
            S = np.asarray(m.cov_planned, float) + R_hat @ np.asarray(m.cov_actual, float) @ R_hat.T
            H = np.hstack([np.eye(3), -skew(R_hat @ pa + self.T[:3, 3])])
            Sinn = H @ self.covariance() @ H.T + S
            nis = float(innovation @ np.linalg.solve(Sinn, innovation))
        settled = self._observable and len(self.steps) >= self._settled_after
        if settled and self.gate is not None and nis is not None and nis > self.gate:
            # an innovation this unlikely is an outlier (a reflection taken for the
            # target, a bumped joint): keep it out of the state and say so
            step = FilterStep(measurement=m, T_planned_actual=self.T.copy(), covariance=self.covariance(),
                              innovation_mm=innovation, nis=nis, iterations=0, observable=True, gated=True)
            self.steps.append(step)
            return step
        self._hold(m)
        frozen = self._frozen
        it = 0
        # held measurements are weighted at the current rotation, twice: the
        # second pass uses the rotation that the first pass found. Until the
        # state is well determined, every solve also starts from the linear
        # solution (global convergence for any rotation, yaw near pi included).
        for _ in range(2):
            self.A, self.b, self.c, self.n_added = frozen[0].copy(), frozen[1].copy(), frozen[2], frozen[3]
            self._add_held(self.T[:3, :3])
            it += self._estimate(global_start=not settled)
        if not self._observable and self._is_observable(self.T):
            self._observable = True
            self._settled_after = len(self.steps) + SETTLE_UPDATES
        if self._observable and np.sqrt(np.linalg.eigvalsh(self.covariance()[3:, 3:])[-1]) < FREEZE_ROT_STD:
            # the rotation is known well enough for the weights to stay: fold the held ones in
            self.A, self.b, self.c, self.n_added = frozen[0].copy(), frozen[1].copy(), frozen[2], frozen[3]
            self._add_held(self.T[:3, :3])
            self._pending = []
            self._frozen = (self.A.copy(), self.b.copy(), self.c, self.n_added)
        step = FilterStep(
            measurement=m,
            T_planned_actual=self.T.copy(),
            covariance=self.covariance() if self._observable else None,
            innovation_mm=innovation,
            nis=nis,
            iterations=it,
            observable=self._observable,
        )
        self.steps.append(step)
        return step

    def refuse(self, m: Measurement) -> FilterStep:
        """Record a measurement as an outlier without fusing it (a gated step)."""
        innovation = np.asarray(m.p_planned, float) - (self.T[:3, :3] @ np.asarray(m.p_actual, float) + self.T[:3, 3])
        step = FilterStep(measurement=m, T_planned_actual=self.T.copy(),
                          covariance=self.covariance() if self._observable else None, innovation_mm=innovation,
                          nis=None, iterations=0, observable=self._observable, gated=True)
        self.steps.append(step)
        return step

    def result(self) -> FusionResult:
        """The final estimate; raises ``ValueError`` if the state is not observable yet."""
        if not self._observable:
            raise ValueError(
                f"the displacement is not observable from {len(self.steps)} measurement(s): "
                "need at least 3 non-collinear grid points seen from both bases"
            )
        return FusionResult(T_planned_actual=self.T.copy(), covariance=self.covariance(), steps=self.steps.frozen())


def measurement_mahalanobis2(m: Measurement, T: np.ndarray) -> float:
    """Squared Mahalanobis distance of a measurement's residual at ``T`` (chi-square, 3 dof)."""
    R = T[:3, :3]
    r = np.asarray(m.p_planned, float) - (R @ np.asarray(m.p_actual, float) + T[:3, 3])
    S = np.asarray(m.cov_planned, float) + R @ np.asarray(m.cov_actual, float) @ R.T
    return float(r @ np.linalg.solve(S, r))


def kalman_fuse(measurements, *, T0: np.ndarray | None = None, gate: float | None = None,
                recheck: bool = True) -> FusionResult:
    """Fuse measurements in the order given.

    Parameters
    ----------
    measurements : iterable of Measurement
        In arrival order.
    T0 : (4, 4) float, optional
        Where the first solve starts (default identity); carries no information.
    gate : float, optional
        NIS outlier gate (default :data:`NIS_GATE`; ``np.inf``: none).
    recheck : bool
        After the pass, test every measurement against the final estimate: an
        outlier that slipped in early (before the gate could judge it) or a good
        measurement gated because of it is found there, and the filter runs
        again with exactly the measurements that fail left out (at most
        :data:`MAX_RECHECK` passes).

    Returns
    -------
    FusionResult
        Its ``steps`` are those of the last pass (left-out measurements appear
        as gated steps).

    Raises
    ------
    ValueError
        Not observable at the end (fewer than 3 non-collinear points), or a NaN measurement.
    """
    ms = list(measurements)
    excluded: set[int] = set()
    res = None
    for _ in range(MAX_RECHECK):
        kf = KalmanFusion(T0=T0, gate=gate)
        for k, m in enumerate(ms):
            if k in excluded:
                kf.refuse(m)
            else:
                kf.update(m)
        res = kf.result()
        if not recheck or kf.gate is None:
            return res
        gated = {k for k, st in enumerate(res.steps) if st.gated}
        failing = {k for k, m in enumerate(ms) if measurement_mahalanobis2(m, res.T_planned_actual) > kf.gate}
        if failing == gated:
            return res
        excluded = failing
    return res
