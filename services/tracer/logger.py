"""The fleet in Rerun (DESIGN 5): what the tracer and `analyze --rrd` log, and how.

Entity paths are part of the interface:
    vessels/<v>/track              GeoPoints of each fix, GeoLineStrings of the recent track
    vessels/<v>/loss/port|stbd     Scalars of the estimated loss per propeller
    vessels/<v>/loss/port_band/upper|lower   (and stbd_band) the +-2 sigma band
    vessels/<v>/loss/threshold_warning|threshold_critical   the alert thresholds
    vessels/<v>/sog, cog, excitation   Scalars (excitation: port and stbd)
    vessels/<v>/alerts and alerts      TextLog of every alert transition
    vessels/<v>/body               the hull (2 m x 1.08 m) at its local position and course,
                                   with its propellers coloured by estimated loss
The time line is vessel time (``t_s``), so a replay at 50x and a live feed look the same.
Scalars and points are buffered and sent in columns (``send_columns``) on ``flush``.
"""

import collections
import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from services.twin.geodesy import NedOrigin

TIMELINE = "vessel_time"
TRACK_POINTS = 300  # fixes in the recent-track line
HULL_HALF_SIZE = (1.0, 0.54, 0.2)  # m: forward, starboard, up
PROPELLER_AT = {"port": (-1.0, 0.395, -0.15), "stbd": (-1.0, -0.395, -0.15)}  # body x fwd, y left
LEVELS = {"critical": "ERROR", "warning": "WARN"}
SERIES_STYLE = {  # (colour, width): port blue, stbd orange, their bands pale, thresholds loud
    "port": ((31, 119, 180), 2.0), "stbd": ((255, 127, 14), 2.0),
    "port_band/upper": ((160, 190, 220), 1.0), "port_band/lower": ((160, 190, 220), 1.0),
    "stbd_band/upper": ((250, 200, 150), 1.0), "stbd_band/lower": ((250, 200, 150), 1.0),
    "threshold_warning": ((230, 160, 0), 1.5), "threshold_critical": ((220, 30, 30), 1.5),
}  # fmt: skip


def alert_text(level: str, kind: str, side: str | None, state: str, value: float | None = None) -> str:
    """The line an alert transition gets in the log."""
    text = f"{level} {kind}{' ' + side if side else ''} {state}"
    return text if value is None else f"{text} (value {value:.3f})"


def loss_colour(loss: float) -> tuple[int, int, int]:
    """Green at 0, yellow at 0.15, red from 0.4 on."""
    x = min(max(loss, 0.0), 0.4) / 0.4
    return (int(255 * min(1.0, 2 * x)), int(255 * min(1.0, 2 * (1 - x))), 40)


