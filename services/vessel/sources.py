"""What a vessel agent publishes, as a time-ordered stream of messages.

``sim:`` runs the Otter simulator (its options are `propwatch simulate`'s); ``csv:PATH`` and
``nmea:PATH`` replay a log. Each yields (t_s, message) with GnssFix and, where the source has
commands, the PropulsionCommand in force from that fix on.

Live sources read NMEA 0183 from a receiver as it comes, through the same reader as
``nmea:PATH`` (services.logs.NmeaStream), propulsion sentences (TRC, TRD, RPM) included: the
vessel profile maps their thrusters and turns them into rpm.

- ``nmea-tcp:HOST:PORT`` connects to a TCP server that sends NMEA lines (a receiver's or a
  serial-to-TCP bridge's NMEA port, or gpsd's raw NMEA port), and reconnects with a bounded
  exponential backoff when the connection cannot be made or drops. The reader's state (epoch
  in progress, date, last position) carries over a reconnect, so a fix split by a drop is
  still assembled; the unfinished line of a dropped connection is counted, not glued to the
  next one's first line. IPv6: ``nmea-tcp:[::1]:10110``.
- ``nmea-udp:PORT`` binds 127.0.0.1:PORT (``nmea-udp:HOST:PORT`` chooses the address, e.g.
  ``nmea-udp:0.0.0.0:10110`` for a receiver broadcasting on the LAN) and reads datagrams of
  one or more lines each; a datagram's end ends its last line. One receiver per port: the
  datagrams of two senders would interleave their epochs.

They yield (t_s, GnssFix) as fixes complete (one epoch late, two when speed and course have to
be derived from positions) and (t_s, PropulsionCommand) as each epoch's commands do (before the
fix of their epoch), never end by themselves, and stop when the ``stop`` event given to
open_source is set, or when closed (``close()``, from any thread); every socket has a timeout
(``poll_s``, 0.5 s) so a stop is noticed within about half a second even when nothing arrives.
Bad bytes never raise: they are counted by reason in ``source.report`` (a LogReport).

Time: t_s (in the tuple and in the GnssFix alike) is the receiver's time, UTC epoch seconds
once a date has been seen (relative seconds from the first fix, still increasing, for a
receiver that never sends one: see NmeaStream). run_vessel paces by it: it holds a message
until (t_s - t0) / speed wall seconds after it started. A live stream arrives in real time and
each fix at least one epoch after its time, so at speed 1 (or above) nothing is held, as long as
the receiver's clock does not run ahead of the host's monotonic clock: a server sending a
backlog in a burst, a receiver time jump forward, or host clock drift over days would make
run_vessel hold fixes back. Speed means nothing for a live source: callers should run live
sources at speed 0 (``is_live(spec)``, or the source's ``live`` attribute, tells them apart).
"""

from __future__ import annotations

import logging
import socket
import threading
import time

from schemas.messages import GnssFix, PropulsionCommand
from services.logs import LogCommand, LogFix, NmeaStream, read_log
from services.profile import OTTER, VesselProfile
from services.sim.simulator import SimConfig, simulate

log = logging.getLogger("propwatch.vessel.sources")

LIVE_KINDS = ("nmea-tcp", "nmea-udp", "mavlink", "ros2")


def gnss_fix(f: LogFix, seq: int) -> GnssFix:
    return GnssFix(
        t_s=f.t_s,
        lat_deg=f.lat_deg,
        lon_deg=f.lon_deg,
        sog_mps=f.sog_mps,
        cog_deg=f.cog_deg,
        fix=f.fix,
        hdop=f.hdop,
        sats=f.sats,
        heading_deg=f.heading_deg,
        seq=seq,
    )


def propulsion_command(c: LogCommand, seq: int) -> PropulsionCommand:
    return PropulsionCommand(
        t_s=c.t_s,
        port_rpm_cmd=c.port_rpm_cmd,
        stbd_rpm_cmd=c.stbd_rpm_cmd,
        port_rpm_meas=c.port_rpm_meas,
        stbd_rpm_meas=c.stbd_rpm_meas,
        seq=seq,
    )


