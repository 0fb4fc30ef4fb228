"""Log readers: CSV and NMEA 0183 fix logs -> LogFix records plus a LogReport that accounts
for every row or sentence (DESIGN.md sections 1 and 7), and NmeaStream, the NMEA reader fed
incrementally (live receivers). Pure Python, no network."""

from __future__ import annotations

from pathlib import Path

from .csvlog import read_csv
from .nmealog import NmeaStream, read_nmea
from .records import LogFix, LogReport, MissingColumn, NoUsableFix

__all__ = ["LogFix", "LogReport", "MissingColumn", "NmeaStream", "NoUsableFix", "detect_format", "read_log"]

FORMATS = ("auto", "csv", "nmea")


def detect_format(path: str | Path) -> str:
    """"csv" when the extension is .csv or the first non-empty line is a header naming
    ``t_s``; otherwise "nmea"."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return "csv"
    with path.open("rb") as f:
        for line in f:
            if line.strip():
                text = line.decode("utf-8-sig", errors="replace")
                names = [name.strip().strip('"') for name in text.split(",")]
                return "csv" if "t_s" in names else "nmea"
    return "nmea"


def read_log(path: str | Path, format: str = "auto") -> tuple[list[LogFix], LogReport]:
    """Read a fix log. Bad rows and sentences are counted in the report, never fatal;
    NoUsableFix (a ValueError) when the file yields no fix, MissingColumn (a NoUsableFix) for
    a CSV header without a required column, OSError when the file cannot be read."""
    if format not in FORMATS:
        raise ValueError(f"unknown log format {format!r}: expected one of {', '.join(FORMATS)}")
    if format == "auto":
        format = detect_format(path)
    return read_csv(path) if format == "csv" else read_nmea(path)