class FleetLogger:
    def __init__(self, rec: rr.RecordingStream, warning: float = 0.15, critical: float = 0.40) -> None:
        self.rec = rec
        self.warning, self.critical = warning, critical
        self.vessels: list[str] = []
        self._origin: NedOrigin | None = None  # the fleet's 3D frame: the first fix of all
        self._scalars: dict[str, list[tuple[float, float]]] = collections.defaultdict(list)
        self._points: dict[str, list[tuple[float, float, float]]] = collections.defaultdict(list)
        self._track: dict[str, collections.deque] = {}
        self._losses: dict[str, dict[str, float]] = {}

    # --- inputs -----------------------------------------------------------------------
    def fix(self, vessel: str, t_s: float, lat_deg: float, lon_deg: float, sog_mps: float, cog_deg: float) -> None:
        if not (abs(lat_deg) < 90.0 and abs(lon_deg) <= 180.0):
            raise ValueError(f"no map position for lat {lat_deg}, lon {lon_deg}")
        self._join(vessel)
        self._points[vessel].append((t_s, lat_deg, lon_deg))
        self._track[vessel].append((lat_deg, lon_deg))
        self._scalar(f"vessels/{vessel}/sog", t_s, sog_mps)
        self._scalar(f"vessels/{vessel}/cog", t_s, cog_deg)
        self._body(vessel, t_s, lat_deg, lon_deg, cog_deg)

    def estimate(self, vessel: str, t_s: float, port: float, stbd: float, port_std: float, stbd_std: float,
                 port_excitation: float, stbd_excitation: float) -> None:  # fmt: skip
        self._join(vessel)
        base = f"vessels/{vessel}/loss"
        for side, value, std in (("port", port, port_std), ("stbd", stbd, stbd_std)):
            self._scalar(f"{base}/{side}", t_s, value)
            if math.isfinite(std) and std > 0.0:
                self._scalar(f"{base}/{side}_band/upper", t_s, value + 2.0 * std)
                self._scalar(f"{base}/{side}_band/lower", t_s, value - 2.0 * std)
        self._scalar(f"{base}/threshold_warning", t_s, self.warning)
        self._scalar(f"{base}/threshold_critical", t_s, self.critical)
        self._scalar(f"vessels/{vessel}/excitation/port", t_s, port_excitation)
        self._scalar(f"vessels/{vessel}/excitation/stbd", t_s, stbd_excitation)
        self._losses[vessel] = {"port": port, "stbd": stbd}

    def alert(self, vessel: str, t_s: float, text: str, level: str, state: str) -> None:
        self._join(vessel)
        self.rec.set_time(TIMELINE, timestamp=t_s)
        log_level = LEVELS.get(level, "INFO") if state in ("firing", "stale") else "INFO"
        for path in (f"vessels/{vessel}/alerts", "alerts"):
            self.rec.log(path, rr.TextLog(text, level=log_level))

    # --- output -----------------------------------------------------------------------
    def flush(self) -> None:
        """Send what is buffered, one column batch per entity."""
        for path, rows in self._scalars.items():
            if rows:
                t, v = zip(*rows)
                self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, timestamp=np.array(t))], columns=rr.Scalars.columns(scalars=np.array(v)))
        for vessel, rows in self._points.items():
            if rows:
                t, lat, lon = zip(*rows)
                self.rec.send_columns(f"vessels/{vessel}/track", indexes=[rr.TimeColumn(TIMELINE, timestamp=np.array(t))],
                                      columns=rr.GeoPoints.columns(positions=np.column_stack((lat, lon))))  # fmt: skip
                self.rec.set_time(TIMELINE, timestamp=t[-1])
                self.rec.log(f"vessels/{vessel}/track", rr.GeoLineStrings(lat_lon=[list(self._track[vessel])]))
        self._scalars.clear()
        self._points.clear()

    def blueprint(self) -> rrb.Blueprint:
        """The fleet map, the 3D fleet, and per vessel its port and stbd losses with thresholds."""
        series = [
            rrb.TimeSeriesView(origin=f"vessels/{v}/loss", name=f"{v} loss", axis_y=rrb.ScalarAxis(range=(-0.1, 0.6)),
                               plot_legend=rrb.PlotLegend(corner="RightTop"))
            for v in self.vessels
        ]  # fmt: skip
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(rrb.MapView(origin="vessels", name="fleet"), rrb.Spatial3DView(origin="vessels", name="fleet 3D", contents="vessels/*/body/**")),
                rrb.Vertical(*series) if series else rrb.TextLogView(origin="alerts", name="alerts"),
                rrb.TextLogView(origin="alerts", name="alerts"),
                column_shares=[2, 2, 1],
            ),
            rrb.TimePanel(timeline=TIMELINE, play_state="following"),
            collapse_panels=True,
        )

    # --- inside -----------------------------------------------------------------------
    def _join(self, vessel: str) -> None:
        if vessel in self._track:
            return
        self._track[vessel] = collections.deque(maxlen=TRACK_POINTS)
        self.vessels.append(vessel)
        for name, (colour, width) in SERIES_STYLE.items():
            self.rec.log(f"vessels/{vessel}/loss/{name}", rr.SeriesLines(colors=[colour], widths=[width], names=[name]), static=True)
        self.rec.log(f"vessels/{vessel}/body/hull", rr.Boxes3D(half_sizes=[HULL_HALF_SIZE], colors=[(200, 200, 210)]), static=True)
        self.rec.send_blueprint(self.blueprint())  # a vessel that appears later joins the layout

    def _scalar(self, path: str, t_s: float, value: float) -> None:
        if math.isfinite(value):
            self._scalars[path].append((t_s, value))

    def _body(self, vessel: str, t_s: float, lat_deg: float, lon_deg: float, cog_deg: float) -> None:
        if self._origin is None:
            self._origin = NedOrigin(lat_deg, lon_deg)
        north, east = self._origin.to_ne(lat_deg, lon_deg)
        yaw = math.radians(90.0 - cog_deg)  # ENU: x east, y north; the course turns from north
        self.rec.set_time(TIMELINE, timestamp=t_s)
        self.rec.log(f"vessels/{vessel}/body", rr.Transform3D(translation=[float(east), float(north), 0.0],
                                                             rotation_axis_angle=rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)))  # fmt: skip
        losses = self._losses.get(vessel, {"port": 0.0, "stbd": 0.0})
        for side, position in PROPELLER_AT.items():
            self.rec.log(f"vessels/{vessel}/body/{side}_propeller",
                         rr.Boxes3D(centers=[position], half_sizes=[(0.08, 0.08, 0.08)], colors=[loss_colour(losses[side])]))  # fmt: skip
