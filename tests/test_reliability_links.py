"""A vessel's 4G link through Toxiproxy (issue 8, links): latency, a crawl, a cut longer than
the lease, connection resets, a link that comes back on the second router endpoint.

Real Zenoh on 127.0.0.1 (explicit endpoints, multicast scouting off), the real estimator and
aggregator loops in threads, vessel agents in threads whose sessions reach the router only
through a Toxiproxy proxy each. The lease is scaled from the production 30 s to 3 s, so the cut
is scaled from 30 s to 8 s (still longer than the lease: the vessel's session is dropped and
comes back), and the aggregator's stale/link_lost times from 10/60 s to 2/5 s.

Every test runs as deployed (``deployed``), and the crawl also on plain loopback TCP
(``loopback``: the configs a user without the deploy files runs; the cuts, resets and cache
overflow passed there too, and run only deployed to keep CI within its budget): as deployed is
the router of deploy/zenoh/router.json5 with its ACL and size limit, a PKI from
tools/fleet_pki.py, every session opened from deploy/zenoh/{vessel,shore}.json5 with its own
certificate, TLS through the proxy. Only endpoints, lease and retry are changed.

Toxiproxy (github.com/Shopify/toxiproxy, `go install .../cmd/server@v2.11.0`) is found at
$TOXIPROXY_SERVER, else .venv/toxiproxy/server (the README's test command puts it there), else
$(go env GOPATH)/bin/server; without it these tests fail. Run with -s
to see the measured figures (lines starting "links:").
"""

import json
import os
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh

from schemas.codec import decode
from schemas.keys import all_vessels
from schemas.messages import Alert, FaultEstimate, GnssFix, VesselHealth
from services.aggregator.core import AggregatorCore
from services.aggregator.journal import Journal
from services.aggregator.service import run_aggregator
from services.estimator.core import EstimatorCore
from services.estimator.service import run_estimator
from services.runtime import free_tcp_endpoint, zenoh_config
from services.sim.scenarios import straight_path
from services.sim.simulator import SimConfig, redated, simulate
from services.vessel.agent import run_vessel
from services.vessel.sources import from_log_columns
from tests.test_deploy import ZENOH, deploy_config, new_pki
from tests.test_services import Net, collect
from tests.waiting import round_trip, shore_up, wait_for

LEASE_MS = 3000  # production: 30 000 (deploy/zenoh/*.json5)
CUT_S = 8.0  # production's 30 s cut, scaled with the lease
STALE_S, LINK_LOST_S = 2.0, 5.0
RETRY = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}
OPEN_TIMEOUT_MS = 1000  # a handshake into a frozen endpoint gives up after this (Zenoh's default: 10 000)
BOTH = ("upstream", "downstream")  # upstream: vessel -> router


def toxiproxy_server() -> str:
    """$TOXIPROXY_SERVER, else where the README's test command installs it (.venv/toxiproxy),
    else Go's own bin directory."""
    path = os.environ.get("TOXIPROXY_SERVER")
    if not path:
        path = str(Path(sys.prefix) / "toxiproxy" / "server")
    if not os.access(path, os.X_OK):
        gopath = (
            subprocess.run(["go", "env", "GOPATH"], capture_output=True, text=True).stdout.strip() if _has_go() else ""
        )
        path = str(Path(gopath or Path.home() / "go") / "bin" / "server")
    if not os.access(path, os.X_OK):
        pytest.fail(
            f"Toxiproxy not found at {path}: go install github.com/Shopify/toxiproxy/v2/cmd/server@v2.11.0"
            " (or set TOXIPROXY_SERVER)"
        )
    return path


def _has_go() -> bool:
    return any(os.access(os.path.join(d, "go"), os.X_OK) for d in os.environ.get("PATH", "").split(os.pathsep))


def _free_port() -> int:
    return int(free_tcp_endpoint().rsplit(":", 1)[1])


