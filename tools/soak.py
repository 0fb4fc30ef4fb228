"""Soak: a fleet through one estimator worker for a long time, sampled (issue 8).

    python tools/soak.py --vessels 1000 --rate 1 --duration 600 [--sample-every 10] --json

The same pieces as tools/bench_pipeline.py (an in-process router, publisher processes, a real
estimator worker); every --sample-every seconds the worker's own WorkerStats (its queryable
propwatch/workers/<id>) and the fixes offered so far by the publishers' schedule give a sample:
rss_mb, fixes processed, backlog (offered - processed: the fixes queued in the transport and the
worker, the queue depth that matters), lost_by_seq. Prints one JSON object: the samples and a
summary: RSS growth over the second half of the run (MB an hour, a least-squares slope: a leak
shows there, after the warm-up), the largest backlog, and the fixes lost once the publishers
stop and the worker has caught up.
"""

import argparse
import json
import multiprocessing
import os
import platform
import time

import numpy as np
import zenoh
from bench_pipeline import (
    DRAIN_S,
    _all_up,
    _config,
    _join_publishers,
    _start_publishers,
    _vessels,
    _wait,
    estimate,
    query_stats,
    stats_of,
)

from schemas.codec import JSON
from services.estimator.limits import STEP_PERIOD_S
from services.runtime import free_tcp_endpoint


def _rss_growth_mb_per_h(samples: list[dict]) -> float | None:
    late = samples[len(samples) // 2 :]
    if len(late) < 2:
        return None
    t = np.array([s["t_s"] for s in late])
    rss = np.array([s["rss_mb"] for s in late])
    return round(float(np.polyfit(t, rss, 1)[0]) * 3600.0, 2)


def run(args) -> dict:
    ctx = multiprocessing.get_context("spawn")  # a forked child of a Zenoh process gets nothing
    endpoint = free_tcp_endpoint()
    names = _vessels(args.vessels)
    samples: list[dict] = []
    with zenoh.open(_config(endpoint, args.lease, mode="router")), zenoh.open(_config(endpoint, args.lease)) as session:
        stop = ctx.Event()
        worker = ctx.Process(target=estimate, args=(endpoint, args.lease, "soak", 1.0, STEP_PERIOD_S, stop))
        worker.start()
        try:
            if not _wait(lambda: _all_up(query_stats(session), 1), 60.0):
                raise RuntimeError("the worker did not come up")
            procs, done, start_wall = _start_publishers(ctx, endpoint, args, names, args.duration, args.rate)
            time.sleep(max(0.0, start_wall - time.time()))
            while (elapsed := time.time() - start_wall) < args.duration:
                stats = stats_of(session, 1)["soak"]
                due = int(elapsed * args.rate * args.vessels)  # the publishers' schedule
                samples.append(
                    {
                        "t_s": round(elapsed, 2),
                        "rss_mb": stats.rss_mb,
                        "processed": stats.fixes_processed,
                        "backlog": max(0, due - stats.fixes_processed),
                        "lost_by_seq": stats.lost_by_seq,
                        "cpu_s": round(stats.cpu_s, 2),
                    }
                )
                time.sleep(max(0.0, args.sample_every - (time.time() - start_wall - elapsed)))
            offered, _ = _join_publishers(procs, done)
            processed = lambda: stats_of(session, 1)["soak"].fixes_processed  # noqa: E731
            _wait(lambda: processed() >= offered, DRAIN_S, poll_s=1.0)
            final = stats_of(session, 1)["soak"]
        finally:
            stop.set()
            worker.join(timeout=15)
            if worker.is_alive():
                worker.kill()
    return {
        "vessels": args.vessels,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "offered_fixes": offered,
        "processed_fixes": final.fixes_processed,
        "lost_fixes": offered - final.fixes_processed,
        "lost_by_seq": final.lost_by_seq,
        "refused_fixes": final.fixes_refused,
        "rss_mb_first": samples[0]["rss_mb"] if samples else None,
        "rss_mb_last": final.rss_mb,
        "rss_growth_mb_per_h": _rss_growth_mb_per_h(samples),
        "max_backlog": max((s["backlog"] for s in samples), default=None),
        "samples": samples,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vessels", type=int, default=1000)
    parser.add_argument("--rate", type=float, default=1.0, help="fixes (and commands) per vessel per second")
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--sample-every", type=float, default=10.0, help="seconds between samples")
    parser.add_argument("--publishers", type=int, default=1)
    parser.add_argument("--lease", type=float, default=10.0, help="Zenoh lease, s")
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    args = parser.parse_args()
    args.encoding = JSON
    print(json.dumps(run(args), indent=2))


if __name__ == "__main__":
    main()
