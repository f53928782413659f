"""benchmarks/nmpc.py's lockstep flights (what benchmarks/nmpc_equal_work.py times): each controller flies
its own closed loop, the same one it flies alone, and the order of their updates alternates."""

from __future__ import annotations

import numpy as np
import pytest
from nmpc import VEHICLE, fly, fly_together  # benchmarks/nmpc.py

from companion import model
from companion.config import load_controller, load_solver
from companion.nmpc import NmpcController, NmpcParameters
from companion.nmpc.codegen import build_solver_library
from sim.plant import Fault


class _Recorded:
    """An NMPC controller that records the order of the calls it gets into ``calls``."""

    def __init__(self, name, calls, build):
        self.name, self.calls = name, calls
        self._ctrl = NmpcController(build, VEHICLE, load_controller(), load_solver())
        self._ctrl.set_cycle_budget(0.0)
        self.vehicle = self._ctrl.vehicle

    def reset(self, *args):
        return self._ctrl.reset(*args)

    def update(self, *args):
        self.calls.append(self.name)
        return self._ctrl.update(*args)

    @property
    def last(self):
        return self._ctrl.last


def test_flights_in_lockstep_are_the_flights_alone_and_take_turns():
    build = build_solver_library(VEHICLE, load_controller())
    hover = NmpcParameters.hover(VEHICLE, load_controller())
    faulty = hover.replace(effectiveness=(0.6, 1.0, 1.0, 1.0))

    def params_at(t):
        return faulty if t >= 0.1 else hover

    faults = (Fault(0.1, 1, 0.6),)
    calls: list[str] = []
    alone = fly(_Recorded("alone", [], build), model.hover_state(), 0.3, params_at, faults)
    together = fly_together({n: _Recorded(n, calls, build) for n in ("a", "b")}, model.hover_state(), 0.3, params_at, faults)
    for name in ("a", "b"):
        np.testing.assert_array_equal(together[name]["u"], alone["u"])
        np.testing.assert_array_equal(together[name]["x"], alone["x"])
        assert np.all(together[name]["us"] > 0.0)
    assert len(calls) == 2 * len(alone["u"]) == 120
    assert calls[:6] == ["a", "b", "b", "a", "a", "b"]


@pytest.mark.slow
@pytest.mark.truth("regression", "benchmarks/nmpc_equal_work.py's baseline still builds and flies through today's wrapper")
def test_the_equal_work_baseline_builds_and_flies_the_benchmarks_flight(tmp_path):
    import dataclasses

    from nmpc_equal_work import baseline_sources, flights  # benchmarks/nmpc_equal_work.py

    from companion.nmpc import codegen

    controller = load_controller()
    baseline = codegen.build_sources(baseline_sources(VEHICLE, controller), VEHICLE, controller, cache_root=tmp_path)
    solver = dataclasses.replace(load_solver(), preconditioner="diagonal")
    out = flights({"baseline": baseline}, solver, rounds=1)["baseline"]
    assert np.all(np.isfinite(out["u"])) and len(out["us"][0]) == len(out["gmres"][0]) > 0
