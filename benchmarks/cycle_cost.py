"""Instructions per control cycle of the companion, counted by callgrind, and a Raspberry Pi 4 estimate.

    python benchmarks/cycle_cost.py                      # table; last line JSON
    python benchmarks/cycle_cost.py --check              # and exit 1 if a mode exceeds the reference by > 10 %
    python benchmarks/cycle_cost.py --update-reference   # store this run's counts in benchmarks/reference/cycle_cost.json
    python benchmarks/cycle_cost.py --modes hover --cycles 100   # one mode, shorter (a quick look; not for --update-reference)

What is counted: one control cycle as the companion runs it, on the inputs a flight gave it.
``valgrind --tool=callgrind`` counts the x86-64 instructions executed (Ir), which, unlike a
wall-clock time, do not depend on the machine's load: the same code and inputs give the same
count to about 0.01 % run after run (hover, twice at one commit: 4,072,946 and 4,073,331).

Method:

1. Each mode's scenario is flown in one process (``sim.runner.run_scenario``, cycle budget
   off), and every cycle's HIGHRES_IMU, ATTITUDE_QUATERNION and LOCAL_POSITION_NED samples (all
   three at the 200 Hz of the control cycle) are encoded as the autopilot encodes them
   (``firmware_bridge.telemetry.encode_*``) and packed into MAVLink 2 frames, one datagram each;
   the controller flies on those frames parsed and decoded again (float32 fields, integer time
   stamps), as the companion would, and the frames are kept. That flight runs under
   ``valgrind --tool=none``, on the emulated CPU of the counted runs: glibc chooses its libm
   variants by the CPU's features, and one last-bit difference is enough to change the course of
   a descent. So the replay repeats the flight's cycles exactly (its commands are compared with
   the flight's).
2. A fresh process (``valgrind`` with instrumentation off until the count starts) builds a fresh
   :class:`companion.ftc.FaultTolerantController` (cycle budget 0: under valgrind's ~50x
   slowdown a wall-clock budget would cut the NMPC short; the count is the unbounded cycle),
   and replays the frames through the companion's own path, cycle by cycle:
   :class:`firmware_bridge.link.MavlinkLink` ``recv`` (pymavlink's MAVLink 2 parser, over an
   in-memory transport: one datagram per message), ``firmware_bridge.telemetry.decode``,
   :class:`firmware_bridge.validation.TelemetryValidator` and
   :class:`firmware_bridge.consistency.ConsistencyChecker`, ``companion.gap_prediction.ImuHistory``, the
   controller's ``cycle`` (what the companion loop calls: ``update`` and the cycle's report),
   then :class:`firmware_bridge.motors.ThrustModel` ``command``,
   ``firmware_bridge.motors.actuator_message`` (SET_ACTUATOR_CONTROL_TARGET) and the link's
   ``send`` (pymavlink's packing). It replays the flight from its first cycle: the cycles before
   the mode's window (the fault, its diagnosis) run uncounted; the count covers the window.
3. Two runs per mode, of N and 2N counted cycles from the same start; (count(2N) - count(N)) / N
   is the cost per cycle of the window's second half, with everything paid once (imports, first
   calls, the interpreter's warm-up, toggling the count) cancelled. N = 200 (1 s of flight at
   200 Hz) by default; ``--jobs`` valgrind runs at once (2). The whole benchmark takes about 5
   minutes on an idle 2-core machine (each valgrind run ~20 s of start-up, uncounted, and
   ~50 ms per counted cycle; the recording flights ~40 s each), longer when the cores are shared
   (10 minutes at a load of 6 on 2 cores).

Modes (each a row): ``hover``: healthy hover with sensor noise (hover_healthy_noisy, from 2 s);
``partial``: the paper's Fig. 4 scenario after its first fault (fig4, rotor 1 at 60 %, from
5 s); ``rotor_loss``: rotor 1 lost (rotor_loss_1, from 1.5 s), the planned manoeuvre into the
relaxed hover flown by its LQR, the NMPC idle; ``descent``: the front pair at 10 % (the
descent_front_pair scenario, no hover equilibrium: the controlled emergency descent), flown from
15 m instead of 5 m so that the 2N cycles fit between the descent's start and the touchdown,
from 1.15 s. Each mode states the share of its counted cycles flown as intended (NMPC accepted,
manoeuvre, descent) and how far the replayed commands are from the flight's.

Split (callgrind's inclusive cost per function): the replay calls each part through a marker,
a C function of a small extension module compiled for this benchmark (into the build cache,
``companion.build``); a marker's inclusive cost is everything executed under it. Buckets:

* ``parse``: ``MavlinkLink.recv`` (pymavlink's parser, the link's source checks) and
  ``telemetry.decode``, for the cycle's three messages (marker ``ftc_cc_parse``);
* ``checks``: ``TelemetryValidator.check`` and ``ConsistencyChecker.check`` (and its
  ``pop_reports``) of the three decoded samples (``ftc_cc_checks``);
* ``diagnosis``: ``FaultDiagnosis.update`` (``ftc_cc_diagnosis``);
* ``disturbance``: ``DisturbanceObserver.update`` (``ftc_cc_disturbance``);
* ``table``: ``ReferenceTable.query``, the equilibrium table (``ftc_cc_table``);
* ``nmpc``: ``NmpcController.update`` and ``reset``, the Python wrapper and the compiled
  C/GMRES call under it (``ftc_cc_nmpc``);
* ``lqr``: ``EquilibriumLqr.design`` and ``command`` (the degraded mode's LQR, its designs
  kept ready every cycle) and ``TransitionTracker.start`` and ``command`` (the planned
  rotor-loss manoeuvre) (``ftc_cc_lqr``);
* ``encode``: ``ThrustModel.command``, ``actuator_message`` and ``MavlinkLink.send``
  (``ftc_cc_encode``);
* ``glue``: everything else counted: the rest of ``FaultTolerantController.cycle`` and
  ``update`` (state assembly, the lag model, references, descent and manoeuvre logic, the
  cycle's record and report), ``ImuHistory.carried``,
  the replay loop and the markers' own calls (a few hundred instructions per call).

No marker runs inside another (the module counts nested calls; the run fails if any).

``controller``: the total without the bridge's share (parse, checks, encode), i.e. the cycle of the
controller as an in-process flight runs it (``sim.runner`` hands it the samples directly), the
replay loop's own instructions in glue included.

Raspberry Pi 4 estimate: ms per cycle = instructions / (IPC x clock), against the 5 ms period.
Assumptions, stated, not measured: the Pi 4's BCM2711 has four Arm Cortex-A72 cores at 1.5 GHz
(1.8 GHz on later boards and firmware); the Cortex-A72 is a 3-wide out-of-order core (Arm's
Cortex-A72 technical reference manual), so 3 instructions per clock is its ceiling and 1.5 a
good compiled loop's; interpreted CPython, branchy and memory-bound, sits near the low end of
0.6-1.5. The band: ``pi4_ms_per_cycle_low`` = instructions / (1.5 x 1.8 GHz), the fast end,
``pi4_ms_per_cycle_high`` = instructions / (0.6 x 1.5 GHz), the slow end. The count is of x86-64
instructions: it is a proxy for the aarch64 count (the same interpreter and C compiled for
aarch64 execute a similar number, not the same), so the band is an estimate, not a measurement.
Where the slow end passes the period, the companion's wall-clock cycle budget
(``cycle_budget_fraction``) would cut the NMPC's iterations short on the Pi; the count is the
cycle without that cut.
The x86 wall time per cycle of the same replay without valgrind is reported too, for scale only
(a shared machine's wall clock).

Reference: benchmarks/reference/cycle_cost.json holds the counts per mode with the commit they
were measured at (``--update-reference`` rewrites it). Every run prints each mode's ratio to
it; a mode over the reference by more than 10 % prints a WARNING line, and with ``--check``
the benchmark exits 1. The last line is one JSON object of the figures.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime as dt
import functools
import gc
import importlib.machinery
import importlib.util
import json
import math
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import harness

ROOT = harness.measure_this_checkout()  # this checkout's packages are the ones measured (the child's PYTHONPATH says the same)
REFERENCE = ROOT / "benchmarks" / "reference" / "cycle_cost.json"
PERIOD_S = 0.005
DEFAULT_CYCLES = 200
TOLERANCE = 0.10  # a mode's count over the reference by more than this fraction is a regression
IPC_BAND = (0.6, 1.5)  # instructions per clock of a Cortex-A72 running this code: low (interpreted) .. high
CLOCK_BAND_HZ = (1.5e9, 1.8e9)  # Raspberry Pi 4: 1.5 GHz, 1.8 GHz on later boards
#: single-threaded BLAS: numpy's threads would be counted (and differ) otherwise
THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
BUCKETS = ("parse", "checks", "diagnosis", "disturbance", "table", "nmpc", "lqr", "encode")
SPLIT = (*BUCKETS, "glue")
BRIDGE = ("parse", "checks", "encode")  # not in an in-process flight's cycle


def controller_instructions(split: dict) -> float:
    """The cycle's instructions without the bridge's buckets (module docstring: ``controller``)."""
    return split["total"] - sum(split[b] for b in BRIDGE)
MARKER_PREFIX = "ftc_cc_"
REPLAY_MARKER = MARKER_PREFIX + "replay"


@dataclasses.dataclass(frozen=True)
class Mode:
    """One row: the scenario flown and where its counted window starts (s of flight)."""

    name: str
    scenario: str
    window_start_s: float
    description: str
    intended: str  # what the counted cycles should fly: "nmpc", "manoeuvre" or "descent"
    initial_z_m: float | None = None  # the scenario flown from this height instead of its own (m)


MODES = (
    Mode("hover", "hover_healthy_noisy", 2.0, "healthy hover, sensor noise", "nmpc"),
    Mode("partial", "fig4", 5.0, "Fig. 4 after its first fault: rotor 1 at 60 %", "nmpc"),
    Mode("rotor_loss", "rotor_loss_1", 1.5, "rotor 1 lost: the planned manoeuvre (LQR)", "manoeuvre"),
    Mode("descent", "descent_front_pair", 1.15, "rotors 1, 3 at 10 %, no hover: emergency descent (from 15 m)",
         "descent", initial_z_m=15.0),
)

# --------------------------------------------------------------------------- the markers
MARKER_SOURCE = r"""
/* ftc_cc_marks: markers for callgrind (benchmarks/cycle_cost.py). Each ftc_cc_<bucket>(f, *args, **kw)
   calls f(*args, **kw); callgrind's inclusive cost of ftc_cc_<bucket> is what that call executed.
   start() switches callgrind's instrumentation on (a no-op outside valgrind). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#ifdef FTC_CC_HAVE_CALLGRIND
#include <valgrind/callgrind.h>
#else /* without valgrind's headers the markers still call through (the unit tests); nothing is counted */
#define CALLGRIND_START_INSTRUMENTATION do { } while (0)
#define RUNNING_ON_VALGRIND 0
#endif

