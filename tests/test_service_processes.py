"""The services as processes, as an operator runs them: `propwatch vessel | estimator |
aggregator | status | alerts` against a router, and a clean exit on SIGTERM."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from services.commands import query_status
from services.runtime import free_tcp_endpoint, zenoh_config
from tests.waiting import shore_up, wait_for

PROPWATCH = shutil.which("propwatch") or str(Path(sys.executable).parent / "propwatch")


def start(*args):
    return subprocess.Popen([PROPWATCH, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run(*args, timeout=60):
    return subprocess.run([PROPWATCH, *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def router():
    endpoint = free_tcp_endpoint()
    with zenoh.open(zenoh_config(mode="router", listen=[endpoint], connect=[])):
        yield endpoint


def test_operator_commands_and_a_clean_sigterm(router, tmp_path):
    journal = tmp_path / "alerts.sqlite"
    watch = zenoh.open(zenoh_config(connect=[router]))
    services = [
        start("aggregator", "--connect", router, "--journal", journal, "--log-format", "json"),
        start("estimator", "--connect", router, "--id", "w1", "--step-period", "0.02"),  # a slower step, the same alert
    ]
    try:
        assert shore_up(watch, ["w1"])  # both up, their subscriptions in the router
        vessel = start(
            "vessel",
            "--connect",
            router,
            "--id",
            "otter-9",
            "--source",
            "sim:",
            "--duration",
            "300",
            "--fault",
            "port:0.3@30",
            "--speed",
            "10",
            "--scenario",
            "straight",
        )
        services.append(vessel)

        def fired():  # the alert fires while the vessel is still sailing
            status = query_status(watch, 0.5)
            return status is not None and any(a.state == "firing" for v in status.vessels for a in v.alerts)

        assert wait_for(fired, 45.0, 0.2)  # the vessel simulates its 300 s voyage (batched code) first
        status = run("status", "--connect", router, "--json")
        assert status.returncode == 0 and any(
            a["state"] == "firing" for a in json.loads(status.stdout)["vessels"][0]["alerts"]
        )
        table = run("status", "--connect", router)
        assert table.returncode == 0, table.stderr
        assert "otter-9" in table.stdout and "propeller_loss port warning (firing)" in table.stdout
        alerts = run("alerts", "--journal", journal, "--json")
        transitions = [(a["vessel"], a["kind"], a["side"], a["state"]) for a in json.loads(alerts.stdout)]
        assert ("otter-9", "propeller_loss", "port", "firing") in transitions
        assert "otter-9" in run("alerts", "--journal", journal, "--vessel", "otter-9").stdout
    finally:
        watch.close()
        for process in services:
            process.send_signal(signal.SIGTERM)
        for process in services:
            try:
                assert process.wait(timeout=5) == 0  # closed its session and left
            finally:
                process.kill()
    assert '"msg": "aggregator down' in services[0].stderr.read()
    # the vessel agent stopped mid-voyage (60 s of it at 10x: the SIGTERM must not meet its own
    # shutdown after a voyage that ended, where the default action is back: -15 under load), cleanly
    assert services[2].returncode == 0


def test_status_without_an_aggregator_exits_2(router):
    done = run("status", "--connect", router, "--timeout", "1")
    assert done.returncode == 2 and "no aggregator answered" in done.stderr


def test_a_vessel_agent_on_a_live_nmea_tcp_receiver(router):
    import socket
    import threading

    from schemas.codec import decode
    from schemas.messages import GnssFix

    log = (Path(__file__).parent / "data" / "nmea" / "signalk-gps.log").read_bytes().splitlines()[:400]
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(20)

    def serve():  # a receiver: NMEA lines as they come, ten per 50 ms
        try:
            conn, _ = server.accept()
        except OSError:
            return
        with conn:
            try:
                for i in range(0, len(log), 10):
                    conn.sendall(b"\r\n".join(log[i : i + 10]) + b"\r\n")
                    time.sleep(0.05)  # the scenario: a receiver's pace
            except OSError:  # the agent hung up: it was told to stop before the log ended
                return
            time.sleep(30)  # stays connected and silent until the agent is told to stop

    threading.Thread(target=serve, daemon=True).start()
    with zenoh.open(zenoh_config(connect=[router])) as watch:
        fixes = watch.declare_subscriber("fleet/live-1/gnss", zenoh.handlers.FifoChannel(10000))
        agent = start(
            "vessel", "--connect", router, "--id", "live-1", "--source", f"nmea-tcp:127.0.0.1:{server.getsockname()[1]}"
        )
        try:
            got = []
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and len(got) < 50:
                sample = fixes.try_recv()
                if sample is None:
                    time.sleep(0.05)  # a poll of the subscriber: a bounded wait already
                    continue
                got.append(decode(sample.payload.to_bytes(), str(sample.encoding), GnssFix))
            assert len(got) >= 50
            assert all(b.t_s > a.t_s for a, b in zip(got, got[1:]))
            assert [f.seq for f in got[:3]] == [0, 1, 2]
        finally:
            agent.send_signal(signal.SIGTERM)
            try:
                assert agent.wait(timeout=5) == 0  # stops although the receiver is silent
            finally:
                agent.kill()
                server.close()
