"""The campaign run as a fleet: commissioning (a hull learned per vessel), then every run
simulated in batches with ``simulate_fleet`` and fed, a time step at a time, to one
``TwinGroup`` (otter model), each accepted fix turned into the wire FaultEstimate and judged by
the aggregator's rule: ``services.analysis.batch.run_logs``, which ``propwatch analyze`` runs
its logs through.

Nothing here reads or writes files: ``run_campaign`` returns a ``RunRecord`` per run.
"""

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from services.analysis.batch import LogColumns, run_logs
from services.evaluation.campaign import (
    BASE_COURSE_DEG,
    CROSS_CURRENT_MPS,
    RECEIVER_NAMES,
    Campaign,
    HullPerturbation,
    RunSpec,
    VesselSpec,
    legs_needed,
)
from services.sim.otter_plant import Current, OtterPlantParams
from services.sim.receiver import RECEIVERS
from services.sim.scenarios import lawnmower_path, parse_fault, s_turn_path, straight_path
from services.sim.sea import SEA_STATES
from services.sim.simulator import SimConfig, simulate_fleet
from services.twin.calibration import calibrate
from services.twin.otter_params import OtterParams
from services.twin.twin import TwinConfig

SURVEY_LEG_M = 200.0
SURVEY_SPEED_FACTORS = (1.0, 0.8, 1.1)  # leg speed set-points, times the cell's speed
COMMISSIONING_LEG_M = 150.0  # for 600 s of commissioning; shorter runs, shorter legs
BATCH = 128  # vessels simulated and fed together
OTTER = TwinConfig(model="otter")  # the twin as the estimator runs it


@dataclass
class RunRecord:
    """What one run gave: every alert transition (seconds from the run's start), and per
    accepted fix its time, estimated and true loss (port, stbd)."""

    spec: RunSpec
    transitions: list[tuple[float, str, str | None, str, str]]  # (t, kind, side, level, state)
    t_rel: np.ndarray
    loss: np.ndarray  # (k, 2)
    loss_true: np.ndarray  # (k, 2)
    fixes: int
    rejected: dict = field(default_factory=dict)


@dataclass
class Commissioned:
    vessel: VesselSpec
    hull: OtterParams  # learned
    summary: str
    speed_min_mps: float  # the commissioning run's SOG, 2nd percentile
    speed_max_mps: float  # and 98th


def plant_params(h: HullPerturbation) -> "OtterPlantParams":
    book, base = OtterParams(), OtterPlantParams()
    hull = OtterParams(
        m11_kg=book.m11_kg * h.mass,
        m33_kgm2=book.m33_kgm2 * h.inertia,
        d_u_nspm=book.d_u_nspm * h.surge_drag,
        d_r_nms=book.d_r_nms * h.yaw_drag,
        d_rr_nms2=book.d_rr_nms2 * h.yaw_drag,
        k_fwd=book.k_fwd * h.thrust,
        k_rev=book.k_rev * h.thrust,
    )
    return OtterPlantParams(
        hull=hull,
        m22_kg=base.m22_kg * h.mass,
        d_v_nspm=base.d_v_nspm * h.sway_drag,
        d_vv_ns2pm2=base.d_vv_ns2pm2 * h.sway_drag,
        d_uu_ns2pm2=h.d_uu_ns2pm2,
    )


def commissioning_config(vessel: VesselSpec, speeds: tuple[float, ...]) -> "SimConfig":
    leg_m = COMMISSIONING_LEG_M * vessel.commissioning_s / 600.0  # every leg speed within the run
    legs = legs_needed(vessel.commissioning_s, max(speeds), leg_m)
    return SimConfig(
        waypoints=lawnmower_path(BASE_COURSE_DEG, leg_m, 40.0, legs),
        duration_s=vessel.commissioning_s,
        speed_mps=speeds[0],
        leg_speeds_mps=tuple(speeds),
        plant=plant_params(vessel.hull),
        gnss=RECEIVERS["typical"],
        sea=SEA_STATES[vessel.commissioning_sea],
        seed=vessel.seed,
    )