static long depth = 0, nested = 0;

/* bucket: 1 for the buckets (which must not run inside one another), 0 for the replay around them */
static PyObject *call(PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames, int bucket) {
    if (nargs < 1) {
        PyErr_SetString(PyExc_TypeError, "a marker needs the callable to call");
        return NULL;
    }
    if (bucket && depth > 0) nested++;
    depth += bucket;
    PyObject *r = PyObject_Vectorcall(args[0], args + 1, (size_t)(nargs - 1), kwnames);
    depth -= bucket;
    return r;
}

#define MARKER(name, bucket) \
    __attribute__((noinline)) PyObject *ftc_cc_##name(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kw) { \
        PyObject *r = call(args, nargs, kw, bucket); \
        __asm__ volatile("" ::: "memory"); /* no tail call: the call stays under this function */ \
        return r; \
    }

MARKER(replay, 0)
MARKER(parse, 1)
MARKER(checks, 1)
MARKER(diagnosis, 1)
MARKER(disturbance, 1)
MARKER(table, 1)
MARKER(nmpc, 1)
MARKER(lqr, 1)
MARKER(encode, 1)

static PyObject *start(PyObject *self, PyObject *unused) {
    CALLGRIND_START_INSTRUMENTATION;
    Py_RETURN_NONE;
}

