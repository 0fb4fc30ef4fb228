"""The services over real Zenoh: an in-process router on a free loopback port, every service
with its own client session (multicast scouting off), threads for processes."""

import math
import threading
import time

import msgspec
import pytest
import zenoh

from schemas.codec import JSON, MSGPACK, decode, encode
from schemas.keys import all_vessels, vessel_key
from schemas.messages import Alert, FaultEstimate, GnssFix, VesselHealth
from services.aggregator.core import AggregatorCore
from services.aggregator.journal import Journal
from services.aggregator.service import run_aggregator
from services.commands import fleet_table, query_status
from services.estimator.core import EstimatorCore
from services.estimator.service import run_estimator
from services.runtime import free_tcp_endpoint, zenoh_config
from services.sim.scenarios import parse_fault, straight_path
from services.sim.simulator import GnssModel, SimConfig
from services.vessel.agent import run_vessel
from services.vessel.sources import open_source
from tests.waiting import shore_up, wait_for


class Net:
    """A router and the sessions and threads of one test; everything is closed at the end."""

    def __init__(self) -> None:
        self.endpoint = free_tcp_endpoint()
        self.router = zenoh.open(zenoh_config(mode="router", listen=[self.endpoint], connect=[]))
        self.services: list[tuple[threading.Event, threading.Thread, zenoh.Session]] = []
        self.sessions: list[zenoh.Session] = []

    def session(self) -> zenoh.Session:
        s = zenoh.open(zenoh_config(connect=[self.endpoint]))
        self.sessions.append(s)
        return s

    def start(self, target, *args, **kwargs):
        """Run a service loop in a thread on its own session; returns a handle to stop it."""
        stop, session = threading.Event(), zenoh.open(zenoh_config(connect=[self.endpoint]))
        thread = threading.Thread(target=target, args=(session, *args, stop), kwargs=kwargs, daemon=True)
        thread.start()
        handle = (stop, thread, session)
        self.services.append(handle)
        return handle

    @staticmethod
    def stop(handle) -> None:
        stop, thread, session = handle
        stop.set()
        thread.join(timeout=10)
        session.close()  # its liveliness tokens vanish with it

    def close(self) -> None:
        for handle in self.services:
            if not handle[2].is_closed():
                self.stop(handle)
        for s in self.sessions:
            s.close()
        self.router.close()


def collect(session, key, kind):
    """A subscriber whose decoded samples accumulate in the returned list."""
    channel = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100000))
    out: list = []

    def drain():
        while (s := channel.try_recv()) is not None:
            out.append(decode(s.payload.to_bytes(), str(s.encoding), kind))
        return out

    return drain


def voyage(duration_s, faults=(), seed=1):
    """A simulated vessel's messages (simulated here, before any vessel sails)."""
    config = SimConfig(straight_path(), duration_s=duration_s, faults=[parse_fault(f) for f in faults], seed=seed)
    return open_source("sim:", config)


def vessel(net, name, duration_s, faults=(), seed=1, speed=0.0, messages=None):
    messages = voyage(duration_s, faults, seed) if messages is None else messages
    return net.start(run_vessel, name, messages, speed=speed, linger=True)


def firing(alerts, vessel, kind="propeller_loss", side=None):
    return [
        a
        for a in alerts
        if a.vessel == vessel and a.kind == kind and a.state == "firing" and (side is None or a.side == side)
    ]


def newest_judged(watch, vessel) -> float | None:
    """The vessel time of the newest estimate the aggregator holds of the vessel. It answers
    after it has put what judging it raised: the alerts went out before the answer."""
    status = query_status(watch, 0.5)
    return next((v.t_s for v in status.vessels if v.vessel == vessel), None) if status else None


def all_judged(watch, health, faults, voyages: dict[str, float]) -> bool:
    """Every fix of each vessel's voyage ({vessel: duration_s}) stepped, and the aggregator has
    judged the vessel's newest estimate: the vessel's health counts all the fixes, and a step's
    estimates leave the estimator's session before its health."""
    heard = health()
    if not all(
        any(h.vessel == v and h.link.fixes == round(duration_s * GnssModel().rate_hz) for h in heard)
        for v, duration_s in voyages.items()
    ):
        return False
    estimates = faults()  # drained after the health: it holds every estimate before it
    return all(newest_judged(watch, v) == max(f.t_s for f in estimates if f.vessel == v) for v in voyages)


