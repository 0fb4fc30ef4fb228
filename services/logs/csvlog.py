"""CSV fix logs: a header row naming the columns (any order, unknown ones ignored), then one
fix per row. Bad rows are counted by reason and skipped; only a bad header is fatal.

A row is one line: a quoted field never runs on to the next line, so a stray quote costs its
own row, not every row after it (which the csv module would read into one field)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from .records import (
    COG_OUT_OF_RANGE,
    EPOCH_TIME_MAX_S,
    EPOCH_TIME_MIN_S,
    HEADING_OUT_OF_RANGE,
    MAX_ABS_RPM,
    NON_FINITE,
    OUT_OF_ORDER,
    REPEATED_TIMESTAMP,
    RPM_OUT_OF_RANGE,
    TIME_OUT_OF_RANGE,
    LogFix,
    LogReport,
    MissingColumn,
    NoUsableFix,
    check_angle,
    check_position,
    check_sog,
    wrap_360,
)

REQUIRED = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")
OPTIONAL = ("port_rpm_cmd", "stbd_rpm_cmd", "heading_deg")

# Row reasons (besides the shared ones in records.py).
FIELD_COUNT = "field_count"
MISSING_VALUE = "missing_value"
NOT_A_NUMBER = "not_a_number"
UNPARSABLE_ROW = "unparsable_row"  # the csv module refused the line (a field over its size limit)

# float() also takes "1_000" and "infinity"; a log cell should be a plain decimal, made of these.
_PLAIN = "0123456789+-.eE"
_NON_FINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}


class _BadRow(Exception):
    def __init__(self, reason: str):
        self.reason = reason


def _rows(text: str):
    """Each non-blank line's cells, or None for a line the csv module cannot split."""
    limit = csv.field_size_limit()
    for line in io.StringIO(text, newline=None):  # splits at "\n", "\r\n" and "\r" only
        if '"' not in line and len(line) < limit:  # nothing quoted, no field over the limit:
            row = line.rstrip("\n").split(",") if line != "\n" else []  # as the csv module splits it
        else:
            try:
                row = next(csv.reader([line]), [])
            except csv.Error:
                row = None
        if row is None or any(cell.strip() for cell in row):
            yield row


def _number(cell: str, required: bool) -> float | None:
    cell = cell.strip()
    if not cell:
        if required:
            raise _BadRow(MISSING_VALUE)
        return None
    if cell.strip(_PLAIN):  # a character no plain decimal has
        raise _BadRow(NON_FINITE if cell.lower() in _NON_FINITE else NOT_A_NUMBER)
    try:  # of these characters, float() takes exactly the plain decimals (no "_", "inf", "nan")
        value = float(cell)
    except ValueError:
        raise _BadRow(NOT_A_NUMBER) from None
    if not math.isfinite(value):  # e.g. 1e999
        raise _BadRow(NON_FINITE)
    return value


def _header_index(path: str, header: list[str]) -> dict[str, int]:
    names = [name.strip() for name in header]
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in REQUIRED + OPTIONAL and name in index:
            raise NoUsableFix(f"{path}: column {name!r} appears twice in the CSV header")
        index.setdefault(name, i)
    for name in REQUIRED:
        if name not in index:
            raise MissingColumn(path, name, names)
    return index


def _row_fix(row: list[str], col: dict[str, int]) -> LogFix:
    t_s, lat, lon, sog, cog = (_number(row[col[name]], True) for name in REQUIRED)
    port, stbd, heading = (_number(row[col[name]], False) if name in col else None for name in OPTIONAL)
    for reason in (
        check_position(lat, lon),
        check_sog(sog),
        check_angle(cog, COG_OUT_OF_RANGE),
        None if heading is None else check_angle(heading, HEADING_OUT_OF_RANGE),
    ):
        if reason:
            raise _BadRow(reason)
    for rpm in (port, stbd):
        if rpm is not None and abs(rpm) > MAX_ABS_RPM:
            raise _BadRow(RPM_OUT_OF_RANGE)
    return LogFix(
        t_s=t_s,
        lat_deg=lat,
        lon_deg=lon,
        sog_mps=sog,
        cog_deg=wrap_360(cog),
        port_rpm_cmd=port,
        stbd_rpm_cmd=stbd,
        heading_deg=None if heading is None else wrap_360(heading),
    )


def _check_time(t_s: float, fixes: list[LogFix], epoch_time: bool) -> None:
    if epoch_time and not EPOCH_TIME_MIN_S <= t_s <= EPOCH_TIME_MAX_S:
        raise _BadRow(TIME_OUT_OF_RANGE)
    if not epoch_time and abs(t_s) >= EPOCH_TIME_MIN_S:
        raise _BadRow(TIME_OUT_OF_RANGE)  # an epoch time in a relative-time log
    if fixes:
        if t_s == fixes[-1].t_s:
            raise _BadRow(REPEATED_TIMESTAMP)
        if t_s < fixes[-1].t_s:
            raise _BadRow(OUT_OF_ORDER)


def read_csv(path: str | Path) -> tuple[list[LogFix], LogReport]:
    """Read a CSV fix log. Raises MissingColumn (a NoUsableFix) for a header without a
    required column and NoUsableFix when no row is usable."""
    path = str(path)
    report = LogReport(path=path, format="csv")
    text = Path(path).read_bytes().decode("utf-8-sig", errors="replace")
    rows = _rows(text)
    header = next(rows, [])
    if header is None:
        raise NoUsableFix(f"{path}: the CSV header row cannot be read", report)
    if not header:
        raise NoUsableFix(f"{path}: empty CSV file (no header row)", report)
    col = _header_index(path, header)
    fixes: list[LogFix] = []
    for row in rows:
        report.lines += 1
        report.records += 1
        try:
            if row is None:
                raise _BadRow(UNPARSABLE_ROW)
            if len(row) != len(header):
                raise _BadRow(FIELD_COUNT)
            fix = _row_fix(row, col)
            epoch_time = report.epoch_time if fixes else fix.t_s >= EPOCH_TIME_MIN_S
            _check_time(fix.t_s, fixes, epoch_time)
        except _BadRow as bad:
            report.rejected[bad.reason] += 1
            continue
        report.epoch_time = epoch_time
        fixes.append(fix)
    report.fixes = report.used = len(fixes)
    report.has_commands = bool(fixes) and all(f.port_rpm_cmd is not None and f.stbd_rpm_cmd is not None for f in fixes)
    if not fixes:
        raise NoUsableFix.for_report(report)
    return fixes, report