static PyObject *nested_calls(PyObject *self, PyObject *unused) { return PyLong_FromLong(nested); }

static PyObject *on_valgrind(PyObject *self, PyObject *unused) { return PyBool_FromLong(RUNNING_ON_VALGRIND); }

static PyObject *has_callgrind(PyObject *self, PyObject *unused) {
#ifdef FTC_CC_HAVE_CALLGRIND
    Py_RETURN_TRUE;
#else
    Py_RETURN_FALSE;
#endif
}

#define ENTRY(name) {#name, (PyCFunction)(void (*)(void))ftc_cc_##name, METH_FASTCALL | METH_KEYWORDS, "call f(*args, **kw) under ftc_cc_" #name}

static PyMethodDef methods[] = {
    ENTRY(replay), ENTRY(parse), ENTRY(checks), ENTRY(diagnosis), ENTRY(disturbance), ENTRY(table), ENTRY(nmpc), ENTRY(lqr), ENTRY(encode),
    {"start", start, METH_NOARGS, "switch callgrind's instrumentation on"},
    {"nested", nested_calls, METH_NOARGS, "how many marker calls ran inside another"},
    {"on_valgrind", on_valgrind, METH_NOARGS, "whether this process runs under valgrind"},
    {"has_callgrind", has_callgrind, METH_NOARGS, "whether the module was built with valgrind's callgrind.h"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "ftc_cc_marks", NULL, -1, methods};

PyMODINIT_FUNC PyInit_ftc_cc_marks(void) { return PyModule_Create(&module); }
"""


def callgrind_header() -> Path | None:
    """valgrind/callgrind.h beside the installed valgrind (or in /usr/include), None if absent."""
    candidates = [Path("/usr/include"), Path("/usr/local/include")]
    valgrind = shutil.which("valgrind")
    if valgrind:
        candidates.insert(0, Path(valgrind).resolve().parent.parent / "include")
    return next((c / "valgrind" / "callgrind.h" for c in candidates if (c / "valgrind" / "callgrind.h").is_file()), None)


def load_markers():
    """Compile (or load from the build cache) and import the marker module (with valgrind's
    client requests when its headers are installed, else markers that only call through)."""
    from companion.build import build_library

    include = sysconfig.get_paths()["include"]
    header = callgrind_header()
    flags = ["-I", include, "-O1", "-fno-optimize-sibling-calls", "-std=gnu11"]
    if header is not None:
        flags += ["-I", str(header.parent.parent), "-DFTC_CC_HAVE_CALLGRIND=1"]
    build = build_library("ftc_cc_marks", {"ftc_cc_marks.c": MARKER_SOURCE}, kind="benchmarks", extra_flags=flags,
                          key={"python": sys.version, "python_include": include, "callgrind_h": str(header)})
    loader = importlib.machinery.ExtensionFileLoader("ftc_cc_marks", str(build.library))
    spec = importlib.util.spec_from_file_location("ftc_cc_marks", build.library, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


# --------------------------------------------------------------------------- callgrind output
@dataclasses.dataclass(frozen=True)
class Profile:
    """A callgrind.out file's figures: event names, totals and per-function self and inclusive
    costs (instructions, for event Ir), summed over every block of the function."""

    events: tuple[str, ...]
    totals: tuple[int, ...]
    self_cost: dict
    inclusive: dict

    def total(self, event: str = "Ir") -> int:
        return self.totals[self.events.index(event)]

    def inclusive_of(self, function: str, event: str = "Ir") -> int:
        costs = self.inclusive.get(function)
        return 0 if costs is None else costs[self.events.index(event)]


_NAME = re.compile(r"^\((\d+)\)(?:\s+(.*))?$")
_SPACES = {"fn": "fn", "cfn": "fn", "cfi": "fl", "cfl": "fl", "fl": "fl", "fi": "fl", "fe": "fl", "ob": "ob", "cob": "ob"}


def parse_callgrind(text: str) -> Profile:
    """Parse callgrind's output format (compressed names and positions or not).

    A function's self cost is the sum of its cost lines; its inclusive cost adds the cost line
    after each ``calls=`` line in its blocks (the inclusive cost of that call). A recursive
    function's inclusive cost counts its nested calls twice; the markers are not recursive.
    """
    events: tuple[str, ...] = ()
    totals = None
    positions = 1
    names = {"fn": {}, "fl": {}, "ob": {}}
    self_cost: dict[str, list[int]] = {}
    inclusive: dict[str, list[int]] = {}
    fn = None
    call_pending = False

    def resolve(space: str, value: str) -> str:
        m = _NAME.match(value.strip())
        if not m:
            return value.strip()
        ident, name = m.group(1), m.group(2)
        if name is not None:
            names[space][ident] = name
            return name
        return names[space].get(ident, f"({ident})")

    def costs(fields: list[str]) -> list[int]:
        values = [int(v) for v in fields[positions:]]
        return values + [0] * (len(events) - len(values))

    def add(table: dict, key: str, values: list[int]) -> None:
        row = table.setdefault(key, [0] * len(events))
        for i, v in enumerate(values[: len(events)]):
            row[i] += v

    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        head = line[0]
        if head.isdigit() or head in "+-*":
            if fn is None:
                continue
            values = costs(line.split())
            if call_pending:
                add(inclusive, fn, values)
                call_pending = False
            else:
                add(self_cost, fn, values)
                add(inclusive, fn, values)
            continue
        key, sep, value = line.partition("=")
        if sep and key in _SPACES:
            name = resolve(_SPACES[key], value)
            if key == "fn":
                fn = name
                self_cost.setdefault(fn, [0] * len(events))
                inclusive.setdefault(fn, [0] * len(events))
            continue
        if sep and key == "calls":
            call_pending = True
            continue
        if sep and key in ("jump", "jcnd"):
            continue
        key, sep, value = line.partition(":")
        if not sep:
            continue
        if key == "events":
            events = tuple(value.split())
        elif key == "positions":
            positions = len(value.split())
        elif key in ("totals", "summary") and (totals is None or key == "totals"):
            totals = tuple(int(v) for v in value.split())
    if not events:
        raise ValueError("not a callgrind output: no 'events:' line")
    if totals is None:
        totals = tuple(sum(row[i] for row in self_cost.values()) for i in range(len(events)))
    totals = tuple(totals) + (0,) * (len(events) - len(totals))
    return Profile(events, totals, {k: tuple(v) for k, v in self_cost.items()}, {k: tuple(v) for k, v in inclusive.items()})


def bucket_split(profile: Profile, event: str = "Ir") -> dict[str, int]:
    """Instructions per bucket (:data:`BUCKETS` from their markers' inclusive costs) and ``glue``,
    the rest of the total; plus ``total``."""
    split = {b: profile.inclusive_of(MARKER_PREFIX + b, event) for b in BUCKETS}
    total = profile.total(event)
    split["glue"] = total - sum(split.values())
    split["total"] = total
    return split


def per_cycle(short: dict[str, int], long: dict[str, int], cycles: int) -> dict[str, float]:
    """(long - short) / cycles for each key: the cost of one cycle of the longer run's extra cycles."""
    return {k: (long[k] - short[k]) / cycles for k in short}


# --------------------------------------------------------------------------- estimate and reference
def pi4_ms(instructions: float, ipc: float, clock_hz: float) -> float:
    """Milliseconds for ``instructions`` at ``ipc`` instructions per clock and ``clock_hz``."""
    if not (ipc > 0 and clock_hz > 0):
        raise ValueError(f"ipc and clock must be > 0, got {ipc}, {clock_hz}")
    return instructions / (ipc * clock_hz) * 1e3


def pi4_band(instructions: float) -> tuple[float, float]:
    """(fast end, slow end) of the Pi 4 estimate (ms): highest IPC at the highest clock, lowest at the lowest."""
    return (pi4_ms(instructions, IPC_BAND[1], CLOCK_BAND_HZ[1]), pi4_ms(instructions, IPC_BAND[0], CLOCK_BAND_HZ[0]))


def compare(measured: dict[str, float], reference: dict[str, float], tolerance: float = TOLERANCE) -> dict[str, dict]:
    """Each mode's ratio measured / reference, and whether it exceeds 1 + tolerance (None: no reference)."""
    out = {}
    for mode, count in measured.items():
        ref = reference.get(mode)
        if ref is None or not ref > 0:
            out[mode] = {"ratio": None, "exceeded": False}
        else:
            ratio = count / ref
            out[mode] = {"ratio": ratio, "exceeded": ratio > 1.0 + tolerance}
    return out


def load_reference(path: Path = REFERENCE) -> dict:
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def reference_counts(reference: dict) -> dict[str, float]:
    return {mode: row["instructions_per_cycle"] for mode, row in reference.get("modes", {}).items()}


# --------------------------------------------------------------------------- recording the inputs
def mode_scenario(mode: Mode):
    """The mode's scenario, flown from ``initial_z_m`` when the mode says so."""
    from sim.scenario import load_scenario

    sc = load_scenario(mode.scenario)
    if mode.initial_z_m is not None:
        x = sc.initial_state.copy()
        x[2] = mode.initial_z_m
        sc = dataclasses.replace(sc, initial_state=x)
    return sc


def record_inputs(mode: Mode, cycles: int, path: Path) -> dict:
    """Fly the mode's scenario to the end of its window; store the frames of every cycle in ``path`` (npz).

    The flight is flown on what the companion receives: each cycle's samples are encoded, packed,
    parsed and decoded (MAVLink's float32 fields, integer time stamps) and carried to the IMU time
    (``ImuHistory.carried``) before the controller sees them, so that the replay of the same frames
    repeats the flight's cycles exactly (a rounding's difference is enough to change the course of
    a descent or a degraded episode)."""
    import numpy as np
    from pymavlink.dialects.v20 import common as mavlink

    from companion.gap_prediction import ImuHistory
    from firmware_bridge import contract, telemetry
    from sim.runner import run_scenario

    sc = mode_scenario(mode)
    end_s = mode.window_start_s + (2 * cycles + 2) * sc.control_period_s
    sc = dataclasses.replace(sc, duration_s=end_s)
    ctrl = _controller(sc.vehicle)
    sender = mavlink.MAVLink(None, srcSystem=contract.AUTOPILOT_SYSTEM_ID, srcComponent=contract.AUTOPILOT_COMPONENT_ID)
    parser = mavlink.MAVLink(None)
    heartbeat = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, mavlink.MAV_STATE_ACTIVE, 3)
    blobs = [bytes(heartbeat.pack(sender))]
    seen = []
    update = ctrl.update
    history = ImuHistory(sc.vehicle.gravity_mps2)

    def received(imu, attitude, position):
        """The controller's command for the samples as the companion gets them; their frames kept."""
        frames = [bytes(m.pack(sender)) for m in (telemetry.encode_highres_imu(imu), telemetry.encode_attitude_quaternion(attitude),
                                                   telemetry.encode_local_position_ned(position))]
        imu, attitude, position = (telemetry.decode(parser.parse_buffer(f)[0]) for f in frames)
        u = update(imu, *history.carried(attitude, position, imu))
        blobs.extend(frames)
        seen.append((imu.time_s, np.array(u, dtype=float)))
        return u

    ctrl.update = received
    run = run_scenario(sc, ctrl)
    start = next((i for i, (t, _) in enumerate(seen) if t >= mode.window_start_s - 1e-9), len(seen))
    if start + 2 * cycles > len(seen):
        raise SystemExit(f"{mode.name}: {sc.name} flew {len(seen)} cycles (touchdown {run.touchdown}); "
                         f"{start + 2 * cycles} needed for 2 x {cycles} cycles from {mode.window_start_s} s")
    offsets = np.cumsum([0] + [len(b) for b in blobs])
    np.savez(path, frames=np.frombuffer(b"".join(blobs), dtype=np.uint8), offsets=offsets,
             commands_n=np.array([u for _, u in seen]), time_s=np.array([t for t, _ in seen]),
             target_m=np.asarray(run.target_position_m, dtype=float), window_start=start)
    return {"recorded_cycles": len(seen), "window_start_cycle": start}


# --------------------------------------------------------------------------- the replay (child process)
class _MemoryTransport:
    """The link's transport without a socket: recorded datagrams in, packed frames out (kept as a count)."""

    datagrams = True
    peer_address = None

    def __init__(self, frames: bytes, offsets):
        self._frames, self._offsets, self._next = frames, offsets, 0
        self._until = 0
        self.sent = 0

    def release(self, count: int) -> None:
        """Make the next ``count`` datagrams receivable (one cycle's, as they arrive)."""
        self._until = min(self._next + count, len(self._offsets) - 1)

    def pin(self, address):
        self.peer_address = address

    def recv(self, timeout_s):
        i = self._next
        if i >= self._until:
            return None
        self._next = i + 1
        return self._frames[self._offsets[i]:self._offsets[i + 1]], ("autopilot", 14580), time.time_ns()

    def send(self, buf) -> bool:
        self.sent += 1
        return True

    def close(self):
        pass


def _wrap_method(cls, name: str, marker) -> None:
    original = getattr(cls, name)

    @functools.wraps(original)
    def marked(self, *args, **kwargs):
        return marker(original, self, *args, **kwargs)

    setattr(cls, name, marked)


def replay_child(inputs: Path, mode_name: str, cycles: int, result: Path) -> None:
    """Replay the recorded flight: cycles before the window uncounted, then ``cycles`` counted under the replay marker."""
    import numpy as np

    from companion.equilibrium_lqr import EquilibriumLqr
    from companion.gap_prediction import ImuHistory
    from companion.rotor_loss.tracker import TransitionTracker
    from firmware_bridge import telemetry
    from firmware_bridge.consistency import ConsistencyChecker
    from firmware_bridge.link import MavlinkLink
    from firmware_bridge.motors import ThrustModel, actuator_message
    from firmware_bridge.samples import AttitudeSample, ImuSample, MeasurementError, PositionSample
    from firmware_bridge.validation import TelemetryValidator

    marks = load_markers()
    mode = next(m for m in MODES if m.name == mode_name)
    sc = mode_scenario(mode)
    data = np.load(inputs)
    frames, offsets = data["frames"].tobytes(), data["offsets"].tolist()
    recorded_u, start = data["commands_n"], int(data["window_start"])
    vehicle = sc.vehicle
    ctrl = _controller(vehicle)
    ctrl.cycle_budget_s = 0.0  # the unbounded cycle (a budget on valgrind's clock would cut the NMPC short)
    # the markers, on the instances built once and on the classes whose instances come and go
    ctrl.diagnosis.update = functools.partial(marks.diagnosis, ctrl.diagnosis.update)
    ctrl.disturbance.update = functools.partial(marks.disturbance, ctrl.disturbance.update)
    ctrl.table.query = functools.partial(marks.table, ctrl.table.query)
    ctrl.nmpc.update = functools.partial(marks.nmpc, ctrl.nmpc.update)
    ctrl.nmpc.reset = functools.partial(marks.nmpc, ctrl.nmpc.reset)
    for cls, names in ((EquilibriumLqr, ("design", "command")), (TransitionTracker, ("start", "command"))):
        for name in names:
            _wrap_method(cls, name, marks.lqr)

    transport = _MemoryTransport(frames, offsets)
    link = MavlinkLink("udpin:127.0.0.1:14540", heartbeat=None)  # no wall-clock heartbeat in the count
    link.connect(transport=transport)
    transport.release(1)
    while link.recv(0.0) is not None:  # the autopilot's HEARTBEAT pins the peer
        pass
    validator = TelemetryValidator()
    checker = ConsistencyChecker(gravity_mps2=vehicle.gravity_mps2)
    thrust_model = ThrustModel(vehicle.thrust_max_n, vehicle.thrust_model_factor)
    history = ImuHistory(vehicle.gravity_mps2)
    state = {"attitude": None, "position": None, "refused": 0, "held": 0}

    def receive():
        """The cycle's messages parsed and decoded: [(sample, message)], refused ones counted."""
        got = []
        while (msg := link.recv(0.0)) is not None:
            try:
                sample = telemetry.decode(msg)
            except telemetry.TelemetryError:
                state["refused"] += 1
                continue
            if sample is not None:
                got.append((sample, msg))
        return got

    def check(got):
        """The bridge's checks of the decoded samples; the IMU sample that starts a cycle (or None)."""
        imu = None
        for sample, msg in got:
            try:
                validator.check(sample)
                checker.check(sample)
            except telemetry.TelemetryError:
                state["refused"] += 1
                continue
            finally:
                checker.pop_reports()
            if isinstance(sample, AttitudeSample):
                state["attitude"] = sample
            elif isinstance(sample, PositionSample):
                state["position"] = sample
            elif isinstance(sample, ImuSample):
                imu = (sample, msg.time_usec)
        return imu

    def send(thrust, time_usec):
        link.send(actuator_message(thrust_model.command(thrust), time_usec))

    def control(imu, attitude, position):  # the companion loop's call: update and the cycle's report
        return ctrl.cycle(imu, attitude, position)[0]
    commands, ends = [], []
    flown = {"nmpc": [], "manoeuvre": [], "descent": [], "degraded": []}  # per counted cycle, 0 or 1

    def cycles_from(first: int, last: int, counted: bool) -> None:
        for k in range(first, last):
            transport.release(3)
            got = marks.checks(check, marks.parse(receive))
            if got is None or state["attitude"] is None or state["position"] is None:
                state["held"] += 1
                continue
            imu, time_usec = got
            if k == 0:
                ctrl.engage(data["target_m"])
            try:
                u = control(imu, *history.carried(state["attitude"], state["position"], imu))
            except MeasurementError:
                state["held"] += 1
                continue
            marks.encode(send, u, time_usec)
            if counted:
                ends.append(time.perf_counter())
                commands.append(u)
                flown["manoeuvre"].append(int(ctrl.manoeuvre is not None))
                flown["descent"].append(int(ctrl.descent is not None))
                flown["degraded"].append(int(ctrl.degraded))
                flown["nmpc"].append(int(ctrl.manoeuvre is None and not (ctrl.nmpc.last is not None and ctrl.nmpc.last.unsolved)))

    cycles_from(0, start, counted=False)
    gc.collect()
    gc.freeze()  # as the companion does before its loop
    marks.start()
    wall = time.perf_counter()
    marks.replay(cycles_from, start, start + cycles, True)
    wall = time.perf_counter() - wall
    u = np.array(commands)
    result.write_text(json.dumps({
        "mode": mode_name,
        "cycles": cycles,
        "counted_cycles": len(commands),
        "on_valgrind": bool(marks.on_valgrind()),
        "nested_marker_calls": marks.nested(),
        "refused_samples": state["refused"],
        "cycles_without_command": state["held"],
        "frames_sent": transport.sent,
        "flown": flown,
        # per counted cycle: the largest difference of the replayed command from the flight's (N)
        "command_difference_n": np.max(np.abs(u - recorded_u[start:start + len(u)]), axis=1).tolist() if len(u) else [],
        "replay_wall_s": wall,
        "cycle_end_s": ends,  # perf_counter at the end of each counted cycle
    }))


# --------------------------------------------------------------------------- the runs (parent)
#: the GMRES preconditioner every process of this run flies (``--preconditioner``), the packaged
#: solver settings otherwise
PRECONDITIONER = "riccati"


def _solver_arguments() -> list[str]:
    return ["--preconditioner", PRECONDITIONER]


def _controller(vehicle):
    """The proposed controller for ``vehicle``: the packaged solver settings with this run's preconditioner."""
    from companion.config import load_solver
    from companion.ftc import FaultTolerantController

    solver = dataclasses.replace(load_solver(), preconditioner=PRECONDITIONER)
    return FaultTolerantController.build("proposed", vehicle=vehicle, solver=solver, progress=False)


def _child_command(inputs: Path, mode: Mode, cycles: int, result: Path) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--child", str(inputs), "--mode", mode.name,
            "--cycles", str(cycles), "--result", str(result), *_solver_arguments()]