class Sequencer:
    """A live source's records as (t_s, message), each key numbered from 0 (GnssFix.seq and
    PropulsionCommand.seq: the shore counts what a link lost by them)."""

    def __init__(self) -> None:
        self.fixes = 0  # the next GnssFix.seq
        self.commands = 0

    def messages(self, records):
        for record in records:
            if isinstance(record, LogCommand):
                yield record.t_s, propulsion_command(record, self.commands)
                self.commands += 1
            else:
                yield record.t_s, gnss_fix(record, self.fixes)
                self.fixes += 1


def from_log_columns(log: dict):
    """The simulator's columns as messages (a command with every fix, as the autopilot sends)."""
    for i in range(len(log["t_s"])):
        t = float(log["t_s"][i])
        yield (
            t,
            PropulsionCommand(
                t_s=t, port_rpm_cmd=float(log["port_rpm_cmd"][i]), stbd_rpm_cmd=float(log["stbd_rpm_cmd"][i]), seq=i
            ),
        )
        yield (
            t,
            GnssFix(
                t_s=t,
                lat_deg=float(log["lat_deg"][i]),
                lon_deg=float(log["lon_deg"][i]),
                sog_mps=float(log["sog_mps"][i]),
                cog_deg=float(log["cog_deg"][i]),
                fix="gps",
                seq=i,
            ),
        )


def from_log_file(path: str, profile: VesselProfile = OTTER):
    fixes, _ = read_log(path, profile=profile)
    for i, f in enumerate(fixes):
        if f.port_rpm_cmd is not None and f.stbd_rpm_cmd is not None:
            yield (
                f.t_s,
                PropulsionCommand(
                    t_s=f.t_s,
                    port_rpm_cmd=f.port_rpm_cmd,
                    stbd_rpm_cmd=f.stbd_rpm_cmd,
                    port_rpm_meas=f.port_rpm_meas,
                    stbd_rpm_meas=f.stbd_rpm_meas,
                    seq=i,
                ),
            )
        yield f.t_s, gnss_fix(f, i)


# ---------------------------------------------------------------------------------------
# Live NMEA


class LiveNmeaSource:
    """An iterator of (t_s, GnssFix | PropulsionCommand) read from a socket; see the module
    docstring.

    ``report`` is the NmeaStream's LogReport (lines, records, rejections by reason, ignored
    types), ``nmea`` the stream itself (``nmea.flush()`` after the source has ended gives the
    records still waiting for the next epoch), ``sequencer`` numbers what was yielded."""

    live = True

    def __init__(self, name: str, stop: threading.Event | None, poll_s: float, profile: VesselProfile):
        if poll_s <= 0:
            raise ValueError("poll_s must be > 0")
        self.name = name
        self.stop = stop if stop is not None else threading.Event()
        self.poll_s = poll_s
        self.nmea = NmeaStream(name, clock=time.monotonic, profile=profile)
        self.sequencer = Sequencer()
        self._closed = False
        self._gen = self._run()
        self._running = threading.Lock()  # held while a thread runs the generator

    @property
    def report(self):
        return self.nmea.report

    def __iter__(self):
        return self

    def __next__(self):
        with self._running:
            return next(self._gen)

    def close(self) -> None:
        """End the source (from any thread): it returns within poll_s, sockets closed. A
        generator another thread is running is left to see ``_closed`` (closing it from here
        then crashed the interpreter: a segfault in CI, not the ValueError CPython promises)."""
        self._closed = True
        if self._running.acquire(blocking=False):  # nobody runs it: close it at once
            try:
                self._gen.close()
            finally:
                self._running.release()

    def _halted(self) -> bool:
        return self._closed or self.stop.is_set()

    def _sleep(self, seconds: float) -> bool:
        """Wait, noticing a stop or close within poll_s; True when halted."""
        end = time.monotonic() + seconds
        while not self._halted():
            left = end - time.monotonic()
            if left <= 0:
                return False
            self.stop.wait(min(left, self.poll_s))
        return True

    def _summary(self) -> str:
        r = self.report
        return f"{r.lines} lines, {r.fixes} fixes, {r.top_rejections(3)}"

    def _run(self):
        raise NotImplementedError


