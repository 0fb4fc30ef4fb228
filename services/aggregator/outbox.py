"""When a journaled transition is out, and what to put now (no I/O beyond the journal).

A Zenoh put returns once the sample is in the session's transmit queue, not once it has left
the host: a kill -9 a moment later, or a link that dies under it, loses it. Zenoh
acknowledges nothing, so a put counts as out once the link has stayed up for a lease after
it: a link that died under it is noticed within the lease (its keep-alives stop), and then
everything not yet counted is put again on reconnection. A crash leaves the uncounted in the
journal's outbox for the restarted aggregator: a transition can be published twice, unchanged,
never lost. A loop that ends normally counts what it put: the session outlives it and sends
what it holds.

Telling the journal what is out is a commit (a wait on the disk): it is told at most every
COUNT_EVERY_S, so the loop pays one such commit a second, not one a step. What is out and not
yet told is put again after a crash, as one put just before it is: at least once either way."""

import collections

from schemas.messages import Alert
from services.aggregator.journal import Journal

CONFIRM_MARGIN_S = 2.0  # past the lease: the lease is counted from the last keep-alive heard
CONFIRM_S = 10.0 + CONFIRM_MARGIN_S  # zenoh's default lease
COUNT_EVERY_S = 1.0


class Outbox:
    def __init__(self, journal: Journal, confirm_s: float = CONFIRM_S) -> None:
        self.journal, self.confirm_s = journal, confirm_s
        self._in_flight: collections.deque[tuple[float, int]] = collections.deque()  # (put at, id)
        self._last_put_id = 0
        self._dirty = True  # whatever a crash left goes out first
        self._counted: int | None = None  # out through this id, the journal not yet told
        self._told_s = -float("inf")

    def appended(self) -> None:
        """The journal has a new transition."""
        self._dirty = True

    def due(self, now_s: float, connected: bool) -> list[Alert]:
        """The transitions to put now (monotonic ``now_s``)."""
        if not connected:  # what was put and not yet counted goes again once the link is back
            self._tell()  # what was counted before the cut stays out
            self._in_flight.clear()
            self._last_put_id, self._dirty = 0, True
            return []
        self._count_out(lambda put_s: now_s - put_s >= self.confirm_s)
        if self._counted is not None and now_s - self._told_s >= COUNT_EVERY_S:
            self._tell()
            self._told_s = now_s
        if not self._dirty:
            return []
        due = self.journal.unpublished(self._last_put_id)
        self._in_flight.extend((now_s, row_id) for row_id, _ in due)
        self._last_put_id = due[-1][0] if due else self._last_put_id
        self._dirty = False
        return [alert for _, alert in due]

    def close(self) -> None:
        """The loop ends normally: all that was put is out."""
        self._count_out(lambda put_s: True)
        self._tell()

    def _count_out(self, old_enough) -> None:
        while self._in_flight and old_enough(self._in_flight[0][0]):
            self._counted = self._in_flight.popleft()[1]

    def _tell(self) -> None:
        if self._counted is not None:
            self.journal.published_through(self._counted)
            self._counted = None
