"""Property tests on every way a vessel's bytes get in (issue 8, "Inputs"; DESIGN 1 and 7).

Each decoder (wire codec, CSV rows, NMEA sentences, the incremental NMEA stream) and the edge
behind them (EstimatorCore.ingest_* and step, Twin.feed) is fed adversarial input: random
bytes, and schema-valid messages carrying NaN, inf, huge, negative and subnormal numbers,
repeated and decreasing times, out-of-range positions, COG at the wrap, zero speed, extreme
rpm. The properties: nothing raises but the documented error (with its reason), nothing
non-finite comes out, and every refusal is counted, so the counts add up to what was sent.

Hypothesis runs derandomized from the settings below (the one place that sets them), so CI
replays the same examples every run; the whole file takes about 30 s on this project's 2-core
machine while others load it, under 20 s when they do not.
"""

import collections
import math
from datetime import timedelta
from pathlib import Path

import msgspec
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from schemas.codec import ENCODINGS, JSON, MSGPACK, DecodeError, decode, encode, finite_fields
from schemas.messages import GnssFix, PropulsionCommand
from services.estimator.core import EstimatorCore
from services.logs import LogCommand, LogFix, NmeaStream, NoUsableFix
from services.logs.csvlog import read_csv
from services.logs.nmealog import COMMAND_REASONS, DATE_WAIT_S, EPOCH_REASONS, SENTENCE_REASONS
from services.profile import OTTER, Thruster, VesselProfile
from services.twin.checks import MAX_RPM
from services.twin.twin import FixRejected, Twin, TwinConfig
from services.vessel.sources import gnss_fix
from tests.cores import ingest_command, ingest_fix

NMEA = Path(__file__).parent / "data" / "nmea"
LOG_NAMES = sorted(p.name for p in NMEA.glob("*.log"))

# ---------------------------------------------------------------------------------------
# Budget: derandomized (reproducible in CI), no example database written into the tree,
# deadlines loose enough for a loaded 2-core machine. Sequences and logs cost more per example.

