"""A progress bar for long offline runs: fixes done of the total and fixes per second, drawn
at the first step, then redrawn in place (carriage returns) at most a few times a second, on
a terminal only."""

import sys
import time

WIDTH = 30


class Progress:
    """Call with the fixes each step did; ``close`` at the end. Silent unless ``enabled``
    (default: the stream is a terminal), so a pipe or a log file gets nothing."""

    def __init__(self, total: int, stream=None, enabled: bool | None = None, interval_s: float = 0.25) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.enabled = _is_tty(self.stream) if enabled is None else enabled
        self.total, self.done, self.interval_s = max(0, int(total)), 0, interval_s
        self.start = self._last = time.monotonic()
        self._drawn = False

    def __call__(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.monotonic()
        if not self._drawn or now - self._last >= self.interval_s:
            self._last = now
            self._draw(now)

    def close(self) -> None:
        if self.enabled and self._drawn:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()

    def line(self, now: float) -> str:
        elapsed = max(now - self.start, 1e-9)
        rate = self.done / elapsed
        share = min(1.0, self.done / self.total) if self.total else 1.0
        bar = "#" * int(share * WIDTH)
        left = (self.total - self.done) / rate if rate > 0 and self.total > self.done else 0.0
        return (
            f"[{bar:<{WIDTH}}] {self.done}/{self.total} fixes {share:4.0%}, {rate:,.0f} fixes/s,"
            f" {elapsed:.0f} s, {left:.0f} s left"
        )

    def _draw(self, now: float) -> None:
        self.stream.write("\r" + self.line(now))
        self.stream.flush()
        self._drawn = True


def _is_tty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
