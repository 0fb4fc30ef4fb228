"""`propwatch demo`: the whole service on one machine, nothing to start first.

An in-process Zenoh router on a free loopback port (or `--connect` to an existing one), a
simulated fleet (one vessel losing 30 % port thrust at 60 s, one losing 20 % starboard thrust
at 90 s), two estimator workers and the aggregator, each with its own Zenoh session, run at
`--speed` times real time; alerts are printed as they fire, then the fleet table. The fleet's
hull is commissioned first (learned from a healthy simulated S-turn run) and given to the
estimators as default.toml, as an operator would after `propwatch calibrate`.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from schemas.codec import decode
from schemas.keys import all_vessels
from schemas.messages import Alert
from services.commands import aggregator_core, fleet_table, query_status
from services.runtime import free_tcp_endpoint, setup_logging, zenoh_config
from services.settings import AggregatorSettings
from services.vessel.agent import run_vessel

# the simulator, the estimators (numba) and the rest are imported when the demo runs, not when
# every command's parser is built
if TYPE_CHECKING:
    from services.sim.simulator import SimConfig

FAULTS = {1: ["port:0.3@60"], 3: ["stbd:0.2@90"]}  # vessel index -> faults


def add_parser(sub) -> None:
    demo = sub.add_parser("demo", help="a simulated fleet through the whole service, on this machine")
    demo.add_argument("--vessels", type=int, default=6)
    demo.add_argument("--speed", type=float, default=10.0, help="x real time")
    demo.add_argument("--duration", type=float, default=300.0, help="vessel seconds")
    demo.add_argument("--connect", help="use this router instead of an embedded one")
    demo.add_argument("--journal", help="alert journal (default: a temporary file)")
    demo.add_argument("--rrd", default="demo.rrd", help="Rerun recording to write (default demo.rrd)")
    demo.add_argument("--no-rrd", action="store_true", help="write no recording")
    demo.add_argument(
        "--viewer",
        metavar="URL",
        help="stream live to a running Rerun viewer instead, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    demo.add_argument(
        "--via",
        choices=("zenoh", "mavlink"),
        default="zenoh",
        help="mavlink: each vessel is a simulated ArduPilot boat sending MAVLink over UDP to its vessel agent "
        "(mavlink:udpin:)",
    )
    demo.add_argument("--log-format", choices=("text", "json"), default="text")
    demo.set_defaults(run=run_demo)


def fleet_configs(vessels: int, duration_s: float) -> dict[str, SimConfig]:
    from services.sim.scenarios import SCENARIOS, parse_fault
    from services.sim.simulator import SimConfig

    configs = {}
    for i in range(vessels):
        scenario = "straight" if i % 2 == 0 else "s-turn"
        course = 45.0 + 30.0 * i
        configs[f"otter-{i + 1}"] = SimConfig(
            SCENARIOS[scenario](course),
            duration_s=duration_s,
            faults=[parse_fault(f) for f in FAULTS.get(i, [])],
            t0_s=0.0,  # redated when the fleet sails
            seed=100 + i,
        )
    return configs


def commissioning_config() -> SimConfig:
    """A healthy run, the fleet's hull is learned from."""
    from services.sim.scenarios import SCENARIOS
    from services.sim.simulator import SimConfig

    return SimConfig(SCENARIOS["s-turn"](), duration_s=300.0, seed=99)


