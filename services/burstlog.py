"""Logging a repeated problem once per burst (DESIGN 7), not once per message."""

import collections
import logging
import time


class BurstLog:
    """Logs a repeated problem once per burst (then how many followed), not once per message."""

    def __init__(self, logger: logging.Logger, quiet_s: float = 10.0) -> None:
        self.logger, self.quiet_s = logger, quiet_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, message: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e18) >= self.quiet_s:
            extra = self._suppressed.pop(key, 0)
            self.logger.warning(message + (f" (and {extra} more since the last report)" if extra else ""))
            self._last[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1


class Refusals:
    """Every refusal counted by reason, each reason logged once per burst: call it with
    (reason, detail), e.g. a schemas.codec.DecodeError's."""

    def __init__(self, logger: logging.Logger, what: str = "refused") -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self.what, self._burst = what, BurstLog(logger)

    def __call__(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        self._burst.warning(reason, f"{self.what} {detail}")
