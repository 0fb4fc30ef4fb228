"""Live NMEA: NmeaStream (the incremental reader behind read_nmea) and the nmea-tcp / nmea-udp
vessel sources, over real sockets on 127.0.0.1 (ephemeral ports), no mocks.

Every loop is bounded and every wait has a timeout; a test that hangs fails instead.
"""

import dataclasses
import inspect
import random
import socket
import threading
import time
from pathlib import Path

import msgspec
import pytest

from schemas.messages import GnssFix
from services.logs import NmeaStream, read_log
from services.logs.nmealog import MAX_KINDS, OTHER_KINDS
from services.logs.records import KEEP_DERIVED
from services.vessel.sources import NmeaTcpSource, NmeaUdpSource, is_live, open_source

NMEA = Path(__file__).parent / "data" / "nmea"
LOG_NAMES = sorted(p.name for p in NMEA.glob("*.log"))


def report_dict(report) -> dict:
    d = dataclasses.asdict(report)
    d["derived_fixes"] = list(d["derived_fixes"])  # a bounded stream keeps them in a deque
    del d["path"]
    return d


def nmea(*bodies: str) -> bytes:
    out = b""
    for body in bodies:
        checksum = 0
        for ch in body.encode():
            checksum ^= ch
        out += f"${body}*{checksum:02X}\r\n".encode()
    return out


def gga(hhmmss: str, lat_min: float) -> str:
    return f"GPGGA,{hhmmss},63{lat_min:07.4f},N,01024.0000,E,1,08,0.9,10.0,M,40.0,M,,"


def rmc(hhmmss: str, ddmmyy: str, lat_min: float) -> str:
    return f"GPRMC,{hhmmss},A,63{lat_min:07.4f},N,01024.0000,E,3.6,0.0,{ddmmyy},,,A"


def hhmmss(t: int) -> str:
    return f"{t // 3600 % 24:02d}{t // 60 % 60:02d}{t % 60:02d}"


# ---------------------------------------------------------------------------------------
# NmeaStream: the same fixes and the same report as read_nmea, with bounded state


@pytest.mark.parametrize("name", LOG_NAMES)
def test_stream_gives_what_read_nmea_gives(name):
    expected, expected_report = read_log(NMEA / name)
    stream = NmeaStream(name)  # the bounded default a live source uses
    fixes, most_held = [], 0
    for line in (NMEA / name).read_bytes().splitlines():
        fixes += stream.feed(line)
        most_held = max(most_held, stream.backlog)
    fixes += stream.flush()
    assert fixes == expected
    assert report_dict(stream.report) == report_dict(expected_report)
    # a fix comes out once the next epoch has started (the one after it, when its speed or
    # course is derived from positions): never more than the open epoch and one more held
    assert most_held <= 2
    assert stream.backlog == 0 and stream.flush() == []


@pytest.mark.parametrize("name", ["bt451.log", "quectel-l76k-dual.log", "ublox-8.log", "rst39.log"])
def test_stream_of_bytes_in_any_chunks_gives_what_read_nmea_gives(name):
    """Raw bytes cut anywhere (inside a sentence, between '\\r' and '\\n') are split into the
    lines bytes.splitlines() finds in the file."""
    data = (NMEA / name).read_bytes()
    expected, expected_report = read_log(NMEA / name)
    rng = random.Random(name)
    for max_chunk in (1, 7, 300) if len(data) < 20_000 else (7, 300):
        stream, fixes, i = NmeaStream(name), [], 0
        while i < len(data):
            n = rng.randint(1, max_chunk)
            fixes += stream.feed_bytes(data[i : i + n])
            i += n
        fixes += stream.flush()
        assert fixes == expected
        assert report_dict(stream.report) == report_dict(expected_report)


