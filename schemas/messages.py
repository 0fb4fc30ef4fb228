"""The wire contract: every message propwatch sends or accepts (DESIGN 1).

msgspec Structs are the single source of truth; the JSON Schema files beside this module are
generated from them (``tools/export_schemas.py``) and a test fails when they drift. Field
names carry their unit. Times are UTC seconds since the epoch from the vessel's receiver
(``t_s``), except where a name says wall time.
"""

from typing import Annotated, Literal

import msgspec

FixKind = Literal["none", "gps", "dgps", "rtk_float", "rtk_fixed"]
Side = Literal["port", "stbd"]
AlertKind = Literal[
    "propeller_loss", "propulsion_efficiency", "link_lost", "gnss_degraded", "estimator_reset", "estimator_stalled"
]
AlertLevel = Literal["warning", "critical"]
AlertState = Literal["pending", "firing", "resolved", "stale"]
# hull_out_of_range: beyond the speeds the hull was learned at, the common loss is not judged;
# current_unknown: turning through a current the twin has not yet pinned, nor is it then
EstimatorStatus = Literal["warming_up", "ok", "no_excitation", "reset", "hull_out_of_range", "current_unknown"]
HullSource = Literal["book", "file", "learning", "learned"]
# Integers a vessel sends are bounded: JSON carries any integer, and one past 64 bits that a
# vessel sent (or a lost_by_seq summed from its seq gaps) would make the estimator's MessagePack
# encoder raise while publishing. 2^32 fixes is 27 years at 5 Hz.
Sats = Annotated[int, msgspec.Meta(ge=0, le=255)]
Seq = Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)]


class GnssFix(msgspec.Struct, frozen=True, kw_only=True):
    """fleet/<v>/gnss: one fix from the vessel's receiver."""

    t_s: float
    lat_deg: float
    lon_deg: float
    sog_mps: float
    cog_deg: float
    fix: FixKind | None = None
    hdop: float | None = None
    sats: Sats | None = None
    heading_deg: float | None = None
    seq: Seq | None = None  # per vessel, counts up by one: gaps are lost fixes


class PropulsionCommand(msgspec.Struct, frozen=True, kw_only=True):
    """fleet/<v>/propulsion: the commanded shaft speeds, in force from t_s, and the measured
    ones where the vessel reports them (NMEA RPM/TRD, ESC telemetry)."""

    t_s: float
    port_rpm_cmd: float
    stbd_rpm_cmd: float
    seq: Seq | None = None
    port_rpm_meas: float | None = None
    stbd_rpm_meas: float | None = None


class FaultEstimate(msgspec.Struct, frozen=True, kw_only=True):
    """fleet/<v>/fault: the twin's estimate. Losses are per propeller (the otter model's theta,
    or the kinematic model's theta mapped through the inverse dynamics); the common part is the
    propulsion_efficiency loss, the one-sided parts the propeller_loss."""

    t_s: float
    vessel: str
    model: Literal["kinematic", "otter"]
    status: EstimatorStatus
    port_loss: float
    stbd_loss: float
    port_loss_std: float
    stbd_loss_std: float
    common_loss: float
    port_one_sided: float
    stbd_one_sided: float
    port_excited: bool  # judged: the twin has pinned this propeller's loss (its std below the trust level)
    stbd_excited: bool
    port_excitation: float
    stbd_excitation: float
    theta_a: float | None = None  # kinematic model only
    theta_r: float | None = None
    state: dict[str, float] = {}
    hull: HullSource = "book"
    worker: str = ""
    fixes: int = 0  # fixes this twin has taken since it started
    seq: int | None = None  # the newest fix this estimate includes (its GnssFix.seq), when it had one


class LinkHealth(msgspec.Struct, frozen=True, kw_only=True):
    last_fix_age_s: float | None  # wall seconds since the last fix arrived
    fix_rate_hz: float  # fixes per vessel second over the last window
    fixes: int  # accepted
    lost_by_seq: int  # gaps in seq
    latency_s: float | None = None  # arrival wall time - t_s, when clocks allow


class GnssQuality(msgspec.Struct, frozen=True, kw_only=True):
    fix: FixKind | None = None
    hdop: float | None = None
    sats: int | None = None


class VesselHealth(msgspec.Struct, frozen=True, kw_only=True):
    """fleet/<v>/health: how the vessel's data and twin are doing."""

    t_s: float  # vessel time of the last accepted fix
    vessel: str
    link: LinkHealth
    gnss: GnssQuality
    estimator_status: EstimatorStatus
    model: Literal["kinematic", "otter"]
    hull: HullSource
    resets: int
    rejected: dict[str, int]  # counted by reason
    clock_restarts: int = 0  # times 25 fixes in a row older than the last restarted its clock (the 25th is taken)
    worker: str = ""


class WorkerStats(msgspec.Struct, frozen=True, kw_only=True):
    """The reply of the queryable propwatch/workers/<id>: what an estimator worker has done."""

    wall_time_s: float
    worker: str
    workers: list[str]  # the live membership this worker shares the fleet by
    vessels: int  # vessels it owns now
    fixes_processed: int  # stepped through a twin, since the worker started
    fixes_refused: int  # refused fixes and commands of the vessels it owns, as their health counts them
    lost_by_seq: int  # gaps in seq of the vessels it owns
    cpu_s: float  # process CPU time
    rss_mb: float  # resident memory


class Alert(msgspec.Struct, frozen=True, kw_only=True):
    """fleet/<v>/alert: one transition of one (vessel, kind, side, level). ``stale`` is the
    state of a firing alert suspended while its vessel is offline (and of the link_lost warning
    that says the vessel went quiet); it never resolves an alert."""

    alert_id: str  # "<vessel>/<kind>/<side or ->/<level>": dedup key
    vessel: str
    kind: AlertKind
    level: AlertLevel
    state: AlertState
    value: float
    threshold: float
    t_s: float  # vessel time of the transition
    since_s: float  # vessel time the condition began
    side: Side | None = None
    silenced: bool = False


class VesselStatus(msgspec.Struct, frozen=True, kw_only=True):
    vessel: str
    t_s: float | None  # vessel time of the newest estimate
    stale: bool
    stalled: bool = (
        False  # an estimator_stalled alert is up: fixes arrive, estimates do not (default: an older aggregator's reply)
    )
    status: EstimatorStatus | None
    model: str | None
    port_loss: float | None
    stbd_loss: float | None
    alerts: list[Alert]


class FleetStatus(msgspec.Struct, frozen=True, kw_only=True):
    """The reply of the queryables fleet/status and fleet/<v>/status."""

    wall_time_s: float
    vessels: list[VesselStatus]


MESSAGES = {
    "GnssFix": GnssFix,
    "PropulsionCommand": PropulsionCommand,
    "FaultEstimate": FaultEstimate,
    "VesselHealth": VesselHealth,
    "Alert": Alert,
    "WorkerStats": WorkerStats,
    "FleetStatus": FleetStatus,
}
