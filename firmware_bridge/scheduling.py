"""Real-time scheduling for the processes at either end of a link (Linux)."""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits

__all__ = ["pin_to_cpu", "set_realtime_priority", "single_threaded_blas"]


def set_realtime_priority(priority: int) -> None:
    """Run the calling thread under SCHED_FIFO at ``priority`` (1..99; needs CAP_SYS_NICE or root).

    A control loop that shares its cores with other work otherwise waits for the
    scheduler, milliseconds under load, which shows as the tail of the loop latency.
    The loops at both ends of the link block in select() between messages, so they
    do not starve other processes.
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"SCHED_FIFO priority must be in 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        raise RuntimeError(
            f"cannot run under SCHED_FIFO priority {priority}: {exc} (Linux only; needs CAP_SYS_NICE or root)"
        ) from exc


def pin_to_cpu(cpu: int) -> None:
    """Run the calling thread on CPU ``cpu`` only (Linux).

    A loop that the scheduler moves between cores starts each move on cold caches; pinned to a
    core of its own (kept free of other work, e.g. with the kernel's ``isolcpus``), it is never
    moved (``benchmarks/soak.py --pin`` measures what that changes).
    """
    available = os.sched_getaffinity(0)
    if cpu not in available:
        raise ValueError(f"CPU {cpu} is not one this process may run on: {sorted(available)}")
    os.sched_setaffinity(0, {cpu})


def single_threaded_blas() -> threadpool_limits:
    """Limit this process's BLAS/LAPACK thread pools to one thread, until the returned object's
    ``restore_original_limits()`` (or the end of its ``with`` block).

    The loop's linear algebra is on matrices of 4 to 17 rows, where a second thread buys nothing.
    OpenBLAS's pool, one thread per core by default, waits on the other cores; a core busy with
    other work (the autopilot, a simulator) then stalls each call that wakes the pool, and the NMPC
    runs out of its cycle budget (``benchmarks/blas_threads.py`` measures the flight both ways).
    """
    return threadpool_limits(limits=1, user_api="blas")
