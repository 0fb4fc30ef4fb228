"""Many logs through one ``TwinGroup``, each accepted fix judged by the alert rule: the fleet
feeding that ``propwatch analyze`` (one log or many) and the evaluation campaign
(``services/evaluation/runner.py``) share.

Each log is a slot of the group with its own hull. The logs go whole, one after the other,
``CHUNK_FIXES`` fixes a group call (``TwinGroup.feed`` takes a vessel's fixes in row order):
each twin sees only its own fixes, in order, so what it computes does not depend on the
others in the batch.

``run_logs`` feeds them and keeps, per log, the columns of every accepted fix and the
alert transitions its estimates made (``fault_estimate`` then ``judge_estimate``, as the live
aggregator judges; an estimate on which no tracker can change goes unjudged:
``AlertTracker.first_change``). Nothing here reads or writes files.
"""

import itertools
import math
import operator
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from schemas.messages import Alert
from services.alerting.quiet import at_rest
from services.alerting.rule import AlertTracker, default_rules, judge_estimate, rule_input
from services.twin.estimate_message import estimate_columns, fault_estimate
from services.twin.otter_params import OtterParams
from services.twin.thrust import SIDES
from services.twin.twin import CURRENT_NAMES, STATUSES, TwinConfig, TwinGroup

STATUS_NAMES = np.array(STATUSES)
CHUNK_FIXES = 4096  # fixes a group call when logs go whole: the call's fixed cost is nothing beside them
FIX_FIELDS = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")


@dataclass
class LogColumns:
    """One log as columns: the fixes, and for the otter model the command in force from each
    fix on (``rpm``, (n, 2)) and the measured shaft speeds where the log has them
    (``rpm_meas``, (n, 2), NaN where not), which go with the fix's command."""

    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    sog_mps: np.ndarray
    cog_deg: np.ndarray
    rpm: np.ndarray | None = None
    rpm_meas: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def from_fixes(cls, fixes, commands: bool) -> "LogColumns":
        """From records with t_s, lat_deg, lon_deg, sog_mps, cog_deg (and, with ``commands``,
        port/stbd_rpm_cmd, and port/stbd_rpm_meas where they have them)."""
        fixes = list(fixes)
        fix = _floats(_values(fixes, FIX_FIELDS), len(FIX_FIELDS))
        cols = {name: np.ascontiguousarray(fix[:, j]) for j, name in enumerate(FIX_FIELDS)}
        if not commands:
            return cls(**cols)
        rpm = _floats(_values(fixes, ("port_rpm_cmd", "stbd_rpm_cmd")), 2)
        measured = _values(fixes, ("port_rpm_meas", "stbd_rpm_meas"))
        meas = _floats(measured, 2) if any(m != (None, None) for m in measured) else None
        return cls(**cols, rpm=rpm, rpm_meas=meas if meas is not None and np.isfinite(meas).any() else None)


def _values(records: list, names: tuple[str, ...]) -> list[tuple]:
    """Each record's fields ``names`` (two or more), None for a field a record lacks."""
    try:
        return list(map(operator.attrgetter(*names), records))  # one C call a record
    except AttributeError:  # records without the optional fields
        return [tuple(getattr(r, name, None) for name in names) for r in records]


def _floats(values: list[tuple], width: int) -> np.ndarray:
    """(n, width) floats from n tuples, None as NaN: straight from the flattened values, at a
    quarter of np.array's cost on tuples, unless a None (which only np.array turns into NaN)."""
    try:
        flat = np.fromiter(itertools.chain.from_iterable(values), dtype=float, count=len(values) * width)
    except TypeError:
        return np.array(values, dtype=float).reshape(len(values), width)
    return flat.reshape(len(values), width)


