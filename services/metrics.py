"""Prometheus metrics of the services (issue 18): a registry per service instance, served on
``/metrics`` when a service is given ``--metrics-port`` (docs/metrics.md).

Each service's metrics are a class here, made by its shell on its session and core. What a core
already counts is read from it when Prometheus scrapes (a collector, in the HTTP server's
thread: it copies what it reads and never writes); only what the shell alone sees (the samples
a loop hands in, the time a step takes, the puts it makes) is counted in the shell's loop. A
registry of its own per service (not prometheus_client's global one): tests run several
services in one process, and each scrape shows one service's figures.

METRIC_NAMES is the contract the dashboards and deploy/ rely on: tests/test_metrics.py checks
that a scrape of each service has every one of them.
"""

import contextlib
import sqlite3
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Protocol

from prometheus_client import CollectorRegistry, Counter, Histogram, disable_created_metrics, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.gc_collector import GCCollector
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector
from prometheus_client.registry import Collector

disable_created_metrics()  # no <counter>_created series: Prometheus needs none, each doubles a counter's
DEFAULT_HOST = "127.0.0.1"  # loopback: a scraper elsewhere is a deployment's choice (--metrics-host)

COMMON = ["propwatch_zenoh_connected", "propwatch_up_seconds", "process_start_time_seconds"]
METRIC_NAMES: dict[str, list[str]] = {
    "estimator": [
        "propwatch_fixes_received_total",
        "propwatch_fixes_processed_total",
        "propwatch_fixes_refused_total",
        "propwatch_fixes_lost_total",
        "propwatch_commands_received_total",
        "propwatch_commands_refused_total",
        "propwatch_vessels_owned",
        "propwatch_twins",
        "propwatch_messages_waiting",
        "propwatch_step_duration_seconds",
        "propwatch_fix_to_estimate_seconds",
        *COMMON,
    ],
    "aggregator": [
        "propwatch_alert_transitions_total",
        "propwatch_alerts_active",
        "propwatch_outbox_depth",
        "propwatch_samples_refused_total",
        "propwatch_vessels",
        "propwatch_vessel_loss",
        "propwatch_vessel_stale",
        "propwatch_alertmanager_deliveries_total",
        "propwatch_alertmanager_failures_total",
        *COMMON,
    ],
    "vessel": ["propwatch_vessel_messages_sent_total", "propwatch_source_refused_total", *COMMON],
    "tracer": ["propwatch_traced_total", "propwatch_traced_refused_total", *COMMON],
}

# learning: the hull, nothing judged
TWIN_STATUSES = ("warming_up", "ok", "no_excitation", "reset", "hull_out_of_range", "current_unknown", "learning")
ALERT_STATES = ("pending", "firing", "stale")  # the active ones
# a step is a few ms of samples (STEP_PERIOD_S) and the twin's work on them: 0.5 ms to 2.5 s
STEP_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
# a fix waits for its step (STEP_PERIOD_S) and for the step before it: ms normally, seconds in a backlog
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class _Scrape(Collector):
    """Metric families made by a function at each scrape. It reads what another thread writes:
    it copies dicts with list() / dict() (atomic under the GIL) and, should a dict still change
    under it, tries again."""

    def __init__(self, families: Callable[[], Iterable[Metric]]) -> None:
        self._families = families

    def collect(self) -> Iterable[Metric]:
        for attempt in range(3):
            try:
                return list(self._families())
            except RuntimeError:  # "dictionary changed size during iteration"
                if attempt == 2:
                    raise
        return []


def _counter(name: str, doc: str, labels: list[str], rows: Iterable[tuple[list[str], float]]) -> Metric:
    family = CounterMetricFamily(name, doc, labels=labels)
    for values, value in rows:
        family.add_metric(values, value)
    return family


def _gauge(name: str, doc: str, labels: list[str], rows: Iterable[tuple[list[str], float]]) -> Metric:
    family = GaugeMetricFamily(name, doc, labels=labels)
    for values, value in rows:
        family.add_metric(values, value)
    return family


def connected(session) -> bool:
    """The session has a router or a peer (a closed one has neither)."""
    try:
        return bool(session.info.routers_zid() or session.info.peers_zid())
    except Exception:  # closed under the scrape: zenoh raises its own error
        return False


class Exporter:
    """``/metrics`` of a registry over HTTP, in a daemon thread of prometheus_client's."""

    def __init__(self, registry: CollectorRegistry, port: int, host: str = DEFAULT_HOST) -> None:
        try:
            self._server, self._thread = start_http_server(port, addr=host, registry=registry)
        except OSError as error:  # in use, or not an address of this host
            raise ValueError(f"cannot serve metrics on {host}:{port}: {error}") from None
        self.host, self.port = host, self._server.server_address[1]

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)