def test_a_port_fault_raises_exactly_one_port_alert_and_a_healthy_vessel_none(net, tmp_path):
    watch = net.session()
    alerts = collect(watch, all_vessels("alert"), Alert)
    health, faults = (
        collect(watch, all_vessels("health"), VesselHealth),
        collect(watch, all_vessels("fault"), FaultEstimate),
    )
    net.start(run_estimator, EstimatorCore("w1"))
    net.start(run_aggregator, AggregatorCore(Journal(str(tmp_path / "j.sqlite"))))
    assert shore_up(watch, ["w1"])
    # both voyages simulated before either sails: one sailing while the other is simulated would
    # go quiet for longer than the link-lost time (and rightly raise link_lost)
    faulty, healthy = voyage(150.0, ["port:0.3@40"], seed=1), voyage(150.0, seed=2)
    vessel(net, "faulty", 150.0, messages=faulty)
    vessel(net, "healthy", 150.0, messages=healthy)
    assert wait_for(lambda: firing(alerts(), "faulty"), 30.0)
    # both whole voyages judged (the faulty vessel can fire long before the healthy one is through)
    assert wait_for(lambda: all_judged(watch, health, faults, {"faulty": 150.0, "healthy": 150.0}), 60.0)
    got = alerts()
    assert [(a.side, a.level) for a in firing(got, "faulty")] == [("port", "warning")]
    assert not [a for a in got if a.vessel == "healthy" and a.state in ("pending", "firing")]
    status = query_status(watch)
    by_vessel = {v.vessel: v for v in status.vessels}
    assert by_vessel["faulty"].port_loss == pytest.approx(0.3, abs=0.05)
    assert [a.kind for a in by_vessel["faulty"].alerts] == ["propeller_loss"]


def test_killing_one_of_two_estimators_moves_its_vessels_and_their_alerts_still_fire(net, tmp_path):
    watch = net.session()
    alerts = collect(watch, all_vessels("alert"), Alert)
    faults = collect(watch, all_vessels("fault"), FaultEstimate)
    workers = {name: net.start(run_estimator, EstimatorCore(name)) for name in ("w-a", "w-b")}
    net.start(run_aggregator, AggregatorCore(Journal(str(tmp_path / "j.sqlite"))))
    assert shore_up(watch, list(workers))
    names = [f"v{i}" for i in range(6)]
    for i, name in enumerate(names):  # every vessel loses 30 % port thrust at 80 s
        vessel(net, name, 160.0, ["port:0.3@80"], seed=i, speed=10.0)
    assert wait_for(lambda: {f.vessel for f in faults()} == set(names), 20.0)
    owner = {f.vessel: f.worker for f in faults()}
    victim = "w-a" if list(owner.values()).count("w-a") else "w-b"
    moved = [v for v, w in owner.items() if w == victim]
    assert moved and len(moved) < len(names)  # both workers had a share
    net.stop(workers[victim])  # its session closes: its token vanishes
    killed_at = time.time()
    assert wait_for(lambda: all(firing(alerts(), v) for v in names), 30.0)
    after = [f for f in faults() if f.vessel in moved and f.worker != victim]
    assert after and all(f.worker != victim for f in faults()[-len(names) :])
    assert time.time() - killed_at < 30.0


def test_a_restarted_aggregator_keeps_active_alerts_and_raises_none_twice(net, tmp_path):
    journal_path = str(tmp_path / "j.sqlite")
    watch = net.session()
    alerts = collect(watch, all_vessels("alert"), Alert)
    net.start(run_estimator, EstimatorCore("w1"))
    first = net.start(run_aggregator, AggregatorCore(Journal(journal_path)))
    assert shore_up(watch, ["w1"])
    vessel(net, "faulty", 200.0, ["port:0.3@30"], speed=10.0)
    assert wait_for(lambda: firing(alerts(), "faulty"), 20.0)
    fired_t_s = firing(alerts(), "faulty")[0].t_s
    net.stop(first)
    restarted = AggregatorCore(Journal(journal_path))
    assert [a.alert_id for a in restarted.active.values()] == ["faulty/propeller_loss/port/warning"]
    net.start(run_aggregator, restarted)
    # the restarted aggregator has judged 60 more vessel seconds of the same fault
    assert wait_for(lambda: (newest_judged(watch, "faulty") or 0.0) >= fired_t_s + 60.0, 30.0)
    assert len(firing(alerts(), "faulty")) == 1
    rows = Journal(journal_path).since()
    assert [a.state for _, a in rows if a.alert_id == "faulty/propeller_loss/port/warning"].count("firing") == 1


