"""The online reference table: optimal DES precomputed over the fault space, queried per cycle.

The NMPC (Sec. III-D) tracks omega_de, u_de and (q1^2 + q2^2)_de of the current fault
estimate m_hat. Solving eq. (9) takes milliseconds, so the optimum is precomputed on a
tensor grid over m_hat in [0, 1.2]^4 and interpolated multilinearly in the 5 ms loop.

Grid (:data:`AXIS`, the same on every rotor): 0, 0.04, 0.08, 0.12, 0.16, 0.2, 0.3, 0.45,
0.6, 0.8, 1.0, 1.2 -> 12^4 = 20736 nodes. Why:

* class (a) (m_i >= m g / (4 u_max) = 0.1984 for all i) is answered in closed form at
  query time, exactly, so nodes are only needed where some rotor is below 0.2; half the
  nodes sit in [0, 0.2] (steps of 0.04), where omega_de varies by ~0.9 rad/s per step;
* above 0.2 a rotor's effectiveness changes the optimum only weakly (the weak rotor sets
  the spin), so 0.1-0.2 steps suffice; 1.0 is a node (healthy is exact), 1.2 covers
  m_hat > 1 from diagnosis noise or a too-strong rotor;
* it is the full tensor grid, not only the single/double-fault faces: with noisy m_hat
  the healthy rotors read 0.97 or 1.03, so every query lies in a 4-D cell. All single,
  double, triple and quadruple fault patterns on the axis are nodes.

Interpolated quantities are phi, theta, psidot and the *effective* thrusts f = m * u
(a saturated rotor, f = m u_max, is linear in m and so interpolates exactly); omega_de
follows from eq. (7), u_de = clip(f / m_hat, u_min, u_max) (u_min for a dead rotor).

Behaviour by class and at boundaries (:attr:`Reference.source`):

* (a) anywhere: exact closed form (level, no spin, u_i = m g / (4 m_i)), source 'exact';
* inside a cell whose 16 corners all hold their own solution: multilinear interpolation,
  continuous in m_hat, source 'interpolated' ('exact' on a node). Across an (a)/(b)
  boundary the reference is continuous (the spin grows from 0); a hover query's class is
  decided from the interpolated |omega_3| (a < 1e-3 rad/s <= b <= omega_max);
* (c) and (d) nodes (no hover within the gyro range) store the *descending* equilibrium
  (:mod:`.descent`): eq. (8) with a constant downward acceleration a, solved at gravity g - a,
  the smallest a whose equilibrium lies within the thrust, tilt and gyro bounds (|omega_3| kept
  :data:`~.descent.TABLE_GYRO_MARGIN_RADPS` = 0.1 rad/s inside the gyro range, off the NMPC's
  rate-penalty slope); its attitude,
  yaw rate, effective thrusts and a (field ``descent_mps2``; 0 at a hover node). Built by the
  compiled maximum-weight search (``descent.c``, a = g - W_max / M; :data:`~.descent.TABLE_SEARCH`),
  about 0.8 ms a node;
* interpolation rule in cells mixing hover and descent nodes: every field is interpolated
  multilinearly, ``descent_mps2`` with them, which at the hover nodes of such cells holds
  minus the hover's acceleration margin, g - W_max / M <= 0 (W_max: the largest weight an
  equilibrium within the bounds carries, the same maximum-weight search; 0 where the margin is
  not positive). So the interpolated value is the linear estimate of g - W_max(m_hat) / M,
  a quantity continuous in m_hat, and its zero is the estimated edge of the hover region: a
  query is a descent (:attr:`Reference.descent_mps2` = the interpolated value, > 0) beyond it,
  class (d) when hover-infeasible corners carry more than half of the weight, else (c); a
  hover (descent 0, class by the interpolated |omega_3|) before it. Across the edge the
  descent's a grows from 0 and the attitude, rates and thrusts move from the hover's to the
  descent's;
* nodes with no equilibrium even descending (e.g. two adjacent rotors lost: their pair's
  torque cannot be balanced at any thrust) store a best effort: the solution of the nearest
  node with one of its own met by stepping every faulty rotor one grid node at a time toward
  healthy (1.0), i.e. the equilibrium of the closest less-damaged vehicle. A query whose
  corners of that kind carry more than half of the weight is class (d) with source 'none'
  (no equilibrium: the controller does not fly this reference, see :mod:`companion.modes.motor_cut`); any
  other query touching such a corner, or outside the grid (clamped), has source 'borrowed'.

The table is stored in ``cache_dir('equilibrium')`` under a content hash of the vehicle
configuration, the grid, the solver settings and the solver's source code: a changed
vehicle or solver never reuses a stale table; :func:`load_table` rebuilds it. Building or
loading it never imports matplotlib. The node values and the query's parameters and output
are laid out by :mod:`.kernels`; the query itself is ``query.c``.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cache import building, cache_dir, content_hash
from ..config import Vehicle, config_hash
from .kernels import (
    CLASS_LETTERS,
    NODE_LAYOUT,
    NODE_SIZE,
    QUERY_OUT,
    QUERY_OUT_SIZE,
    QUERY_PARAMS,
    QUERY_PARAMS_SIZE,
    SOURCES,
    kernel_source,
    layout_header,
    load_kernel,
    pack,
)
from .solver import DEFAULT_BETA, TILT_LIMIT_RAD, YAW_FREE_RATE_RADPS, classify, rate_from_attitude, tilt_from_attitude

__all__ = ["AXIS", "Reference", "ReferenceTable", "load_table", "build_table", "table_path", "table_key"]

log = logging.getLogger(__name__)

AXIS = (0.0, 0.04, 0.08, 0.12, 0.16, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2)
FORMAT_VERSION = 2

_CLASS = NODE_LAYOUT["class_code"].start
_OWN = NODE_LAYOUT["own_solution"].start
_INTERPOLATED = slice(NODE_LAYOUT["roll_rad"].start, NODE_SIZE)  # the node fields interpolated
_NO_EQUILIBRIUM = CLASS_LETTERS.index("d")
_DESCENT = NODE_LAYOUT["descent_mps2"].start
# ReferenceTable.query unpacks the query's output in one statement (the cheapest read) in this
# order, which must be QUERY_OUT's
_UNPACKED = (("class_code", 1), ("source_code", 1), ("roll_rad", 1), ("pitch_rad", 1), ("yaw_rate_radps", 1),
             ("rate_radps", 3), ("thrust_n", 4), ("tilt", 1), ("descent_mps2", 1))
if tuple((k, sl.stop - sl.start) for k, sl in QUERY_OUT.items()) != _UNPACKED:
    raise RuntimeError("kernels.QUERY_OUT changed: update the unpacking in ReferenceTable.query and _UNPACKED")


@dataclass(frozen=True)
class Reference:
    """NMPC reference for one fault estimate (rad, rad/s body frame, N, m/s^2).

    ``descent_mps2`` > 0: no hover within the gyro range; the reference is the descending
    equilibrium with this constant downward acceleration (its attitude, rates and thrusts).
    """

    class_letter: str  # Fig. 3 class 'a'..'d' at this m_hat
    roll_rad: float
    pitch_rad: float
    yaw_rate_radps: float
    rate_radps: tuple[float, float, float]  # omega_de
    thrust_n: tuple[float, float, float, float]  # u_de
    tilt: float  # (q1^2 + q2^2)_de
    source: str  # 'exact', 'interpolated', 'borrowed' or 'none'
    descent_mps2: float = 0.0  # a of the descending equilibrium, downward; 0: a hover

    @property
    def descent(self) -> bool:
        """True when the reference is a descending equilibrium (flagged 'descent')."""
        return self.descent_mps2 > 0.0


_new = object.__new__


class _QueryContext(ctypes.Structure):
    _fields_ = [("tab", ctypes.c_void_p), ("axis", ctypes.c_void_p), ("n", ctypes.c_long), ("prm", ctypes.c_void_p),
                ("m", ctypes.c_void_p), ("out", ctypes.c_void_p)]


def _solver_source_digest() -> str:
    """Hash of the code that determines node values: the solver, its search kernel and layout, the build."""
    import inspect

    from . import descent, solver

    return content_hash(Path(solver.__file__).read_bytes(), Path(descent.__file__).read_bytes(), kernel_source("search"),
                        kernel_source("descent"), layout_header(),
                        *(inspect.getsource(fn) for fn in (build_table, _fill_borrowed, _descents, _dilate)))


def table_key(vehicle: Vehicle, axis=AXIS) -> str:
    """Content hash naming the table of ``vehicle`` (config, grid, solver settings and code)."""
    return content_hash(
        # the equilibrium is a steady state: the motor lag does not change it
        "des-table", FORMAT_VERSION, config_hash(dataclasses.replace(vehicle, motor_time_constant_s=0.0)), list(axis),
        {"beta": DEFAULT_BETA, "tilt_limit_rad": TILT_LIMIT_RAD, "yaw_free_radps": YAW_FREE_RATE_RADPS},
        _solver_source_digest(),
    )


def table_path(vehicle: Vehicle, axis=AXIS) -> Path:
    """Where the table of ``vehicle`` lives (it may not exist yet)."""
    return cache_dir("equilibrium") / f"des-table-{table_key(vehicle, axis)[:20]}.npz"


def build_table(vehicle: Vehicle, axis=AXIS, *, workers: int = 2, progress: bool = True) -> np.ndarray:
    """Solve every node; returns values (n, n, n, n, NODE_SIZE) by NODE_LAYOUT: hovers, descents
    where no hover is within the gyro range, borrowed best efforts where neither exists."""
    from .batch import solve_patterns

    axis = np.asarray(axis, dtype=float)
    if axis.ndim != 1 or axis.size < 2 or np.any(np.diff(axis) <= 0) or axis[0] < 0:
        raise ValueError(f"table axis must be >= 0 and strictly increasing, got {axis.tolist()}")
    n = axis.size
    grids = np.meshgrid(axis, axis, axis, axis, indexing="ij")
    patterns = np.stack([g.ravel() for g in grids], axis=1)
    results = solve_patterns(patterns, vehicle, workers=workers, progress=progress, description="DES table")
    values = np.empty((patterns.shape[0], NODE_SIZE))
    for k, r in enumerate(results):
        values[k] = pack(NODE_LAYOUT, NODE_SIZE, class_code=CLASS_LETTERS.index(r.class_letter), own_solution=1.0,
                         roll_rad=r.roll_rad, pitch_rad=r.pitch_rad, yaw_rate_radps=r.yaw_rate_radps,
                         effective_thrust_n=r.effective_thrust_n, descent_mps2=0.0)
    _descents(values, patterns, vehicle, workers)
    values = values.reshape(n, n, n, n, -1)
    _fill_borrowed(values, axis)
    return values


def _descents(values: np.ndarray, patterns: np.ndarray, vehicle: Vehicle, workers: int) -> None:
    """Nodes of class (c) and (d) get their descending equilibrium, or own_solution 0 when none exists;
    hover nodes sharing a cell with a descent get minus their acceleration margin (see the module docstring)."""
    from .descent import TABLE_SEARCH, solve_descents

    need = np.flatnonzero(values[:, _CLASS] >= CLASS_LETTERS.index("c"))
    d = solve_descents(patterns[need], vehicle, workers=workers, **TABLE_SEARCH)
    a = d["acceleration_mps2"]
    found = np.isfinite(a)
    v = values[need]
    v[found, NODE_LAYOUT["roll_rad"].start] = d["roll_rad"][found]
    v[found, NODE_LAYOUT["pitch_rad"].start] = d["pitch_rad"][found]
    v[found, NODE_LAYOUT["yaw_rate_radps"].start] = d["yaw_rate_radps"][found]
    v[found, NODE_LAYOUT["effective_thrust_n"]] = d["effective_thrust_n"][found]
    v[found, _DESCENT] = a[found]
    v[:, _OWN] = found
    values[need] = v
    # the hover nodes of mixed cells: -(g - W_max / M) <= 0, so that the interpolated a crosses 0 where
    # the linear estimate of the weight margin does (0 where the margin is not positive)
    n = round(len(values) ** 0.25)
    descent = (values[:, _DESCENT] > 0.0).reshape((n,) * 4)
    near = _dilate(descent)
    hover = np.flatnonzero(near.ravel() & (values[:, _CLASS] < CLASS_LETTERS.index("c")))
    if hover.size:
        margin = solve_descents(patterns[hover], vehicle, workers=workers, **TABLE_SEARCH)["margin_mps2"]
        values[hover, _DESCENT] = np.minimum(0.0, np.nan_to_num(margin, nan=0.0))


def _dilate(mask: np.ndarray) -> np.ndarray:
    """Nodes within one grid step (in every axis, diagonals included) of a True node."""
    out = mask.copy()
    for axis in range(mask.ndim):
        grown = out.copy()
        lo = [slice(None)] * mask.ndim
        hi = [slice(None)] * mask.ndim
        lo[axis], hi[axis] = slice(1, None), slice(None, -1)
        grown[tuple(lo)] |= out[tuple(hi)]
        grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def _fill_borrowed(values: np.ndarray, axis: np.ndarray) -> None:
    """Nodes without a solution of their own (no hover, no descent) take the solution of the first
    node with one, stepping every rotor toward 1.0."""
    healthy = int(np.argmin(np.abs(axis - 1.0)))
    infeasible = np.argwhere(values[..., _OWN] == 0.0)
    for idx in infeasible:
        k = idx.copy()
        while True:
            k = np.where(k < healthy, k + 1, np.where(k > healthy, k - 1, k))
            v = values[tuple(k)]
            if v[_OWN] == 1.0:
                break
            if np.all(k == healthy):
                break
        target = values[tuple(idx)]
        target[_INTERPOLATED] = v[_INTERPOLATED]
        target[_OWN] = 0.0


class ReferenceTable:
    """A loaded table with a compiled interpolating :meth:`query` (a few microseconds).

    Construct with :func:`load_table`; the constructor only wraps arrays already in memory.
    :meth:`query` reuses preallocated buffers: it is not thread-safe (one table per thread).
    """

    def __init__(self, vehicle: Vehicle, axis, values, key: str = ""):
        axis = np.ascontiguousarray(axis, dtype=float)
        values = np.ascontiguousarray(values, dtype=float)
        n = axis.size
        if values.shape != (n, n, n, n, NODE_SIZE):
            raise ValueError(f"table values must have shape {(n,) * 4 + (NODE_SIZE,)}, got {values.shape}")
        self.vehicle = vehicle
        self.axis = axis
        self.values = values
        self.key = key
        self._prm = pack(QUERY_PARAMS, QUERY_PARAMS_SIZE, weight_n=vehicle.mass_kg * vehicle.gravity_mps2,
                         thrust_min_n=vehicle.thrust_min_n, thrust_max_n=vehicle.thrust_max_n,
                         gyro_limit_radps=vehicle.gyro_limit_radps, yaw_free_radps=YAW_FREE_RATE_RADPS)
        self._fn = None
        self._m = (ctypes.c_double * 4)()
        self._out = (ctypes.c_double * QUERY_OUT_SIZE)()

    def _bind(self):
        lib = load_kernel("query")
        fn = lib.des_query_ctx
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p]
        self._ctx = _QueryContext(self.values.ctypes.data, self.axis.ctypes.data, self.axis.size, self._prm.ctypes.data,
                                  ctypes.addressof(self._m), ctypes.addressof(self._out))
        self._lib = lib  # keep the library loaded as long as the table
        address = ctypes.addressof(self._ctx)
        self._fn = lambda: fn(address)

    def query(self, m_hat) -> Reference:
        """Reference and class for effectiveness m_hat (4 values; see the module docstring)."""
        if self._fn is None:
            self._bind()
        m = self._m
        try:
            m[0], m[1], m[2], m[3] = m_hat
        except (TypeError, ValueError) as exc:
            raise ValueError(f"effectiveness must be 4 numbers (rotors 1..4), got {m_hat!r}") from exc
        if self._fn() != 0:
            raise ValueError(f"effectiveness must be finite, got {list(m_hat)}")
        code, source, roll, pitch, yaw_rate, w1, w2, w3, u1, u2, u3, u4, tilt, descent = self._out[:]  # _UNPACKED order
        # frozen-dataclass construction without its per-field __setattr__ (3x faster; same object)
        ref = _new(Reference)
        ref.__dict__.update(class_letter=CLASS_LETTERS[int(code)], roll_rad=roll, pitch_rad=pitch,
                            yaw_rate_radps=yaw_rate, rate_radps=(w1, w2, w3), thrust_n=(u1, u2, u3, u4), tilt=tilt,
                            source=SOURCES[int(source)], descent_mps2=descent)
        return ref

    def query_python(self, m_hat) -> Reference:
        """The same interpolation in numpy (slow); the reference for testing :meth:`query`."""
        m = np.asarray(m_hat, dtype=float)
        if m.shape != (4,) or not np.all(np.isfinite(m)):
            raise ValueError(f"effectiveness must be 4 finite values, got {m_hat!r}")
        veh = self.vehicle
        hover = veh.mass_kg * veh.gravity_mps2 / 4
        if np.all(hover <= m * veh.thrust_max_n) and np.all(hover >= m * veh.thrust_min_n):
            return Reference("a", 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), tuple(float(v) for v in hover / m), 0.0, "exact")
        mq = np.maximum(m, 0.0)
        x = np.clip(mq, self.axis[0], self.axis[-1])
        clamped = bool(np.any(x != m))
        idx = np.clip(np.searchsorted(self.axis, x, side="right") - 1, 0, self.axis.size - 2)
        t = (x - self.axis[idx]) / (self.axis[idx + 1] - self.axis[idx])
        acc = np.zeros(NODE_SIZE)  # the interpolated node (its class and source fields unused)
        own = no_hover = 0.0
        borrowed = False
        for corner in range(16):
            bits = np.array([(corner >> (3 - d)) & 1 for d in range(4)])
            w = float(np.prod(np.where(bits == 1, t, 1 - t)))
            if w == 0:
                continue
            v = self.values[tuple(idx + bits)]
            own += w * (v[_OWN] >= 0.5)
            no_hover += w * (v[_CLASS] == _NO_EQUILIBRIUM)
            borrowed |= v[_OWN] < 0.5
            acc += w * v
        ph, th, s = (acc[NODE_LAYOUT[k].start] for k in ("roll_rad", "pitch_rad", "yaw_rate_radps"))
        w = rate_from_attitude(ph, th, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = acc[NODE_LAYOUT["effective_thrust_n"]]
            u = np.where(mq > 1e-12, f / np.where(mq > 1e-12, mq, 1.0), veh.thrust_min_n)
        u = np.clip(u, veh.thrust_min_n, veh.thrust_max_n)
        descent = max(0.0, float(acc[_DESCENT]))
        if own < 0.5:
            letter = "d"
        elif descent > 0.0:
            letter = "d" if no_hover > 0.5 else "c"
        else:
            letter = classify(w[2], veh.gyro_limit_radps)
        on_node = bool(np.all((t == 0) | (t == 1)))
        if own < 0.5:
            source = "none"
        else:
            source = "borrowed" if (borrowed or clamped) else ("exact" if on_node else "interpolated")
        return Reference(letter, float(ph), float(th), float(s), tuple(float(v) for v in w), tuple(float(v) for v in u),
                         float(tilt_from_attitude(ph, th)), source, descent)

    def class_counts(self) -> dict[str, int]:
        """Number of nodes per (hover) class, for reports."""
        codes = self.values[..., _CLASS].ravel().astype(int)
        return {k: int(np.sum(codes == i)) for i, k in enumerate(CLASS_LETTERS)}

    def descent_counts(self) -> dict[str, int]:
        """Nodes of classes (c) and (d) holding a descent ('descent'), and without any equilibrium ('none')."""
        v = self.values.reshape(-1, NODE_SIZE)
        own = v[:, _OWN] == 1.0
        return {"descent": int(np.sum(own & (v[:, _DESCENT] > 0.0))), "none": int(np.sum(~own))}


def load_table(
    vehicle: Vehicle, *, build: bool = True, workers: int = 2, progress: bool = True, axis=AXIS
) -> ReferenceTable:
    """The table of ``vehicle`` from the cache, built (and saved) first if missing or stale.

    With ``build=False`` a missing table raises FileNotFoundError naming the build command.
    """
    key = table_key(vehicle, axis)
    path = table_path(vehicle, axis)
    table = _cached_table(vehicle, path, key)
    if table is not None:
        return table
    if not build:
        raise FileNotFoundError(
            f"no equilibrium reference table for vehicle {vehicle.name!r} at {path}; "
            "build it with 'python -m companion table build'"
        )
    with building(path):
        table = _cached_table(vehicle, path, key, quiet=True)  # built by another process meanwhile
        return table if table is not None else _build_and_save(vehicle, axis, key, path, workers, progress)


def _cached_table(vehicle: Vehicle, path: Path, key: str, quiet: bool = False) -> ReferenceTable | None:
    """The table saved at ``path`` if its key is ``key``, else None (a stale one logged unless ``quiet``)."""
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        if meta.get("key") == key:
            return ReferenceTable(vehicle, data["axis"], data["values"], key)
    if not quiet:
        log.warning("reference table %s has a different key; rebuilding", path)
    return None


def _build_and_save(vehicle: Vehicle, axis, key: str, path: Path, workers: int, progress: bool) -> ReferenceTable:
    log.info("building the equilibrium reference table (%d nodes) into %s", len(axis) ** 4, path)
    values = build_table(vehicle, axis, workers=workers, progress=progress)
    meta = {"key": key, "vehicle": vehicle.name, "vehicle_config_sha256": config_hash(vehicle),
            "axis": list(axis), "fields": {k: [sl.start, sl.stop] for k, sl in NODE_LAYOUT.items()},
            "format": FORMAT_VERSION}
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(tmp, axis=np.asarray(axis, float), values=values, meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)  # atomic: a concurrent reader never sees a half-written table
    return ReferenceTable(vehicle, axis, values, key)
