"""The compiled NMPC against its own baseline: the same closed loop, at equal work and at the defaults.

    python benchmarks/nmpc_equal_work.py [--rounds 3] [--cpu 1]

The closed loop of ``benchmarks/nmpc.py`` (a 3 s hover, rotor 1 losing 40 % at 1 s, the NMPC told
the truth; ``sim.plant`` at 1 kHz, 5 ms period), flown by two solver libraries built here from the
same generated problem functions:

- current: this checkout's ``companion/nmpc`` (``codegen.solver_sources``);
- baseline: the solver as it was at :data:`BASELINE_COMMIT`: its ``cgmres.c`` and ``cgmres.h`` read
  from git, the problem functions it called, the translation unit and header as it had them (no
  ``tanh`` fast path, no sparsity patterns); its build is byte for byte that commit's (same hash).

Settings, each flown by both (a warm-up flight, then ``--rounds`` flights; the two builds fly theirs
in lockstep, ``benchmarks/nmpc.py``'s ``fly_together``: each period both take their update, A B then
B A, so their timings are taken microseconds apart and a machine whose speed swings slows both
alike; every update timed with its Python wrapper, medians over all rounds):

- equal work, diagonal: the GMRES tolerances at 0, so every update runs k_max = 20 iterations (as
  AutoGenU does), the current solver with the diagonal preconditioner, the baseline's only one:
  the cost of one iteration;
- equal work, Riccati: the same with the current default preconditioner (an iteration costs a
  rollout and a preconditioner solve, and 20 of them solve far more precisely than the baseline's);
- defaults: the packaged solver settings (GMRES stops at its tolerance; the Riccati preconditioner,
  1-2 iterations where the diagonal needs 5-19; the Newton correction of a drifted update);
- defaults, diagonal: the same with the diagonal preconditioner.

Targets: equal work <= 0.75 x the baseline's time, defaults <= 0.8 x. The largest thrust
difference between the two flights of each setting is reported (the solutions agree to the
GMRES tolerance, not to the bit). Needs git (the baseline is read from this checkout's history)
and a C compiler.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import harness
import numpy as np
from nmpc import VEHICLE, fly_together  # benchmarks/nmpc.py

from companion import model
from companion.compiled import generate_c
from companion.config import load_controller, load_solver
from companion.nmpc import NmpcController, NmpcParameters, codegen
from companion.nmpc.problem import build_problem
from sim.plant import Fault

#: the solver before its speed-ups: the baseline every run is compared with
BASELINE_COMMIT = "e34209e5192bd5ab28f760b05e357658fd5b2ee7"
BASELINE_FUNCTIONS = 5  # the problem functions it called: f, hxu, phix, hv0, hv0_jac
TARGETS = {"equal_work_diagonal": 0.75, "equal_work_riccati": 0.75, "defaults": 0.8, "defaults_diagonal": 0.8}
FLIGHT_S = 3.0


def baseline_sources(vehicle, controller) -> dict[str, str]:
    """The solver sources at :data:`BASELINE_COMMIT` around today's generated problem functions."""
    problem = build_problem(vehicle, controller)
    files = codegen.solver_sources(problem, controller.weights)
    files.update(generate_c(problem.generated()[:BASELINE_FUNCTIONS], codegen.MODEL_NAME))
    for name in ("cgmres.c", "cgmres.h"):
        files[name] = _git_show(f"{BASELINE_COMMIT}:companion/nmpc/{name}")
    dims = files["ftc_nmpc_dims.h"].splitlines(keepends=True)
    files["ftc_nmpc_dims.h"] = "".join(line for line in dims if not line.startswith(("#define FTC_FX_", "#define FTC_FU_")))
    unity = files[codegen.UNITY_NAME].replace(codegen.TANH_FAST_PATH, "").replace("#undef tanh\n", "")
    files[codegen.UNITY_NAME] = unity.replace('#include "cgmres.c"\n', BASELINE_SHIM)
    return files


#: What today's wrapper calls and the baseline lacks, added around it: its reset has no ``resumed`` argument
#: (its horizon always grew back at alpha), and it has no refinement (``ftc_nmpc_set_refinement``: steps
#: repeated in an emergency descent, 1 elsewhere). The benchmark's flights (engagements only, ``resumed`` 0;
#: no descent, refinement 1) leave both exact.
BASELINE_SHIM = """#define ftc_nmpc_reset ftc_nmpc_reset_baseline
#include "cgmres.c"
#undef ftc_nmpc_reset
int ftc_nmpc_reset(ftc_nmpc* s, double t0, const double* x0, const double* params, int resumed, double* u_out, double* info) {
    (void)resumed;
    return ftc_nmpc_reset_baseline(s, t0, x0, params, u_out, info);
}
void ftc_nmpc_set_refinement(ftc_nmpc* s, int steps) { (void)s; (void)steps; }
"""


