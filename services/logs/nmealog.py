"""NMEA 0183 logs: frame each line into sentences, decode the ones we use with pynmeagps, and
assemble one fix per epoch (the UTC time of day the sentences carry).

Framing is ours, decoding is pynmeagps's: the file is read as bytes and split into lines, each
line is split at sentence start characters (``$`` or ``!`` followed by an upper-case letter,
as NMEA reserves both), and each candidate sentence is checked (printable ASCII, ``*hh``
checksum) before pynmeagps sees it, one sentence at a time, so one bad line never stops a file.

Epochs: a sentence with a time of day (RMC, GGA, GLL, ZDA) joins the open epoch when its time
is equal, opens the next one when later, and is refused (``out_of_order``) when earlier; a
jump back of more than 12 h is taken as midnight rollover. Sentences without a time (VTG, HDT,
HDG) join the open epoch. Within an epoch the better source wins: position GGA > RMC > GLL,
speed and course RMC > VTG, heading HDT > HDG, date ZDA > RMC.
"""

from __future__ import annotations

import calendar
import datetime
import math
import re
from dataclasses import dataclass
from pathlib import Path

from pynmeagps import (
    GET,
    VALCKSUM,
    NMEAMessageError,
    NMEAParseError,
    NMEAReader,
    NMEAStreamError,
    NMEATypeError,
)

from .records import (
    COG_OUT_OF_RANGE,
    HEADING_OUT_OF_RANGE,
    KNOT_MPS,
    LAT_OUT_OF_RANGE,
    LON_OUT_OF_RANGE,
    MAX_SOG_MPS,
    NOT_FINITE,
    OUT_OF_ORDER,
    SOG_OUT_OF_RANGE,
    STATIONARY_SOG_MPS,
    LogFix,
    LogReport,
    NoUsableFix,
    check_angle,
    check_position,
    check_sog,
    wrap_360,
)

# Reasons a sentence (or a stretch of a line) is refused.
JUNK = "junk"  # not a sentence: no start character, or bytes after a sentence's checksum
BAD_CHARACTER = "bad_character"  # a byte outside printable ASCII inside a sentence
NO_CHECKSUM = "no_checksum"  # no "*hh": usually a truncated line
CHECKSUM = "checksum"  # checksum wrong or garbled
MALFORMED = "malformed"  # checksum right but the address field is not NMEA
PARSE_ERROR = "parse_error"  # pynmeagps refused the sentence
NO_FIX = "no_fix"  # void: RMC/GLL status V, GGA quality 0, mode indicator N
NOT_GNSS = "not_gnss"  # estimated (dead reckoning), manual or simulated position
NO_DATA = "no_data"  # VTG/HDT/HDG with its value fields empty
NO_TIME = "no_time"  # RMC/GGA/GLL/ZDA without a time of day
BAD_TIME = "bad_time"  # time of day present but not a valid hhmmss(.ss)
NO_EPOCH = "no_epoch"  # VTG/HDT/HDG before any timed sentence: no epoch to join
NO_POSITION = "no_position"  # RMC/GGA/GLL claiming a fix but with empty lat/lon
BAD_FIELD = "bad_field"  # a field that is not what the sentence defines (hemisphere, unit...)
BAD_DATE = "bad_date"
HDOP_OUT_OF_RANGE = "hdop_out_of_range"
SATS_OUT_OF_RANGE = "sats_out_of_range"
SENTENCE_REASONS = frozenset(
    {
        JUNK, BAD_CHARACTER, NO_CHECKSUM, CHECKSUM, MALFORMED, PARSE_ERROR, NO_FIX, NOT_GNSS,
        NO_DATA, NO_TIME, BAD_TIME, NO_EPOCH, NO_POSITION, BAD_FIELD, BAD_DATE,
        HDOP_OUT_OF_RANGE, SATS_OUT_OF_RANGE, NOT_FINITE, COG_OUT_OF_RANGE,
        HEADING_OUT_OF_RANGE, OUT_OF_ORDER, LAT_OUT_OF_RANGE, LON_OUT_OF_RANGE,
        SOG_OUT_OF_RANGE,
    }
)  # fmt: skip

