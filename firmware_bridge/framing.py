"""MAVLink 2 frames of whole datagrams decoded and packed in a few C-level calls: the link's fast path.

pymavlink's parser walks a datagram in Python: a bytearray copy per stage, the CRC a Python loop over every byte,
the message built through its generated constructor; about 80,000 instructions per telemetry message, and the
companion receives 600 a second. Here a datagram of well-formed MAVLink 2 frames is split with :mod:`struct`, each
checksum is computed by :func:`binascii.crc_hqx` (MAVLink's CRC-16/MCRF4XX is CRC-CCITT with the bits of every byte
and of the result reflected, which ``bytes.translate`` does) and each message is an object of pymavlink's own class
with the attributes its decoder sets, from the same ``struct`` unpacking. :func:`decode_datagram` returns None for
anything else (a MAVLink 1 frame, a bad checksum, a truncated datagram or trailing bytes, unknown incompatibility
flags, an unknown message id, a message with character fields): the caller then parses the datagram with pymavlink as
before, so what is delivered, and what is counted as bad, is pymavlink's answer. :func:`pack` is the same for sending:
pymavlink's bytes (payload, its trailing zeros cut, header, checksum), without signing.
"""

from __future__ import annotations

import binascii
import operator
import struct

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["crc16", "decode_datagram", "pack"]

_REFLECT = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
_REFLECTED_BYTE = [bytes((_REFLECT[b],)) for b in range(256)]
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, system, component, id (low 16, high 8)
_MAGIC = mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_OVERHEAD = 12  # header (10) and checksum (2)


def crc16(data: bytes, extra: int) -> int:
    """MAVLink's checksum (CRC-16/MCRF4XX) of ``data`` followed by the byte ``extra`` (the message's CRC_EXTRA)."""
    c = binascii.crc_hqx(_REFLECTED_BYTE[extra], binascii.crc_hqx(data.translate(_REFLECT), 0xFFFF))
    return (_REFLECT[c & 0xFF] << 8) | _REFLECT[c >> 8]


class _Layout:
    """How one message class is unpacked into its fields and packed from them (as its generated code does)."""

    __slots__ = ("cls", "crc_extra", "unpacker", "size", "fieldnames", "declared", "arrays", "static", "wire")

    def __init__(self, cls):
        self.cls, self.crc_extra, self.unpacker, self.size = cls, cls.crc_extra, cls.unpacker, cls.unpacker.size
        self.fieldnames = cls.fieldnames
        lengths, orders = cls.lengths, cls.orders
        # the declared fields from the unpacked tuple (wire order): pymavlink's decode, field by field
        starts = [sum(lengths[: orders[i]]) for i in range(len(cls.fieldnames))]
        spans = [lengths[orders[i]] for i in range(len(cls.fieldnames))]
        if all(n == 1 for n in spans):
            self.declared, self.arrays = operator.itemgetter(*starts), None
        else:
            self.declared, self.arrays = None, list(zip(cls.fieldnames, starts, spans))
        # what the generated constructor sets besides the fields and the header (set per message)
        proto = cls.__new__(cls)
        mavlink.MAVLink_message.__init__(proto, cls.id, cls.msgname)
        proto._fieldnames, proto._instance_field, proto._instance_offset = cls.fieldnames, cls.instance_field, cls.instance_offset
        self.static = {k: v for k, v in vars(proto).items() if k != "_header"}
        self.wire = list(zip(cls.ordered_fieldnames, cls.array_lengths))

    def message(self, payload: bytes, frame: bytes, signature_len: int, header, crc: int):
        t = self.unpacker.unpack(payload)
        d = self.static.copy()
        if self.declared is not None:
            d.update(zip(self.fieldnames, self.declared(t)))
        else:
            for name, start, n in self.arrays:
                d[name] = t[start] if n == 1 else list(t[start:start + n])
        msgbuf = bytearray(frame)
        d["_header"], d["_msgbuf"], d["_payload"] = header, msgbuf, msgbuf[6:-(2 + signature_len)]
        d["_crc"] = crc
        msg = object.__new__(self.cls)
        msg.__dict__ = d
        return msg


_layouts: dict[int, _Layout | None] = {}


def _layout(msg_id: int) -> _Layout | None:
    """The layout of message ``msg_id``, None where pymavlink is to decode it (unknown, or with character fields)."""
    try:
        return _layouts[msg_id]
    except KeyError:
        cls = mavlink.mavlink_map.get(msg_id)
        layout = _layouts[msg_id] = None if cls is None or "s" in cls.unpacker.format else _Layout(cls)
        return layout


def decode_datagram(data: bytes) -> list | None:
    """The messages of a datagram of well-formed MAVLink 2 frames (pymavlink objects, as its parser gives them),
    or None for any other datagram (module docstring)."""
    out = []
    i, n = 0, len(data)
    while i < n:
        if n - i < _OVERHEAD or data[i] != _MAGIC:
            return None
        _, plen, incompat, compat, seq, system, component, low, high = _HEADER.unpack_from(data, i)
        if incompat & ~_SIGNED:
            return None
        signature_len = _SIGNATURE_LEN if incompat else 0
        end = i + _OVERHEAD + plen + signature_len
        layout = _layout(low | high << 16)
        if end > n or layout is None:
            return None
        body_end = i + 10 + plen
        frame = data[i:end]
        crc = data[body_end] | data[body_end + 1] << 8
        if crc != crc16(data[i + 1:body_end], layout.crc_extra):
            return None
        payload = data[i + 10:body_end]
        if plen != layout.size:  # MAVLink 2 cuts a payload's trailing zeros
            payload = (payload + bytes(layout.size))[:layout.size]
        header = object.__new__(mavlink.MAVLink_header)
        header.__dict__ = {"mlen": plen, "seq": seq, "srcSystem": system, "srcComponent": component,
                           "msgId": low | high << 16, "incompat_flags": incompat, "compat_flags": compat}
        out.append(layout.message(payload, frame, signature_len, header, crc))
        i = end
    return out


def pack(msg, seq: int, system: int, component: int) -> bytes | None:
    """The unsigned MAVLink 2 frame of ``msg`` (a pymavlink message object) with these header fields, the bytes
    pymavlink's ``pack`` gives; None for a message with character fields (pymavlink packs those)."""
    msg_id = type(msg).id  # the class's: an instance's ``id`` may be a field (HIGHRES_IMU's sensor id)
    layout = _layout(msg_id)
    if layout is None:
        return None
    values = []
    for name, n in layout.wire:
        if n:
            values.extend(getattr(msg, name)[:n])
        else:
            values.append(getattr(msg, name))
    payload = layout.unpacker.pack(*values)
    payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 cuts trailing zeros, keeping one byte
    frame = _HEADER.pack(_MAGIC, len(payload), 0, 0, seq, system, component, msg_id & 0xFFFF, msg_id >> 16) + payload
    crc = crc16(frame[1:], layout.crc_extra)
    return frame + bytes((crc & 0xFF, crc >> 8))
