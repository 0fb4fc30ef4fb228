"""Many vessels' twins stepped together (DESIGN 3.4, "Batch it").

Twins that share a model and tuning share one ``TwinGroup``; a batch of fixes (or commands)
runs as arrays over each group's vessels at once. A vessel appears at most once per group
call, so two fixes of the same vessel in one batch run in order, one round after the other.
"""

import functools

import numpy as np

from services.twin.models import MODELS
from services.twin.twin import FedFixes, Twin, TwinConfig, TwinGroup, group_key


class Fleet:
    def __init__(self) -> None:
        self.twins: dict[str, Twin] = {}
        self._groups: dict[TwinConfig, TwinGroup] = {}

    def add(self, vessel: str, config: TwinConfig, theta0=None) -> Twin:
        """Start a vessel's twin (``theta0`` warm-starts it); replaces any twin it had."""
        self.remove(vessel)
        key = group_key(config)
        if key not in self._groups:
            self._groups[key] = TwinGroup(config)
        twin = Twin(config, theta0, group=self._groups[key])
        self.twins[vessel] = twin
        return twin

    def remove(self, vessel: str) -> None:
        twin = self.twins.pop(vessel, None)
        if twin is not None:
            twin.release()

    def feed(self, vessels: list[str], t_s, lat_deg, lon_deg, sog_mps, cog_deg) -> list[tuple[np.ndarray, FedFixes]]:
        """Fixes of vessels already added, as columns (one row per fix, in time order per
        vessel); returns (rows of the batch, what the group made of them) per group call."""
        columns = [np.asarray(c, dtype=float) for c in (t_s, lat_deg, lon_deg, sog_mps, cog_deg)]
        return [(rows, group.feed(slots, *(c[rows] for c in columns))) for rows, group, slots in self._calls(vessels)]

    def command(
        self, vessels: list[str], t_s, port_rpm_cmd, stbd_rpm_cmd, port_rpm_meas=None, stbd_rpm_meas=None
    ) -> list:
        """Propulsion commands as columns (measured shaft speeds: NaN or None where not known);
        returns None per accepted row, else the counted reason."""
        t, rpm = np.asarray(t_s, dtype=float), _pairs(port_rpm_cmd, stbd_rpm_cmd)
        meas = None if port_rpm_meas is None else _pairs(port_rpm_meas, stbd_rpm_meas)
        reasons = [None] * len(vessels)
        for rows, group, slots in self._calls(vessels):
            for i, reason in zip(
                rows.tolist(), group.command(slots, t[rows], rpm[rows], None if meas is None else meas[rows])
            ):
                reasons[i] = reason
        return reasons

    def _calls(self, vessels: list[str]):
        """(rows, group, slots) per group call: each vessel once per call, its rows in order."""
        twins = [self.twins[v] for v in vessels]
        groups = {twin.group for twin in twins}
        if len(groups) == 1 and len(set(twins)) == len(twins):  # the usual batch: one call
            yield np.arange(len(twins)), groups.pop(), np.array([twin.slot for twin in twins], dtype=np.intp)
            return
        seen, rounds = {}, []
        for i, twin in enumerate(twins):
            r = seen[twin] = seen.get(twin, -1) + 1
            if r == len(rounds):
                rounds.append({})
            rounds[r].setdefault(twin.group, []).append(i)
        for by_group in rounds:
            for group, rows in by_group.items():
                yield np.array(rows, dtype=np.intp), group, np.array([twins[i].slot for i in rows], dtype=np.intp)


def _pairs(port, stbd) -> np.ndarray:
    """(k, 2) floats from two columns, None as NaN."""
    return np.array([port, stbd], dtype=float).T


@functools.cache
def warm_up() -> None:
    """Run a few fixes through a twin of each model, so that every compiled loop is loaded
    (compiled, the first time on a machine: seconds) before a service takes live traffic.
    Once a process."""
    fleet, vessels = Fleet(), list(MODELS)
    for model in vessels:
        fleet.add(model, TwinConfig(model=model))
    for k in range(4):
        fleet.command(["otter"], [0.2 * k], [600.0], [600.0], [600.0], [None])
        fleet.feed(vessels, [0.2 * k + 0.1] * 2, [63.0] * 2, [10.0] * 2, [1.5] * 2, [45.0] * 2)