# Reasons an epoch gives no fix; the epoch's sentences are counted under them.
UNPOSITIONED_EPOCH = "unpositioned_epoch"  # valid sentences but no position in the epoch
NO_VELOCITY = "no_velocity"  # no speed, and no neighbour close enough to derive it from
NO_COURSE = "no_course"  # moving, no course, and no neighbour to derive it from
POSITION_JUMP = "position_jump"  # speed derived from positions above MAX_SOG_MPS
OUT_OF_ORDER_DATE = "out_of_order_date"  # time of day in order but the date goes back
EPOCH_REASONS = frozenset(
    {UNPOSITIONED_EPOCH, NO_VELOCITY, NO_COURSE, POSITION_JUMP, OUT_OF_ORDER_DATE}
)

MAX_DERIVE_GAP_S = 5.0
"""Speed and course are derived from positions no further apart in time than this."""

COMMENT = "comment"  # ignored-key for '#' lines (the gpsd test logs carry a '#' header)

USED = frozenset({"RMC", "GGA", "GLL", "VTG", "HDT", "HDG", "ZDA"})

# GGA quality indicator -> fix kind; 0 is no fix, 6/7/8 (estimated, manual, simulator) are not
# GNSS measurements. 3 (PPS) is a valid plain fix; 9 is used by some receivers for SBAS.
GGA_FIX = {1: "gps", 2: "dgps", 3: "gps", 4: "rtk_fixed", 5: "rtk_float", 9: "dgps"}
GGA_NOT_GNSS = {6, 7, 8}

_DAY_MS = 86_400_000
_HALF_DAY_MS = _DAY_MS // 2

# Everything pynmeagps raises. Only the seven standard sentence types above reach it, and for
# those its only code paths wrap every conversion error in NMEATypeError (read in pynmeagps
# 1.1.8's nmeamessage.py, and 60 000 randomly garbled sentences with valid checksums raised
# nothing else), so no broad except is needed.
_PYNMEAGPS_ERRORS = (NMEAParseError, NMEAMessageError, NMEATypeError, NMEAStreamError)

_START = re.compile(rb"[$!](?=[A-Z$!])")
_PRINTABLE = re.compile(rb"[\x20-\x7e]*")
_HEX2 = re.compile(rb"[0-9A-Fa-f]{2}")
_ADDRESS = re.compile(r"[A-Z][A-Z0-9]{2,}")
_DMM = re.compile(r"\d{4,5}\.\d*")


class _Refused(Exception):
    def __init__(self, reason: str):
        self.reason = reason


class _Ignored(Exception):
    def __init__(self, kind: str):
        self.kind = kind


@dataclass(slots=True)
class _Obs:
    """What one sentence says, with the rank of its source (higher wins within an epoch)."""

    tod_ms: int | None = None
    date: datetime.date | None = None
    date_rank: int = 0
    lat: float | None = None
    lon: float | None = None
    pos_rank: int = 0
    sog: float | None = None
    cog: float | None = None
    vel_rank: int = 0
    heading: float | None = None
    heading_rank: int = 0
    fix: str | None = None
    hdop: float | None = None
    sats: int | None = None


@dataclass(slots=True)
class _Epoch:
    key_ms: int  # day index * 86 400 000 + time of day in ms
    n: int = 0  # sentences merged into it
    date: datetime.date | None = None
    date_rank: int = 0
    lat: float | None = None
    lon: float | None = None
    pos_rank: int = 0
    sog: float | None = None
    sog_rank: int = 0
    cog: float | None = None
    cog_rank: int = 0
    heading: float | None = None
    heading_rank: int = 0
    fix: str | None = None
    hdop: float | None = None
    sats: int | None = None

    def merge(self, o: _Obs) -> None:
        self.n += 1
        if o.date is not None and o.date_rank >= self.date_rank:
            self.date, self.date_rank = o.date, o.date_rank
        if o.lat is not None and o.pos_rank >= self.pos_rank:
            self.lat, self.lon, self.pos_rank = o.lat, o.lon, o.pos_rank
        if o.sog is not None and o.vel_rank >= self.sog_rank:
            self.sog, self.sog_rank = o.sog, o.vel_rank
        if o.cog is not None and o.vel_rank >= self.cog_rank:
            self.cog, self.cog_rank = o.cog, o.vel_rank
        if o.heading is not None and o.heading_rank >= self.heading_rank:
            self.heading, self.heading_rank = o.heading, o.heading_rank
        if o.fix is not None:
            self.fix, self.hdop, self.sats = o.fix, o.hdop, o.sats


