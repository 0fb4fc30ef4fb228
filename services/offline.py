"""``propwatch simulate``, ``calibrate`` and ``analyze``: the twin over files, no network.

The parsers import neither the simulator nor the twin (numpy, numba): `vessel` shares the
simulator's options, and every command builds them. The commands import what they run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec

from services.choices import RECEIVER_NAMES, SCENARIO_NAMES, SEA_STATE_NAMES

if TYPE_CHECKING:
    from services.profile import VesselProfile
    from services.sim.otter_plant import Current
    from services.sim.scenarios import Fault
    from services.sim.simulator import SimConfig
    from services.twin.otter_params import OtterParams


def add_parsers(sub) -> None:
    sim = sub.add_parser("simulate", help="simulate an Otter run and write its GNSS + command log")
    add_sim_options(sim)
    sim.add_argument("--out", required=True, help="CSV file to write")
    sim.set_defaults(run=run_simulate)

    cal = sub.add_parser("calibrate", help="learn a hull from a healthy log with commands")
    cal.add_argument("log")
    cal.add_argument("--from", dest="t_from", type=float, help="start, seconds from the log's start")
    cal.add_argument("--to", dest="t_to", type=float, help="end, seconds from the log's start")
    cal.add_argument("--params", help="base hull TOML (book values when omitted)")
    cal.add_argument("--profile", help="vessel profile TOML: thruster mapping and units (default: the Otter's)")
    cal.add_argument("--out", required=True, help="hull TOML to write")
    cal.set_defaults(run=run_calibrate)

    ana = sub.add_parser(
        "analyze",
        help="run the twin over logs: losses, excitation and alerts",
        description="One log, or many (files and directories: every log file in a directory, sorted) run as one"
        " batched fleet, one report per log. A progress bar goes to stderr when it is a terminal (not with --json).",
    )
    ana.add_argument("logs", nargs="+", metavar="LOG", help="log files or directories of logs")
    ana.add_argument("--model", choices=("auto", "kinematic", "otter"), default="auto")
    ana.add_argument("--params", help="hull TOML from `propwatch calibrate`")
    ana.add_argument("--profile", help="vessel profile TOML: thruster mapping and units (default: the Otter's)")
    ana.add_argument(
        "--learn", type=float, default=0.0, metavar="S", help="learn the hull from the first S s (declared healthy)"
    )
    ana.add_argument(
        "--current",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="judge in the water's current found from the turns (default; --no-current: in the ground's frame; "
        "docs/design.md 3.1b)",
    )
    ana.add_argument("--vessel", help="vessel id for the report (default: the file name; a single log only)")
    ana.add_argument("--json", action="store_true", help="print one JSON object per log, one a line (JSON Lines)")
    ana.add_argument("--trace", help="write every estimate to this CSV (a single log only)")
    ana.add_argument(
        "--rrd", help="write the track, every estimate and the alerts to this Rerun recording (a single log only)"
    )
    ana.set_defaults(run=run_analyze)


def add_sim_options(sim) -> None:
    """The simulator's options (shared by `simulate` and `vessel --source sim:`)."""
    sim.add_argument("--scenario", choices=SCENARIO_NAMES, default="straight")
    sim.add_argument("--waypoints", help="CSV with north_m,east_m (overrides --scenario)")
    sim.add_argument("--duration", type=float, default=600.0, help="seconds")
    sim.add_argument("--speed-mps", type=float, default=1.5, help="speed set-point, m/s")
    sim.add_argument(
        "--fault",
        action="append",
        default=[],
        type=parse_fault,
        help="e.g. port:0.3@60, stbd:ramp:0.4@30-90, port:pulse:0.5@60-120/10, stbd:dead@60, both:ramp:0.25@60-1860",
    )
    sim.add_argument("--current", type=_parse_current, help="SPEED@TOWARDS_DEG, e.g. 0.3@120")
    sim.add_argument(
        "--plant", help="TOML of the plant's parameters (OtterPlantParams), to simulate a hull unlike the book"
    )
    sim.add_argument("--sea", choices=SEA_STATE_NAMES, default="calm", help="waves and wind (docs/simulator.md)")
    sim.add_argument(
        "--receiver", choices=RECEIVER_NAMES, default="ideal", help="GNSS receiver preset (docs/simulator.md)"
    )
    # each of these, given, overrides its field of the --receiver preset
    sim.add_argument("--rate", type=float, help="GNSS rate, Hz (default: the --receiver preset's)")
    sim.add_argument("--pos-sigma", type=float, help="white position noise, m")
    sim.add_argument("--sog-sigma", type=float, help="white SOG noise, m/s")
    sim.add_argument("--cog-sigma", type=float, help="white COG noise, deg")
    sim.add_argument("--random-walk", type=float, help="position random walk, m/sqrt(s)")
    sim.add_argument("--dropout", type=float, help="probability a fix is lost")
    sim.add_argument("--jitter", type=float, help="timestamp jitter sigma, s")
    sim.add_argument("--leg-speeds", type=_parse_speeds, default=(), help="speed set-point per leg, m/s, e.g. 1.5,0.8")
    sim.add_argument("--seed", type=int, default=0)


