"""What the simulator runs: paths, propeller faults and their command-line specs.

Fault specs (one per --fault): ``SIDE:LOSS@START`` a step, ``SIDE:ramp:LOSS@START-END`` a
linear ramp, ``SIDE:pulse:LOSS@START-END/PERIOD`` intermittent (on for half of each period),
``SIDE:dead@START`` a dead propeller (loss 1.0). SIDE is port, stbd or both (fouling of both
propellers, e.g. both:ramp:0.25@60-1860); times in seconds from the start of the run.
"""

import csv
import io
import math
import re
from dataclasses import dataclass

import numpy as np

from services.twin.thrust import SIDES


@dataclass(frozen=True, slots=True)
class Fault:
    side: str
    loss: float
    start_s: float
    end_s: float = math.inf  # ramp: reaches `loss` here; pulse: stops here
    kind: str = "step"  # step | ramp | pulse
    period_s: float = 0.0

    def loss_at(self, t_s):
        """The loss at t_s, a time or an array of them."""
        t = np.asarray(t_s, dtype=float)
        if self.kind == "ramp":
            return self.loss * np.clip((t - self.start_s) / (self.end_s - self.start_s), 0.0, 1.0)
        on = t >= self.start_s
        if self.kind == "pulse":
            on &= (t < self.end_s) & ((t - self.start_s) % self.period_s < 0.5 * self.period_s)
        return np.where(on, self.loss, 0.0)


_SPEC = re.compile(
    r"^(?P<side>port|stbd|both):(?:(?P<kind>ramp|pulse):)?(?P<loss>dead|[0-9.]+)@(?P<start>[0-9.]+)"
    r"(?:-(?P<end>[0-9.]+))?(?:/(?P<period>[0-9.]+))?$"
)


def parse_fault(spec: str) -> Fault:
    match = _SPEC.match(spec.strip())
    if not match:
        raise ValueError(
            f"bad fault spec {spec!r}: want e.g. port:0.3@60, stbd:ramp:0.4@30-90, port:pulse:0.5@60-120/10,"
            " port:dead@60, both:ramp:0.25@60-1860"
        )
    g = match.groupdict()
    kind = g["kind"] or "step"
    loss = 1.0 if g["loss"] == "dead" else float(g["loss"])
    if not 0.0 <= loss <= 1.0:
        raise ValueError(f"fault loss must be in [0, 1]: {spec!r}")
    start = float(g["start"])
    if kind in ("ramp", "pulse"):
        if g["end"] is None or float(g["end"]) <= start:
            raise ValueError(f"a {kind} needs START-END with END > START: {spec!r}")
        if kind == "pulse" and not (g["period"] and float(g["period"]) > 0.0):
            raise ValueError(f"a pulse needs /PERIOD > 0: {spec!r}")
    elif g["end"] is not None or g["period"] is not None:
        raise ValueError(f"a step fault takes only @START: {spec!r}")
    return Fault(g["side"], loss, start, float(g["end"] or math.inf), kind, float(g["period"] or 0.0))


def losses_at(faults: list[Fault], t_s):
    """(port, stbd) loss at t_s (a time or an array); faults on one side combine as
    1 - prod(1 - loss), a fault on "both" counts on each."""
    remaining = {side: np.ones(np.shape(t_s)) for side in SIDES}
    for fault in faults:
        for side in SIDES if fault.side == "both" else (fault.side,):
            remaining[side] = remaining[side] * (1.0 - fault.loss_at(t_s))
    return 1.0 - remaining["port"], 1.0 - remaining["stbd"]


def straight_path(course_deg: float = 45.0, length_m: float = 20000.0) -> list[tuple[float, float]]:
    c = math.radians(course_deg)
    return [(0.0, 0.0), (length_m * math.cos(c), length_m * math.sin(c))]


def s_turn_path(
    course_deg: float = 45.0, amplitude_m: float = 25.0, wavelength_m: float = 150.0, length_m: float = 5000.0
) -> list[tuple[float, float]]:
    """A sine about the base course: the vessel turns one way then the other, all the time."""
    c, s = math.cos(math.radians(course_deg)), math.sin(math.radians(course_deg))
    points = []
    for i in range(int(length_m / 10.0) + 1):
        along = 10.0 * i
        across = amplitude_m * math.sin(2.0 * math.pi * along / wavelength_m)
        points.append((along * c - across * s, along * s + across * c))
    return points


def lawnmower_path(
    course_deg: float = 45.0, leg_m: float = 400.0, spacing_m: float = 40.0, legs: int = 6
) -> list[tuple[float, float]]:
    """A survey pattern: ``legs`` parallel legs along the course and back, each spacing_m to the
    right of the last, joined by short legs across (two 90-degree turns: a 180-degree turn)."""
    if legs < 1 or leg_m <= 0.0 or spacing_m <= 0.0:
        raise ValueError("a lawnmower needs legs >= 1 and positive leg length and spacing")
    c, s = math.cos(math.radians(course_deg)), math.sin(math.radians(course_deg))
    points = []
    for i in range(legs):
        across = i * spacing_m
        for along in (0.0, leg_m) if i % 2 == 0 else (leg_m, 0.0):
            points.append((along * c - across * s, along * s + across * c))
    return points


def waypoints_from_csv(text: str) -> list[tuple[float, float]]:
    """Waypoints from CSV text with a header naming north_m,east_m (metres from the start)."""
    rows = list(csv.DictReader(io.StringIO(text)))
    try:
        points = [(float(row["north_m"]), float(row["east_m"])) for row in rows]
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"waypoints need columns north_m,east_m with numbers ({error})") from None
    if len(points) < 2 or not all(math.isfinite(v) for p in points for v in p):
        raise ValueError("waypoints: need at least two finite points")
    return points


SCENARIOS = {"straight": straight_path, "s-turn": s_turn_path, "lawnmower": lawnmower_path}
