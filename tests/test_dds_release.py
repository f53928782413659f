"""The PX4 release of a dds: URL checked against what the vehicle publishes.

A wrong ``release=`` gives topic names the vehicle does not use, so the topics whose names differ
stay silent. The companion's DDS link watches discovery instead and reports the mismatch. Here:
the pure inference over topic-name sets for every pair of releases (no DDS binding needed), then
real DDS participants on loopback, each test in a namespace of its own: a wrong release raises
DdsReleaseError naming the URL to use, a right one is confirmed and the watch stops, the same
mismatch with the check off is only silence on those topics, and a v1.14 bridge (no
fmu/in/actuator_motors subscription) is refused with v1.14's reason.
"""

import importlib.util
import itertools
import os
import platform
import sys
import time

import pytest

from firmware_bridge.dds.releases import (
    IN_TOPICS,
    OUT_TOPICS,
    RELEASES,
    infer_releases,
    judge_vehicle,
    parse_topic,
    release_mismatch_message,
    topic_name,
    url_with_release,
)
from firmware_bridge.link import LinkError

USABLE = [name for name, r in RELEASES.items() if r.direct_motors]  # what a URL may name


def _published(release, namespace=""):
    """What a vehicle of ``release`` publishes (the topics the companion reads, and the command ack)."""
    return {topic_name(RELEASES[release], t, namespace) for t in (*OUT_TOPICS, "vehicle_command_ack")}


def _subscribed(release, namespace=""):
    """What a vehicle of ``release`` subscribes: v1.14's bridge has no fmu/in/actuator_motors."""
    topics = IN_TOPICS if RELEASES[release].direct_motors else tuple(t for t in IN_TOPICS if t != "actuator_motors")
    return {topic_name(RELEASES[release], t, namespace) for t in topics}


# ----------------------------------------------------------------------------- the pure functions
def test_parse_topic_reads_direction_topic_and_version_under_the_namespace_only():
    assert parse_topic("rt/fmu/out/vehicle_status_v1") == ("out", "vehicle_status", 1)
    assert parse_topic("rt/fmu/out/vehicle_status") == ("out", "vehicle_status", 0)
    assert parse_topic("rt/fmu/in/actuator_motors") == ("in", "actuator_motors", 0)
    assert parse_topic("rt/uav1/fmu/out/vehicle_local_position_v1", "uav1") == ("out", "vehicle_local_position", 1)
    assert parse_topic("rt/a/b/fmu/out/vehicle_status_v4", "a/b") == ("out", "vehicle_status", 4)
    for name, namespace in [
        ("rt/uav1/fmu/out/vehicle_status", ""),  # another namespace
        ("rt/fmu/out/vehicle_status", "uav1"),
        ("rt/uav10/fmu/out/vehicle_status", "uav1"),
        ("rt/fmu/out/battery_status", ""),  # a PX4 topic the companion does not use
        ("rt/fmu/out/vehicle_visual_odometry", ""),
        ("rt/fmu/out/vehicle_status_vx", ""),
        ("rt/fmu/out/vehicle_status_v0", ""),
        ("rt/fmu/in/vehicle_status", ""),  # no such inbound topic
        ("rt/fmu/sideways/vehicle_status", ""),
        ("rt/rosout", ""),
        ("DCPSPublication", ""),
        (None, ""),
    ]:
        assert parse_topic(name, namespace) is None, (name, namespace)


@pytest.mark.parametrize("release", list(RELEASES))
def test_each_releases_names_fit_that_release_alone(release):
    """Publications and subscriptions together tell every release apart; names alone all but v1.14 from v1.15."""
    assert infer_releases(_published(release), _subscribed(release)) == (release,)
    names_only = infer_releases(_published(release))
    assert names_only == (("1.14", "1.15") if release in ("1.14", "1.15") else (release,))
    for namespace in ("uav1", "fleet/uav2"):
        assert infer_releases(_published(release, namespace), _subscribed(release, namespace), namespace) == (release,)
        # seen from another namespace, the same participant says nothing: every release fits
        assert infer_releases(_published(release, namespace), _subscribed(release, namespace)) == tuple(RELEASES)


