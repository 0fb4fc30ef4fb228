"""The estimator's logic, free of Zenoh: messages in, messages out.

``ingest_*`` take one raw sample (key, payload, encoding, arrival wall time), decode and check
it at the edge and queue what is accepted; every refusal is counted by reason in that vessel's
health. ``step`` runs every queued fix through one batched ``Fleet`` and returns the
FaultEstimate and VesselHealth messages that are due (one per vessel per ``publish_period_s``
of vessel time). Only vessels this worker owns (rendezvous over the live workers) are kept.

No vessel can starve the others. Each vessel's fixes and commands are admitted at most
``limits.fix_rate_hz`` / ``command_rate_hz`` a vessel second (services/estimator/budget.py:
the rest are refused, ``rate_limited``), at most ``limits.backlog`` of them wait (``backlog_full``),
and a step runs at most ``limits.rounds`` rounds: round n holds every vessel's n-th fix, so every
vessel's next fix is stepped in each step, and a vessel's backlog (a flood, or what its cache
gave back after a cut) is worked off a few fixes a step behind the others'.

With ``learn_s`` > 0, a vessel that sends commands and has no hull file is learned online
(DESIGN 3.3b): its first ``learn_s`` vessel seconds are declared healthy and collected, nothing
is judged meanwhile (hull "learning", nothing excited), then the hull is fitted on them and
frozen (hull "learned") and the vessel's twin restarts on it.
"""

import collections
import logging
import math
import operator
from dataclasses import dataclass, field

import numpy as np

from schemas.codec import DecodeError, decode, decode_finite
from schemas.keys import BadKey, parse_vessel_key
from schemas.messages import (
    FaultEstimate,
    GnssFix,
    GnssQuality,
    LinkHealth,
    PropulsionCommand,
    VesselHealth,
    WorkerStats,
)
from services.burstlog import BurstLog
from services.estimator.budget import Budget, admit, capacity, full_budget
from services.estimator.hulls import HullStore
from services.estimator.limits import VesselLimits
from services.estimator.rendezvous import owner
from services.twin.calibration import calibrate
from services.twin.current import CurrentConfig
from services.twin.estimate_message import fault_estimate
from services.twin.fleet import Fleet, warm_up
from services.twin.twin import STATUSES, FedFixes, TwinConfig

RATE_WINDOW_S = 10.0
MAX_AHEAD_OF_WALL_S = 86400.0  # replays run ahead of the wall clock, but not by a day
EVICT_AFTER_S = 3600.0  # wall seconds without an accepted fix before a vessel is forgotten
ROUTES_MAX = 100_000  # keys whose owner is remembered (forgotten all at once beyond that)
SWEEP_S = 1.0  # wall seconds between looks at every vessel (eviction, health for rejections alone)

log = logging.getLogger("propwatch.estimator")


@dataclass(slots=True)
class VesselState:
    model: str = "kinematic"
    hull: str = "book"
    rejected: collections.Counter = field(default_factory=collections.Counter)
    fixes: int = 0
    last_seq: int | None = None
    lost_by_seq: int = 0
    last_fix_wall_s: float | None = None
    window_start_s: float | None = None  # the fix rate: fixes counted over windows of RATE_WINDOW_S
    window_fixes: int = 0
    rate_hz: float | None = None  # over the last window that closed
    last_fix: GnssFix | None = None  # the latest accepted (its receiver quality goes into health)
    next_publish_s: float = -math.inf
    next_health_s: float = -math.inf
    t_s: float | None = None  # the latest estimate's time and status
    status: str = "warming_up"
    last_command: tuple[float, float, float] | None = None  # (t_s, port rpm, stbd rpm)
    learning: list = field(default_factory=list)  # fixes collected to learn the hull from
    dirty: bool = False  # something to report (a rejection, say) since the last health
    last_health_wall_s: float = -math.inf
    resets_before: int = 0  # filter resets of twins this vessel had before its current one
    clock_restarts_before: int = 0  # and clock restarts
    budgets: tuple[Budget, Budget] | None = None  # (commands, fixes), as ranked in the queue


_by_time_commands_first = operator.itemgetter(0, 1)


