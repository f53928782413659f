"""Stand-ins that isolate the companion app in unit tests (no sockets)."""

from __future__ import annotations

from types import SimpleNamespace


class RecordingLink:
    """A link the app can use: it keeps every message sent, from an armed autopilot in offboard mode."""

    def __init__(self):
        self.sent = []
        self.last_arrival_perf_s = 0.0
        self.stats = SimpleNamespace(wrong_source=0, bad_frame=0)
        self.peer = SimpleNamespace(armed=True, offboard=True, heartbeats=1, describe=lambda: "armed offboard")
        self.signing = None

    def send(self, msg):
        self.sent.append(msg)

    def commands(self):
        """The SET_ACTUATOR_CONTROL_TARGET messages sent, in order."""
        return [m for m in self.sent if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]
