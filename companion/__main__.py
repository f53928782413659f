"""Command line of the companion: ``python -m companion <command> ...``.

Each command is a pair: ``add_<command>(subparsers)`` declares its arguments and sets
``handler``; the handler takes the parsed namespace, delegates to its module and returns
the exit code. To add a command, write such a pair and list the adder in ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from .cli import add_logging_options, configure_logging, run_reporting_errors

__all__ = ["main", "build_parser", "COMMANDS"]

def _vehicle(args):
    from .config import load_vehicle

    return load_vehicle(args.vehicle)


def _add_vehicle_option(p):
    p.add_argument("--vehicle", metavar="YAML", default=None,
                   help="vehicle configuration file (default: the packaged Clover 4.2)")


def _add_scheduler_option(p):
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", default=None,
                   help="solve on this dask.distributed scheduler's workers instead of --workers local processes "
                        "(needs the 'campaign' extra)")


def _effectiveness(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"effectiveness must be finite and >= 0, got {text}")
    return value


def _json_value(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


# ------------------------------------------------------------------ equilibrium


def add_equilibrium(sub) -> None:
    p = sub.add_parser("equilibrium", help="optimal dynamic equilibrium state and Fig. 3 class of one fault pattern",
                       description="Solve eqs. (7)-(9) for rotor effectiveness M1..M4 (PX4 quad-X order: "
                                   "1 front-right, 2 rear-left, 3 front-left, 4 rear-right; 1 = healthy, 0 = lost).")
    p.add_argument("m", nargs=4, type=_effectiveness, metavar="M", help="effectiveness of rotors 1..4")
    p.add_argument("--json", action="store_true", help="print one JSON object with the CSV field names (null for NaN)")
    _add_vehicle_option(p)
    p.set_defaults(handler=run_equilibrium)


def _print_state(eq) -> None:
    print(f"roll, pitch    {eq.roll_rad:+.6f} {eq.pitch_rad:+.6f} rad")
    print(f"yaw rate       {eq.yaw_rate_radps:+.6f} rad/s")
    print(f"omega_de       {' '.join(f'{v:+.6f}' for v in eq.rate_radps)} rad/s (body)")
    print(f"u_de           {' '.join(f'{v:.6f}' for v in eq.thrust_n)} N")
    print(f"(q1^2+q2^2)_de {eq.tilt:.3e}")


def run_equilibrium(args) -> int:
    from .equilibrium import CLASSES, EquilibriumSolver, solve_descent

    vehicle = _vehicle(args)
    eq = EquilibriumSolver(vehicle).solve(args.m)
    descent = solve_descent(args.m, vehicle) if eq.class_letter in ("c", "d") else None
    if args.json:
        out = {k: _json_value(v) for k, v in eq.as_dict().items()}
        if eq.class_letter in ("c", "d"):
            out["descent_acceleration_mps2"] = descent.acceleration_mps2 if descent else None
        print(json.dumps(out))
        return 0
    print(f"m_hat          {' '.join(f'{v:g}' for v in eq.effectiveness)}")
    print(f"class          ({eq.class_letter}) {CLASSES[eq.class_letter]}")
    if eq.exists:
        _print_state(eq)
    if eq.class_letter in ("c", "d"):  # no hover within the gyro range: the gentlest constant descent
        if descent is None:
            print("descent        none: no constant descent either (thrust, tilt or gyro bounds)")
        else:
            print(f"descent        a = {descent.acceleration_mps2:.3f} m/s^2 downward "
                  f"(from 5 m: touchdown at {descent.touchdown_speed_mps(5.0):.2f} m/s); its equilibrium:")
            _print_state(descent.equilibrium)
    return 0


# ------------------------------------------------------------------ feasibility


def add_feasibility(sub) -> None:
    p = sub.add_parser("feasibility", help="feasibility maps (Fig. 3) as CSV and PNG",
                       description="Classify a grid of fault patterns (or a given list) and write "
                                   "DIR/feasibility_<name>.csv and .png.")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--pair", choices=("diagonal", "adjacent", "single"),
                      help="diagonal: rotors 1+2; adjacent: rotors 1+3; single: each rotor alone")
    what.add_argument("--patterns", metavar="FILE", help="text file, four effectiveness values per line")
    what.add_argument("--pattern", nargs=4, type=_effectiveness, action="append", metavar="M",
                      help="one fault pattern (repeatable)")
    p.add_argument("--grid", type=int, default=101, help="grid points per axis from 0 to 1 (default 101)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    _add_scheduler_option(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_vehicle_option(p)
    p.set_defaults(handler=run_feasibility)


def run_feasibility(args) -> int:
    from collections import Counter

    import numpy as np

    from .equilibrium import batch
    from .equilibrium import maps as fz

    vehicle = _vehicle(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.pair in fz.PAIRS:
        name, patterns = args.pair, fz.pair_patterns(args.pair, args.grid)
    elif args.pair == "single":
        name, patterns = "single", fz.single_patterns(args.grid)
    elif args.patterns:
        name, patterns = "patterns", fz.read_patterns(args.patterns)
    else:
        name, patterns = "patterns", np.array(args.pattern, dtype=float)
    results = batch.solve_patterns(patterns, vehicle, workers=args.workers, progress=not args.no_progress,
                                   description=f"feasibility {name}", scheduler=args.scheduler)
    descents = fz.descent_accelerations(results, vehicle, workers=args.workers)
    csv_path = fz.write_csv(results, out / f"feasibility_{name}.csv", descents)
    written = [csv_path]
    if name in fz.PAIRS:
        written.append(fz.plot_pair_map(results, name, out / f"feasibility_{name}.png", vehicle, descents))
    elif name == "single":
        written.append(fz.plot_single_map(results, out / f"feasibility_{name}.png", vehicle, descents))
    counts = Counter(r.class_letter for r in results)
    print(f"{len(results)} patterns: " + ", ".join(f"({k}) {counts.get(k, 0)}" for k in "abcd")
          + f"; of (c) and (d): {int(np.sum(np.isfinite(descents)))} with a descent")
    for path in written:
        print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------ table


def add_table(sub) -> None:
    p = sub.add_parser("table", help="the online DES reference table (build, query, path)")
    tsub = p.add_subparsers(dest="table_command", required=True)
    b = tsub.add_parser("build", help="build the table for the vehicle (reuses the cached one if current)")
    b.add_argument("--workers", type=int, default=2)
    _add_scheduler_option(b)
    b.add_argument("--force", action="store_true", help="rebuild even if a current table exists")
    b.add_argument("--no-progress", action="store_true")
    _add_vehicle_option(b)
    b.set_defaults(handler=run_table_build)
    q = tsub.add_parser("query", help="interpolated reference for one fault estimate")
    q.add_argument("m", nargs=4, type=_effectiveness, metavar="M", help="effectiveness of rotors 1..4")
    q.add_argument("--json", action="store_true")
    _add_vehicle_option(q)
    q.set_defaults(handler=run_table_query)
    w = tsub.add_parser("path", help="print where the table of the vehicle is cached")
    _add_vehicle_option(w)
    w.set_defaults(handler=run_table_path)


def run_table_build(args) -> int:
    import time

    from .equilibrium import batch
    from .equilibrium import table as rt

    vehicle = _vehicle(args)
    path = rt.table_path(vehicle)
    if args.force and path.exists():
        path.unlink()
    start = time.perf_counter()
    with batch.on_cluster(args.scheduler):
        table = rt.load_table(vehicle, build=True, workers=args.workers, progress=not args.no_progress)
    elapsed = time.perf_counter() - start
    counts, descents = table.class_counts(), table.descent_counts()
    print(f"table {path} ({table.axis.size}^4 nodes, {elapsed:.1f} s): "
          + ", ".join(f"({k}) {counts[k]}" for k in "abcd")
          + f"; of (c) and (d): {descents['descent']} descents, {descents['none']} without any equilibrium")
    return 0


def run_table_query(args) -> int:
    import dataclasses

    from .equilibrium import table as rt

    ref = rt.load_table(_vehicle(args), build=False).query(args.m)
    if args.json:
        print(json.dumps(dataclasses.asdict(ref)))
    else:
        for field in dataclasses.fields(ref):
            print(f"{field.name:16s} {getattr(ref, field.name)}")
    return 0


def run_table_path(args) -> int:
    from .equilibrium import table as rt

    print(rt.table_path(_vehicle(args)))
    return 0


# ------------------------------------------------------------------ run (the companion process)


def add_run(sub) -> None:
    from .run_command import add_run_arguments

    p = sub.add_parser("run", help="the companion process: MAVLink telemetry in, per-motor commands out",
                       description="One control cycle per HIGHRES_IMU (see docs/px4.md and the MAVLink contract).")
    add_run_arguments(p)
    p.add_argument("--variant", choices=("proposed", "no-des", "no-des-no-penalty"), default="proposed",
                   help="fault-tolerant controller variant (used when --controller is not given)")
    p.add_argument("--controller-config", metavar="YAML", type=Path, default=None,
                   help="controller file (schema: controller; weights, period, diagnosis, disturbance estimate; "
                        "default: the packaged Table II settings; see docs/configuration.md)")
    p.add_argument("--solver-config", metavar="YAML", type=Path, default=None,
                   help="NMPC solver file (schema: nmpc_solver; default: the packaged Table III settings)")
    p.add_argument("--record", type=Path, default=None, help="also write the controller's cycle records (npz) here")
    p.set_defaults(handler=run_companion, controller=None)  # None: the fault-tolerant controller below


def run_companion(args) -> int:
    from .config import load_controller, load_solver
    from .ftc import FaultTolerantController
    from .run_command import run_from_args

    if args.controller and (args.controller_config or args.solver_config):
        raise ValueError("--controller-config and --solver-config configure the fault-tolerant controller; "
                         f"the factory {args.controller!r} given with --controller reads its own settings")
    # loaded before the link opens: a bad file fails at once, naming the file and the key
    settings, solver = load_controller(args.controller_config), load_solver(args.solver_config)
    built = []

    def factory(vehicle):
        ctrl = FaultTolerantController.build(args.variant, vehicle=vehicle, controller=settings, solver=solver, progress=False)
        ctrl.recording = args.record is not None
        built.append(ctrl)
        return ctrl

    try:
        return run_from_args(args, None if args.controller else factory)
    finally:
        if args.record is not None and built:
            built[0].save_records(args.record)
            print(f"cycle records written to {args.record}")


# ------------------------------------------------------------------ replay


def add_replay(sub) -> None:
    p = sub.add_parser("replay", help="run a recorded .tlog or PX4 .ulg through diagnosis, the table and the NMPC",
                       description="Writes DIR/replay.csv and DIR/replay.png; prints a summary.")
    p.add_argument("log", type=Path, help=".tlog (MAVLink) or .ulg (PX4) file")
    p.add_argument("--out", type=Path, default=Path("out/replay"))
    _add_vehicle_option(p)
    p.add_argument("--nmpc", action="store_true", help="also compute the commands the NMPC would have sent")
    _add_motor_channels_option(p)
    p.add_argument("--allow-ground", action="store_true",
                   help="replay even if the vehicle never counts as airborne (otherwise an error, exit 2)")
    p.set_defaults(handler=run_replay)


def _motor_channels(text: str) -> tuple[int, ...]:
    try:
        channels = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected four output numbers A,B,C,D, got {text!r}") from None
    if len(channels) != 4:
        raise argparse.ArgumentTypeError(f"expected four output numbers A,B,C,D, got {text!r}")
    return channels


def _add_motor_channels_option(p):
    p.add_argument("--motor-channels", type=_motor_channels, default=None, metavar="A,B,C,D",
                   help="the .ulg actuator_outputs channels (1-based) of rotors 1-4 in PX4 order, e.g. 5,6,7,8 "
                        "for the lift motors of a VTOL (default: from PWM_MAIN_FUNCn or actuator_motors)")


def run_replay(args) -> int:
    from .config import load_vehicle
    from .replay import replay, write_outputs

    result = replay(args.log, load_vehicle(args.vehicle), with_nmpc=args.nmpc, motor_channels=args.motor_channels,
                    allow_ground=args.allow_ground)
    summary = write_outputs(result, args.out)
    for key, value in summary.items():
        print(f"{key:<20} {value}")
    print(f"wrote {args.out}/replay.csv and replay.png")
    for warning in summary["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------ identify


def add_identify(sub) -> None:
    p = sub.add_parser("identify", help="identify the vehicle's parameters from a log of healthy flight",
                       description="Least squares on the force and torque equations over the airborne part of LOG; "
                                   "writes a vehicle YAML (parameters the log does not determine are kept from the "
                                   "start vehicle, each line says which).")
    p.add_argument("log", type=Path, help=".tlog (MAVLink) or .ulg (PX4) file of a healthy flight")
    p.add_argument("--out", type=Path, required=True, metavar="VEHICLE.yaml", help="the identified vehicle file")
    p.add_argument("--vehicle", metavar="YAML", default=None,
                   help="start vehicle: geometry, held and undetermined parameters (default: the packaged Clover 4.2)")
    p.add_argument("--hold", choices=("mass", "inertia"), default="mass",
                   help="the absolute reference the log cannot give: the start's mass (default) or its inertia")
    _add_motor_channels_option(p)
    p.set_defaults(handler=run_identify)


def run_identify(args) -> int:
    from firmware_bridge.logs import read_log

    from .config import default_path, load_vehicle
    from .identify import identify, write_vehicle

    start = load_vehicle(args.vehicle)
    result = identify(read_log(args.log, motor_channels=args.motor_channels), start, hold=args.hold)
    for key, value in result.summary().items():
        print(f"{key:<28} {value}")
    write_vehicle(result, args.out, Path(args.vehicle).name if args.vehicle else default_path("vehicle").name)
    print(f"wrote {args.out}")
    return 0


# ------------------------------------------------------------------ entry point

COMMANDS = [add_equilibrium, add_feasibility, add_table, add_run, add_replay, add_identify]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m companion", description="Fault-tolerant quadcopter companion")
    add_logging_options(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args)
    return run_reporting_errors(args.handler, args)


if __name__ == "__main__":
    sys.exit(main())
