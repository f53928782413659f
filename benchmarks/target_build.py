"""The NMPC's generated C built for the Raspberry Pi 4 (aarch64, Cortex-A72): it compiles, and under
qemu it gives the results of the x86-64 build.

    python benchmarks/target_build.py [--updates 300] [--mcpu cortex-a72]

Needs a cross compiler and qemu's user-mode emulator (Debian: ``apt-get install
gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user``). Without them it says so and exits 2:
nothing is checked then (no test stands in for it).

1. Flies the paper's Fig. 4 scenario in this process (``sim.runner``, cycle budget off) up to
   ``--updates`` NMPC calls past its first fault at 3 s, and records every call the controller
   makes into the compiled solver (``CgmresSolver.reset`` and ``update``: time s, state,
   parameter rows) and what the library returned (status, first-stage thrusts N, the figures
   of ``companion.nmpc.solver.INFO_FIELDS``).
2. Takes the library's sources as cached by ``companion.nmpc.codegen.build_solver_library``
   (casadi's generated problem functions and ``cgmres.c``, one unity file) and a small driver (a C
   ``main`` that creates the solver with the recorded settings, makes the recorded calls and
   prints each result in hexadecimal floating point), and compiles both with the library's own
   flags (without ``-shared -fPIC`` and the host's machine flags): for x86-64 with the host's
   compiler, and for aarch64 with ``aarch64-linux-gnu-gcc -static -mcpu=cortex-a72``.
3. Runs the x86-64 driver natively and the aarch64 one under ``qemu-aarch64`` and compares, call
   by call: the statuses must be equal and the thrusts within 1e-2 N (about one step of a
   1000-step PWM range on the Clover: below what a motor can be told; a 1e-3 N bound failed the
   x86-64 build against itself on glibc's generic libm, 1.15 mN, once the Riccati preconditioner
   and the Newton correction were the defaults), or, at a call where the x86-64 build itself moves
   further when its input moves by one unit in the last place, within that (below); it counts the
   calls whose thrusts and figures are bit-identical, and gives the largest
   differences and the first call that differs. The x86-64 driver must give the recorded library
   results bit for bit (same sources and flags).
4. The x86-64 build's own sensitivity, per call: the same driver on the same calls with every
   nonzero component of each call's state moved by one unit in the last place (relative 2^-52,
   a random sign per component, :data:`PERTURBED_RUNS` seeded runs); the largest thrust change
   over the runs is what a last-bit difference can do at that call. Most calls move by far less
   than the bound; at the first fault's onset, where the update has not converged (||F|| near 1
   where it is 1e-3 in the hover), one call's thrust moves by up to 0.11 N: there no build of
   any libm could be held to 1e-2 N, and the aarch64 build is held to what the x86-64 build does
   to itself.

Why not bit for bit: ``-std=c99`` keeps floating-point contraction off (no fused multiply-add,
which the Cortex-A72 has), so both targets round the same arithmetic the same way, but the
generated model calls the C library's ``tanh``, ``exp`` and ``hypot``, whose last bit differs
between implementations, and the solver's iterations (GMRES stopping on a tolerance) carry a
last-bit difference on. Baseline, measured in the same run: the same x86-64 binary with glibc's
FMA/AVX2 variants of those functions switched off (``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA``,
what an x86-64 CPU without FMA runs): the difference it makes is the x86 build's own spread
across machines, and the aarch64 build's is to be read against it. The last line is one JSON
object of the figures; the exit code is 1 when a check fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import harness

harness.measure_this_checkout()

CROSS_CC = "aarch64-linux-gnu-gcc"
QEMU = "qemu-aarch64"
#: N: about one step of a 1000-step PWM range on the Clover ((u_max - u_min) / 1000 = 9.96 mN), a thrust
#: difference no motor can be told
THRUST_TOLERANCE_N = 1e-2
GMRES_ITERATIONS = 5  # index of "gmres_iterations" in companion.nmpc.solver.INFO_FIELDS
#: seeded runs of the x86-64 driver on states moved by one unit in the last place (its own sensitivity)
PERTURBED_RUNS = 8
#: the x86-64 binary on glibc's generic libm variants: the baseline of a last-bit difference's effect
GENERIC_LIBM_ENV = {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}
FAULT_TIME_S = 3.0  # fig4's first fault
INSTALL_HINT = "apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user"


# --------------------------------------------------------------------------- recording
def record_calls(updates: int):
    """Fly fig4 until ``updates`` solver calls after its first fault; the calls, the settings and the library."""
    import numpy as np

    from companion.ftc import FaultTolerantController
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    sc = load_scenario("fig4")
    sc = dataclasses.replace(sc, duration_s=FAULT_TIME_S + (updates + 10) * sc.control_period_s)
    ctrl = FaultTolerantController.build("proposed", vehicle=sc.vehicle, progress=False)
    solver = ctrl.nmpc._c  # the loaded CgmresSolver: the ctypes calls into the compiled library
    calls, other = [], []

    def recorded(name, original):
        def call(t, x, params, *resumed):  # reset's resumed flag (a restart in flight) is its own op
            x_in, p_in = np.array(x, dtype=float), np.array(params, dtype=float)
            rc = original(t, x, params, *resumed)
            calls.append(("resume" if any(resumed) else name, float(t), x_in, np.broadcast_to(p_in, solver.params_buffer.shape).copy(), int(rc),
                          solver.thrust_n.copy(), solver.info.copy()))
            return rc
        return call

    def refused(name, original):
        def call(*args):
            other.append(name)
            return original(*args)
        return call

    solver.reset = recorded("reset", solver.reset)
    solver.update = recorded("update", solver.update)
    for name in ("newton", "set_solution"):  # calls that change the solver's state outside reset/update
        setattr(solver, name, refused(name, getattr(solver, name)))
    run_scenario(sc, ctrl)
    first = next(i for i, c in enumerate(calls) if c[1] >= FAULT_TIME_S)
    if other:
        raise RuntimeError(f"the flight called {sorted(set(other))} on the solver: the driver replays reset and update only")
    # the driver starts from a reset: take the calls from the start, at most `updates` past the fault
    return calls[: first + updates], first, solver._settings, ctrl.nmpc


def _hex(v: float) -> str:
    return float(v).hex()


def write_calls(path: Path, settings, calls) -> None:
    """The driver's input: the settings in the struct's order, then one line per call."""
    fields = [name for name, _ in settings._fields_]
    lines = [" ".join(str(getattr(settings, f)) if isinstance(getattr(settings, f), int) else _hex(getattr(settings, f))
                      for f in fields)]
    for name, t, x, p, *_ in calls:
        lines.append(" ".join([name, _hex(t), *(_hex(v) for v in x), *(_hex(v) for v in p.ravel())]))
    path.write_text("\n".join(lines) + "\n")


def write_perturbed_calls(path: Path, settings, calls, seed: int) -> None:
    """The calls of ``write_calls`` with every state component moved by one unit in the last place
    (x (1 +- 2^-52), the sign drawn per component from ``seed``; a zero stays zero)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    moved = [(name, t, x + x * rng.choice([-1.0, 1.0], size=x.shape) * 2.0**-52, p, *rest) for name, t, x, p, *rest in calls]
    write_calls(path, settings, moved)