# ---------------------------------------------------------------------------------------
# Framing


def _pieces(line: bytes):
    """The candidate sentences of a line, and any junk before them, in order."""
    starts = [m.start() for m in _START.finditer(line)]
    if not starts:
        if line.strip():
            yield line
        return
    if line[: starts[0]].strip():
        yield line[: starts[0]]
    for a, b in zip(starts, starts[1:] + [len(line)]):
        if b - a > 1:  # a lone start character before another one ("$$GPRMC") is a stutter
            yield line[a:b]


def _frame(piece: bytes) -> tuple[str, bytes, bool]:
    """Check one candidate sentence; return (address, sentence bytes, trailing junk?)."""
    if piece[:1] not in (b"$", b"!"):
        raise _Refused(JUNK)
    star = piece.find(b"*")
    if star < 0:
        raise _Refused(NO_CHECKSUM)
    body, given = piece[1:star], piece[star + 1 : star + 3]
    if not _PRINTABLE.fullmatch(body):
        raise _Refused(BAD_CHARACTER)
    if not _HEX2.fullmatch(given):
        raise _Refused(CHECKSUM)
    checksum = 0
    for byte in body:
        checksum ^= byte
    if checksum != int(given, 16):
        raise _Refused(CHECKSUM)
    address = body.split(b",", 1)[0].decode("ascii")
    if not _ADDRESS.fullmatch(address):
        raise _Refused(MALFORMED)
    return address, piece[: star + 3], bool(piece[star + 3 :].strip())


# ---------------------------------------------------------------------------------------
# Decoding one sentence (pynmeagps) into an observation


def _raw(msg, i: int) -> str:
    payload = msg.payload
    return payload[i] if i < len(payload) else ""


def _tod_ms(msg, i: int) -> int:
    if not _raw(msg, i):
        raise _Refused(NO_TIME)
    t = getattr(msg, "time", "")
    if not isinstance(t, datetime.time):
        raise _Refused(BAD_TIME)
    return ((t.hour * 60 + t.minute) * 60 + t.second) * 1000 + round(t.microsecond / 1000)


def _position(msg, i_lat: int, o: _Obs, rank: int) -> None:
    raw_lat, raw_lon = _raw(msg, i_lat), _raw(msg, i_lat + 2)
    if not raw_lat or not raw_lon:
        raise _Refused(NO_POSITION)
    lat, lon = getattr(msg, "lat", ""), getattr(msg, "lon", "")
    if (
        not isinstance(lat, float)
        or not isinstance(lon, float)
        or getattr(msg, "NS", "") not in ("N", "S")
        or getattr(msg, "EW", "") not in ("E", "W")
    ):
        raise _Refused(BAD_FIELD)
    for raw in (raw_lat, raw_lon):  # pynmeagps takes "4261.0" as 42 deg 61 min
        if not _DMM.fullmatch(raw) or float(raw[raw.index(".") - 2 :]) >= 60.0:
            raise _Refused(BAD_FIELD)
    reason = check_position(lat, lon)
    if reason:
        raise _Refused(reason)
    o.lat, o.lon, o.pos_rank = lat, lon, rank


def _number(msg, attr: str, i: int) -> float | None:
    """A decimal field: None when empty, refused when not a finite number."""
    if not _raw(msg, i):
        return None
    value = getattr(msg, attr, "")
    if not isinstance(value, (int, float)):
        raise _Refused(BAD_FIELD)
    if not math.isfinite(value):
        raise _Refused(NOT_FINITE)
    return float(value)


def _sog_cog(sog_mps: float | None, cog_deg: float | None, o: _Obs, rank: int) -> None:
    if sog_mps is not None and (reason := check_sog(sog_mps)):
        raise _Refused(reason)
    if cog_deg is not None and (reason := check_angle(cog_deg, COG_OUT_OF_RANGE)):
        raise _Refused(reason)
    o.sog, o.vel_rank = sog_mps, rank
    o.cog = None if cog_deg is None else wrap_360(cog_deg)


