"""Property tests on every way a vessel's bytes get in (issue 8, "Inputs"; DESIGN 1 and 7).

Each decoder (wire codec, CSV rows, NMEA sentences, the incremental NMEA stream) and the edge
behind them (EstimatorCore.ingest_* and step, Twin.feed) is fed adversarial input: random
bytes, and schema-valid messages carrying NaN, inf, huge, negative and subnormal numbers,
repeated and decreasing times, out-of-range positions, COG at the wrap, zero speed, extreme
rpm. The properties: nothing raises but the documented error (with its reason), nothing
non-finite comes out, and every refusal is counted, so the counts add up to what was sent.

Hypothesis runs derandomized from the settings below (the one place that sets them), so CI
replays the same examples every run; the whole file runs in some seconds.
"""

import collections
import csv
import io
import math
from datetime import timedelta
from pathlib import Path

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.codec import ENCODINGS, JSON, MSGPACK, DecodeError, decode, encode, finite_fields
from schemas.messages import FaultEstimate, GnssFix, PropulsionCommand, VesselHealth
from services.estimator.core import EstimatorCore
from services.logs import NmeaStream, NoUsableFix, read_log
from services.logs.csvlog import read_csv
from services.logs.nmealog import EPOCH_REASONS, SENTENCE_REASONS
from services.twin.twin import FixRejected, Twin, TwinConfig
from services.vessel.sources import gnss_fix

NMEA = Path(__file__).parent / "data" / "nmea"
LOG_NAMES = sorted(p.name for p in NMEA.glob("*.log"))

# ---------------------------------------------------------------------------------------
# Budget: derandomized (reproducible in CI), no example database written into the tree,
# deadlines loose enough for a loaded 2-core machine. Sequences and logs cost more per example.