def test_stream_state_stays_bounded_over_a_long_stream():
    """10 Hz GGA only (every fix derived from positions) for 5 minutes of receiver time, with
    garbage, and proprietary sentences of ever new names: the held epochs, the ignored-type
    counter and the derived-fix index list stay capped; nothing is lost from the counts."""
    stream = NmeaStream("long")
    rng = random.Random(5)
    fixes = 0
    for k in range(3000):
        t = 36_000 + k // 10
        body = gga(f"{hhmmss(t)}.{k % 10}", 25.0 + 0.0001 * k)
        chunk = nmea(body, f"PX{k:05d},1")
        if k % 50 == 0:
            chunk += bytes(rng.randrange(256) for _ in range(40)) + b"\r\n"
        fixes += len(stream.feed_bytes(chunk))
        # no date: the first 10 s (100 fixes) wait for one, then relative time and no backlog
        assert stream.backlog <= (2 if k > 101 else 103)
    fixes += len(stream.flush())
    r = stream.report
    assert fixes == r.fixes == 3000 and r.derived == {"sog_cog": 3000} and not r.epoch_time
    assert len(r.derived_fixes) == KEEP_DERIVED and r.derived_fixes[-1] == 2999
    assert len(r.ignored) == MAX_KINDS + 1 and r.ignored[OTHER_KINDS] == 3000 - MAX_KINDS
    assert r.rejected["junk"] > 0
    assert r.records == r.used + sum(r.rejected.values()) + sum(r.ignored.values())


def test_stream_waits_for_a_date_then_dates_the_fixes_before_it():
    """A date within date_wait_s dates the fixes before it too (read_nmea does the same)."""
    data = nmea(*(gga(hhmmss(43_200 + s), 25.0 + 0.001 * s) for s in range(5)))
    data += nmea(rmc(hhmmss(43_205), "150624", 25.005), gga(hhmmss(43_206), 25.006))
    stream, fixes = NmeaStream("dated", date_wait_s=10.0), []
    for line in data.splitlines():
        fixes += stream.feed(line)
    assert len(fixes) == 6 and stream.report.epoch_time  # 12:00:05 gave the date
    fixes += stream.flush()
    noon = 1718452800.0  # 2024-06-15T12:00:00Z
    assert [f.t_s for f in fixes] == [noon + s for s in range(7)]
    assert fixes == read_nmea_bytes(data)


def test_stream_without_a_date_goes_relative_and_stays_so():
    """A receiver that sends no date: after date_wait_s of receiver time the held fixes come
    out on relative time, and a date that turns up later does not make t_s jump."""
    stream, fixes, data = NmeaStream("undated", date_wait_s=10.0), [], b""

    def send(chunk: bytes) -> list:
        nonlocal data
        data += chunk
        return stream.feed_bytes(chunk)

    for s in range(11):
        fixes += send(nmea(gga(hhmmss(43_200 + s), 25.0 + 0.001 * s)))
    assert fixes == []  # 10 s of receiver time: still waiting for a date
    fixes += send(nmea(gga(hhmmss(43_211), 25.011)))
    assert [f.t_s for f in fixes] == [float(s) for s in range(10)] and not stream.report.epoch_time
    for s in range(12, 15):
        fixes += send(nmea(rmc(hhmmss(43_200 + s), "150624", 25.0 + 0.001 * s)))
    fixes += stream.flush()
    assert [f.t_s for f in fixes] == [float(s) for s in range(15)]
    assert not stream.report.epoch_time
    # the one difference from read_nmea, which has the whole file and so dates them all
    noon = 1718452800.0
    whole = read_nmea_bytes(data)
    assert [f.t_s for f in whole] == [noon + s for s in range(15)]
    assert [msgspec.structs.replace(f, t_s=0.0) for f in whole] == [msgspec.structs.replace(f, t_s=0.0) for f in fixes]


def read_nmea_bytes(data: bytes):
    stream = NmeaStream("bytes", date_wait_s=None, bounded=False)
    return stream.feed_bytes(data) + stream.flush()


