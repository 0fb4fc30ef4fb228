"""The pipeline bench's load: vessels' PropulsionCommand and GnssFix encoded ahead, put on a
schedule known in advance, in bursts (tools/bench_pipeline.py, issue 19).

Schedule: a publisher's n vessels at rate_hz each, spread evenly over the period: message k
(vessel k % n, period k // n, seq seq0 + k // n) is due at ``Plan.due(k)`` = t0 + k / (rate_hz n).
That planned time is the fix's t_s (its command's is COMMAND_LEAD_S earlier), so a generator
behind schedule shows up as latency, as a real late sender would, and the lag it ran behind
(fix put time - t_s) is reported beside it.

Encoding ahead: payloads are built in blocks of BLOCK messages (a command and a fix each) by
msgspec in a tight loop, up to AHEAD_FIXES ahead of the send: a window of that many fixes or
fewer is encoded whole before it starts, so during it the generator only puts. That costs
5.5 us a command and fix on an idle core (8 us with the machine loaded: 4 s for 500 000) and
~235 bytes of RSS a pair. A longer window (tools/soak.py) encodes the next blocks in the idle
time between bursts, a block at a time, so memory stays at AHEAD_FIXES' worth.

Bursts: every BURST_S the sender puts everything whose time has come, one sleep a burst, not
a message: on a core of its own a fix is late by at most BURST_S plus the burst; starved of
CPU, by more, and the lag says how much.

The put is what is left: the loop costs 0.35 us a message, Zenoh's put 4 us (idle) to 8 us (loaded)
in the calling thread and ~1.5 us in its tx thread.

Keys: ``session.put`` on KeyExprs made once. A declared Publisher puts in ~2 us against ~4 us,
but with eclipse-zenoh 1.10 each declaration costs more the more are declared (0.26 ms at
500, 1-2.5 ms at 3 000, ~5 ms at 10 000): the 20 000 of 10 000 vessels would take minutes.
"""

import glob
import math
import os
import resource
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from schemas.codec import encode
from schemas.keys import vessel_key
from schemas.messages import GnssFix, PropulsionCommand

COURSE_DEG, SPEED_MPS, RPM = 45.0, 1.5, 690.0  # a steady leg: nothing for the twin to refuse
M_PER_DEG = 111_320.0
COMMAND_LEAD_S = 1e-3  # a command is in force from its t_s: just before its fix
BURST_S = 0.002
BLOCK = 256  # messages encoded at once: ~1 ms, the most a top-up can delay the next burst
AHEAD_FIXES = 600_000  # a 10 s window at 50 000 fixes/s whole: peak RSS 285 MB at 500 000, 168 MB at 3 000
UNPACED_S = 1.0  # the unpaced sender cycles this much of the schedule


def leg(first: int, count: int):
    """Vessels first.. on their steady leg: start latitudes, and degrees of latitude and of
    longitude (each vessel's) a second."""
    lat0 = [60.0 + (first + i) * 1e-3 for i in range(count)]
    dlat = SPEED_MPS * math.cos(math.radians(COURSE_DEG)) / M_PER_DEG
    dlon = [SPEED_MPS * math.sin(math.radians(COURSE_DEG)) / (M_PER_DEG * math.cos(math.radians(lat))) for lat in lat0]
    return lat0, dlat, dlon


@dataclass(frozen=True)
class Plan:
    """One publisher's schedule: vessels first..first+vessels-1 of the fleet, periods of them."""

    first: int
    vessels: int
    rate_hz: float
    periods: int
    t0: float
    seq0: int
    encoding: str

    @property
    def messages(self) -> int:
        return self.vessels * self.periods

    def due(self, k: int) -> float:
        """Message k's planned put time, its fix's t_s (the one formula, so a check can
        recompute it bit for bit)."""
        return self.t0 + k / (self.rate_hz * self.vessels)

    def ahead(self, unpaced: bool) -> int:
        """Messages encoded before t0: up to AHEAD_FIXES, or the UNPACED_S of it cycled."""
        if unpaced:
            return min(self.messages, max(1, round(UNPACED_S * self.rate_hz)) * self.vessels)
        return min(self.messages, AHEAD_FIXES)

    def message_of(self, vessel: int, seq: int) -> int:
        """The schedule index of a vessel's (fleet index) fix with that seq."""
        return (seq - self.seq0) * self.vessels + vessel - self.first


