"""The aggregator at fleet scale over real Zenoh: estimates and health in, alerts out.

    PYTHONPATH=. python tools/bench_aggregator.py --vessels V --duration S [--crossing F]
        [--fix-hz H] [--publishers P] [--for S] [--encoding E] [--profile FILE] --json

An in-process router (multicast scouting off, an explicit loopback endpoint, as
tools/bench_pipeline.py); P publisher processes (spawn) putting, for each of V vessels, a
FaultEstimate and a VesselHealth a second (and H GnssFix arrivals a second with --fix-hz),
vessel i at phase i/V of each second, from payloads encoded once per vessel (only t_s changes:
spliced into the encoded bytes, ``encode_us``); the real aggregator (AggregatorCore, a Journal
on a temp SQLite file, run_aggregator) in a process of its own; a subscriber on fleet/*/alert in
this process. A fraction F of the vessels (``crossing``) cycle through a port loss of 0.3 for
for_s + 1 vessel seconds and 0 for as long again: pending, firing after for_s, resolved after
clear_s (= for_s), staggered; the others are healthy and make no transition. Their t_s advance
by exactly one a second, so the publisher knows which put completes for_s.

Prints one JSON object:

- offered_msgs_per_s: messages put a second over the publishing window (estimates + health, +
  fixes); processed_msgs_per_s: samples the aggregator's core took (its ``samples`` counters,
  read in its process through a pipe) over the same window; lost_msgs: offered, never taken;
- aggregator_cpu_us_per_msg: the aggregator process's CPU (os.times: every thread, Zenoh's
  too) from the start of the window until it had taken everything, per message taken; so
  1e6 / it is what one aggregator holds on a core of its own; aggregator_cpu_share: its CPU
  seconds per wall second of the window (1.0 is a whole core); aggregator_idle_cpu_share: the
  same while it waited for the publishers, no message flowing (its loop and Zenoh at rest);
- core_us_per_msg: the core alone, in this process, no Zenoh (``measure_core``);
- journal: transitions and SQLite commits (the journal connection's own count) a second over the
  window, transitions per commit, and fsync_ms: one synchronous FULL commit of the same journal
  on the same disk, measured alone before the run;
- alert_latency_ms {p50, p99, max}: from just before the put of the estimate that completes
  for_s to the receipt of its firing Alert on fleet/<v>/alert; alerts_missing: firing puts
  made during the window whose alert never came;
- rss_mb: the aggregator's resident memory at the end; load: the publishers' CPU seconds per
  wall second, this process's (router + alert subscriber), os.getloadavg() before and after,
  and the machine's cpus.
"""

import argparse
import contextlib
import cProfile
import json
import math
import multiprocessing
import os
import platform
import pstats
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's own packages, tools too

import msgspec  # noqa: E402
import zenoh  # noqa: E402

from schemas.codec import JSON, MSGPACK, decode, encode  # noqa: E402
from schemas.keys import all_vessels, vessel_key  # noqa: E402
from schemas.messages import Alert, FleetStatus, GnssFix, GnssQuality, LinkHealth, VesselHealth  # noqa: E402
from services.runtime import drain, free_tcp_endpoint  # noqa: E402
from services.twin.estimate_message import fault_estimate  # noqa: E402
from tools.bench_pipeline import _config, _percentiles_ms, _vessels, _wait  # noqa: E402

T0 = 1_700_000_000.0  # vessel time of the first second (an integer: t_s differences stay exact)
HIGH_LOSS = 0.3  # a port loss above the warning threshold (0.15), below the critical one (0.40)
DRAIN_S = 60.0  # after the publishers stop, how long the aggregator may take to catch up


# --- payloads -------------------------------------------------------------------------------
def _estimate(vessel: str, t_s: float, port: float):
    return fault_estimate(vessel, t_s, "otter", "ok", (port, 0.01), (0.01, 0.01), (True, True), (1e4, 1e4), worker="w0")


def _health(vessel: str, t_s: float) -> VesselHealth:
    return VesselHealth(
        t_s=t_s,
        vessel=vessel,
        link=LinkHealth(last_fix_age_s=0.1, fix_rate_hz=5.0, fixes=1000, lost_by_seq=0),
        gnss=GnssQuality(fix="gps", hdop=0.9, sats=12),
        estimator_status="ok",
        model="otter",
        hull="learned",
        resets=0,
        rejected={},
        worker="w0",
    )