def _environment() -> dict:
    env = dict(os.environ, **THREAD_ENV, PYTHONHASHSEED="0")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def run_counted(inputs: Path, mode: Mode, cycles: int, work: Path) -> dict:
    """One valgrind run of ``cycles`` counted cycles: the child's report and its bucket split (instructions)."""
    tag = f"{mode.name}-{cycles}"
    out, log, result = work / f"callgrind.out.{tag}", work / f"valgrind.{tag}.log", work / f"result.{tag}.json"
    cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", "--collect-atstart=no",
           f"--toggle-collect={REPLAY_MARKER}", f"--callgrind-out-file={out}", f"--log-file={log}",
           *_child_command(inputs, mode, cycles, result)]
    proc = subprocess.run(cmd, env=_environment(), capture_output=True, text=True, check=False)
    if proc.returncode != 0 or not result.exists():
        tail = (log.read_text()[-3000:] if log.exists() else "") + proc.stderr[-3000:]
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{tail}")
    report = json.loads(result.read_text())
    if not report["on_valgrind"]:
        raise RuntimeError(f"{tag}: the replay did not see valgrind (the marker module has no client requests)")
    if report["nested_marker_calls"]:
        raise RuntimeError(f"{tag}: {report['nested_marker_calls']} marker calls ran inside another: the split would count twice")
    profile = parse_callgrind(out.read_text())
    report["split"] = bucket_split(profile)
    report["replay_marker_instructions"] = profile.inclusive_of(REPLAY_MARKER)
    return report


