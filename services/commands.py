"""`propwatch vessel | estimator | aggregator | status | alerts`: the service shells' CLI.

Each service: settings from `--config FILE` (its TOML table), PROPWATCH_* env vars, then flags;
`--zenoh-config FILE` (json5) for endpoints, mode and security, else `--connect ENDPOINT`;
logs to stderr (`--log-format json`); stops cleanly on SIGINT/SIGTERM, closing its session.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING

import msgspec
import zenoh

from schemas.codec import JSON, MSGPACK, decode
from schemas.keys import FLEET_STATUS
from schemas.messages import FleetStatus
from services import offline
from services.aggregator.journal import Journal
from services.aggregator.outbox import CONFIRM_MARGIN_S
from services.metrics import DEFAULT_HOST
from services.runtime import lease_s, setup_logging, stop_on_signals, zenoh_config
from services.settings import AggregatorSettings, EstimatorSettings, load_settings
from services.vessel.agent import BUFFER, run_vessel

# the twin (numba), the profiles and sources, the aggregator's core (numpy) are imported by the
# commands that run them, not for every command's parser: `propwatch status` needs none of them
if TYPE_CHECKING:
    from services.aggregator.core import AggregatorCore


def _common(parser, metrics: bool = True) -> None:
    parser.add_argument("--config", help="TOML settings file (this service's table)")
    parser.add_argument("--zenoh-config", help="Zenoh json5 config (endpoints, mode, TLS, ACL)")
    parser.add_argument(
        "--connect", action="append", help="router endpoint when no --zenoh-config (default tcp/127.0.0.1:7447)"
    )
    parser.add_argument("--log-format", choices=("text", "json"), default="text")
    if metrics:  # the services, not the one-shot queries
        _metrics(parser)


def _metrics(parser) -> None:
    """Every service's /metrics for Prometheus (docs/metrics.md): off unless a port is given."""
    parser.add_argument(
        "--metrics-port",
        type=_port,
        default=0,
        help="serve Prometheus metrics on /metrics at this port (0: off, the default)",
    )
    parser.add_argument(
        "--metrics-host", default=DEFAULT_HOST, help=f"address /metrics listens on (default {DEFAULT_HOST})"
    )


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port (1-65535) or 0 (off), got {port}")
    return port


def _serving(args) -> dict:
    return {"metrics_port": args.metrics_port, "metrics_host": args.metrics_host}


def _session(args) -> zenoh.Session:
    return zenoh.open(zenoh_config(args.zenoh_config, connect=args.connect))


