"""What the log readers produce: fixes, the per-file report, the error, and the value checks
that the CSV and NMEA readers share (DESIGN.md section 7).

Everything here is pure Python: no numpy, no I/O.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import msgspec

KNOT_MPS = 1852.0 / 3600.0
"""One international knot in m/s."""

MAX_SOG_MPS = 30.0
"""Fastest plausible speed over ground; anything above is refused (DESIGN.md section 7)."""

STATIONARY_SOG_MPS = 0.2
"""Below this speed a missing course means "not moving": the course is meaningless there
(DESIGN.md section 3.2 holds the course input below about 0.2 m/s), so 0.0 stands in for it."""

EPOCH_TIME_MIN_S = 1e8
"""A time at or above this (1973-03-03) is read as UTC seconds since the epoch, else relative."""

EPOCH_TIME_MAX_S = 4102444800.0
"""2100-01-01T00:00:00Z: later epoch times are refused as corrupt."""

MAX_ABS_RPM = 10000.0
"""Sanity bound on commanded shaft speed (the Otter's motors top out near 1000 rpm)."""

# Reasons for refusing a value, shared by both readers.
NON_FINITE = "non_finite"
LAT_OUT_OF_RANGE = "lat_out_of_range"
LON_OUT_OF_RANGE = "lon_out_of_range"
SOG_OUT_OF_RANGE = "sog_out_of_range"
COG_OUT_OF_RANGE = "cog_out_of_range"
HEADING_OUT_OF_RANGE = "heading_out_of_range"
REPEATED_TIMESTAMP = "repeated_timestamp"
OUT_OF_ORDER = "out_of_order"

# Reasons, and limits, that several readers (CSV, NMEA, MAVLink, ROS 2) give the same meaning.
JUNK = "junk"  # not a sentence: no start character, or bytes after a sentence's checksum
NO_FIX = "no_fix"  # void: RMC/GLL status V, GGA quality 0, mode indicator N
NOT_GNSS = "not_gnss"  # estimated (dead reckoning), manual or simulated position
BAD_FIELD = "bad_field"  # a field that is not what the sentence defines (hemisphere, unit...)
NO_VELOCITY = "no_velocity"  # no speed, and no neighbour close enough to derive it from
NO_COURSE = "no_course"  # moving, no course, and no neighbour to derive it from
POSITION_JUMP = "position_jump"  # speed derived from positions above MAX_SOG_MPS
TIME_OUT_OF_RANGE = "time_out_of_range"
RPM_OUT_OF_RANGE = "rpm_out_of_range"

MAX_DERIVE_GAP_S = 5.0
"""Speed and course are derived from positions no further apart in time than this."""

KEEP_DERIVED = 1000
"""A bounded stream's ``report.derived_fixes`` keeps the indices of only the latest ones."""

FIX_KINDS = ("none", "gps", "dgps", "rtk_float", "rtk_fixed")


class LogFix(msgspec.Struct, frozen=True):
    """One accepted GNSS fix read from a log (a Struct: a reader makes one a row, and a frozen
    dataclass cost 20 times as much to make)."""

    t_s: float  # UTC epoch seconds when the log gives a date, else relative to the first fix
    lat_deg: float
    lon_deg: float
    sog_mps: float
    cog_deg: float  # [0, 360)
    port_rpm_cmd: float | None = None  # commanded shaft speed in force, rpm
    stbd_rpm_cmd: float | None = None
    port_rpm_meas: float | None = None  # measured shaft speed at the last command, where reported
    stbd_rpm_meas: float | None = None
    heading_deg: float | None = None  # true heading (NMEA HDT/HDG, CSV heading_deg), [0, 360)
    fix: str | None = None  # one of FIX_KINDS, from GGA quality where present
    hdop: float | None = None
    sats: int | None = None


class LogCommand(msgspec.Struct, frozen=True):
    """The propulsion command in force from t_s on, as shaft rpm (the vessel profile has
    turned PWM, percent or throttle into rpm), with the measured shaft speeds where the vessel
    reports them (NMEA RPM/TRD, ESC telemetry)."""

    t_s: float
    port_rpm_cmd: float
    stbd_rpm_cmd: float
    port_rpm_meas: float | None = None
    stbd_rpm_meas: float | None = None


class CommandState:
    """The latest command (and measured speed) of each side, for interfaces that carry one
    thruster a message (NMEA TRC/RPM, ROS 2 topics): a LogCommand once both sides have had a
    command. Sides are "port" and "stbd"."""

    def __init__(self) -> None:
        self.rpm_cmd: dict[str, float | None] = {"port": None, "stbd": None}
        self.rpm_meas: dict[str, float | None] = {"port": None, "stbd": None}

    def update(
        self, t_s: float, side: str, rpm_cmd: float | None = None, rpm_meas: float | None = None
    ) -> LogCommand | None:
        if rpm_cmd is not None:
            self.rpm_cmd[side] = rpm_cmd
        if rpm_meas is not None:
            self.rpm_meas[side] = rpm_meas
        port, stbd = self.rpm_cmd["port"], self.rpm_cmd["stbd"]
        if port is None or stbd is None:
            return None
        return LogCommand(t_s, port, stbd, self.rpm_meas["port"], self.rpm_meas["stbd"])


def fold_commands(records) -> list[LogFix]:
    """Time-ordered LogFix and LogCommand records as fixes, each with the command in force at
    its time (a fix before the first command has none), and the measured shaft speeds on the
    first fix after their command only: a measurement is of its moment, and carried on it would
    hold the twin's shafts at an old speed."""
    fixes, command, fresh = [], None, False
    for record in records:
        if isinstance(record, LogCommand):
            command, fresh = record, True
        elif command is None:
            fixes.append(record)
        else:
            measured = (command.port_rpm_meas, command.stbd_rpm_meas) if fresh else (None, None)
            fixes.append(
                msgspec.structs.replace(
                    record,
                    port_rpm_cmd=command.port_rpm_cmd,
                    stbd_rpm_cmd=command.stbd_rpm_cmd,
                    port_rpm_meas=measured[0],
                    stbd_rpm_meas=measured[1],
                )
            )
            fresh = False
    return fixes


NO_COMMAND_YET = "no_command_yet"  # a fix before a log's first command


def commanded_fixes(records, report: LogReport) -> list[LogFix]:
    """fold_commands, for a log whose commands may start after its fixes (a .tlog before the
    ground station has read the parameters, a bag recorded before the driver came up): when
    the log has commands, the fixes before the first are refused as ``no_command_yet``, so
    that every fix has a command and the command-aware twin runs; sets report.has_commands."""
    fixes = fold_commands(records)
    first = next((i for i, f in enumerate(fixes) if f.port_rpm_cmd is not None), None)
    if first:
        report.rejected[NO_COMMAND_YET] += first
        report.used -= first
        report.fixes -= first
        fixes = fixes[first:]
    report.has_commands = first is not None and bool(fixes)
    return fixes


@dataclass
class LogReport:
    """What reading one file did, so that nothing is lost silently.

    Accounting: every record examined (a CSV data row, or an NMEA sentence or stretch of junk)
    ends in exactly one place, so ``records == used + sum(rejected) + sum(ignored)``.
    For NMEA, a sentence that was valid but whose epoch gave no fix is counted in ``rejected``
    under the epoch's reason (``no_velocity``, ``no_course``, ``unpositioned_epoch``...), so the
    counts are sentences, not epochs; ``fixes`` counts epochs that became fixes.
    """

    path: str
    format: str  # "csv" or "nmea"
    lines: int = 0  # physical lines (NMEA) or data rows (CSV) read
    fixes: int = 0
    rejected: collections.Counter = field(default_factory=collections.Counter)
    ignored: collections.Counter = field(default_factory=collections.Counter)
    has_commands: bool = False  # every fix has both rpm commands
    epoch_time: bool = False  # t_s is UTC epoch (a date was known)
    records: int = 0  # records examined (CSV rows; NMEA sentences and junk stretches)
    used: int = 0  # records that went into a fix
    derived: collections.Counter = field(default_factory=collections.Counter)
    # what was derived -> number of fixes: "sog_cog" (both from consecutive positions),
    # "cog" (course from positions, speed from the log), "sog" (speed from positions, course
    # from the log), "cog_stationary" (course set to 0.0 because the log gave none and the
    # speed is below STATIONARY_SOG_MPS)
    derived_fixes: list[int] = field(default_factory=list)  # indices into the fix list

    def top_rejections(self, n: int = 5) -> str:
        if not self.rejected:
            return "nothing rejected"
        return ", ".join(f"{reason} {count}" for reason, count in self.rejected.most_common(n))


class NoUsableFix(ValueError):
    """The file yielded no fix at all. ``report`` says what was read and refused."""

    def __init__(self, message: str, report: LogReport | None = None):
        super().__init__(message)
        self.report = report

    @classmethod
    def for_report(cls, report: LogReport) -> NoUsableFix:
        return cls(
            f"no usable fix in {report.path} ({report.format}, {report.lines} lines, "
            f"{report.records} records): {report.top_rejections()}",
            report,
        )


class MissingColumn(NoUsableFix):
    """A CSV log lacks a required column. ``column`` names it."""

    def __init__(self, path: str, column: str, header: list[str]):
        super().__init__(
            f"{path}: required column {column!r} missing from the CSV header (found: {', '.join(header) or 'nothing'})"
        )
        self.column = column


def wrap_360(angle_deg: float) -> float:
    """Angle into [0, 360); ``x % 360`` alone can return 360.0 for tiny negative x."""
    wrapped = angle_deg % 360.0
    return 0.0 if wrapped >= 360.0 else wrapped


def check_position(lat_deg: float, lon_deg: float) -> str | None:
    """The reason a position is refused, or None when it is acceptable."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
        return NON_FINITE
    if abs(lat_deg) > 90.0:
        return LAT_OUT_OF_RANGE
    if abs(lon_deg) > 180.0:
        return LON_OUT_OF_RANGE
    return None


def check_sog(sog_mps: float) -> str | None:
    if not math.isfinite(sog_mps):
        return NON_FINITE
    if sog_mps < 0.0 or sog_mps > MAX_SOG_MPS:
        return SOG_OUT_OF_RANGE
    return None


def check_angle(angle_deg: float, reason: str) -> str | None:
    """Angles are accepted in [0, 360] (360 is what some receivers send for north)."""
    if not math.isfinite(angle_deg):
        return NON_FINITE
    if angle_deg < 0.0 or angle_deg > 360.0:
        return reason
    return None