def test_inference_ignores_unrelated_topics_and_the_companions_side():
    noise = {"rt/fmu/out/battery_status_v1", "rt/fmu/out/failsafe_flags", "rt/rosout", "DCPSPublication",
             "rt/uav9/fmu/out/vehicle_status_v4"}
    assert infer_releases(_published("1.17") | noise, _subscribed("1.17") | {"rt/fmu/in/trajectory_setpoint"}) == ("1.17",)
    # a companion publishes fmu/in and subscribes fmu/out: no evidence of a vehicle's release
    companion_pubs, companion_subs = _subscribed("1.15"), _published("1.18")
    assert infer_releases(companion_pubs, companion_subs) == tuple(RELEASES)
    assert judge_vehicle(RELEASES["1.15"], companion_pubs, companion_subs, settled=True).state == "not_vehicle"
    assert judge_vehicle(RELEASES["1.15"], noise, settled=True).state == "not_vehicle"
    # names no release gives fit none
    assert infer_releases({"rt/fmu/out/vehicle_status_v2"}) == ()
    assert infer_releases({"rt/fmu/out/vehicle_status", "rt/fmu/out/vehicle_status_v1"}) == ()


@pytest.mark.parametrize("configured, vehicle", list(itertools.product(USABLE, RELEASES)))
def test_every_pair_of_releases_is_confirmed_or_refused_with_the_url_to_use(configured, vehicle):
    url = f"dds://?domain=3&namespace=uav1&release={configured}"
    ns = "uav1"
    pubs, subs = _published(vehicle, ns), _subscribed(vehicle, ns)
    complete = RELEASES[vehicle].direct_motors  # all telemetry published and actuator_motors subscribed
    verdict = judge_vehicle(RELEASES[configured], pubs, subs, ns, settled=False)
    if not complete:  # v1.14: judged only once its endpoints have settled
        assert verdict.state == "pending"
        verdict = judge_vehicle(RELEASES[configured], pubs, subs, ns, settled=True)
    assert verdict.releases == (vehicle,)
    if vehicle == configured:
        assert verdict.state == "confirmed"
        return
    assert verdict.state == "mismatch"
    message = release_mismatch_message(url, RELEASES[configured], pubs, subs, ns, verdict.releases)
    assert message.startswith(f"DDS URL {url!r}: release={configured} is configured, but the vehicle ")
    assert message == release_mismatch_message(url, RELEASES[configured], pubs, subs, ns)  # the releases recomputed
    wrong = sorted(n for n in pubs if n not in {topic_name(RELEASES[configured], parse_topic(n, ns)[1], ns)})
    for name in wrong:  # what the vehicle publishes, and what the configured release calls it
        assert name in message
        assert topic_name(RELEASES[configured], parse_topic(name, ns)[1], ns) in message
    if vehicle == "1.14":
        assert "subscribes rt/uav1/fmu/in/offboard_control_mode and not rt/uav1/fmu/in/actuator_motors" in message
        assert RELEASES["1.14"].no_direct_motors_reason() in message
        assert "use 'dds" not in message
    else:
        assert wrong  # v1.15 to v1.18 differ in at least one name the vehicle publishes
        assert message.endswith(f"the vehicle's names are PX4 v{vehicle}'s; use "
                                f"'dds://?domain=3&namespace=uav1&release={vehicle}'")