class NmeaTcpSource(LiveNmeaSource):
    """``nmea-tcp:HOST:PORT``. Reconnects after backoff_s, doubling up to backoff_max_s while
    attempts keep failing (a refused or timed-out connect, or a connection dropped before any
    byte came); the backoff starts again at backoff_s after a connection that delivered data.
    With ``max_attempts``, that many failures in a row end the source with ConnectionError;
    by default it retries for ever (a vessel agent may start before its receiver). A
    connection silent for ``idle_timeout_s`` (a receiver that stopped talking, a half-open
    connection over a radio link that died without a FIN) is dropped and made again; TCP
    keepalive is on as well. A connect takes at most ``connect_timeout_s`` (name resolution
    is the system's and is not bounded by it: give an address where that matters)."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        stop: threading.Event | None = None,
        poll_s: float = 0.5,
        connect_timeout_s: float = 1.0,
        backoff_s: float = 0.5,
        backoff_max_s: float = 10.0,
        max_attempts: int | None = None,
        idle_timeout_s: float | None = 10.0,
        profile: VesselProfile = OTTER,
    ):
        if not 0 < backoff_s <= backoff_max_s:
            raise ValueError("need 0 < backoff_s <= backoff_max_s")
        if max_attempts is not None and max_attempts < 1:
            raise ValueError("max_attempts must be >= 1 (or None: for ever)")
        super().__init__(f"nmea-tcp:{_join(host, port)}", stop, poll_s, profile)
        self.host, self.port = host, port
        self.connect_timeout_s = connect_timeout_s
        self.backoff_s, self.backoff_max_s, self.max_attempts = backoff_s, backoff_max_s, max_attempts
        self.idle_timeout_s = idle_timeout_s
        self.connections = 0  # connections made so far

    def _run(self):
        delay, failures = self.backoff_s, 0
        while not self._halted():
            got_data, why = False, None
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as err:
                why = f"cannot connect: {err}"
            else:
                self.connections += 1
                if failures:
                    log.info("%s: connected after %d failed attempts", self.name, failures)
                try:
                    sock.settimeout(self.poll_s)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
                    last_data = time.monotonic()
                    while not self._halted():
                        try:
                            data = sock.recv(65536)
                        except TimeoutError:
                            if self.idle_timeout_s is not None and time.monotonic() - last_data > self.idle_timeout_s:
                                why = f"nothing received for {self.idle_timeout_s:g} s"
                                break
                            continue
                        except OSError as err:
                            why = f"connection lost: {err}"
                            break
                        if not data:
                            why = "connection closed by the server"
                            break
                        got_data, last_data = True, time.monotonic()
                        yield from self.sequencer.messages(self.nmea.feed_bytes(data))
                finally:
                    sock.close()
                if self._halted():
                    break  # an unfinished line stays in the stream, for nmea.flush()
                yield from self.sequencer.messages(self.nmea.end_line())
            if self._halted():
                break
            if got_data:
                delay, failures = self.backoff_s, 0
                log.warning("%s: %s (%s); reconnecting in %.1f s", self.name, why, self._summary(), delay)
            else:
                failures += 1
                if self.max_attempts is not None and failures >= self.max_attempts:
                    raise ConnectionError(f"{self.name}: {why}; gave up after {failures} attempts in a row")
                if failures == 1:  # once per burst; the recovery is logged too
                    log.warning("%s: %s; retrying with backoff up to %.1f s", self.name, why, self.backoff_max_s)
            if self._sleep(delay):
                break
            if not got_data:
                delay = min(delay * 2.0, self.backoff_max_s)
        log.info("%s: stopped (%s)", self.name, self._summary())


class NmeaUdpSource(LiveNmeaSource):
    """``nmea-udp:[HOST:]PORT``. The socket is bound when the source is made (so a port in use
    fails at once, with OSError); ``address`` is where it is bound (port 0: the one the system
    chose)."""

    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        *,
        stop: threading.Event | None = None,
        poll_s: float = 0.5,
        rcvbuf_bytes: int = 1 << 20,
        profile: VesselProfile = OTTER,
    ):
        family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE)[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            try:  # room for a burst (a 10 Hz receiver, a slow consumer); the kernel may cap it
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            except OSError:
                pass
            sock.bind(addr)
            sock.settimeout(poll_s)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self.address = sock.getsockname()
        super().__init__(f"nmea-udp:{_join(self.address[0], self.address[1])}", stop, poll_s, profile)
        self.datagrams = 0  # datagrams received so far

    def close(self) -> None:
        super().close()
        if self._gen.gi_frame is None:  # finished or never started: nothing else closes it
            self._sock.close()

    def _run(self):
        sock = self._sock
        try:
            while not self._halted():
                try:
                    data, _ = sock.recvfrom(65535)
                except TimeoutError:
                    continue
                except OSError as err:  # e.g. ICMP errors surfacing on some systems
                    if self._halted():
                        break
                    log.warning("%s: %s", self.name, err)
                    if self._sleep(self.poll_s):
                        break
                    continue
                self.datagrams += 1
                yield from self.sequencer.messages(self.nmea.feed_datagram(data))
        finally:
            sock.close()
        log.info("%s: stopped (%d datagrams, %s)", self.name, self.datagrams, self._summary())


def _join(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _host_port(kind: str, arg: str, default_host: str | None = None) -> tuple[str, int]:
    host, sep, port = arg.rpartition(":")
    if not sep:
        host = default_host
    example = "nmea-tcp:192.168.1.10:10110" if kind == "nmea-tcp" else "nmea-udp:10110 or nmea-udp:0.0.0.0:10110"
    if host is not None:
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not host or not port.isdigit() or not (0 if kind == "nmea-udp" else 1) <= int(port) <= 65535:
        raise ValueError(
            f"{kind}: needs {'HOST:PORT' if kind == 'nmea-tcp' else '[HOST:]PORT'}, e.g. {example} (got {arg!r})"
        )
    return host, int(port)


def is_live(spec: str) -> bool:
    """Whether the source reads a receiver as it comes (run it at speed 0)."""
    return spec.partition(":")[0] in LIVE_KINDS


def open_source(
    spec: str,
    sim_config: SimConfig | None = None,
    *,
    stop: threading.Event | None = None,
    profile: VesselProfile = OTTER,
):
    """The messages of a source. ``stop`` ends a live source (nmea-tcp, nmea-udp, mavlink,
    ros2) when set: pass the agent's stop event so that a signal ends it even when no data is
    arriving; replay sources ignore it (run_vessel stops them). ``profile`` maps the vessel's
    thrusters and says how its commands become rpm."""
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        if sim_config is None:
            raise ValueError("a sim: source needs the simulator's options")
        return from_log_columns(simulate(sim_config))
    if kind in ("csv", "nmea"):
        if not arg:
            raise ValueError(f"{kind}: needs a path, e.g. {kind}:run.{kind if kind == 'csv' else 'log'}")
        return from_log_file(arg, profile)
    if kind == "nmea-tcp":
        host, port = _host_port(kind, arg)
        return NmeaTcpSource(host, port, stop=stop, profile=profile)
    if kind == "nmea-udp":
        host, port = _host_port(kind, arg, default_host="127.0.0.1")
        return NmeaUdpSource(port, host, stop=stop, profile=profile)
    if kind == "mavlink":  # pymavlink and rosbags load only for their own sources
        from services.vessel.mavlink_source import open_mavlink

        return open_mavlink(arg, profile, stop=stop)
    if kind == "ros2":
        from services.vessel.ros2_source import open_ros2

        return open_ros2(arg, profile, stop=stop)
    raise ValueError(
        f"unknown source {spec!r}: use sim:, csv:PATH, nmea:PATH, nmea-tcp:HOST:PORT, nmea-udp:[HOST:]PORT, "
        "mavlink:udpin:HOST:PORT (udpout:, tcp:, a serial device) or ros2:ENDPOINT"
    )