def add_parsers(sub) -> None:
    ves = sub.add_parser("vessel", help="publish a vessel's fixes (and commands) on fleet/<id>/...")
    _common(ves)
    ves.add_argument("--id", required=True, help="vessel id: lowercase letters, digits, '-'")
    ves.add_argument(
        "--source",
        required=True,
        help="sim:, csv:PATH, nmea:PATH, nmea-tcp:HOST:PORT (a receiver or gpsd's raw NMEA port), "
        "nmea-udp:[HOST:]PORT, "
        "mavlink:udpin:HOST:PORT (udpout:, tcp:, a serial device) or ros2:ENDPOINT (a robot's rmw_zenoh router)",
    )
    ves.add_argument("--profile", help="vessel profile TOML: thruster mapping and units (default: the Otter's)")
    ves.add_argument("--speed", type=float, default=1.0, help="replay speed, x real time (0 = as fast as possible)")
    ves.add_argument("--encoding", choices=(JSON, MSGPACK), default=JSON)
    ves.add_argument(
        "--buffer",
        type=int,
        default=BUFFER,
        help=f"messages per key kept for the shore to recover after a link cut; when full the oldest go "
        f"(default {BUFFER})",
    )
    offline.add_sim_options(ves)
    ves.set_defaults(run=run_vessel_cmd)

    # the flags' dests are the settings' field names; a flag's default None means "not given",
    # so the TOML file and the environment can still set it
    e = EstimatorSettings()  # the defaults, for the help texts
    est = sub.add_parser("estimator", help="run the twins of the vessels this worker owns")
    _common(est)
    est.add_argument("--id", help="worker id (default: host name and pid)")
    est.add_argument("--hulls", help="directory of <vessel>.toml / default.toml hull files")
    est.add_argument(
        "--publish-period",
        type=float,
        help=f"vessel seconds between estimates per vessel (default {e.publish_period:g})",
    )
    est.add_argument(
        "--learn",
        type=float,
        help=f"learn a vessel's hull online from its first S vessel seconds when it has no hull file "
        f"(default {e.learn:g}: off)",
    )
    est.add_argument(
        "--keys", default="fleet/*", help="vessels to listen to, a key expression for fleet/<v> (default fleet/*)"
    )
    est.add_argument(
        "--step-period",
        type=float,
        help=f"wall seconds between steps while samples flow: longer costs less CPU a fix and adds latency "
        f"(default {e.step_period:g})",
    )
    est.add_argument(
        "--max-fix-rate",
        type=float,
        help=f"fixes a vessel second admitted per vessel, beyond which they are refused as rate_limited "
        f"(default {e.max_fix_rate:g})",
    )
    est.add_argument(
        "--max-command-rate",
        type=float,
        help=f"commands a vessel second admitted per vessel (default {e.max_command_rate:g})",
    )
    est.add_argument(
        "--current",
        action=argparse.BooleanOptionalAction,
        help="judge each vessel in the water's current found from its turns (default on; --no-current: in the "
        "ground's frame; docs/design.md 3.1b)",
    )
    est.set_defaults(run=run_estimator_cmd)

    a = AggregatorSettings()
    agg = sub.add_parser("aggregator", help="alert rules, the alert journal and fleet/status")
    _common(agg)
    agg.add_argument("--journal", help=f"SQLite journal path (default {a.journal})")
    agg.add_argument("--warning", type=float, help=f"loss threshold for warnings ({a.warning:g})")
    agg.add_argument("--critical", type=float, help=f"loss threshold for critical alerts ({a.critical:g})")
    agg.add_argument(
        "--for", dest="for_s", type=float, help=f"vessel seconds above threshold before firing ({a.for_s:g})"
    )
    agg.add_argument(
        "--clear",
        dest="clear_s",
        type=float,
        help=f"vessel seconds below threshold - 0.05 before resolving ({a.clear_s:g})",
    )
    agg.add_argument(
        "--stale",
        dest="stale_s",
        type=float,
        help=f"wall seconds without a fix before a vessel is stale ({a.stale_s:g})",
    )
    agg.add_argument(
        "--link-lost",
        dest="link_lost_s",
        type=float,
        help=f"wall seconds without a fix before link_lost is critical ({a.link_lost_s:g})",
    )
    agg.add_argument(
        "--stalled",
        dest="stalled_s",
        type=float,
        help=f"wall seconds of fixes without an estimate before estimator_stalled ({a.stalled_s:g}; well above "
        "the estimators' --publish-period and the fix interval)",
    )
    agg.add_argument("--silence", action="append", help="vessel under maintenance: its alerts are marked silenced")
    agg.add_argument(
        "--alertmanager",
        action="append",
        metavar="URL",
        help="push alert transitions to this Alertmanager (API v2), e.g. http://127.0.0.1:9093; repeatable",
    )
    agg.add_argument(
        "--alertmanager-resend",
        dest="alertmanager_resend_s",
        type=float,
        help=f"wall seconds between re-sends of the active alerts to Alertmanager ({a.alertmanager_resend_s:g}; "
        "well under its resolve_timeout)",
    )
    agg.set_defaults(run=run_aggregator_cmd)

    tr = sub.add_parser("tracer", help="stream the fleet to Rerun: a viewer, the web viewer, or an .rrd")
    tr.add_argument("--zenoh-config", help="Zenoh json5 config (endpoints, mode, TLS, ACL)")
    tr.add_argument(
        "--router", action="append", help="Zenoh router endpoint when no --zenoh-config (default tcp/127.0.0.1:7447)"
    )
    sink = tr.add_mutually_exclusive_group(required=True)
    sink.add_argument("--connect", metavar="URL", help="a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    sink.add_argument(
        "--serve", action="store_true", help="serve gRPC and the web viewer (they listen on every interface)"
    )
    sink.add_argument("--save", metavar="FILE.rrd", help="write a recording")
    tr.add_argument("--log-format", choices=("text", "json"), default="text")
    _metrics(tr)
    tr.set_defaults(run=run_tracer_cmd)

    st = sub.add_parser("status", help="query fleet/status and print the fleet")
    _common(st, metrics=False)
    st.add_argument("--json", action="store_true")
    st.add_argument("--timeout", type=float, default=3.0)
    st.set_defaults(run=run_status_cmd)

    al = sub.add_parser("alerts", help="print the alert journal")
    al.add_argument("--journal", default=a.journal, help=f"the aggregator's SQLite journal (default {a.journal})")
    al.add_argument("--since", type=float, default=0.0, help="wall seconds ago (0: everything)")
    al.add_argument("--vessel")
    al.add_argument("--json", action="store_true")
    al.set_defaults(run=run_alerts_cmd)


def run_vessel_cmd(args) -> int:
    from services.profile import load_profile
    from services.vessel.sources import is_live, open_source

    setup_logging(args.log_format)
    stop = stop_on_signals()  # before the source: a live one stops on it while no data flows
    messages = open_source(
        args.source,
        offline.sim_config(args) if args.source.startswith("sim") else None,
        stop=stop,
        profile=load_profile(args.profile),
    )
    # a live receiver is published as it comes: pacing by its clock would lag when it runs ahead
    speed = 0.0 if is_live(args.source) else args.speed
    with _session(args) as session:
        run_vessel(
            session, args.id, messages, stop, speed=speed, encoding=args.encoding, buffer=args.buffer, **_serving(args)
        )
    return 0