class Template:
    """A message encoded once; ``at(t_s)`` is its bytes with another t_s spliced in."""

    SENTINEL = 1234567.125  # exact in binary, found once in the encoding

    def __init__(self, message: msgspec.Struct, encoding: str) -> None:
        self.encoding, self._json = encoding, msgspec.json.encode
        whole = encode(msgspec.structs.replace(message, t_s=self.SENTINEL), encoding)
        mark = self._float(self.SENTINEL)
        if whole.count(mark) != 1:
            raise ValueError("the sentinel t_s is not unique in the encoding")
        self.prefix, self.suffix = whole.split(mark)
        self.kind = type(message)

    def _float(self, t_s: float) -> bytes:
        return self._json(t_s) if self.encoding == JSON else b"\xcb" + struct.pack(">d", t_s)

    def at(self, t_s: float) -> bytes:
        return self.prefix + self._float(t_s) + self.suffix


def encode_costs(encoding: str, n: int = 20000) -> dict:
    """Microseconds a payload: msgspec.structs.replace + encode, against the splice used here."""
    est = _estimate("b00001", T0, 0.02)
    template = Template(est, encoding)
    assert decode(template.at(T0 + 0.5), encoding, type(est)) == msgspec.structs.replace(est, t_s=T0 + 0.5)
    start = time.process_time()
    for i in range(n):
        encode(msgspec.structs.replace(est, t_s=T0 + i), encoding)
    replaced = time.process_time() - start
    start = time.process_time()
    for i in range(n):
        template.at(T0 + i)
    spliced = time.process_time() - start
    return {"replace_and_encode": round(1e6 * replaced / n, 2), "splice": round(1e6 * spliced / n, 2)}


def crossing_set(count: int, fraction: float) -> set[int]:
    """Every k-th vessel crosses the threshold (spread over the fleet and the publishers)."""
    if fraction <= 0 or count == 0:
        return set()
    step = max(1, round(1.0 / fraction))
    return set(range(0, count, step))


def is_high(i: int, k: int, cycle: int) -> bool:
    """Vessel i's port loss in its k-th second: high the first half of its cycle (staggered)."""
    return (k + i) % cycle < cycle // 2


# --- processes ------------------------------------------------------------------------------
def publish(endpoint, lease_s, first, names, crossing, ready, go, duration_s, encoding, for_s, fix_hz, done) -> None:
    """Vessel i (first + local index) puts, at phase i/len of each second, its FaultEstimate then
    its VesselHealth (t_s = T0 + second + phase); with fix_hz, a fix arrival every 1/fix_hz s at
    the same phase. Reports (messages, seconds, cpu_s, firing puts {(vessel, t_s): wall})."""
    cycle = 2 * (for_s + 1)
    with zenoh.open(_config(endpoint, lease_s)) as session:
        enc = zenoh.Encoding(encoding)
        n = len(names)
        keys = [
            (
                zenoh.KeyExpr(vessel_key(v, "fault")),
                zenoh.KeyExpr(vessel_key(v, "health")),
                zenoh.KeyExpr(vessel_key(v, "gnss")),
            )
            for v in names
        ]
        low = [Template(_estimate(v, T0, 0.02), encoding) for v in names]
        high = {i: Template(_estimate(names[i], T0, HIGH_LOSS), encoding) for i in range(n) if first + i in crossing}
        health = [Template(_health(v, T0), encoding) for v in names]
        fix = encode(GnssFix(t_s=T0, lat_deg=63.4, lon_deg=10.4, sog_mps=1.5, cog_deg=45.0), encoding)
        phase = [round(1024 * i / n) / 1024 for i in range(n)]  # exact in binary: t_s - since stays exact
        per_s = max(1, int(fix_hz))  # rounds a second: a fix each round, the estimate and health each per_s-th
        ready.set()
        start_wall = go.get()
        slot_s = 1.0 / (per_s * n)
        firing: dict[tuple[str, float], float] = {}
        while time.time() < start_wall:
            time.sleep(0.001)
        cpu0, end, slot, sent = _cpu_s(), start_wall + duration_s, 0, 0
        while True:
            due = start_wall + slot * slot_s
            now = time.time()
            if now >= end:
                break
            if due > now + 0.001:
                time.sleep(due - now)
                continue
            i, rnd = slot % n, slot // n
            fault_key, health_key, gnss_key = keys[i]
            if fix_hz:
                session.put(gnss_key, fix, encoding=enc)
                sent += 1
            if rnd % per_s == 0:
                k = rnd // per_s
                t_s = T0 + k + phase[i]
                template = low[i]
                if i in high and is_high(first + i, k, cycle):
                    template = high[i]
                    if k >= for_s and (k + first + i) % cycle == for_s:  # for_s after its first high second: fires
                        firing[names[i], t_s] = time.time()
                session.put(fault_key, template.at(t_s), encoding=enc)
                session.put(health_key, health[i].at(t_s), encoding=enc)
                sent += 2
            slot += 1
        seconds, cpu_s = time.time() - start_wall, _cpu_s() - cpu0
    done.put((sent, seconds, cpu_s, firing))


