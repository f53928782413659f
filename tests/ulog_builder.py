"""Minimal ULog files for tests, written per the ULog specification (PX4 docs, "ULog File Format").

pyulog 1.x writes a ULog only back from one it parsed, so a synthetic log is built here:
the 16-byte header, a flag-bits message, one format ('F') message per topic, parameters
('P'), info ('I'), then subscriptions ('A') and data ('D') in time order. Fields are packed
without padding, as the format says.
"""

import struct

_TYPES = {"uint64_t": "Q", "uint32_t": "I", "int32_t": "i", "float": "f", "uint8_t": "B", "int8_t": "b", "bool": "?"}


def _message(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


class ULogBuilder:
    """Add parameters and topics, then :meth:`write`. A topic's fields: ``[(type, name, count), ...]``
    with count 1 for a scalar; the first field must be ``uint64_t timestamp`` (microseconds)."""

    def __init__(self, start_us: int = 1_000_000):
        self.start_us = start_us
        self.parameters: dict = {}
        self.info: dict = {}
        self.topics: dict = {}
        self.samples: list = []  # (timestamp, topic, values)

    def parameter(self, name: str, value) -> None:
        self.parameters[name] = value

    def topic(self, name: str, fields) -> None:
        assert fields[0][:2] == ("uint64_t", "timestamp")
        self.topics[name] = list(fields)

    def sample(self, name: str, timestamp_us: int, **values) -> None:
        """One sample; array fields as sequences, missing fields are 0."""
        self.samples.append((int(timestamp_us), name, values))

    def _pack(self, name, timestamp, values) -> bytes:
        out = b""
        for typ, field, count in self.topics[name]:
            v = timestamp if field == "timestamp" else values.get(field, 0 if count == 1 else [0] * count)
            vals = [v] if count == 1 else list(v)
            assert len(vals) == count, (name, field)
            out += struct.pack("<" + _TYPES[typ] * count, *vals)
        return out

    def write(self, path) -> None:
        blob = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", self.start_us))
        blob += _message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
        for name, fields in self.topics.items():
            spec = "".join(f"{t}{'' if c == 1 else f'[{c}]'} {f};" for t, f, c in fields)
            blob += _message("F", f"{name}:{spec}".encode())
        for key, value in self.info.items():
            k = f"char[{len(value)}] {key}".encode()
            blob += _message("I", bytes([len(k)]) + k + value.encode())
        for key, value in self.parameters.items():
            typ, fmt = ("int32_t", "<i") if isinstance(value, int) else ("float", "<f")
            k = f"{typ} {key}".encode()
            blob += _message("P", bytes([len(k)]) + k + struct.pack(fmt, value))
        ids = {name: i for i, name in enumerate(self.topics)}
        for name, i in ids.items():
            blob += _message("A", struct.pack("<BH", 0, i) + name.encode())
        for timestamp, name, values in sorted(self.samples, key=lambda s: s[0]):
            blob += _message("D", struct.pack("<H", ids[name]) + self._pack(name, timestamp, values))
        with open(path, "wb") as fh:
            fh.write(bytes(blob))


SENSOR_COMBINED = [("uint64_t", "timestamp", 1), ("float", "gyro_rad", 3), ("float", "accelerometer_m_s2", 3)]
VEHICLE_ATTITUDE = [("uint64_t", "timestamp", 1), ("float", "q", 4)]
LOCAL_POSITION = [("uint64_t", "timestamp", 1)] + [("float", k, 1) for k in ("x", "y", "z", "vx", "vy", "vz")]
ACTUATOR_OUTPUTS = [("uint64_t", "timestamp", 1), ("uint32_t", "noutputs", 1), ("float", "output", 16)]
ACTUATOR_CONTROLS = [("uint64_t", "timestamp", 1), ("float", "control", 8)]


def hover_log(path, outputs_of, parameters, seconds=4.0, rate_hz=100.0, thrust_of=None, height_of=None):
    """A level vehicle at rest in the air: IMU reads +g up (FRD -g), attitude level, position
    ``height_of(t)`` m up (default 2), PWM outputs ``outputs_of(t)`` (16 values, us) and, when
    ``thrust_of`` is given, ``actuator_controls_0[3] = thrust_of(t)``."""
    b = ULogBuilder()
    for name, value in parameters.items():
        b.parameter(name, value)
    b.topic("sensor_combined", SENSOR_COMBINED)
    b.topic("vehicle_attitude", VEHICLE_ATTITUDE)
    b.topic("vehicle_local_position", LOCAL_POSITION)
    b.topic("actuator_outputs", ACTUATOR_OUTPUTS)
    if thrust_of is not None:
        b.topic("actuator_controls_0", ACTUATOR_CONTROLS)
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        us = b.start_us + int(round(t * 1e6))
        b.sample("sensor_combined", us, gyro_rad=[0.0, 0.0, 0.0], accelerometer_m_s2=[0.0, 0.0, -9.81])
        b.sample("vehicle_attitude", us, q=[1.0, 0.0, 0.0, 0.0])
        b.sample("vehicle_local_position", us, z=-(2.0 if height_of is None else height_of(t)))
        b.sample("actuator_outputs", us, noutputs=16, output=list(outputs_of(t)))
        if thrust_of is not None:
            b.sample("actuator_controls_0", us, control=[0, 0, 0, thrust_of(t), 0, 0, 0, 0])
    b.write(path)
    return path
