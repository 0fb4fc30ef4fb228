"""The key space (DESIGN 1): one place that builds and parses every key expression.

    fleet/<v>/gnss        GnssFix            vessel -> shore
    fleet/<v>/propulsion  PropulsionCommand  vessel -> shore
    fleet/<v>/alive       liveliness token of the vessel agent
    fleet/<v>/fault       FaultEstimate      estimator
    fleet/<v>/health      VesselHealth       estimator
    fleet/<v>/alert       Alert              aggregator
    fleet/<v>/status      FleetStatus (one vessel), queryable of the aggregator
    fleet/status          FleetStatus, queryable of the aggregator
    propwatch/workers/<id>  liveliness token of an estimator worker

A vessel id is lowercase letters, digits and '-' (1-63 characters, not starting with '-'):
nothing that a key expression gives meaning to (`/`, `*`, `$`, `@`, `#`, `?`) can get in.
"""

import re

VESSEL_ID = re.compile(r"[a-z0-9][a-z0-9-]{0,62}")  # fullmatch: "$" would let a trailing newline in
TOPICS = ("gnss", "propulsion", "alive", "fault", "health", "alert", "status")
FLEET_STATUS = "fleet/status"
WORKERS = "propwatch/workers"


class BadKey(ValueError):
    """A key or vessel id outside the key space; ``reason`` is the counted key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_vessel_id(vessel: str) -> str:
    if not isinstance(vessel, str) or not VESSEL_ID.fullmatch(vessel):
        raise BadKey("bad_vessel_id", f"vessel id must be lowercase letters, digits and '-' (max 63), got {vessel!r}")
    return vessel


def vessel_key(vessel: str, topic: str) -> str:
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}")
    return f"fleet/{check_vessel_id(vessel)}/{topic}"


def all_vessels(topic: str) -> str:
    """The key expression for one topic of every vessel, e.g. fleet/*/gnss."""
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}")
    return f"fleet/*/{topic}"


def parse_vessel_key(key: str) -> tuple[str, str]:
    """fleet/<v>/<topic> -> (vessel, topic); raises BadKey."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != "fleet" or parts[2] not in TOPICS:
        raise BadKey("bad_key", f"not a fleet/<vessel>/<topic> key: {key!r}")
    return check_vessel_id(parts[1]), parts[2]


def worker_key(worker: str) -> str:
    return f"{WORKERS}/{check_vessel_id(worker)}"


def parse_worker_key(key: str) -> str:
    prefix = WORKERS + "/"
    key = str(key)
    if not key.startswith(prefix):
        raise BadKey("bad_key", f"not a worker key: {key!r}")
    return check_vessel_id(key[len(prefix) :])
