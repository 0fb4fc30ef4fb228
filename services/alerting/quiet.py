"""When judging an estimate can change nothing: the alert rule's shortcut, for the aggregator
and for offline judging.

``services/aggregator/core.py`` (``AggregatorCore.on_fault``) skips ``judge_estimate`` for a
vessel whose loss trackers are all at rest (ok or resolved) when the estimate is below the
lowest loss threshold on every part the rules read (one-sided port, one-sided stbd, common):
a tracker at rest makes no transition and keeps no state on a value below its threshold
(``AlertTracker.update``), excited or not. Offline, the estimates come as columns and the
one-sided and common parts are not split yet, so ``quiet`` takes the per-side losses: every
part of ``split_losses`` (both clip to [0, 1] first, then common = min, one-sided = side - common)
is at most the larger clipped side loss, so a row below ``lowest`` there is below it on every
part, and the aggregator's condition holds. It skips no row the aggregator would judge.
"""

import numpy as np

from services.alerting.rule import LOSS_KINDS, AlertRule

AT_REST = ("ok", "resolved")  # a tracker in these keeps no state


def lowest_threshold(rules: list[AlertRule]) -> float:
    """The lowest threshold of the loss rules (0 when there are none: nothing is quiet)."""
    return min((r.threshold for r in rules if r.kind in LOSS_KINDS), default=0.0)


def at_rest(trackers) -> bool:
    return all(t.state in AT_REST for t in trackers)


def quiet(rest: np.ndarray, loss: np.ndarray, lowest: float) -> np.ndarray:
    """Per row, whether judging the estimate can change nothing: its vessel's trackers are all
    at rest (``rest``, (k,)) and both side losses (``loss``, (k, 2)), clipped to [0, 1], are
    below ``lowest``. For 0 < lowest <= 1 that is both raw losses below it; above 1 the raw
    test is only stricter; at or below 0 nothing is quiet. NaN is never quiet."""
    if lowest <= 0.0:
        return np.zeros(len(rest), bool)
    return rest & (loss.max(axis=1) < lowest)
