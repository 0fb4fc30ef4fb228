"""What one vessel may cost an estimator worker, and how often the worker steps: apart from
services.estimator, so that the settings (and the CLI's help texts built from them) read the
defaults without importing the twin or Zenoh."""

from typing import Annotated

import msgspec

Positive = Annotated[float, msgspec.Meta(gt=0)]
# wall seconds a step's samples gather while they flow (at 10 000 fixes/s: 50 fixes and their
# commands); a step costs ~1-2 ms however few fixes it holds (docs/benchmarks.md)
STEP_PERIOD_S = 0.005


class VesselLimits(msgspec.Struct, frozen=True, kw_only=True):
    """What one vessel may cost a worker (issue 13). Rates are per vessel second, a few times
    a receiver's: 5 Hz fixes are the Otter's, 10-20 Hz receivers want a higher fix rate."""

    fix_rate_hz: Positive = 25.0
    command_rate_hz: Positive = 50.0
    burst_s: Positive = 2.0  # vessel seconds of messages admitted at once
    backlog: Annotated[int, msgspec.Meta(ge=1)] = (
        10_000  # messages a vessel may have waiting (a cache gives back 3 000 a key)
    )
    rounds: Annotated[int, msgspec.Meta(ge=1)] = 16  # fixes a vessel a step at most
