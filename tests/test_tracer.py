"""The tracer: real recordings written, read back and checked."""

import collections
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import zenoh

from schemas.keys import all_vessels
from schemas.messages import FaultEstimate
from services.aggregator.core import AggregatorCore
from services.aggregator.journal import Journal
from services.aggregator.service import run_aggregator
from services.estimator.core import EstimatorCore
from services.estimator.service import run_estimator
from services.tracer.service import recording, run_tracer
from services.twin.scenarios import parse_fault, straight_path
from services.twin.simulator import SimConfig
from services.vessel.agent import run_vessel
from services.vessel.sources import open_source
from tests.test_services import Net, collect, wait_for

BIN = Path(sys.executable).parent
PROPWATCH = shutil.which("propwatch") or str(BIN / "propwatch")
RERUN = shutil.which("rerun") or str(BIN / "rerun")


def read_rrd(path):
    """{entity path: [(vessel time, {component column: value})]} from every chunk of the file;
    static rows (styles, the hull) are left out: they have no vessel time."""
    rows = collections.defaultdict(list)
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = batch.column("vessel_time").to_pylist() if "vessel_time" in names else [None] * batch.num_rows
        data = {n: batch.column(n).to_pylist() for n in names if ":" in n}
        for i, t in enumerate(times):
            if t is not None:
                rows[chunk.entity_path].append((t, {n: values[i] for n, values in data.items()}))
    return rows


def seconds(t):
    return t.timestamp() if hasattr(t, "timestamp") else t / 1e9


@pytest.fixture(scope="module", autouse=True)
def no_viewer_analytics():
    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=30)


@pytest.fixture
def net():
    n = Net()
    yield n
    n.close()


def test_a_fault_run_recorded_by_the_tracer_holds_every_published_estimate(net, tmp_path):
    path = tmp_path / "fleet.rrd"
    watch = net.session()
    faults = collect(watch, all_vessels("fault"), FaultEstimate)
    net.start(run_estimator, EstimatorCore("w1"))
    net.start(run_aggregator, AggregatorCore(Journal(str(tmp_path / "j.sqlite"))))
    tracer = net.start(run_tracer, recording(save=str(path)))
    time.sleep(1.0)
    config = SimConfig(straight_path(), duration_s=120.0, faults=[parse_fault("port:0.3@40")], seed=2)
    net.start(run_vessel, "otter-3", open_source("sim:", config), speed=20.0, linger=True)
    assert wait_for(lambda: len(faults()) >= 115, 30.0)
    time.sleep(1.5)
    net.stop(tracer)
    rows = read_rrd(path)
    base = "/vessels/otter-3"
    for entity in ("track", "sog", "cog", "body", "body/port_propeller", "loss/port", "loss/stbd",
                   "loss/port_band/upper", "loss/threshold_warning", "loss/threshold_critical", "excitation/port", "alerts"):  # fmt: skip
        assert rows[f"{base}/{entity}"], entity
    static = {c.entity_path for c in rr.chunk.RrdReader(str(path)).stream() if c.is_static}
    assert f"{base}/body/hull" in static
    assert len(rows[f"{base}/sog"]) == 600  # one per fix
    published = sorted((f.t_s, f.port_loss) for f in faults())
    recorded = sorted((seconds(t), v["Scalars:scalars"][0]) for t, v in rows[f"{base}/loss/port"])
    assert len(recorded) == len(published)
    np.testing.assert_allclose([v for _, v in recorded], [v for _, v in published], rtol=0, atol=1e-12)
    np.testing.assert_allclose([t for t, _ in recorded], [t for t, _ in published], rtol=0, atol=1e-6)
    texts = [v["TextLog:text"] for _, v in rows["/alerts"]]
    assert any("warning propeller_loss port firing" in str(t) for t in texts), texts


def test_analyze_writes_the_same_entities_for_an_offline_log(tmp_path):
    log = tmp_path / "run.csv"
    assert subprocess.run([PROPWATCH, "simulate", "--duration", "60", "--seed", "4", "--out", log], capture_output=True, timeout=60).returncode == 0
    done = subprocess.run([PROPWATCH, "analyze", log, "--rrd", tmp_path / "run.rrd", "--vessel", "v9"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    rows = read_rrd(tmp_path / "run.rrd")
    assert len(rows["/vessels/v9/loss/port"]) == 300 and len(rows["/vessels/v9/sog"]) == 300


def test_the_demo_recording_verifies(tmp_path):
    path = tmp_path / "demo.rrd"
    done = subprocess.run([PROPWATCH, "demo", "--vessels", "2", "--duration", "40", "--speed", "20", "--rrd", path],
                          capture_output=True, text=True, timeout=180)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"recording: {path}" in done.stdout
    verify = subprocess.run([RERUN, "rrd", "verify", path], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0 and "verified without error" in verify.stdout + verify.stderr


def test_live_mode_streams_to_a_headless_viewer_over_grpc(net, tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = tmp_path / "live.rrd"
    viewer = subprocess.Popen([RERUN, "--save", path, "--port", str(port), "--bind", "127.0.0.1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        time.sleep(2.0)
        tracer = net.start(run_tracer, recording(connect=f"rerun+http://127.0.0.1:{port}/proxy"))
        time.sleep(1.0)
        config = SimConfig(straight_path(), duration_s=20.0, seed=5)
        net.start(run_vessel, "live-1", open_source("sim:", config), speed=0.0, linger=True)
        time.sleep(3.0)
        net.stop(tracer)
        time.sleep(1.0)
    finally:
        viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(timeout=15)
        except subprocess.TimeoutExpired:
            viewer.kill()
    rows = read_rrd(path)
    assert len(rows["/vessels/live-1/sog"]) == 100
    assert rows["/vessels/live-1/track"]


def test_the_tracer_survives_bad_messages(net, tmp_path):
    import math

    import msgspec

    from schemas.codec import JSON, MSGPACK, encode
    from schemas.messages import GnssFix

    path = tmp_path / "bad.rrd"
    tracer = net.start(run_tracer, recording(save=str(path)))
    sender = net.session()
    time.sleep(1.0)
    good = GnssFix(t_s=1000.0, lat_deg=63.43, lon_deg=10.40, sog_mps=1.5, cog_deg=45.0)
    for payload, encoding in [(b"\x00garbage", JSON), (b'{"t_s": 1}', JSON), (encode(msgspec.structs.replace(good, lat_deg=math.nan), MSGPACK), MSGPACK)]:
        sender.put("fleet/x/gnss", payload, encoding=zenoh.Encoding(encoding))
    sender.put("fleet/x/fault", b"[1, 2, 3]", encoding=zenoh.Encoding(JSON))
    sender.put("fleet/x/gnss", encode(msgspec.structs.replace(good, lat_deg=90.0), JSON), encoding=zenoh.Encoding(JSON))
    for k in range(5):
        sender.put("fleet/x/gnss", encode(msgspec.structs.replace(good, t_s=1000.0 + k), JSON), encoding=zenoh.Encoding(JSON))
    time.sleep(1.5)
    net.stop(tracer)
    rows = read_rrd(path)
    assert len(rows["/vessels/x/sog"]) == 5  # the good ones, and only those