def _mode(msg) -> None:
    """NMEA 2.3+ mode indicator: N is no fix; estimated, manual, simulated are not GNSS."""
    mode = getattr(msg, "posMode", "")
    if mode == "N":
        raise _Refused(NO_FIX)
    if mode in ("E", "M", "S"):
        raise _Refused(NOT_GNSS)


def _rmc(msg) -> _Obs:
    status = getattr(msg, "status", "")
    if status == "V":
        raise _Refused(NO_FIX)
    _mode(msg)
    o = _Obs(tod_ms=_tod_ms(msg, 0))
    if status != "A":
        raise _Refused(BAD_FIELD)
    _position(msg, 2, o, rank=2)
    spd_kn = _number(msg, "spd", 6)
    _sog_cog(None if spd_kn is None else spd_kn * KNOT_MPS, _number(msg, "cog", 7), o, rank=2)
    if _raw(msg, 8):
        date = getattr(msg, "date", "")
        if not isinstance(date, datetime.date):
            raise _Refused(BAD_DATE)
        o.date, o.date_rank = date, 1
    return o


def _gga(msg) -> _Obs:
    quality = getattr(msg, "quality", "")
    if quality == 0:
        raise _Refused(NO_FIX)
    if quality in GGA_NOT_GNSS:
        raise _Refused(NOT_GNSS)
    o = _Obs(tod_ms=_tod_ms(msg, 0))
    if quality not in GGA_FIX:
        raise _Refused(BAD_FIELD)
    _position(msg, 1, o, rank=3)
    o.fix = GGA_FIX[quality]
    sats = _number(msg, "numSV", 6)
    if sats is not None and not 0 <= sats <= 255:
        raise _Refused(SATS_OUT_OF_RANGE)
    hdop = _number(msg, "HDOP", 7)
    if hdop is not None and hdop < 0.0:
        raise _Refused(HDOP_OUT_OF_RANGE)
    o.sats = None if sats is None else int(sats)
    o.hdop = hdop
    return o


def _gll(msg) -> _Obs:
    status = getattr(msg, "status", "")
    if status == "V":
        raise _Refused(NO_FIX)
    _mode(msg)
    o = _Obs(tod_ms=_tod_ms(msg, 4))
    if status != "A":
        raise _Refused(BAD_FIELD)
    _position(msg, 0, o, rank=1)
    return o


def _vtg(msg) -> _Obs:
    _mode(msg)
    units = (("cogtUnit", "T"), ("sognUnit", "N"), ("sogkUnit", "K"))
    if any(getattr(msg, attr, "") not in ("", letter) for attr, letter in units):
        raise _Refused(BAD_FIELD)  # also the pre-NMEA-2.3 layout without unit letters
    knots, kmh = _number(msg, "sogn", 4), _number(msg, "sogk", 6)
    sog = knots * KNOT_MPS if knots is not None else (None if kmh is None else kmh / 3.6)
    cog = _number(msg, "cogt", 0)
    if sog is None and cog is None:
        raise _Refused(NO_DATA)
    o = _Obs()
    _sog_cog(sog, cog, o, rank=1)
    return o


def _heading(value: float) -> float:
    if reason := check_angle(value, HEADING_OUT_OF_RANGE):
        raise _Refused(reason)
    return wrap_360(value)


def _hdt(msg) -> _Obs:
    if getattr(msg, "headingTu", "") not in ("", "T"):
        raise _Refused(BAD_FIELD)
    heading = _number(msg, "headingT", 0)
    if heading is None:
        raise _Refused(NO_DATA)
    return _Obs(heading=_heading(heading), heading_rank=2)


def _hdg(msg) -> _Obs:
    magnetic = _number(msg, "headingM", 0)
    if magnetic is None:
        raise _Refused(NO_DATA)
    variation = _number(msg, "variation", 3)
    if variation is None:
        raise _Ignored("HDG")  # magnetic heading only: no true heading without the variation
    deviation = _number(msg, "deviation", 1) or 0.0
    signed = 0.0
    for value, attr in ((deviation, "deviationEW"), (variation, "variationEW")):
        hemisphere = getattr(msg, attr, "")
        if abs(value) > 180.0 or hemisphere not in ("E", "W", "") or (value and not hemisphere):
            raise _Refused(BAD_FIELD)
        signed += -value if hemisphere == "W" else value
    _heading(magnetic)
    return _Obs(heading=wrap_360(magnetic + signed), heading_rank=1)


