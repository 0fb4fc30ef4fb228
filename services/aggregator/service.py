"""The aggregator's Zenoh shell: estimates, health, fix arrivals and vessel liveliness in;
alert transitions out on fleet/<v>/alert (after the journal has them: a loop step's transitions
are one journal transaction, and go out once it is committed); fleet/status answered.

Transitions go out from the journal's outbox (services/aggregator/outbox.py), and only while a
router or peer is connected: a put made during a cut reaches nobody (DESIGN 6), so what a cut
causes is published when the link is back, and what a crash left in the outbox is published
by the restarted aggregator.

Alertmanagers get the same transitions from the journal, each by a thread of its own
(services/aggregator/alertmanager.py): the loop never waits on them."""

import logging
import time
from collections.abc import Sequence

import zenoh

from schemas.codec import JSON, encode
from schemas.keys import FLEET_STATUS, vessel_key
from services.aggregator.alertmanager import AlertmanagerSink, stop_sinks
from services.aggregator.core import AggregatorCore
from services.aggregator.outbox import CONFIRM_S
from services.metrics import DEFAULT_HOST, AggregatorMetrics
from services.runtime import drain

log = logging.getLogger("propwatch.aggregator")
# how often the wall-time rules (stale, link lost, stalled) look at every vessel: a look costs
# about a microsecond a vessel, and those rules count in seconds
TICK_S = 0.25


def run_aggregator(
    session: zenoh.Session,
    core: AggregatorCore,
    stop,
    poll_s: float = 0.02,
    encoding: str = JSON,
    confirm_s: float = CONFIRM_S,
    sinks: Sequence[AlertmanagerSink] = (),
    metrics_port: int = 0,
    metrics_host: str = DEFAULT_HOST,
    tick_s: float = TICK_S,
    keys: Sequence[str] = ("fleet/*",),
) -> None:
    """``confirm_s``: how long a put must have been out, the link up, to count as out (the
    session's lease and a margin). ``sinks``: the Alertmanagers' senders (``alertmanager_sinks``),
    started here and stopped when the loop ends; their counters stay readable. ``metrics_port``:
    serve /metrics there (0: not served). ``tick_s``: how often the wall-time rules look at every
    vessel (at the end of a step, after its inputs). ``keys``: the vessels this aggregator judges,
    key expressions for fleet/<v> (e.g. ``fleet/site-a-*``, ``fleet/$*0``): aggregators sharded by
    vessel each take a part of the key space, with a journal of their own, and each answers
    fleet/status for its vessels (``merge_status`` joins the replies)."""
    keys = list(keys)
    if not keys or any(not k.startswith("fleet/") or k.count("/") != 1 for k in keys):
        raise ValueError(f"keys must be key expressions for fleet/<vessel>, e.g. fleet/*, got {keys!r}")
    core.outbox.confirm_s = confirm_s
    fifo = zenoh.handlers.FifoChannel

    def each(topic, declare):
        return [declare(f"{k}/{topic}") for k in keys]

    faults = each("fault", lambda k: session.declare_subscriber(k, fifo(50000)))
    health = each("health", lambda k: session.declare_subscriber(k, fifo(50000)))
    fixes = each("gnss", lambda k: session.declare_subscriber(k, fifo(200000)))  # arrival times only
    alive = each("alive", lambda k: session.liveliness().declare_subscriber(k, fifo(10000), history=True))
    fleet_q = session.declare_queryable(FLEET_STATUS, fifo(1000))
    vessel_q = each("status", lambda k: session.declare_queryable(k, fifo(1000)))
    metrics = AggregatorMetrics(core, session).serve(metrics_port, metrics_host)
    metrics.alertmanagers(sinks)
    log.info("aggregator up; %d active alerts from %s", len(core.active), core.journal.path)

    def connected():
        return bool(session.info.routers_zid() or session.info.peers_zid())

    for sink in sinks:
        sink.start()
    ticked = -float("inf")
    try:
        while not stop.is_set():
            now = time.time()
            with core.step():  # the step's transitions: one journal transaction, committed before any is put
                # fixes before liveliness: a vessel's last fixes are in flight when its token goes
                for channel in fixes:
                    for sample in drain(channel):
                        core.ingest(str(sample.key_expr), b"", "", now)
                for channel in alive:
                    for sample in drain(channel):
                        core.ingest_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, connected(), now)
                for channel in faults + health:
                    for sample in drain(channel):
                        core.ingest(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), now)
                if time.monotonic() - ticked >= tick_s:
                    core.tick(now)
                    ticked = time.monotonic()
            for alert in core.outbox.due(time.monotonic(), connected()):
                session.put(
                    vessel_key(alert.vessel, "alert"), encode(alert, encoding), encoding=zenoh.Encoding(encoding)
                )
                log.info("alert %s %s (value %.3f)", alert.alert_id, alert.state, alert.value)
            # a query is final (the getter stops waiting) only once it is dropped: `with` drops it
            # here, not when the loop variable lets go of it, at the next query or never
            for query in drain(fleet_q):
                with query:
                    query.reply(FLEET_STATUS, encode(core.status(now), encoding), encoding=zenoh.Encoding(encoding))
            for query in (q for channel in vessel_q for q in drain(channel)):
                with query:
                    vessel, _ = core.vessel_of(str(query.key_expr))
                    if vessel:
                        query.reply(
                            vessel_key(vessel, "status"),
                            encode(core.status(now, vessel), encoding),
                            encoding=zenoh.Encoding(encoding),
                        )
            stop.wait(poll_s)
        core.outbox.close()
    finally:
        stop_sinks(sinks)
        metrics.close()
        for entity in (*faults, *health, *fixes, *alive, fleet_q, *vessel_q):
            entity.undeclare()
        log.info("aggregator down; refused %s", dict(core.refused.counts) or "nothing")
