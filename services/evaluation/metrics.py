"""The campaign's figures, from alert transitions and estimates: pure functions, no I/O.

A transition is ``(t_s, kind, side, level, state)`` with t_s in seconds from the run's start
(the alert rule's ``Alert`` fields). An *alert* is one rule (kind, side, level) reaching
"firing". Definitions (docs/evaluation.md):

- false alarm: an alert that fires when there is no fault of its kind: in a healthy run any; in
  a one-sided run (step, dead, one-sided fouling) a propulsion_efficiency alert or a
  propeller_loss on the healthy side; in both-sided fouling a propeller_loss on either side;
  and any alert that fires before the fault's onset.
- detection delay: from the onset to the first "pending" and the first "firing" of the right
  kind, side and level (propeller_loss on the faulty side at warning level for one-sided losses
  >= 0.15, critical for a dead propeller; propulsion_efficiency at warning for fouling of both).
- missed: a run whose fault should be detected and whose right alert never fires.
- estimate error: per side, the estimate minus the true loss over the run's last 60 s.
"""

import math
from dataclasses import dataclass

import numpy as np

from services.alerting.rule import WARNING_LOSS
from services.evaluation.campaign import FaultSpec

KINDS = ("propeller_loss", "propulsion_efficiency")
Transition = tuple[float, str, str | None, str, str]


def other_side(side: str) -> str:
    return "stbd" if side == "port" else "port"


def is_false_alarm(fault: FaultSpec, kind: str, side: str | None, t_s: float) -> bool:
    """Whether an alert of ``kind``/``side`` firing at ``t_s`` names a fault the run has not."""
    if fault.kind == "healthy" or t_s < fault.start_s:
        return True
    if fault.side == "both":
        return kind == "propeller_loss"
    return kind == "propulsion_efficiency" or side != fault.side


def false_alarms(fault: FaultSpec, transitions: list[Transition]) -> dict[str, int]:
    """False alerts by kind (each rule reaching firing counts once per firing)."""
    counts = dict.fromkeys(KINDS, 0)
    for t, kind, side, _level, state in transitions:
        if state == "firing" and is_false_alarm(fault, kind, side, t):
            counts[kind] += 1
    return counts


def expected_alert(fault: FaultSpec) -> tuple[str, str | None, str] | None:
    """(kind, side, level) the fault should raise, None when none is expected (healthy, or a
    one-sided loss below the warning threshold)."""
    if fault.kind == "dead":
        return ("propeller_loss", fault.side, "critical")
    if fault.kind == "foul-both":
        return ("propulsion_efficiency", None, "warning")
    if fault.kind in ("step", "foul-one") and fault.loss >= WARNING_LOSS:
        return ("propeller_loss", fault.side, "warning")
    return None


def first_time(
    transitions: list[Transition], kind: str, side: str | None, level: str | None, state: str, after_s: float
) -> float | None:
    """The first transition into ``state`` of that kind and side (any level if None) at or
    after ``after_s``."""
    for t, k, s, lvl, st in transitions:
        if st == state and k == kind and s == side and (level is None or lvl == level) and t >= after_s:
            return t
    return None


@dataclass(frozen=True, slots=True)
class Detection:
    expected: bool
    pending_delay_s: float | None
    firing_delay_s: float | None
    missed: bool
    warning_pending_delay_s: float | None = None  # dead propeller: its warning level too
    warning_firing_delay_s: float | None = None


def detection(fault: FaultSpec, transitions: list[Transition]) -> Detection:
    want = expected_alert(fault)
    if want is None:
        return Detection(False, None, None, False)
    kind, side, level = want
    onset = fault.start_s

    def delay(state, lvl):
        t = first_time(transitions, kind, side, lvl, state, onset)
        return None if t is None else t - onset

    firing = delay("firing", level)
    extra = {}
    if fault.kind == "dead":
        extra = {
            "warning_pending_delay_s": delay("pending", "warning"),
            "warning_firing_delay_s": delay("firing", "warning"),
        }
    return Detection(True, delay("pending", level), firing, firing is None, **extra)


def alerted_side(fault: FaultSpec, transitions: list[Transition]) -> bool:
    """Whether a propeller_loss alert fired on the faulty side (any level, after onset)."""
    return first_time(transitions, "propeller_loss", fault.side, None, "firing", fault.start_s) is not None


def other_side_silent(fault: FaultSpec, transitions: list[Transition]) -> bool:
    """No propeller_loss alert fired on the healthy side of a one-sided fault, at any time."""
    return first_time(transitions, "propeller_loss", other_side(fault.side), None, "firing", -math.inf) is None


def first_kind_fired(fault: FaultSpec, transitions: list[Transition]) -> str | None:
    """The kind of the first alert to fire after the onset ("propeller_loss:port" style)."""
    for t, kind, side, _level, state in transitions:
        if state == "firing" and t >= fault.start_s:
            return kind if side is None else f"{kind}:{side}"
    return None


def final_error(t_s: np.ndarray, loss: np.ndarray, loss_true: np.ndarray, end_s: float, window_s: float = 60.0):
    """Per side (port, stbd): (mean, std) of estimate - truth over [end - window, end]; NaN
    where the window holds no estimate."""
    inside = t_s >= end_s - window_s
    if not inside.any():
        return [(math.nan, math.nan), (math.nan, math.nan)]
    err = loss[inside] - loss_true[inside]
    return [(float(err[:, i].mean()), float(err[:, i].std())) for i in range(2)]


def quantiles(values, missed: int = 0) -> dict:
    """Median and p90 of delays, a missed run counting as an infinite delay (so a median with
    half the runs missed is inf, reported as None)."""
    data = sorted([float(v) for v in values] + [math.inf] * missed)
    if not data:
        return {"n": 0, "median": None, "p90": None}

    def q(p):
        value = float(np.percentile(np.array(data), p, method="lower" if math.inf in data else "linear"))
        return None if math.isinf(value) else round(value, 3)

    return {"n": len(data), "median": q(50), "p90": q(90)}


def mean_std(values) -> dict:
    data = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if not len(data):
        return {"n": 0, "mean": None, "std": None}
    return {"n": int(len(data)), "mean": round(float(data.mean()), 4), "std": round(float(data.std()), 4)}