def _cpu_s() -> float:
    """This process's CPU seconds, every thread."""
    t = os.times()
    return t.user + t.system


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def aggregate(endpoint, lease_s, journal_path, for_s, keys, stop, conn, profile_path) -> None:
    """The real aggregator on ``keys``; a thread answers ``conn`` with its counters (``stats``)."""
    from services.aggregator.core import AggregatorCore
    from services.aggregator.journal import Journal
    from services.aggregator.outbox import CONFIRM_MARGIN_S
    from services.aggregator.service import run_aggregator
    from services.alerting.rule import default_rules

    core = AggregatorCore(Journal(journal_path), default_rules(for_s=for_s, clear_s=for_s), clear_s=for_s)
    _serve_stats(core, stop, conn)
    profiler = cProfile.Profile() if profile_path else None
    with zenoh.open(_config(endpoint, lease_s)) as session:
        if profiler:
            profiler.enable()
        run_aggregator(session, core, stop, confirm_s=lease_s + CONFIRM_MARGIN_S, keys=keys)
        if profiler:
            profiler.disable()
            profiler.dump_stats(profile_path)
    core.journal.close()


class _Counts:
    """What _serve_stats reads of a receiver that only counts (``receive_raw``)."""

    def __init__(self) -> None:
        self.samples: dict[str, int] = {}
        self.refused = self.transitions = None

    class journal:  # noqa: N801
        commits = 0


def receive_raw(endpoint, lease_s, keys, stop, conn) -> None:
    """The aggregator's subscriptions and its loop's Zenoh calls (key, payload, encoding of every
    sample), nothing judged: the floor of what a Python aggregator pays a message."""
    counts = _Counts()
    _serve_stats(counts, stop, conn)
    fifo = zenoh.handlers.FifoChannel
    with zenoh.open(_config(endpoint, lease_s)) as session:
        channels = [
            (topic, session.declare_subscriber(f"{k}/{topic}", fifo(50000 if topic != "gnss" else 200000)))
            for topic in ("gnss", "fault", "health")
            for k in keys
        ]
        status = session.declare_queryable("fleet/status", fifo(100))
        while not stop.is_set():
            for topic, channel in channels:
                n = 0
                for sample in drain(channel):
                    str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)
                    n += 1
                if n:
                    counts.samples[topic] = counts.samples.get(topic, 0) + n
            for query in drain(status):
                with query:
                    empty = encode(FleetStatus(wall_time_s=time.time(), vessels=[]))
                    query.reply("fleet/status", empty, encoding=zenoh.Encoding(JSON))
            stop.wait(0.02)


def _serve_stats(core, stop, conn) -> None:
    """A thread that answers ``conn`` with the counters of ``core`` (an AggregatorCore)."""

    def stats() -> dict:
        for _ in range(3):
            with contextlib.suppress(RuntimeError):  # a dict that changed size under the copy
                return {
                    "wall_s": time.time(),
                    "cpu_s": _cpu_s(),
                    "samples": dict(core.samples),
                    "refused": sum(dict(core.refused.counts).values()) if core.refused else 0,
                    "transitions": sum(dict(core.transitions).values()) if core.transitions else 0,
                    "commits": core.journal.commits,
                    "rss_mb": _rss_mb(),
                }
        return {}

    def answer() -> None:
        while not stop.is_set():
            if conn.poll(0.05):
                conn.recv()
                conn.send(stats())

    threading.Thread(target=answer, daemon=True).start()


