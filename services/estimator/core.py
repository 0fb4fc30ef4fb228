"""The estimator's logic, free of Zenoh: messages in, messages out.

``ingest_*`` take one raw sample (key, payload, encoding, arrival wall time), decode and check
it at the edge and queue what is accepted; every refusal is counted by reason in that vessel's
health. ``step`` runs every queued fix through one batched ``Fleet`` and returns the
FaultEstimate and VesselHealth messages that are due (one per vessel per ``publish_period_s``
of vessel time). Only vessels this worker owns (rendezvous over the live workers) are kept.

With ``learn_s`` > 0, a vessel that sends commands and has no hull file is learned online
(DESIGN 3.3b): its first ``learn_s`` vessel seconds are declared healthy and collected, nothing
is judged meanwhile (hull "learning", nothing excited), then the hull is fitted on them and
frozen (hull "learned") and the vessel's twin restarts on it.
"""

import collections
import logging
import math
from dataclasses import dataclass, field

from schemas.codec import DecodeError, decode, finite_fields
from schemas.keys import BadKey, parse_vessel_key
from schemas.messages import FaultEstimate, GnssFix, GnssQuality, LinkHealth, PropulsionCommand, VesselHealth, WorkerStats
from services.estimator.hulls import HullStore
from services.estimator.rendezvous import owner
from services.burstlog import BurstLog
from services.twin.calibration import calibrate
from services.twin.fleet import Fleet
from services.twin.isolation import split_losses
from services.twin.twin import FixRejected, TwinConfig

RATE_WINDOW_S = 10.0
MAX_AHEAD_OF_WALL_S = 86400.0  # replays run ahead of the wall clock, but not by a day
EVICT_AFTER_S = 3600.0  # wall seconds without an accepted fix before a vessel is forgotten
ROUTES_MAX = 100_000  # keys whose owner is remembered (forgotten all at once beyond that)

log = logging.getLogger("propwatch.estimator")


@dataclass
class VesselState:
    model: str = "kinematic"
    hull: str = "book"
    rejected: collections.Counter = field(default_factory=collections.Counter)
    fixes: int = 0
    last_seq: int | None = None
    lost_by_seq: int = 0
    last_fix_wall_s: float | None = None
    latency_s: float | None = None
    fix_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))  # for the rate
    gnss: GnssQuality = GnssQuality()
    next_publish_s: float = -math.inf
    next_health_s: float = -math.inf
    estimate: object = None  # the twin's latest Estimate
    last_command: tuple[float, float, float] | None = None  # (t_s, port rpm, stbd rpm)
    learning: list = field(default_factory=list)  # fixes collected to learn the hull from
    dirty: bool = False  # something to report (a rejection, say) since the last health
    last_health_wall_s: float = -math.inf
    resets_before: int = 0  # filter resets of twins this vessel had before its current one


