"""The whole estimator pipeline over real Zenoh: fixes in, estimates out (issue 7).

    python tools/bench_pipeline.py --vessels V --rate R --duration S [--workers N]
        [--estimate-every-fix] [--publishers P] [--takeover kill|freeze] [--lease S] --json

An in-process router; P publisher processes (spawn) emitting V vessels' PropulsionCommand and
GnssFix at R Hz each, spread evenly over each period, encoded before the window and put on a
schedule known in advance, in bursts (tools/loadgen.py: a fix's t_s is its planned put time,
seq counting up); N estimator worker processes running the real EstimatorCore + run_estimator;
a measuring subscriber on fleet/*/fault in this process. Prints one JSON object:

- offered_fixes_per_s: fixes put per second over the publishing window;
- processed_fixes_per_s: from the workers' own counters (their queryable propwatch/workers/<id>),
  over the same window; lost_fixes: fixes offered and never processed (each fix has a seq, so
  that is what their seq gaps plus the tail would count; lost_by_seq is the workers' own gap count);
  processed_over_offered: the fixes processed by the time the publishers stopped, over those offered;
- generator_cpu_s (user + system of the publisher processes over the window, Zenoh's threads
  too), generator_cpu_us_per_message (a message: a command or a fix), generator_cores (CPU
  seconds a second); generator_lag_ms {p50, p99, max}: each fix's put time behind its planned
  time; generator_encode_cpu_s, what the encoding ahead cost before the window, and
  generator_encoded_before_start_s, how early it was done (negative: late, and lag shows it);
  generator_rss_mb: the largest publisher's peak RSS; router_process_cpu_s: this process's CPU
  over the window (the router, the measuring subscriber, the stats queries); cpu_by_thread_s:
  that window's CPU by thread name (Linux /proc) for the generator, this process and each worker;
- latency_ms {p50, p99, max}: fix's planned put (its t_s) -> receipt of the FaultEstimate that
  includes it (its t_s is that fix's; estimates_off_schedule counts those whose t_s is not a
  planned time, 0); with --estimate-every-fix every fix has one, otherwise one a vessel second;
  latency_ms_steady: the same without each vessel's first estimate, which waits for the twins
  the worker starts at the same moment (~90 us each: 2 000 vessels stall a step ~0.2 s);
- core_us_per_fix: the workers' logic alone, without Zenoh: the same messages fed to one
  EstimatorCore in this process, a whole round of the fleet a step (the best case for batching);
- raw_zenoh_msgs_per_s: the same encoded payloads, publishers unpaced, into the same number of
  receiver processes that only count (the denominator); raw_offered_msgs_per_s: what those
  publishers put; ratio_to_raw: processed fixes over the raw fixes per second (each fix travels
  with one command in both); receive_cpu_us_per_message: the CPU (all threads) a message of one
  receiver taking the paced load through the worker's own subscribers and unpacking, stepping
  every --batch-ms, and doing nothing else, the floor under worker_cpu_us_per_fix (a fix comes
  with a command: two messages);
- load_average {start, end}: os.getloadavg(), what else the machine was running;
- worker_cpu_s, rss_mb (per worker), rss_per_vessel_kb: resident growth from the idle worker;
  worker_cpu_us_per_fix: the workers' CPU (all their threads, Zenoh's too) per processed fix, so
  1e6 / it is what one worker would take on a core of its own (here the publishers, the router
  and the measuring subscriber share the same cores);
- with N >= 2: shares (each worker's part of the processed fixes), duplicates (fixes estimated
  by two workers; needs --estimate-every-fix), and a take-over: another burst of load, one
  worker killed (or frozen: SIGSTOP, which only the lease reveals) after 1 s, and takeover_s,
  the time until the survivors publish estimates for every vessel it had.
"""

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import platform
import resource
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's own packages, tools too

from schemas.codec import JSON, MSGPACK, decode  # noqa: E402
from schemas.keys import WORKERS, all_vessels, vessel_key  # noqa: E402
from schemas.messages import FaultEstimate, WorkerStats  # noqa: E402
from services.estimator.limits import STEP_PERIOD_S  # noqa: E402
from services.estimator.service import samples_of, subscribe_vessels  # noqa: E402
from services.runtime import drain, free_tcp_endpoint, zenoh_config  # noqa: E402
from tools import loadgen, machine  # noqa: E402

DRAIN_S = 120.0  # after the publishers stop, how long the workers may take to catch up


