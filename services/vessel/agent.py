"""The vessel agent: publish a source's messages on the vessel's keys, paced by vessel time.

It declares the liveliness token fleet/<v>/alive for as long as it runs; the receiver time
stays in the payload (peers and clients do not timestamp samples, DESIGN 6).
"""

import logging
import time

import zenoh

from schemas.codec import JSON, encode
from schemas.keys import check_vessel_id, vessel_key
from schemas.messages import GnssFix

log = logging.getLogger("propwatch.vessel")


def run_vessel(session: zenoh.Session, vessel: str, messages, stop, speed: float = 1.0, encoding: str = JSON, linger: bool = False) -> int:
    """Publish until the source ends or ``stop`` is set; speed 0 = as fast as possible. With
    ``linger`` the vessel stays alive (its token declared) after its last message, until stop.
    Returns the number of fixes sent."""
    check_vessel_id(vessel)
    token = session.liveliness().declare_token(vessel_key(vessel, "alive"))
    gnss = session.declare_publisher(vessel_key(vessel, "gnss"), encoding=zenoh.Encoding(encoding))
    propulsion = session.declare_publisher(vessel_key(vessel, "propulsion"), encoding=zenoh.Encoding(encoding))
    sent, t0, wall0 = 0, None, time.monotonic()
    try:
        for t_s, message in messages:
            if stop.is_set():
                break
            if t0 is None:
                t0 = t_s
            if speed > 0:
                delay = wall0 + (t_s - t0) / speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            (gnss if isinstance(message, GnssFix) else propulsion).put(encode(message, encoding))
            sent += isinstance(message, GnssFix)
        if linger:
            stop.wait()
    finally:
        for entity in (gnss, propulsion, token):
            entity.undeclare()
    log.info("vessel %s sent %d fixes", vessel, sent)
    return sent