@dataclass
class LogRun:
    """One log's run: per accepted fix (``k``, its index in the log, in feed order) the
    estimate's columns, whether it was judged (``judged``; ``side_excited`` already includes
    it), the alert transitions its estimates made, the twin's refusals and its excitation at
    the end."""

    vessel: str
    k: np.ndarray
    t_s: np.ndarray
    status: np.ndarray  # codes into STATUSES
    x: np.ndarray  # the filter's state, then the current (services.twin.twin.CURRENT_NAMES)
    loss: np.ndarray
    loss_std: np.ndarray
    side_excited: np.ndarray
    side_excitation: np.ndarray
    judged: np.ndarray
    transitions: list[Alert] = field(default_factory=list)
    rejected: Counter = field(default_factory=Counter)
    excitation_final: dict = field(default_factory=dict)


def run_logs(
    config: TwinConfig,
    logs: list[LogColumns],
    hulls: list[OtterParams],
    vessels: list[str],
    judged_from_s: list[float] | None = None,
    rules=None,
    progress=None,
) -> list[LogRun]:
    """All logs through one TwinGroup of ``config``'s model and tuning, whole, each log with its
    hull; an estimate before its log's ``judged_from_s`` (absolute time; None: all judged) is
    warming up and excites nothing.
    ``progress(n)`` is told the fixes of each group call."""
    n_logs = len(logs)
    group = TwinGroup(config, capacity=max(1, n_logs))
    slots = np.array([group.add(hull) for hull in hulls], dtype=np.intp)
    model = group.model
    otter = group.otter
    lengths = np.array([len(log) for log in logs], dtype=np.intp)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.intp)
    total = int(lengths.sum())

    def flat(name):
        return np.concatenate([getattr(log, name) for log in logs]) if total else np.zeros(0)

    t_all, lat, lon, sog, cog = (flat(n) for n in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg"))
    rpm = np.concatenate([log.rpm for log in logs]) if otter and total else None
    meas = None
    if otter and any(log.rpm_meas is not None for log in logs):
        meas = np.concatenate(
            [log.rpm_meas if log.rpm_meas is not None else np.full((len(log), 2), np.nan) for log in logs]
        )
    from_s = np.full(n_logs, -math.inf) if judged_from_s is None else np.asarray(judged_from_s, dtype=float)
    n_state = len(model.state_names)
    n_x = n_state + len(CURRENT_NAMES)  # the filter's state, then the current it was judged in
    out = {
        "accepted": np.zeros(total, bool),
        "t_s": np.zeros(total),
        "status": np.zeros(total, np.int64),
        "x": np.zeros((total, n_x)),
        "loss": np.zeros((total, 2)),
        "loss_std": np.zeros((total, 2)),
        "side_excited": np.zeros((total, 2), bool),
        "side_excitation": np.zeros((total, 2)),
        "judged": np.zeros(total, bool),
    }
    rules = rules or default_rules()
    trackers = [[AlertTracker(rule) for rule in rules] for _ in logs]
    transitions: list[list[Alert]] = [[] for _ in logs]
    resting = [AlertTracker(rule) for rule in rules]  # never updated: a tracker at rest
    rest = np.ones(n_logs, bool)  # each log's trackers all at rest (ok or resolved)
    name = model.name
    accepted, t_out, status, x, loss, loss_std, side_excited, side_excitation, judged_out = out.values()
    log_of = np.repeat(np.arange(n_logs), lengths)
    for pos in _chunks(total):
        sel = log_of[pos]
        fed = group.feed(
            slots[sel],
            t_all[pos],
            lat[pos],
            lon[pos],
            sog[pos],
            cog[pos],
            commands=(rpm[pos], np.ones(len(pos), bool), None if meas is None else meas[pos]) if otter else None,
        )
        if progress is not None:
            progress(len(pos))
        acc = fed.accepted
        if len(acc) < len(sel):  # some refused: only the accepted rows go on
            if not len(acc):
                continue
            sel, pos = sel[acc], pos[acc]
        judged = fed.t_s >= from_s[sel]
        excited = fed.side_excited & judged[:, None]
        accepted[pos] = True
        t_out[pos] = fed.t_s
        status[pos] = fed.status
        x[pos, :n_state], x[pos, n_state:] = fed.x, fed.current
        loss[pos] = fed.loss
        loss_std[pos] = fed.loss_std
        side_excited[pos] = excited
        side_excitation[pos] = fed.side_excitation
        judged_out[pos] = judged
        est = estimate_columns(fed.t_s, STATUS_NAMES[fed.status], fed.loss, excited, judged)
        inputs = [rule_input(rule, est) for rule in rules]
        # a log at rest stays so through rows that would not move a tracker at rest
        wake = np.logical_or.reduce([tr.changes(fed.t_s, v, e) for tr, (v, e) in zip(resting, inputs)])
        need = wake | ~rest[sel]
        if not need.any():
            continue
        columns = (fed.t_s, fed.status, fed.loss, fed.loss_std, excited, fed.side_excitation, judged)
        new_run = np.diff(sel, prepend=-1) != 0  # sel is in log order: a run of rows a log
        starts_at = np.flatnonzero(new_run)
        ends_at = np.append(starts_at[1:], len(sel))
        run_of = np.cumsum(new_run) - 1
        for run in np.unique(run_of[need]).tolist():
            a, b = int(starts_at[run]), int(ends_at[run])
            i = int(sel[a])
            for j in _changing_rows(trackers[i], fed.t_s[a:b], [(v[a:b], e[a:b]) for v, e in inputs]):
                t_s, code, *pairs, judged_j = (c[a + j].tolist() for c in columns)
                estimate = fault_estimate(vessels[i], t_s, name, STATUSES[code], *pairs, judged=judged_j)
                transitions[i] += judge_estimate(trackers[i], estimate)
            rest[i] = at_rest(trackers[i])
    level = group.side_excitation(group.bank.excitation[slots]) if n_logs else np.zeros((0, 2))
    runs = []
    for i, (start, n) in enumerate(zip(starts.tolist(), lengths.tolist())):
        span = slice(start, start + n)
        k = np.flatnonzero(out["accepted"][span])  # in log order, which is feed order
        runs.append(
            LogRun(
                vessel=vessels[i],
                k=k,
                **{c: out[c][span][k] for c in ("t_s", "status", "x", "loss", "loss_std", "side_excited")},
                side_excitation=out["side_excitation"][span][k],
                judged=out["judged"][span][k],
                transitions=transitions[i],
                rejected=group.rejections[slots[i]],
                excitation_final=dict(zip(SIDES, level[i].tolist())),
            )
        )
    return runs


def _chunks(total: int, size: int = CHUNK_FIXES):
    """The flat positions of each group call when logs go whole: CHUNK_FIXES rows at a time."""
    for a in range(0, total, size):
        yield np.arange(a, min(a + size, total))


def _changing_rows(trackers, t_s: np.ndarray, inputs: list, window: int = 64):
    """The rows of a log's run (in order) on which one of its trackers may change, each found
    from the trackers' state after the caller has judged the one before
    (``AlertTracker.first_change``; ``inputs``: per tracker its (value, excited) columns);
    the others cannot move them and go unjudged. Searched in windows that grow while nothing
    changes, so a run costs a few searches plus one a judged row."""
    j, n, w = 0, len(t_s), window
    while j < n:
        end = min(n, j + w)
        k = j + min(tr.first_change(t_s[j:end], v[j:end], e[j:end]) for tr, (v, e) in zip(trackers, inputs))
        if k < end:
            yield k
            j, w = k + 1, window
        else:
            j, w = end, 4 * w


def estimate_of(run: LogRun, j: int, model: str, **context):
    """Accepted fix j of a run as the FaultEstimate that was judged (``context``: the state...)."""
    return fault_estimate(
        run.vessel,
        float(run.t_s[j]),
        model,
        STATUSES[run.status[j]],
        run.loss[j].tolist(),
        run.loss_std[j].tolist(),
        run.side_excited[j].tolist(),
        run.side_excitation[j].tolist(),
        judged=bool(run.judged[j]),
        **context,
    )