def _config(endpoint: str, lease_s: float, mode: str = "client") -> zenoh.Config:
    config = zenoh_config(
        mode=mode, connect=[] if mode == "router" else [endpoint], listen=[endpoint] if mode == "router" else None
    )
    config.insert_json5("transport/link/tx/lease", str(int(lease_s * 1000)))
    return config


def _vessels(count: int) -> list[str]:
    return [f"b{i:05d}" for i in range(count)]


def measure_core(args, names, rounds: int = 6) -> float:
    """Microseconds a fix of the workers' logic alone: the same messages fed to one
    EstimatorCore in this process, no Zenoh, a round (a command and a fix of every vessel) per
    step; the first round, which starts the twins, is not counted."""
    from services.estimator.core import EstimatorCore

    core = EstimatorCore("direct", publish_period_s=0.0 if args.estimate_every_fix else 1.0)
    n, enc = len(names), args.encoding
    plan = loadgen.Plan(0, n, args.rate, rounds, 1000.0, 0, enc)
    course = loadgen.leg(0, n)
    command_keys = [vessel_key(v, "propulsion") for v in names]
    fix_keys = [vessel_key(v, "gnss") for v in names]
    spent = 0.0
    for r in range(rounds):
        commands, fixes = loadgen.encode_block(plan, r * n, (r + 1) * n, course)
        t = plan.due((r + 1) * n - 1)
        start = time.perf_counter()
        core.ingest_commands([(k, c, enc) for k, c in zip(command_keys, commands)], t)
        core.ingest_fixes([(k, f, enc) for k, f in zip(fix_keys, fixes)], t)
        core.step(t)
        spent += (time.perf_counter() - start) if r else 0.0
    return 1e6 * spent / ((rounds - 1) * n)


def publish(endpoint, lease_s, names, ready, go, unpaced_s, done) -> None:
    """One publisher process: its vessels' load on the Plan ``go`` brings, on schedule or
    unpaced for unpaced_s (tools/loadgen.py); reports loadgen.generate's figures."""
    with zenoh.open(_config(endpoint, lease_s)) as session:
        ready.set()
        done.put(loadgen.generate(session, names, go.get(), unpaced_s))


def estimate(endpoint, lease_s, worker, publish_period_s, batch_s, stop) -> None:
    """A worker process, stopped by the multiprocessing event ``stop``. Its loop waits on a
    threading.Event, as the service's does (services/runtime.py stop_on_signals): waiting on the
    multiprocessing one at every step cost the worker 13 % of its CPU at 2 000 fixes/s (py-spy)."""
    from services.estimator.core import EstimatorCore
    from services.estimator.service import run_estimator

    local = threading.Event()
    threading.Thread(target=lambda: (stop.wait(), local.set()), daemon=True).start()
    with zenoh.open(_config(endpoint, lease_s)) as session:
        run_estimator(session, EstimatorCore(worker, publish_period_s=publish_period_s), local, batch_s=batch_s)


def count_raw(endpoint, lease_s, stop, ready, done, step_s: float | None = None) -> None:
    """What a worker receives, counted and dropped: the transport alone. With ``step_s``: as a
    worker stepping every step_s takes it, through its own subscribers and unpacking
    (services/estimator/service.py), which is what a worker spends before any logic. Reports
    (messages, first and last arrival wall s, the process's CPU s, Zenoh's threads too, from the
    first message to the last)."""
    as_worker = step_s is not None
    with zenoh.open(_config(endpoint, lease_s)) as session:
        if as_worker:
            channels, take = subscribe_vessels(session), samples_of
        else:
            fifo = zenoh.handlers.FifoChannel
            channels = [session.declare_subscriber(all_vessels(t), fifo(200000)) for t in ("gnss", "propulsion")]
            take = lambda channel: list(drain(channel))  # noqa: E731
        ready.set()
        got, first, last, cpu_first, cpu_last = 0, None, None, 0.0, 0.0
        while not stop.is_set():
            n = sum(len(take(ch)) for ch in channels)
            if n:
                last, cpu_last = time.time(), _process_cpu_s()
                if first is None:  # the CPU from the first batch on: what came before it is setup
                    first, cpu_first = last, cpu_last
                else:
                    got += n
            if as_worker or not n:  # a worker waits a step period between its batches
                time.sleep(step_s if as_worker else 0.001)
    done.put((got, first, last, cpu_last - cpu_first))