def run_recording(mode: Mode, cycles: int, work: Path) -> tuple[Path, dict]:
    """Record the mode's inputs (:func:`record_inputs`) in a process under ``valgrind --tool=none``: the
    flight then computes on valgrind's emulated CPU, as the counted replays do (glibc chooses its
    libm variants by the CPU's features, and a last-bit difference is enough to change the course of
    a descent), so that they repeat its cycles exactly."""
    inputs, result, log = work / f"inputs.{mode.name}.npz", work / f"recorded.{mode.name}.json", work / f"valgrind.record.{mode.name}.log"
    cmd = ["valgrind", "--tool=none", f"--log-file={log}", sys.executable, str(Path(__file__).resolve()), "--record", str(inputs),
           "--mode", mode.name, "--cycles", str(cycles), "--result", str(result), *_solver_arguments()]
    proc = subprocess.run(cmd, env=_environment(), capture_output=True, text=True, check=False)
    if proc.returncode != 0 or not result.exists():
        tail = (log.read_text()[-3000:] if log.exists() else "") + proc.stderr[-3000:]
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{tail}")
    return inputs, json.loads(result.read_text())


def run_native(inputs: Path, mode: Mode, cycles: int, work: Path) -> dict:
    result = work / f"result.{mode.name}-native.json"
    proc = subprocess.run(_child_command(inputs, mode, cycles, result), env=_environment(), capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"native replay of {mode.name} failed:\n{proc.stderr[-3000:]}")
    return json.loads(result.read_text())