def plans(vessels: int, publishers: int, rate_hz: float, duration_s: float, t0: float, seq0: int, encoding: str):
    """The fleet split evenly over the publishers, a Plan each for duration_s (whole periods)."""
    chunk = math.ceil(vessels / publishers)
    periods = max(1, math.ceil(duration_s * rate_hz))
    return [
        Plan(first, min(chunk, vessels - first), rate_hz, periods, t0, seq0, encoding)
        for first in range(0, vessels, chunk)
    ]


def encoding_lead_s(plans: list[Plan], cpus: int, unpaced: bool) -> float:
    """How long the publishers may take to encode ahead: a block timed here, scaled to the
    largest plan, the publishers sharing the cpus; twice that, for the workers' share of them."""
    sample, plan = min(BLOCK, plans[0].messages), plans[0]
    course = leg(plan.first, plan.vessels)
    start = time.process_time()
    encode_block(plan, 0, sample, course)
    per_message_s = (time.process_time() - start) / sample
    return 2.0 * per_message_s * max(p.ahead(unpaced) for p in plans) * math.ceil(len(plans) / cpus)


def encode_block(plan: Plan, start: int, stop: int, course) -> tuple[list[bytes], list[bytes]]:
    """Messages start..stop-1 of the plan: (commands, fixes), as the wire carries them.
    ``course`` is ``leg(plan.first, plan.vessels)``, computed once."""
    lat0, dlat, dlon = course
    n, enc = plan.vessels, plan.encoding
    commands, fixes = [], []
    for k in range(start, stop):
        period, i = divmod(k, n)
        t = plan.due(k)
        age, seq = t - plan.t0, plan.seq0 + period
        commands.append(
            encode(PropulsionCommand(t_s=t - COMMAND_LEAD_S, port_rpm_cmd=RPM, stbd_rpm_cmd=RPM, seq=seq), enc)
        )
        fixes.append(
            encode(
                GnssFix(
                    t_s=t,
                    lat_deg=lat0[i] + dlat * age,
                    lon_deg=10.0 + dlon[i] * age,
                    sog_mps=SPEED_MPS,
                    cog_deg=COURSE_DEG,
                    seq=seq,
                ),
                enc,
            )
        )
    return commands, fixes


