"""Shared, session-scoped fixtures (keep generic: other suites add theirs here)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.config import load_controller, load_solver, load_vehicle

# The benchmarks' modules (hostile, soak, cycle_cost, ...) import as they do when a benchmark runs as
# ``python benchmarks/NAME.py``, whose folder is then on the path: the one place the tests add it.
BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.append(str(BENCHMARKS))


#: the default tier, as pyproject.toml's addopts select it
FAST_TIER = "not slow and not realtime"


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject.toml): the whole fast tier on two workers, whatever else is asked serially.
    The slow tier's multi-process flights and the realtime tier's wall-clock tests are each a machine's
    whole load (the realtime tier must run alone), and tests named on the command line take less than
    the workers' start-up."""
    whole_tier = config.option.markexpr == FAST_TIER and config.args_source == pytest.Config.ArgsSource.TESTPATHS
    return min(2, os.cpu_count() or 1) if whole_tier else 0


#: the packaged controller's builds (the NMPC, the equilibrium table, the kernels), what most tests load
_PREBUILD = "from companion.ftc import FaultTolerantController; FaultTolerantController.build('proposed', progress=False)"
_prebuild: subprocess.Popen | None = None  # the process building them (the xdist controller's)


def pytest_sessionstart(session):
    """With workers: build what most tests load in a process of its own from the start. A cold cache's
    table takes a worker most of a minute, and the other worker, needing it too, would wait for it
    (companion.cache.building) instead of running the tests that need none of it."""
    global _prebuild
    config = session.config
    if hasattr(config, "workerinput") or not config.option.numprocesses:  # a worker, or no workers
        return
    _prebuild = subprocess.Popen([sys.executable, "-c", _PREBUILD], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def pytest_sessionfinish(session):
    if _prebuild is not None and _prebuild.poll() is None:  # the session ended before the builds did
        _prebuild.kill()
        _prebuild.wait()


@pytest.fixture(scope="session")
def vehicle():
    """The packaged vehicle (Table I)."""
    return load_vehicle()


@pytest.fixture(scope="session")
def controller_config():
    """The packaged controller configuration (Table II weights, eq. 11 penalty)."""
    return load_controller()


@pytest.fixture(scope="session")
def solver_config():
    """The packaged NMPC solver configuration (Table III and safeguards)."""
    return load_solver()


@pytest.fixture(scope="session")
def nmpc_build(vehicle, controller_config):
    """The compiled NMPC library for the packaged configuration, built (or loaded) once."""
    from companion.nmpc.codegen import build_solver_library

    return build_solver_library(vehicle, controller_config)


@pytest.fixture
def nmpc(nmpc_build, vehicle, controller_config, solver_config):
    """A fresh NMPC controller on the session's library (construction does not compile)."""
    from companion.nmpc import NmpcController

    controller = NmpcController(nmpc_build, vehicle, controller_config, solver_config)
    # the solver's figures must not depend on how loaded the test machine is: no wall-clock
    # budget here (tests/test_nmpc.py tests the budget on its own controller)
    controller.set_cycle_budget(0.0)
    return controller