def measure(modes: list[Mode], cycles: int, work: Path, jobs: int) -> list[dict]:
    """Every mode: record its inputs and time their replay natively (one after the other, so that the
    wall clock is not shared with valgrind), then the valgrind runs of N and 2N cycles, ``jobs`` at once."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        recordings = [pool.submit(run_recording, mode, cycles, work) for mode in modes]
        recordings = [r.result() for r in recordings]
    prepared = []
    for mode, (inputs, recorded) in zip(modes, recordings):
        ends = run_native(inputs, mode, 2 * cycles, work)["cycle_end_s"]
        native_us = (ends[-1] - ends[cycles - 1]) / (len(ends) - cycles) * 1e6  # the second half, as counted
        prepared.append((mode, inputs, recorded, native_us))
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        runs = [(pool.submit(run_counted, inputs, mode, cycles, work), pool.submit(run_counted, inputs, mode, 2 * cycles, work))
                for mode, inputs, _, _ in prepared]
        runs = [(a.result(), b.result()) for a, b in runs]
    rows = []
    for (mode, _, recorded, native_us), (short, long) in zip(prepared, runs):
        split = per_cycle(short["split"], long["split"], cycles)
        # the cycles the difference counts: the second half of the longer run's window
        flown = {k: sum(v[cycles:]) / max(1, len(v[cycles:])) for k, v in long["flown"].items()}
        diff = sorted(long["command_difference_n"][cycles:])
        rows.append({"mode": mode, "recorded": recorded, "split": split, "short": short, "long": long, "native_us": native_us,
                     "flown": flown, "command_difference_median_n": diff[len(diff) // 2] if diff else math.nan,
                     "command_difference_max_n": diff[-1] if diff else math.nan})
    return rows


def write_reference(rows: list[dict], cycles: int, path: Path = REFERENCE) -> None:
    sha, dirty = harness.commit()  # the product's code measured (companion, firmware_bridge, sim)
    ref = {
        "description": "instructions per control cycle (callgrind, x86-64), written by python benchmarks/cycle_cost.py --update-reference",
        "commit": sha,
        "uncommitted_changes": dirty,
        "measured_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "cycles_per_run": [cycles, 2 * cycles],
        "modes": {r["mode"].name: {"scenario": r["mode"].scenario, "instructions_per_cycle": round(r["split"]["total"]),
                                   "split_instructions_per_cycle": {k: round(r["split"][k]) for k in SPLIT}} for r in rows},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ref, indent=2) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=DEFAULT_CYCLES, help=f"N: counted cycles of the shorter run (default {DEFAULT_CYCLES})")
    parser.add_argument("--modes", default=",".join(m.name for m in MODES), help="comma-separated modes (default: all)")
    parser.add_argument("--jobs", type=int, default=2, help="valgrind runs at once (default 2)")
    parser.add_argument("--check", action="store_true", help="exit 1 when a mode's count exceeds the reference by more than 10 %%")
    parser.add_argument("--update-reference", action="store_true", help=f"rewrite {REFERENCE.relative_to(ROOT)} with this run's counts")
    parser.add_argument("--keep", type=Path, help="keep the callgrind outputs in this folder")
    parser.add_argument("--preconditioner", choices=("diagonal", "riccati"), default="riccati",
                        help="the NMPC's GMRES preconditioner every run flies (default: riccati, the packaged); "
                             "only the default with --update-reference")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--record", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--mode", help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    global PRECONDITIONER
    PRECONDITIONER = args.preconditioner
    if args.update_reference and PRECONDITIONER != "riccati":
        parser.error("--update-reference measures the packaged solver settings (--preconditioner riccati)")
    if args.child is not None:
        replay_child(args.child, args.mode, args.cycles, args.result)
        return 0
    if args.record is not None:
        mode = next(m for m in MODES if m.name == args.mode)
        args.result.write_text(json.dumps(record_inputs(mode, args.cycles, args.record)))
        return 0
    if shutil.which("valgrind") is None:
        print("cycle_cost: valgrind is not installed (Debian: apt-get install valgrind); nothing measured", file=sys.stderr)
        return 2
    names = [n.strip() for n in args.modes.split(",") if n.strip()]
    unknown = set(names) - {m.name for m in MODES}
    if unknown:
        parser.error(f"unknown modes {sorted(unknown)}; known: {[m.name for m in MODES]}")
    if args.cycles < 10:
        parser.error("--cycles must be at least 10")
    modes = [m for m in MODES if m.name in names]
    if args.update_reference and (len(modes) != len(MODES) or args.cycles != DEFAULT_CYCLES):
        parser.error("--update-reference measures every mode at the default --cycles")
    for key, value in THREAD_ENV.items():
        os.environ.setdefault(key, value)
    if not load_markers().has_callgrind():  # compiled once, before the runs that load it
        print("cycle_cost: valgrind's headers (valgrind/callgrind.h) not found: the count cannot be started; "
              "install valgrind with its headers (Debian: apt-get install valgrind); nothing measured", file=sys.stderr)
        return 2
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cycle-cost-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = measure(modes, args.cycles, work, args.jobs)
    wall = time.perf_counter() - start
    reference = load_reference()
    verdict = compare({r["mode"].name: r["split"]["total"] for r in rows}, reference_counts(reference))
    report(rows, args.cycles, reference, verdict, wall)
    exceeded = [m for m, v in verdict.items() if v["exceeded"]]
    if args.update_reference:
        write_reference(rows, args.cycles)
        print(f"wrote {REFERENCE.relative_to(ROOT)}", file=sys.stderr)
    return 1 if exceeded and args.check else 0


def report(rows: list[dict], cycles: int, reference: dict, verdict: dict, wall_s: float) -> None:
    print(f"instructions per control cycle (callgrind, x86-64): (count({2 * cycles}) - count({cycles})) / {cycles}; "
          f"period {PERIOD_S * 1e3:.0f} ms")
    print(f"Raspberry Pi 4 estimate: instructions / (IPC x clock), IPC {IPC_BAND[0]}-{IPC_BAND[1]}, "
          f"{CLOCK_BAND_HZ[0] / 1e9:.1f}-{CLOCK_BAND_HZ[1] / 1e9:.1f} GHz (x86 counts as a proxy for aarch64)\n")
    head = f"{'mode':<11}{'instr/cycle':>12}" + "".join(f"{b:>12}" for b in SPLIT) + f"{'controller':>12}{'Pi4 ms':>14}{'of 5 ms':>10}{'x86 us':>8}{'vs ref':>8}"
    print(head)
    for r in rows:
        s, name = r["split"], r["mode"].name
        lo, hi = pi4_band(s["total"])
        ratio = verdict[name]["ratio"]
        print(f"{name:<11}{s['total']:>12,.0f}" + "".join(f"{s[b]:>12,.0f}" for b in SPLIT)
              + f"{controller_instructions(s):>12,.0f}" + f"{f'{lo:.2f}-{hi:.2f}':>14}{f'{lo / (PERIOD_S * 1e3):.0%}-{hi / (PERIOD_S * 1e3):.0%}':>10}"
              + f"{r['native_us']:>8.0f}"
              + f"{'-' if ratio is None else f'{ratio:.3f}':>8}")
    print()
    for r in rows:
        m, f = r["mode"], r["flown"]
        print(f"{m.name:<11}{m.scenario} from {m.window_start_s} s: {m.description}; counted cycles: "
              f"NMPC accepted {f['nmpc']:.0%}, manoeuvre {f['manoeuvre']:.0%}, descent {f['descent']:.0%}, "
              f"degraded (LQR) {f['degraded']:.0%}; replayed commands off the flight's by {r['command_difference_median_n']:.2g} N "
              f"(median), {r['command_difference_max_n']:.2g} N (max)")
    ref_commit = reference.get("commit")
    print(f"\nreference: {REFERENCE.relative_to(ROOT)}" + (f" (commit {ref_commit[:10]}, {reference.get('measured_utc')})" if ref_commit else " (none stored)"))
    for r in rows:
        name = r["mode"].name
        v = verdict[name]
        if v["exceeded"]:
            print(f"WARNING: {name}: {r['split']['total']:,.0f} instructions per cycle, {v['ratio']:.3f} x the reference "
                  f"(more than {TOLERANCE:.0%} over)")
    figures = {"cycles_per_run": [cycles, 2 * cycles]}
    for r in rows:
        s, name = r["split"], r["mode"].name
        lo, hi = pi4_band(s["total"])
        figures[f"{name}_instructions_per_cycle"] = round(s["total"])
        for b in SPLIT:
            figures[f"{name}_{b}_instructions_per_cycle"] = round(s[b])
        figures[f"{name}_controller_instructions_per_cycle"] = round(controller_instructions(s))
        figures[f"{name}_pi4_ms_per_cycle_low"] = round(lo, 3)
        figures[f"{name}_pi4_ms_per_cycle_high"] = round(hi, 3)
        figures[f"{name}_pi4_period_fraction_high"] = round(hi / (PERIOD_S * 1e3), 3)
        figures[f"{name}_x86_native_us_per_cycle"] = round(r["native_us"], 1)
        ratio = verdict[name]["ratio"]
        figures[f"{name}_ratio_to_reference"] = None if ratio is None else round(ratio, 4)
        figures[f"{name}_nmpc_accepted_fraction"] = round(r["flown"]["nmpc"], 3)
    figures["preconditioner"] = PRECONDITIONER
    figures["reference_commit"] = reference.get("commit")
    figures["regressions_over_10_percent"] = [m for m, v in verdict.items() if v["exceeded"]]
    figures["wall_s"] = round(wall_s, 1)
    print(json.dumps(figures))


if __name__ == "__main__":
    sys.exit(main())
