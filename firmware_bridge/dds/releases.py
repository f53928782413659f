"""PX4 releases: which message layouts and topic names each puts on the wire, and the ``dds:`` URL.

Topic names are ``rt/[<namespace>/]fmu/{in,out}/<topic>``, with the suffix ``_v<N>`` when the
message's version is not 0: v1.16 versions vehicle_status (v1); v1.17 vehicle_status (v1) and
vehicle_local_position (v1); v1.18 vehicle_status (v4), vehicle_local_position (v1) and
vehicle_command_ack (v1). Type names are ``px4_msgs::msg::dds_::<Type>_``. Layouts: v1.14 has
its own OffboardControlMode and VehicleCommand (:mod:`.layout_v1_14`), v1.15 to v1.18 share
theirs (:mod:`.layout_v1_15`); the other types are common (:mod:`.types`).

URL: ``dds://?domain=0&namespace=&release=1.16`` (also ``dds:?...``): the DDS domain id
(0..232, PX4's UXRCE_DDS_DOM_ID), the namespace of the client (UXRCE_DDS_NS_IDX / the
client's ``-n``; empty: none) and the PX4 release.

Release check (pure functions over the topic names one DDS participant publishes and subscribes,
as DDS discovery reports them; the link, :class:`~firmware_bridge.dds.link.DdsLink`, feeds them):
:func:`infer_releases` says which releases would use those names, :func:`judge_vehicle` whether
they confirm the configured release, contradict it or do not tell yet, and
:func:`release_mismatch_message` words a contradiction for the user, with the URL to use instead.
A wrong ``release=`` would otherwise show only as silence on the topics whose names differ.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass, field
from types import ModuleType
from urllib.parse import parse_qs, urlsplit

__all__ = [
    "RELEASES",
    "DEFAULT_RELEASE",
    "DdsUrlError",
    "DdsEndpoint",
    "Release",
    "parse_dds_url",
    "is_dds_url",
    "topic_name",
    "parse_topic",
    "infer_releases",
    "judge_vehicle",
    "release_mismatch_message",
    "url_with_release",
    "VEHICLE_OUT_TOPICS",
    "VehicleVerdict",
]

DEFAULT_RELEASE = "1.16"

# uORB topic -> the Python type name in the layout modules
TOPIC_TYPES = {
    "sensor_combined": "SensorCombined_",
    "vehicle_attitude": "VehicleAttitude_",
    "vehicle_local_position": "VehicleLocalPosition_",
    "vehicle_status": "VehicleStatus_",
    "actuator_motors": "ActuatorMotors_",
    "offboard_control_mode": "OffboardControlMode_",
    "vehicle_command": "VehicleCommand_",
}
OUT_TOPICS = ("vehicle_local_position", "vehicle_attitude", "sensor_combined", "vehicle_status")  # PX4 -> companion
IN_TOPICS = ("offboard_control_mode", "actuator_motors", "vehicle_command")  # companion -> PX4


class DdsUrlError(ValueError):
    """A malformed ``dds:`` URL; the message names the URL and the part."""


@dataclass(frozen=True)
class Release:
    """One PX4 release: its layout module, the message versions that are not 0, and whether its bridge
    takes direct motor commands (OffboardControlMode.direct_actuator and a subscription to
    /fmu/in/actuator_motors: from v1.15 on; v1.14's bridge has neither)."""

    name: str
    layout: str  # module name under firmware_bridge.dds
    versions: dict = field(default_factory=dict)  # uORB topic -> MESSAGE_VERSION
    direct_motors: bool = True

    def require_direct_motors(self, url: str) -> None:
        """Raise DdsUrlError naming the release and the alternatives when its bridge cannot take motor commands."""
        if not self.direct_motors:
            raise DdsUrlError(f"DDS URL {url!r}: {self.no_direct_motors_reason()}")

    def no_direct_motors_reason(self) -> str:
        """Why this release cannot be flown over DDS and what to fly instead (for a release without direct motors)."""
        return (f"PX4 v{self.name}'s DDS bridge takes no direct motor commands (its OffboardControlMode "
                "has no direct_actuator flag and it does not subscribe fmu/in/actuator_motors), and since v1.14 PX4 no "
                "longer applies MAVLink's SET_ACTUATOR_CONTROL_TARGET either: fly PX4 v1.15 or later over DDS "
                "(release=1.15 to 1.18), or PX4 v1.13 or earlier over the MAVLink link (--connect serial:... or udpin:...)")

    def module(self, topic: str) -> ModuleType:
        """The module holding ``topic``'s IDL type in this release (imports cyclonedds)."""
        name = "types" if topic not in ("offboard_control_mode", "vehicle_command") else self.layout
        return importlib.import_module(f"firmware_bridge.dds.{name}")

    def idl_type(self, topic: str):
        """The IdlStruct class of ``topic`` in this release."""
        return getattr(self.module(topic), TOPIC_TYPES[topic])

    def type_name(self, topic: str) -> str:
        """The DDS type name of ``topic``, e.g. ``px4_msgs::msg::dds_::SensorCombined_``."""
        return "px4_msgs::msg::dds_::" + TOPIC_TYPES[topic]


RELEASES = {
    "1.14": Release("1.14", "layout_v1_14", direct_motors=False),
    "1.15": Release("1.15", "layout_v1_15"),
    "1.16": Release("1.16", "layout_v1_15", {"vehicle_status": 1}),
    "1.17": Release("1.17", "layout_v1_15", {"vehicle_status": 1, "vehicle_local_position": 1}),
    "1.18": Release("1.18", "layout_v1_15", {"vehicle_status": 4, "vehicle_local_position": 1, "vehicle_command_ack": 1}),
}

_NAMESPACE = re.compile(r"[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*")


def topic_name(release: Release, topic: str, namespace: str = "") -> str:
    """The DDS topic of uORB ``topic``: ``rt/[<namespace>/]fmu/{in,out}/<topic>[_v<N>]``."""
    if topic in OUT_TOPICS or topic == "vehicle_command_ack":
        direction = "out"
    elif topic in IN_TOPICS:
        direction = "in"
    else:
        raise ValueError(f"unknown PX4 topic {topic!r} (known: {', '.join(OUT_TOPICS + IN_TOPICS)})")
    version = release.versions.get(topic, 0)
    suffix = f"_v{version}" if version else ""
    prefix = f"rt/{namespace}/" if namespace else "rt/"
    return f"{prefix}fmu/{direction}/{topic}{suffix}"


@dataclass(frozen=True)
class DdsEndpoint:
    """A parsed ``dds:`` URL."""

    domain: int = 0
    namespace: str = ""
    release: Release = RELEASES[DEFAULT_RELEASE]


def is_dds_url(url) -> bool:
    """True for a ``dds:`` / ``dds://`` URL."""
    return isinstance(url, str) and url.lower().startswith("dds:")


def parse_dds_url(url: str) -> DdsEndpoint:
    """Parse ``dds://?domain=D&namespace=NS&release=R``; raises DdsUrlError naming the bad part."""
    if not is_dds_url(url):
        raise DdsUrlError(f"DDS URL {url!r}: expected dds://?domain=0&namespace=&release={DEFAULT_RELEASE}")
    parts = urlsplit(url)
    if parts.netloc or parts.path not in ("", "/"):
        raise DdsUrlError(f"DDS URL {url!r}: no host or path is taken, only the query (dds://?domain=0&namespace=)")
    query = parse_qs(parts.query, keep_blank_values=True, strict_parsing=False)
    unknown = sorted(set(query) - {"domain", "namespace", "release"})
    if unknown:
        raise DdsUrlError(f"DDS URL {url!r}: unknown parameter(s) {', '.join(unknown)} (known: domain, namespace, release)")
    for key, values in query.items():
        if len(values) > 1:
            raise DdsUrlError(f"DDS URL {url!r}: parameter {key!r} given {len(values)} times")
    domain_text = query.get("domain", ["0"])[0]
    if not domain_text.isdigit() or not 0 <= int(domain_text) <= 232:
        raise DdsUrlError(f"DDS URL {url!r}: domain must be an integer in 0..232, got {domain_text!r}")
    namespace = query.get("namespace", [""])[0].strip("/")
    if namespace and not _NAMESPACE.fullmatch(namespace):
        raise DdsUrlError(f"DDS URL {url!r}: namespace must be letters, digits and _ (segments split by /), got {namespace!r}")
    release_name = query.get("release", [DEFAULT_RELEASE])[0]
    if release_name not in RELEASES:
        raise DdsUrlError(f"DDS URL {url!r}: release must be one of {', '.join(RELEASES)}, got {release_name!r}")
    return DdsEndpoint(int(domain_text), namespace, RELEASES[release_name])


# ----------------------------------------------------------------------------- release check
VEHICLE_OUT_TOPICS = (*OUT_TOPICS, "vehicle_command_ack")
"""The topics PX4 publishes whose names tell releases apart (the companion reads the first four)."""
_VERSIONED = re.compile(r"(?P<topic>[a-z0-9_]+?)_v(?P<version>[1-9][0-9]*)")


def parse_topic(name: str, namespace: str = "") -> tuple[str, str, int] | None:
    """``(direction, uORB topic, version)`` of a DDS topic name of PX4's bridge under ``namespace``, e.g.
    ``rt/uav1/fmu/out/vehicle_status_v1`` -> ``("out", "vehicle_status", 1)`` with namespace ``uav1``;
    None for a topic of another namespace and for any topic this companion does not use
    (:data:`VEHICLE_OUT_TOPICS` out of PX4, :data:`IN_TOPICS` into it)."""
    prefix = f"rt/{namespace}/fmu/" if namespace else "rt/fmu/"
    if not isinstance(name, str) or not name.startswith(prefix):
        return None
    direction, _, leaf = name[len(prefix):].partition("/")
    known = VEHICLE_OUT_TOPICS if direction == "out" else IN_TOPICS if direction == "in" else ()
    if leaf in known:
        return direction, leaf, 0
    m = _VERSIONED.fullmatch(leaf)
    if m is not None and m["topic"] in known:
        return direction, m["topic"], int(m["version"])
    return None


def _parsed(names, namespace: str, direction: str) -> set[tuple[str, int]]:
    return {(p[1], p[2]) for p in (parse_topic(n, namespace) for n in names) if p is not None and p[0] == direction}


def infer_releases(published, subscribed=(), namespace: str = "") -> tuple[str, ...]:
    """The releases (of :data:`RELEASES`, oldest first) whose bridge, under ``namespace``, would
    publish the ``fmu/out`` topics in ``published`` and subscribe the ``fmu/in`` topics in ``subscribed``
    (DDS topic names, e.g. ``rt/fmu/out/vehicle_status_v1``, of one participant).

    A release fits when every such name carries its version suffix (none for version 0). The
    subscriptions tell v1.14 from v1.15, whose names are the same: a bridge that subscribes
    ``fmu/in/actuator_motors`` is v1.15 or later; one that subscribes ``fmu/in/offboard_control_mode``
    but not ``fmu/in/actuator_motors`` is v1.14 (the sets are taken as complete here: a caller
    still discovering a participant waits until its endpoints have settled). Other topics (other
    namespaces, topics the companion does not use, ``fmu/in`` names published or ``fmu/out`` names
    subscribed, i.e. a companion's side) are ignored; nothing left to judge: every release fits.
    """
    evidence = _parsed(published, namespace, "out") | _parsed(subscribed, namespace, "in")
    inputs = {topic for topic, _ in _parsed(subscribed, namespace, "in")}
    fits = []
    for name, release in RELEASES.items():
        if any(release.versions.get(topic, 0) != version for topic, version in evidence):
            continue
        if "actuator_motors" in inputs and not release.direct_motors:
            continue
        if "offboard_control_mode" in inputs and "actuator_motors" not in inputs and release.direct_motors:
            continue
        fits.append(name)
    return tuple(fits)


@dataclass(frozen=True)
class VehicleVerdict:
    """What one participant's endpoints say about the configured release.

    ``state``: ``"not_vehicle"`` (it publishes none of PX4's fmu/out topics the companion uses under the
    namespace), ``"pending"`` (not enough seen yet), ``"confirmed"`` (its names are the configured
    release's and no other's) or ``"mismatch"`` (the configured release would not name them so);
    ``releases``: :func:`infer_releases` of its endpoints."""

    state: str
    releases: tuple[str, ...] = ()


def judge_vehicle(release: Release, published, subscribed=(), namespace: str = "", settled: bool = False) -> VehicleVerdict:
    """Judge one participant's topic names (``published``, ``subscribed``) against ``release``.

    Its endpoints are complete enough to judge once it publishes all of :data:`OUT_TOPICS` and
    subscribes ``fmu/in/actuator_motors`` (then its names determine one release, or none), or once
    they have stopped changing for a while (``settled``, the caller's clock: PX4's bridge creates its
    writers one by one, at a topic's first sample). Confirmed: :func:`infer_releases` gives exactly
    the configured release (a name every release shares, such as ``fmu/out/sensor_combined``,
    confirms nothing); mismatch: it does not give it.
    """
    outputs = {topic for topic, _ in _parsed(published, namespace, "out")}
    if not outputs:
        return VehicleVerdict("not_vehicle")
    fits = infer_releases(published, subscribed, namespace)
    inputs = {topic for topic, _ in _parsed(subscribed, namespace, "in")}
    complete = set(OUT_TOPICS) <= outputs and "actuator_motors" in inputs
    if not (complete or settled):
        return VehicleVerdict("pending", fits)
    if release.name not in fits:
        return VehicleVerdict("mismatch", fits)
    return VehicleVerdict("confirmed" if fits == (release.name,) else "pending", fits)


def url_with_release(url: str, name: str) -> str:
    """``url`` with its ``release=`` set to ``name`` (added when missing), the rest as written."""
    base, _, query = url.partition("?")
    pairs = [p for p in query.split("&") if p]
    if any(p.partition("=")[0] == "release" for p in pairs):
        pairs = [f"release={name}" if p.partition("=")[0] == "release" else p for p in pairs]
    else:
        pairs.append(f"release={name}")
    return f"{base}?{'&'.join(pairs)}"


def _names(items) -> str:
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def release_mismatch_message(url: str, release: Release, published, subscribed=(), namespace: str = "",
                             releases: tuple[str, ...] | None = None) -> str:
    """The error for a vehicle whose endpoints contradict ``release``: what was configured, what the
    vehicle publishes (or subscribes) instead, and the URL to use (``releases``: :func:`infer_releases`
    of the endpoints, computed when None)."""
    fits = infer_releases(published, subscribed, namespace) if releases is None else tuple(releases)
    facts = []
    for verb, names, direction in (("publishes", published, "out"), ("subscribes", subscribed, "in")):
        wrong = sorted(n for n in set(names) if (p := parse_topic(n, namespace)) is not None and p[0] == direction
                       and release.versions.get(p[1], 0) != p[2])
        if wrong:
            ours = [topic_name(release, parse_topic(n, namespace)[1], namespace) for n in wrong]
            facts.append(f"{verb} {_names(wrong)} where PX4 v{release.name} has {_names(ours)} (so nothing "
                         f"{'arrives' if direction == 'out' else 'is delivered'} on {'it' if len(ours) == 1 else 'them'})")
    usable = [r for r in fits if RELEASES[r].direct_motors]
    text = f"DDS URL {url!r}: release={release.name} is configured, but the vehicle "
    if fits and not usable:  # v1.14's bridge
        facts.append(f"subscribes {topic_name(release, 'offboard_control_mode', namespace)} and not "
                     f"{topic_name(release, 'actuator_motors', namespace)}, as PX4 v{_names(fits)}'s bridge does")
        return text + ", and ".join(facts) + ": " + RELEASES[fits[0]].no_direct_motors_reason()
    if not facts:
        facts.append("uses topic names that do not fit it")
    text += ", and ".join(facts)
    if not usable:
        others = _names([f"v{r}" for r in RELEASES if RELEASES[r].direct_motors])
        return text + (f": these names are those of no PX4 release this companion knows ({others}); check the "
                       "vehicle's PX4 version and its dds_topics.yaml")
    if len(fits) == 1:
        said = f"the vehicle's names are PX4 v{fits[0]}'s"
    else:
        said = "the vehicle's names are those of PX4 " + " or ".join(f"v{r}" for r in fits)
    return text + f": {said}; use " + " or ".join(repr(url_with_release(url, r)) for r in usable)
