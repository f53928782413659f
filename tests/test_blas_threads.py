"""The processes at either end of the link run their BLAS/LAPACK on one thread, and give the
caller's thread pools back when they end (firmware_bridge.scheduling.single_threaded_blas)."""

from __future__ import annotations

import dataclasses
import io

import pytest
from fakes import RecordingLink
from scenario import HoverCommand  # benchmarks/scenario.py
from threadpoolctl import threadpool_info, threadpool_limits

from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from firmware_bridge.link import free_udp_port
from sim.autopilot import AutopilotSettings, MockAutopilot
from sim.runner import run_scenario
from sim.scenario import load_scenario


def blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


class Hover(HoverCommand):
    """The hover thrust; records the BLAS threads it runs with."""

    cycle_budget_s = 0.003

    def __init__(self, vehicle):
        super().__init__(vehicle)
        self.seen: set[int] = set()

    def update(self, imu, attitude, position):
        self.seen |= blas_threads()
        return super().update(imu, attitude, position)


@pytest.fixture
def two_threads():
    """A caller whose pools have two threads (whatever this machine's core count gives by default)."""
    with threadpool_limits(limits=2, user_api="blas"):
        assert blas_threads() == {2}
        yield


def test_the_companion_loop_runs_blas_on_one_thread(two_threads):
    vehicle = load_vehicle()
    app = CompanionApp(AppSettings(vehicle=vehicle, status_period_s=0.0, read_failsafe_params=False), Hover(vehicle),
                       out=io.StringIO())
    seen = []

    class Link(RecordingLink):
        def recv(self, timeout_s=0.0):
            seen.append(blas_threads())
            app.stop()

    app.link = Link()
    app.run()
    assert seen and all(s == {1} for s in seen)
    assert blas_threads() == {2}, "the caller's limits must be restored"


def test_the_mock_autopilot_runs_blas_on_one_thread(two_threads):
    port = free_udp_port()  # nobody listens there
    scenario = dataclasses.replace(load_scenario("fig4"), duration_s=0.05)
    autopilot = MockAutopilot(scenario, AutopilotSettings(url=f"udpout:127.0.0.1:{port}", wait_for_companion_s=0.05))
    seen = []
    warm_up = autopilot.core.warm_up
    autopilot.core.warm_up = lambda: (seen.append(blas_threads()), warm_up())
    autopilot.run()
    assert seen == [{1}]
    assert blas_threads() == {2}


@pytest.mark.truth("regression", "a process setting, measured through threadpoolctl; the flight is a stand-in")
def test_every_in_process_flight_runs_blas_on_one_thread_and_gives_the_pool_back(two_threads):
    scenario = dataclasses.replace(load_scenario("fig4"), duration_s=0.02, faults=())
    timed, seeded = Hover(scenario.vehicle), Hover(scenario.vehicle)
    run_scenario(scenario, timed, wall_clock_budget=True)
    run_scenario(scenario, seeded)
    assert timed.seen == {1} and seeded.seen == {1}
    assert blas_threads() == {2}