class AlertTap:
    """Receipt times of the firing alerts, by (vessel, t_s)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.channel = session.declare_subscriber(all_vessels("alert"), zenoh.handlers.FifoChannel(1_000_000))
        self.firing: dict[tuple[str, float], float] = {}
        self.states: dict[str, int] = {}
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
            for sample in samples:
                alert = decode(sample.payload.to_bytes(), str(sample.encoding), Alert)
                self.states[alert.state] = self.states.get(alert.state, 0) + 1
                if alert.state == "firing":
                    self.firing.setdefault((alert.vessel, alert.t_s), now)

    def close(self) -> None:
        self.stop.set()
        self.thread.join()


def fsync_ms(directory: str, commits: int = 30) -> float:
    """Milliseconds one synchronous FULL commit of a transition takes on this disk, alone."""
    from services.aggregator.journal import Journal

    alert = Alert(
        alert_id="b0/propeller_loss/port/warning",
        vessel="b0",
        kind="propeller_loss",
        side="port",
        level="warning",
        state="pending",
        value=0.3,
        threshold=0.15,
        t_s=T0,
        since_s=T0,
    )
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        journal = Journal(os.path.join(tmp, "fsync.sqlite"))
        start = time.perf_counter()
        for _ in range(commits):
            journal.append(alert, 0.0)
        spent = time.perf_counter() - start
        journal.close()
    return round(1000.0 * spent / commits, 3)


# --- the run --------------------------------------------------------------------------------
def shard_keys(shards: int) -> list[list[str]]:
    """Each shard's key expressions for fleet/<v>: the bench's vessels (b00000...) by their last
    digit, a digit d to shard d % shards."""
    if shards == 1:
        return [["fleet/*"]]
    if not 1 <= shards <= 10:
        raise ValueError("--shards must be 1 to 10 (the vessels are shared by their last digit)")
    return [[f"fleet/b$*{d}" for d in range(10) if d % shards == k] for k in range(shards)]


def measure_core(names, encoding: str, rounds: int = 6) -> float:
    """Microseconds a message of the core alone, no Zenoh: every vessel's estimate and health a
    round, a round a step (journaled), healthy vessels; the first round (new vessels) not counted.
    CPU time (process_time), not wall: the machine's other load does not count in it."""
    from services.aggregator.core import AggregatorCore
    from services.aggregator.journal import Journal

    with tempfile.TemporaryDirectory() as tmp:
        core = AggregatorCore(Journal(os.path.join(tmp, "core.sqlite")))
        faults = [(vessel_key(v, "fault"), Template(_estimate(v, T0, 0.02), encoding)) for v in names]
        healths = [(vessel_key(v, "health"), Template(_health(v, T0), encoding)) for v in names]
        spent = 0.0
        for k in range(rounds):
            batch = [(key, t.at(T0 + k)) for key, t in faults] + [(key, t.at(T0 + k)) for key, t in healths]
            start = time.process_time()
            with core.step():
                for key, payload in batch:
                    core.ingest(key, payload, encoding, 1000.0 + k)
                core.tick(1000.0 + k)
            spent += (time.process_time() - start) if k else 0.0
        core.journal.close()
    return round(1e6 * spent / ((rounds - 1) * 2 * len(names)), 2)


def _busy_s() -> tuple[float, float]:
    """(CPU seconds busy on every core of the machine, seconds of wall) from /proc/stat."""
    with open("/proc/stat") as f:
        ticks = [int(x) for x in f.readline().split()[1:]]
    hz = os.sysconf("SC_CLK_TCK")
    return (sum(ticks) - ticks[3] - ticks[4]) / hz, time.monotonic()


def status_query(session, shards: int, timeout_s: float = 30.0) -> dict:
    """fleet/status once: every shard's reply, merged; how long it took, how big it was."""
    from services.aggregator.core import merge_status

    start, replies, size = time.perf_counter(), [], 0
    for reply in session.get("fleet/status", consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s):
        if reply.ok is not None:
            payload = reply.ok.payload.to_bytes()
            size += len(payload)
            replies.append(decode(payload, str(reply.ok.encoding), FleetStatus))
            if len(replies) == shards:
                break
    merged = merge_status(replies)
    return {
        "ms": round(1000.0 * (time.perf_counter() - start), 1),
        "replies": len(replies),
        "vessels": len(merged.vessels),
        "bytes": size,
    }


