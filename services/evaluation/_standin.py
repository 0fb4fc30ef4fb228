"""TEMPORARY stand-in for the simulator API that branch h-sim is writing (simulate_fleet,
SEA_STATES, RECEIVERS, lawnmower_path, leg speeds, the "both" side, quadratic surge drag).
Development only: removed before the final commit. It ignores the sea, the leg speeds and the
quadratic drag, and steps the vessels one after the other with ``simulate``."""

import math
from dataclasses import dataclass, field

from services.sim import otter_plant, scenarios, simulator
from services.sim.otter_plant import Current
from services.sim.scenarios import Fault
from services.sim.simulator import GnssModel


class OtterPlantParams(otter_plant.OtterPlantParams, frozen=True):
    d_uu_ns2pm2: float = 0.0


@dataclass(frozen=True, slots=True)
class SeaState:
    name: str = "calm"


SEA_STATES = {name: SeaState(name) for name in ("calm", "moderate", "rough")}

RECEIVERS = {
    "ideal": GnssModel(position_sigma_m=0.0, sog_sigma_mps=0.0, cog_sigma_deg=0.0),
    "typical": GnssModel(rate_hz=5.0, random_walk_m_per_sqrt_s=0.05, dropout_probability=0.01, time_jitter_s=0.002),
    "typical-1hz": GnssModel(rate_hz=1.0, random_walk_m_per_sqrt_s=0.05, dropout_probability=0.01, time_jitter_s=0.002),
}


@dataclass(frozen=True, slots=True)
class SimConfig:
    waypoints: list[tuple[float, float]]
    duration_s: float = 600.0
    speed_mps: float = 1.5
    faults: list[Fault] = field(default_factory=list)
    current: Current = Current()
    plant: OtterPlantParams = OtterPlantParams()
    gnss: GnssModel = GnssModel()
    sea: SeaState = SeaState()
    leg_speeds_mps: tuple[float, ...] = ()
    t0_s: float = 1767225600.0
    dt_s: float = 0.02
    seed: int = 0


def parse_fault(spec: str) -> Fault:
    if spec.startswith("both:"):
        f = scenarios.parse_fault("port:" + spec[5:])
        return Fault("both", f.loss, f.start_s, f.end_s, f.kind, f.period_s)
    return scenarios.parse_fault(spec)


def _base(c: SimConfig) -> simulator.SimConfig:
    faults = []
    for f in c.faults:
        if f.side == "both":
            faults += [Fault(s, f.loss, f.start_s, f.end_s, f.kind, f.period_s) for s in ("port", "stbd")]
        else:
            faults.append(f)
    plant = otter_plant.OtterPlantParams(
        hull=c.plant.hull, m22_kg=c.plant.m22_kg, d_v_nspm=c.plant.d_v_nspm, d_vv_ns2pm2=c.plant.d_vv_ns2pm2
    )
    speed = c.leg_speeds_mps[0] if c.leg_speeds_mps else c.speed_mps
    return simulator.SimConfig(
        waypoints=c.waypoints,
        duration_s=c.duration_s,
        speed_mps=speed,
        faults=faults,
        current=c.current,
        plant=plant,
        gnss=c.gnss,
        t0_s=c.t0_s,
        dt_s=c.dt_s,
        seed=c.seed,
    )


def simulate_fleet(configs: list[SimConfig]):
    return [simulator.simulate(_base(c)) for c in configs]


def lawnmower_path(course_deg: float = 45.0, leg_m: float = 400.0, spacing_m: float = 40.0, legs: int = 6):
    c, s = math.cos(math.radians(course_deg)), math.sin(math.radians(course_deg))
    points = []
    for i in range(legs):
        across = spacing_m * i
        ends = (0.0, leg_m) if i % 2 == 0 else (leg_m, 0.0)
        for along in ends:
            points.append((along * c - across * s, along * s + across * c))
    return points
