"""Processes that need the same missing build at once (the suite's workers, a companion started beside a
simulator) compile it once: the others wait for it (companion.cache.building) and load it."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import time

from companion.build import build_library
from companion.cache import building

SOURCE = {"probe.c": "double probe_thrice(double x) { return 3.0 * x; }\n"}


def _build(root: str) -> bool:
    return build_library("probe", SOURCE, kind="test", cache_root=root).compiled


def test_processes_needing_the_same_missing_library_compile_it_once(tmp_path):
    entry = build_library("probe", SOURCE, kind="test", cache_root=tmp_path / "first").library.parent.name
    root = tmp_path / "shared"
    root.mkdir()
    with concurrent.futures.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(time.sleep, [0.0, 0.0]))  # both workers started and idle
        with building(root / entry):  # the entry is being built elsewhere: both find it missing and wait
            builds = [pool.submit(_build, str(root)) for _ in range(2)]
            time.sleep(1.0)
            assert not any(b.done() for b in builds)
        compiled = sorted(b.result(timeout=60) for b in builds)
    assert compiled == [False, True]  # the first to get the entry built it; the other loaded it
