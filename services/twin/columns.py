"""Per-vessel state as columns: one numpy array per quantity, a row per bank slot.

A fleet's per-fix work (validation, inputs, shafts, the estimate) runs as array operations
over the vessels in a batch, so each vessel's state is a row of arrays shared by all, not an
object of its own. ``Columns`` holds such arrays, grows them with the bank and puts rows back
to their defaults when a slot is reused.
"""

import numpy as np


class Columns:
    """``Columns(t=(nan, float), shaft=(0.0, float, 2))``: attribute ``t`` is a (capacity,)
    array starting at nan, ``shaft`` a (capacity, 2) one starting at 0."""

    def __init__(self, capacity: int = 1, **spec) -> None:
        self._spec = {name: (value[0], value[1], tuple(value[2:])) for name, value in spec.items()}
        self.capacity = 0
        for name, (default, dtype, width) in self._spec.items():
            setattr(self, name, np.full((0, *width), default, dtype=dtype))
        self.grow(capacity)

    def grow(self, capacity: int) -> None:
        """At least ``capacity`` rows; new rows hold the defaults."""
        if capacity <= self.capacity:
            return
        for name, (default, dtype, width) in self._spec.items():
            extra = np.full((capacity - self.capacity, *width), default, dtype=dtype)
            setattr(self, name, np.concatenate([getattr(self, name), extra]))
        self.capacity = capacity

    def clear(self, rows) -> None:
        """Rows back to their defaults."""
        for name, (default, _, _) in self._spec.items():
            getattr(self, name)[rows] = default
