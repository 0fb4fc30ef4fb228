"""The alert rule for a value that must stay low (DESIGN 4), pure and on vessel time.

As in Prometheus alerting, per (kind, side, level): ok -> pending when the value reaches the
threshold with enough excitation; pending -> firing once it has stayed there ``for_s`` of
vessel time (back to ok if it drops or excitation is lost first); firing -> resolved once it
has stayed below threshold - hysteresis for ``clear_s``. An unexcited estimate proves nothing:
it neither advances a pending alert nor clears a firing one. ``propwatch analyze`` and the
aggregator run the same rule.
"""

from dataclasses import dataclass
from typing import Literal

from schemas.messages import Alert, FaultEstimate

State = Literal["ok", "pending", "firing", "resolved"]

WARNING_LOSS = 0.15  # a loss of effectiveness worth a look
CRITICAL_LOSS = 0.40  # one the vessel should come home with


@dataclass(frozen=True, slots=True)
class AlertRule:
    kind: str  # "propeller_loss", "propulsion_efficiency"
    side: str | None  # "port", "stbd" or None
    level: str  # "warning", "critical"
    threshold: float
    for_s: float = 10.0
    clear_s: float = 10.0
    hysteresis: float = 0.05


def default_rules(
    warning: float = WARNING_LOSS,
    critical: float = CRITICAL_LOSS,
    for_s: float = 10.0,
    clear_s: float = 10.0,
    hysteresis: float = 0.05,
) -> list[AlertRule]:
    rules = []
    for kind, sides in (("propeller_loss", ("port", "stbd")), ("propulsion_efficiency", (None,))):
        for side in sides:
            for level, threshold in (("warning", warning), ("critical", critical)):
                rules.append(AlertRule(kind, side, level, threshold, for_s, clear_s, hysteresis))
    return rules


def alert_id(vessel: str, kind: str, side: str | None, level: str) -> str:
    return f"{vessel}/{kind}/{side or '-'}/{level}"


def rule_input(rule: AlertRule, estimate: FaultEstimate) -> tuple[float, bool]:
    """The (value, judged) a loss rule takes from an estimate: a side's one-sided loss, or the
    common loss, which needs both sides judged, the hull inside the speeds it was learned at
    (beyond them a drag mismatch reads as a common loss) and the water's current known where the
    vessel turns (a weave through an unknown current moves both losses with it). On estimates
    as columns too (any object with FaultEstimate's field names as numpy arrays): then both are
    arrays."""
    if rule.kind == "propeller_loss":
        if rule.side == "port":
            return estimate.port_one_sided, estimate.port_excited
        return estimate.stbd_one_sided, estimate.stbd_excited
    status = estimate.status
    known = (status != "hull_out_of_range") & (status != "current_unknown")
    judged = estimate.port_excited & estimate.stbd_excited & known
    return estimate.common_loss, judged


@dataclass(frozen=True, slots=True)
class Transition:
    rule: AlertRule
    state: State
    t_s: float  # vessel time of the transition
    since_s: float  # vessel time the condition began (pending start, or clearing start)
    value: float


class AlertTracker:
    """One rule's state machine. ``update`` returns the transition it made, if any."""

    def __init__(self, rule: AlertRule) -> None:
        self.rule = rule
        self.state: State = "ok"
        self._since: float | None = None  # start of the pending or clearing condition

    def restore(self, state: State, since_s: float) -> None:
        """Take up a state from the journal (a restarted aggregator)."""
        self.state = state
        self._since = since_s if state == "pending" else None

    def update(self, t_s: float, value: float, excited: bool) -> Transition | None:
        rule = self.rule
        if not excited:
            if self.state == "pending":
                return self._go("ok", t_s, value)
            self._since = None  # a firing alert must clear on continuous evidence
            return None
        above = value >= rule.threshold
        if self.state in ("ok", "resolved"):
            if above:
                self._since = t_s
                return self._go("pending", t_s, value, since=t_s)
            return None
        if self.state == "pending":
            if not above:
                return self._go("ok", t_s, value)
            if t_s - self._since >= rule.for_s:
                return self._go("firing", t_s, value, since=self._since)
            return None
        # firing
        if value >= rule.threshold - rule.hysteresis:
            self._since = None
            return None
        if self._since is None:
            self._since = t_s
        if t_s - self._since >= rule.clear_s:
            return self._go("resolved", t_s, value, since=self._since)
        return None

    def changes(self, t_s, value, excited):
        """Per row (estimates in time order, as arrays), whether ``update`` would change
        anything there, a transition or the start or end of a condition, were the tracker in
        the state it is in now. Written as ``update``'s conditions, NaN as it takes it (a NaN
        value is never above a threshold)."""
        rule, since = self.rule, self._since
        if self.state in ("ok", "resolved"):
            return excited & (value >= rule.threshold)
        if self.state == "pending":
            return ~excited | ~(value >= rule.threshold) | (t_s - since >= rule.for_s)
        if since is None:  # firing, held
            return excited & ~(value >= rule.threshold - rule.hysteresis)
        # firing, clearing since ``since``: evidence broken, back above, or cleared
        return ~excited | (value >= rule.threshold - rule.hysteresis) | (t_s - since >= rule.clear_s)

    def first_change(self, t_s, value, excited) -> int:
        """The first row on which ``update`` would change anything (``changes``), len(t_s)
        when none would: the rows before it can go unjudged. (Arrays in, numpy's own methods:
        this module is imported by commands that must not load numpy.)"""
        change = self.changes(t_s, value, excited)
        return int(change.argmax()) if change.any() else len(change)

    def _go(self, state: State, t_s: float, value: float, since: float | None = None) -> Transition:
        self.state = state
        if state in ("ok", "resolved"):
            self._since = None
        return Transition(self.rule, state, t_s, t_s if since is None else since, value)


LOSS_KINDS = ("propeller_loss", "propulsion_efficiency")


def tracker_alert(vessel: str, was: State, transition: Transition, silenced: bool = False) -> Alert | None:
    """The Alert a tracker's transition announces, None for none: a pending alert that drops
    back to ok is resolved (it was announced); nothing else goes back to ok."""
    state = "resolved" if transition.state == "ok" and was == "pending" else transition.state
    if state == "ok":
        return None
    rule = transition.rule
    return Alert(
        alert_id=alert_id(vessel, rule.kind, rule.side, rule.level),
        vessel=vessel,
        kind=rule.kind,
        side=rule.side,
        level=rule.level,
        state=state,
        value=float(transition.value),
        threshold=float(rule.threshold),
        t_s=float(transition.t_s),
        since_s=float(transition.since_s),
        silenced=silenced,
    )


def judge_estimate(trackers, estimate: FaultEstimate, silenced: bool = False) -> list[Alert]:
    """The loss rules' trackers on one estimate, and the alerts their transitions announce:
    the aggregator's judgement and ``propwatch analyze``'s."""
    out = []
    for tracker in trackers:
        value, excited = rule_input(tracker.rule, estimate)
        was = tracker.state
        transition = tracker.update(estimate.t_s, value, excited)
        alert = tracker_alert(estimate.vessel, was, transition, silenced) if transition else None
        if alert is not None:
            out.append(alert)
    return out
