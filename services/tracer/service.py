"""The tracer's Zenoh shell: fleet/** in, Rerun out.

Sinks: ``--save FILE.rrd`` (a recording), ``--connect URL`` (a running viewer, e.g.
rerun+http://127.0.0.1:9876/proxy) or ``--serve`` (a gRPC server and the web viewer: they
listen on every interface). Samples are queued by a FifoChannel and logged in this loop;
what is buffered goes out in columns every ``flush_s``, the layout once the fleet has stopped
growing (and again when a vessel joins later, as the default, not forced on the operator).
"""

import logging
import time

import rerun as rr
import zenoh

from schemas.codec import DecodeError, decode_finite
from schemas.keys import BadKey, parse_vessel_key
from services.burstlog import Refusals
from services.metrics import DEFAULT_HOST, TracerMetrics
from services.runtime import drain
from services.tracer.logger import TOPICS, FleetLogger

log = logging.getLogger("propwatch.tracer")


def recording(save: str | None = None, connect: str | None = None, serve: bool = False) -> rr.RecordingStream:
    rec = rr.RecordingStream("propwatch", recording_id=f"propwatch-{int(time.time())}")
    if save:
        rec.save(save)
    elif connect:
        rec.connect_grpc(connect)
    elif serve:
        rec.serve_web_viewer(connect_to=rec.serve_grpc())
    else:
        raise ValueError("the tracer needs a sink: --save FILE.rrd, --connect URL or --serve")
    return rec


def run_tracer(
    session: zenoh.Session,
    rec: rr.RecordingStream,
    stop,
    flush_s: float = 0.5,
    poll_s: float = 0.02,
    metrics_port: int = 0,
    metrics_host: str = DEFAULT_HOST,
) -> None:
    """``metrics_port``: serve /metrics there (0: not served)."""
    fleet = FleetLogger(rec)
    refused = Refusals(log, "not traced:")
    metrics = TracerMetrics(refused, session, TOPICS).serve(metrics_port, metrics_host)
    channel = session.declare_subscriber("fleet/**", zenoh.handlers.FifoChannel(200000))
    next_flush = time.monotonic() + flush_s
    try:
        while not stop.is_set():
            for sample in drain(channel):
                try:
                    vessel, topic = parse_vessel_key(sample.key_expr)
                except BadKey:
                    continue  # fleet/status and other keys are not traced
                if topic not in TOPICS:
                    continue
                try:
                    message = decode_finite(sample.payload.to_bytes(), str(sample.encoding), TOPICS[topic])
                except DecodeError as error:
                    refused(error.reason, f"{TOPICS[topic].__name__}: {error} on {sample.key_expr}")
                    continue
                try:
                    fleet.message(topic, vessel, message)
                except ValueError as error:  # e.g. a fix at a pole: no map frame there
                    refused("unplottable", f"{sample.key_expr}: {error}")
                else:
                    metrics.traced[topic].inc()
            if time.monotonic() >= next_flush:
                fleet.flush()
                next_flush = time.monotonic() + flush_s
            stop.wait(poll_s)
    finally:
        metrics.close()
        channel.undeclare()
        fleet.close()
        rec.disconnect()  # closes the file (with its footer) or the connection
        log.info("tracer down; %d vessels traced; not traced %s", len(fleet.vessels), dict(refused.counts) or "nothing")
