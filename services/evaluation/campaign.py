"""The campaign: which runs, on which vessels, in which conditions (pure data, seeded).

A ``Cell`` is one set of conditions (sea state, manoeuvre, speed, receiver); a ``RunSpec`` is
one run of one vessel in a cell with one fault; a ``VesselSpec`` is a vessel with its own plant
hull (the book Otter perturbed) and the healthy commissioning run its twin's hull is learned
from. ``build_campaign(size, seed)`` gives every one of them, and the same seed gives the same
campaign: every random draw comes from the campaign seed.
"""

import math
from dataclasses import dataclass

import numpy as np

SEAS = ("calm", "moderate", "rough")
MANOEUVRES = ("straight", "survey", "s-turn")
SPEEDS = {"cruise": 1.5, "slow": 0.8}
RECEIVER_NAMES = {"5hz": "typical", "1hz": "typical-1hz"}  # cell label -> RECEIVERS preset
STEP_LOSSES = (0.05, 0.10, 0.12, 0.20, 0.30, 0.50)
SIDES = ("port", "stbd")
CROSS_CURRENT_MPS = 0.3  # the s-turn runs across a current, square to the base course
BASE_COURSE_DEG = 45.0
FOUL_ONE_LOSS = 0.40
FOUL_BOTH_LOSS = 0.25
COMMISSIONING_SPEEDS = (0.6, 1.0, 1.4, 1.8)  # leg speed set-points, m/s (cycling)


@dataclass(frozen=True, slots=True)
class Cell:
    sea: str
    manoeuvre: str
    speed: str  # key of SPEEDS
    receiver: str  # key of RECEIVER_NAMES

    @property
    def name(self) -> str:
        return f"{self.sea}/{self.manoeuvre}/{self.speed}/{self.receiver}"

    @property
    def speed_mps(self) -> float:
        return SPEEDS[self.speed]


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """kind: healthy | step | dead | foul-one | foul-both; side: port, stbd, both or None."""

    kind: str
    side: str | None = None
    loss: float = 0.0  # final true loss
    start_s: float = 0.0
    end_s: float = 0.0  # ramps: the loss is reached here

    @property
    def label(self) -> str:
        """The loss-size group this fault is reported in."""
        if self.kind == "healthy":
            return "healthy"
        if self.kind == "step":
            return f"step {self.loss:.2f}"
        if self.kind == "dead":
            return "dead"
        return f"{self.kind} {self.loss:.2f}"

    @property
    def sim_spec(self) -> str | None:
        """The fault as the simulator's command-line spec (services.sim.scenarios.parse_fault)."""
        if self.kind == "healthy":
            return None
        if self.kind == "step":
            return f"{self.side}:{self.loss:g}@{self.start_s:g}"
        if self.kind == "dead":
            return f"{self.side}:dead@{self.start_s:g}"
        return f"{self.side}:ramp:{self.loss:g}@{self.start_s:g}-{self.end_s:g}"


@dataclass(frozen=True, slots=True)
class HullPerturbation:
    """Scale factors on the book Otter and the quadratic surge drag of one vessel's plant."""

    mass: float = 1.0  # m11 (and m22 with it)
    inertia: float = 1.0  # m33
    surge_drag: float = 1.0  # d_u
    yaw_drag: float = 1.0  # d_r and d_rr
    sway_drag: float = 1.0  # d_v and d_vv
    thrust: float = 1.0  # k_fwd and k_rev
    d_uu_ns2pm2: float = 20.0


@dataclass(frozen=True, slots=True)
class VesselSpec:
    name: str
    hull: HullPerturbation
    commissioning_s: float
    commissioning_sea: str
    seed: int


@dataclass(frozen=True, slots=True)
class RunSpec:
    index: int
    vessel: int  # index into Campaign.vessels
    cell: Cell
    fault: FaultSpec
    duration_s: float
    seed: int

    @property
    def name(self) -> str:
        side = f" {self.fault.side}" if self.fault.side else ""
        return f"run{self.index:04d} v{self.vessel} {self.cell.name} {self.fault.label}{side}"


@dataclass(frozen=True, slots=True)
class Campaign:
    size: str
    seed: int
    vessels: tuple[VesselSpec, ...]
    runs: tuple[RunSpec, ...]
    onset_s: float
    final_window_s: float = 60.0
    commissioning_speeds_mps: tuple[float, ...] = COMMISSIONING_SPEEDS

    @property
    def vessel_hours(self) -> float:
        return sum(r.duration_s for r in self.runs) / 3600.0

    @property
    def commissioning_hours(self) -> float:
        return sum(v.commissioning_s for v in self.vessels) / 3600.0


@dataclass(frozen=True, slots=True)
class Durations:
    onset_s: float
    step_s: float  # step and dead runs
    healthy_s: float
    foul_ramp_s: float
    foul_after_s: float  # run time after the ramp ends
    commissioning_s: float


DURATIONS = {
    # small: every run 240 s, so that simulate_fleet steps them all in one batch
    "small": Durations(onset_s=60.0, step_s=240.0, healthy_s=240.0, foul_ramp_s=120.0, foul_after_s=60.0,
                       commissioning_s=240.0),
    "full": Durations(onset_s=60.0, step_s=300.0, healthy_s=2400.0, foul_ramp_s=1200.0, foul_after_s=120.0,
                      commissioning_s=600.0),
}  # fmt: skip


