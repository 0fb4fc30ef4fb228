"""``propwatch evaluate``: the seeded Monte Carlo campaign over the simulator (services.evaluation)."""

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace

from services.choices import CAMPAIGN_SIZES
from services.evaluation.plot import NEEDS, have_matplotlib, plot_report


def add_parser(sub) -> None:
    ev = sub.add_parser(
        "evaluate",
        help="seeded Monte Carlo campaign: false alarms, detection delays, estimate errors against targets",
        description="Simulate a fleet of perturbed Otters (sea states, manoeuvres, speeds, receivers, faults),"
        " learn each hull once from a healthy commissioning run, run every log through the otter twin and the"
        " aggregator's alert rule, and measure the figures against propwatch's targets.",
    )
    ev.add_argument("--size", choices=CAMPAIGN_SIZES, default="small", help="small: CI; full: >= 100 vessel-hours")
    ev.add_argument("--seed", type=int, default=0, help="campaign seed: the same seed gives the same figures")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--out", help="write the JSON report (every run included) to this file")
    ev.add_argument("--plot", help="write delay and estimate against true loss to this PNG (needs matplotlib)")
    ev.add_argument(
        "--current",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="twins judge in the water's current found from the turns (default; --no-current: in the ground's frame)",
    )
    ev.set_defaults(run=run_evaluate)


def run_evaluate(args, stdout=None, stderr=None) -> int:
    stdout, stderr = stdout or sys.stdout, stderr or sys.stderr
    if args.plot and not have_matplotlib():
        raise ValueError(NEEDS)
    # the runner needs the simulator's fleet API: imported here, so that the rest of the CLI
    # does not depend on it
    import numpy as np

    from services.evaluation.campaign import build_campaign
    from services.evaluation.report import build_report, format_table
    from services.evaluation.runner import OTTER, run_campaign
    from services.twin.current import CurrentConfig

    campaign = build_campaign(args.size, args.seed)
    tty = not args.json and stderr.isatty()

    def progress(phase, done, total):
        unit = "vessels" if phase == "commissioning" else "vessel-hours"
        stderr.write(f"\r{phase}: {done:.4g} of {total:.4g} {unit}   ")
        stderr.flush()

    wall, cpu = time.perf_counter(), time.process_time()
    twin = replace(OTTER, current=CurrentConfig(enabled=args.current))
    commissioned, records = run_campaign(campaign, progress if tty else None, twin)
    if tty:
        stderr.write("\n")
    report = build_report(campaign, commissioned, records)
    report["campaign"]["current_from_turns"] = args.current
    report["wall_s"] = round(time.perf_counter() - wall, 3)
    report["cpu_s"] = round(time.process_time() - cpu, 3)
    report["machine"] = (
        f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}, numpy {np.__version__}"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    if args.plot:
        plot_report(report, args.plot)
    if args.json:
        summary = {k: v for k, v in report.items() if k != "runs"}
        stdout.write(json.dumps(summary, indent=2) + "\n")
    else:
        stdout.write(format_table(report))
        if args.plot:
            stdout.write(f"plot: {args.plot}\n")
    return 0
