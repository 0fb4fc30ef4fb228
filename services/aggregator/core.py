"""The aggregator's logic, free of Zenoh (DESIGN 4).

- propeller_loss (per side, on the one-sided part) and propulsion_efficiency (the common part),
  warning and critical, with the same rule as `propwatch analyze`, on vessel time, only with
  enough excitation;
- gnss_degraded (no fix, or HDOP above a limit, held for_s) and estimator_reset (the estimator
  reset the vessel's filter) from health;
- estimator_stalled: fixes have kept arriving for stalled_s wall seconds and no estimate came
  (the estimator that owns the vessel is down, wedged or refuses everything); the next estimate
  resolves it. The clock runs while fixes flow: it starts at the first fix since the last
  estimate, and again at the first fix after a silence, as after a link cut, when the estimates
  of the backlog the estimator recovers are still on their way;
- link: a vessel with no fix for stale_s wall seconds, or whose liveliness token went away, is
  STALE: a link_lost warning in state ``stale``, and every alert of it that was firing is
  suspended (state ``stale``, never resolved by it); after link_lost_s it is a link_lost
  critical. While stale the vessel's other alerts are inhibited: estimates still arrive (they
  come from fixes received before the link went, and nothing accepted is lost) and are judged,
  but what would fire is recorded as suspended (``stale``) and notifies (``firing``) only when
  the vessel is back. When fixes come back the link alerts clear and the suspended ones resume.
Every transition is appended to the journal before it is published: it goes out through the
outbox (``outbox.due``), which reads the journal. Outside a step each transition is its own
transaction; inside ``with core.step():`` (the service's loop step) the step's transitions are
journaled together, in order, in one transaction when the step ends, and the outbox has them
only after that commit. On start the journal's active alerts are restored, so a restart raises
nothing twice. Samples come in raw (``ingest``): the key names the vessel,
and a payload that does not decode, or names another vessel, is refused and counted.
"""

import collections
import contextlib
import logging
import time
from dataclasses import dataclass, field

import msgspec

from schemas.codec import DecodeError, decode_finite
from schemas.keys import BadKey, parse_vessel_key
from schemas.messages import Alert, FaultEstimate, FleetStatus, VesselHealth, VesselStatus
from services.aggregator.journal import Journal
from services.aggregator.outbox import Outbox
from services.alerting.quiet import at_rest, lowest_threshold
from services.alerting.rule import (
    LOSS_KINDS,
    AlertRule,
    AlertTracker,
    alert_id,
    default_rules,
    judge_estimate,
    tracker_alert,
)
from services.burstlog import Refusals

HDOP_DEGRADED = 5.0
KEYS_REMEMBERED = 1 << 18  # parsed keys kept (4 a vessel): past it the memory starts over, never grows
MESSAGES = {"fault": FaultEstimate, "health": VesselHealth}
# the aggregator's own alerts: (kind, side, level)
RESET = ("estimator_reset", None, "warning")
STALLED = ("estimator_stalled", None, "warning")
LINK_STALE = ("link_lost", None, "warning")  # state stale: the vessel's link is down
LINK_LOST = ("link_lost", None, "critical")

log = logging.getLogger("propwatch.aggregator")


@dataclass
class VesselView:
    last_fix_wall_s: float | None = None
    first_fix_wall_s: float | None = None  # the stall clock: the first fix since the last estimate
    stale: bool = False
    link_lost: bool = False
    estimate: FaultEstimate | None = None
    resets: int | None = None  # the estimator's reset count last seen (None: no health yet)
    reset_fired_t_s: float | None = None
    trackers: dict[str, AlertTracker] = field(default_factory=dict)
    # made once with the view, so that an estimate or a health report costs no lookups by name
    loss: list[AlertTracker] = field(default_factory=list)  # the loss rules' trackers, in rule order
    gnss: AlertTracker | None = None
    stalled_id: str = ""
    at_rest: bool = True  # every loss tracker ok or resolved (then a low estimate changes none of them)


