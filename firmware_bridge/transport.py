"""The link to the autopilot, chosen by its URL: MAVLink or PX4's uXRCE-DDS bridge.

Both kinds have the same face, the one :class:`firmware_bridge.link.MavlinkLink` shows:
``connect()``, ``close()``, ``recv(timeout_s)`` returning the contract's messages
(:mod:`firmware_bridge.contract`: HEARTBEAT, HIGHRES_IMU, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED, ...), ``send(msg)`` taking them (SET_ACTUATOR_CONTROL_TARGET from
:func:`firmware_bridge.motors.actuator_message`), ``request_streams``, ``peer``
(armed, offboard, connected), ``stats``, ``last_arrival_perf_s`` and ``last_arrival_ns``.
:mod:`firmware_bridge.telemetry` decodes what they deliver into the typed samples of
:mod:`firmware_bridge.samples`, so nothing above the bridge knows which one runs.

    udpin:HOST:PORT, udpout:..., tcp:..., tcpin:..., serial:DEVICE[:BAUD]   MAVLink 2
    dds://?domain=0&namespace=&release=1.16                                PX4 v1.14+ over DDS
"""

from __future__ import annotations

from .dds.releases import is_dds_url
from .link import LinkError, MavlinkLink

__all__ = ["open_link", "is_dds_url"]


def open_link(url: str, role: str = "companion", **kwargs):
    """An unconnected link for ``url``: a :class:`MavlinkLink`, or for ``dds:`` a DDS link.

    ``role``: ``"companion"`` or ``"autopilot"`` (the mock autopilot's end; matters for DDS
    only, where the two ends read and write different topics). ``kwargs`` are
    :class:`MavlinkLink`'s; a DDS link takes the ids, ``heartbeat`` and ``tlog_path`` and
    ignores the rest.
    """
    if role not in ("companion", "autopilot"):
        raise ValueError(f"open_link: role must be 'companion' or 'autopilot', got {role!r}")
    if not is_dds_url(url):
        return MavlinkLink(url, **kwargs)
    try:
        from .dds.link import DdsAutopilotLink, DdsLink
    except ImportError as exc:
        raise LinkError(
            f"link URL {url!r} needs Cyclone DDS's Python binding: pip install 'ftc-companion[dds]' ({exc}); "
            "on aarch64 build Cyclone DDS from source first and set CYCLONEDDS_HOME"
        ) from exc

    if role == "autopilot":
        return DdsAutopilotLink(url, **kwargs)
    kwargs.pop("heartbeat", None)
    return DdsLink(url, **kwargs)