class EstimatorCore:
    def __init__(self, worker: str, hulls: HullStore | None = None, publish_period_s: float = 1.0, learn_s: float = 0.0,
                 evict_after_s: float = EVICT_AFTER_S, health_period_s: float | None = None) -> None:  # fmt: skip
        """Estimates every ``publish_period_s`` of vessel time (0: one per fix); health every
        ``health_period_s`` (by default the same, but at most once a vessel second)."""
        self.worker = worker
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
        self._queue: list[tuple[str, GnssFix | PropulsionCommand, float]] = []  # (vessel, message, arrival wall s)
        self.processed_fixes = 0
        self._routes: dict[str, str | None] = {}  # key -> its vessel if we own it, else None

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
    def _vessel(self, key: str, topic: str) -> str | None:
        try:
            vessel = self._routes[key]
        except KeyError:
            try:
                vessel, got = parse_vessel_key(key)
            except BadKey as bad:  # never remembered: every one is counted
                self.bad_keys[bad.reason] += 1
                self._burst.warning(bad.reason, f"refused a sample on {key}: {bad}")
                return None
            if got != topic or not self.owns(vessel):
                vessel = None
            if len(self._routes) >= ROUTES_MAX:
                self._routes.clear()
            self._routes[key] = vessel
        if vessel is None:
            return None
        if vessel not in self.vessels:
            self.vessels[vessel] = VesselState()
        return vessel

    def _refuse(self, vessel: str, reason: str, detail: str) -> None:
        """Count a refusal in the vessel's health (reported at the next health) and log it once
        per burst."""
        state = self.vessels[vessel]
        state.rejected[reason] += 1
        state.dirty = True
        self._burst.warning(f"{vessel}/{reason}", f"vessel {vessel}: refused {detail}")

    def _decode(self, vessel: str, payload: bytes, encoding: str, kind: type):
        try:
            message = decode(payload, encoding, kind)
        except DecodeError as error:
            self._refuse(vessel, error.reason, f"{kind.__name__}: {error}")
            return None
        if not finite_fields(message):
            self._refuse(vessel, "non_finite", f"{kind.__name__} with NaN or inf")
            return None
        return message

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

    def _accept(self, key: str, topic: str, payload: bytes, encoding: str, kind: type):
        """(vessel, message) for a sample of a vessel we own that decodes and is finite."""
        vessel = self._vessel(key, topic)
        message = self._decode(vessel, payload, encoding, kind) if vessel is not None else None
        return (vessel, message) if message is not None else (None, None)

    def _too_far_ahead(self, vessel: str, t_s: float, wall_s: float) -> bool:
        """A vessel time more than a day past our clock is a broken receiver, not a vessel."""
        if t_s > wall_s + MAX_AHEAD_OF_WALL_S:
            self._refuse(vessel, "future_timestamp", f"t_s {t_s}, a day past our clock")
            return True
        return False

    def ingest_command(self, key: str, payload: bytes, encoding: str, wall_s: float) -> None:
        vessel, cmd = self._accept(key, "propulsion", payload, encoding, PropulsionCommand)
        if cmd is not None and not self._too_far_ahead(vessel, cmd.t_s, wall_s):
            self._queue.append((vessel, cmd, wall_s))

    def ingest_fix(self, key: str, payload: bytes, encoding: str, wall_s: float) -> None:
        vessel, fix = self._accept(key, "gnss", payload, encoding, GnssFix)
        if fix is not None and not self._too_far_ahead(vessel, fix.t_s, wall_s):
            self._queue.append((vessel, fix, wall_s))

    def _apply_command(self, vessel: str, cmd: PropulsionCommand) -> None:
        state = self.vessels[vessel]
        if state.model != "otter":  # commands arrive: the command-aware twin takes over
            state.model = "otter"
            self._retire_twin(vessel)
        twin = self._twin(vessel)
        try:
            twin.command(cmd.t_s, cmd.port_rpm_cmd, cmd.stbd_rpm_cmd)
            state.last_command = (cmd.t_s, cmd.port_rpm_cmd, cmd.stbd_rpm_cmd)
        except FixRejected:
            state.dirty = True  # counted in the twin's rejections

    def _accepted_fix(self, vessel: str, fix: GnssFix, wall_s: float) -> None:
        """Link health, from fixes the twin took (a refused one says nothing of the link)."""
        state = self.vessels[vessel]
        latency = wall_s - fix.t_s  # meaningful only when the vessel's clock and ours agree
        state.latency_s = latency if -5.0 < latency < 3600.0 else None
        state.last_fix_wall_s = wall_s
        if fix.seq is not None:
            if state.last_seq is not None and fix.seq > state.last_seq + 1:
                state.lost_by_seq += fix.seq - state.last_seq - 1
            state.last_seq = max(fix.seq, state.last_seq if state.last_seq is not None else fix.seq)
        state.gnss = GnssQuality(fix=fix.fix, hdop=fix.hdop, sats=fix.sats)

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
            self.fleet.remove(vessel)

    def _twin(self, vessel: str):
        twin = self.fleet.twins.get(vessel)
        if twin is not None:
            return twin
        state = self.vessels[vessel]
        hull, state.hull = self.hulls.lookup(vessel) if state.model == "otter" else (TwinConfig().hull, "book")
        if state.hull == "book" and state.model == "otter" and self.learn_s > 0.0:
            state.hull, state.learning = "learning", []
        last = self.last_published.get(vessel)
        theta0 = None
        if last is not None and last.model == state.model:  # used: from now on our twin knows better
            theta0 = (last.port_loss, last.stbd_loss) if state.model == "otter" else (last.theta_a, last.theta_r)
            del self.last_published[vessel]
        return self.fleet.add(vessel, TwinConfig(model=state.model, hull=hull), theta0=theta0)

    # --- work -------------------------------------------------------------------------
    def step(self, wall_s: float) -> list[tuple[str, object]]:
        """Run the queued fixes; returns [(vessel, FaultEstimate | VesselHealth)] now due: an
        estimate per publish period and a health per health period of vessel time, and health
        alone (at most once a health period of wall time) for a vessel with only rejections to
        report."""
        queue, self._queue = self._queue, []
        out, health_due = [], set()
        # Per vessel, commands and fixes in vessel-time order (a command applies from its t_s);
        # fixes of many vessels are stepped together between the commands that separate them.
        queue.sort(key=lambda item: (item[1].t_s, isinstance(item[1], GnssFix)))
        batch, in_batch = [], set()
        for vessel, message, wall in queue:
            if vessel not in self.vessels:
                continue  # handed over meanwhile
            if isinstance(message, PropulsionCommand):
                if vessel in in_batch:
                    self._step_batch(batch, out, health_due)
                    batch, in_batch = [], set()
                self._apply_command(vessel, message)
            else:
                self._twin(vessel)
                batch.append((vessel, message, wall))
                in_batch.add(vessel)
        self._step_batch(batch, out, health_due)
        for vessel, state in list(self.vessels.items()):
            if state.last_fix_wall_s is not None and wall_s - state.last_fix_wall_s > self.evict_after_s:
                self._forget(vessel)  # silent for long: its memory goes, a return starts over
                continue
            if vessel in health_due or (state.dirty and wall_s - state.last_health_wall_s >= self.health_period_s):
                out.append((vessel, self.health_message(vessel, wall_s)))
                state.dirty, state.last_health_wall_s = False, wall_s
        return out

    def _step_batch(self, batch, out, health_due) -> None:
        items = [(v, {"t_s": f.t_s, "lat_deg": f.lat_deg, "lon_deg": f.lon_deg, "sog_mps": f.sog_mps, "cog_deg": f.cog_deg})
                 for v, f, _ in batch]  # fmt: skip
        for (_, kwargs), (vessel, fix, wall), (_, result) in zip(items, batch, self.fleet.feed(items)):
            state = self.vessels[vessel]
            state.dirty = True
            if isinstance(result, FixRejected):  # counted in the twin's rejections
                self._burst.warning(f"{vessel}/{result.reason}", f"vessel {vessel}: refused a fix: {result}")
                continue
            self._accepted_fix(vessel, fix, wall)
            self.processed_fixes += 1
            state.fixes += 1
            state.fix_times.append(result.t_s)
            state.estimate = result
            if result.t_s >= state.next_publish_s:  # every period of vessel time, even in a burst
                state.next_publish_s = result.t_s + self.publish_period_s
                out.append((vessel, self.fault_message(vessel, result)))
            if result.t_s >= state.next_health_s:
                state.next_health_s = result.t_s + self.health_period_s
                health_due.add(vessel)  # its health goes out after this step
            if state.hull == "learning":  # after publishing: this estimate is still the book hull's
                self._learn(vessel, state, kwargs)

    def _learn(self, vessel: str, state: VesselState, fix: dict) -> None:
        """Collect a healthy fix; once learn_s are in, fit the hull and restart on it."""
        if state.last_command is not None:
            state.learning.append((fix["t_s"], fix["lat_deg"], fix["lon_deg"], fix["sog_mps"], fix["cog_deg"], *state.last_command[1:]))
        if not state.learning or fix["t_s"] - state.learning[0][0] < self.learn_s:
            return
        try:
            hull = calibrate(state.learning).params
        except ValueError as error:  # too little usable data: try again on the next stretch
            log.warning("vessel %s: hull not learned (%s); collecting again", vessel, error)
            state.learning = []
            return
        state.hull, state.learning = "learned", []
        self._retire_twin(vessel)
        twin = self.fleet.add(vessel, TwinConfig(model="otter", hull=hull))
        t, port, stbd = state.last_command
        twin.command(t, port, stbd)
        log.info("vessel %s: hull learned from %.0f s and frozen", vessel, self.learn_s)

    def fault_message(self, vessel: str, est) -> FaultEstimate:
        state = self.vessels[vessel]
        split = split_losses(est.loss["port"], est.loss["stbd"])
        excitation = est.side_excitation
        judged = state.hull != "learning"  # nothing is judged before the hull is learned
        return FaultEstimate(
            t_s=est.t_s, vessel=vessel, model=est.model, status=est.status if judged else "warming_up",
            port_loss=est.loss["port"], stbd_loss=est.loss["stbd"],
            port_loss_std=est.loss_std["port"], stbd_loss_std=est.loss_std["stbd"],
            common_loss=split.common, port_one_sided=split.port, stbd_one_sided=split.stbd,
            port_excited=est.side_excited["port"] and judged, stbd_excited=est.side_excited["stbd"] and judged,
            port_excitation=excitation["port"], stbd_excitation=excitation["stbd"],
            theta_a=est.theta.get("theta_a"), theta_r=est.theta.get("theta_r"),
            state=est.state, hull=state.hull, worker=self.worker, fixes=state.fixes, seq=state.last_seq,
        )  # fmt: skip

    def health_message(self, vessel: str, wall_s: float | None) -> VesselHealth:
        state = self.vessels[vessel]
        twin = self.fleet.twins.get(vessel)
        rejected = collections.Counter(state.rejected)
        if twin is not None:
            rejected.update(twin.rejections)
        times = state.fix_times  # the last 64 fixes: at 5 Hz the whole window
        recent = [t for t in times if t >= times[-1] - RATE_WINDOW_S] if times else []
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] else 0.0
        est = state.estimate
        age = None if state.last_fix_wall_s is None or wall_s is None else max(0.0, wall_s - state.last_fix_wall_s)
        return VesselHealth(
            t_s=est.t_s if est is not None else 0.0,
            vessel=vessel,
            link=LinkHealth(last_fix_age_s=age, fix_rate_hz=rate, fixes=state.fixes, lost_by_seq=state.lost_by_seq, latency_s=state.latency_s),
            gnss=state.gnss,
            estimator_status=est.status if est is not None else "warming_up",
            model=state.model,  # type: ignore[arg-type]
            hull=state.hull,  # type: ignore[arg-type]
            resets=state.resets_before + (twin.resets if twin is not None else 0),
            rejected=dict(rejected),
            worker=self.worker,
        )

    def stats(self, wall_s: float, cpu_s: float, rss_mb: float) -> WorkerStats:
        """The worker's own counters (its process figures come from the shell)."""
        refused = sum(sum(s.rejected.values()) for s in self.vessels.values())
        refused += sum(sum(t.rejections.values()) for t in self.fleet.twins.values())
        return WorkerStats(
            wall_time_s=wall_s, worker=self.worker, workers=sorted(self.workers), vessels=len(self.vessels),
            fixes_processed=self.processed_fixes, fixes_refused=refused,
            lost_by_seq=sum(s.lost_by_seq for s in self.vessels.values()), cpu_s=cpu_s, rss_mb=rss_mb,
        )  # fmt: skip
