"""The ground-station view: m_hat per rotor, the equilibrium's class and the mode as NAMED_VALUE_FLOAT /
NAMED_VALUE_INT at 4 Hz and the controller's events as STATUSTEXT, received by a pymavlink peer (a
third-party MAVLink client, playing the autopilot) from the companion process' loop flying in process
over loopback UDP, in lockstep."""

import io
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.announcer import EQUILIBRIUM_CODES, GROUND_MHAT_NAMES, MODE_CODES
from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from companion.controller import CycleReport, FaultDiagnosed, Mode, SolverHealth
from firmware_bridge import contract, telemetry
from firmware_bridge.link import free_udp_port
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample

VEHICLE = load_vehicle()
PERIOD = 0.005
FAULT_S = 0.5


class _FaultAtHalfSecond:
    """Hover thrust; reports rotor 1 at m_hat 0.6 from FAULT_S on (the fault event once), class 'a' then 'b'."""

    def engage(self, position_m, keep_diagnosis=False):
        pass

    def after_command(self):
        pass

    def cycle(self, imu, attitude, position, inputs):
        t = imu.time_s
        faulty = t >= FAULT_S - 1e-9
        events = (FaultDiagnosed(t, 1, 0.6),) if faulty and t < FAULT_S + PERIOD / 2 else ()
        report = CycleReport(t, Mode.NMPC, m_hat=(0.6 if faulty else 1.0, 1.0, 1.0, 1.0), mass_kg=VEHICLE.mass_kg,
                             equilibrium="b" if faulty else "a", solver=SolverHealth(active=True), events=events)
        return np.full(4, VEHICLE.hover_thrust_n), report


def test_a_pymavlink_peer_receives_m_hat_the_class_and_the_mode_at_4_hz_and_the_fault_as_statustext():
    port = free_udp_port()
    settings = AppSettings(vehicle=VEHICLE, connect_url=f"udpin:127.0.0.1:{port}", engage_immediately=True, lockstep=True,
                           status_period_s=0.0, min_imu_rate_hz=0.0, read_failsafe_params=False, max_duration_s=20.0)
    app = CompanionApp(settings, _FaultAtHalfSecond(), out=io.StringIO())
    loop = threading.Thread(target=app.run, daemon=True)
    loop.start()
    for _ in range(500):  # until the companion has bound its port (UDP sent before that is lost)
        if app.link.is_open:
            break
        loop.join(0.01)
    assert app.link.is_open
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=contract.AUTOPILOT_SYSTEM_ID,
                                      source_component=contract.AUTOPILOT_COMPONENT_ID, dialect="common")
    heard = []
    try:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        custom = contract.px4_custom_mode(contract.PX4_MAIN_MODE_OFFBOARD, 0)
        answered = 0
        for k in range(1, 301):  # 1.5 s of the autopilot's clock, each sample answered before the next (lockstep)
            t = k * PERIOD
            assert loop.is_alive(), f"the companion's loop stopped before sample {k}"
            if k % 40 == 1:
                peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, custom, mavlink.MAV_STATE_ACTIVE)
            for msg in (telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 1.0]), np.zeros(3))),
                        telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
                        telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, VEHICLE.gravity_mps2]), np.zeros(3)))):
                peer.mav.send(msg)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                msg = peer.recv_match(blocking=True, timeout=0.05)
                if msg is None:
                    continue
                heard.append(msg)
                if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and msg.time_usec == round(t * 1e6):
                    answered += 1
                    break
        assert answered >= 295  # the first samples may arrive before the link has pinned the autopilot
        while (msg := peer.recv_match(blocking=True, timeout=0.2)) is not None:
            heard.append(msg)
    finally:
        app.stop()
        loop.join(5.0)
        peer.close()
    floats = [m for m in heard if m.get_type() == "NAMED_VALUE_FLOAT"]
    ints = [m for m in heard if m.get_type() == "NAMED_VALUE_INT"]
    assert {m.name for m in floats} == set(GROUND_MHAT_NAMES) and {m.name for m in ints} == {"FTC_EQ", "FTC_MODE"}
    assert all(len(m.name) <= 10 for m in floats + ints)
    stamps = sorted({m.time_boot_ms for m in floats if m.name == "FTC_MHAT1"})
    gaps_s = np.diff(stamps) / 1e3
    assert len(stamps) >= 5 and np.all(gaps_s == pytest.approx(0.25, abs=PERIOD))  # 4 Hz, within 2..5 Hz
    mhat1 = {m.time_boot_ms: m.value for m in floats if m.name == "FTC_MHAT1"}
    eq = {m.time_boot_ms: m.value for m in ints if m.name == "FTC_EQ"}
    for stamp, value in mhat1.items():
        faulty = stamp >= FAULT_S * 1e3
        assert value == pytest.approx(0.6 if faulty else 1.0)
        assert eq[stamp] == EQUILIBRIUM_CODES["b" if faulty else "a"]
    assert any(s >= FAULT_S * 1e3 for s in mhat1) and any(s < FAULT_S * 1e3 for s in mhat1)
    assert {m.value for m in ints if m.name == "FTC_MODE"} == {MODE_CODES[Mode.NMPC]}
    assert all(m.value == pytest.approx(1.0) for m in floats if m.name != "FTC_MHAT1")
    texts = [(m.severity, m.text) for m in heard if m.get_type() == "STATUSTEXT"]
    assert texts == [(mavlink.MAV_SEVERITY_WARNING, "FTC FAULT ROTOR 1 m=0.60 t=0.5s")]