class Watch:
    """The measuring subscriber: every FaultEstimate's latency, who estimated what, and when."""

    def __init__(self, session: zenoh.Session) -> None:
        self.channel = session.declare_subscriber(all_vessels("fault"), zenoh.handlers.FifoChannel(1_000_000))
        self.latency_s: list[float] = []
        self.steady_s: list[float] = []  # the same without each vessel's first estimate (its twin's start)
        self.by_fix: dict[tuple[str, int], set[str]] = {}  # (vessel, seq) -> workers that estimated it
        self.fix_times: list[tuple[str, int, float]] = []  # (vessel, seq, t_s) of every estimate
        self.worker_of: dict[str, str] = {}  # vessel -> the worker of its latest estimate
        self.first_from: dict[tuple[str, str], float] = {}  # (vessel, worker) -> first receipt after mark
        self.mark = math.inf
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            samples = list(drain(self.channel))
            now = time.time()
            if not samples:
                time.sleep(0.0005)
                continue
            with self.lock:
                for sample in samples:
                    est = decode(sample.payload.to_bytes(), str(sample.encoding), FaultEstimate)
                    self.latency_s.append(now - est.t_s)
                    if est.vessel in self.worker_of:
                        self.steady_s.append(now - est.t_s)
                    self.worker_of[est.vessel] = est.worker
                    if est.seq is not None:
                        self.by_fix.setdefault((est.vessel, est.seq), set()).add(est.worker)
                        self.fix_times.append((est.vessel, est.seq, est.t_s))
                    if now >= self.mark:
                        self.first_from.setdefault((est.vessel, est.worker), now)

    def close(self) -> None:
        self.stop.set()
        self.thread.join()


def query_stats(session: zenoh.Session, timeout_s: float = 30.0) -> dict[str, WorkerStats]:
    """Every live worker's WorkerStats (a busy worker answers after its current step)."""
    out = {}
    for reply in session.get(f"{WORKERS}/*", timeout=timeout_s):
        if reply.ok is not None:
            stats = decode(reply.ok.payload.to_bytes(), str(reply.ok.encoding), WorkerStats)
            out[stats.worker] = stats
    return out


def stats_of(session: zenoh.Session, n: int) -> dict[str, WorkerStats]:
    """All n workers' stats (asked again while one is too busy to answer in time)."""
    got = _wait(lambda: s if len(s := query_stats(session)) >= n else None, 180.0, poll_s=0.0)
    if not got:
        raise RuntimeError(f"fewer than {n} workers answered")
    return got


def _all_up(stats: dict[str, WorkerStats], n: int) -> dict[str, WorkerStats] | None:
    """The stats, once every worker answers and sees all the others."""
    return stats if len(stats) == n and all(len(x.workers) == n for x in stats.values()) else None