def run_config(run: RunSpec, vessel: VesselSpec) -> "SimConfig":
    cell, speed = run.cell, run.cell.speed_mps
    length = run.duration_s * speed * 1.5 + 200.0
    extra = {}
    current = Current()
    if cell.manoeuvre == "straight":
        waypoints = straight_path(BASE_COURSE_DEG, length)
    elif cell.manoeuvre == "s-turn":
        waypoints = s_turn_path(BASE_COURSE_DEG, length_m=length)
        current = Current(CROSS_CURRENT_MPS, (BASE_COURSE_DEG + 90.0) % 360.0)
    elif cell.manoeuvre == "survey":
        speeds = tuple(round(speed * f, 3) for f in SURVEY_SPEED_FACTORS)
        waypoints = lawnmower_path(
            BASE_COURSE_DEG, SURVEY_LEG_M, 40.0, legs_needed(run.duration_s, max(speeds), SURVEY_LEG_M)
        )
        extra["leg_speeds_mps"] = speeds
    else:
        raise ValueError(f"unknown manoeuvre {cell.manoeuvre!r}")
    spec = run.fault.sim_spec
    return SimConfig(
        waypoints=waypoints,
        duration_s=run.duration_s,
        speed_mps=speed,
        faults=[parse_fault(spec)] if spec else [],
        current=current,
        plant=plant_params(vessel.hull),
        gnss=RECEIVERS[RECEIVER_NAMES[cell.receiver]],
        sea=SEA_STATES[cell.sea],
        seed=run.seed,
        **extra,
    )


def _fixes(log: dict) -> list[tuple]:
    names = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg", "port_rpm_cmd", "stbd_rpm_cmd")
    return list(zip(*(log[n].tolist() for n in names)))


def commission(campaign: Campaign, progress=None) -> list[Commissioned]:
    """Each vessel's healthy commissioning run, and the hull its twin learns from it (once)."""
    out = []
    speeds = campaign.commissioning_speeds_mps
    for start in range(0, len(campaign.vessels), BATCH):
        vessels = campaign.vessels[start : start + BATCH]
        logs = simulate_fleet([commissioning_config(v, speeds) for v in vessels])
        for vessel, log in zip(vessels, logs):
            cal = calibrate(_fixes(log))
            sog = log["sog_mps"]
            out.append(Commissioned(vessel, cal.params, cal.summary(), *np.percentile(sog, [2.0, 98.0]).tolist()))
            if progress:
                progress("commissioning", len(out), len(campaign.vessels))
    return out


def feed_fleet(
    runs: list[RunSpec], logs: list[dict], hulls: list[OtterParams], t0_s: list[float], twin: TwinConfig = OTTER
) -> list[RunRecord]:
    """All runs' fixes through one TwinGroup, each log whole (``services.analysis.batch``, as
    ``propwatch analyze`` runs many logs), each fix with the command the log carries, every
    estimate judged (the hull was learned beforehand, on the commissioning run)."""
    columns = [
        LogColumns(
            *(log[name] for name in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")),
            rpm=np.stack([log["port_rpm_cmd"], log["stbd_rpm_cmd"]], axis=1),
        )
        for log in logs
    ]
    names = [f"v{run.vessel}-r{run.index}" for run in runs]
    fed = run_logs(twin, columns, hulls, names)
    records = []
    for run, log, t0, done in zip(runs, logs, t0_s, fed):
        truth = np.stack([log["port_loss_true"], log["stbd_loss_true"]], axis=1)
        records.append(
            RunRecord(
                spec=run,
                transitions=[(a.t_s - t0, a.kind, a.side, a.level, a.state) for a in done.transitions],
                t_rel=log["t_s"][done.k] - t0,
                loss=done.loss,
                loss_true=truth[done.k],
                fixes=len(done.k),
                rejected=dict(done.rejected),
            )
        )
    return records


def run_campaign(
    campaign: Campaign, progress=None, twin: TwinConfig = OTTER
) -> tuple[list[Commissioned], list[RunRecord]]:
    commissioned = commission(campaign, progress)
    batches = defaultdict(list)  # simulate_fleet steps a batch together: one duration each
    for run in campaign.runs:
        batches[run.duration_s].append(run)
    records: list[RunRecord] = []
    total_s, done_s = sum(r.duration_s for r in campaign.runs), 0.0
    for duration in sorted(batches):
        runs = batches[duration]
        for start in range(0, len(runs), BATCH):
            chunk = runs[start : start + BATCH]
            configs = [run_config(run, campaign.vessels[run.vessel]) for run in chunk]
            logs = simulate_fleet(configs)
            t0 = [float(getattr(c, "t0_s", log["t_s"][0])) for c, log in zip(configs, logs)]
            records += feed_fleet(chunk, logs, [commissioned[r.vessel].hull for r in chunk], t0, twin)
            done_s += duration * len(chunk)
            if progress:
                progress("runs", done_s / 3600.0, total_s / 3600.0)
    records.sort(key=lambda r: r.spec.index)
    return commissioned, records