def run_estimator_cmd(args) -> int:
    from services.estimator.core import EstimatorCore, VesselLimits
    from services.estimator.hulls import HullStore
    from services.estimator.service import run_estimator
    from services.twin.current import CurrentConfig

    s = load_settings(EstimatorSettings, "estimator", args.config, vars(args))
    setup_logging(args.log_format)
    limits = VesselLimits(fix_rate_hz=s.max_fix_rate, command_rate_hz=s.max_command_rate)  # validated as settings
    core = EstimatorCore(
        *(s.id, HullStore(s.hulls)),
        publish_period_s=s.publish_period,
        learn_s=s.learn,
        limits=limits,
        current=CurrentConfig(enabled=s.current),
    )
    stop = stop_on_signals()
    with _session(args) as session:
        run_estimator(session, core, stop, keys=args.keys, batch_s=s.step_period, **_serving(args))
    return 0


def aggregator_core(s: AggregatorSettings) -> AggregatorCore:
    from services.aggregator.core import AggregatorCore
    from services.alerting.rule import default_rules

    rules = default_rules(s.warning, s.critical, s.for_s, s.clear_s)
    return AggregatorCore(
        Journal(s.journal), rules, s.stale_s, s.link_lost_s, s.clear_s, s.silence, stalled_s=s.stalled_s
    )


def run_aggregator_cmd(args) -> int:
    from services.aggregator.alertmanager import alertmanager_sinks
    from services.aggregator.service import run_aggregator

    settings = load_settings(AggregatorSettings, "aggregator", args.config, vars(args))
    setup_logging(args.log_format)
    core = aggregator_core(settings)
    sinks = alertmanager_sinks(settings.alertmanager, settings.journal, resend_s=settings.alertmanager_resend_s)
    stop = stop_on_signals()
    config = zenoh_config(args.zenoh_config, connect=args.connect)
    try:
        with zenoh.open(config) as session:
            run_aggregator(
                session, core, stop, confirm_s=lease_s(config) + CONFIRM_MARGIN_S, sinks=sinks, **_serving(args)
            )
    finally:
        core.journal.close()
    return 0


def run_tracer_cmd(args) -> int:
    # rerun-sdk takes seconds to import: only the tracer (and the demo) pay for it, not every
    # service that restarts
    from services.tracer.service import recording, run_tracer

    setup_logging(args.log_format)
    rec = recording(save=args.save, connect=args.connect, serve=args.serve)
    stop = stop_on_signals()
    with zenoh.open(zenoh_config(args.zenoh_config, connect=args.router)) as session:
        run_tracer(session, rec, stop, **_serving(args))
    return 0


def query_status(session: zenoh.Session, timeout_s: float = 3.0) -> FleetStatus | None:
    """The first aggregator's answer. Two aggregators (one per site, say) judge the same fleet
    from the same keys: the first answer is taken and the other not waited for. Consolidation
    NONE hands each reply over as it comes: the default (Latest) holds them all until every
    aggregator has answered, and then keeps only one."""
    for reply in session.get(FLEET_STATUS, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), str(reply.ok.encoding), FleetStatus)
    return None


def fleet_table(status: FleetStatus) -> str:
    lines = [f"{'vessel':12s} {'model':9s} {'status':13s} {'port':>6s} {'stbd':>6s}  alerts"]
    for v in status.vessels:

        def loss(x):
            return f"{x:+.2f}" if x is not None else "-"

        firing = ", ".join(f"{a.kind}{' ' + a.side if a.side else ''} {a.level} ({a.state})" for a in v.alerts) or "-"
        word = (
            "STALE" if v.stale else "STALLED" if v.stalled else v.status or "-"
        )  # no link says more than no estimates
        lines.append(
            f"{v.vessel:12s} {v.model or '-':9s} {word:13s} {loss(v.port_loss):>6s} {loss(v.stbd_loss):>6s}  {firing}"
        )
    return "\n".join(lines)


def run_status_cmd(args) -> int:
    with _session(args) as session:
        status = query_status(session, args.timeout)
    if status is None:
        print("propwatch: error: no aggregator answered fleet/status", file=sys.stderr)
        return 2
    print(json.dumps(msgspec.to_builtins(status)) if args.json else fleet_table(status))
    return 0


def run_alerts_cmd(args) -> int:
    journal = Journal(args.journal)
    since = time.time() - args.since if args.since else 0.0
    rows = journal.since(since, args.vessel)
    journal.close()
    if args.json:
        print(json.dumps([dict(msgspec.to_builtins(a), wall_s=w) for w, a in rows]))
        return 0
    for wall, a in rows:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(wall))
        print(f"{stamp}Z {a.vessel:12s} {a.kind:22s} {a.side or '-':4s} {a.level:8s} {a.state:8s} value {a.value:.3f}")
    return 0