def _git_show(spec: str) -> str:
    try:
        return subprocess.run(["git", "-C", str(harness.ROOT), "show", spec], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"nmpc_equal_work: cannot read the baseline {spec} from git ({exc}); run it in a git checkout with its history") from exc


def flights(builds: dict, solver, rounds: int) -> dict[str, dict]:
    """Per-update times (us), GMRES iterations and thrusts of every build's flights, flown in lockstep."""
    vehicle, controller = VEHICLE, load_controller()
    hover = NmpcParameters.hover(vehicle, controller)
    faulty = hover.replace(effectiveness=(0.6, 1.0, 1.0, 1.0))

    def params_at(t):
        return faulty if t >= 1.0 - 1e-9 else hover

    ctrls = {name: NmpcController(build, vehicle, controller, solver) for name, build in builds.items()}
    out = {name: {"us": [], "gmres": [], "u": None} for name in builds}
    fly_together(ctrls, model.hover_state(), 0.3, params_at)  # warm-up: page faults, caches
    for _ in range(rounds):
        for name, run in fly_together(ctrls, model.hover_state(), FLIGHT_S, params_at, (Fault(1.0, 1, 0.6),)).items():
            if "diverged_at_s" in run:
                raise RuntimeError(f"{name}: the benchmark flight diverged at {run['diverged_at_s']:.3f} s")
            out[name]["us"].append(run["us"])
            out[name]["gmres"].append(run["gmres"])
            out[name]["u"] = run["u"]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3, help="flights of each build per setting (default 3)")
    parser.add_argument("--cpu", type=int, default=None, help="the CPU to pin to (default: the last)")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    vehicle, controller = VEHICLE, load_controller()
    with tempfile.TemporaryDirectory() as tmp:
        builds = {
            "current": codegen.build_solver_library(vehicle, controller, cache_root=Path(tmp)),
            "baseline": codegen.build_sources(baseline_sources(vehicle, controller), vehicle, controller, cache_root=Path(tmp)),
        }
        defaults = load_solver()
        equal = dataclasses.replace(defaults, gmres_tolerance=0.0, gmres_absolute_tolerance=0.0)
        settings = {"equal_work_diagonal": dataclasses.replace(equal, preconditioner="diagonal"),
                    "equal_work_riccati": dataclasses.replace(equal, preconditioner="riccati"), "defaults": defaults,
                    "defaults_diagonal": dataclasses.replace(defaults, preconditioner="diagonal")}
        results = {label: flights(builds, solver, args.rounds) for label, solver in settings.items()}

    figures: dict = {"baseline_commit": BASELINE_COMMIT, "rounds": args.rounds, "cpu": cpu,
                     "updates_per_flight": int(round(FLIGHT_S / 0.005))}
    print(f"C/GMRES NMPC, this checkout against the solver at {BASELINE_COMMIT[:10]}: the closed loop of benchmarks/nmpc.py, "
          f"{args.rounds} flights each in lockstep, pinned to CPU {cpu}")
    print(f"{'setting':<20} {'GMRES it (cur/base)':>19} {'current us':>11} {'baseline us':>12} {'ratio':>6} {'target':>7} {'max du N':>9}")
    for label, res in results.items():
        cur, base = (float(np.median(np.concatenate(res[k]["us"]))) for k in ("current", "baseline"))
        its = [float(np.median(np.concatenate(res[k]["gmres"]))) for k in ("current", "baseline")]
        du = float(np.abs(res["current"]["u"] - res["baseline"]["u"]).max())
        ratio = cur / base
        print(f"{label:<20} {f'{its[0]:.0f} / {its[1]:.0f}':>19} {cur:>11.1f} {base:>12.1f} {ratio:>6.3f} {TARGETS[label]:>7.2f} {du:>9.2e}")
        figures.update({
            f"{label}_gmres_iterations_median": its[0],
            f"{label}_baseline_gmres_iterations_median": its[1],
            f"{label}_update_median_us": round(cur, 2),
            f"{label}_baseline_update_median_us": round(base, 2),
            f"{label}_ratio_to_baseline": round(ratio, 4),
            f"{label}_target_ratio": TARGETS[label],
            f"{label}_meets_target": ratio <= TARGETS[label],
            f"{label}_max_thrust_difference_n": du,
        })
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