def run(args) -> dict:
    ctx = multiprocessing.get_context("spawn")  # a forked child of a Zenoh process gets nothing
    endpoint, names = free_tcp_endpoint(), _vessels(args.vessels)
    crossing = crossing_set(args.vessels, args.crossing)
    result: dict = {
        "vessels": args.vessels,
        "duration_s": args.duration,
        "mode": "raw" if args.raw else "aggregator",
        "shards": args.shards,
        "crossing_vessels": len(crossing),
        "fix_hz": args.fix_hz,
        "for_s": args.for_s,
        "publishers": args.publishers,
        "encoding": args.encoding,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "encode_us": encode_costs(args.encoding),
        "core_us_per_msg": measure_core(names, args.encoding),
    }
    tmp = tempfile.mkdtemp(prefix="bench-agg-", dir=args.journal_dir)
    result["journal_fsync_ms"] = fsync_ms(tmp)
    with zenoh.open(_config(endpoint, args.lease, mode="router")), zenoh.open(_config(endpoint, args.lease)) as session:
        tap = AlertTap(session)
        stop, shards = ctx.Event(), []
        for k, keys in enumerate(shard_keys(args.shards)):
            mine, theirs = ctx.Pipe()
            if args.raw:
                target, targs = receive_raw, (endpoint, args.lease, keys, stop, theirs)
            else:
                journal = os.path.join(tmp, f"alerts-{k}.sqlite")
                profile = f"{args.profile}.{k}" if args.profile and args.shards > 1 else args.profile
                target, targs = aggregate, (endpoint, args.lease, journal, args.for_s, keys, stop, theirs, profile)
            proc = ctx.Process(target=target, args=targs)
            proc.start()
            shards.append((proc, mine))

        def stats() -> list[dict]:
            for _, pipe in shards:
                pipe.send("stats")
            got = []
            for _, pipe in shards:
                if not pipe.poll(60):
                    raise RuntimeError("an aggregator did not answer for its counters")
                got.append(pipe.recv())
            return got

        def total(snap: list[dict], what: str) -> float:
            return sum((sum(x["samples"].values()) if what == "samples" else x[what]) for x in snap)

        try:
            if not _wait(lambda: status_query(session, args.shards, 0.5)["replies"] == args.shards, 60.0):
                raise RuntimeError("the aggregators did not come up")
            idle = stats()  # the aggregators waiting, while the publishers start
            procs, done, start_wall = _start(ctx, endpoint, args, names, crossing)
            load0, waited = os.getloadavg(), stats()
            time.sleep(max(0.0, start_wall - time.time()))
            here0, busy0, at_start = _cpu_s(), _busy_s(), stats()
            results = [done.get(timeout=args.duration + 600) for _ in procs]
            at_end, here1, busy1, load1 = stats(), _cpu_s(), _busy_s(), os.getloadavg()
            for p in procs:
                p.join()
            offered = sum(r[0] for r in results)
            seconds = max(r[1] for r in results)
            final, before, deadline = at_end, -1, time.monotonic() + DRAIN_S
            while total(final, "samples") < offered and total(final, "samples") != before:
                if time.monotonic() > deadline:
                    break
                before = total(final, "samples")  # a backlog is still being worked off
                time.sleep(1.0)
                final = stats()
            span = at_end[0]["wall_s"] - at_start[0]["wall_s"]
            time.sleep(1.0)  # the last alerts on their way
            result["status_query"] = status_query(session, args.shards)
            taken = total(final, "samples") - total(at_start, "samples")
            cpu_s = total(final, "cpu_s") - total(at_start, "cpu_s")
            window_cpu_s = total(at_end, "cpu_s") - total(at_start, "cpu_s")
            result["offered_msgs"] = offered
            result["offered_msgs_per_s"] = round(offered / seconds, 1)
            result["processed_msgs_per_s"] = round((total(at_end, "samples") - total(at_start, "samples")) / span, 1)
            result["lost_msgs"] = offered - int(total(final, "samples"))
            result["refused_msgs"] = int(total(final, "refused"))
            result["drain_s"] = round(final[0]["wall_s"] - at_end[0]["wall_s"], 1)
            result["aggregator_cpu_s"] = round(cpu_s, 2)
            result["aggregator_cpu_us_per_msg"] = round(1e6 * cpu_s / max(1, taken), 2)
            result["aggregator_cpu_share"] = round(window_cpu_s / span, 3)
            result["aggregator_idle_cpu_share"] = round(
                (total(waited, "cpu_s") - total(idle, "cpu_s")) / (waited[0]["wall_s"] - idle[0]["wall_s"]), 3
            )
            if args.shards > 1:
                result["per_shard"] = [
                    {
                        "msgs_per_s": round((sum(e["samples"].values()) - sum(s0["samples"].values())) / span, 1),
                        "cpu_share": round((e["cpu_s"] - s0["cpu_s"]) / span, 3),
                        "cpu_us_per_msg": round(
                            1e6
                            * (f["cpu_s"] - s0["cpu_s"])
                            / max(1, sum(f["samples"].values()) - sum(s0["samples"].values())),
                            2,
                        ),
                    }
                    for s0, e, f in zip(at_start, at_end, final, strict=True)
                ]
            transitions = total(at_end, "transitions") - total(at_start, "transitions")
            commits = total(at_end, "commits") - total(at_start, "commits")
            result["journal"] = {
                "transitions_per_s": round(transitions / span, 1),
                "commits_per_s": round(commits / span, 1),
                "transitions_per_commit": round(transitions / commits, 2) if commits else None,
                "transitions_total": int(total(final, "transitions")),
            }
            firing_puts = {k: v for r in results for k, v in r[3].items()}
            got = [(tap.firing[k] - put) for k, put in firing_puts.items() if k in tap.firing]
            result["alert_latency_ms"] = _percentiles_ms(got)
            result["alerts_timed"] = len(got)
            result["alerts_missing"] = len(firing_puts) - len(got)
            result["alerts_heard"] = dict(tap.states)
            result["rss_mb"] = [round(x["rss_mb"], 1) for x in final]
            publishers = sum(r[2] for r in results) / seconds
            here = (here1 - here0) / seconds
            busy = (busy1[0] - busy0[0]) / (busy1[1] - busy0[1])
            result["load"] = {
                "publishers_cpu_per_s": round(publishers, 3),
                "router_and_tap_cpu_per_s": round(here, 3),
                "machine_busy_cores": round(busy, 2),
                "others_busy_cores": round(busy - publishers - here - result["aggregator_cpu_share"], 2),
                "loadavg_before": [round(x, 2) for x in load0],
                "loadavg_after": [round(x, 2) for x in load1],
            }
        finally:
            stop.set()
            for proc, _ in shards:
                proc.join(timeout=30)
                if proc.is_alive():
                    proc.kill()
            tap.close()
    if args.profile:
        result["profile"] = args.profile
    return result