FUZZ = settings(
    derandomize=True,
    database=None,
    max_examples=100,
    deadline=timedelta(seconds=1),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SEQUENCES = settings(FUZZ, max_examples=30, deadline=timedelta(seconds=5))
LOGS = settings(FUZZ, max_examples=3, deadline=timedelta(seconds=10))

# ---------------------------------------------------------------------------------------
# Values

TINY = 5e-324  # the smallest subnormal
EDGE_FLOATS = [
    0.0,
    -0.0,
    TINY,
    -TINY,
    2.2250738585072014e-308,
    1e-300,
    1e-12,
    -1e-12,
    0.2,
    1.0,
    -1.0,
    89.999999,
    90.0,
    90.000001,
    -90.0,
    180.0,
    180.000001,
    -180.0,
    359.999999,
    360.0,
    360.000001,
    29.999,
    30.0,
    30.000001,
    993.0,
    3000.0,
    3000.001,
    -3000.001,
    1e9,
    1.7e9,
    4102444800.0,
    1e15,
    1e300,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    math.nan,
    math.inf,
    -math.inf,
]
edge_floats = st.sampled_from(EDGE_FLOATS)
any_float = st.one_of(edge_floats, st.floats(allow_nan=True, allow_infinity=True))


def plausible_or(low: float, high: float):
    """Mostly a plausible value in [low, high], sometimes an adversarial one."""
    return st.one_of(st.floats(low, high), any_float)


int64 = st.integers(-(2**63), 2**64 - 1)  # what MessagePack can carry
big_int = st.one_of(int64, st.sampled_from([2**64, -(2**63) - 1, 10**30, 10**400]))  # JSON carries any


epoch_times = st.floats(1.7e9, 1.7e9 + 1e4) | any_float
counts = st.none() | st.integers(0, 2**32) | big_int  # sats and seq: in range, just past it, anything
gnss_fixes = st.builds(
    GnssFix,
    t_s=epoch_times,
    lat_deg=plausible_or(-89.9, 89.9),
    lon_deg=plausible_or(-180.0, 180.0),
    sog_mps=plausible_or(0.0, 30.0),
    cog_deg=plausible_or(0.0, 360.0),
    fix=st.sampled_from([None, "none", "gps", "dgps", "rtk_float", "rtk_fixed"]),
    hdop=st.none() | plausible_or(0.0, 50.0),
    sats=counts,
    heading_deg=st.none() | plausible_or(0.0, 360.0),
    seq=counts,
)
rpm = plausible_or(-1000.0, 1000.0)
commands = st.builds(PropulsionCommand, t_s=epoch_times, port_rpm_cmd=rpm, stbd_rpm_cmd=rpm, seq=counts)


def wire(obj, encoding: str) -> tuple[bytes, str]:
    """(payload, encoding) as a sender puts a message (or any object) on the wire. MessagePack
    carries no integer beyond 64 bits, so an object holding one can only go as JSON."""
    try:
        return encode(obj, encoding), encoding
    except OverflowError:
        return encode(obj, JSON), JSON


def all_finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


# ---------------------------------------------------------------------------------------
# Wire codec: GnssFix and PropulsionCommand, JSON and MessagePack

DECODE_REASONS = {"bad_encoding", "wrong_schema", "undecodable"}
KINDS = st.sampled_from([GnssFix, PropulsionCommand])
ANY_ENCODING = st.one_of(st.sampled_from([*ENCODINGS, f"{JSON};charset=utf-8", "", "text/plain"]), st.text(max_size=20))

# JSON-shaped trees, with the field names of both messages as likely keys
_leaves = st.one_of(st.none(), st.booleans(), big_int, any_float, st.text(max_size=8))
_trees = st.recursive(
    _leaves,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10,
)
_FIELDS = sorted(set(GnssFix.__struct_fields__) | set(PropulsionCommand.__struct_fields__))
objects = st.dictionaries(st.sampled_from(_FIELDS) | st.text(max_size=6), _leaves | _trees, max_size=12)


def assert_decodes_or_refuses(payload: bytes, encoding: str, kind: type):
    """decode() gives a ``kind`` whose every field has its declared type, or raises
    DecodeError with a known reason; nothing else."""
    try:
        message = decode(payload, encoding, kind)
    except DecodeError as error:
        assert error.reason in DECODE_REASONS
        return None
    assert type(message) is kind
    for field in msgspec.structs.fields(kind):
        msgspec.convert(getattr(message, field.name), field.type, strict=True)  # raises if mistyped
    return message


@FUZZ
@given(kind=KINDS, encoding=ANY_ENCODING, payload=st.binary(max_size=200))
def test_decode_of_random_bytes_refuses_with_a_reason(kind, encoding, payload):
    assert_decodes_or_refuses(payload, encoding, kind)


@FUZZ
@given(kind=KINDS, encoding=st.sampled_from(ENCODINGS), obj=objects, mangle=st.sampled_from(["none", "cut", "flip"]))
def test_decode_of_wrong_shaped_objects_refuses_with_a_reason(kind, encoding, obj, mangle):
    payload, encoding = wire(obj, encoding)
    if mangle == "cut":
        payload = payload[: len(payload) // 2]
    elif mangle == "flip" and payload:
        payload = bytes([payload[0] ^ 0x40]) + payload[1:]
    assert_decodes_or_refuses(payload, encoding, kind)


def fits_schema(message) -> bool:
    """Whether the message's values meet its Struct's constraints (building a Struct checks
    none; decoding checks them all)."""
    try:
        msgspec.convert(msgspec.structs.asdict(message), type(message))
    except msgspec.ValidationError:
        return False
    return True


def as_json_carries(message):
    """JSON has no NaN or inf: msgspec writes them as null, which is None in an optional field
    and a refusal (None here) in a required one."""
    values = {
        k: None if isinstance(v, float) and not math.isfinite(v) else v
        for k, v in msgspec.structs.asdict(message).items()
    }
    if any(values[f.name] is None for f in msgspec.structs.fields(message) if f.required):
        return None
    return msgspec.structs.replace(message, **values)


@FUZZ
@given(message=gnss_fixes | commands, encoding=st.sampled_from(ENCODINGS))
def test_schema_valid_messages_with_adversarial_values(message, encoding):
    """A message of the schema's types decodes to what its encoding can carry when its values
    fit the schema (bounded sats and seq), and is refused otherwise; finite_fields then tells
    the edge about NaN and inf."""
    payload, sent_as = wire(message, encoding)
    got = assert_decodes_or_refuses(payload, sent_as, type(message))
    expected = message if sent_as == MSGPACK else as_json_carries(message)
    if expected is None or not fits_schema(expected):
        assert got is None
        return
    assert got is not None
    assert encode(got, sent_as) == encode(expected, sent_as)  # the same values, bit for bit (NaN != NaN)
    assert finite_fields(got) == all_finite(v for v in msgspec.structs.astuple(expected) if isinstance(v, float))


# ---------------------------------------------------------------------------------------
# CSV rows

REQUIRED = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")
OPTIONAL = ("port_rpm_cmd", "stbd_rpm_cmd", "heading_deg")
CSV_REASONS = {
    "field_count",
    "missing_value",
    "not_a_number",
    "non_finite",
    "time_out_of_range",
    "rpm_out_of_range",
    "lat_out_of_range",
    "lon_out_of_range",
    "sog_out_of_range",
    "cog_out_of_range",
    "heading_out_of_range",
    "repeated_timestamp",
    "out_of_order",
    "unparsable_row",
}

# One bad cell and the reason its row must be refused for (None: refused, reason not pinned).
BAD_ANY_CELL = [
    ("nan", "non_finite"),
    ("-Infinity", "non_finite"),
    ("+inf", "non_finite"),
    ("1e999", "non_finite"),
    ("-1e999", "non_finite"),
    ("abc", "not_a_number"),
    ("0x1F", "not_a_number"),
    ("1_000", "not_a_number"),
    ("1.2.3", "not_a_number"),
    ("1e", "not_a_number"),
    ("\uff11\uff12", "not_a_number"),  # fullwidth digits: float() takes them, a plain decimal has none
    ("\x00", "not_a_number"),
    ('5"5', "not_a_number"),
    ('"x', None),  # a stray quote: costs its own row (field_count, or not_a_number if last), not the rest of the file
]
BAD_CELL = {
    "t_s": [("", "missing_value")],
    "lat_deg": [("", "missing_value"), ("90.5", "lat_out_of_range"), ("-91", "lat_out_of_range")],
    "lon_deg": [("", "missing_value"), ("180.01", "lon_out_of_range"), ("-1e3", "lon_out_of_range")],
    "sog_mps": [
        ("", "missing_value"),
        ("-0.01", "sog_out_of_range"),
        ("30.5", "sog_out_of_range"),
        ("1e308", "sog_out_of_range"),
    ],
    "cog_deg": [("", "missing_value"), ("-0.5", "cog_out_of_range"), ("360.01", "cog_out_of_range")],
    "heading_deg": [("361", "heading_out_of_range"), ("-1", "heading_out_of_range")],
    "port_rpm_cmd": [("10000.5", "rpm_out_of_range"), ("-1e5", "rpm_out_of_range")],
    "stbd_rpm_cmd": [("10000.5", "rpm_out_of_range")],
}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# Good cells, the bounds included (drawn from lists: floats drawn cell by cell cost seconds).
GOOD_CELL = {
    "lat_deg": ["63.43", "-90.0", "90", "0", "-0.0", "1e-300", "89.9999999", " 12.5 "],
    "lon_deg": ["10.4", "-180", "180.0", "0", "+1E2"],
    "sog_mps": ["0", "0.0", "30", "1.5", "2.2250738585072014e-308"],
    "cog_deg": ["0", "360", "359.9999999", "180", ".5"],
    "heading_deg": ["0", "360", "12.5", ""],
    "port_rpm_cmd": ["-10000", "10000", "0", "700.5", ""],
    "stbd_rpm_cmd": ["-10000", "10000", "-0", "650", ""],
    "note": ["", "start", "a b;c"],
}


def good_row(t_s: float, draw) -> dict[str, str]:
    return {"t_s": repr(t_s)} | {name: draw(st.sampled_from(cells)) for name, cells in GOOD_CELL.items()}


@st.composite
def csv_logs(draw):
    """(text, good times, expected reasons): a CSV log of good rows with bad ones between them,
    each bad one a good row with one cell spoiled (or a time that repeats or goes back)."""
    columns = (
        list(REQUIRED) + draw(st.lists(st.sampled_from(OPTIONAL), unique=True)) + draw(st.sampled_from([[], ["note"]]))
    )
    columns = draw(st.permutations(columns))
    rows, good_t, reasons, t = [], [], [], 0.0
    for _ in range(draw(st.integers(1, 12))):
        if draw(st.booleans()):
            t = max(t + draw(st.sampled_from([0.2, 1.0, 1e-9, TINY, 3600.0])), math.nextafter(t, math.inf))
            rows.append(",".join(good_row(t, draw)[c] for c in columns))
            good_t.append(t)
            continue
        row = good_row(t + 0.5, draw)
        how = draw(st.sampled_from(["cell", "field_count"] + (["repeat", "back"] if good_t else [])))
        if how == "cell":
            column = draw(st.sampled_from([c for c in columns if c != "note"]))
            cell, reason = draw(st.sampled_from(BAD_ANY_CELL + BAD_CELL[column]))
            row[column] = cell
        elif how == "field_count":
            columns_out = columns + ["1"] if draw(st.booleans()) else columns[:-1]
            rows.append(",".join(row.get(c, c) for c in columns_out))
            reasons.append("field_count")
            continue
        else:
            row["t_s"] = repr(good_t[-1] if how == "repeat" else good_t[-1] - 0.1)
            reason = "repeated_timestamp" if how == "repeat" else "out_of_order"
        rows.append(",".join(row[c] for c in columns))
        reasons.append(reason)
    line_end = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    return line_end.join([",".join(columns), *rows]) + line_end, good_t, reasons


def assert_log_sane(fixes, report) -> None:
    """Every fix finite and in range, times strictly increasing, every record accounted for."""
    assert report.fixes == len(fixes)
    for f in fixes:
        assert all_finite((f.t_s, f.lat_deg, f.lon_deg, f.sog_mps, f.cog_deg))
        assert abs(f.lat_deg) <= 90 and abs(f.lon_deg) <= 180 and 0 <= f.sog_mps <= 30 and 0 <= f.cog_deg < 360
        assert f.heading_deg is None or 0 <= f.heading_deg < 360
        assert f.hdop is None or (math.isfinite(f.hdop) and f.hdop >= 0)
        assert f.sats is None or 0 <= f.sats <= 255
        assert rpm_sane(f)
    assert all(b.t_s > a.t_s for a, b in zip(fixes, fixes[1:]))
    assert report.records == report.used + sum(report.rejected.values()) + sum(report.ignored.values())
    assert set(report.rejected) <= (
        CSV_REASONS if report.format == "csv" else SENTENCE_REASONS | EPOCH_REASONS | COMMAND_REASONS
    )


def rpm_sane(r) -> bool:
    """A fix's (or a LogCommand's) shaft speeds, commanded and measured: none, or finite and sane."""
    return all(
        v is None or (math.isfinite(v) and abs(v) <= 10000)
        for v in (r.port_rpm_cmd, r.stbd_rpm_cmd, r.port_rpm_meas, r.stbd_rpm_meas)
    )


@FUZZ
@given(log=csv_logs())
def test_csv_bad_rows_are_counted_and_the_good_ones_around_them_read(log, scratch):
    text, good_t, reasons = log
    path = scratch / "rows.csv"
    path.write_text(text, newline="")
    try:
        fixes, report = read_csv(path)
    except NoUsableFix as error:
        assert not good_t and sum(error.report.rejected.values()) == len(reasons)
        return
    assert_log_sane(fixes, report)
    assert [f.t_s for f in fixes] == good_t
    assert sum(report.rejected.values()) == len(reasons)
    assert collections.Counter(report.rejected) >= collections.Counter(r for r in reasons if r)


csv_text = st.lists(
    st.sampled_from(list('0123456789.,-+eE "\r\n\x00naif\ufeff\u2028\xff') + ["1e999", "nan", "t_s"])
).map("".join)


@FUZZ
@given(
    header=st.permutations(list(REQUIRED) + list(OPTIONAL)).map(",".join) | csv_text,
    body=csv_text,
    big_field=st.booleans(),
)
def test_csv_of_any_text_never_raises_but_no_usable_fix(header, body, big_field, scratch):
    path = scratch / "any.csv"
    tail = (
        "0,1,2,3,4,5,6,7\n" + '"' + "9" * 200_000 + '",1,2,3,4,5,6,7\n' if big_field else ""
    )  # over csv's field limit
    path.write_bytes((header + "\n" + body + "\n" + tail).encode("utf-8", errors="surrogatepass"))
    try:
        fixes, report = read_csv(path)
    except NoUsableFix as error:  # MissingColumn is one
        assert error.report is None or sum(error.report.rejected.values()) == error.report.records
        return
    assert_log_sane(fixes, report)


# ---------------------------------------------------------------------------------------
# NMEA sentences: every type we decode, with adversarial fields behind a valid checksum


def checksummed(body: str) -> bytes:
    checksum = 0
    for byte in body.encode("latin-1"):
        checksum ^= byte
    return b"$" + body.encode("latin-1") + b"*%02X" % checksum


BAD_FIELD = ["", "nan", "inf", "-1", "1e999", "9" * 30, "1.2.3", "x", " "]


def field(good, *bad: str):
    """(a good value, what receivers get wrong in this field)."""
    return good, st.sampled_from(BAD_FIELD + list(bad))


def num(low: float, high: float, digits: int = 3):
    return field(st.floats(low, high).map(lambda v: f"{v:.{digits}f}"))


letter = lambda letters, *bad: field(st.sampled_from(letters), *bad)  # noqa: E731
hhmmss = field(
    st.integers(0, 12).map(lambda s: f"1200{s:02d}.00"), "235960", "246000", "1200", "120000.9999999", "-12000"
)


def dmm(degrees: int, width: int):
    """ddmm.mmmm (dddmm.mmmm for longitude): degrees and minutes, as NMEA writes them."""
    return st.tuples(st.integers(0, degrees), st.floats(0, 59.9999)).map(lambda d: f"{d[0]:0{width}d}{d[1]:07.4f}")


lat = field(dmm(89, 2) | st.just("9000.0000"), "9100.0000", "4261.0", "4807", "-4807.038", "1234567.8")
lon = field(dmm(180, 3), "18100.0000", "01061.0")
ns, ew, status, mode = letter("NS", "E", "n"), letter("EW", "N", "w"), letter("A", "V", "B"), letter("ADFR", *"NEMSZ")
SENTENCE_FIELDS = {
    "RMC": [
        hhmmss,
        status,
        lat,
        ns,
        lon,
        ew,
        num(0, 60),
        num(0, 360),
        letter(["150624"], "320124", "000000", "291323"),
        num(0, 30),
        ew,
        mode,
    ],
    "GGA": [
        hhmmss,
        lat,
        ns,
        lon,
        ew,
        letter("123459", *"0678", "10"),
        num(0, 40, 0),
        num(0, 99),
        num(-100, 9000),
        letter("M"),
        num(-100, 100),
        letter("M"),
        num(0, 99),
        num(0, 1023, 0),
    ],
    "GLL": [lat, ns, lon, ew, hhmmss, status, mode],
    "VTG": [
        num(0, 360),
        letter("T"),
        num(0, 360),
        letter("M"),
        num(0, 60),
        letter("N"),
        num(0, 110),
        letter("K"),
        mode,
    ],
    "HDT": [num(0, 360), letter("T", "M")],
    "HDG": [num(0, 360), num(0, 180), ew, num(0, 180), ew],
    "ZDA": [hhmmss, num(1, 31, 0), num(1, 12, 0), num(1970, 2110, 0), num(-13, 13, 0), num(0, 59, 0)],
}
thruster = letter("12", "0", "3", "1.5", "-2")  # both PROFILES map 1 and 2, neither the others
demand = field(st.floats(-100, 100).map(lambda v: f"{v:.1f}"), "101.0", "-1100.0", "20000")  # in rpm or percent
rpm_mode = letter("RP", "V", "p")
PROPULSION_FIELDS = {
    "TRC": [
        thruster,
        demand,
        rpm_mode,
        num(-100, 100, 1),
        letter("PDV"),
        num(0, 360, 1),
        letter("BPSCEW"),
        letter("RC"),
    ],
    "TRD": [thruster, demand, rpm_mode, num(-100, 100, 1), letter("PDV"), num(0, 360, 1)],
    "RPM": [letter("S", "E", "s"), thruster, demand, num(-100, 100, 1), letter("A", "V")],
}


@st.composite
def sentences(draw, kinds=("RMC", "GGA", *SENTENCE_FIELDS)) -> bytes:  # the positioned ones twice as often
    """One sentence of a type we decode: good fields, a few of them (maybe none) spoiled,
    sometimes cut short, always behind a valid checksum so that the decoders see it."""
    kind = draw(st.sampled_from(kinds))
    spec = (SENTENCE_FIELDS | PROPULSION_FIELDS)[kind]
    spoiled = draw(st.sets(st.integers(0, len(spec) - 1), max_size=2))
    fields = [draw(bad if i in spoiled else good) for i, (good, bad) in enumerate(spec)]
    if draw(st.integers(0, 9)) == 0:
        fields = fields[: draw(st.integers(0, len(fields)))]
    return checksummed(",".join([draw(st.sampled_from(["GP", "GN", "GL", "BD", "II"])) + kind, *fields]))


LIVE = {"date_wait_s": DATE_WAIT_S, "bounded": True}  # NmeaStream as the nmea-tcp/nmea-udp sources run it


def host_clock():
    """A host clock for a live stream (the sources give it time.monotonic): 50 ms a call."""
    ticks = iter(range(10**9))
    return lambda: 0.05 * next(ticks)


def stream_of_lines(lines, **options):
    """(records, report) of an NmeaStream fed these lines, then flushed: read_nmea's reading
    (unbounded, waiting for a date as long as it takes), or with LIVE the live sources'."""
    stream = NmeaStream(**({"date_wait_s": None, "bounded": False} | options))
    records = [record for line in lines for record in stream.feed(line)]
    return records + stream.flush(), stream.report


@FUZZ
@given(lines=st.lists(sentences(), max_size=30), live=st.booleans())
@example(lines=[checksummed("GPZDA,120000.00," + "9" * 30 + ",1,1980,0,0")], live=False)  # raised OverflowError once
def test_nmea_sentences_with_adversarial_fields_never_raise_and_are_counted(lines, live):
    fixes, report = stream_of_lines(lines, **(LIVE | {"clock": host_clock()} if live else {}))
    assert_log_sane(fixes, report)
    assert report.records == len(lines)  # one sentence per line, each one record


PROFILES = st.sampled_from(
    [OTTER, VesselProfile(port=Thruster(nmea_number=1, max_rpm=500.0), stbd=Thruster(nmea_number=2, reversed=True))]
)


@st.composite
def propulsion_streams(draw) -> list[bytes]:
    """Epochs: a timed sentence (RMC, GGA or ZDA), then propulsion sentences, as many as a
    twin-thruster vessel sends in one (a demand and a response or revolutions for each)."""
    lines = []
    for _ in range(draw(st.integers(1, 12))):
        lines.append(draw(sentences(kinds=("RMC", "GGA", "ZDA"))))
        lines += draw(st.lists(sentences(kinds=tuple(PROPULSION_FIELDS)), max_size=6))
    return lines


@FUZZ
@given(lines=propulsion_streams(), live=st.booleans(), profile=PROFILES)
@example(
    lines=[
        checksummed("GPRMC,120000.00,A,6325.8000,N,01023.4000,E,3.0,45.0,150624,,,A"),
        checksummed("IITRC,2,500.0,R,,V,,B,C"),
        checksummed("IITRC,1,-20.5,P,,V,,B,C"),
        checksummed("IIRPM,S,2,480.0,,A"),
    ],
    live=False,
    profile=OTTER,
)
def test_nmea_propulsion_sentences_never_raise_and_are_counted(lines, live, profile):
    """TRC, TRD and RPM among timed sentences, with any thruster numbers and profiles: nothing
    raises, every sentence is counted, the records come out in time order and every command
    is finite and in range."""
    records, report = stream_of_lines(lines, profile=profile, **(LIVE | {"clock": host_clock()} if live else {}))
    assert_log_sane([r for r in records if isinstance(r, LogFix)], report)
    assert report.records == len(lines)
    assert all(b.t_s >= a.t_s for a, b in zip(records, records[1:]))
    assert all(rpm_sane(r) for r in records if isinstance(r, LogCommand))


# ---------------------------------------------------------------------------------------
# NMEA logs: every real log, damaged, with any line ends, split across reads


def damaged_copy(line: bytes, how: str, where: int, bit: int, junk: bytes) -> bytes:
    """A copy of a line with its last sentence broken (a line of several may hold the others
    again), or binary junk."""
    where %= max(len(line), 1)
    if how == "flip":
        return line[:where] + bytes([line[where] ^ (1 << bit)]) + line[where + 1 :] if line else junk
    if how == "truncate":  # always inside the checksum of the line's last sentence, if it has one
        star = line.rfind(b"*")
        return line[: min(where, star + 2) if star >= 0 else where]
    if how == "nul":
        return line[:where] + b"\0" + line[where:]
    return junk  # binary junk


@st.composite
def damage(draw, n_lines: int):
    """Where to insert damaged copies (after their originals), where a good sentence gets a
    doubled '$', the line ends, and where the byte stream is cut into reads."""
    copies = draw(
        st.lists(
            st.tuples(
                st.integers(0, max(n_lines - 1, 0)),
                st.sampled_from(["flip", "truncate", "nul", "junk"]),
                st.integers(0, 200),
                st.integers(0, 7),
                st.binary(min_size=1, max_size=40).map(lambda b: b.replace(b"\n", b"\x8a").replace(b"\r", b"\x8d")),
            ),
            max_size=12,
        )
    )
    dollars = draw(st.sets(st.integers(0, max(n_lines - 1, 0)), max_size=5))
    ends = draw(st.lists(st.sampled_from([b"\n", b"\r\n", b"\r"]), min_size=1, max_size=8))
    cuts = draw(st.lists(st.integers(1, 700), min_size=1, max_size=8))
    return copies, dollars, ends, cuts


def chunked(data: bytes, sizes: list[int]):
    i, k = 0, 0
    while i < len(data):
        yield data[i : i + sizes[k % len(sizes)]]
        i, k = i + sizes[k % len(sizes)], k + 1


WINDOW_LINES = 400  # of a log's lines per example: the big logs would cost seconds each


def step_all(core: EstimatorCore, wall_s: float) -> None:
    """Step until nothing waits (a step takes a vessel's backlog a few fixes at a time); every
    message out must go on the wire."""
    while True:
        for _, message in core.step(wall_s):
            assert_on_the_wire(message)
        if not core.waiting:
            return


@pytest.mark.parametrize("name", LOG_NAMES)
@LOGS
@given(data=st.data())
def test_real_logs_damaged_read_every_good_sentence_and_count_the_rest(name, data):
    lines = (NMEA / name).read_bytes().splitlines()
    start = data.draw(st.integers(0, max(len(lines) - WINDOW_LINES, 0)), label="start")
    window = lines[start : start + WINDOW_LINES]
    intact, intact_report = stream_of_lines(window)
    copies, dollars, ends, cuts = data.draw(damage(len(window)), label="damage")

    damaged, inserted = [], 0
    by_line = collections.defaultdict(list)
    for i, *how in copies:
        by_line[i].append(damaged_copy(window[i], *how))
    for i, line in enumerate(window):
        damaged.append(b"$" + line if i in dollars and line.startswith(b"$") else line)  # "$$GPRMC": a stutter
        damaged += by_line[i]
        inserted += sum(1 for copy in by_line[i] if copy.strip())
    raw = b"".join(line + ends[i % len(ends)] for i, line in enumerate(damaged))

    stream, fixes = NmeaStream(date_wait_s=None, bounded=False), []
    for chunk in chunked(raw, cuts):
        fixes += stream.feed_bytes(chunk)
    fixes += stream.flush()
    report = stream.report

    assert fixes == intact  # the good sentences around every bad copy are all read, unchanged
    assert_log_sane(fixes, report)
    refused = sum(report.rejected.values()) + sum(report.ignored.values())
    assert refused >= sum(intact_report.rejected.values()) + sum(intact_report.ignored.values()) + inserted
    # the same bytes read as lines (read_nmea's way), or as datagrams of whole lines (nmea-udp's),
    # say exactly the same
    by_lines, by_lines_report = stream_of_lines(raw.splitlines())
    assert by_lines == fixes and by_lines_report == report
    kept, per_datagram = raw.splitlines(keepends=True), cuts[0] % 9 + 1
    datagrams = [b"".join(kept[i : i + per_datagram]) for i in range(0, len(kept), per_datagram)]
    stream = NmeaStream(date_wait_s=None, bounded=False)
    assert [f for d in datagrams for f in stream.feed_datagram(d)] + stream.flush() == fixes
    # the live reader (bounded, holding fixes for a date at most DATE_WAIT_S) survives them too
    assert_log_sane(*stream_of_lines(raw.splitlines(), **LIVE, clock=host_clock()))
    # and a worker takes every fix the reader gives, from either encoding (the nmea: sources' path)
    if fixes:
        core, end_s = EstimatorCore("w"), fixes[-1].t_s
        for seq, fix in enumerate(fixes):
            ingest_fix(core, "fleet/v1/gnss", *wire(gnss_fix(fix, seq), ENCODINGS[seq % 2]), fix.t_s)
        step_all(core, end_s)
        vessel_health = core.health_message("v1", end_s)
        assert vessel_health.link.fixes == len(fixes) and vessel_health.rejected == {}


# ---------------------------------------------------------------------------------------
# The edge where a vessel's messages enter a worker: EstimatorCore, and the Twin facade

W0 = 1.7e9  # the shore's clock at the first sample
STEPS = st.sampled_from([0.2, 0.2, 0.2, 0.2, 1.0, 0.0, -0.2, -100.0, 6.0, 3600.0, 1e-9, TINY])


@st.composite
def receiver_times(draw, max_size: int = 40) -> list[float]:
    """Mostly on by a GNSS period; also repeated, going back, a long gap, a tiny step (a
    subnormal one from 0), or an absurd value now and then that the track does not follow."""
    t, out = draw(st.sampled_from([W0, 0.0])), []
    for _ in range(draw(st.integers(1, max_size))):
        if draw(st.integers(0, 9)) == 0:
            out.append(draw(any_float))
        else:
            t += draw(STEPS)
            out.append(t)
    return out


@st.composite
def fix_values(draw) -> dict[str, float]:
    """A plausible fix (COG at the wrap and zero speed included), one value in four made
    adversarial."""
    values = {
        "lat_deg": 63.43 + draw(st.floats(-1e-3, 1e-3)),
        "lon_deg": 10.40 + draw(st.floats(-1e-3, 1e-3)),
        "sog_mps": draw(st.sampled_from([0.0, 0.1, 1.5, 30.0]) | st.floats(0.0, 30.0)),
        "cog_deg": draw(st.sampled_from([0.0, 0.1, 359.9, 360.0]) | st.floats(0.0, 360.0)),
    }
    if draw(st.integers(0, 3)) == 0:
        values[draw(st.sampled_from(sorted(values)))] = draw(any_float)
    return values


def assert_on_the_wire(message) -> None:
    """What the core emits can be published in either encoding and read back as it was (a NaN
    would come back as null and be refused; an integer past 64 bits cannot go as MessagePack)."""
    for encoding in ENCODINGS:
        assert decode(encode(message, encoding), encoding, type(message)) == message


@st.composite
def gnss_samples(draw):
    """(key, payload, encoding, t_s): mostly a GnssFix of a good vessel on the wire, else junk,
    a wrong shape, a wrong encoding, a key outside the key space or any integers for sats and seq."""
    times, out = draw(receiver_times()), []
    for t in times:
        vessel = draw(st.sampled_from(["v1", "v1", "v2"]))
        key, encoding = f"fleet/{vessel}/gnss", draw(st.sampled_from(ENCODINGS))
        how = draw(st.integers(0, 19))
        sats, seq = (big_int, big_int) if how == 4 else (st.integers(0, 40), st.integers(0, 1000))
        fix = GnssFix(
            t_s=t,
            **draw(fix_values()),
            fix=draw(st.sampled_from([None, "gps", "rtk_fixed"])),
            hdop=draw(st.none() | plausible_or(0.0, 9.0)),
            sats=draw(st.none() | sats),
            seq=draw(st.none() | seq),
        )
        payload, encoding = wire(fix, encoding)
        if how == 0:
            payload = draw(st.binary(max_size=40))
        elif how == 1:
            payload, encoding = wire(draw(objects), encoding)
        elif how == 2:
            encoding = draw(ANY_ENCODING.filter(lambda e: e.split(";")[0] not in ENCODINGS))
        elif how == 3:
            key = draw(
                st.sampled_from(
                    ["fleet/V1/gnss", "fleet/v1", "fleet/v 1/gnss", "fleet/-v/gnss", "fleet/*/gnss", "x/v1/gnss"]
                )
            )
        out.append((key, payload, encoding, t))
    return out


COMMAND_REFUSALS = {"bad_command", "command_out_of_range", "command_time_ahead"}


@SEQUENCES
@given(samples=gnss_samples(), with_commands=st.booleans(), step_every=st.integers(1, 7))
def test_core_takes_or_counts_every_fix(samples, with_commands, step_every):
    """Every fix a vessel sends is taken by its twin or counted by reason in its health, the
    worker never raises, and all it emits goes on the wire intact."""
    core, sent, bad_keys, wall = EstimatorCore("w"), collections.Counter(), 0, W0
    for i, (key, payload, encoding, t) in enumerate(samples):
        wall = W0 + 0.2 * i
        good_key = key in ("fleet/v1/gnss", "fleet/v2/gnss")
        if with_commands and good_key:  # a sane command before each fix: the otter twin
            cmd = PropulsionCommand(
                t_s=min(t, wall) if math.isfinite(t) else wall, port_rpm_cmd=700.0, stbd_rpm_cmd=-650.0
            )
            ingest_command(core, key.replace("/gnss", "/propulsion"), encode(cmd), JSON, wall)
        ingest_fix(core, key, payload, encoding, wall)
        if good_key:
            sent[key.split("/")[1]] += 1
        else:
            bad_keys += 1
        if i % step_every == 0:
            step_all(core, wall)
    step_all(core, wall)

    assert sum(core.bad_keys.values()) == bad_keys
    reports = {vessel: core.health_message(vessel, wall) for vessel in core.vessels}
    assert set(reports) == set(sent)
    for vessel, report in reports.items():
        assert_on_the_wire(report)
        refused = sum(n for reason, n in report.rejected.items() if reason not in COMMAND_REFUSALS)
        assert report.link.fixes + refused == sent[vessel], report.rejected


def estimate_values(estimate) -> list[float]:
    return [
        v
        for d in (
            estimate.state,
            estimate.theta,
            estimate.theta_std,
            estimate.excitation,
            estimate.inputs,
            estimate.loss,
            estimate.loss_std,
            estimate.side_excitation,
        )
        for v in d.values()
    ]


@st.composite
def twin_steps(draw, model: str):
    """(t_s, fix values, inputs or commands) for Twin.feed, and maybe a command() before it."""
    steps = []
    for t in draw(receiver_times()):
        rpm = st.floats(-1000.0, 1000.0) | any_float
        command = draw(st.none() | st.tuples(st.just(t) | any_float, rpm, rpm))
        extra = draw(st.none() | st.tuples(any_float, any_float)) if model == "kinematic" else None
        steps.append((t, draw(fix_values()), extra, command))
    return steps


@SEQUENCES
@given(data=st.data(), model=st.sampled_from(["kinematic", "otter"]))
def test_twin_feed_raises_only_fix_rejected_and_counts_every_one(data, model):
    twin, refused = Twin(TwinConfig(model=model)), 0
    for t, values, extra, command in data.draw(twin_steps(model)):
        try:
            if command is not None:
                twin.command(*command)
        except FixRejected as rejected:
            refused += 1
            assert rejected.reason in COMMAND_REFUSALS
        try:
            estimate = twin.feed(t, **values, **({"inputs": extra} if model == "kinematic" else {}))
        except FixRejected as rejected:
            refused += 1
            assert rejected.reason and rejected.reason not in COMMAND_REFUSALS
            continue
        assert all_finite(estimate_values(estimate)), estimate
    assert refused == sum(twin.rejections.values())


def test_twin_refuses_a_subnormal_gap_rather_than_raise():
    # found by this file: the inputs' backward difference divides by the gap squared, which
    # underflowed to 0 (ZeroDivisionError) for gaps near 1e-154 s; such a fix is one instant
    twin = Twin()
    twin.feed(0.0, 63.43, 10.40, 1.5, 0.0)
    for t_s in (TINY, 2 * TINY):
        with pytest.raises(FixRejected, match="repeated_timestamp"):
            twin.feed(t_s, 63.43, 10.40, 1.5, 0.0)
    assert twin.rejections["repeated_timestamp"] == 2


EDGE_REFUSALS = DECODE_REASONS | {"non_finite", "future_timestamp"}  # the core's own, before any twin


def edge_refusal(payload: bytes, encoding: str, kind: type, wall_s: float) -> bool:
    """Whether the core must refuse this sample before it reaches a twin (DESIGN 7)."""
    try:
        message = decode(payload, encoding, kind)
    except DecodeError:
        return True
    return not finite_fields(message) or message.t_s > wall_s + 86400.0


@SEQUENCES
@given(
    samples=st.lists(
        st.tuples(commands, st.sampled_from(ENCODINGS), st.integers(0, 9), st.binary(max_size=30)),
        min_size=1,
        max_size=30,
    ),
    step_every=st.integers(1, 7),
)
def test_core_takes_or_counts_every_command(samples, step_every):
    """Commands with any values (or none that decode), between sane fixes: the worker never
    raises, counts every command it refuses, and refuses fixes only for want of a command."""
    core, edge, out_of_range = EstimatorCore("w"), 0, 0
    for i, (cmd, encoding, how, junk) in enumerate(samples):
        wall = W0 + 0.2 * i
        payload, encoding = (junk, encoding) if how == 0 else wire(cmd, encoding)
        if edge_refusal(payload, encoding, PropulsionCommand, wall):
            edge += 1
        elif max(abs(cmd.port_rpm_cmd), abs(cmd.stbd_rpm_cmd)) > MAX_RPM:
            out_of_range += 1
        ingest_command(core, "fleet/v1/propulsion", payload, encoding, wall)
        fix = GnssFix(t_s=wall, lat_deg=63.43 + 1e-5 * i, lon_deg=10.40, sog_mps=1.5, cog_deg=0.0, seq=i)
        ingest_fix(core, "fleet/v1/gnss", encode(fix), JSON, wall)
        if i % step_every == 0:
            step_all(core, wall)
    step_all(core, wall)

    report = core.health_message("v1", wall)
    assert_on_the_wire(report)
    rejected = collections.Counter(report.rejected)
    assert sum(rejected[r] for r in EDGE_REFUSALS) == edge
    assert rejected["command_out_of_range"] == out_of_range
    assert set(rejected) <= EDGE_REFUSALS | COMMAND_REFUSALS | {"no_command"}
    assert report.link.fixes + rejected["no_command"] == len(samples)