class Toxiproxy:
    """A Toxiproxy server on a free loopback port, driven through its HTTP API."""

    def __init__(self) -> None:
        self.api = f"http://127.0.0.1:{_free_port()}"
        port = self.api.rsplit(":", 1)[1]
        self.process = subprocess.Popen(
            [toxiproxy_server(), "-host", "127.0.0.1", "-port", port],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        assert wait_for(self._up, 10.0, 0.05), "Toxiproxy did not start"

    def _up(self) -> bool:
        try:
            return self.call("GET", "/version") is not None
        except OSError:
            return False

    def call(self, method: str, path: str, body: dict | None = None):
        request = urllib.request.Request(
            self.api + path,
            method=method,
            data=None if body is None else json.dumps(body).encode(),
            headers={"Content-Type": "application/json"},
        )
        with urllib.request.urlopen(request, timeout=5) as response:
            data = response.read()
        return json.loads(data) if data else {}

    def proxy(self, name: str, upstream: str) -> str:
        """A proxy to a tcp/ endpoint; returns the tcp/ endpoint to connect to instead."""
        listen = f"127.0.0.1:{_free_port()}"
        self.call(
            "POST",
            "/proxies",
            {"name": name, "listen": listen, "upstream": upstream.removeprefix("tcp/"), "enabled": True},
        )
        return f"tcp/{listen}"

    def toxic(self, proxy: str, kind: str, streams=BOTH, **attributes) -> None:
        for stream in streams:
            self.call(
                "POST",
                f"/proxies/{proxy}/toxics",
                {"name": f"{kind}-{stream}", "type": kind, "stream": stream, "attributes": attributes},
            )

    def heal(self, proxy: str, kind: str, streams=BOTH) -> None:
        for stream in streams:
            self.call("DELETE", f"/proxies/{proxy}/toxics/{kind}-{stream}")

    def close(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=5)


@pytest.fixture(scope="module")
def toxiproxy():
    proxy = Toxiproxy()
    yield proxy
    proxy.close()


LINK_VESSELS = ["lat", "crawl", "cut", "reset", "two", "small"]  # the vessels of these tests, in the PKI
SCALED = {"transport/link/tx/lease": LEASE_MS, "transport/link/tx/keep_alive": 4}
VESSEL_LINK = {**SCALED, "connect/retry": RETRY, "transport/unicast/open_timeout": OPEN_TIMEOUT_MS}


def with_lease(config: zenoh.Config) -> zenoh.Config:
    for key, value in SCALED.items():
        config.insert_json5(key, json.dumps(value))
    return config


class Loopback:
    """Plain TCP sessions, no access control."""

    scheme = "tcp"

    def router(self, endpoints: list[str]) -> zenoh.Config:
        return with_lease(zenoh_config(mode="router", listen=endpoints, connect=[]))

    def shore(self, role: str, endpoint: str) -> zenoh.Config:
        return zenoh_config(connect=[endpoint])

    def vessel(self, vessel: str, endpoints: list[str]) -> zenoh.Config:
        config = zenoh_config(connect=endpoints)
        for key, value in VESSEL_LINK.items():
            config.insert_json5(key, json.dumps(value))
        return config


class Deployed:
    """The deploy configs and a PKI: only endpoints, lease and retry differ from production."""

    scheme = "tls"

    def __init__(self, pki, router_config) -> None:
        self.pki, self.router_config = pki, router_config

    def router(self, endpoints: list[str]) -> zenoh.Config:
        return deploy_config(self.router_config, self.pki / "router", "listen/endpoints", endpoints, SCALED)

    def shore(self, role: str, endpoint: str) -> zenoh.Config:
        return deploy_config(ZENOH / "shore.json5", self.pki / "shore" / role, "connect/endpoints", [endpoint])

    def vessel(self, vessel: str, endpoints: list[str]) -> zenoh.Config:
        return deploy_config(
            ZENOH / "vessel.json5", self.pki / "vessels" / vessel, "connect/endpoints", endpoints, VESSEL_LINK
        )


@pytest.fixture(scope="module")
def deployed(tmp_path_factory) -> Deployed:
    return Deployed(*new_pki(tmp_path_factory.mktemp("links"), LINK_VESSELS))


class LinkNet(Net):
    """Net's router (here with the scaled lease, listening on ``ports`` endpoints), the shore
    services on direct sessions, and vessels that reach the router through Toxiproxy."""

    def __init__(self, toxiproxy: Toxiproxy, tmp_path, name: str, setup, ports: int = 1) -> None:
        self.toxiproxy, self.name, self.setup = toxiproxy, name, setup
        self.endpoints = [free_tcp_endpoint() for _ in range(ports)]
        self.endpoint = self.endpoints[0]
        self.router = zenoh.open(setup.router([self.tls(e) for e in self.endpoints]))
        self.services, self.sessions = [], []
        self.proxies = [self.tls(toxiproxy.proxy(f"{name}-{i}", e)) for i, e in enumerate(self.endpoints)]
        watch = self.session("tracer")
        self.alerts = collect(watch, all_vessels("alert"), Alert)
        self.faults = collect(watch, all_vessels("fault"), FaultEstimate)
        self.health = collect(watch, all_vessels("health"), VesselHealth)
        self.fix_arrivals = arrivals(watch, "gnss", GnssFix)
        self.health_arrivals = arrivals(watch, "health", VesselHealth)

        self.estimator = EstimatorCore("w1")
        self.start(run_estimator, self.estimator, role="estimator")
        aggregator = AggregatorCore(
            Journal(str(tmp_path / "j.sqlite")), stale_s=STALE_S, link_lost_s=LINK_LOST_S, stalled_s=STALE_S
        )
        self.start(run_aggregator, aggregator, role="aggregator")
        # both answer (their subscriptions are in the router), and so are the watch's
        assert shore_up(self.session("operator"), ["w1"]) and round_trip(watch)

    def tls(self, endpoint: str) -> str:
        """A tcp/ endpoint in this setup's scheme (Toxiproxy forwards TLS as any TCP stream)."""
        return endpoint.replace("tcp/", f"{self.setup.scheme}/", 1)

    def session(self, role: str = "tracer") -> zenoh.Session:
        session = zenoh.open(self.setup.shore(role, self.tls(self.endpoint)))
        self.sessions.append(session)
        return session

    def start(self, target, *args, role: str, **kwargs):
        stop, session = threading.Event(), zenoh.open(self.setup.shore(role, self.tls(self.endpoint)))
        thread = threading.Thread(target=target, args=(session, *args, stop), kwargs=kwargs, daemon=True)
        thread.start()
        self.services.append((stop, thread, session))

    def arrivals(self) -> list[tuple[float, float]]:
        """(t_s, arrival wall time) of every fix forwarded live."""
        return [(fix.t_s, wall) for fix, wall in self.fix_arrivals()]

    def proxy_name(self, i: int = 0) -> str:
        return f"{self.name}-{i}"

    def sail(
        self, vessel: str, duration_s: float, speed: float = 1.0, buffer: int = 3000, seed: int = 1
    ) -> list[float]:
        """A vessel agent whose session lists every proxy; returns the list the t_s of its fixes
        are appended to as the source hands them out (simulated first, then dated from now, so
        at speed 1 a fix's t_s is its send time)."""
        log = simulate(SimConfig(straight_path(), duration_s=duration_s, seed=seed, t0_s=0.0))
        session = zenoh.open(self.setup.vessel(vessel, self.proxies))
        sent: list[float] = []

        def counted(messages):
            for t_s, message in messages:
                if isinstance(message, GnssFix):
                    sent.append(t_s)
                yield t_s, message

        stop = threading.Event()
        thread = threading.Thread(
            target=run_vessel,
            args=(session, vessel, counted(from_log_columns(redated(log, time.time()))), stop),
            kwargs={"speed": speed, "linger": True, "buffer": buffer},
            daemon=True,
        )
        thread.start()
        self.services.append((stop, thread, session))
        return sent

    def close(self) -> None:
        super().close()
        for i in range(len(self.proxies)):
            self.toxiproxy.call("DELETE", f"/proxies/{self.proxy_name(i)}")


def open_link(request, toxiproxy, tmp_path, ports: int):
    setup = request.getfixturevalue("deployed") if request.param == "deployed" else Loopback()
    return LinkNet(toxiproxy, tmp_path, f"{request.node.originalname[5:30]}-{request.param}", setup, ports)


@pytest.fixture(params=["deployed"])
def link(toxiproxy, tmp_path, request):
    net = open_link(request, toxiproxy, tmp_path, 1)
    yield net
    net.close()


@pytest.fixture(params=["deployed"])  # the deploy configs' own endpoints and handshake timeout
def link_two_endpoints(toxiproxy, tmp_path, request):
    net = open_link(request, toxiproxy, tmp_path, 2)
    yield net
    net.close()


def arrivals(session, topic: str, kind: type):
    """(message, arrival wall time) of every ``topic`` sample on a plain subscriber (fixes a
    cache gave back go only to the estimator's advanced subscribers); a thread blocked on the
    channel takes the time as each arrives."""
    channel = session.declare_subscriber(all_vessels(topic), zenoh.handlers.FifoChannel(100000))
    out: list[tuple] = []

    def receive():
        for sample in channel:  # ends when the session closes
            out.append((decode(sample.payload.to_bytes(), str(sample.encoding), kind), time.time()))

    threading.Thread(target=receive, daemon=True).start()
    return lambda: list(out)


def fixes_in(link, vessel: str) -> int:
    state = link.estimator.vessels.get(vessel)
    return state.fixes if state else 0


def assert_kept_in_order(link, vessel: str, sent: list[float]) -> VesselHealth:
    """Every fix sent was stepped, in order (a late one would be refused out_of_order), none
    missing by seq; returns the vessel's last health."""
    assert wait_for(lambda: fixes_in(link, vessel) >= len(sent), 20.0), (fixes_in(link, vessel), len(sent))
    assert wait_for(lambda: [h for h in link.health() if h.vessel == vessel and h.link.fixes == len(sent)], 5.0)
    last = [h for h in link.health() if h.vessel == vessel][-1]
    assert last.link.fixes == len(sent) and last.link.lost_by_seq == 0 and last.rejected == {}, last
    return last


def propeller_alerts(link, vessel: str) -> list[Alert]:
    return [a for a in link.alerts() if a.vessel == vessel and a.kind in ("propeller_loss", "propulsion_efficiency")]


def judged(link, vessel: str) -> bool:
    """The estimator was in a position to alert: some estimate was excited on both sides."""
    return any(f.vessel == vessel and f.port_excited and f.stbd_excited for f in link.faults())


def ms(values) -> str:
    values = sorted(values)
    return f"median {statistics.median(values) * 1e3:.0f} ms, range {values[0] * 1e3:.0f}-{values[-1] * 1e3:.0f} ms"


@pytest.mark.parametrize("link", ["deployed"], indirect=True)  # TLS over the slow link: the case that matters
def test_150_ms_latency_each_way_delays_fixes_but_loses_none(link):
    sent = link.sail("lat", 10.0)
    assert wait_for(lambda: len(link.arrivals()) >= 10, 10.0)  # 2 s on a clean link: the baseline
    link.toxiproxy.toxic(link.proxy_name(), "latency", latency=150, jitter=30)
    added_at = time.time()
    assert wait_for(lambda: len(sent) == 50, 15.0)
    assert_kept_in_order(link, "lat", sent)
    clean = [arrived - t_s for t_s, arrived in link.arrivals() if arrived < added_at]
    slow = [arrived - t_s for t_s, arrived in link.arrivals() if t_s > added_at + 0.5]
    added = statistics.median(slow) - statistics.median(clean)
    print(
        f"\nlinks: 150+-30 ms latency: {len(slow)} fixes {1e3 * added:.0f} ms later than on the clean link "
        f"(delay from the fix time: clean {ms(clean)}, with latency {ms(slow)})"
    )
    assert len(link.arrivals()) == len(sent)
    assert 0.11 < added < 0.25  # the vessel -> router leg
    assert not [a for a in link.alerts() if a.vessel == "lat"]


@pytest.mark.parametrize("link", ["loopback", "deployed"], indirect=True)
def test_a_64_kB_per_s_link_crawls_and_loses_nothing(link):
    """A replay as fast as possible into 64 kB/s: the agent's puts outrun the link and queue;
    whatever a full queue drops on the vessel, the cache gives back."""
    link.toxiproxy.toxic(link.proxy_name(), "bandwidth", streams=("upstream",), rate=64)
    started = time.monotonic()
    sent = link.sail("crawl", 120.0, speed=0.0)  # 600 fixes and 600 commands, ~250 kB
    assert wait_for(lambda: len(sent) == 600, 10.0)
    assert_kept_in_order(link, "crawl", sent)
    took = time.monotonic() - started
    live = len(link.arrivals())
    print(
        f"\nlinks: 64 kB/s: {len(sent)} fixes (and as many commands) through in {took:.1f} s; {live} live,"
        f" {len(sent) - live} recovered from the cache"
    )
    assert took > 2.0  # it did crawl: ~250 kB at 64 kB/s


def cut(link, sent: list[float], cut_s: float = CUT_S) -> tuple[int, int, float]:
    """Nothing gets through either way for cut_s, nothing is closed (a frozen link); returns
    the fixes sent before and by its end, and when it ended."""
    link.toxiproxy.toxic(link.proxy_name(), "timeout", timeout=0)
    before = len(sent)
    time.sleep(cut_s)  # the scenario: the cut itself
    link.toxiproxy.heal(link.proxy_name(), "timeout")
    return before, len(sent), time.time()


# scaled with the lease, and the issue's own 30 s as deployed
@pytest.mark.parametrize("link, cut_s", [("deployed", CUT_S), ("deployed", 30.0)], indirect=["link"])
def test_a_cut_longer_than_the_lease_loses_no_fix_and_raises_no_propeller_alert(link, cut_s):
    voyage_s = cut_s + 16.0
    sent = link.sail("cut", voyage_s)
    assert wait_for(lambda: fixes_in(link, "cut") > 10, 10.0)
    time.sleep(3.0)  # the scenario: 3 s more under way before the cut (voyage_s has room for them)
    before, during, back_at = cut(link, sent, cut_s)
    assert wait_for(lambda: fixes_in(link, "cut") >= during, 15.0)
    recovered_s = time.time() - back_at
    assert wait_for(lambda: len(sent) == round(5 * voyage_s), 15.0)
    last = assert_kept_in_order(link, "cut", sent)
    heard = [wall for h, wall in link.health_arrivals() if h.vessel == "cut"]
    gap = max(b - a for a, b in zip(heard, heard[1:]))  # no health while nothing came, then the backlog's
    first_live = min(arrived for _, arrived in link.arrivals() if arrived > back_at) - back_at
    print(
        f"\nlinks: {cut_s:.0f} s cut (lease {LEASE_MS / 1e3:.0f} s): {during - before} fixes sent during it,"
        " all stepped "
        f"{recovered_s:.2f} s after the link came back (the first live fix {first_live:.2f} s after it); "
        f"no health for {gap:.1f} s; the last fix {last.link.latency_s:.2f} s from its receiver time to the worker"
    )
    assert during - before >= cut_s * 5 - 2 and recovered_s < 10.0
    assert cut_s - 1.0 < gap < cut_s + 5.0  # health shows the gap
    assert last.link.latency_s < 1.0  # ... and the link back to normal
    link_states = [(a.level, a.state) for a in link.alerts() if a.vessel == "cut" and a.kind == "link_lost"]
    assert link_states == [
        ("warning", "stale"),
        ("critical", "firing"),
        ("warning", "resolved"),
        ("critical", "resolved"),
    ], link_states
    assert judged(link, "cut") and propeller_alerts(link, "cut") == []
    assert not [a for a in link.alerts() if a.kind == "estimator_stalled"]  # the backlog's estimates followed the fixes


def test_connection_resets_lose_no_fix(link):
    sent = link.sail("reset", 16.0)
    assert wait_for(lambda: fixes_in(link, "reset") > 10, 10.0)
    for _ in range(3):  # every connection, and every new one while it lasts, is reset
        time.sleep(1.5)  # the scenario: 1.5 s of link between resets
        link.toxiproxy.toxic(link.proxy_name(), "reset_peer", timeout=0)
        time.sleep(1.0)  # the scenario: resets for 1 s
        link.toxiproxy.heal(link.proxy_name(), "reset_peer")
    assert wait_for(lambda: len(sent) == 80, 15.0)
    assert_kept_in_order(link, "reset", sent)
    live = len(link.arrivals())
    print(
        f"\nlinks: 3 resets of 1 s: {len(sent)} fixes stepped in order, {len(sent) - live} of them recovered"
        " from the cache"
    )
    assert live < len(sent)  # the resets did lose puts on the wire
    assert judged(link, "reset") and propeller_alerts(link, "reset") == []


def test_a_link_that_comes_back_on_the_second_router_endpoint(link_two_endpoints):
    link = link_two_endpoints
    sent = link.sail("two", 20.0)
    assert wait_for(lambda: fixes_in(link, "two") > 10, 10.0)
    link.toxiproxy.toxic(link.proxy_name(0), "timeout", timeout=0)  # the first endpoint freezes for good
    cut_at, before = time.time(), len(sent)
    assert wait_for(lambda: [t for t, arrived in link.arrivals() if arrived > cut_at + 0.5], 20.0)
    first_live = min(arrived for _, arrived in link.arrivals() if arrived > cut_at + 0.5) - cut_at
    assert wait_for(lambda: len(sent) == 100, 20.0)
    assert_kept_in_order(link, "two", sent)
    print(
        f"\nlinks: first endpoint frozen: live fixes again {first_live:.1f} s later through the second; "
        f"{len(sent) - before} fixes sent since, every one stepped in order"
    )
    assert first_live < (LEASE_MS + OPEN_TIMEOUT_MS) / 1e3 + 3.0
    assert propeller_alerts(link, "two") == []


def test_a_full_buffer_drops_the_oldest_and_the_shore_counts_them(link):
    sent = link.sail("small", 16.0, buffer=10)
    assert wait_for(lambda: fixes_in(link, "small") > 10, 10.0)
    before, during, _ = cut(link, sent)
    assert wait_for(lambda: len(sent) == 80, 15.0)
    assert wait_for(lambda: fixes_in(link, "small") + link.estimator.vessels["small"].lost_by_seq >= len(sent), 15.0)
    state = link.estimator.vessels["small"]
    print(
        f"\nlinks: buffer of 10 through an {CUT_S:.0f} s cut: {during - before} fixes sent during it, "
        f"{state.lost_by_seq} dropped (counted as lost_by_seq), the rest stepped in order"
    )
    assert state.fixes + state.lost_by_seq == len(sent)
    # all but the newest 10 of the cut, and of the second or so until the session is back
    assert during - before - 11 <= state.lost_by_seq <= during - before
    assert not state.rejected and not link.estimator.fleet.twins["small"].rejections  # in order
