"""tools/bench_aggregator.py at a tiny size, so it keeps working: real router, publisher,
aggregator (and two shards of it) and alert subscriber; the figures are checked for sense, never
for speed."""

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "tools" / "bench_aggregator.py"
KEYS = {
    "offered_msgs_per_s",
    "processed_msgs_per_s",
    "lost_msgs",
    "aggregator_cpu_us_per_msg",
    "core_us_per_msg",
    "journal",
    "alert_latency_ms",
    "rss_mb",
    "load",
    "status_query",
}


def bench(*args) -> dict:
    done = subprocess.run(
        [sys.executable, str(BENCH), "--vessels", "40", "--duration", "6", "--crossing", "0.25", *args, "--json"],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=BENCH.parents[1],
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_two_shards_take_every_message_journal_the_transitions_and_time_the_alerts():
    got = bench("--shards", "2")
    assert KEYS <= set(got)
    assert got["offered_msgs"] == 2 * 40 * 6 and got["lost_msgs"] == 0
    assert got["journal"]["transitions_total"] > 0 and got["alerts_timed"] > 0 and got["alerts_missing"] == 0
    assert got["alert_latency_ms"]["p50"] > 0
    assert got["status_query"] == {**got["status_query"], "replies": 2, "vessels": 40}
    assert [s["msgs_per_s"] > 0 for s in got["per_shard"]] == [True, True]
