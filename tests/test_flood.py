"""One vessel floods its own key, legally under the ACL, while another sails (issue 13): the
other vessel is still estimated on time, the flood is refused and counted in the flooder's
health, and nothing of the sailing vessel is lost. On plain loopback and as deployed (the
router of deploy/zenoh/router.json5 with its ACL and size limit, TLS, every session with its own
certificate). Run with -s for the measured figures (lines starting "flood:")."""

import statistics
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from schemas.codec import JSON, decode, encode
from schemas.keys import all_vessels
from schemas.messages import FaultEstimate, GnssFix, VesselHealth
from services.estimator.core import EstimatorCore
from services.estimator.service import run_estimator
from services.runtime import free_tcp_endpoint
from services.sim.scenarios import straight_path
from services.sim.simulator import SimConfig, redated, simulate
from services.vessel.agent import run_vessel
from services.vessel.sources import from_log_columns
from tests.test_deploy import new_pki
from tests.test_reliability_links import Deployed, Loopback
from tests.waiting import round_trip, shore_up, wait_for

FLOOD = 50_000


@pytest.fixture(scope="module")
def deployed(tmp_path_factory) -> Deployed:
    return Deployed(*new_pki(tmp_path_factory.mktemp("flood"), ["calm", "flood"]))


@pytest.fixture(params=["loopback", "deployed"])
def setup(request):
    return request.getfixturevalue("deployed") if request.param == "deployed" else Loopback()


def timed(session, key: str, kind: type):
    """(message, arrival wall time) of every sample, taken by a thread blocked on the channel."""
    channel = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100000))
    out: list[tuple] = []

    def receive():
        for sample in channel:  # ends when the session closes
            out.append((decode(sample.payload.to_bytes(), str(sample.encoding), kind), time.time()))

    threading.Thread(target=receive, daemon=True).start()
    return out


def flood(config_path: str) -> None:
    """The flooder, a process of its own as a vessel is: fixes 40 ms apart in vessel time, half
    an hour of them in one burst: each within the rate a vessel second, together far beyond the
    backlog a vessel may have waiting. Prints how long the puts took."""
    t0_s = time.time()
    payloads = [
        encode(GnssFix(t_s=t0_s + 0.04 * k, lat_deg=63.43, lon_deg=10.40, sog_mps=1.0, cog_deg=0.0, seq=k), JSON)
        for k in range(FLOOD)
    ]
    with zenoh.open(zenoh.Config.from_file(config_path)) as session:
        publisher = session.declare_publisher("fleet/flood/gnss", encoding=zenoh.Encoding(JSON))
        assert wait_for(lambda: publisher.matching_status.matching, 5.0), "nobody subscribes to the flood"
        started = time.monotonic()
        for payload in payloads:
            publisher.put(payload)
        print(f"{time.monotonic() - started:.3f}", flush=True)


def start_flood(config: zenoh.Config, tmp_path) -> subprocess.Popen:
    path = tmp_path / "flood.json5"
    path.write_text(str(config))
    return subprocess.Popen([sys.executable, "-m", "tests.test_flood", str(path)], stdout=subprocess.PIPE, text=True)


def test_a_flood_from_one_vessel_leaves_the_other_estimated_on_time(setup, tmp_path):
    endpoint = free_tcp_endpoint().replace("tcp/", f"{setup.scheme}/")
    sessions, stops, threads = [], [], []

    def session(config):
        sessions.append(zenoh.open(config))
        return sessions[-1]

    def run(target, *args, **kwargs):
        stops.append(threading.Event())
        thread = threading.Thread(target=target, args=(*args, stops[-1]), kwargs=kwargs, daemon=True)
        thread.start()
        threads.append(thread)
        return thread

    router = zenoh.open(setup.router([endpoint]))
    try:
        core = EstimatorCore("w1")
        run(run_estimator, session(setup.shore("estimator", endpoint)), core)
        watch = session(setup.shore("tracer", endpoint))
        estimates = timed(watch, all_vessels("fault"), FaultEstimate)
        health = timed(watch, all_vessels("health"), VesselHealth)
        # the estimator answers (its subscriptions are in the router), and so are the watch's
        assert shore_up(session(setup.shore("operator", endpoint)), ["w1"], aggregator=False) and round_trip(watch)
        log = simulate(SimConfig(straight_path(), duration_s=12.0, seed=1, t0_s=0.0))
        calm = from_log_columns(redated(log, time.time()))  # dated from when it sails: latency is lateness
        sailing = run(run_vessel, session(setup.vessel("calm", [endpoint])), "calm", calm, speed=1.0)
        assert wait_for(
            lambda: len([e for e, _ in estimates if e.vessel == "calm"]) >= 3, 10.0
        )  # the unflooded baseline
        started = time.time()
        flooder = start_flood(setup.vessel("flood", [endpoint]), tmp_path)
        sent_s = float(flooder.communicate(timeout=60.0)[0])
        assert flooder.returncode == 0
        sailing.join(timeout=30.0)
        assert wait_for(lambda: core.vessels["calm"].fixes == 60, 10.0), core.vessels["calm"].fixes
        late = [wall - e.t_s for e, wall in estimates if e.vessel == "calm" and e.t_s > started - 1.0]
        before = [wall - e.t_s for e, wall in estimates if e.vessel == "calm" and e.t_s <= started - 1.0]
        assert wait_for(lambda: any(h.vessel == "flood" and sum(h.rejected.values()) for h, _ in health), 10.0)
        flood = core.health_message("flood", None)
        print(
            f"\nflood: {FLOOD} puts in {sent_s:.2f} s; the other vessel's estimates after it"
            f" {max(late) * 1e3:.0f} ms late at most (median {statistics.median(late) * 1e3:.0f} ms, {len(late)}"
            f" estimates; before it, median {statistics.median(before) * 1e3:.0f} ms); "
            f"the flooder: {flood.link.fixes} stepped, "
            f"refused {flood.rejected} so far"
        )
        # 30.7 s before the estimator bounded what a vessel may cost; 0.2-0.5 s measured alone,
        # up to 1.7 s with the machine's two cores busy with other tests besides
        assert max(late) < 3.0
        assert core.health_message("calm", None).rejected == {} and core.vessels["calm"].lost_by_seq == 0
        assert set(flood.rejected) <= {"backlog_full", "rate_limited"} and flood.rejected.get("backlog_full", 0) > 0
    finally:
        for stop in stops:
            stop.set()
        for thread in threads:
            thread.join(timeout=10.0)
        for s in sessions:
            s.close()
        router.close()


if __name__ == "__main__":
    flood(sys.argv[1])
