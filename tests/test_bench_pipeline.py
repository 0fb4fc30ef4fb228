"""tools/bench_pipeline.py at a tiny size, so it keeps working: real router, publishers,
estimator workers and subscriber; the figures are checked for sense, never for speed."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas.codec import JSON, MSGPACK, decode
from schemas.messages import GnssFix, PropulsionCommand
from tools import loadgen

BENCH = Path(__file__).resolve().parents[1] / "tools" / "bench_pipeline.py"
KEYS = {
    "offered_fixes_per_s",
    "processed_fixes_per_s",
    "lost_fixes",
    "latency_ms",
    "raw_zenoh_msgs_per_s",
    "receive_cpu_us_per_message",
    "ratio_to_raw",
    "worker_cpu_s",
    "worker_cpu_us_per_fix",
    "core_us_per_fix",
    "rss_mb",
    "rss_per_vessel_kb",
    "processed_over_offered",
    "generator_cpu_s",
    "generator_cpu_us_per_message",
    "generator_lag_ms",
    "load_average",
}


def bench(*args) -> dict:
    done = subprocess.run(
        [sys.executable, str(BENCH), "--vessels", "20", "--rate", "2", "--duration", "3", *args, "--json"],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=BENCH.parents[1],
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_two_workers_share_the_fleet_lose_nothing_and_one_takes_over():
    got = bench("--workers", "2", "--estimate-every-fix")
    assert KEYS <= set(got)
    assert got["offered_fixes_per_s"] > 0 and got["processed_fixes_per_s"] > 0 and got["raw_zenoh_msgs_per_s"] > 0
    assert got["lost_fixes"] == 0 and got["lost_by_seq"] == 0 and got["refused_fixes"] == 0
    assert got["duplicates"] == 0
    assert set(got["shares"]) == {"w0", "w1"} and all(0 < s < 1 for s in got["shares"].values())
    assert abs(sum(got["shares"].values()) - 1.0) < 0.01
    assert got["offered_fixes"] == got["estimates"] > 0  # an estimate per fix, every one reached the subscriber
    latency = got["latency_ms"]
    assert 0 < latency["p50"] <= latency["p99"] <= latency["max"]
    assert got["moved_vessels"] > 0 and got["not_taken_over"] == 0 and got["takeover_s"] > 0
    assert (
        set(got["worker_cpu_s"]) == set(got["rss_mb"]) == {"w0", "w1"}
        and got["worker_cpu_us_per_fix"] > 0 < got["core_us_per_fix"]
    )


def test_a_few_hundred_vessels_report_the_generator_and_are_dated_by_the_schedule():
    got = bench("--vessels", "300", "--rate", "5", "--duration", "2")
    assert KEYS <= set(got)
    assert got["generator_cpu_s"] > 0 and got["generator_cpu_us_per_message"] > 0 and got["generator_rss_mb"] > 0
    assert 0 <= got["processed_over_offered"] <= 1
    lag = got["generator_lag_ms"]
    assert 0 <= lag["p50"] <= lag["p99"] <= lag["max"]
    assert got["estimates"] > 0 and got["estimates_off_schedule"] == 0  # latency is from the planned t_s
    assert len(got["load_average"]["start"]) == len(got["load_average"]["end"]) == 3
    assert got["raw_offered_msgs_per_s"] > 0 and got["ratio_to_raw"] > 0
    assert got["receive_cpu_us_per_message"] > 0  # every message was received and its CPU counted


@pytest.mark.parametrize("encoding", [JSON, MSGPACK])
def test_encoded_blocks_decode_to_the_scheduled_messages(encoding):
    plan = loadgen.Plan(first=7, vessels=3, rate_hz=2.0, periods=4, t0=1000.0, seq0=10, encoding=encoding)
    commands, fixes = loadgen.encode_block(plan, 2, 9, loadgen.leg(plan.first, plan.vessels))
    for k, command, fix in zip(range(2, 9), commands, fixes):
        got_fix, got_command = decode(fix, encoding, GnssFix), decode(command, encoding, PropulsionCommand)
        assert got_fix.t_s == plan.due(k) == 1000.0 + k / 6.0
        assert got_fix.seq == got_command.seq == 10 + k // 3
        assert got_command.t_s == got_fix.t_s - loadgen.COMMAND_LEAD_S
        assert plan.message_of(7 + k % 3, got_fix.seq) == k


class Recorder:
    """A session that keeps what is put, and when."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes, float]] = []

    def put(self, key, payload, encoding) -> None:
        self.puts.append((str(key), payload, time.time()))


# all encoded before t0; or 50 ahead in blocks of 16, topped up between the bursts
@pytest.mark.parametrize("ahead, block", [(loadgen.AHEAD_FIXES, loadgen.BLOCK), (50, 16)])
def test_the_sender_puts_each_fix_in_order_not_before_its_time(ahead, block, monkeypatch):
    monkeypatch.setattr(loadgen, "AHEAD_FIXES", ahead)
    monkeypatch.setattr(loadgen, "BLOCK", block)
    names = [f"v{i}" for i in range(40)]
    plan = loadgen.Plan(0, len(names), 20.0, 3, time.time() + 0.05, 0, JSON)
    session = Recorder()
    report = loadgen.generate(session, names, plan)
    assert report["sent"] == plan.messages == len(report["lags_s"])
    fixes = [(key, decode(payload, JSON, GnssFix), at) for key, payload, at in session.puts if key.endswith("gnss")]
    assert [key for key, _, _ in fixes] == [f"fleet/{names[k % 40]}/gnss" for k in range(plan.messages)]
    assert [fix.t_s for _, fix, _ in fixes] == [plan.due(k) for k in range(plan.messages)]
    assert all(at >= fix.t_s - 1e-6 for _, fix, at in fixes)  # the clock's float at 1.7e9 s: 0.24 us
    assert report["lags_s"].min() >= -1e-6 and report["cpu_s"] > 0