FUZZ = settings(
    derandomize=True,
    database=None,
    max_examples=150,
    deadline=timedelta(seconds=1),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SEQUENCES = settings(FUZZ, max_examples=40, deadline=timedelta(seconds=5))
LOGS = settings(FUZZ, max_examples=4, deadline=timedelta(seconds=10))

# ---------------------------------------------------------------------------------------
# Values

TINY = 5e-324  # the smallest subnormal
EDGE_FLOATS = [
    0.0, -0.0, TINY, -TINY, 2.2250738585072014e-308, 1e-300, 1e-12, -1e-12, 0.2, 1.0, -1.0,
    89.999999, 90.0, 90.000001, -90.0, 180.0, 180.000001, -180.0, 359.999999, 360.0, 360.000001,
    29.999, 30.0, 30.000001, 993.0, 3000.0, 3000.001, -3000.001, 1e9, 1.7e9, 4102444800.0, 1e15,
    1e300, 1.7976931348623157e308, -1.7976931348623157e308, math.nan, math.inf, -math.inf,
]  # fmt: skip
edge_floats = st.sampled_from(EDGE_FLOATS)
any_float = st.one_of(edge_floats, st.floats(allow_nan=True, allow_infinity=True))


def plausible_or(low: float, high: float):
    """Mostly a plausible value in [low, high], sometimes an adversarial one."""
    return st.one_of(st.floats(low, high), any_float)


int64 = st.integers(-(2**63), 2**64 - 1)  # what MessagePack can carry
big_int = st.one_of(int64, st.sampled_from([2**64, -(2**63) - 1, 10**30, 10**400]))  # JSON carries any


def gnss_fixes(t_s=st.floats(1.7e9, 1.7e9 + 1e4) | any_float, ints=big_int):
    return st.builds(
        GnssFix,
        t_s=t_s,
        lat_deg=plausible_or(-89.9, 89.9),
        lon_deg=plausible_or(-180.0, 180.0),
        sog_mps=plausible_or(0.0, 30.0),
        cog_deg=plausible_or(0.0, 360.0),
        fix=st.sampled_from([None, "none", "gps", "dgps", "rtk_float", "rtk_fixed"]),
        hdop=st.none() | plausible_or(0.0, 50.0),
        sats=st.none() | ints,
        heading_deg=st.none() | plausible_or(0.0, 360.0),
        seq=st.none() | ints,
    )


def commands(t_s=st.floats(1.7e9, 1.7e9 + 1e4) | any_float, rpm=plausible_or(-1000.0, 1000.0)):
    return st.builds(PropulsionCommand, t_s=t_s, port_rpm_cmd=rpm, stbd_rpm_cmd=rpm, seq=st.none() | big_int)


def wire(message, encoding: str) -> tuple[bytes, str]:
    """(payload, encoding) as a sender puts the message on the wire. MessagePack carries no
    integer beyond 64 bits, so a message holding one can only go as JSON."""
    try:
        return encode(message, encoding), encoding
    except OverflowError:
        return encode(message, JSON), JSON


def all_finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


# ---------------------------------------------------------------------------------------
# Wire codec: GnssFix and PropulsionCommand, JSON and MessagePack

DECODE_REASONS = {"bad_encoding", "wrong_schema", "undecodable"}
KINDS = st.sampled_from([GnssFix, PropulsionCommand])
ANY_ENCODING = st.one_of(st.sampled_from([*ENCODINGS, f"{JSON};charset=utf-8", "", "text/plain"]), st.text(max_size=20))

# JSON-shaped trees, with the field names of both messages as likely keys
_leaves = st.one_of(st.none(), st.booleans(), big_int, any_float, st.text(max_size=8))
_trees = st.recursive(_leaves, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=10)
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
    payload = encode_builtin(obj, encoding)
    if mangle == "cut":
        payload = payload[: len(payload) // 2]
    elif mangle == "flip" and payload:
        payload = bytes([payload[0] ^ 0x40]) + payload[1:]
    assert_decodes_or_refuses(payload, encoding, kind)


def encode_builtin(obj, encoding: str) -> bytes:
    try:
        return (msgspec.json if encoding == JSON else msgspec.msgpack).encode(obj)
    except OverflowError:  # see wire()
        return msgspec.json.encode(obj)


@FUZZ
@given(message=st.one_of(gnss_fixes(), commands()), encoding=st.sampled_from(ENCODINGS))
def test_schema_valid_messages_with_adversarial_values(message, encoding):
    """A schema-valid message decodes to itself, except what JSON cannot carry (NaN and inf
    go as null, which the float fields refuse); finite_fields tells the edge which is which."""
    payload, sent_as = wire(message, encoding)
    got = assert_decodes_or_refuses(payload, sent_as, type(message))
    floats = [v for v in msgspec.structs.astuple(message) if isinstance(v, float)]
    if sent_as == JSON and not all_finite(floats):
        assert got is None  # refused as wrong_schema: null is no float
        return
    assert got is not None
    assert encode(got, sent_as) == payload  # the same values, bit for bit (NaN != NaN)
    assert finite_fields(got) == all_finite(floats)


# ---------------------------------------------------------------------------------------
# CSV rows

REQUIRED = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")
OPTIONAL = ("port_rpm_cmd", "stbd_rpm_cmd", "heading_deg")
CSV_REASONS = {
    "field_count", "missing_value", "not_a_number", "not_finite", "time_out_of_range", "rpm_out_of_range",
    "lat_out_of_range", "lon_out_of_range", "sog_out_of_range", "cog_out_of_range", "heading_out_of_range",
    "repeated_timestamp", "out_of_order", "unparsable_row",
}  # fmt: skip

# One bad cell and the reason its row must be refused for (None: refused, reason not pinned).
BAD_ANY_CELL = [
    ("nan", "not_finite"), ("-Infinity", "not_finite"), ("+inf", "not_finite"), ("1e999", "not_finite"),
    ("-1e999", "not_finite"), ("abc", "not_a_number"), ("0x1F", "not_a_number"), ("1_000", "not_a_number"),
    ("1.2.3", "not_a_number"), ("1e", "not_a_number"), ("\x00", "not_a_number"), ('5"5', "not_a_number"),
    ('"5', None),  # a stray quote: costs its own row, not the rest of the file
]  # fmt: skip
BAD_CELL = {
    "t_s": [("", "missing_value")],
    "lat_deg": [("", "missing_value"), ("90.5", "lat_out_of_range"), ("-91", "lat_out_of_range")],
    "lon_deg": [("", "missing_value"), ("180.01", "lon_out_of_range"), ("-1e3", "lon_out_of_range")],
    "sog_mps": [("", "missing_value"), ("-0.01", "sog_out_of_range"), ("30.5", "sog_out_of_range"), ("1e308", "sog_out_of_range")],
    "cog_deg": [("", "missing_value"), ("-0.5", "cog_out_of_range"), ("360.01", "cog_out_of_range")],
    "heading_deg": [("361", "heading_out_of_range"), ("-1", "heading_out_of_range")],
    "port_rpm_cmd": [("10000.5", "rpm_out_of_range"), ("-1e5", "rpm_out_of_range")],
    "stbd_rpm_cmd": [("10000.5", "rpm_out_of_range")],
}  # fmt: skip


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def good_row(t_s: float, draw) -> dict[str, str]:
    values = {
        "t_s": t_s,
        "lat_deg": draw(st.floats(-90.0, 90.0)),
        "lon_deg": draw(st.floats(-180.0, 180.0)),
        "sog_mps": draw(st.sampled_from([0.0, 30.0]) | st.floats(0.0, 30.0)),
        "cog_deg": draw(st.sampled_from([0.0, 360.0, 359.9999999]) | st.floats(0.0, 360.0)),
        "port_rpm_cmd": draw(st.floats(-10000.0, 10000.0)),
        "stbd_rpm_cmd": draw(st.floats(-10000.0, 10000.0)),
        "heading_deg": draw(st.floats(0.0, 360.0)),
    }
    return {name: repr(value) for name, value in values.items()} | {"note": draw(st.text("ab ;", max_size=4))}


@st.composite
def csv_logs(draw):
    """(text, good times, expected reasons): a CSV log of good rows with bad ones between them,
    each bad one a good row with one cell spoiled (or a time that repeats or goes back)."""
    columns = list(REQUIRED) + draw(st.lists(st.sampled_from(OPTIONAL), unique=True)) + draw(st.sampled_from([[], ["note"]]))
    columns = draw(st.permutations(columns))
    rows, good_t, reasons, t = [], [], [], 0.0
    for _ in range(draw(st.integers(1, 12))):
        if draw(st.booleans()):
            t = max(t + draw(st.sampled_from([0.2, 1.0, TINY]) | st.floats(1e-9, 10.0)), math.nextafter(t, math.inf))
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
        assert all(v is None or (math.isfinite(v) and abs(v) <= 10000) for v in (f.port_rpm_cmd, f.stbd_rpm_cmd))
    assert all(b.t_s > a.t_s for a, b in zip(fixes, fixes[1:]))
    assert report.records == report.used + sum(report.rejected.values()) + sum(report.ignored.values())
    assert set(report.rejected) <= (CSV_REASONS if report.format == "csv" else SENTENCE_REASONS | EPOCH_REASONS)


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


csv_text = st.lists(st.sampled_from(list('0123456789.,-+eE "\r\n\x00naif\ufeff\u2028\xff') + ["1e999", "nan", "t_s"])).map("".join)


@FUZZ
@given(
    header=st.permutations(list(REQUIRED) + list(OPTIONAL)).map(",".join) | csv_text,
    body=csv_text,
    big_field=st.booleans(),
)
def test_csv_of_any_text_never_raises_but_no_usable_fix(header, body, big_field, scratch):
    path = scratch / "any.csv"
    tail = "0,1,2,3,4,5,6,7\n" + '"' + "9" * 200_000 + '",1,2,3,4,5,6,7\n' if big_field else ""  # over csv's field limit
    path.write_bytes((header + "\n" + body + "\n" + tail).encode("utf-8", errors="surrogatepass"))
    try:
        fixes, report = read_csv(path)
    except NoUsableFix as error:  # MissingColumn is one
        assert error.report is None or sum(error.report.rejected.values()) == error.report.records
        return
    assert_log_sane(fixes, report)