class AggregatorCore:
    def __init__(
        self,
        journal: Journal,
        rules: list[AlertRule] | None = None,
        stale_s: float = 10.0,
        link_lost_s: float = 60.0,
        clear_s: float = 10.0,
        silenced=(),
        started_wall_s: float | None = None,
        stalled_s: float = 10.0,
    ) -> None:
        self.journal, self.outbox = journal, Outbox(journal)
        self.refused = Refusals(log)
        self.rules = rules or default_rules()
        self.stale_s, self.link_lost_s, self.clear_s, self.stalled_s = stale_s, link_lost_s, clear_s, stalled_s
        self.silenced = set(silenced)
        self.vessels: dict[str, VesselView] = {}
        self.transitions: collections.Counter[tuple[str, str, str]] = collections.Counter()  # (kind, level, state)
        self.active: dict[str, Alert] = {a.alert_id: a for a in journal.active()}
        self._started_wall_s = time.time() if started_wall_s is None else started_wall_s
        self.samples: collections.Counter[str] = collections.Counter()  # handed in by ingest, by topic
        self._step: list[tuple[Alert, float]] | None = None  # a step's transitions, journaled when it ends
        self._keys: dict[str, tuple[str, str]] = {}  # key -> (vessel, topic), for the keys that parsed
        # the lowest threshold of the loss rules: an estimate below it on every side moves no tracker at rest
        self._lowest = lowest_threshold(self.rules)
        for alert in self.active.values():
            self._restore(alert)

    def _view(self, vessel: str) -> VesselView:
        view = self.vessels.get(vessel)
        if view is None:
            view = self.vessels[vessel] = VesselView()
            rules = self.rules + [
                AlertRule("gnss_degraded", None, "warning", 0.5, clear_s=self.clear_s, hysteresis=0.0)
            ]
            for rule in rules:
                view.trackers[alert_id(vessel, rule.kind, rule.side, rule.level)] = AlertTracker(rule)
            view.loss = [t for t in view.trackers.values() if t.rule.kind in LOSS_KINDS]
            view.gnss = view.trackers[alert_id(vessel, "gnss_degraded", None, "warning")]
            view.stalled_id = alert_id(vessel, *STALLED)
        return view

    def _restore(self, alert: Alert) -> None:
        view = self._view(alert.vessel)
        if view.last_fix_wall_s is None:  # a vessel that died while we were down must go stale too
            view.last_fix_wall_s = self._started_wall_s
        tracker = view.trackers.get(alert.alert_id)
        if tracker is not None:
            tracker.restore("firing" if alert.state == "stale" else alert.state, alert.since_s)
            view.at_rest = False
        elif alert.kind == "link_lost":
            view.stale = True
            view.link_lost = alert.level == "critical" or view.link_lost
        elif alert.kind == "estimator_reset":
            view.reset_fired_t_s = alert.t_s
        # estimator_stalled needs nothing here: being in self.active keeps it from firing again
        # (a suspended one resumes by _stall), and the next estimate resolves it

    def _emit(self, vessel, what, state, value, threshold, t_s, since_s, wall_s) -> Alert:
        """A transition of one of the aggregator's own alerts (``what``: kind, side, level)."""
        kind, side, level = what
        alert = Alert(
            alert_id=alert_id(vessel, kind, side, level),
            vessel=vessel,
            kind=kind,
            side=side,
            level=level,
            state=state,
            value=float(value),
            threshold=float(threshold),
            t_s=float(t_s),
            since_s=float(since_s),
            silenced=vessel in self.silenced,
        )
        return self._record(alert, wall_s)

    def _again(self, alert: Alert, state: str, t_s: float, wall_s: float) -> Alert:
        """An alert goes to another state as it stands (suspended, resumed)."""
        again = msgspec.structs.replace(alert, state=state, t_s=float(t_s), silenced=alert.vessel in self.silenced)
        return self._record(again, wall_s)

    def _record(self, alert: Alert, wall_s: float) -> Alert:
        if alert.state == "firing" and alert.kind != "link_lost" and self.vessels[alert.vessel].stale:
            alert = msgspec.structs.replace(
                alert, state="stale"
            )  # inhibited while offline: it fires when the vessel is back
        if self._step is not None:
            self._step.append((alert, wall_s))  # journaled when the step ends, before anyone hears of it
        else:
            self.journal.append(alert, wall_s)  # before anyone hears of it
            self.outbox.appended()
        self.transitions[alert.kind, alert.level, alert.state] += 1
        if alert.state == "resolved":
            self.active.pop(alert.alert_id, None)
        else:
            self.active[alert.alert_id] = alert
        return alert

    @contextlib.contextmanager
    def step(self):
        """The transitions made inside are journaled in one transaction as it ends (also when
        it ends by an error: the core has taken them), and only then handed to the outbox."""
        if self._step is not None:  # nested: the outer step journals
            yield
            return
        self._step = []
        try:
            yield
        finally:
            made, self._step = self._step, None
            if made:
                self.journal.append_many(made)
                self.outbox.appended()

    # --- inputs -----------------------------------------------------------------------
    def ingest(self, key: str, payload: bytes, encoding: str, wall_s: float) -> list[Alert]:
        """A sample on fleet/<v>/gnss (only its arrival counts: the estimator judges fixes),
        fleet/<v>/fault or fleet/<v>/health."""
        vessel, topic = self.vessel_of(key)
        if vessel is None:
            return []
        self.samples[topic] += 1
        if topic == "gnss":
            return self.on_fix_arrival(vessel, wall_s)
        kind = MESSAGES.get(topic)
        if kind is None:  # not a key the aggregator subscribes to
            self.refused("unexpected_topic", f"a sample on {key}")
            return []
        try:
            message = decode_finite(payload, encoding, kind)
        except DecodeError as error:
            self.refused(error.reason, f"{kind.__name__}: {error} on {key}")
            return []
        if message.vessel != vessel:  # the key says who it is; a payload that disagrees is refused
            self.refused("vessel_mismatch", f"{kind.__name__} on {key}: names {message.vessel!r}")
            return []
        return self.on_fault(message, wall_s) if topic == "fault" else self.on_health(message, wall_s)

    def ingest_alive(self, key: str, alive: bool, connected: bool, wall_s: float) -> list[Alert]:
        """A vessel's liveliness token came or went. When our own link is down (a router restart
        takes every token away at once) it says nothing of the vessel: a vessel that is really
        gone goes stale without fixes, after stale_s."""
        vessel, _ = self.vessel_of(key)
        if vessel is None or (not alive and not connected):
            return []
        return self.on_alive(vessel, alive, wall_s)

    def vessel_of(self, key: str) -> tuple[str | None, str | None]:
        known = self._keys.get(key)
        if known is not None:
            return known
        try:
            parsed = parse_vessel_key(key)
        except BadKey as bad:
            self.refused(bad.reason, f"a sample on {key}: {bad}")
            return None, None
        if len(self._keys) >= KEYS_REMEMBERED:  # a sender cycling through vessel ids must not grow it
            self._keys.clear()
        self._keys[key] = parsed
        return parsed

    def on_fix_arrival(self, vessel: str, wall_s: float) -> list[Alert]:
        view = self._view(vessel)
        # after a silence of half stalled_s (longer than fixes are apart, shorter than stalled_s
        # less the second or so a recovered backlog takes) the clock starts over
        if view.first_fix_wall_s is None or wall_s - view.last_fix_wall_s >= self.stalled_s / 2:
            view.first_fix_wall_s = wall_s
        view.last_fix_wall_s = wall_s
        return self._back_online(vessel, view, wall_s) if view.stale else []

    def on_alive(self, vessel: str, alive: bool, wall_s: float) -> list[Alert]:
        view = self._view(vessel)
        if not alive and not view.stale:
            return self._go_stale(vessel, view, wall_s)
        return []

    def on_fault(self, est: FaultEstimate, wall_s: float) -> list[Alert]:
        view = self._view(est.vessel)
        view.estimate = est
        view.first_fix_wall_s = None  # the estimator is at work: the clock waits for the next fix
        out = self._unstall(view, est.t_s, wall_s) if self.active else []
        lowest = self._lowest
        if view.at_rest and est.port_one_sided < lowest and est.stbd_one_sided < lowest and est.common_loss < lowest:
            # the common case: every loss rule ok (or resolved) and the estimate below all of them. A
            # tracker at rest makes no transition and keeps no state on a value below its threshold
            # (AlertTracker.update): judging it would change nothing. tests/test_aggregator_core.py
            # checks this against judge_estimate.
            return out
        out += [self._record(alert, wall_s) for alert in judge_estimate(view.loss, est, est.vessel in self.silenced)]
        view.at_rest = at_rest(view.loss)
        return out

    def on_health(self, health: VesselHealth, wall_s: float) -> list[Alert]:
        view = self._view(health.vessel)
        out = []
        degraded = health.gnss.fix == "none" or (health.gnss.hdop is not None and health.gnss.hdop > HDOP_DEGRADED)
        out += self._track(health.vessel, view.gnss, health.t_s, 1.0 if degraded else 0.0, True, wall_s)
        if view.resets is None:  # the first health after a (re)start is the baseline, not a reset
            view.resets = health.resets
        if health.resets > view.resets:
            view.reset_fired_t_s = health.t_s
            out.append(self._emit(health.vessel, RESET, "firing", health.resets, 1, health.t_s, health.t_s, wall_s))
        elif view.reset_fired_t_s is not None and health.t_s - view.reset_fired_t_s >= self.clear_s:
            out.append(
                self._emit(health.vessel, RESET, "resolved", health.resets, 1, health.t_s, view.reset_fired_t_s, wall_s)
            )
            view.reset_fired_t_s = None
        view.resets = health.resets
        return out

    def tick(self, wall_s: float) -> list[Alert]:
        """Staleness, link loss and a stalled estimator, on wall time (after the inputs of the
        same moment: an estimate that came with the fixes is not a stall)."""
        out = []
        for vessel, view in self.vessels.items():
            if view.last_fix_wall_s is None:
                continue
            quiet = wall_s - view.last_fix_wall_s
            if not view.stale and quiet >= self.stale_s:
                out += self._go_stale(vessel, view, wall_s)
            if view.stale and not view.link_lost and quiet >= self.link_lost_s:
                view.link_lost = True
                t = self._vessel_t(view)
                out.append(self._emit(vessel, LINK_LOST, "firing", quiet, self.link_lost_s, t, t, wall_s))
            out += self._stall(vessel, view, wall_s)
        return out

    # --- transitions ------------------------------------------------------------------
    def _track(self, vessel, tracker, t_s, value, excited, wall_s) -> list[Alert]:
        was = tracker.state
        transition = tracker.update(t_s, value, excited)
        alert = tracker_alert(vessel, was, transition, vessel in self.silenced) if transition else None
        return [self._record(alert, wall_s)] if alert else []

    def _stalled(self, vessel: str) -> Alert | None:
        view = self.vessels.get(vessel)
        return self.active.get(view.stalled_id) if view is not None else None

    def _stall(self, vessel, view, wall_s) -> list[Alert]:
        """Fires (or resumes one suspended by a cut) once fixes have flowed for stalled_s
        without an estimate; never while stale: no fixes flow then."""
        if view.stale or view.first_fix_wall_s is None:
            return []
        waited = view.last_fix_wall_s - view.first_fix_wall_s
        if waited < self.stalled_s:
            return []
        alert = self.active.get(view.stalled_id)
        if alert is not None and alert.state == "firing":
            return []
        t = self._vessel_t(view)  # the estimates stopped there
        return [self._emit(vessel, STALLED, "firing", waited, self.stalled_s, t, alert.since_s if alert else t, wall_s)]

    def _unstall(self, view, t_s, wall_s) -> list[Alert]:
        alert = self.active.get(view.stalled_id)
        if alert is None:
            return []
        return [self._emit(alert.vessel, STALLED, "resolved", 0.0, self.stalled_s, t_s, alert.since_s, wall_s)]

    @staticmethod
    def _vessel_t(view: VesselView) -> float:
        return view.estimate.t_s if view.estimate is not None else 0.0

    def _go_stale(self, vessel, view, wall_s) -> list[Alert]:
        view.stale = True
        t = self._vessel_t(view)
        quiet = wall_s - (view.last_fix_wall_s or wall_s)
        out = [self._emit(vessel, LINK_STALE, "stale", quiet, self.stale_s, t, t, wall_s)]
        for aid, tracker in view.trackers.items():
            if tracker.state == "firing":  # suspended, not resolved
                alert = self.active[aid]
                out.append(self._again(alert, "stale", t, wall_s))
        stalled = self._stalled(vessel)
        if stalled is not None and stalled.state == "firing":  # suspended too; it resumes by _stall, not on return
            out.append(self._again(stalled, "stale", t, wall_s))
        return out

    def _back_online(self, vessel, view, wall_s) -> list[Alert]:
        view.stale = False
        t = self._vessel_t(view)
        out = []
        # the suspended alerts resume before the link alerts resolve: a receiver that inhibits
        # them under link_lost (Alertmanager) then never shows one active and still stale
        for aid, tracker in view.trackers.items():
            if tracker.state == "firing" and self.active.get(aid) and self.active[aid].state == "stale":
                alert = self.active[aid]  # resumes as it was: the same alert, not a new one
                out.append(self._again(alert, "firing", t, wall_s))
        for what in (LINK_STALE, LINK_LOST):
            link = self.active.get(alert_id(vessel, *what))
            if link is not None:
                out.append(self._emit(vessel, what, "resolved", 0.0, self.stale_s, t, link.since_s, wall_s))
        view.link_lost = False
        return out

    # --- status -----------------------------------------------------------------------
    def status(self, wall_s: float, vessel: str | None = None) -> FleetStatus:
        vessels, alerts = [], collections.defaultdict(list)  # one pass over the active alerts, not one a vessel
        for alert in self.active.values():
            if vessel is None or alert.vessel == vessel:
                alerts[alert.vessel].append(alert)
        for name in sorted(self.vessels if vessel is None else [v for v in [vessel] if v in self.vessels]):
            view, est = self.vessels[name], self.vessels[name].estimate
            vessels.append(
                VesselStatus(
                    vessel=name,
                    t_s=est.t_s if est else None,
                    stale=view.stale,
                    stalled=self._stalled(name) is not None,
                    status=est.status if est else None,
                    model=est.model if est else None,
                    port_loss=est.port_loss if est else None,
                    stbd_loss=est.stbd_loss if est else None,
                    alerts=alerts.get(name, []),
                )
            )
        return FleetStatus(wall_time_s=wall_s, vessels=vessels)


def merge_status(replies) -> FleetStatus:
    """fleet/status as aggregators sharded by vessel answer it, one reply each: all their
    vessels, sorted. A vessel in two replies (shards whose keys overlap, or two sites judging the
    same fleet) is listed once, as the reply with its newest estimate has it."""
    replies = list(replies)
    best: dict[str, VesselStatus] = {}
    for reply in replies:
        for vessel in reply.vessels:
            known = best.get(vessel.vessel)
            if known is None or (vessel.t_s or -float("inf")) > (known.t_s or -float("inf")):
                best[vessel.vessel] = vessel
    wall = max((r.wall_time_s for r in replies), default=0.0)
    return FleetStatus(wall_time_s=wall, vessels=[best[name] for name in sorted(best)])
