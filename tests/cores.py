"""Feeding the services' pure cores in tests, one sample at a time."""

from schemas.messages import FaultEstimate
from services.twin.estimate_message import fault_estimate


def estimate(
    t_s: float,
    port: float = 0.0,
    stbd: float = 0.0,
    vessel: str = "v1",
    excited: bool = True,
    status: str = "ok",
    **context,
) -> FaultEstimate:
    """A FaultEstimate of these losses as the estimator makes one (well excited unless told)."""
    pair = (excited, excited)
    return fault_estimate(vessel, t_s, "otter", status, (port, stbd), (0.01, 0.01), pair, (1e4, 1e4), **context)


def ingest_fix(core, key: str, payload: bytes, encoding: str, wall_s: float) -> None:
    """One fix into an EstimatorCore, as the service hands it a batch."""
    core.ingest_fixes([(key, payload, encoding)], wall_s)


def ingest_command(core, key: str, payload: bytes, encoding: str, wall_s: float) -> None:
    core.ingest_commands([(key, payload, encoding)], wall_s)