def _seed(root: int, *path: int) -> int:
    return int(np.random.SeedSequence([root, *path]).generate_state(1)[0])


def perturbed_hull(rng: np.random.Generator) -> HullPerturbation:
    """+-10 % on masses and drag, +-5 % on thrust, 15-25 N s^2/m^2 quadratic surge drag."""

    def u(spread):
        return float(1.0 + rng.uniform(-spread, spread))

    return HullPerturbation(
        mass=u(0.10),
        inertia=u(0.10),
        surge_drag=u(0.10),
        yaw_drag=u(0.10),
        sway_drag=u(0.10),
        thrust=u(0.05),
        d_uu_ns2pm2=float(rng.uniform(15.0, 25.0)),
    )


def fault_set(d: Durations, cell_index: int) -> list[FaultSpec]:
    """Every fault of a cell: healthy, one-sided steps on each side, a dead propeller on each
    side, fouling of one side (alternating by cell) and of both."""
    on = d.onset_s
    faults = [FaultSpec("healthy")]
    faults += [FaultSpec("step", side, loss, on) for loss in STEP_LOSSES for side in SIDES]
    faults += [FaultSpec("dead", side, 1.0, on) for side in SIDES]
    faults.append(FaultSpec("foul-one", SIDES[cell_index % 2], FOUL_ONE_LOSS, on, on + d.foul_ramp_s))
    faults.append(FaultSpec("foul-both", "both", FOUL_BOTH_LOSS, on, on + d.foul_ramp_s))
    return faults


def run_duration(d: Durations, fault: FaultSpec) -> float:
    if fault.kind == "healthy":
        return d.healthy_s
    if fault.kind in ("foul-one", "foul-both"):
        return fault.end_s + d.foul_after_s
    return d.step_s


def _small_runs(d: Durations) -> list[tuple[Cell, FaultSpec]]:
    on, ramp_end = d.onset_s, d.onset_s + d.foul_ramp_s
    return [
        (Cell("calm", "straight", "cruise", "5hz"), FaultSpec("healthy")),
        (Cell("calm", "straight", "cruise", "5hz"), FaultSpec("step", "port", 0.50, on)),
        (Cell("moderate", "survey", "slow", "1hz"), FaultSpec("healthy")),
        (Cell("moderate", "s-turn", "cruise", "5hz"), FaultSpec("step", "stbd", 0.20, on)),
        (Cell("calm", "straight", "cruise", "5hz"), FaultSpec("step", "stbd", 0.12, on)),
        (Cell("moderate", "survey", "cruise", "5hz"), FaultSpec("step", "port", 0.10, on)),
        (Cell("calm", "s-turn", "slow", "5hz"), FaultSpec("dead", "port", 1.0, on)),
        (Cell("moderate", "straight", "cruise", "5hz"), FaultSpec("foul-both", "both", FOUL_BOTH_LOSS, on, ramp_end)),
    ]


def all_cells() -> list[Cell]:
    return [
        Cell(sea, manoeuvre, speed, receiver)
        for sea in SEAS
        for manoeuvre in MANOEUVRES
        for speed in SPEEDS
        for receiver in RECEIVER_NAMES
    ]


def _full_runs(d: Durations) -> list[tuple[Cell, FaultSpec]]:
    runs = []
    for i, cell in enumerate(all_cells()):
        faults = fault_set(d, i)
        if cell.sea == "moderate" and cell.manoeuvre in ("survey", "s-turn"):
            # the healthy target: >= 10 vessel-hours in a moderate sea, survey and S-manoeuvres,
            # cruise and slow (8 cells x 3 runs x 40 min = 16 h)
            faults += [FaultSpec("healthy"), FaultSpec("healthy")]
        runs += [(cell, fault) for fault in faults]
    return runs


VESSELS = {"small": 2, "full": 24}


def build_campaign(size: str = "small", seed: int = 0) -> Campaign:
    if size not in DURATIONS:
        raise ValueError(f"unknown campaign size {size!r}; known: {', '.join(DURATIONS)}")
    d = DURATIONS[size]
    vessels = tuple(
        VesselSpec(
            name=f"otter-{i:02d}",
            hull=perturbed_hull(np.random.default_rng(_seed(seed, 1, i))),
            commissioning_s=d.commissioning_s,
            commissioning_sea="calm",
            seed=_seed(seed, 2, i),
        )
        for i in range(VESSELS[size])
    )
    pairs = _small_runs(d) if size == "small" else _full_runs(d)
    runs = tuple(
        RunSpec(i, i % len(vessels), cell, fault, run_duration(d, fault), _seed(seed, 3, i))
        for i, (cell, fault) in enumerate(pairs)
    )
    return Campaign(size=size, seed=seed, vessels=vessels, runs=runs, onset_s=d.onset_s)


def legs_needed(duration_s: float, speed_mps: float, leg_m: float) -> int:
    return int(math.ceil(duration_s * speed_mps * 1.2 / leg_m)) + 2