def sensitivity(reference, runs) -> list[float]:
    """Per call, the largest thrust difference (N) of any of ``runs`` from ``reference`` (driver results)."""
    return [max((abs(x - y) for run in runs for x, y in zip(run[i][1][:4], reference[i][1][:4])), default=0.0)
            for i in range(len(reference))]


def driver_source(settings) -> str:
    """A C main that reads the settings and the calls (``write_calls``), makes them and prints the results."""
    import ctypes

    reads = []
    for name, kind in settings._fields_:
        fmt = "%d" if kind is ctypes.c_int else "%la"
        reads.append(f'    if (scanf("{fmt}", &s.{name}) != 1) return fail("settings.{name}");')
    body = "\n".join(reads)
    return f"""/* generated by benchmarks/target_build.py: replays recorded solver calls, prints the results */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "cgmres.h"

static int fail(const char *what) {{ fprintf(stderr, "driver: cannot read %s\\n", what); return 3; }}

int main(void) {{
    ftc_nmpc_settings s;
{body}
    int nx, nv, np;
    ftc_nmpc_sizes(&nx, &nv, &np);
    ftc_nmpc *solver = ftc_nmpc_create(&s);
    if (!solver) return fail("solver (create failed)");
    size_t pn = (size_t)(s.grid_points + 1) * (size_t)np;
    double *x = malloc((size_t)nx * sizeof *x), *p = malloc(pn * sizeof *p), u[4], info[FTC_INFO_SIZE];
    char op[16];
    double t;
    while (scanf("%15s %la", op, &t) == 2) {{
        for (int i = 0; i < nx; i++) if (scanf("%la", &x[i]) != 1) return fail("state");
        for (size_t i = 0; i < pn; i++) if (scanf("%la", &p[i]) != 1) return fail("parameters");
        int rc = strcmp(op, "update") == 0 ? ftc_nmpc_update(solver, t, x, p, u, info)
                                           : ftc_nmpc_reset(solver, t, x, p, strcmp(op, "resume") == 0, u, info);
        printf("%d", rc);
        for (int i = 0; i < 4; i++) printf(" %a", u[i]);
        for (int i = 0; i < FTC_INFO_SIZE; i++) printf(" %a", info[i]);
        printf("\\n");
    }}
    ftc_nmpc_destroy(solver);
    free(x);
    free(p);
    return 0;
}}
"""


