"""Alerts to Alertmanager (services/aggregator/alertmanager.py): the mapping without a network,
the journal cursor on a real SQLite file, and a real Alertmanager started here with
deploy/alertmanager/alertmanager.yml (its timings shortened, its receiver a webhook in this
test), driven by the aggregator's core and the sender thread.

Alertmanager (github.com/prometheus/alertmanager, `go install .../cmd/alertmanager@v0.31.1`) is
found at $ALERTMANAGER_BIN, else .venv/alertmanager/alertmanager."""

import collections
import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import yaml
import zenoh

from schemas.codec import JSON, encode
from schemas.keys import vessel_key
from schemas.messages import Alert
from services.aggregator.alertmanager import (
    LIFETIME_PERIODS,
    AlertmanagerSink,
    alertmanager_sinks,
    rfc3339,
    to_alertmanager,
    transitions_payload,
)
from services.aggregator.core import AggregatorCore
from services.aggregator.journal import Journal
from services.aggregator.service import run_aggregator
from services.alerting.rule import default_rules
from services.cli import build_parser
from services.settings import AggregatorSettings, load_settings
from tests.cores import estimate
from tests.waiting import wait_for

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "alertmanager" / "alertmanager.yml"
RESEND_S = 1.0  # the sinks' re-send period here (60 s in service)
FOR_S = 2.0  # vessel seconds: estimates are fed at once, not waited for


def alertmanager_bin() -> str:
    path = os.environ.get("ALERTMANAGER_BIN") or str(Path(sys.prefix) / "alertmanager" / "alertmanager")
    if not os.access(path, os.X_OK):
        pytest.fail(
            f"Alertmanager not found at {path}: GOBIN={Path(sys.prefix) / 'alertmanager'} go install "
            "github.com/prometheus/alertmanager/cmd/alertmanager@v0.31.1 (or set ALERTMANAGER_BIN)"
        )
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- an HTTP server that records what is posted to it (the webhook, or a stand-in Alertmanager)


