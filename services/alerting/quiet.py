"""When judging an estimate can change nothing: the alert rule's shortcut for the aggregator.

``services/aggregator/core.py`` (``AggregatorCore.on_fault``) skips ``judge_estimate`` for a
vessel whose loss trackers are all at rest (ok or resolved) when the estimate is below the
lowest loss threshold on every part the rules read (one-sided port, one-sided stbd, common):
a tracker at rest makes no transition and keeps no state on a value below its threshold
(``AlertTracker.update``), excited or not. Offline analysis, which has the estimates as
columns, asks each tracker where it would next change instead (``AlertTracker.changes``).
"""

from services.alerting.rule import LOSS_KINDS, AlertRule

AT_REST = ("ok", "resolved")  # a tracker in these keeps no state


def lowest_threshold(rules: list[AlertRule]) -> float:
    """The lowest threshold of the loss rules (0 when there are none: nothing is quiet)."""
    return min((r.threshold for r in rules if r.kind in LOSS_KINDS), default=0.0)


def at_rest(trackers) -> bool:
    return all(t.state in AT_REST for t in trackers)
