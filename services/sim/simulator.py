"""Closed-loop Otter runs sampled by a GNSS receiver model: the project's own test bench.

``simulate_fleet`` steps V vessels together, every state an array (V,): the plant with RK4 at
``dt_s`` (<= 0.02 s, the same for all), the autopilot every step, the sea's forces held over
each step; it samples each vessel's track at its receiver's rate (as it was latency_s before
the fix's date) and hands it to the receiver model (services/sim/receiver.py). Each vessel's
log has the columns ``propwatch analyze`` reads (t_s, lat_deg, lon_deg, sog_mps, cog_deg,
port_rpm_cmd, stbd_rpm_cmd) plus the truth (port_loss_true, stbd_loss_true, heading_deg_true),
lost fixes left out. Its noise comes from its own seed, so a vessel's log is the same alone or
in any batch. ``simulate`` is a fleet of one.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from services.sim.otter_control import LineOfSight, OtterAutopilot
from services.sim.otter_plant import Current, OtterPlantParams, Plant
from services.sim.receiver import GnssModel, receive
from services.sim.scenarios import Fault, losses_at
from services.sim.sea import CHUNK_STEPS, SEA_STATES, Sea, SeaState
from services.twin.geodesy import NedOrigin
from services.twin.thrust import RPM_PER_RADPS

__all__ = ["LOG_COLUMNS", "GnssModel", "SimConfig", "redated", "simulate", "simulate_fleet"]

LOG_COLUMNS = (
    "t_s",
    "lat_deg",
    "lon_deg",
    "sog_mps",
    "cog_deg",
    "port_rpm_cmd",
    "stbd_rpm_cmd",
    "port_loss_true",
    "stbd_loss_true",
    "heading_deg_true",
)


@dataclass(frozen=True, slots=True)
class SimConfig:
    waypoints: list[tuple[float, float]]
    duration_s: float = 600.0
    speed_mps: float = 1.5
    leg_speeds_mps: tuple[float, ...] = ()  # leg i at leg_speeds_mps[i % len]; empty: speed_mps throughout
    faults: list[Fault] = field(default_factory=list)
    current: Current = Current()
    sea: SeaState = SEA_STATES["calm"]
    plant: OtterPlantParams = OtterPlantParams()
    gnss: GnssModel = GnssModel()
    origin: NedOrigin = NedOrigin(63.4305, 10.3951)
    t0_s: float = 1767225600.0  # 2026-01-01T00:00:00Z: receiver time of the first sample
    dt_s: float = 0.02
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.dt_s <= 0.02:
            raise ValueError(f"integration step must be in (0, 0.02] s, got {self.dt_s}")
        if not (self.duration_s > 0.0 and self.gnss.rate_hz > 0.0):
            raise ValueError("duration and GNSS rate must be > 0")
        if any(not s > 0.0 for s in self.leg_speeds_mps):
            raise ValueError("leg speeds must be > 0")

    @property
    def speeds_mps(self) -> tuple[float, ...]:
        return self.leg_speeds_mps or (self.speed_mps,)


class _Track:
    """Each vessel's truth at its fix steps (every steps_per_fix from 0, below its n_steps): the
    commands, losses and heading of the step, and the track latency steps before it."""

    def __init__(self, configs: list[SimConfig], n_steps: np.ndarray) -> None:
        dt = configs[0].dt_s
        self.every = np.array([max(1, round(1.0 / (c.gnss.rate_hz * dt))) for c in configs])
        self.lag = np.array([round(c.gnss.latency_s / dt) for c in configs])
        self.n_steps, self.fixes = n_steps, -(-n_steps // self.every)
        self.offset = np.concatenate(([0], np.cumsum(self.fixes)[:-1]))
        self.at_fix = np.zeros((5, self.fixes.sum()))  # port and stbd commands and losses, heading
        self.before = np.zeros((4, self.fixes.sum()))  # north, east, v_north, v_east
        self.period, self._due_at = math.lcm(*self.every.tolist()), {}
        self._ends_from = self.n_steps.min() - self.lag.max()

    def _due(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(vessels with a fix at this step, vessels whose fix is latency steps ahead), looked
        up by the phase of the step in the common period of all fix schedules."""
        phase = step % self.period
        if phase not in self._due_at:
            self._due_at[phase] = (
                np.flatnonzero(phase % self.every == 0),
                np.flatnonzero((phase + self.lag) % self.every == 0),
            )
        at_fix, before = self._due_at[phase]
        if step >= self._ends_from:  # some vessels' runs end: no fix past them
            at_fix, before = at_fix[step < self.n_steps[at_fix]], before[step + self.lag[before] < self.n_steps[before]]
        return at_fix, before

    def sample(self, step: int, state, n_cmd, losses, plant: Plant) -> None:
        at_fix, before = self._due(step)
        if at_fix.size:
            at = self.offset[at_fix] + step // self.every[at_fix]
            self.at_fix[:, at] = np.concatenate((n_cmd[:, at_fix], losses[:, at_fix], state[2:3, at_fix]))
        if before.size:
            at = self.offset[before] + (step + self.lag[before]) // self.every[before]
            self.before[:, at] = np.concatenate((state[0:2, before], plant.ground_velocity(state[:, before], before)))

    def log(self, v: int, config: SimConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
        fixes = slice(self.offset[v], self.offset[v] + self.fixes[v])
        step = np.arange(self.fixes[v]) * self.every[v]
        seen = step >= self.lag[v]  # a fix dated before the run plus the latency saw nothing
        (port, stbd, port_loss, stbd_loss, psi), track = self.at_fix[:, fixes][:, seen], self.before[:, fixes][:, seen]
        got = receive(config.gnss, config.t0_s + step[seen] * config.dt_s, *track, rng)
        columns = {
            "t_s": got.t_s,
            "sog_mps": got.sog_mps,
            "cog_deg": got.cog_deg,
            "port_rpm_cmd": port * RPM_PER_RADPS,
            "stbd_rpm_cmd": stbd * RPM_PER_RADPS,
            "port_loss_true": port_loss,
            "stbd_loss_true": stbd_loss,
            "heading_deg_true": np.degrees(psi) % 360.0,
        }
        log = {name: column[got.kept] for name, column in columns.items()}
        log["lat_deg"], log["lon_deg"] = config.origin.to_geodetic(got.north_m[got.kept], got.east_m[got.kept])
        return {name: log[name] for name in LOG_COLUMNS}


def simulate_fleet(configs: list[SimConfig]) -> list[dict[str, np.ndarray]]:
    """Run the closed loops of all configs together; each one's GNSS log as columns (LOG_COLUMNS)."""
    if not configs:
        return []
    dt = configs[0].dt_s
    if any(c.dt_s != dt for c in configs):
        raise ValueError("simulate_fleet needs the same dt_s for every vessel")
    rngs = [np.random.default_rng(c.seed).spawn(2) for c in configs]  # the sea's and the receiver's
    plant = Plant([c.plant for c in configs], [c.current for c in configs])
    path = LineOfSight(*(c.waypoints for c in configs))
    autopilot = OtterAutopilot(plant.hull, path, [c.speeds_mps for c in configs])
    sea = Sea([c.sea for c in configs], [sea_rng for sea_rng, _ in rngs], dt)
    state = np.zeros((8, len(configs)))
    state[0:2] = path.points[:, 0].T
    state[2], state[3] = path.path_angle, autopilot.speed_setpoint()
    n_steps = np.array([round(c.duration_s / dt) for c in configs])
    track = _Track(configs, n_steps)
    for step in range(n_steps.max()):
        if step % CHUNK_STEPS == 0:  # the faults' losses over the next chunk of steps, (steps, 2, V)
            t = (step + np.arange(CHUNK_STEPS)) * dt
            chunk = np.stack([np.stack(losses_at(c.faults, t)) for c in configs], axis=-1).transpose(1, 0, 2)
        losses = chunk[step % CHUNK_STEPS]
        n_cmd = autopilot.command(state[0], state[1], state[2], state[3], state[5], dt)
        force = sea.forces(state[2])
        track.sample(step, state, n_cmd, losses, plant)
        state = plant.step(state, n_cmd, losses, dt, force)
    return [track.log(v, c, receiver_rng) for v, (c, (_, receiver_rng)) in enumerate(zip(configs, rngs))]


def simulate(config: SimConfig) -> dict[str, np.ndarray]:
    """Run one closed loop and return its GNSS log as columns (LOG_COLUMNS)."""
    return simulate_fleet([config])[0]


def redated(log: dict[str, np.ndarray], by_s: float) -> dict[str, np.ndarray]:
    """The same voyage with its receiver clock moved by ``by_s``: a run simulated ahead of time
    and sailed live is dated from when it sails, not from when its simulation began."""
    return {**log, "t_s": log["t_s"] + by_s}
