"""Command line of the simulator.

    python -m sim scenario FILE --variant proposed|no-des|no-des-no-penalty --out DIR [--compare] [--backend paper|rotorpy]
    python -m sim run --scenario FILE [--lockstep | --realtime]      (the mock autopilot, over MAVLink)
    python -m sim campaign SPEC.yaml --out DIR [--scheduler tcp://HOST:8786 | --workers N] [--csv]
    python -m sim campaign-report DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from companion.cli import add_logging_options, configure_logging, run_reporting_errors
from companion.ftc import VARIANTS, FaultTolerantController

from . import autopilot
from .metrics import diagnosis_table, run_metrics, summary_table
from .plants import with_backend
from .runner import run_scenario
from .scenario import PLANT_BACKENDS, load_scenario


def _progress_bar(label: str, enabled: bool):
    if not enabled:
        return None, lambda: None
    from companion.progress import progress_bar

    bar = progress_bar(100, label, unit="%", file=sys.stderr)

    def update(fraction):
        bar.n = int(100 * fraction)
        bar.refresh()

    return update, bar.close


def fly(scenario, variant: str, out: Path, progress: bool = True):
    """Run one controller on ``scenario``; writes DIR/<variant>/{timeseries.npz, metrics.json, flight.png}."""
    controller = FaultTolerantController.build(variant, vehicle=scenario.vehicle, progress=progress)
    update, close = _progress_bar(f"{scenario.name} [{variant}]", progress)
    try:
        run = run_scenario(scenario, controller, update)
    finally:
        close()
    folder = out / variant
    folder.mkdir(parents=True, exist_ok=True)
    metrics = run_metrics(run)
    run.save_npz(folder / "timeseries.npz")
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))
    from .plots import plot_run  # matplotlib only once there is a flight to draw (~0.2 s to import)

    plot_run(run, folder / "flight.png")
    return run, metrics


def cmd_scenario(args) -> int:
    scenario = load_scenario(args.file)
    if args.backend is not None and args.backend != scenario.plant.backend:
        # RotorPy's aerodynamics, if the scenario has them, go with the rotorpy backend only
        scenario = with_backend(scenario, args.backend, scenario.plant.aerodynamics if args.backend == "rotorpy" else None)
    if scenario.plant.backend == "rotorpy":
        from .rotorpy_plant import require_rotorpy

        try:
            require_rotorpy()
        except ImportError as exc:  # the optional 'rotorpy' extra is not installed
            print(f"error: {exc}", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    variants = list(VARIANTS) if args.compare else [args.variant]
    runs, metrics = [], []
    for variant in variants:
        run, m = fly(scenario, variant, args.out, progress=not args.quiet)
        runs.append(run)
        metrics.append(m)
    if args.compare:
        from .plots import plot_yaw_comparison

        plot_yaw_comparison(runs, args.out / "yaw_comparison.png")
    table = summary_table(metrics)
    (args.out / "table.txt").write_text(table + "\n")
    (args.out / "metrics.json").write_text(json.dumps(metrics if args.compare else metrics[0], indent=2))
    print(table)
    for m in metrics:
        print(diagnosis_table(m))
    print(f"wrote {args.out}/")
    return 1 if any(m["diverged"] for m in metrics) else 0


def cmd_sitl(args) -> int:
    from .sitl import fly_sitl

    metrics = fly_sitl(args.scenario, args.out, args.variant, args.port, signing_key=args.signing_key,
                       transport=args.transport)
    return 1 if metrics["diverged"] else 0


def cmd_campaign(args) -> int:
    from .campaign import load_campaign
    from .campaign.engine import run_campaign
    from .campaign.report import write_report

    campaign = load_campaign(args.spec)
    try:
        rows = run_campaign(campaign, args.out, scheduler=args.scheduler, workers=args.workers, csv=args.csv,
                            progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"interrupted: the finished cases are in {args.out}; run the same command again to resume", file=sys.stderr)
        return 130
    except ImportError as exc:  # the optional 'campaign' extra is not installed
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table, written = write_report(rows, args.out)
    print(table)
    print(f"wrote {args.out}/{'results.csv' if args.csv else 'results.parquet'}, " + ", ".join(p.name for p in written))
    return 0


def cmd_campaign_report(args) -> int:
    from .campaign.engine import read_results
    from .campaign.report import write_report

    table, written = write_report(read_results(args.dir), args.dir)
    print(table)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim", description="Fault-tolerant quadcopter simulator")
    add_logging_options(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("scenario", help="fly a scenario in one process (plant + controller)")
    p.add_argument("file", help="scenario YAML file or packaged name (fig4, fig4_noisy, ...)")
    p.add_argument("--variant", choices=VARIANTS, default="proposed", help="fault-tolerant controller variant")
    p.add_argument("--compare", action="store_true", help="fly all three controllers; adds Fig. 5 and Table IV")
    p.add_argument("--out", type=Path, default=Path("out/scenario"))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--backend", choices=PLANT_BACKENDS, default=None,
                   help="plant that flies it: paper (the controller's model) or rotorpy (RotorPy, the rotorpy extra); "
                        "default: the scenario's plant.backend")
    p.set_defaults(func=cmd_scenario)
    p = sub.add_parser("sitl", help="the main job: mock autopilot + companion as two processes over MAVLink (lockstep)")
    p.add_argument("scenario", nargs="?", default="fig4", help="scenario YAML file or packaged name (default fig4)")
    p.add_argument("--variant", choices=VARIANTS, default="proposed", help="fault-tolerant controller variant")
    p.add_argument("--out", type=Path, default=Path("out/sitl"))
    p.add_argument("--port", type=int, default=None, help="UDP port on 127.0.0.1 (default: a free one)")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (32 bytes) for both processes; default: unsigned")
    p.add_argument("--transport", choices=("mavlink", "dds"), default="mavlink",
                   help="MAVLink over UDP (default) or PX4 v1.14+'s DDS topics (the dds extra)")
    p.set_defaults(func=cmd_sitl)
    p = sub.add_parser("campaign", help="a fault campaign: many in-process flights on dask.distributed, resumable")
    p.add_argument("spec", help="campaign YAML file or packaged name (envelope)")
    p.add_argument("--out", type=Path, required=True, help="results folder (rerun with the same folder to resume)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:8786", default=None, help="an existing dask scheduler")
    where.add_argument("--workers", type=int, default=None, help="local worker processes (default: every core)")
    p.add_argument("--csv", action="store_true", help="results.csv instead of results.parquet")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_campaign)
    p = sub.add_parser("campaign-report", help="redraw a campaign's survival maps and summary from its stored results")
    p.add_argument("dir", type=Path, help="the folder a campaign wrote")
    p.set_defaults(func=cmd_campaign_report)
    p = sub.add_parser("run", help="the mock autopilot: the plant behind MAVLink (see the contract)")
    autopilot.add_run_arguments(p)
    p.set_defaults(func=autopilot.run_from_args)
    args = parser.parse_args(argv)
    configure_logging(args)
    return run_reporting_errors(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