def test_feed_after_flush_is_a_programming_error():
    stream = NmeaStream()
    stream.flush()
    with pytest.raises(RuntimeError):
        stream.feed(b"$GPGGA")


# ---------------------------------------------------------------------------------------
# Sockets: helpers


class Server:
    """A TCP server on 127.0.0.1: the n-th connection gets sessions[n] (a list of chunks, sent
    one sendall each) and is then closed; after the last session it holds the connection
    open, silent, until stopped."""

    def __init__(self, sessions: list[list[bytes]], pause_s: float = 0.0):
        self.sessions = list(sessions)
        self.pause_s = pause_s
        self.accepted = 0
        self.done = threading.Event()
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.done.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            with conn:
                self.accepted += 1
                if not self.sessions:
                    self.done.wait(30)
                    continue
                for chunk in self.sessions.pop(0):
                    conn.sendall(chunk)
                    if self.pause_s:
                        time.sleep(self.pause_s)  # the scenario: a receiver's pace
                if not self.sessions:
                    self.done.wait(30)

    def close(self):
        self.done.set()
        self.thread.join(5)
        self.sock.close()


class Consumer:
    """Iterates a source in a thread, as run_vessel does."""

    def __init__(self, source):
        self.source = source
        self.items: list = []
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            for item in self.source:
                self.items.append(item)
        except BaseException as error:  # noqa: BLE001 - handed to the test
            self.error = error

    def wait_for(self, n: int, timeout_s: float = 10.0) -> None:
        """Until n items have come."""
        self.wait_until(lambda: len(self.items) >= n, timeout_s)

    def wait_until(self, done, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not done() and self.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        return done()

    def reading(self) -> bool:
        """Its thread is inside the source (in a read, a connect or a backoff): a generator runs
        in one thread at a time, and this one only in the consumer's."""
        return inspect.getgeneratorstate(self.source._gen) == inspect.GEN_RUNNING

    def stop(self, stop: threading.Event, within_s: float = 1.5) -> float:
        t0 = time.monotonic()
        stop.set()
        self.thread.join(within_s + 2)
        took = time.monotonic() - t0
        assert not self.thread.is_alive(), "the source did not stop"
        assert took < within_s, f"stopping took {took:.2f} s"
        assert self.error is None, self.error
        return took


def as_fixes(items) -> list:
    """The GnssFix messages, checked: in order, seq counting up, t_s as the tuple's."""
    for i, (t_s, msg) in enumerate(items):
        assert isinstance(msg, GnssFix) and msg.seq == i and msg.t_s == t_s
    assert all(b[0] > a[0] for a, b in zip(items, items[1:]))
    return [msg for _, msg in items]


def same(msgs: list[GnssFix], fixes) -> bool:
    fields = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg", "heading_deg", "fix", "hdop", "sats")
    return [tuple(getattr(m, k) for k in fields) for m in msgs] == [tuple(getattr(f, k) for k in fields) for f in fixes]


def lines_of(name: str) -> list[bytes]:
    """A log's lines, each with its line end (signalk-gps.log's last line has none: a live
    reader would wait for it; the fixes read_nmea gives do not change)."""
    lines = (NMEA / name).read_bytes().splitlines(keepends=True)
    if not lines[-1].endswith((b"\n", b"\r")):
        lines[-1] += b"\r\n"
    return lines


def check_live_fixes(source, consumer, expected) -> None:
    """What the source yielded is read_nmea's fixes but for the last epoch or two (the last
    waits for an epoch that never comes; the one before too when its speed or course is
    derived from the last one's position), and flushing its stream gives those."""
    msgs = as_fixes(consumer.items)
    assert len(expected) - 2 <= len(msgs) <= len(expected) - 1
    assert same(msgs, expected[: len(msgs)])
    assert source.nmea.flush() == expected[len(msgs) :]


# ---------------------------------------------------------------------------------------
# nmea-tcp


def test_tcp_gives_read_nmeas_fixes_across_a_dropped_connection():
    lines = lines_of("signalk-gps.log")
    cut = 2000  # the server drops the connection after this line, the source reconnects
    server = Server([lines[:cut], lines[cut:]])
    stop = threading.Event()
    source = NmeaTcpSource("127.0.0.1", server.port, stop=stop, backoff_s=0.05)
    consumer = Consumer(source)
    expected, expected_report = read_log(NMEA / "signalk-gps.log")
    try:
        consumer.wait_until(lambda: source.report.lines == len(lines))
        consumer.stop(stop)
    finally:
        server.close()
    assert server.accepted == source.connections == 2
    # signalk's last GGA has no RMC: its speed is derived, so the last two epochs wait
    check_live_fixes(source, consumer, expected)
    assert report_dict(source.report) == report_dict(expected_report)


def test_tcp_line_cut_by_a_drop_is_counted_not_glued(tmp_path):
    lines = lines_of("ublox-8.log")
    k = 301
    half = lines[k][: len(lines[k]) // 2]
    server = Server([lines[:k] + [half], lines[k + 1 :]])
    stop = threading.Event()
    source = NmeaTcpSource("127.0.0.1", server.port, stop=stop, backoff_s=0.05)
    consumer = Consumer(source)
    # what the source saw: the half line as a line of its own
    path = tmp_path / "cut.log"
    path.write_bytes(b"".join(lines[:k]) + half + b"\n" + b"".join(lines[k + 1 :]))
    expected, expected_report = read_log(path)
    try:
        consumer.wait_until(lambda: source.report.lines == expected_report.lines)
        consumer.stop(stop)
    finally:
        server.close()
    assert source.connections == 2
    check_live_fixes(source, consumer, expected)
    assert report_dict(source.report) == report_dict(expected_report)
    assert source.report.rejected["no_checksum"] == read_log(NMEA / "ublox-8.log")[1].rejected["no_checksum"] + 1


def test_tcp_junk_and_binary_garbage_are_counted_not_raised(tmp_path):
    rng = random.Random(7)
    data = b""
    for i, line in enumerate(lines_of("ublox-8.log")):
        if i % 10 == 0:
            data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 80)))
        if i % 37 == 0:
            data += b"$GPGGA,12\x00\xff*ZZ\r\n$$$!!!\r\n"
        data += line
    chunks, i = [], 0
    while i < len(data):  # cut anywhere, as TCP does
        n = rng.randint(1, 500)
        chunks.append(data[i : i + n])
        i += n
    server = Server([chunks])
    stop = threading.Event()
    source = NmeaTcpSource("127.0.0.1", server.port, stop=stop)
    consumer = Consumer(source)
    path = tmp_path / "garbage.log"
    path.write_bytes(data)
    expected, expected_report = read_log(path)
    try:
        consumer.wait_until(lambda: source.report.lines == expected_report.lines)
        consumer.stop(stop)
    finally:
        server.close()
    check_live_fixes(source, consumer, expected)
    assert report_dict(source.report) == report_dict(expected_report)
    r = source.report
    assert r.rejected["junk"] > 50 and sum(r.rejected.values()) > r.rejected["junk"]
    assert len(expected) >= 60  # the garbage cost a few fixes at most (ublox-8 has 72)