def _count_fix(state: VesselState, t_s: float) -> None:
    """The fix rate without a per-fix record: fixes in [start, t) over t - start, once t is a
    window past the start (a clock that moved back starts over)."""
    start = state.window_start_s
    if start is None or t_s < start:
        state.window_start_s, state.window_fixes, state.rate_hz = t_s, 0, None
    elif t_s - start >= RATE_WINDOW_S:
        state.rate_hz = state.window_fixes / (t_s - start)
        state.window_start_s, state.window_fixes = t_s, 0
    state.window_fixes += 1


def _count_seq(state: VesselState, seq: int) -> int:
    """Link health from the seq of fixes the twin took (a refused one says nothing of the link).
    The twin takes a vessel's fixes in time order, so a seq below the last one is a sender that
    started counting again (an agent restarted): the count goes on from it. Returns the fixes
    this one says were lost."""
    lost = seq - state.last_seq - 1 if state.last_seq is not None and seq > state.last_seq + 1 else 0
    state.lost_by_seq += lost
    state.last_seq = seq
    return lost


def _latency_s(state: VesselState) -> float | None:
    """Arrival of the latest accepted fix after its receiver time: meaningful only when the
    vessel's clock and ours agree."""
    if state.last_fix is None:
        return None
    latency = state.last_fix_wall_s - state.last_fix.t_s
    return latency if -5.0 < latency < 3600.0 else None