def parse_fault(text: str) -> Fault:
    """services.sim.scenarios.parse_fault, imported when a --fault is given (argparse names the
    type by its __name__ in its error: "invalid parse_fault value")."""
    from services.sim import scenarios

    return scenarios.parse_fault(text)


def sim_config(args) -> SimConfig:
    from services.sim.otter_plant import Current, OtterPlantParams
    from services.sim.receiver import RECEIVERS
    from services.sim.scenarios import SCENARIOS, waypoints_from_csv
    from services.sim.sea import SEA_STATES
    from services.sim.simulator import SimConfig

    waypoints = waypoints_from_csv(Path(args.waypoints).read_text()) if args.waypoints else SCENARIOS[args.scenario]()
    return SimConfig(
        waypoints=waypoints,
        duration_s=args.duration,
        speed_mps=args.speed_mps,
        faults=args.fault,
        current=args.current if args.current is not None else Current(),
        plant=_hull(args.plant, OtterPlantParams),
        sea=SEA_STATES[args.sea],
        gnss=dataclasses.replace(
            RECEIVERS[args.receiver],
            **{field: value for field, value in _receiver_overrides(args).items() if value is not None},
        ),
        leg_speeds_mps=args.leg_speeds,
        seed=args.seed,
    )


def _receiver_overrides(args) -> dict:
    return {
        "rate_hz": args.rate,
        "position_sigma_m": args.pos_sigma,
        "sog_sigma_mps": args.sog_sigma,
        "cog_sigma_deg": args.cog_sigma,
        "random_walk_m_per_sqrt_s": args.random_walk,
        "dropout_probability": args.dropout,
        "time_jitter_s": args.jitter,
    }


def _parse_speeds(text: str) -> tuple[float, ...]:
    try:
        speeds = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"bad leg speeds {text!r}: want m/s separated by commas, e.g. 1.5,0.8") from None
    if not all(math.isfinite(v) and 0.0 < v <= 5.0 for v in speeds):
        raise ValueError(f"leg speeds must be in (0, 5] m/s: {text!r}")
    return speeds


def _parse_current(text: str) -> Current:
    from services.sim.otter_plant import Current

    try:
        speed, towards = (float(v) for v in text.split("@"))
    except ValueError:
        raise ValueError(f"bad current {text!r}: want SPEED@TOWARDS_DEG, e.g. 0.3@120") from None
    if not (math.isfinite(speed) and 0.0 <= speed <= 3.0 and math.isfinite(towards)):
        raise ValueError(f"current speed must be in [0, 3] m/s: {text!r}")
    return Current(speed, towards % 360.0)


def _hull(path: str | None, kind=None, default=None):
    """The hull TOML at path, else ``default`` (a vessel profile's hull), else the book's
    (``kind``: OtterParams unless given)."""
    from services.twin.otter_params import OtterParams, params_from_toml

    kind = kind or OtterParams
    if path:
        return params_from_toml(Path(path).read_text(), kind)
    return default if default is not None else kind()