def _percentiles_ms(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    v = sorted(values)
    pick = lambda q: round(1000.0 * v[min(len(v) - 1, int(q * len(v)))], 2)  # noqa: E731
    return {"p50": pick(0.50), "p99": pick(0.99), "max": round(1000.0 * v[-1], 2)}


def _start_publishers(ctx, endpoint, args, names, duration_s, rate_hz, seq0=0, lead_s=1.0, unpaced=False):
    """Publishers up and ready; they start together lead_s after they are expected to have
    encoded ahead (their Plans: _plans with t0 that start). Returns (procs, done, start)."""
    done, layout, procs = ctx.Queue(), _plans(args, len(names), duration_s, rate_hz, 0.0, seq0), []
    for plan in layout:
        ready, go = ctx.Event(), ctx.Queue()
        part = names[plan.first : plan.first + plan.vessels]
        p = ctx.Process(
            target=publish, args=(endpoint, args.lease, part, ready, go, duration_s if unpaced else None, done)
        )
        p.start()
        procs.append((p, ready, go))
    for _, ready, _ in procs:
        ready.wait(120)
    start_wall = time.time() + lead_s + loadgen.encoding_lead_s(layout, os.cpu_count() or 1, unpaced)
    for plan, (_, _, go) in zip(layout, procs):
        go.put(dataclasses.replace(plan, t0=start_wall))
    return [p for p, _, _ in procs], done, start_wall


def _plans(args, vessels: int, duration_s: float, rate_hz: float, t0: float, seq0: int) -> list:
    return loadgen.plans(vessels, args.publishers, rate_hz, duration_s, t0, seq0, args.encoding)


def _join_reports(procs, done) -> list[dict]:
    """Each publisher's loadgen.generate report."""
    reports = [done.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    return reports


def _join_publishers(procs, done) -> tuple[int, float]:
    """(fixes sent, seconds) of all the publishers."""
    reports = _join_reports(procs, done)
    return sum(r["sent"] for r in reports), max(r["seconds"] for r in reports)


def _lag_ms(lags_s: np.ndarray) -> dict:
    if not len(lags_s):
        return {"p50": None, "p99": None, "max": None}
    p50, p99, top = (round(1000.0 * float(x), 2) for x in (*np.percentile(lags_s, [50, 99]), lags_s.max()))
    return {"p50": p50, "p99": p99, "max": top}


def generator_figures(reports: list[dict]) -> dict:
    """The publishers' own cost over the window, what they spent encoding before it, and how far
    behind their schedule they put the fixes."""
    cpu_s = sum(r["cpu_s"] for r in reports)
    messages = 2 * sum(r["sent"] for r in reports)  # a command and a fix a scheduled slot
    return {
        "generator_cpu_s": round(cpu_s, 2),
        "generator_cpu_us_per_message": round(1e6 * cpu_s / max(1, messages), 2),
        "generator_cores": round(cpu_s / max(r["seconds"] for r in reports), 3),
        "generator_lag_ms": _lag_ms(np.concatenate([r["lags_s"] for r in reports])),
        "generator_encode_cpu_s": round(sum(r["encode_cpu_s"] for r in reports), 2),
        "generator_encoded_before_start_s": round(min(r["encoded_before_t0_s"] for r in reports), 2),
        "generator_rss_mb": round(max(r["rss_peak_mb"] for r in reports), 1),
    }


def off_schedule(estimates: list[tuple[str, int, float]], layout: list, names: list[str]) -> int:
    """Estimates whose t_s is not the planned time of the fix they include (Plan.due, to the bit)."""
    index = {v: i for i, v in enumerate(names)}
    per_plan = layout[0].vessels
    off = 0
    for vessel, seq, t_s in estimates:
        plan = layout[index[vessel] // per_plan]
        off += t_s != plan.due(plan.message_of(index[vessel], seq))
    return off


def _threads_cpu_s(workers: dict) -> dict[str, dict[str, float]]:
    """Per thread name, the CPU seconds so far of this process (the router's) and each worker's."""
    return {"router_process": loadgen.threads_cpu_s(), **{w: loadgen.threads_cpu_s(p.pid) for w, p in workers.items()}}


def _cpu_by_thread(after: dict, before: dict, reports: list[dict]) -> dict[str, dict[str, float]]:
    """Over the window, where the CPU went, thread by thread: the generator (its publishers
    summed), this process, each worker."""
    generator: dict[str, float] = {}
    for report in reports:
        for name, s in report["threads_cpu_s"].items():
            generator[name] = round(generator.get(name, 0.0) + s, 2)
    return {"generator": generator, **{who: loadgen.cpu_grown(after[who], before[who]) for who in after}}


def _process_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _wait(predicate, timeout_s: float, poll_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    return predicate()


def _raw_receivers(ctx, endpoint, args, names, receivers: int, duration_s: float, unpaced: bool, step_s=None):
    """Receiver processes taking the publishers' load (``count_raw``, ``step_s`` as it takes
    it); their reports and the publishers' (fixes sent, seconds)."""
    stop, done, procs = ctx.Event(), ctx.Queue(), []
    for _ in range(receivers):
        ready = ctx.Event()
        p = ctx.Process(target=count_raw, args=(endpoint, args.lease, stop, ready, done, step_s))
        p.start()
        ready.wait(60)
        procs.append(p)
    time.sleep(0.5)  # subscriptions reach the router
    pubs, pub_done, _ = _start_publishers(ctx, endpoint, args, names, duration_s, args.rate, unpaced=unpaced)
    sent = _join_publishers(pubs, pub_done)
    time.sleep(1.0)
    stop.set()
    counts = [done.get(timeout=60) for _ in procs]
    for p in procs:
        p.join()
    return counts, sent


def measure_raw(ctx, endpoint, args, names) -> tuple[float, float]:
    """Messages per second the receivers take when the publishers put the same encoded
    messages as fast as they can, and the messages per second the publishers put."""
    counts, (sent, seconds) = _raw_receivers(
        ctx, endpoint, args, names, args.workers, min(args.duration, 5.0), unpaced=True
    )
    got = sum(c[0] for c in counts)
    spans = [c[2] - c[1] for c in counts if c[1] is not None and c[2] > c[1]]
    return (got / max(spans) if spans else 0.0), 2 * sent / seconds


def measure_receive_cpu(ctx, endpoint, args, names) -> float | None:
    """CPU microseconds a message of one receiver that takes the paced load through the
    worker's own subscribers and unpacking, stepping as the workers do (``--batch-ms``), and
    nothing more: the floor of a worker's cost."""
    duration_s, step_s = min(args.duration, 10.0), args.batch_ms / 1000.0
    counts, _ = _raw_receivers(ctx, endpoint, args, names, 1, duration_s, unpaced=False, step_s=step_s)
    got, _, _, cpu_s = counts[0]
    return round(1e6 * cpu_s / got, 2) if got else None


def run(args) -> dict:
    ctx = multiprocessing.get_context("spawn")  # a forked child of a Zenoh process gets nothing
    endpoint = free_tcp_endpoint()
    names = _vessels(args.vessels)
    period = 0.0 if args.estimate_every_fix else 1.0
    result: dict = {
        "vessels": args.vessels,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "workers": args.workers,
        "publishers": args.publishers,
        "estimate_every_fix": args.estimate_every_fix,
        "encoding": args.encoding,
        "batch_ms": args.batch_ms,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "python_loop_ns": machine.python_loop_ns(),  # the machine's speed today (tools/machine.py)
        "load_average": {"start": [round(x, 2) for x in os.getloadavg()]},
    }
    result["core_us_per_fix"] = round(measure_core(args, names), 1)
    with zenoh.open(_config(endpoint, args.lease, mode="router")), zenoh.open(_config(endpoint, args.lease)) as session:
        raw, raw_offered = measure_raw(ctx, endpoint, args, names)
        result["raw_zenoh_msgs_per_s"], result["raw_offered_msgs_per_s"] = round(raw), round(raw_offered)
        result["receive_cpu_us_per_message"] = measure_receive_cpu(ctx, endpoint, args, names)
        watch = Watch(session)
        stops = {f"w{k}": ctx.Event() for k in range(args.workers)}
        workers = {
            w: ctx.Process(target=estimate, args=(endpoint, args.lease, w, period, args.batch_ms / 1000.0, stop))
            for w, stop in stops.items()
        }
        for p in workers.values():
            p.start()
        try:
            idle = _wait(lambda: _all_up(query_stats(session), len(workers)), 60.0)
            if not idle:
                raise RuntimeError("the workers did not come up and see each other")
            procs, done, start_wall = _start_publishers(ctx, endpoint, args, names, args.duration, args.rate)
            time.sleep(max(0.0, start_wall - time.time()))
            at_start, cpu_at_start = stats_of(session, len(workers)), _process_cpu_s()
            threads_at_start = _threads_cpu_s(workers)
            reports = _join_reports(procs, done)
            offered, seconds = sum(r["sent"] for r in reports), max(r["seconds"] for r in reports)
            result["router_process_cpu_s"] = round(_process_cpu_s() - cpu_at_start, 2)
            result["cpu_by_thread_s"] = _cpu_by_thread(_threads_cpu_s(workers), threads_at_start, reports)
            at_end = stats_of(session, len(workers))
            processed = lambda s: sum(x.fixes_processed for x in s.values())  # noqa: E731
            final, before, deadline = at_end, -1, time.monotonic() + DRAIN_S
            while processed(final) < offered and processed(final) != before and time.monotonic() < deadline:
                before = processed(final)  # the backlog is still being worked off
                time.sleep(1.0)
                final = stats_of(session, len(workers))
            span = sum(at_end[w].wall_time_s - at_start[w].wall_time_s for w in at_end) / len(at_end)
            result["offered_fixes"] = offered
            result["offered_fixes_per_s"] = round(offered / seconds, 1)
            result["processed_fixes_per_s"] = round((processed(at_end) - processed(at_start)) / span, 1)
            result["processed_over_offered"] = round((processed(at_end) - processed(at_start)) / offered, 4)
            result.update(generator_figures(reports))
            result["lost_fixes"] = offered - processed(final)
            result["lost_by_seq"] = sum(x.lost_by_seq for x in final.values())
            result["refused_fixes"] = sum(x.fixes_refused for x in final.values())
            result["ratio_to_raw"] = (
                round(result["processed_fixes_per_s"] / (result["raw_zenoh_msgs_per_s"] / 2), 5)
                if result["raw_zenoh_msgs_per_s"]
                else None
            )
            result["worker_cpu_s"] = {w: round(x.cpu_s - idle[w].cpu_s, 2) for w, x in final.items()}
            cpu_s = sum(x.cpu_s - idle[w].cpu_s for w, x in final.items())  # the capacity of a core of its own:
            result["worker_cpu_us_per_fix"] = round(1e6 * cpu_s / max(1, processed(final) - processed(idle)), 1)
            result["rss_mb"] = {w: round(x.rss_mb, 1) for w, x in final.items()}
            grown = sum(final[w].rss_mb - idle[w].rss_mb for w in final)
            result["rss_per_vessel_kb"] = round(1024 * grown / args.vessels, 2)
            with watch.lock:
                result["latency_ms"] = _percentiles_ms(watch.latency_s)
                result["latency_ms_steady"] = _percentiles_ms(watch.steady_s)
                result["estimates"] = len(watch.latency_s)
                layout = _plans(args, len(names), args.duration, args.rate, start_wall, 0)
                result["estimates_off_schedule"] = off_schedule(watch.fix_times, layout, names)
                result["duplicates"] = (
                    sum(len(ws) > 1 for ws in watch.by_fix.values()) if args.estimate_every_fix else None
                )
            if args.workers > 1:
                total = processed(final) or 1
                result["shares"] = {w: round(x.fixes_processed / total, 3) for w, x in final.items()}
                result.update(takeover(ctx, endpoint, args, names, workers, watch, seq0=offered // len(names) + 1))
        finally:
            for w, p in workers.items():
                if p.is_alive():  # a killed one is not: its event may be left locked, never set it
                    os.kill(p.pid, signal.SIGCONT)
                    stops[w].set()
            for p in workers.values():
                p.join(timeout=15)
                if p.is_alive():
                    p.kill()
            watch.close()
    result["load_average"]["end"] = [round(x, 2) for x in os.getloadavg()]
    return result


def takeover(ctx, endpoint, args, names, workers, watch, seq0) -> dict:
    """Load again, stop one worker after 1 s, and time how long its vessels go unestimated."""
    victim = sorted(workers)[0]
    window_s = args.lease + 4.0 if args.takeover == "freeze" else 5.0
    procs, done, start_wall = _start_publishers(ctx, endpoint, args, names, window_s + 1.0, args.rate, seq0)
    time.sleep(max(0.0, start_wall + 1.0 - time.time()))
    with watch.lock:
        mine = {v for v, w in watch.worker_of.items() if w == victim}
        watch.mark = time.time()
    os.kill(workers[victim].pid, signal.SIGKILL if args.takeover == "kill" else signal.SIGSTOP)
    stopped = watch.mark
    _join_publishers(procs, done)
    time.sleep(1.0)
    with watch.lock:
        taken = [
            min((t for (v2, w), t in watch.first_from.items() if v2 == v and w != victim), default=None) for v in mine
        ]
    missing = sum(t is None for t in taken)
    return {
        "takeover": args.takeover,
        "lease_s": args.lease,
        "moved_vessels": len(mine),
        "not_taken_over": missing,
        "takeover_s": round(max(t for t in taken if t is not None) - stopped, 3) if mine and not missing else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vessels", type=int, default=1000)
    parser.add_argument("--rate", type=float, default=5.0, help="fixes (and commands) per vessel per second")
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--publishers", type=int, default=1)
    parser.add_argument("--estimate-every-fix", action="store_true", help="publish_period_s 0: an estimate per fix")
    parser.add_argument("--takeover", choices=("kill", "freeze"), default="kill", help="how one of two workers stops")
    parser.add_argument("--lease", type=float, default=10.0, help="Zenoh lease, s (the default of Zenoh)")
    parser.add_argument("--encoding", default=JSON, choices=(JSON, MSGPACK))
    parser.add_argument(
        "--batch-ms", type=float, default=1000.0 * STEP_PERIOD_S, help="the workers' step interval while samples flow"
    )
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = parser.parse_args()
    if args.rate <= 0:
        parser.error("--rate must be positive: it is the schedule")
    result = run(args)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