class EstimatorCore:
    def __init__(
        self,
        worker: str,
        hulls: HullStore | None = None,
        publish_period_s: float = 1.0,
        learn_s: float = 0.0,
        evict_after_s: float = EVICT_AFTER_S,
        health_period_s: float | None = None,
        limits: VesselLimits = VesselLimits(),
        current: CurrentConfig = CurrentConfig(),
    ) -> None:
        """Estimates every ``publish_period_s`` of vessel time (0: one per fix); health every
        ``health_period_s`` (by default the same, but at most once a vessel second); each twin
        judges its vessel in the water's frame when ``current`` is enabled."""
        warm_up()  # the compiled loops loaded before any service can take traffic (once a process)
        self.current = current
        self.worker = worker
        self.limits = limits
        self._rates = (limits.command_rate_hz, limits.fix_rate_hz)
        self.health_period_s = max(publish_period_s, 1.0) if health_period_s is None else health_period_s
        self.evict_after_s = evict_after_s
        self.learn_s = learn_s
        self.hulls = hulls or HullStore(None)
        self.publish_period_s = publish_period_s
        self.workers: set[str] = {worker}
        self.fleet = Fleet()
        self.vessels: dict[str, VesselState] = {}
        self.bad_keys = collections.Counter()  # samples whose key names no valid vessel
        self._burst = BurstLog(log)  # every refusal is counted; each kind is logged once per burst
        self.last_published: dict[str, FaultEstimate] = {}  # any worker's, for warm starts
        self._queue: list[tuple] = []  # (t_s, 0 for a command | 1 for a fix, vessel, message, arrival wall s)
        self._waiting = collections.Counter()  # vessel -> its messages in the queue
        self.processed_fixes = 0
        # the worker's own totals, never lowered (a vessel's counts in its health go with it when
        # it is handed over or forgotten): what was refused, by topic and reason, and fixes lost
        # by seq; the metrics read them (services/metrics.py)
        self.refused: dict[str, collections.Counter] = {
            "gnss": collections.Counter(),
            "propulsion": collections.Counter(),
        }
        self.lost_fixes = 0
        self.arrivals: list[float] = []  # arrival wall s of the fix of each estimate the last step returned
        self._routes: dict[str, str | None] = {}  # key -> its vessel if we own it, else None
        self._swept_wall_s = -math.inf

    # --- membership -------------------------------------------------------------------
    def owns(self, vessel: str) -> bool:
        return owner(vessel, self.workers) == self.worker  # a hash per worker: _vessel remembers it per key

    def set_workers(self, workers) -> list[str]:
        """New live membership; returns the vessels handed over (their twins are dropped)."""
        self.workers = set(workers) | {self.worker}
        self._routes.clear()
        gone = [v for v in self.vessels if not self.owns(v)]
        for vessel in gone:
            self._forget(vessel)
        return gone

    # --- edge -------------------------------------------------------------------------
    def _route(self, key: str, topic: str) -> str | None:
        """The vessel a key names if it is ours and on ``topic``, else None (remembered per key)."""
        try:
            vessel, got = parse_vessel_key(key)
        except BadKey as bad:  # never remembered: every one is counted
            self.bad_keys[bad.reason] += 1
            self.refused[topic][bad.reason] += 1
            self._burst.warning(bad.reason, f"refused a sample on {key}: {bad}")
            return None
        if got != topic or not self.owns(vessel):
            vessel = None
        if len(self._routes) >= ROUTES_MAX:
            self._routes.clear()
        self._routes[key] = vessel
        return vessel

    def _refuse(self, vessel: str, topic: str, reason: str, detail: str) -> None:
        """Count a refusal in the vessel's health (reported at the next health) and the worker's
        totals, and log it once per burst."""
        self.refused[topic][reason] += 1
        state = self.vessels[vessel]
        state.rejected[reason] += 1
        state.dirty = True
        self._burst.warning(f"{vessel}/{reason}", f"vessel {vessel}: refused {detail}")

    def ingest_fault(self, key: str, payload: bytes, encoding: str) -> None:
        """Another worker's published estimate: the warm start if we take its vessel over (our own
        vessels' are not kept: their twins are here)."""
        try:
            vessel, _ = parse_vessel_key(key)
            if vessel in self.vessels:
                return
            self.last_published[vessel] = decode(payload, encoding, FaultEstimate)
        except (BadKey, DecodeError):
            pass  # not ours to judge: the aggregator counts what it cannot read

    def ingest_commands(self, samples, wall_s: float) -> None:
        """Samples (key, payload, encoding) from fleet/*/propulsion that arrived at wall_s."""
        self._ingest(samples, wall_s, "propulsion", PropulsionCommand, 0)

    def ingest_fixes(self, samples, wall_s: float) -> None:
        """Samples (key, payload, encoding) from fleet/*/gnss that arrived at wall_s."""
        self._ingest(samples, wall_s, "gnss", GnssFix, 1)

    def _ingest(self, samples, wall_s: float, topic: str, kind: type, rank: int) -> None:
        """Queue what decodes, is finite, is ours and within the vessel's limits; count the rest
        (a loop, not a call per sample: at fleet rates the calls would cost as much as the
        decoding)."""
        routes, vessels, queue, waiting = self._routes, self.vessels, self._queue, self._waiting
        horizon = wall_s + MAX_AHEAD_OF_WALL_S  # a day past our clock is a broken receiver, not a vessel
        rate, backlog = self._rates[rank], self.limits.backlog
        cap = capacity(rate, self.limits.burst_s)
        for key, payload, encoding in samples:
            vessel = routes[key] if key in routes else self._route(key, topic)
            if vessel is None:
                continue
            state = vessels.get(vessel)
            if state is None:
                state = vessels[vessel] = self._new_state(vessel)
            if waiting[vessel] >= backlog:  # refused unread: a flood costs no decoding past this
                self._refuse(vessel, topic, "backlog_full", f"{kind.__name__}: {backlog} messages already wait")
                continue
            try:
                message = decode_finite(payload, encoding, kind)
            except DecodeError as error:
                self._refuse(vessel, topic, error.reason, f"{kind.__name__}: {error}")
                continue
            if message.t_s > horizon:
                self._refuse(vessel, topic, "future_timestamp", f"t_s {message.t_s}, a day past our clock")
            elif not admit(state.budgets[rank], message.t_s, rate, cap):
                self._refuse(vessel, topic, "rate_limited", f"{kind.__name__} beyond {rate:g} a vessel second")
            else:
                waiting[vessel] += 1
                queue.append((message.t_s, rank, vessel, message, wall_s))

    def _forget(self, vessel: str) -> None:
        """Drop everything about a vessel (handed over, or silent for long)."""
        self._retire_twin(vessel)
        del self.vessels[vessel]

    def _retire_twin(self, vessel: str) -> None:
        """Drop a vessel's twin, keeping its counts in the vessel's health."""
        twin = self.fleet.twins.get(vessel)
        if twin is not None:
            state = self.vessels[vessel]
            state.rejected.update(twin.rejections)
            state.resets_before += twin.resets
            state.clock_restarts_before += twin.clock_restarts
            self.fleet.remove(vessel)

    def _new_state(self, vessel: str) -> VesselState:
        """A vessel new to this worker. One taken over from another keeps the model its last
        estimate came from: a vessel that sends commands is not judged GNSS-only (from no loss)
        while its first fix here happens to come before its first command."""
        last = self.last_published.get(vessel)
        rates, burst_s = self._rates, self.limits.burst_s
        return VesselState(
            budgets=(full_budget(rates[0], burst_s), full_budget(rates[1], burst_s)),
            model=last.model if last is not None else "kinematic",
        )

    def _ensure_twins(self, vessels: list[str]) -> None:
        twins = self.fleet.twins
        for vessel in vessels:
            if vessel not in twins:
                self._new_twin(vessel)

    def _new_twin(self, vessel: str):
        """A new twin for the vessel, on its model and hull."""
        state = self.vessels[vessel]
        hull, state.hull = self.hulls.lookup(vessel) if state.model == "otter" else (TwinConfig().hull, "book")
        if state.hull == "book" and state.model == "otter" and self.learn_s > 0.0:
            state.hull, state.learning = "learning", []
        last = self.last_published.get(vessel)
        theta0 = None
        if last is not None and last.model == state.model:  # used: from now on our twin knows better
            theta0 = (last.port_loss, last.stbd_loss) if state.model == "otter" else (last.theta_a, last.theta_r)
            del self.last_published[vessel]
        return self.fleet.add(vessel, TwinConfig(model=state.model, hull=hull, current=self.current), theta0=theta0)

    # --- work -------------------------------------------------------------------------
    @property
    def waiting(self) -> int:
        """Messages accepted and not stepped yet (beyond a step's rounds, they wait for the next)."""
        return len(self._queue)

    def step(self, wall_s: float) -> list[tuple[str, object]]:
        """Run the queued fixes; returns [(vessel, FaultEstimate | VesselHealth)] now due: an
        estimate per publish period and a health per health period of vessel time, and health
        alone (at most once a health period of wall time) for a vessel with only rejections to
        report."""
        queue = self._queue
        out, health_due = [], set()
        self.arrivals = []
        # Per vessel, commands and fixes in vessel-time order (a command applies from its t_s):
        # round n holds each vessel's n-th fix and the commands before it, and runs as arrays
        # over the vessels, its commands first (at one time, a command before a fix). What is
        # beyond the last round waits for the next step, in order.
        queue.sort(key=_by_time_commands_first)
        rounds, fixes_before, vessels, later, cap = [], {}, self.vessels, [], self.limits.rounds
        for entry in queue:
            _, is_fix, vessel, message, wall = entry
            if vessel not in vessels:
                continue  # handed over meanwhile
            n = fixes_before.get(vessel, 0)
            if n >= cap:
                later.append(entry)
                continue
            if n == len(rounds):
                rounds.append(([], []))
            if is_fix:
                rounds[n][1].append((vessel, message, wall))
                fixes_before[vessel] = n + 1
            else:
                rounds[n][0].append((vessel, message))
        self._queue, self._waiting = later, collections.Counter(entry[2] for entry in later)
        for commands, fixes in rounds:
            self._apply_commands(commands)
            self._step_fixes(fixes, out, health_due)
        swept = set()
        if wall_s - self._swept_wall_s >= SWEEP_S:  # every vessel, not every step: at fleet
            self._swept_wall_s = wall_s  # rates a step holds a few ms of fixes
            for vessel, state in list(self.vessels.items()):
                if state.last_fix_wall_s is not None and wall_s - state.last_fix_wall_s > self.evict_after_s:
                    self._forget(vessel)  # silent for long: its memory goes, a return starts over
                elif state.dirty and wall_s - state.last_health_wall_s >= self.health_period_s:
                    swept.add(vessel)
        for vessel in health_due | swept:
            if vessel in self.vessels:
                state = self.vessels[vessel]
                out.append((vessel, self.health_message(vessel, wall_s)))
                state.dirty, state.last_health_wall_s = False, wall_s
        return out

    def _apply_commands(self, commands: list[tuple[str, PropulsionCommand]]) -> None:
        if not commands:
            return
        for vessel, _ in commands:
            state = self.vessels[vessel]
            if state.model != "otter":  # commands arrive: the command-aware twin takes over
                state.model = "otter"
                self._retire_twin(vessel)
        self._ensure_twins([v for v, _ in commands])
        vessels, cmds = [v for v, _ in commands], [c for _, c in commands]
        measured = any(c.port_rpm_meas is not None or c.stbd_rpm_meas is not None for c in cmds)
        reasons = self.fleet.command(
            vessels,
            [c.t_s for c in cmds],
            [c.port_rpm_cmd for c in cmds],
            [c.stbd_rpm_cmd for c in cmds],
            *(([c.port_rpm_meas for c in cmds], [c.stbd_rpm_meas for c in cmds]) if measured else ()),
        )
        for vessel, cmd, reason in zip(vessels, cmds, reasons):
            if reason is None:
                self.vessels[vessel].last_command = (cmd.t_s, cmd.port_rpm_cmd, cmd.stbd_rpm_cmd)
            else:  # counted in the twin's rejections
                self.refused["propulsion"][reason] += 1
                self.vessels[vessel].dirty = True
                self._burst.warning(f"{vessel}/{reason}", f"vessel {vessel}: refused a command: {reason}")

    def _step_fixes(self, batch: list[tuple[str, GnssFix, float]], out, health_due) -> None:
        """One round's fixes (each vessel once) through the fleet, then each vessel's books."""
        if not batch:
            return
        vessels, fixes = [v for v, _, _ in batch], [f for _, f, _ in batch]
        self._ensure_twins(vessels)
        columns = ([getattr(f, name) for f in fixes] for name in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg"))
        learners = []
        for rows, fed in self.fleet.feed(vessels, *columns):
            rows = rows.tolist()
            for i, reason in enumerate(fed.reason):
                if reason is not None:  # counted in the twin's rejections
                    self.refused["gnss"][reason] += 1
                    vessel = vessels[rows[i]]
                    self.vessels[vessel].dirty = True
                    self._burst.warning(f"{vessel}/{reason}", f"vessel {vessel}: refused a fix: {fed.rejection(i)}")
            due = []
            for j, (i, t_s, status) in enumerate(zip(fed.accepted.tolist(), fed.t_s.tolist(), fed.status.tolist())):
                vessel, fix, wall = batch[rows[i]]
                state = self.vessels[vessel]
                state.dirty, state.last_fix, state.last_fix_wall_s = True, fix, wall
                state.fixes += 1
                if fix.seq is not None:
                    self.lost_fixes += _count_seq(state, fix.seq)
                state.t_s, state.status = t_s, STATUSES[status]
                _count_fix(state, t_s)
                if t_s >= state.next_publish_s:  # every period of vessel time, even in a burst
                    state.next_publish_s = t_s + self.publish_period_s
                    due.append((j, vessel))
                    self.arrivals.append(wall)
                if t_s >= state.next_health_s:
                    state.next_health_s = t_s + self.health_period_s
                    health_due.add(vessel)  # its health goes out after this step
                if state.hull == "learning":
                    learners.append((vessel, state, fix))
            self.processed_fixes += len(fed.accepted)
            out += self.fault_messages(fed, due)
        for learner in learners:  # after publishing: those estimates are still the book hull's
            self._learn(*learner)

    def _learn(self, vessel: str, state: VesselState, fix: GnssFix) -> None:
        """Collect a healthy fix; once learn_s are in, fit the hull and restart on it."""
        if state.last_command is not None:
            state.learning.append(
                (fix.t_s, fix.lat_deg, fix.lon_deg, fix.sog_mps, fix.cog_deg, *state.last_command[1:])
            )
        if not state.learning or fix.t_s - state.learning[0][0] < self.learn_s:
            return
        try:
            hull = calibrate(state.learning).params
        except ValueError as error:  # too little usable data: try again on the next stretch
            log.warning("vessel %s: hull not learned (%s); collecting again", vessel, error)
            state.learning = []
            return
        state.hull, state.learning = "learned", []
        self._retire_twin(vessel)
        twin = self.fleet.add(vessel, TwinConfig(model="otter", hull=hull, current=self.current))
        t, port, stbd = state.last_command
        twin.command(t, port, stbd)
        log.info("vessel %s: hull learned from %.0f s and frozen", vessel, self.learn_s)

    def fault_messages(self, fed: FedFixes, due: list[tuple[int, str]]) -> list[tuple[str, FaultEstimate]]:
        """(vessel, FaultEstimate) for accepted fixes j of ``fed``, given as [(j, vessel)]."""
        if not due:
            return []
        rows = np.array([j for j, _ in due], dtype=np.intp)  # indexing by a list converts it each time
        t_s, status, states = fed.t_s[rows].tolist(), fed.status[rows].tolist(), fed.states(rows)
        loss, loss_std, excited, level = (
            a[rows].tolist() for a in (fed.loss, fed.loss_std, fed.side_excited, fed.side_excitation)
        )
        theta = fed.theta[rows].tolist()
        model, kinematic = fed.model, fed.model.name == "kinematic"
        out = []
        for k, (_, vessel) in enumerate(due):
            state = self.vessels[vessel]
            out.append(
                (
                    vessel,
                    fault_estimate(
                        vessel,
                        t_s[k],
                        model.name,
                        STATUSES[status[k]],
                        loss[k],
                        loss_std[k],
                        excited[k],
                        level[k],
                        judged=state.hull != "learning",  # nothing is judged before the hull is learned
                        theta_a=theta[k][0] if kinematic else None,
                        theta_r=theta[k][1] if kinematic else None,
                        state=states[k],
                        hull=state.hull,
                        worker=self.worker,
                        fixes=state.fixes,
                        seq=state.last_seq,
                    ),
                )
            )
        return out

    def health_message(self, vessel: str, wall_s: float | None) -> VesselHealth:
        state = self.vessels[vessel]
        twin = self.fleet.twins.get(vessel)
        rejected = dict(state.rejected)
        for reason, count in twin.rejections.items() if twin is not None else ():
            rejected[reason] = rejected.get(reason, 0) + count
        rate = state.rate_hz
        if rate is None:  # no window closed yet: the fixes so far
            span = state.t_s - state.window_start_s if state.t_s is not None else 0.0
            rate = (state.window_fixes - 1) / span if span > 0.0 else 0.0
        age = None if state.last_fix_wall_s is None or wall_s is None else max(0.0, wall_s - state.last_fix_wall_s)
        return VesselHealth(
            t_s=state.t_s if state.t_s is not None else 0.0,
            vessel=vessel,
            link=LinkHealth(
                last_fix_age_s=age,
                fix_rate_hz=rate,
                fixes=state.fixes,
                lost_by_seq=state.lost_by_seq,
                latency_s=_latency_s(state),
            ),
            gnss=GnssQuality()
            if (fix := state.last_fix) is None
            else GnssQuality(fix=fix.fix, hdop=fix.hdop, sats=fix.sats),
            estimator_status=state.status,  # type: ignore[arg-type]
            model=state.model,  # type: ignore[arg-type]
            hull=state.hull,  # type: ignore[arg-type]
            resets=state.resets_before + (twin.resets if twin is not None else 0),
            rejected=rejected,
            clock_restarts=state.clock_restarts_before + (twin.clock_restarts if twin is not None else 0),
            worker=self.worker,
        )

    def stats(self, wall_s: float, cpu_s: float, rss_mb: float) -> WorkerStats:
        """The worker's own counters (its process figures come from the shell)."""
        refused = sum(sum(s.rejected.values()) for s in self.vessels.values())
        refused += sum(sum(t.rejections.values()) for t in self.fleet.twins.values())
        return WorkerStats(
            wall_time_s=wall_s,
            worker=self.worker,
            workers=sorted(self.workers),
            vessels=len(self.vessels),
            fixes_processed=self.processed_fixes,
            fixes_refused=refused,
            lost_by_seq=sum(s.lost_by_seq for s in self.vessels.values()),
            cpu_s=cpu_s,
            rss_mb=rss_mb,
        )
