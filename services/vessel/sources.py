"""What a vessel agent publishes, as a time-ordered stream of messages.

``sim:`` runs the Otter simulator (its options are `propwatch simulate`'s); ``csv:PATH`` and
``nmea:PATH`` replay a log. Each yields (t_s, message) with GnssFix and, where the source has
commands, the PropulsionCommand in force from that fix on.
"""

from services.logs import read_log
from schemas.messages import GnssFix, PropulsionCommand
from services.twin.simulator import SimConfig, simulate


def from_log_columns(log: dict):
    """The simulator's columns as messages (a command with every fix, as the autopilot sends)."""
    for i in range(len(log["t_s"])):
        t = float(log["t_s"][i])
        yield t, PropulsionCommand(t_s=t, port_rpm_cmd=float(log["port_rpm_cmd"][i]), stbd_rpm_cmd=float(log["stbd_rpm_cmd"][i]), seq=i)
        yield t, GnssFix(t_s=t, lat_deg=float(log["lat_deg"][i]), lon_deg=float(log["lon_deg"][i]),
                         sog_mps=float(log["sog_mps"][i]), cog_deg=float(log["cog_deg"][i]), fix="gps", seq=i)  # fmt: skip


def from_log_file(path: str):
    fixes, _ = read_log(path)
    for i, f in enumerate(fixes):
        if f.port_rpm_cmd is not None and f.stbd_rpm_cmd is not None:
            yield f.t_s, PropulsionCommand(t_s=f.t_s, port_rpm_cmd=f.port_rpm_cmd, stbd_rpm_cmd=f.stbd_rpm_cmd, seq=i)
        yield f.t_s, GnssFix(t_s=f.t_s, lat_deg=f.lat_deg, lon_deg=f.lon_deg, sog_mps=f.sog_mps, cog_deg=f.cog_deg,
                             fix=f.fix, hdop=f.hdop, sats=f.sats, heading_deg=f.heading_deg, seq=i)  # fmt: skip


def open_source(spec: str, sim_config: SimConfig | None = None):
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        if sim_config is None:
            raise ValueError("a sim: source needs the simulator's options")
        return from_log_columns(simulate(sim_config))
    if kind in ("csv", "nmea"):
        if not arg:
            raise ValueError(f"{kind}: needs a path, e.g. {kind}:run.{kind if kind == 'csv' else 'log'}")
        return from_log_file(arg)
    raise ValueError(f"unknown source {spec!r}: use sim:, csv:PATH or nmea:PATH (nmea-tcp and nmea-udp are not built yet)")
