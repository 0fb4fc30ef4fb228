"""What one vessel may cost a worker, counted on the vessel's own clock.

A token bucket per vessel and key: ``rate_hz`` messages a vessel second, ``burst_s`` of them
at once. Counted in vessel time rather than on arrival, so the backlog a vessel's cache gives
back after a link cut (an hour of fixes arriving in a second, each at its own time) passes
whole, while a flood of messages crowded into little vessel time is refused before it costs the
twin anything. A sender that games its timestamps still costs no more than its own backlog
bound and a step's round cap (services/estimator/core.py): the others are stepped first.
"""

from dataclasses import dataclass

from services.twin.checks import CLOCK_RESTART_AFTER


@dataclass(slots=True)
class Budget:
    tokens: float
    t_s: float | None = None  # the latest vessel time the bucket was filled to
    behind: int = 0  # messages in a row older than t_s


def capacity(rate_hz: float, burst_s: float) -> float:
    return max(1.0, rate_hz * burst_s)


def full_budget(rate_hz: float, burst_s: float) -> Budget:
    return Budget(tokens=capacity(rate_hz, burst_s))


def admit(budget: Budget, t_s: float, rate_hz: float, capacity_msgs: float) -> bool:
    """Spend a token for a message at vessel time t_s, or refuse it (False); the bucket holds
    ``capacity_msgs`` (``capacity``: computed once a batch, not per message). Time gained since
    the last message refills the bucket; older messages refill nothing, but as many in a row as
    restart the twin's clock restart the bucket's too."""
    if budget.t_s is None or t_s >= budget.t_s:
        if budget.t_s is not None:
            budget.tokens = min(capacity_msgs, budget.tokens + (t_s - budget.t_s) * rate_hz)
        budget.t_s, budget.behind = t_s, 0
    else:
        budget.behind += 1
        if budget.behind >= CLOCK_RESTART_AFTER:
            budget.t_s, budget.behind = t_s, 0
    if budget.tokens < 1.0:
        return False
    budget.tokens -= 1.0
    return True