class Recorder(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.posts: list[tuple[str, int, object]] = []  # (path, status replied, decoded body)
        self.replies: collections.deque[tuple[int, float]] = collections.deque()  # (status, delay) to give next
        self.lock = threading.Lock()
        threading.Thread(target=self.serve_forever, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def bodies(self, status: int = 200) -> list:
        with self.lock:
            return [body for _, code, body in self.posts if code == status]

    def close(self) -> None:
        self.shutdown()
        self.server_close()


class _Handler(BaseHTTPRequestHandler):
    def do_POST(self):  # noqa: N802 (http.server's name)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        server: Recorder = self.server
        with server.lock:
            status, delay = server.replies.popleft() if server.replies else (200, 0.0)
        time.sleep(delay)
        with server.lock:
            server.posts.append((self.path, status, body))
        self.send_response(status)
        self.send_header("Content-Length", "2")
        self.end_headers()
        self.wfile.write(b"{}")

    def log_message(self, *args):
        pass


@pytest.fixture
def webhook():
    r = Recorder()
    yield r
    r.close()


# --- a real Alertmanager


class Alertmanager:
    """deploy/alertmanager/alertmanager.yml with short timings and the test's webhook, on a
    free loopback port, clustering off, its storage in tmp_path."""

    def __init__(self, tmp_path: Path, webhook_url: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.storage = tmp_path / "am-data"
        self.config = tmp_path / "alertmanager.yml"
        config = yaml.safe_load(EXAMPLE.read_text())
        # repeat_interval long: a notification seen twice is a re-send that changed something
        config["route"].update(group_by=["..."], group_wait="100ms", group_interval="300ms", repeat_interval="1h")
        for route in config["route"]["routes"]:
            route.pop("repeat_interval", None)
        for receiver in config["receivers"]:
            for hook in receiver.get("webhook_configs", []):
                hook["url"] = webhook_url + "/"
        self.config.write_text(yaml.safe_dump(config))
        self.process: subprocess.Popen | None = None
        self.log = tmp_path / "alertmanager.log"

    def start(self) -> None:
        self.process = subprocess.Popen(
            [
                alertmanager_bin(),
                f"--config.file={self.config}",
                f"--storage.path={self.storage}",
                f"--web.listen-address=127.0.0.1:{self.port}",
                "--cluster.listen-address=",
                "--log.level=warn",
            ],
            stdout=subprocess.DEVNULL,
            stderr=self.log.open("ab"),
        )
        assert wait_for(self.ready, 15.0), f"Alertmanager not ready: {self.log.read_text()[-2000:]}"

    def ready(self) -> bool:
        if self.process.poll() is not None:
            raise AssertionError(f"Alertmanager exited {self.process.returncode}: {self.log.read_text()[-2000:]}")
        try:
            with urllib.request.urlopen(self.url + "/-/ready", timeout=1.0) as reply:
                return reply.status == 200
        except (urllib.error.URLError, OSError):
            return False

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)

    def alerts(self) -> list[dict]:
        """GET /api/v2/alerts: the alerts it holds that have not ended."""
        with urllib.request.urlopen(self.url + "/api/v2/alerts", timeout=2.0) as reply:
            return json.load(reply)

    def alert(self, **labels) -> dict | None:
        found = [a for a in self.alerts() if all(a["labels"].get(k) == v for k, v in labels.items())]
        assert len(found) <= 1, found
        return found[0] if found else None

    def close(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)


@pytest.fixture
def am(tmp_path, webhook):
    a = Alertmanager(tmp_path, webhook.url)
    yield a
    a.close()


# --- the aggregator's side


class Fleet:
    """The aggregator's core over a journal file; vessel time t0 + seconds fed, close to now."""

    def __init__(self, path: Path, silenced=()) -> None:
        self.path = str(path)
        self.core = AggregatorCore(Journal(self.path), default_rules(for_s=FOR_S, clear_s=FOR_S), silenced=silenced)
        self.t = {}

    def feed(self, vessel: str, port: float, seconds: float) -> list[Alert]:
        """Estimates a half second apart for ``seconds`` of vessel time, fed at once."""
        t = self.t.setdefault(vessel, time.time() - 60.0)
        out = []
        for _ in range(int(seconds / 0.5)):
            t += 0.5
            out += self.core.on_fault(estimate(t, port, vessel=vessel), time.time())
        self.t[vessel] = t
        return out

    def fault(self, vessel="v1") -> Alert:
        out = [a for a in self.feed(vessel, 0.3, FOR_S + 1.0) if a.state == "firing"]  # a warning (0.15..0.40)
        assert [(a.kind, a.side, a.level) for a in out] == [("propeller_loss", "port", "warning")]
        return out[0]

    def recover(self, vessel="v1") -> Alert:
        out = [a for a in self.feed(vessel, 0.0, FOR_S + 1.0) if a.state == "resolved"]
        assert len(out) == 1
        return out[0]

    def sink(self, url: str, **kwargs) -> AlertmanagerSink:
        kwargs = dict(resend_s=RESEND_S, timeout_s=2.0, backoff_s=(0.05, 0.4), poll_s=0.05) | kwargs
        sink = AlertmanagerSink(url, self.path, **kwargs)
        sink.start()
        return sink


@pytest.fixture
def fleet(tmp_path):
    f = Fleet(tmp_path / "alerts.sqlite", silenced=["v2"])
    sinks: list[AlertmanagerSink] = []
    f.sinks = sinks
    yield f
    for sink in sinks:
        sink.stop()
    f.core.journal.close()


def started(fleet, url, **kwargs) -> AlertmanagerSink:
    sink = fleet.sink(url, **kwargs)
    fleet.sinks.append(sink)
    return sink


PORT_WARNING = {"alertname": "propeller_loss", "vessel": "v1", "side": "port", "severity": "warning"}


def epoch(text: str) -> float:
    return datetime.datetime.fromisoformat(text).timestamp()


def notifications(webhook, **labels) -> list[str]:
    """The statuses of the webhook's notifications about the one alert with these labels."""
    out = []
    for body in webhook.bodies():
        for alert in body["alerts"]:
            if all(alert["labels"].get(k) == v for k, v in labels.items()):
                out.append(alert["status"])
    return out


# --- the mapping, pure


def alert(**kw) -> Alert:
    base = dict(
        alert_id="v1/propeller_loss/port/warning",
        vessel="v1",
        kind="propeller_loss",
        side="port",
        level="warning",
        state="firing",
        value=0.31234,
        threshold=0.15,
        t_s=1_700_000_010.0,
        since_s=1_700_000_000.0,
    )
    return Alert(**(base | kw))


def test_a_firing_alert_maps_to_labels_annotations_and_times():
    now = 1_700_000_100.0
    got = to_alertmanager(alert(), now, resend_s=60.0)
    assert got == {
        "labels": {
            "alertname": "propeller_loss",
            "vessel": "v1",
            "side": "port",
            "severity": "warning",
            "service": "propwatch",
        },
        "annotations": {
            "summary": "v1: propeller_loss port warning, value 0.312 (threshold 0.150)",
            "value": "0.312",
            "threshold": "0.150",
            "propwatch_state": "firing",
            "alert_id": "v1/propeller_loss/port/warning",
        },
        "startsAt": "2023-11-14T22:13:20.000Z",  # since_s
        "endsAt": rfc3339(now + 4 * 60.0),  # re-sent every period: never expires while it fires
    }
    assert rfc3339(1_700_000_000.25) == "2023-11-14T22:13:20.250Z"


def test_pending_is_not_sent_stale_is_active_resolved_ends_at_its_vessel_time():
    now = 1_700_000_100.0
    assert to_alertmanager(alert(state="pending"), now) is None
    stale = to_alertmanager(alert(state="stale"), now, resend_s=1.0)
    assert stale["endsAt"] == rfc3339(now + LIFETIME_PERIODS * 1.0)
    assert stale["annotations"]["propwatch_state"] == "stale"
    assert stale["annotations"]["summary"].endswith(", suspended while the vessel is offline")
    lost = to_alertmanager(
        alert(alert_id="v1/link_lost/-/warning", kind="link_lost", side=None, state="stale", value=12, threshold=10),
        now,
    )
    assert lost["labels"] == {"alertname": "link_lost", "vessel": "v1", "severity": "warning", "service": "propwatch"}
    assert lost["endsAt"] > rfc3339(now)  # active: the vessel is offline
    resolved = to_alertmanager(alert(state="resolved", since_s=1_700_000_005.0), now, started_s=1_700_000_000.0)
    assert (resolved["startsAt"], resolved["endsAt"]) == (rfc3339(1_700_000_000.0), rfc3339(1_700_000_010.0))
    # a vessel clock ahead of ours: never a start or an end in the future, never an end before the start
    ahead = to_alertmanager(alert(state="resolved", since_s=now + 50, t_s=now + 60), now)
    assert (ahead["startsAt"], ahead["endsAt"]) == (rfc3339(now), rfc3339(now))
    assert to_alertmanager(alert(since_s=now + 50), now)["startsAt"] == rfc3339(now)
    silenced = to_alertmanager(alert(silenced=True), now)
    assert silenced["labels"]["silenced"] == "true"


def test_a_resolve_is_sent_only_for_an_alert_that_was_sent_and_starts_when_it_began(tmp_path):
    journal = Journal(str(tmp_path / "j.sqlite"))
    try:
        for a in (
            alert(state="pending", since_s=100.0, t_s=100.0),
            alert(state="resolved", since_s=101.0, t_s=101.0),  # a pending that dropped: never sent
            alert(state="pending", since_s=200.0, t_s=200.0),
            alert(state="firing", since_s=200.0, t_s=210.0),
            alert(state="resolved", since_s=300.0, t_s=310.0),  # since_s: when the clearing began
        ):
            journal.append(a, 0.0)
        got = transitions_payload(journal, journal.after(0, 100), 1_700_000_000.0, 60.0)
        assert [(p["annotations"]["propwatch_state"], p["startsAt"], p["endsAt"][:19]) for p in got] == [
            ("firing", rfc3339(200.0), rfc3339(1_700_000_240.0)[:19]),
            ("resolved", rfc3339(200.0), rfc3339(310.0)[:19]),
        ]
    finally:
        journal.close()


# --- settings


def test_the_flag_the_environment_and_the_file_name_alertmanagers(tmp_path, monkeypatch):
    args = build_parser().parse_args(
        [
            "aggregator",
            "--alertmanager",
            "http://a:9093",
            "--alertmanager",
            "http://b:9093/",
            "--alertmanager-resend",
            "5",
        ]
    )
    got = load_settings(AggregatorSettings, "aggregator", None, vars(args))
    assert (got.alertmanager, got.alertmanager_resend_s) == (["http://a:9093", "http://b:9093/"], 5.0)
    sinks = alertmanager_sinks(got.alertmanager + ["http://a:9093/"], str(tmp_path / "j.sqlite"), resend_s=5.0)
    assert [(s.url, s.endpoint, s.resend_s) for s in sinks] == [
        ("http://a:9093", "http://a:9093/api/v2/alerts", 5.0),
        ("http://b:9093", "http://b:9093/api/v2/alerts", 5.0),
    ]
    assert load_settings(AggregatorSettings, "aggregator").alertmanager == []
    monkeypatch.setenv("PROPWATCH_ALERTMANAGER", "http://a:9093, https://b.example/am")
    assert load_settings(AggregatorSettings, "aggregator").alertmanager == ["http://a:9093", "https://b.example/am"]
    monkeypatch.setenv("PROPWATCH_ALERTMANAGER", "a:9093")
    with pytest.raises(ValueError, match="setting alertmanager from environment variable"):
        load_settings(AggregatorSettings, "aggregator")
    monkeypatch.delenv("PROPWATCH_ALERTMANAGER")
    path = tmp_path / "p.toml"
    path.write_text('[aggregator]\nalertmanager = ["http://c:9093"]\nalertmanager_resend_s = 30.0\n')
    got = load_settings(AggregatorSettings, "aggregator", str(path))
    assert (got.alertmanager, got.alertmanager_resend_s) == (["http://c:9093"], 30.0)


# --- the cursor, on a real SQLite file, with a stand-in Alertmanager that records the posts


def posted_states(recorder) -> list[tuple[str, str]]:
    return [(a["labels"]["vessel"], a["annotations"]["propwatch_state"]) for body in recorder.bodies() for a in body]


def test_the_cursor_survives_a_restart_and_a_new_url_starts_at_the_end(fleet):
    stand_in = Recorder()
    try:
        sink = started(fleet, stand_in.url)
        assert wait_for(lambda: sink.deliveries["resends"] >= 1, 5.0)  # it has looked at the journal
        fleet.fault("v1")
        assert wait_for(lambda: sink.deliveries["transitions"] == 2, 5.0)  # pending and firing
        sink.stop()
        fleet.sinks.remove(sink)
        last = fleet.core.journal.last_id()
        assert fleet.core.journal.delivered(stand_in.url) == last
        fleet.recover("v1")  # while no sink runs (the aggregator restarting)
        fleet.fault("v3")
        assert fleet.core.journal.last_id() == last + 3

        with stand_in.lock:
            stand_in.posts.clear()
        again = started(fleet, stand_in.url)  # a restarted aggregator: its own connection, the same file
        assert wait_for(lambda: again.deliveries["transitions"] == 3 and again.deliveries["resends"] >= 1, 5.0)
        # what the predecessor left, in journal order, then the active alerts; nothing older
        assert posted_states(stand_in)[:2] == [("v1", "resolved"), ("v3", "firing")]
        assert posted_states(stand_in)[2:] == [("v3", "firing")]  # the re-send: v1 is resolved
        assert fleet.core.journal.delivered(stand_in.url) == last + 3

        other = Recorder()  # a URL seen for the first time: no history, the active alerts
        try:
            new = started(fleet, other.url)
            assert wait_for(lambda: new.deliveries["resends"] >= 1, 5.0)
            assert new.deliveries["transitions"] == 0
            assert posted_states(other) == [("v3", "firing")]
            assert fleet.core.journal.delivered(other.url) == last + 3
        finally:
            other.close()
    finally:
        stand_in.close()


def test_a_failing_or_slow_alertmanager_is_retried_counted_and_blocks_nothing(fleet):
    stand_in = Recorder()
    try:
        stand_in.replies.extend([(503, 0.0), (503, 0.0), (200, 3.0)])  # twice unavailable, then too slow
        sink = started(fleet, stand_in.url, timeout_s=0.5)
        began = time.monotonic()
        fleet.fault("v1")
        assert time.monotonic() - began < 0.5  # the core journals at once, whatever the sink is doing
        assert wait_for(lambda: sink.failures["http_5xx"] == 2 and sink.failures["timeout"] == 1, 10.0), sink.failures
        assert wait_for(lambda: fleet.core.journal.delivered(stand_in.url) == fleet.core.journal.last_id(), 10.0)
        stand_in.replies.append((400, 0.0))  # Alertmanager took the valid ones and named the others
        fleet.recover("v1")
        assert wait_for(lambda: sink.failures["rejected"] == 1, 5.0)
        assert wait_for(lambda: fleet.core.journal.delivered(stand_in.url) == fleet.core.journal.last_id(), 5.0)
        assert len(stand_in.bodies(400)) == 1
    finally:
        stand_in.close()


# --- a real Alertmanager


def test_a_fault_notifies_firing_then_resolved_once_each(fleet, am, webhook):
    am.start()
    sink = started(fleet, am.url)
    fired = fleet.fault("v1")
    assert wait_for(lambda: notifications(webhook, **PORT_WARNING) == ["firing"], 10.0), webhook.bodies()
    held = am.alert(**PORT_WARNING)
    assert held["labels"] == PORT_WARNING | {"service": "propwatch"}
    assert held["status"]["state"] == "active"
    assert epoch(held["startsAt"]) == pytest.approx(fired.since_s, abs=1e-3)
    assert held["annotations"]["threshold"] == "0.150"
    rounds = sink.deliveries["resends"]
    assert wait_for(lambda: sink.deliveries["resends"] >= rounds + 2, 10.0)  # re-sent twice: no new notification
    assert notifications(webhook, **PORT_WARNING) == ["firing"]
    resolved = fleet.recover("v1")
    assert wait_for(lambda: notifications(webhook, **PORT_WARNING) == ["firing", "resolved"], 10.0), webhook.bodies()
    sent = [a for body in webhook.bodies() for a in body["alerts"] if a["status"] == "resolved"]
    assert epoch(sent[0]["endsAt"]) == pytest.approx(resolved.t_s, abs=1e-3)
    assert wait_for(lambda: am.alert(**PORT_WARNING) is None, 5.0)  # ended
    rounds = sink.deliveries["resends"]
    assert wait_for(lambda: sink.deliveries["resends"] >= rounds + 2, 10.0)
    assert notifications(webhook, **PORT_WARNING) == ["firing", "resolved"]  # nothing twice
    assert len(webhook.bodies()) == 2


def test_a_restarted_alertmanager_learns_the_firing_alert_again(fleet, am):
    am.start()
    sink = started(fleet, am.url)
    fleet.fault("v1")
    assert wait_for(lambda: am.alert(**PORT_WARNING), 10.0)
    am.kill()  # it keeps no alerts: a new one knows nothing of ours
    assert wait_for(lambda: sum(sink.failures.values()) >= 1, 10.0)  # a re-send found it down
    am.start()
    held = wait_for(lambda: am.alert(**PORT_WARNING), 3 * RESEND_S + 2.0)  # within a period, after the backoff
    assert held and held["status"]["state"] == "active"
    assert fleet.core.journal.last_id() == 2  # learnt from a re-send: no new transition came


def test_an_alertmanager_down_from_the_start_gets_the_alert_once_up(fleet, am, webhook):
    sink = started(fleet, am.url)  # nothing listens there yet
    fleet.fault("v1")
    assert wait_for(lambda: sink.failures["refused"] >= 2, 10.0), sink.failures
    assert fleet.core.journal.delivered(am.url) == 0  # the cursor waits
    am.start()
    held = wait_for(lambda: am.alert(**PORT_WARNING), 5.0)
    assert held and held["status"]["state"] == "active"
    assert wait_for(lambda: notifications(webhook, **PORT_WARNING) == ["firing"], 10.0), webhook.bodies()
    journal = fleet.core.journal  # the outbox tells it what is out once a second: the cursor follows
    assert wait_for(lambda: journal.delivered(am.url) == journal.last_id() == 2, 5.0), journal.delivered(am.url)


def test_stale_alerts_stay_active_under_link_lost_and_silenced_vessels_are_dropped(fleet, am, webhook):
    """The example config's inhibit rule and silenced route, in a real Alertmanager."""
    am.start()
    started(fleet, am.url)
    fleet.fault("v1")
    fleet.fault("v2")  # silenced: propwatch marks it, the example config drops it
    assert wait_for(lambda: notifications(webhook, **PORT_WARNING) == ["firing"], 10.0)
    silenced = wait_for(lambda: am.alert(vessel="v2"), 5.0)
    assert silenced["labels"]["silenced"] == "true" and [r["name"] for r in silenced["receivers"]] == ["drop"]

    out = fleet.core.on_alive("v1", False, time.time())  # the vessel's link goes
    assert sorted((a.kind, a.state) for a in out) == [("link_lost", "stale"), ("propeller_loss", "stale")]
    lost = wait_for(lambda: am.alert(alertname="link_lost", vessel="v1"), 5.0)
    assert lost["status"]["state"] == "active" and lost["labels"]["severity"] == "warning"
    suspended = wait_for(
        lambda: (a := am.alert(**PORT_WARNING)) and a["status"]["state"] == "suppressed" and a, 5.0
    )  # still there, not resolved: inhibited by link_lost
    assert suspended["status"]["inhibitedBy"] and suspended["annotations"]["propwatch_state"] == "stale"
    assert wait_for(lambda: notifications(webhook, alertname="link_lost") == ["firing"], 10.0)

    fleet.core.on_fix_arrival("v1", time.time())  # back
    assert wait_for(lambda: am.alert(alertname="link_lost", vessel="v1") is None, 5.0)
    back = wait_for(lambda: (a := am.alert(**PORT_WARNING)) and a["status"]["state"] == "active" and a, 5.0)
    assert back["annotations"]["propwatch_state"] == "firing"
    assert wait_for(lambda: notifications(webhook, alertname="link_lost") == ["firing", "resolved"], 10.0)
    assert notifications(webhook, **PORT_WARNING) == ["firing"]  # the same alert all along: not raised again
    assert notifications(webhook, vessel="v2") == []  # dropped, while v1's were notified


def test_the_aggregator_loop_starts_its_sinks_and_stops_them_with_it(net, fleet):
    """run_aggregator on a router (tests/conftest.py's net), estimates over Zenoh: the sink runs
    beside the loop and ends with it."""
    stand_in = Recorder()
    try:
        sink = AlertmanagerSink(stand_in.url, fleet.path, resend_s=RESEND_S, poll_s=0.05)
        handle = net.start(run_aggregator, fleet.core, sinks=[sink])
        publisher, t = net.session(), time.time() - 60.0

        def fired():  # one estimate a call, until the alert has reached the sink's Alertmanager
            nonlocal t
            t += 0.5
            publisher.put(vessel_key("v1", "fault"), encode(estimate(t, 0.3), JSON), encoding=zenoh.Encoding(JSON))
            return ("v1", "firing") in posted_states(stand_in)

        assert wait_for(fired, 10.0)
        assert sink.is_alive()
        net.stop(handle)
        assert not sink.is_alive()
    finally:
        stand_in.close()