def test_partial_discovery_waits_then_names_every_release_that_fits():
    r15 = RELEASES["1.15"]
    only_imu = {"rt/fmu/out/sensor_combined"}
    assert judge_vehicle(r15, only_imu) == judge_vehicle(r15, only_imu, settled=True)
    assert judge_vehicle(r15, only_imu).state == "pending"  # a name every release shares confirms nothing
    status_v1 = only_imu | {"rt/fmu/out/vehicle_status_v1"}
    assert judge_vehicle(r15, status_v1).state == "pending"  # more may come: wait until settled
    verdict = judge_vehicle(r15, status_v1, settled=True)
    assert (verdict.state, verdict.releases) == ("mismatch", ("1.16", "1.17"))
    message = release_mismatch_message("dds://?release=1.15", r15, status_v1, (), "", verdict.releases)
    assert "names are those of PX4 v1.16 or v1.17; use 'dds://?release=1.16' or 'dds://?release=1.17'" in message
    # v1.17's names without its subscriptions: confirmed by the names alone
    assert judge_vehicle(RELEASES["1.17"], status_v1 | {"rt/fmu/out/vehicle_local_position_v1"}, settled=True).state == "confirmed"
    # v1.15's names, the subscriptions not seen yet: v1.14 or v1.15, so pending (not confirmed, not refused)
    assert judge_vehicle(r15, _published("1.15"), (), settled=True).releases == ("1.14", "1.15")
    assert judge_vehicle(r15, _published("1.15"), (), settled=True).state == "pending"
    # names that fit no release
    odd = {"rt/fmu/out/vehicle_status_v2"}
    verdict = judge_vehicle(RELEASES["1.16"], odd, settled=True)
    assert (verdict.state, verdict.releases) == ("mismatch", ())
    assert "those of no PX4 release this companion knows" in release_mismatch_message("dds:?", RELEASES["1.16"], odd)


def test_url_with_release_keeps_the_rest_of_the_url():
    assert url_with_release("dds://?domain=0&namespace=&release=1.15", "1.17") == "dds://?domain=0&namespace=&release=1.17"
    assert url_with_release("dds:?domain=4", "1.18") == "dds:?domain=4&release=1.18"
    assert url_with_release("dds://", "1.16") == "dds://?release=1.16"
    assert url_with_release("dds://?release=1.16&namespace=a/b", "1.15") == "dds://?release=1.15&namespace=a/b"


# ----------------------------------------------------------------------------- over DDS
_NO_BINDING = importlib.util.find_spec("cyclonedds") is None and (platform.machine(), sys.platform) != ("x86_64", "linux")
needs_dds = pytest.mark.skipif(_NO_BINDING, reason="no Cyclone DDS wheel for this platform (tests/test_dds.py)")
DEADLINE_S = 3.0  # discovery on loopback takes tens of ms; the deadline is for a loaded machine


def _namespace():
    return f"r{os.getpid()}_{time.monotonic_ns() % 10**9}"


def _url(namespace, release):
    return f"dds://?domain=0&namespace={namespace}&release={release}"


def _recv_until_error(link, timeout_s=DEADLINE_S):
    from firmware_bridge.dds.link import DdsReleaseError

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            link.recv(0.05)
        except DdsReleaseError as exc:
            return exc
    raise AssertionError(f"no DdsReleaseError within {timeout_s} s")


def _recv_until_confirmed(link, timeout_s=DEADLINE_S):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not link.release_confirmed:
        link.recv(0.05)
    assert link.release_confirmed, f"release not confirmed within {timeout_s} s"


@needs_dds
@pytest.mark.parametrize("vehicle_first", [False, True], ids=["companion_first", "vehicle_first"])
def test_a_wrong_release_is_reported_from_what_the_vehicle_publishes(vehicle_first):
    from firmware_bridge.dds.link import DdsAutopilotLink, DdsLink, DdsReleaseError

    ns = _namespace()
    companion, vehicle = DdsLink(_url(ns, "1.15")), DdsAutopilotLink(_url(ns, "1.17"), heartbeat=None)
    first, second = (vehicle, companion) if vehicle_first else (companion, vehicle)
    with first, second:
        exc = _recv_until_error(companion)
        assert isinstance(exc, LinkError) and isinstance(exc, ValueError)  # the CLI's one-line user error
        text = str(exc)
        assert text.startswith(f"DDS URL {_url(ns, '1.15')!r}: release=1.15 is configured, but the vehicle publishes ")
        assert f"rt/{ns}/fmu/out/vehicle_local_position_v1 and rt/{ns}/fmu/out/vehicle_status_v1" in text
        assert text.endswith(f"the vehicle's names are PX4 v1.17's; use {_url(ns, '1.17')!r}")
        assert companion.vehicle_releases == ("1.17",) and not companion.release_confirmed
        assert companion._release_watch is None  # judged: discovery is no longer polled
        with pytest.raises(DdsReleaseError, match=r"use .*release=1\.17"):  # every later recv says it again
            companion.recv(0.0)


