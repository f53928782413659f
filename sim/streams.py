"""When the autopilot samples each telemetry stream: a rate and a jitter per message.

The mock autopilot (lockstep and real time) and the one-process runner read the same
schedule, so both fly the same sample times. Times are integer microseconds of the
autopilot's clock, as HIGHRES_IMU stamps them; ATTITUDE_QUATERNION and LOCAL_POSITION_NED
are stamped in whole milliseconds (``time_boot_ms``), so their samples are taken on the
millisecond and the stamp is the sample's true time.
"""

from __future__ import annotations

import numpy as np

from firmware_bridge.contract import TELEMETRY_MESSAGES

__all__ = ["TelemetrySchedule", "SAMPLING_ORDER"]

SAMPLING_ORDER = ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
"""The order in which samples due at the same time draw their sensor noise (the seeded sequence)."""

_RESOLUTION_US = {"HIGHRES_IMU": 1, "ATTITUDE_QUATERNION": 1000, "LOCAL_POSITION_NED": 1000}


class _Stream:
    def __init__(self, name: str, rate_hz: float, jitter_s: float, rng: np.random.Generator, start_us: int):
        self.name = name
        self.jitter_s = jitter_s
        self.rng = rng
        self.resolution_us = _RESOLUTION_US[name]
        self.last_us: int | None = None
        self.restart(rate_hz, start_us)

    def restart(self, rate_hz: float, start_us: int) -> None:
        """Sample at ``rate_hz`` (0: stop) on a grid starting at ``start_us``."""
        self.rate_hz = float(rate_hz)
        self.base_us = int(start_us)
        self.k = 0
        self.next_us = self._time(0) if self.rate_hz > 0 else None

    def _time(self, k: int) -> int:
        nominal_us = self.base_us + round(k * 1e6 / self.rate_hz)
        if self.jitter_s > 0.0:
            nominal_us += round(self.rng.uniform(-self.jitter_s, self.jitter_s) * 1e6)
        r = self.resolution_us
        floor_us = 0 if self.last_us is None else self.last_us + r  # strictly increasing, never before 0
        return max(round(nominal_us / r) * r, floor_us)

    def advance(self) -> None:
        self.last_us = self.next_us
        self.k += 1
        self.next_us = self._time(self.k)


class TelemetrySchedule:
    """Sample times (integer microseconds) of each telemetry stream.

    Args:
        rates_hz: message name -> rate (Hz; 0 or missing: not streamed).
        jitter_s: uniform offset in [-jitter_s, +jitter_s] added to each nominal sample time.
        seed: the scenario seed; each stream draws its jitter from its own generator.
    """

    def __init__(self, rates_hz: dict, jitter_s: float = 0.0, seed: int = 0):
        self.jitter_s = float(jitter_s)
        self._streams = {
            name: _Stream(name, float(rates_hz.get(name, 0.0)), self.jitter_s, np.random.default_rng((seed, 0x5EED, i)), 0)
            for i, name in enumerate(TELEMETRY_MESSAGES)
        }

    @classmethod
    def for_scenario(cls, scenario, rates_hz: dict | None = None) -> TelemetrySchedule:
        """The schedule of ``scenario`` (its lockstep rates unless ``rates_hz`` is given)."""
        rates = scenario.stream_rates_hz if rates_hz is None else rates_hz
        return cls(rates, scenario.telemetry.jitter_s, scenario.seed)

    def rate_hz(self, name: str) -> float:
        """The nominal rate of ``name`` (Hz)."""
        return self._streams[name].rate_hz

    def next_us(self) -> int | None:
        """The earliest next sample time over all streams (us), None when nothing streams."""
        times = [s.next_us for s in self._streams.values() if s.next_us is not None]
        return min(times) if times else None

    def pop_due(self, now_us: int) -> tuple[str, ...]:
        """The messages due at or before ``now_us``, in :data:`SAMPLING_ORDER`; advances each past it."""
        due = []
        for name in SAMPLING_ORDER:
            s = self._streams[name]
            if s.next_us is not None and s.next_us <= now_us:
                due.append(name)
                while s.next_us is not None and s.next_us <= now_us:
                    s.advance()
        return tuple(due)

    def set_rate(self, name: str, rate_hz: float, now_us: int) -> None:
        """Change the rate of ``name`` from ``now_us`` on (the first new sample one interval later)."""
        s = self._streams[name]
        if rate_hz == s.rate_hz:
            return
        s.restart(rate_hz, now_us)
        if s.next_us is not None and s.next_us <= now_us:
            s.advance()
