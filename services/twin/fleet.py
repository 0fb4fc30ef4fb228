"""Many vessels' twins stepped together (DESIGN 3.4, "Batch it").

Twins that share a model and tuning share one ``AekfBank``; a batch of fixes is prepared vessel
by vessel (validation, geodesy, inputs are per-vessel and cheap) and then every bank steps all
its vessels in one call. A vessel appears at most once per bank step, so two fixes of the same
vessel in one batch are stepped in order, one round after the other.
"""

import numpy as np

from services.twin.aekf import AekfBank
from services.twin.models import MODELS
from services.twin.twin import Estimate, FixRejected, Twin, TwinConfig


class Fleet:
    def __init__(self) -> None:
        self.twins: dict[str, Twin] = {}
        self._banks: dict[tuple, AekfBank] = {}

    def add(self, vessel: str, config: TwinConfig, theta0=None) -> Twin:
        """Start a vessel's twin (``theta0`` warm-starts it); replaces any twin it had."""
        self.remove(vessel)
        key = (config.model, config.tuning)
        if key not in self._banks:
            self._banks[key] = AekfBank(MODELS[config.model](), config.tuning, capacity=64)
        twin = Twin(config, bank=self._banks[key], theta0=theta0)
        self.twins[vessel] = twin
        return twin

    def remove(self, vessel: str) -> None:
        twin = self.twins.pop(vessel, None)
        if twin is not None:
            twin.release()

    def feed(self, fixes: list[tuple[str, dict]]) -> list[tuple[str, Estimate | FixRejected]]:
        """Fixes as (vessel, Twin.feed keyword arguments), for vessels already added; returns
        (vessel, estimate or the rejection) in the same order."""
        results: list = [None] * len(fixes)
        remaining = list(range(len(fixes)))
        while remaining:
            seen, this_round, later = set(), [], []
            for i in remaining:
                (later if fixes[i][0] in seen else this_round).append(i)
                seen.add(fixes[i][0])
            self._round(fixes, this_round, results)
            remaining = later
        return results

    def _round(self, fixes, indices, results) -> None:
        steps: dict[int, list] = {}  # id(bank) -> [(i, pending)]
        for i in indices:
            vessel, kwargs = fixes[i]
            twin = self.twins[vessel]
            try:
                pending = twin.prepare(**kwargs)
            except FixRejected as rejected:
                results[i] = (vessel, rejected)
                continue
            except Exception as error:  # a bug of ours costs this one fix, never the batch
                twin.rejections["internal_error"] += 1
                results[i] = (vessel, FixRejected("internal_error", repr(error)))
                continue
            if pending.needs_step:
                steps.setdefault(id(twin.bank), []).append((i, pending))
            else:
                results[i] = (vessel, twin.finish(pending))
        for group in steps.values():
            bank = group[0][1].twin.bank
            slots = [p.twin.slot for _, p in group]
            result = bank.step(
                np.array(slots),
                np.stack([p.y for _, p in group]),
                np.stack([p.u for _, p in group]),
                np.array([p.dt_s for _, p in group]),
            )
            for row, (i, pending) in enumerate(group):
                est = pending.twin.finish(pending, result.excited[row], bool(result.frozen[row]), bool(result.reset[row]))
                results[i] = (fixes[i][0], est)