@needs_dds
@pytest.mark.parametrize("release", USABLE)
def test_the_right_release_is_confirmed_and_the_watch_stops(release):
    from pymavlink.dialects.v20 import common as mavlink

    from firmware_bridge.dds.link import DdsAutopilotLink, DdsLink

    ns = _namespace()
    companion, vehicle = DdsLink(_url(ns, release)), DdsAutopilotLink(_url(ns, release), heartbeat=None)
    with companion, vehicle:
        _recv_until_confirmed(companion)
        assert companion.vehicle_releases == (release,) and companion.release_error is None
        assert companion._release_watch is None
        assert companion._service_interval_s() == 0.5  # no discovery polls any more
        status = mavlink.MAVLink_heartbeat_message(2, 12, 0b11000001, 6 << 16, 4, 3)
        position = mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
        got = set()
        deadline = time.monotonic() + DEADLINE_S
        while got != {"HEARTBEAT", "LOCAL_POSITION_NED"} and time.monotonic() < deadline:
            vehicle.send(status)
            vehicle.send(position)
            while (msg := companion.recv(0.05)) is not None:
                got.add(msg.get_type())
        assert got == {"HEARTBEAT", "LOCAL_POSITION_NED"}  # the versioned topics flow


@needs_dds
def test_with_the_check_off_the_same_mismatch_is_only_silence_on_the_renamed_topics():
    """The negative control: the detection, not the mismatch itself, produces the error."""
    from pymavlink.dialects.v20 import common as mavlink

    from firmware_bridge.dds.link import DdsAutopilotLink, DdsLink

    ns = _namespace()
    unchecked = DdsLink(_url(ns, "1.15"), release_check=False)
    checked = DdsLink(_url(ns, "1.15"))
    vehicle = DdsAutopilotLink(_url(ns, "1.17"), heartbeat=None)
    status = mavlink.MAVLink_heartbeat_message(2, 12, 0b11000001, 6 << 16, 4, 3)
    position = mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    imu = mavlink.MAVLink_highres_imu_message(1000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0b111111, 0)
    with unchecked, checked, vehicle:
        got, first_imu_s = set(), None
        deadline = time.monotonic() + DEADLINE_S
        # until 1 s of traffic after the first IMU: the topics are matched by then
        while time.monotonic() < deadline and (first_imu_s is None or time.monotonic() - first_imu_s < 1.0):
            for msg in (status, position, imu):
                vehicle.send(msg)
            while (msg := unchecked.recv(0.05)) is not None:  # never raises
                got.add(msg.get_type())
                if first_imu_s is None and msg.get_type() == "HIGHRES_IMU":
                    first_imu_s = time.monotonic()
        assert "HIGHRES_IMU" in got  # sensor_combined has one name in every release: the link works
        assert not got & {"HEARTBEAT", "LOCAL_POSITION_NED"}  # vehicle_status_v1, vehicle_local_position_v1: silence
        assert unchecked.release_error is None and not unchecked.release_confirmed and unchecked._release_watch is None
        assert "release=1.17" in str(_recv_until_error(checked))  # the same vehicle, checked


class _FakeV114Bridge:
    """A participant with the endpoints of PX4 v1.14's bridge: v1.15's names out; in,
    offboard_control_mode (v1.14's layout) and vehicle_command, and no actuator_motors."""

    def __init__(self, namespace):
        import cyclonedds.domain
        import cyclonedds.pub
        import cyclonedds.sub
        import cyclonedds.topic

        release = RELEASES["1.14"]
        self.participant = cyclonedds.domain.DomainParticipant(0)
        topics = {t: cyclonedds.topic.Topic(self.participant, topic_name(release, t, namespace), release.idl_type(t))
                  for t in (*OUT_TOPICS, "offboard_control_mode", "vehicle_command")}
        self.writers = [cyclonedds.pub.DataWriter(self.participant, topics[t]) for t in OUT_TOPICS]
        self.readers = [cyclonedds.sub.DataReader(self.participant, topics[t]) for t in ("offboard_control_mode", "vehicle_command")]

    def close(self):
        self.readers.clear()
        self.writers.clear()
        self.participant = None