def test_a_vessel_that_stops_sending_goes_stale_then_link_lost(net, tmp_path):
    watch = net.session()
    alerts = collect(watch, all_vessels("alert"), Alert)
    net.start(run_estimator, EstimatorCore("w1"))
    net.start(run_aggregator, AggregatorCore(Journal(str(tmp_path / "j.sqlite")), stale_s=1.0, link_lost_s=3.0))
    assert shore_up(watch, ["w1"])
    vessel(net, "quiet", 20.0)  # sends 20 s of fixes at once, then stays alive and silent
    assert wait_for(lambda: any(a.kind == "link_lost" and a.state == "stale" for a in alerts()), 10.0)
    assert wait_for(
        lambda: any(a.kind == "link_lost" and a.level == "critical" and a.state == "firing" for a in alerts()), 10.0
    )
    states = [(a.level, a.state) for a in alerts() if a.kind == "link_lost"]
    assert states == [("warning", "stale"), ("critical", "firing")]
    assert query_status(watch).vessels[0].stale


def test_bad_messages_are_counted_by_reason_and_the_worker_serves_the_others(net):
    watch, sender = net.session(), net.session()
    health = collect(watch, all_vessels("health"), VesselHealth)
    faults = collect(watch, all_vessels("fault"), FaultEstimate)
    net.start(run_estimator, EstimatorCore("w1"))
    assert shore_up(watch, ["w1"], aggregator=False)
    vessel(net, "good", 120.0, speed=20.0)
    key = vessel_key("x", "gnss")
    good = GnssFix(t_s=1000.0, lat_deg=63.43, lon_deg=10.40, sog_mps=1.5, cog_deg=45.0)
    sends = [
        (b"\x00\xffgarbage", JSON),
        (b'{"lat_deg": 63.4}', JSON),  # wrong schema: required fields missing
        (b'{"t_s": "soon", "lat_deg": 63.4, "lon_deg": 10.4, "sog_mps": 1, "cog_deg": 2}', JSON),
        (encode(msgspec.structs.replace(good, sog_mps=math.nan), MSGPACK), MSGPACK),
        (encode(msgspec.structs.replace(good, lat_deg=95.0), JSON), JSON),
        (encode(good, JSON), JSON),
        (encode(good, JSON), "text/plain"),
    ]
    for payload, encoding in sends:
        sender.put(key, payload, encoding=zenoh.Encoding(encoding))
    # the good fix is stepped (its health counts it) before the late one comes: in the same
    # batch the late one would be sorted in before it
    assert wait_for(lambda: any(h.vessel == "x" and h.link.fixes == 1 for h in health()), 10.0)
    sender.put(key, encode(msgspec.structs.replace(good, t_s=999.0), JSON), encoding=zenoh.Encoding(JSON))
    sender.put("fleet/Not-A-Vessel/gnss", encode(good, JSON), encoding=zenoh.Encoding(JSON))

    def reasons():
        seen = [h for h in health() if h.vessel == "x"]
        return seen[-1].rejected if seen else {}

    expected = {
        "undecodable": 1,
        "wrong_schema": 2,
        "non_finite": 1,
        "lat_out_of_range": 1,
        "out_of_order": 1,
        "bad_encoding": 1,
    }
    assert wait_for(lambda: reasons() == expected, 10.0), reasons()
    n_before = len([f for f in faults() if f.vessel == "good"])
    assert wait_for(lambda: len([f for f in faults() if f.vessel == "good"]) > n_before + 2, 10.0)


def test_a_vessel_whose_fixes_no_estimator_takes_is_stalled_until_one_does(net, tmp_path):
    watch = net.session()
    alerts = collect(watch, all_vessels("alert"), Alert)
    net.start(run_aggregator, AggregatorCore(Journal(str(tmp_path / "j.sqlite")), stalled_s=2.0))
    assert shore_up(watch)
    vessel(net, "orphan", 60.0, speed=1.0)  # fixes in real time, and no estimator yet

    def stalled():
        return [a.state for a in alerts() if a.kind == "estimator_stalled"]

    assert wait_for(lambda: stalled() == ["firing"], 10.0), stalled()
    status = query_status(watch)
    assert status.vessels[0].stalled and fleet_table(status).splitlines()[1].split()[2] == "STALLED"
    net.start(run_estimator, EstimatorCore("w1"))
    assert wait_for(lambda: stalled() == ["firing", "resolved"], 10.0), stalled()
    assert not query_status(watch).vessels[0].stalled