def _cpu_s() -> float:
    """This process's user + system CPU, all its threads (Zenoh's too)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def threads_cpu_s(pid: int | str = "self") -> dict[str, float]:
    """CPU seconds (user + system) of a process's threads, summed by thread name (Linux /proc):
    Python's own ("python"), Zenoh's runtime ("rx-0", "tx-0", ...)."""
    ticks, out = os.sysconf("SC_CLK_TCK"), {}
    for path in glob.glob(f"/proc/{pid}/task/*/stat"):
        try:
            with open(path) as stat:
                text = stat.read()
        except OSError:  # the thread ended
            continue
        name, fields = text[text.index("(") + 1 : text.rindex(")")], text[text.rindex(")") + 2 :].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    return out


def cpu_grown(after: dict[str, float], before: dict[str, float]) -> dict[str, float]:
    """Per thread name, the CPU seconds from ``before`` to ``after`` (those over 10 ms)."""
    grown = {name: after[name] - before.get(name, 0.0) for name in after}
    return {name: round(s, 2) for name, s in sorted(grown.items()) if s >= 0.01}


def _rss_peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Sender:
    """Puts one plan's messages: the encoded blocks ahead of the send, and the put times."""

    def __init__(self, session: zenoh.Session, names: list[str], plan: Plan) -> None:
        self.put = session.put
        self.encoding = zenoh.Encoding(plan.encoding)
        self.command_keys = [zenoh.KeyExpr(vessel_key(v, "propulsion")) for v in names]
        self.fix_keys = [zenoh.KeyExpr(vessel_key(v, "gnss")) for v in names]
        self.plan, self.course = plan, leg(plan.first, plan.vessels)
        self.blocks: deque[tuple[int, list[bytes], list[bytes]]] = deque()  # (first message, commands, fixes)
        self.encoded = 0  # messages encoded so far
        self.lags: list[np.ndarray] = []  # per sent block: fix put time - its t_s

    def encode_next(self) -> None:
        stop = min(self.plan.messages, self.encoded + BLOCK)
        self.blocks.append((self.encoded, *encode_block(self.plan, self.encoded, stop, self.course)))
        self.encoded = stop

    def encode_until(self, messages: int, limit_s: float = math.inf) -> None:
        """Blocks until that many messages are encoded (or the plan's all), while time.time() < limit_s."""
        while self.encoded < min(self.plan.messages, messages) and time.time() < limit_s:
            self.encode_next()

    def send_block_part(self, block, sent: int, due: int, put_at: list[float]) -> int:
        """Messages sent..due-1 of the block (those of it that are due); returns the next to send."""
        first, commands, fixes = block
        put, enc, n = self.put, self.encoding, self.plan.vessels
        command_keys, fix_keys, clock = self.command_keys, self.fix_keys, time.time
        stop = min(due, first + len(fixes))
        for j in range(sent - first, stop - first):
            i = (first + j) % n
            put(command_keys[i], commands[j], encoding=enc)
            put_at[j] = clock()
            put(fix_keys[i], fixes[j], encoding=enc)
        return stop

    def run_on_schedule(self) -> int:
        """Every message at its due time or as soon after as the bursts allow; returns the
        messages sent. Lags are kept per block, as float32 seconds."""
        plan, sent, total = self.plan, 0, self.plan.messages
        slot_s = 1.0 / (plan.rate_hz * plan.vessels)
        put_at: list[float] = []
        while sent < total:
            burst_start = time.time()
            due = min(total, int((burst_start - plan.t0) / slot_s) + 1)
            while sent < due:
                if not self.blocks:  # the top-ups fell behind: encode in the send path
                    self.encode_next()
                first, _, fixes = block = self.blocks[0]
                if sent == first:
                    put_at = [0.0] * len(fixes)
                sent = self.send_block_part(block, sent, due, put_at)
                if sent == first + len(fixes):
                    planned = plan.t0 + np.arange(first, sent) / (plan.rate_hz * plan.vessels)  # Plan.due's
                    self.lags.append((np.array(put_at) - planned).astype(np.float32))
                    self.blocks.popleft()
            next_due = plan.due(sent)
            self.encode_until(sent + AHEAD_FIXES, limit_s=next_due)
            time.sleep(max(0.0, next_due - time.time(), burst_start + BURST_S - time.time()))
        return sent

    def run_unpaced(self, seconds: float) -> int:
        """The encoded blocks over and over, back to back, for ``seconds``; returns the
        messages sent. The receivers only count, so repeated seqs are no matter."""
        end, sent = time.time() + seconds, 0
        while time.time() < end:
            for block in self.blocks:
                first, _, fixes = block
                sent += self.send_block_part(block, first, first + len(fixes), [0.0] * len(fixes)) - first
                if time.time() >= end:
                    break
        return sent


def generate(session: zenoh.Session, names: list[str], plan: Plan, unpaced_s: float | None = None) -> dict:
    """Encode ahead, wait for t0, send (on schedule, or unpaced for unpaced_s); the report:
    messages sent, seconds from t0, the CPU of the encoding before t0 and of the window (and
    the window's by thread), the peak RSS, and every fix's lag behind its schedule."""
    sender = Sender(session, names, plan)
    before = _cpu_s()
    sender.encode_until(plan.ahead(unpaced_s is not None))
    encode_cpu_s, encoded_at = _cpu_s() - before, time.time()
    time.sleep(max(0.0, plan.t0 - time.time()))
    start_cpu, start_threads = _cpu_s(), threads_cpu_s()
    sent = sender.run_on_schedule() if unpaced_s is None else sender.run_unpaced(unpaced_s)
    return {
        "threads_cpu_s": cpu_grown(threads_cpu_s(), start_threads),
        "sent": sent,
        "seconds": time.time() - plan.t0,
        "cpu_s": _cpu_s() - start_cpu,
        "encode_cpu_s": encode_cpu_s,
        "encoded_before_t0_s": plan.t0 - encoded_at,
        "rss_peak_mb": _rss_peak_mb(),
        "lags_s": np.concatenate(sender.lags) if sender.lags else np.zeros(0, np.float32),
    }