@needs_dds
@pytest.mark.parametrize("configured", ["1.15", "1.16"])
def test_a_v1_14_bridge_is_refused_with_v1_14s_reason(configured):
    from firmware_bridge.dds.link import DISCOVERY_SETTLE_S, DdsLink

    ns = _namespace()
    bridge = _FakeV114Bridge(ns)
    try:
        start = time.monotonic()
        with DdsLink(_url(ns, configured)) as companion:
            exc = _recv_until_error(companion, DISCOVERY_SETTLE_S + DEADLINE_S)
            # judged once its endpoints stopped changing: a real bridge creates them one by one
            assert time.monotonic() - start >= DISCOVERY_SETTLE_S
    finally:
        bridge.close()
    text = str(exc)
    assert f"release={configured} is configured, but the vehicle " in text
    assert f"subscribes rt/{ns}/fmu/in/offboard_control_mode and not rt/{ns}/fmu/in/actuator_motors, as PX4 v1.14's bridge does" in text
    assert "PX4 v1.14's DDS bridge takes no direct motor commands" in text and "fly PX4 v1.15 or later over DDS" in text
    if configured == "1.16":  # its names differ too
        assert f"publishes rt/{ns}/fmu/out/vehicle_status where PX4 v1.16 has rt/{ns}/fmu/out/vehicle_status_v1" in text
    assert companion.vehicle_releases == ("1.14",)


@needs_dds
def test_other_namespaces_and_the_companions_own_endpoints_are_not_judged():
    from firmware_bridge.dds.link import DdsAutopilotLink, DdsLink

    ns, elsewhere = _namespace(), _namespace() + "x"
    companion = DdsLink(_url(ns, "1.16"))
    wrong_but_elsewhere = DdsAutopilotLink(_url(elsewhere, "1.18"), heartbeat=None)
    with wrong_but_elsewhere, companion:
        watch = companion._release_watch
        time.sleep(0.3)
        companion.recv(0.0)  # polls discovery
        assert companion.release_error is None and not companion.release_confirmed
        assert watch.endpoints == {} and not watch.participants()  # the other namespace's vehicle and this link's own topics are ignored
        with DdsAutopilotLink(_url(ns, "1.16"), heartbeat=None):
            _recv_until_confirmed(companion)
        assert companion.release_error is None


@needs_dds
def test_discovery_is_polled_at_most_every_release_poll_s_and_a_failing_poll_stops_only_the_check():
    import cyclonedds.domain
    import cyclonedds.pub
    import cyclonedds.topic

    from firmware_bridge.dds.link import RELEASE_POLL_S, DdsLink

    ns = _namespace()
    # a vehicle that says nothing decisive: sensor_combined has one name in every release
    vehicle = cyclonedds.domain.DomainParticipant(0)
    r = RELEASES["1.16"]
    writer = cyclonedds.pub.DataWriter(vehicle, cyclonedds.topic.Topic(vehicle, topic_name(r, "sensor_combined", ns), r.idl_type("sensor_combined")))
    with DdsLink(_url(ns, "1.16")) as companion:
        watch = companion._release_watch
        polls, poll = [], watch.poll
        watch.poll = lambda now_s: (polls.append(now_s), poll(now_s))
        start = time.monotonic()
        while time.monotonic() - start < 1.0:
            companion.recv(0.0)  # a busy loop: one check per call, a poll only when due
        assert 1 <= len(polls) <= 1.0 / RELEASE_POLL_S + 1
        assert all(b - a >= RELEASE_POLL_S - 1e-9 for a, b in zip(polls, polls[1:]))
        assert companion._release_watch is watch and not companion.release_confirmed and companion.release_error is None

        def broken(now_s):
            raise RuntimeError("discovery gone")

        watch.poll = broken
        companion._next_release_poll_s = 0.0
        assert companion.recv(0.0) is None  # the link goes on, unchecked
        assert companion._release_watch is None and companion.release_error is None
    del writer, vehicle