def commission_hull(directory: Path, log: dict) -> None:
    """Learn the fleet's hull once from the commissioning run's log; write default.toml."""
    from services.twin.calibration import calibrate
    from services.twin.otter_params import params_to_toml

    rows = zip(*(log[k] for k in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg", "port_rpm_cmd", "stbd_rpm_cmd")))
    (directory / "default.toml").write_text(params_to_toml(calibrate(rows).params, "propwatch demo: commissioned hull"))


def run_demo(args) -> int:
    from services.estimator.hulls import HullStore
    from services.sim.simulator import simulate_fleet

    setup_logging(args.log_format, "WARNING")
    endpoint = args.connect or free_tcp_endpoint()
    stop = threading.Event()
    with tempfile.TemporaryDirectory() as tmp:
        journal = args.journal or str(Path(tmp) / "alerts.sqlite")
        configs = fleet_configs(args.vessels, args.duration)
        faulty = ", ".join(f"otter-{i + 1} {'; '.join(FAULTS[i])}" for i in sorted(FAULTS) if i < args.vessels)
        print(
            f"propwatch demo: {args.vessels} vessels for {args.duration:g} s at {args.speed:g}x; "
            f"faults: {faulty or 'none'}",
            flush=True,
        )
        # one batched run, the commissioning with the fleet, before any clock starts: each vessel
        # simulated in its own thread took the GIL in turns and sailed late
        commissioning, *logs = simulate_fleet([commissioning_config(), *configs.values()])
        commission_hull(Path(tmp), commissioning)
        router = None if args.connect else zenoh.open(zenoh_config(mode="router", listen=[endpoint], connect=[]))
        sessions = [zenoh.open(zenoh_config(connect=[endpoint])) for _ in range(6)]
        try:
            return _run(args, dict(zip(configs, logs)), sessions, journal, HullStore(tmp), stop)
        finally:
            stop.set()
            for session in sessions:
                session.close()
            if router is not None:
                router.close()


def _run(args, logs, sessions, journal, hulls, stop) -> int:
    from services.aggregator.service import run_aggregator
    from services.estimator.core import EstimatorCore
    from services.estimator.service import run_estimator
    from services.sim.simulator import redated
    from services.tracer.service import recording, run_tracer  # rerun-sdk: seconds to import, so not for every command

    watch, estimator_a, estimator_b, aggregator, fleet, tracer = sessions
    core = aggregator_core(AggregatorSettings(journal=journal))
    tracer_stop = threading.Event()  # stops after the others: it records to the end
    sink = (
        None
        if args.no_rrd and not args.viewer
        else recording(connect=args.viewer)
        if args.viewer
        else recording(save=args.rrd)
    )
    tracing = sink and threading.Thread(target=run_tracer, args=(tracer, sink, tracer_stop), daemon=True)
    if tracing:
        tracing.start()
    workers = [
        threading.Thread(target=run_estimator, args=(estimator_a, EstimatorCore("worker-a", hulls), stop), daemon=True),
        threading.Thread(target=run_estimator, args=(estimator_b, EstimatorCore("worker-b", hulls), stop), daemon=True),
        threading.Thread(target=run_aggregator, args=(aggregator, core, stop), daemon=True),
    ]
    alerts = watch.declare_subscriber(all_vessels("alert"), zenoh.handlers.FifoChannel(10000))
    for thread in workers:
        thread.start()
    time.sleep(1.0)  # the workers hear each other before the fleet sails
    t0 = time.time()
    finished = [threading.Event() for _ in logs]
    sail = _sail_via_mavlink if args.via == "mavlink" else _sail
    agents = [
        threading.Thread(target=sail, args=(fleet, vessel, redated(log, t0), stop, args.speed, done), daemon=True)
        for (vessel, log), done in zip(logs.items(), finished)
    ]
    for agent in agents:
        agent.start()
    printed: set[str] = set()
    while not all(done.is_set() for done in finished):
        _print_alerts(alerts, t0, printed)
        time.sleep(0.1)
    time.sleep(1.5)  # the last estimates reach the aggregator
    _print_alerts(alerts, t0, printed)
    status = query_status(watch)
    print(fleet_table(status) if status else "no fleet status (aggregator did not answer)")
    stop.set()  # the services leave their loops and undeclare before their sessions close
    for thread in workers:
        thread.join(timeout=10)
    core.journal.close()
    if tracing:
        tracer_stop.set()
        tracing.join(timeout=30)
        print(
            f"streamed to {args.viewer}"
            if args.viewer
            else f"recording: {args.rrd} (open it with: .venv/bin/rerun {args.rrd})"
        )
    return 0 if status else 1


def _sail(session, vessel, log, stop, speed, done) -> None:
    """A vessel that sends its run, says it is done, and stays alive until the demo ends."""
    from services.vessel.sources import from_log_columns

    run_vessel(session, vessel, _then_set(from_log_columns(log), done), stop, speed, linger=True)


def _sail_via_mavlink(session, vessel, log, stop, speed, done) -> None:
    """A simulated ArduPilot boat sends its run as MAVLink over UDP, paced; its vessel agent reads
    it as from a real boat (mavlink:udpin:) and publishes what it decodes."""
    from services.vessel.autopilot_sim import rows_of, send_udp, telemetry  # pymavlink: only for this
    from services.vessel.sources import open_source

    source = open_source("mavlink:udpin:127.0.0.1:0", stop=stop)
    frames = telemetry(rows_of(log))

    def autopilot():
        send_udp(frames, source.address, speed, stop)
        done.set()

    threading.Thread(target=autopilot, daemon=True).start()
    run_vessel(session, vessel, source, stop, speed=0.0, linger=True)


def _then_set(messages, done):
    yield from messages
    done.set()


def _print_alerts(channel, t0, printed: set) -> None:
    """Raises and resolutions as they happen (a suspended alert resuming is not a new one)."""
    while (sample := channel.try_recv()) is not None:
        alert = decode(sample.payload.to_bytes(), str(sample.encoding), Alert)
        if alert.state == "firing" and alert.alert_id in printed:
            continue
        if alert.state == "resolved":
            printed.discard(alert.alert_id)
        elif alert.state == "firing":
            printed.add(alert.alert_id)
        if alert.state in ("firing", "resolved"):
            side = f" {alert.side}" if alert.side else ""
            print(
                f"  t={alert.t_s - t0:6.1f} s  {alert.vessel}: {alert.level} {alert.kind}{side} {alert.state}"
                f" (value {alert.value:.2f})",
                flush=True,
            )