# --------------------------------------------------------------------------- building and running
def compile_driver(cc: str, flags: list[str], sources: Path, driver: Path, out: Path) -> float:
    """Compile the driver and the library's unity file; seconds taken. Raises RuntimeError with the compiler's output."""
    from companion.nmpc.codegen import UNITY_NAME

    cmd = [cc, *flags, "-I", str(sources), str(driver), str(sources / UNITY_NAME), "-o", str(out), "-lm"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    return time.perf_counter() - start


def run_driver(cmd: list[str], calls_path: Path, env: dict | None = None) -> list[tuple[int, list[float]]]:
    with open(calls_path) as stdin:
        proc = subprocess.run(cmd, stdin=stdin, capture_output=True, text=True, check=False,
                              env=None if env is None else dict(os.environ, **env))
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}:\n{proc.stderr[-2000:]}")
    rows = []
    for line in proc.stdout.splitlines():
        rc, *values = line.split()
        rows.append((int(rc), [float.fromhex(v) for v in values]))
    return rows


def _bits(values) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def compare(a, b) -> dict:
    """Call-by-call comparison of two drivers' (or a driver's and the library's) results."""
    statuses = sum(ra != rb for (ra, _), (rb, _) in zip(a, b))
    same = [_bits(va) == _bits(vb) for (_, va), (_, vb) in zip(a, b)]
    identical = sum(same)
    first = next((i for i, s in enumerate(same) if not s), None)
    thrust = max((abs(x - y) for (_, va), (_, vb) in zip(a, b) for x, y in zip(va[:4], vb[:4])), default=0.0)
    # the figures after the four thrusts: INFO_FIELDS, ||F|| first, the GMRES iterations sixth
    residual = max((abs(va[4] - vb[4]) / max(abs(va[4]), abs(vb[4]), 1e-300) for (_, va), (_, vb) in zip(a, b) if va[4] != vb[4]),
                   default=0.0)
    iterations = sum(va[4 + GMRES_ITERATIONS] != vb[4 + GMRES_ITERATIONS] for (_, va), (_, vb) in zip(a, b))
    return {"calls": min(len(a), len(b)), "length_mismatch": len(a) != len(b), "status_mismatches": statuses,
            "bit_identical_calls": identical, "first_differing_call": first, "thrust_max_abs_difference_n": thrust,
            "residual_max_relative_difference": residual, "gmres_iteration_mismatches": iterations}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=300, help="solver calls compared past the first fault (default 300)")
    parser.add_argument("--mcpu", default="cortex-a72", help="the aarch64 CPU compiled for (default cortex-a72, the Pi 4's)")
    parser.add_argument("--keep", type=Path, help="keep the sources, drivers and outputs in this folder")
    args = parser.parse_args(argv)
    missing = [tool for tool in (CROSS_CC, QEMU) if shutil.which(tool) is None]
    if missing:
        print(f"target_build: {' and '.join(missing)} not found: NOTHING CHECKED. Install them (Debian: {INSTALL_HINT}) "
              "and run again.", file=sys.stderr)
        print(json.dumps({"checked": False, "missing_tools": missing}))
        return 2
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from companion.build import find_compiler
    from companion.nmpc.codegen import build_solver_library

    start = time.perf_counter()
    calls, first, settings, nmpc = record_calls(args.updates)
    settings = type(settings).from_buffer_copy(settings)
    settings.cycle_budget_s = 0.0  # as flown: the runner's flights have no wall-clock budget
    build = build_solver_library(nmpc.vehicle, nmpc.controller)
    flags = [f for f in build.manifest["flags"] if f not in ("-shared", "-fPIC") and not f.startswith("-m")]
    with tempfile.TemporaryDirectory(prefix="target-build-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        sources = build.library.parent
        driver = work / "driver.c"
        driver.write_text(driver_source(settings))
        calls_path = work / "calls.txt"
        write_calls(calls_path, settings, calls)
        host_cc = find_compiler()
        x86_s = compile_driver(host_cc, flags, sources, driver, work / "driver-x86_64")
        arm_flags = [*flags, f"-mcpu={args.mcpu}", "-static"]
        arm_s = compile_driver(CROSS_CC, arm_flags, sources, driver, work / "driver-aarch64")
        t0 = time.perf_counter()
        x86 = run_driver([str(work / "driver-x86_64")], calls_path)
        x86_run_s = time.perf_counter() - t0
        generic = run_driver([str(work / "driver-x86_64")], calls_path, GENERIC_LIBM_ENV)
        perturbed = []
        for seed in range(PERTURBED_RUNS):
            path = work / f"calls.moved{seed}.txt"
            write_perturbed_calls(path, settings, calls, seed)
            perturbed.append(run_driver([str(work / "driver-x86_64")], path))
        t0 = time.perf_counter()
        arm = run_driver([QEMU, str(work / "driver-aarch64")], calls_path)
        arm_run_s = time.perf_counter() - t0
        arch = subprocess.run(["file", "-b", str(work / "driver-aarch64")], capture_output=True, text=True, check=False).stdout.strip()
    library = [(rc, [*u.tolist(), *info.tolist()]) for _, _, _, _, rc, u, info in calls]
    arm_vs_x86 = compare(x86, arm)
    x86_vs_library = compare(library, x86)
    baseline = compare(x86, generic)
    sens = sensitivity(x86, perturbed)
    arm_diff = [max(abs(x - y) for x, y in zip(va[:4], vb[:4])) for (_, va), (_, vb) in zip(x86, arm)]
    over_bound = [i for i, d in enumerate(arm_diff) if d > THRUST_TOLERANCE_N]
    unexplained = [i for i in over_bound if arm_diff[i] > sens[i]]
    sensitive = sum(s > THRUST_TOLERANCE_N for s in sens)
    worst = max(range(len(arm_diff)), key=arm_diff.__getitem__)  # the call where aarch64 differs most
    ok = (not arm_vs_x86["length_mismatch"] and arm_vs_x86["status_mismatches"] == 0 and not unexplained
          and arm_vs_x86["calls"] == len(calls) and x86_vs_library["bit_identical_calls"] == len(calls))
    statuses = {}
    for rc, _ in x86:
        statuses[rc] = statuses.get(rc, 0) + 1
    rows = [
        ("calls replayed", f"{len(calls)} (reset and updates of fig4 from 0 s, {len(calls) - first} after the fault at 3 s)"),
        ("statuses (x86-64)", ", ".join(f"{k}: {v}" for k, v in sorted(statuses.items()))),
        ("x86-64 build", f"{host_cc} {' '.join(flags)} ({x86_s:.1f} s), run {x86_run_s:.2f} s"),
        ("aarch64 build", f"{CROSS_CC} {' '.join(arm_flags)} ({arm_s:.1f} s), run under {QEMU} {arm_run_s:.2f} s"),
        ("aarch64 binary", arch or "?"),
        ("aarch64 vs x86-64", f"{arm_vs_x86['status_mismatches']} status mismatches, {arm_vs_x86['bit_identical_calls']}/"
                              f"{arm_vs_x86['calls']} calls bit-identical, thrusts within "
                              f"{arm_vs_x86['thrust_max_abs_difference_n']:.3g} N (bound {THRUST_TOLERANCE_N:g} N), ||F|| within "
                              f"{arm_vs_x86['residual_max_relative_difference']:.3g} (relative), GMRES iterations differ in "
                              f"{arm_vs_x86['gmres_iteration_mismatches']} calls"),
        ("  first differing call", str(arm_vs_x86["first_differing_call"])),
        ("  over the bound", f"{len(over_bound)} calls {over_bound[:10]}, {len(unexplained)} of them beyond the x86-64 "
                             f"build's own sensitivity there"),
        ("x86-64, state moved 1 ulp", f"{PERTURBED_RUNS} runs: thrusts move by up to {max(sens):.3g} N (call "
                                      f"{sens.index(max(sens))}); {sensitive} calls move beyond {THRUST_TOLERANCE_N:g} N"),
        ("baseline: x86-64, generic libm", f"{baseline['status_mismatches']} status mismatches, {baseline['bit_identical_calls']}/"
                                           f"{baseline['calls']} calls bit-identical (first differing: {baseline['first_differing_call']}), "
                                           f"thrusts within {baseline['thrust_max_abs_difference_n']:.3g} N, ||F|| within "
                                           f"{baseline['residual_max_relative_difference']:.3g}, GMRES iterations differ in "
                                           f"{baseline['gmres_iteration_mismatches']} calls"),
        ("x86-64 driver vs the library", f"{x86_vs_library['bit_identical_calls']}/{x86_vs_library['calls']} calls bit-identical"),
        ("verdict", f"PASS: the aarch64 build gives the x86-64 build's results (statuses equal, thrusts within {THRUST_TOLERANCE_N:g} N "
                    "or within the x86-64 build's own 1-ulp sensitivity)" if ok else "FAIL"),
    ]
    harness.print_rows(rows)
    print(json.dumps({
        "checked": True,
        "passed": ok,
        "mcpu": args.mcpu,
        "calls": len(calls),
        "calls_after_fault": len(calls) - first,
        "aarch64_status_mismatches": arm_vs_x86["status_mismatches"],
        "aarch64_bit_identical_calls": arm_vs_x86["bit_identical_calls"],
        "aarch64_thrust_max_abs_difference_n": arm_vs_x86["thrust_max_abs_difference_n"],
        "aarch64_residual_max_relative_difference": arm_vs_x86["residual_max_relative_difference"],
        "aarch64_gmres_iteration_mismatches": arm_vs_x86["gmres_iteration_mismatches"],
        "aarch64_first_differing_call": arm_vs_x86["first_differing_call"],
        "thrust_tolerance_n": THRUST_TOLERANCE_N,
        "aarch64_calls_over_tolerance": len(over_bound),
        "aarch64_calls_beyond_x86_sensitivity": len(unexplained),
        "x86_one_ulp_runs": PERTURBED_RUNS,
        "x86_one_ulp_thrust_max_change_n": max(sens),
        "x86_one_ulp_calls_over_tolerance": sensitive,
        "aarch64_to_x86_sensitivity_ratio_at_worst_call": arm_diff[worst] / max(sens[worst], 1e-300),
        "baseline_generic_libm_bit_identical_calls": baseline["bit_identical_calls"],
        "baseline_generic_libm_thrust_max_abs_difference_n": baseline["thrust_max_abs_difference_n"],
        "baseline_generic_libm_status_mismatches": baseline["status_mismatches"],
        "baseline_generic_libm_gmres_iteration_mismatches": baseline["gmres_iteration_mismatches"],
        "x86_driver_bit_identical_to_library_calls": x86_vs_library["bit_identical_calls"],
        "aarch64_compile_s": round(arm_s, 2),
        "qemu_run_s": round(arm_run_s, 2),
        "x86_run_s": round(x86_run_s, 3),
        "wall_s": round(time.perf_counter() - start, 1),
    }))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