def _zda(msg) -> _Obs:
    o = _Obs(tod_ms=_tod_ms(msg, 0))
    fields = [getattr(msg, a, "") for a in ("year", "month", "day")]
    if any(_raw(msg, i) for i in (1, 2, 3)):
        try:
            if not all(isinstance(f, int) for f in fields) or not 1980 <= fields[0] <= 2100:
                raise ValueError
            o.date, o.date_rank = datetime.date(*fields), 2
        except ValueError:
            raise _Refused(BAD_DATE) from None
    return o


_DECODERS = {
    "RMC": _rmc, "GGA": _gga, "GLL": _gll, "VTG": _vtg, "HDT": _hdt, "HDG": _hdg, "ZDA": _zda,
}  # fmt: skip


def _decode(kind: str, sentence: bytes) -> _Obs:
    try:
        msg = NMEAReader.parse(sentence, msgmode=GET, validate=VALCKSUM)
    except _PYNMEAGPS_ERRORS:
        raise _Refused(PARSE_ERROR) from None
    if msg is None:  # pynmeagps returns None for a sentence it cannot split
        raise _Refused(PARSE_ERROR)
    return _DECODERS[kind](msg)


# ---------------------------------------------------------------------------------------
# Epoch assembly


class _Assembler:
    def __init__(self) -> None:
        self.epochs: list[_Epoch] = []
        self.behind = False  # the last timed sentence was out of order: so are its followers

    def add(self, o: _Obs) -> None:
        if o.tod_ms is None:
            if self.behind:
                raise _Refused(OUT_OF_ORDER)
            if not self.epochs:
                raise _Refused(NO_EPOCH)
            self.epochs[-1].merge(o)
            return
        if not self.epochs:
            self.epochs.append(_Epoch(o.tod_ms))
        else:
            last = self.epochs[-1].key_ms
            key = (last // _DAY_MS) * _DAY_MS + o.tod_ms
            if key < last - _HALF_DAY_MS:
                key += _DAY_MS  # back by more than 12 h: past midnight
            elif key > last + _HALF_DAY_MS:
                key -= _DAY_MS  # on by more than 12 h: before the last midnight
            if key < last:
                self.behind = True
                raise _Refused(OUT_OF_ORDER)
            if key > last:
                self.epochs.append(_Epoch(key))
        self.behind = False
        self.epochs[-1].merge(o)


def _enu_velocity(a: _Epoch, b: _Epoch) -> tuple[float, float]:
    """Speed (m/s) and course (deg) from a to b on the WGS-84 ellipsoid, locally flat."""
    a_m, e2 = 6378137.0, 6.69437999014e-3
    lat0 = math.radians((a.lat + b.lat) / 2.0)
    w = math.sqrt(1.0 - e2 * math.sin(lat0) ** 2)
    north = math.radians(b.lat - a.lat) * a_m * (1.0 - e2) / w**3
    east = math.radians((b.lon - a.lon + 540.0) % 360.0 - 180.0) * a_m / w * math.cos(lat0)
    dt_s = (b.key_ms - a.key_ms) / 1000.0
    return math.hypot(north, east) / dt_s, wrap_360(math.degrees(math.atan2(east, north)))


def _derive(track: list[_Epoch], i: int) -> tuple[float, float] | None:
    """Velocity at track[i] from its neighbours (central difference when both are close)."""
    gap_ms = MAX_DERIVE_GAP_S * 1000.0
    cur = track[i]
    prev = track[i - 1] if i > 0 else None
    nxt = track[i + 1] if i + 1 < len(track) else None
    if prev is not None and cur.key_ms - prev.key_ms > gap_ms:
        prev = None
    if nxt is not None and nxt.key_ms - cur.key_ms > gap_ms:
        nxt = None
    if prev is None and nxt is None:
        return None
    return _enu_velocity(prev or cur, nxt or cur)


def _velocity(track: list[_Epoch], i: int) -> tuple[float, float, str | None]:
    """(sog, cog, what was derived) for track[i]; raises _Refused when there is none."""
    e = track[i]
    if e.sog is not None and e.cog is not None:
        return e.sog, e.cog, None
    if e.sog is not None and e.sog < STATIONARY_SOG_MPS:
        return e.sog, 0.0, "cog_stationary"
    derived = _derive(track, i)
    if derived is None:
        raise _Refused(NO_COURSE if e.sog is not None else NO_VELOCITY)
    if e.sog is not None:
        return e.sog, derived[1], "cog"
    if derived[0] > MAX_SOG_MPS:
        raise _Refused(POSITION_JUMP)
    if e.cog is not None:
        return derived[0], e.cog, "sog"
    return derived[0], derived[1], "sog_cog"


def _bases(epochs: list[_Epoch]) -> list[float] | None:
    """Per epoch, the UTC epoch second of day index 0, from the nearest date before it (or
    the first date, for epochs before any); None when the log never gives a date."""
    bases: list[float | None] = []
    base = None
    for e in epochs:
        if e.date is not None:
            midnight = calendar.timegm(e.date.timetuple())
            base = midnight - (e.key_ms // _DAY_MS) * 86400.0
        bases.append(base)
    first = next((b for b in bases if b is not None), None)
    if first is None:
        return None
    return [first if b is None else b for b in bases]


def _assemble(epochs: list[_Epoch], report: LogReport) -> list[LogFix]:
    bases = _bases(epochs)
    report.epoch_time = bases is not None
    track, track_base = [], []
    for e, base in zip(epochs, bases or [0.0] * len(epochs)):
        if e.lat is None:
            report.rejected[UNPOSITIONED_EPOCH] += e.n
        else:
            track.append(e)
            track_base.append(base)
    fixes: list[LogFix] = []
    t0_ms = None
    for i, e in enumerate(track):
        try:
            sog, cog, derived = _velocity(track, i)
            if bases is not None:
                t_s = track_base[i] + e.key_ms / 1000.0
            else:
                t0_ms = e.key_ms if t0_ms is None else t0_ms
                t_s = (e.key_ms - t0_ms) / 1000.0
            if fixes and t_s <= fixes[-1].t_s:
                raise _Refused(OUT_OF_ORDER_DATE)
        except _Refused as refused:
            report.rejected[refused.reason] += e.n
            continue
        if derived:
            report.derived[derived] += 1
            report.derived_fixes.append(len(fixes))
        report.used += e.n
        fixes.append(
            LogFix(
                t_s=t_s,
                lat_deg=e.lat,
                lon_deg=e.lon,
                sog_mps=sog,
                cog_deg=cog,
                heading_deg=e.heading,
                fix=e.fix,
                hdop=e.hdop,
                sats=e.sats,
            )
        )
    return fixes


# ---------------------------------------------------------------------------------------


def read_nmea(path: str | Path) -> tuple[list[LogFix], LogReport]:
    """Read an NMEA 0183 log. Never raises for bad content; raises NoUsableFix when the file
    gives no fix at all (and OSError when it cannot be read)."""
    path = str(path)
    report = LogReport(path=path, format="nmea")
    assembler = _Assembler()
    lines = Path(path).read_bytes().splitlines()
    report.lines = len(lines)
    for line in lines:
        if line.startswith(b"#"):
            report.records += 1
            report.ignored[COMMENT] += 1
            continue
        for piece in _pieces(line):
            report.records += 1
            try:
                address, sentence, trailing_junk = _frame(piece)
                if trailing_junk:
                    report.records += 1
                    report.rejected[JUNK] += 1
                if piece[:1] == b"!":  # AIS (!AIVDM, !AIVDO): valid, not ours
                    raise _Ignored(address[2:])
                if address[0] == "P":  # proprietary ($PASHR, $PFEC...)
                    raise _Ignored(address)
                if len(address) != 5:
                    raise _Refused(MALFORMED)
                kind = address[2:]
                if kind not in USED:
                    raise _Ignored(kind)
                assembler.add(_decode(kind, sentence))
            except _Refused as refused:
                report.rejected[refused.reason] += 1
            except _Ignored as ignored:
                report.ignored[ignored.kind] += 1
    fixes = _assemble(assembler.epochs, report)
    report.fixes = len(fixes)
    if not fixes:
        raise NoUsableFix.for_report(report)
    return fixes, report