class ServiceMetrics:
    """One service instance's registry: the process, platform and GC collectors, whether its
    session is connected, its uptime; served by ``serve``."""

    def __init__(self, session=None) -> None:
        self.registry = CollectorRegistry()
        for collector in (ProcessCollector, PlatformCollector, GCCollector):
            collector(registry=self.registry)
        self.session, self._started = session, time.monotonic()
        self.exporter: Exporter | None = None
        self.registry.register(_Scrape(self._common))

    def _common(self) -> Iterable[Metric]:
        yield _gauge(
            "propwatch_zenoh_connected",
            "1 while the service's Zenoh session has a router or a peer, else 0",
            [],
            [([], 1.0 if self.session is not None and connected(self.session) else 0.0)],
        )
        yield _gauge("propwatch_up_seconds", "Seconds since the service started", [], [([], self.uptime_s())])

    def uptime_s(self) -> float:
        return time.monotonic() - self._started

    def serve(self, port: int, host: str = DEFAULT_HOST):
        """Serve /metrics on host:port (port 0: not served); returns self."""
        if port < 0 or port > 65535:
            raise ValueError(f"--metrics-port must be 0 (off) or a TCP port, got {port}")
        if port:
            self.exporter = Exporter(self.registry, port, host)
        return self

    def close(self) -> None:
        if self.exporter is not None:
            self.exporter.close()
            self.exporter = None


class EstimatorMetrics(ServiceMetrics):
    """The worker's flow: counted in the loop (received, the step's time, fix to estimate) and
    read from the EstimatorCore at each scrape (the rest). Every one labelled ``worker``."""

    def __init__(self, core, session=None) -> None:
        super().__init__(session)
        self.core, w, r = core, core.worker, self.registry
        self.fixes_received = Counter(
            "propwatch_fixes_received_total",
            "Fixes (fleet/*/gnss samples) the worker's subscriber handed to the core, its vessels' or not",
            ["worker"],
            registry=r,
        ).labels(w)
        self.commands_received = Counter(
            "propwatch_commands_received_total",
            "Commands (fleet/*/propulsion samples) handed to the core, its vessels' or not",
            ["worker"],
            registry=r,
        ).labels(w)
        self.step_duration = Histogram(
            "propwatch_step_duration_seconds",
            "Wall seconds of a loop step that had work: ingesting its samples, the twins' step, the puts",
            ["worker"],
            buckets=STEP_BUCKETS,
            registry=r,
        ).labels(w)
        self.fix_to_estimate = Histogram(
            "propwatch_fix_to_estimate_seconds",
            "Wall seconds from the arrival of the fix an estimate was made at to the estimate's put",
            ["worker"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        ).labels(w)
        r.register(_Scrape(self._from_core))

    def published(self, arrivals: Iterable[float], wall_s: float) -> None:
        """The estimates of a step are out, their fixes having arrived at ``arrivals``."""
        for arrival in arrivals:
            self.fix_to_estimate.observe(max(0.0, wall_s - arrival))

    def _from_core(self) -> Iterable[Metric]:
        core, w = self.core, self.core.worker
        yield _counter(
            "propwatch_fixes_processed_total", "Fixes the twins took", ["worker"], [([w], core.processed_fixes)]
        )
        for topic, what in (("gnss", "fixes"), ("propulsion", "commands")):
            counts = dict(core.refused[topic])
            yield _counter(
                f"propwatch_{what}_refused_total",
                f"{what.capitalize()} refused (undecodable, out of limits, refused by the twin, a bad key...)",
                ["worker", "reason"],
                [([w, reason], n) for reason, n in sorted(counts.items())],
            )
        yield _counter(
            "propwatch_fixes_lost_total",
            "Fixes the worker's vessels sent and it never got, by the gaps in their seq",
            ["worker"],
            [([w], core.lost_fixes)],
        )
        states = list(core.vessels.values())
        yield _gauge("propwatch_vessels_owned", "Vessels this worker judges", ["worker"], [([w], len(states))])
        twins = dict.fromkeys(TWIN_STATUSES, 0)
        for state in states:
            status = "learning" if state.hull == "learning" else state.status
            twins[status] = twins.get(status, 0) + 1
        yield _gauge(
            "propwatch_twins",
            "The worker's vessels by their twin's latest status (learning: its hull is being learned)",
            ["worker", "status"],
            [([w, status], n) for status, n in twins.items()],
        )
        yield _gauge(
            "propwatch_messages_waiting",
            "Messages accepted and not yet stepped (a backlog is worked off a few a vessel a step)",
            ["worker"],
            [([w], core.waiting)],
        )


class AlertmanagerSender(Protocol):
    """What alertmanagers() reads of a sender (services/aggregator/alertmanager.py): ``url``,
    ``deliveries`` (alerts posted: ``transitions``, and active ones ``resent``; ``resends``
    counts the rounds) and ``failures`` by reason."""

    url: str
    deliveries: Mapping[str, int]
    failures: Mapping[str, int]


class AggregatorMetrics(ServiceMetrics):
    """Read from the AggregatorCore at each scrape: its transitions and active alerts, the
    journal's outbox, its refusals, the fleet's vessels."""

    def __init__(self, core, session=None) -> None:
        super().__init__(session)
        self.core = core
        self.senders: list = []
        self.registry.register(_Scrape(self._from_core))
        self.registry.register(_Scrape(self._from_senders))

    def alertmanagers(self, senders: Iterable[AlertmanagerSender]) -> None:
        """The Alertmanager senders whose counts to export (each with url, deliveries, failures)."""
        self.senders = list(senders)

    def _from_core(self) -> Iterable[Metric]:
        core = self.core
        yield _counter(
            "propwatch_alert_transitions_total",
            "Alert transitions journaled since the aggregator started",
            ["kind", "level", "state"],
            [(list(key), n) for key, n in sorted(dict(core.transitions).items())],
        )
        active: dict[tuple[str, str, str], int] = {}
        for alert in list(core.active.values()):
            key = (alert.kind, alert.level, alert.state)
            active[key] = active.get(key, 0) + 1
        yield _gauge(
            "propwatch_alerts_active",
            "Alerts not resolved (pending, firing, or stale: suspended while their vessel is offline)",
            ["kind", "level", "state"],
            [(list(key), n) for key, n in sorted(active.items())],
        )
        depth = outbox_depth(core.journal)
        yield _gauge(
            "propwatch_outbox_depth",
            "Journaled transitions not yet counted out (put, and the link up a lease since)",
            [],
            [] if depth is None else [([], depth)],
        )
        yield _counter(
            "propwatch_samples_refused_total",
            "Samples refused (undecodable, a bad key, naming another vessel...)",
            ["reason"],
            [([reason], n) for reason, n in sorted(dict(core.refused.counts).items())],
        )
        views = list(core.vessels.items())
        yield _gauge(
            "propwatch_vessels",
            "Vessels heard of, live or stale (no fix for the stale time, or their token gone)",
            ["state"],
            [(["live"], sum(not v.stale for _, v in views)), (["stale"], sum(bool(v.stale) for _, v in views))],
        )
        losses = []
        for name, view in views:
            est = view.estimate
            for side, loss in (("port", est and est.port_loss), ("stbd", est and est.stbd_loss)):
                if loss is not None:
                    losses.append(([name, side], loss))
        yield _gauge("propwatch_vessel_loss", "The latest estimated loss of each propeller", ["vessel", "side"], losses)
        yield _gauge(
            "propwatch_vessel_stale",
            "1 while a vessel is stale, else 0",
            ["vessel"],
            [([n], float(v.stale)) for n, v in views],
        )

    def _from_senders(self) -> Iterable[Metric]:
        deliveries, failures = [], []
        for sender in list(self.senders):
            done = sender.deliveries
            deliveries.append(([sender.url], done.get("transitions", 0) + done.get("resent", 0)))
            failures += [([sender.url, reason], n) for reason, n in sorted(dict(sender.failures).items())]
        yield _counter(
            "propwatch_alertmanager_deliveries_total",
            "Alerts delivered to an Alertmanager: transitions, and active alerts sent again",
            ["alertmanager"],
            deliveries,
        )
        yield _counter(
            "propwatch_alertmanager_failures_total",
            "Deliveries to an Alertmanager that failed, by reason",
            ["alertmanager", "reason"],
            failures,
        )


def outbox_depth(journal) -> int | None:
    """Rows in the journal's outbox, read on a connection of its own (read-only: the scrape's
    thread never shares the aggregator's); None for an in-memory journal."""
    if journal.path in ("", ":memory:"):
        return None
    uri = Path(journal.path).absolute().as_uri() + "?mode=ro"
    with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=1.0)) as db:
        return db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0]