def _start(ctx, endpoint, args, names, crossing, lead_s=1.0):
    """Publishers up and ready; they start together lead_s later. Returns (procs, done, start)."""
    done, go = ctx.Queue(), ctx.Queue()
    chunk = math.ceil(len(names) / args.publishers)
    procs = []
    for k in range(args.publishers):
        part = names[k * chunk : (k + 1) * chunk]
        if part:
            ready = ctx.Event()
            p = ctx.Process(
                target=publish,
                args=(
                    endpoint,
                    args.lease,
                    k * chunk,
                    part,
                    crossing,
                    ready,
                    go,
                    args.duration,
                    args.encoding,
                    args.for_s,
                    args.fix_hz,
                    done,
                ),
            )
            p.start()
            procs.append((p, ready))
    for _, ready in procs:
        ready.wait(120)
    start_wall = time.time() + lead_s
    for _ in procs:
        go.put(start_wall)
    return [p for p, _ in procs], done, start_wall


def print_profile(path: str, top: int = 25) -> None:
    stats = pstats.Stats(path, stream=sys.stderr)
    stats.sort_stats("tottime").print_stats(top)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vessels", type=int, default=1000)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of publishing")
    parser.add_argument("--crossing", type=float, default=0.02, help="fraction of the vessels that cross the threshold")
    parser.add_argument("--for", dest="for_s", type=int, default=3, help="the rule's for_s (and clear_s), s")
    parser.add_argument("--fix-hz", type=float, default=0.0, help="fix arrivals a vessel second too (arrival only)")
    parser.add_argument("--publishers", type=int, default=1)
    parser.add_argument("--lease", type=float, default=10.0, help="Zenoh lease, s")
    parser.add_argument("--encoding", default=JSON, choices=(JSON, MSGPACK))
    parser.add_argument("--journal-dir", default=None, help="where the temp journal goes (default: the temp dir)")
    parser.add_argument("--shards", type=int, default=1, help="aggregators sharded by vessel, a journal each")
    parser.add_argument("--raw", action="store_true", help="receivers that only take the samples: the floor")
    parser.add_argument("--profile", help="cProfile the aggregator's process into this file (and print its top)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = parser.parse_args()
    result = run(args)
    if args.profile and args.shards == 1 and not args.raw:
        print_profile(args.profile)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