def run_simulate(args) -> int:
    from services.sim.simulator import LOG_COLUMNS, simulate

    config = sim_config(args)
    log = simulate(config)
    with open(args.out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(LOG_COLUMNS)
        writer.writerows(zip(*(log[c].tolist() for c in LOG_COLUMNS)))
    rate_hz = config.gnss.rate_hz
    print(f"wrote {len(log['t_s'])} fixes ({args.duration:g} s at {rate_hz:g} Hz) to {args.out}", file=sys.stderr)
    return 0


def _read(path: str, profile: VesselProfile):
    from services.logs import NoUsableFix, read_log

    try:
        fixes, report = read_log(path, profile=profile)
    except NoUsableFix as error:
        print(f"propwatch: error: {error}", file=sys.stderr)
        return None, None
    return fixes, report


def run_calibrate(args) -> int:
    from services.profile import load_profile
    from services.twin.calibration import calibrate
    from services.twin.otter_params import params_to_toml

    profile = load_profile(args.profile)
    fixes, report = _read(args.log, profile)
    if fixes is None:
        return 2
    if not report.has_commands:
        print("propwatch: error: calibration needs port_rpm_cmd and stbd_rpm_cmd on every fix", file=sys.stderr)
        return 2
    t0 = fixes[0].t_s
    lo = t0 + (args.t_from if args.t_from is not None else 0.0)
    hi = t0 + (args.t_to if args.t_to is not None else math.inf)
    chosen = [
        (f.t_s, f.lat_deg, f.lon_deg, f.sog_mps, f.cog_deg, f.port_rpm_cmd, f.stbd_rpm_cmd)
        for f in fixes
        if lo <= f.t_s <= hi
    ]
    result = calibrate(chosen, _hull(args.params, default=profile.hull))
    header = f"propwatch calibrate {args.log}\n{result.summary()}"
    Path(args.out).write_text(params_to_toml(result.params, header))
    print(result.summary())
    print(f"wrote {args.out}")
    return 0


# a directory's log files (read_log reads a rosbag2 directory, one with metadata.yaml, as a log)
LOG_SUFFIXES = (".csv", ".nmea", ".log", ".tlog", ".bin", ".mcap", ".db3")


def log_paths(paths) -> list[Path]:
    """The logs named: files as given, each directory as the log files in it (LOG_SUFFIXES,
    or rosbag2 directories), sorted; a rosbag2 directory named is one log."""
    out = []
    for path in map(Path, paths):
        if not path.is_dir() or (path / "metadata.yaml").exists():
            out.append(path)
            continue
        found = sorted(
            p
            for p in path.iterdir()
            if not p.name.startswith(".")
            and ((p.is_file() and p.suffix.lower() in LOG_SUFFIXES) or (p.is_dir() and (p / "metadata.yaml").exists()))
        )
        if not found:
            raise ValueError(f"{path}: no log file in this directory ({', '.join(LOG_SUFFIXES)} or a ROS 2 bag)")
        out += found
    return out


@dataclass
class LogAnalysis:
    """One log's reading and analysis: ``error`` says why there is no ``result``."""

    path: Path
    vessel: str
    fixes: list | None = None
    report: object = None
    result: object = None
    error: str | None = None


def read_logs(paths, profile: VesselProfile, vessel: str | None = None) -> list[LogAnalysis]:
    """Each log read (``vessel`` names a single log; else each its file name)."""
    from services.logs import NoUsableFix, read_log

    out = []
    for path in paths:
        log = LogAnalysis(Path(path), vessel or Path(path).stem)
        try:
            log.fixes, log.report = read_log(path, profile=profile)
        except (NoUsableFix, OSError) as error:
            log.error = str(error)
        out.append(log)
    return out


def analyze_logs(
    logs: list[LogAnalysis], model: str, hull: OtterParams, learn_s: float, progress=None, current: bool = True
) -> None:
    """The logs read as one batched fleet (``analyze_many``): each one's result, or its error;
    ``current``: judged in the water's current found from the turns."""
    from services.analysis.analyze import analyze_many
    from services.twin.current import CurrentConfig

    ready = [log for log in logs if log.error is None]
    results = analyze_many(
        [(log.vessel, log.fixes) for log in ready],
        *(model, hull, learn_s),
        progress=progress,
        current=CurrentConfig(enabled=current),
    )
    for log, result in zip(ready, results):
        if isinstance(result, ValueError):
            log.error = f"{log.path}: {result}"
        else:
            log.result = result


def run_analyze(args) -> int:
    from services.analysis.analyze import TRACE_COLUMNS
    from services.analysis.progress import Progress
    from services.profile import load_profile

    profile = load_profile(args.profile)
    paths = log_paths(args.logs)
    single = len(paths) == 1
    for flag in ("vessel", "trace", "rrd"):
        if getattr(args, flag) and not single:
            raise ValueError(f"--{flag} needs a single log, got {len(paths)}")
    logs = read_logs(paths, profile, args.vessel)
    hull = _hull(args.params, default=profile.hull)
    progress = Progress(sum(len(log.fixes) for log in logs if log.fixes), enabled=None if not args.json else False)
    try:
        analyze_logs(logs, args.model, hull, args.learn, progress, args.current)
    finally:
        progress.close()
    failed = 0
    for n, log in enumerate(logs):
        if log.error is not None:
            print(f"propwatch: error: {log.error}", file=sys.stderr)
            failed += 1
            continue
        result, report = log.result, log.report
        rejected = dict(Counter(report.rejected) + Counter(result.rejected))  # the reader's and the twin's
        if args.trace:
            with open(args.trace, "w", newline="") as f:
                writer = csv.DictWriter(f, TRACE_COLUMNS)
                writer.writeheader()
                writer.writerows(point.row() for point in result.trace)
        if args.rrd:
            write_rrd(args.rrd, log.vessel, result)
        if args.json:
            out = {"log": str(log.path), **result.to_json(log.vessel)}
            out["fixes"] = {"read": report.fixes, "used": result.fixes_used, "rejected": rejected}
            print(json.dumps(out, default=_json_default))
            continue
        if n:
            print()
        _print_report(log.vessel, log.path, report, result, rejected)
    return 2 if failed else 0


def write_rrd(path: str, vessel: str, result) -> None:
    """The tracer's entities and layout for an offline run (vessel time from the log)."""
    import rerun as rr

    from services.tracer.logger import FleetLogger

    rec = rr.RecordingStream("propwatch", recording_id=f"propwatch-analyze-{vessel}")
    rec.save(path)
    fleet = FleetLogger(rec)
    # in time order, as the tracer hears them: the overview then says what was known at the time
    heard = [(p.fix.t_s, "gnss", p.fix) for p in result.trace] + [
        (p.estimate.t_s, "fault", p.estimate) for p in result.trace
    ]
    heard += [(a.t_s, "alert", a) for a in result.transitions]
    for _, topic, message in sorted(heard, key=lambda h: h[0]):  # stable: a fix before its estimate and alerts
        fleet.message(topic, vessel, message)
    fleet.close()
    rec.disconnect()


def _json_default(value):
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    return msgspec.to_builtins(value)


def _print_report(vessel, path, report, result, rejected: dict) -> None:
    t0 = result.t_first_s
    print(
        f"{vessel}: {path} ({report.format}), {result.duration_s:.0f} s, model {result.model}"
        f"{' (GNSS only: cannot see a fault on a steady leg)' if result.model == 'kinematic' else ''}"
    )
    print(f"fixes: {report.fixes} read, {result.fixes_used} used; rejected: {rejected or 'none'}")
    if result.calibration:
        print(result.calibration.summary())
    for side, s in result.sides.items():
        raw = f"raw max {s['raw_loss_max']:+.3f} (unjudged estimates included, never alerted on)"
        if s["loss_final"] is None:
            print(f"{side:5s}: no judged estimate: cannot judge this propeller; {raw}")
            continue
        print(
            f"{side:5s}: judged loss {s['loss_final']:+.3f} (median of last 30 s), judged max {s['loss_max']:+.3f}"
            f" ({s['judged_share']:.0%} of estimates judged); {raw}; excitation {s['excitation_final']:.3g}"
        )
    if not result.alerts:
        print("alerts: none")
    for a in result.alerts:
        cleared = f", cleared at +{a['cleared_s'] - t0:.1f} s" if a["cleared_s"] is not None else ""
        print(
            f"alert: {a['level']} {a['kind']}{' ' + a['side'] if a['side'] else ''} at +{a['t_s'] - t0:.1f} s"
            f" (value {a['value']:.3f} >= {a['threshold']}){cleared}"
        )