class VesselMetrics(ServiceMetrics):
    """Counted as the agent puts; what its source refused read from its ``report`` (a live
    source's LogReport) at each scrape."""

    def __init__(self, source=None, session=None) -> None:
        super().__init__(session)
        self.source = source
        sent = Counter(
            "propwatch_vessel_messages_sent_total",
            "Messages the agent put, by topic",
            ["topic"],
            registry=self.registry,
        )
        self.sent = {topic: sent.labels(topic) for topic in ("gnss", "propulsion")}
        self.registry.register(_Scrape(self._from_source))

    def _from_source(self) -> Iterable[Metric]:
        report = getattr(self.source, "report", None)
        rejected = dict(report.rejected) if report is not None else {}
        yield _counter(
            "propwatch_source_refused_total",
            "What the vessel's source refused (bad sentences, messages...), by reason; live sources only",
            ["reason"],
            [([reason], n) for reason, n in sorted(rejected.items())],
        )


class TracerMetrics(ServiceMetrics):
    def __init__(self, refused=None, session=None, topics: Iterable[str] = ("gnss", "fault", "alert")) -> None:
        """``refused``: the tracer's Refusals (read at each scrape); ``topics``: those it traces."""
        super().__init__(session)
        traced = Counter(
            "propwatch_traced_total", "Messages logged to Rerun, by topic", ["topic"], registry=self.registry
        )
        self.traced = {topic: traced.labels(topic) for topic in topics}
        self.refused = refused
        self.registry.register(_Scrape(self._refusals))

    def _refusals(self) -> Iterable[Metric]:
        counts = dict(self.refused.counts) if self.refused is not None else {}
        yield _counter(
            "propwatch_traced_refused_total",
            "Messages not traced (undecodable, unplottable...), by reason",
            ["reason"],
            [([reason], n) for reason, n in sorted(counts.items())],
        )
