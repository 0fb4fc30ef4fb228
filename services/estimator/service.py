"""The estimator's Zenoh shell: subscribe, hand samples to the core, publish what it returns.

Samples are received with FifoChannel handlers and worked off in this loop, never inside a
Zenoh callback (a slow callback stalls every subscriber of its session, DESIGN 6). The
queryable propwatch/workers/<id> answers with the worker's WorkerStats.

Fixes and commands come through zenoh-ext advanced subscribers: after a link cut they fetch
what the vessel sent meanwhile from its agent's cache (services/vessel/agent.py says why), and
deliver each vessel's messages in order.
"""

import functools
import logging
import os
import resource
import time

import zenoh
import zenoh.ext

from schemas.codec import JSON, encode
from schemas.keys import WORKERS, BadKey, all_vessels, parse_worker_key, vessel_key, worker_key
from schemas.messages import FaultEstimate
from services.estimator.core import EstimatorCore
from services.estimator.limits import STEP_PERIOD_S
from services.metrics import DEFAULT_HOST, EstimatorMetrics
from services.runtime import drain

log = logging.getLogger("propwatch.estimator")

MEMBERSHIP_SETTLE_S = 0.5  # hear the other workers before claiming any vessel
BATCH = 5000  # samples per channel per step: large enough to batch, small enough to answer queries soon


@functools.lru_cache(maxsize=65536)
def _key(vessel: str, topic: str) -> zenoh.KeyExpr:
    """Parsed once per key: a put by KeyExpr costs half of one by string (5 against 10 us)."""
    return zenoh.KeyExpr(vessel_key(vessel, topic))


def rss_mb() -> float:
    """Resident memory now (Linux), else the peak."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def subscribe_vessels(session: zenoh.Session, keys: str = "fleet/*") -> tuple:
    """The (propulsion, gnss) advanced subscribers a worker receives vessels' messages on."""
    fifo = zenoh.handlers.FifoChannel
    recovery = zenoh.ext.RecoveryConfig(heartbeat=True)  # a gap shows in the next sample or heartbeat
    return tuple(
        zenoh.ext.declare_advanced_subscriber(session, f"{keys}/{topic}", fifo(200000), recovery=recovery)
        for topic in ("propulsion", "gnss")
    )


def samples_of(channel, limit: int = BATCH) -> list[tuple[str, bytes, str]]:
    """What a channel holds now (at most ``limit``) as the core takes it: (key, payload, encoding)."""
    return [(str(s.key_expr), s.payload.to_bytes(), str(s.encoding)) for s in drain(channel, limit)]


def run_estimator(
    session: zenoh.Session,
    core: EstimatorCore,
    stop,
    poll_s: float = 0.01,
    encoding: str = JSON,
    keys: str = "fleet/*",
    batch_s: float = STEP_PERIOD_S,
    metrics_port: int = 0,
    metrics_host: str = DEFAULT_HOST,
) -> None:
    """While samples flow, a step runs at most every ``batch_s``: each call into the twin costs
    about the same for one fix as for hundreds, so a step must hold a batch. ``keys`` narrows the
    vessels this worker listens to (e.g. fleet/site-a-*), a key
    expression for fleet/<v>; ownership among the workers still decides who judges which.
    ``metrics_port``: serve /metrics there (0: not served; services/metrics.py)."""
    if not keys.startswith("fleet/") or keys.count("/") != 1:
        raise ValueError(f"--keys must be a key expression for fleet/<vessel>, e.g. fleet/*, got {keys!r}")
    fifo = zenoh.handlers.FifoChannel
    commands, gnss = subscribe_vessels(session, keys)
    faults = session.declare_subscriber(all_vessels("fault"), fifo(50000))
    members = session.liveliness().declare_subscriber(f"{WORKERS}/*", fifo(1000), history=True)
    token = session.liveliness().declare_token(worker_key(core.worker))
    stats = session.declare_queryable(worker_key(core.worker), fifo(100))
    wire = zenoh.Encoding(encoding)
    live = {core.worker}
    settle_until = time.monotonic() + MEMBERSHIP_SETTLE_S
    metrics = EstimatorMetrics(core, session).serve(metrics_port, metrics_host)
    log.info("estimator %s up", core.worker)
    try:
        while not stop.is_set():
            busy, started = False, time.monotonic()
            for query in drain(stats):
                with query:  # answered here, between steps: a query waits at most one step
                    reply = core.stats(time.time(), time.process_time(), rss_mb())
                    query.reply(worker_key(core.worker), encode(reply, encoding), encoding=wire)
            for sample in drain(members):
                try:
                    worker = parse_worker_key(sample.key_expr)
                except BadKey:
                    continue
                (live.add if sample.kind == zenoh.SampleKind.PUT else live.discard)(worker)
                moved = core.set_workers(live)
                log.info("workers now %s; handed over %d vessels", sorted(core.workers), len(moved))
            if time.monotonic() < settle_until:
                stop.wait(poll_s)
                continue
            for sample in drain(faults):
                core.ingest_fault(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding))
            now = time.time()
            for channel, ingest, received in (
                (commands, core.ingest_commands, metrics.commands_received),
                (gnss, core.ingest_fixes, metrics.fixes_received),
            ):
                samples = samples_of(channel)
                busy |= bool(samples)
                received.inc(len(samples))
                ingest(samples, now)
            out = core.step(time.time())
            for vessel, message in out:
                topic = "fault" if isinstance(message, FaultEstimate) else "health"
                session.put(_key(vessel, topic), encode(message, encoding), encoding=wire)
            metrics.published(core.arrivals, time.time())
            if busy or out:
                metrics.step_duration.observe(time.monotonic() - started)
            stop.wait(max(0.0, (batch_s if busy else poll_s) - (time.monotonic() - started)))
    finally:
        metrics.close()
        token.undeclare()
        for sub in (gnss, commands, faults, members, stats):
            sub.undeclare()
        log.info("estimator %s down after %d fixes", core.worker, core.processed_fixes)
