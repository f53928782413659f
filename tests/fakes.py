"""Stand-ins that isolate the companion app in unit tests (no sockets), and a recorder of the NMPC's updates."""

from __future__ import annotations

from types import SimpleNamespace

from firmware_bridge.link_protocol import LinkCapabilities, ParameterReadout, named_value_messages, statustext_message
from firmware_bridge.motors import actuator_message


class RecordingLink:
    """A link the app can use (:class:`firmware_bridge.link_protocol.AutopilotLink`): it keeps every message
    sent, as the MAVLink link would send it, from an armed autopilot in offboard mode."""

    url = "recording:"
    capabilities = LinkCapabilities(alerts=True, parameters=True, route="recording")

    def __init__(self):
        self.sent = []
        self.named_values = []
        self.last_arrival_perf_s = 0.0
        self.stats = SimpleNamespace(wrong_source=0, bad_frame=0, unsent=0)
        self.peer = SimpleNamespace(armed=True, offboard=True, heartbeats=1, describe=lambda: "armed offboard")
        self.parameter_names: tuple[str, ...] = ()

    def connect(self):
        return self

    def close(self):
        pass

    def recv(self, timeout_s=0.0):
        return None

    def request_streams(self, rates_hz):
        pass

    def send(self, msg):
        self.sent.append(msg)

    def send_motors(self, controls, time_usec):
        self.send(actuator_message(controls, time_usec))

    def send_alert(self, severity, text):
        self.send(statustext_message(severity, text))

    def send_named_values(self, time_boot_ms, floats, ints):
        """Kept apart from ``sent`` (the commands and alerts): the ground-station view, as it would be sent."""
        self.named_values.extend(named_value_messages(time_boot_ms, floats, ints))

    def read_parameters(self, names):
        self.parameter_names = tuple(names)

    def parameters(self):
        return ParameterReadout({}, self.parameter_names, False)

    def trusted(self, msg):
        return True

    def rejection_counts(self):
        return {"wrong_source": self.stats.wrong_source, "bad_frame": self.stats.bad_frame}

    def commands(self):
        """The SET_ACTUATOR_CONTROL_TARGET messages sent, in order."""
        return [m for m in self.sent if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]


def recorded_updates(controller) -> list:
    """The :class:`companion.nmpc.UpdateInfo` of every NMPC update ``controller`` (a
    :class:`companion.ftc.FaultTolerantController`) makes from now on, in a list that fills as it flies."""
    updates = []
    update = controller.nmpc.update

    def recorded(*args, **kwargs):
        u = update(*args, **kwargs)
        updates.append(controller.nmpc.last)
        return u

    controller.nmpc.update = recorded
    return updates