def test_tcp_silent_connection_is_dropped_and_made_again():
    # two dated epochs, then the connection stays open and silent
    server = Server([nmea(rmc("120000", "150624", 25.0), rmc("120001", "150624", 25.001)).splitlines(keepends=True)])
    stop = threading.Event()
    source = NmeaTcpSource("127.0.0.1", server.port, stop=stop, backoff_s=0.05, idle_timeout_s=0.3)
    consumer = Consumer(source)
    try:
        consumer.wait_until(lambda: source.connections >= 2, 5.0)
        consumer.stop(stop)
    finally:
        server.close()
    assert source.connections >= 2
    assert [m.t_s for m in as_fixes(consumer.items)] == [1718452800.0]  # the second is still open


def test_tcp_gives_up_after_max_attempts():
    port = free_port()
    source = NmeaTcpSource("127.0.0.1", port, backoff_s=0.01, backoff_max_s=0.02, max_attempts=3)
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="gave up after 3 attempts"):
        list(source)
    assert time.monotonic() - t0 < 2


def free_port() -> int:
    """A port that nothing listens on (just released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------
# nmea-udp


def test_udp_datagrams_of_several_lines(tmp_path):
    lines = lines_of("ublox-8.log")
    rng = random.Random(3)
    datagrams, i = [], 0
    while i < len(lines):
        n = rng.randint(1, 6)
        datagram = b"".join(lines[i : i + n])
        if rng.random() < 0.3:
            datagram = datagram.rstrip(b"\r\n")  # the datagram's end ends its last line
        datagrams.append(datagram)
        i += n
    datagrams.insert(40, bytes(range(256)))  # binary garbage: counted
    stop = threading.Event()
    source = NmeaUdpSource(0, stop=stop)
    assert source.address[0] == "127.0.0.1"
    consumer = Consumer(source)
    path = tmp_path / "udp.log"
    path.write_bytes(b"".join(d if d.endswith(b"\n") else d + b"\n" for d in datagrams))
    expected, expected_report = read_log(path)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k, datagram in enumerate(datagrams):
                tx.sendto(datagram, source.address)
                if k % 20 == 19:
                    time.sleep(0.002)  # loopback drops nothing at this pace
        consumer.wait_until(lambda: source.datagrams == len(datagrams))
        consumer.stop(stop)
    finally:
        source.close()
    assert source.datagrams == len(datagrams)
    check_live_fixes(source, consumer, expected)
    assert report_dict(source.report) == report_dict(expected_report)
    assert source.report.rejected["junk"] >= 1


def test_udp_relative_time_without_a_date_still_increases():
    stop = threading.Event()
    source = NmeaUdpSource(0, stop=stop)
    consumer = Consumer(source)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for s in range(20):  # 20 s of receiver time, sent at once; GGA only
                tx.sendto(nmea(gga(hhmmss(86_390 + s), 25.0 + 0.001 * s)), source.address)  # over midnight
            tx.sendto(nmea(rmc(hhmmss(86_410), "150624", 25.02)), source.address)  # a late date
            tx.sendto(nmea(gga(hhmmss(86_411), 25.021)), source.address)
        consumer.wait_for(21)
        consumer.stop(stop)
    finally:
        source.close()
    # held for a date for 10 s of receiver time, then relative; the late date changes nothing
    assert [m.t_s for m in as_fixes(consumer.items)] == [float(s) for s in range(21)]
    assert not source.report.epoch_time


# ---------------------------------------------------------------------------------------
# Stopping, with nothing arriving


def test_stop_is_honoured_with_no_data(caplog):
    silent = Server([])  # accepts, says nothing
    sources = [
        ("tcp silent", NmeaTcpSource("127.0.0.1", silent.port, stop=threading.Event())),
        ("tcp refused, in backoff", NmeaTcpSource("127.0.0.1", free_port(), stop=threading.Event(), backoff_s=5.0)),
        ("udp", NmeaUdpSource(0, stop=threading.Event())),
    ]
    try:
        consumers = [Consumer(source) for _, source in sources]
        # each where it waits for data: connected, in its backoff (it says so, once), reading
        silent_tcp, refused_tcp, udp = consumers
        assert silent_tcp.wait_until(lambda: silent_tcp.source.connections == 1 and silent_tcp.reading(), 5.0)
        assert refused_tcp.wait_until(lambda: "retrying with backoff" in caplog.text and refused_tcp.reading(), 5.0)
        assert udp.wait_until(udp.reading, 5.0)
        for (label, source), consumer in zip(sources, consumers):
            took = consumer.stop(source.stop, within_s=1.5)
            assert consumer.items == [], label
            assert took < 1.5, label
    finally:
        silent.close()
    assert silent.accepted == 1


def test_close_ends_a_source_from_another_thread():
    source = NmeaUdpSource(0)
    consumer = Consumer(source)
    assert consumer.wait_until(consumer.reading, 5.0)  # close() comes from another thread than the reading one
    t0 = time.monotonic()
    source.close()
    consumer.thread.join(3)
    assert not consumer.thread.is_alive() and time.monotonic() - t0 < 1.5
    never_started = NmeaUdpSource(0)
    never_started.close()
    assert list(never_started) == []


# ---------------------------------------------------------------------------------------
# open_source


def test_open_source_specs():
    stop = threading.Event()
    tcp = open_source("nmea-tcp:127.0.0.1:10110", stop=stop)
    assert isinstance(tcp, NmeaTcpSource) and tcp.stop is stop and tcp.live
    assert (tcp.host, tcp.port) == ("127.0.0.1", 10110)
    assert open_source("nmea-tcp:[::1]:10110").host == "::1"
    udp = open_source("nmea-udp:0", stop=stop)
    assert isinstance(udp, NmeaUdpSource) and udp.address[0] == "127.0.0.1" and udp.stop is stop
    udp.close()
    udp = open_source("nmea-udp:127.0.0.1:0")
    assert udp.address[0] == "127.0.0.1"
    udp.close()
    for bad in (
        "nmea-tcp:",
        "nmea-tcp:10110",
        "nmea-tcp:host:0",
        "nmea-tcp:host:port",
        "nmea-udp:",
        "nmea-udp:70000",
        "gpsd:x",
    ):
        with pytest.raises(ValueError):
            open_source(bad)
    assert is_live("nmea-tcp:h:1") and is_live("nmea-udp:1")
    assert not is_live("nmea:x.log") and not is_live("sim:") and not is_live("csv:x.csv")


def test_stream_with_a_clock_puts_a_time_after_a_long_silence_on_the_right_day():
    """A time of day alone cannot tell 13 h later from 11 h earlier; a live stream's host
    clock can. The receiver is silent from 10:00:01 on the 15th to 23:00 on the 16th."""
    now = [0.0]
    before = [rmc("100000", "150624", 25.0), rmc("100001", "150624", 25.001)]
    after = [rmc("230000", "160624", 25.5), rmc("230001", "160624", 25.501)]
    with_clock, without = NmeaStream("clock", clock=lambda: now[0]), NmeaStream("no clock")
    fixes = {with_clock: [], without: []}
    for stream in fixes:
        now[0] = 0.0
        for i, body in enumerate(before):
            now[0] = float(i)
            fixes[stream] += stream.feed_bytes(nmea(body))
        for i, body in enumerate(after):
            now[0] = 1.0 + 37 * 3600 - 1 + i
            fixes[stream] += stream.feed_bytes(nmea(body))
        fixes[stream] += stream.flush()
    day = 1718409600.0  # 2024-06-15T00:00:00Z
    assert [f.t_s for f in fixes[with_clock]] == [day + 36000, day + 36001, day + 169200, day + 169201]
    assert [f.t_s for f in fixes[without]] == [day + 36000, day + 36001]
    assert without.report.rejected == {"out_of_order": 2} and not with_clock.report.rejected


def test_a_line_that_never_ends_is_cut_and_counted():
    stream = NmeaStream("endless")
    good = nmea(rmc("120000", "150624", 25.0), rmc("120001", "150624", 25.001), rmc("120002", "150624", 25.002))
    fixes = stream.feed_bytes(b"\x01" * 10_000)  # binary with no line end: not kept whole
    assert stream.report.lines == 1 and stream.report.rejected["junk"] == 1
    fixes += stream.feed_bytes(good) + stream.flush()
    assert len(fixes) == 3 and stream.report.lines == 4
