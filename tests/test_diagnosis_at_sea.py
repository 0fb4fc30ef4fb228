"""The twin at sea: waves and wind, a receiver with wandering error, multipath, outages and
latency, survey lines and slow running, on a hull unlike the book (quadratic drag, its own
masses) learned once from a separate commissioning run. One batched simulation of every case,
judged by the aggregator's rule (services.evaluation.runner, as `propwatch evaluate` runs them).
"""

import functools

import numpy as np
import pytest

from services.evaluation import metrics
from services.evaluation.campaign import Cell, FaultSpec, HullPerturbation, RunSpec, VesselSpec
from services.evaluation.runner import commissioning_config, feed_fleet, plant_params, run_config
from services.sim.simulator import simulate_fleet
from services.twin.calibration import calibrate

ONSET_S = 60.0
VESSEL = VesselSpec(
    "otter-sea",
    HullPerturbation(mass=1.08, inertia=0.93, surge_drag=1.06, yaw_drag=0.95, thrust=0.97, d_uu_ns2pm2=21.0),
    commissioning_s=600.0,
    commissioning_sea="calm",
    seed=41,
)
CASES = {  # name: (cell, fault, duration)
    "survey-30-port": (Cell("moderate", "survey", "cruise", "5hz"), FaultSpec("step", "port", 0.30, ONSET_S), 240.0),
    "slow-30-stbd": (Cell("moderate", "straight", "slow", "5hz"), FaultSpec("step", "stbd", 0.30, ONSET_S), 240.0),
    "1hz-30-stbd": (Cell("moderate", "straight", "cruise", "1hz"), FaultSpec("step", "stbd", 0.30, ONSET_S), 240.0),
    "12-port": (Cell("moderate", "straight", "cruise", "5hz"), FaultSpec("step", "port", 0.12, ONSET_S), 240.0),
    "dead-slow": (Cell("moderate", "survey", "slow", "5hz"), FaultSpec("dead", "port", 1.0, ONSET_S), 240.0),
    "healthy-survey": (Cell("moderate", "survey", "cruise", "5hz"), FaultSpec("healthy"), 900.0),
}


RUNS = [RunSpec(i, 0, cell, fault, duration, 100 + i) for i, (cell, fault, duration) in enumerate(CASES.values())]


@functools.cache
def voyages() -> tuple[dict, list[dict]]:
    """The commissioning run and every case, simulated as one fleet (a vessel's log is the same
    alone or in a batch; one at a time, the commissioning alone took ~25 s)."""
    commissioning = commissioning_config(VESSEL, (0.6, 1.0, 1.4, 1.8))
    first, *logs = simulate_fleet([commissioning, *(run_config(run, VESSEL) for run in RUNS)])
    return first, logs


@functools.cache
def commissioned():
    log = voyages()[0]
    names = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg", "port_rpm_cmd", "stbd_rpm_cmd")
    return calibrate(list(zip(*(log[n].tolist() for n in names))))


@functools.cache
def outcomes() -> dict:
    runs, logs = RUNS, voyages()[1]
    configs = [run_config(run, VESSEL) for run in runs]
    hull = commissioned().params
    records = feed_fleet(runs, logs, [hull] * len(runs), [c.t0_s for c in configs])
    return dict(zip(CASES, records))


def final_loss(record, window_s=60.0) -> np.ndarray:
    return record.loss[record.t_rel >= record.spec.duration_s - window_s].mean(axis=0)


def test_commissioning_on_survey_lines_learns_quadratic_drag_and_the_speeds_it_ran_at():
    calibration = commissioned()
    hull = calibration.params
    assert "d_uu_ns2pm2" in calibration.surge.fitted and hull.d_uu_ns2pm2 > 5.0  # the plant has 21
    assert hull.u_min_mps < 0.7 and hull.u_max_mps > 1.6


def test_commissioning_learns_the_yaw_damping_a_turning_hulls_sway_adds():
    # the plant's Munk moment (m11 - m22) u v with its sway at the quasi-steady v = -m11 u r / d_v
    # is a yaw damping of -(m22 - m11) m11 / d_v per U^2 (less with cross-flow drag)
    calibration, plant = commissioned(), plant_params(VESSEL.hull)
    quasi_steady = -(plant.m22_kg - plant.hull.m11_kg) * plant.hull.m11_kg / plant.d_v_nspm
    assert "d_ruu_ns3pm" in calibration.yaw.fitted
    assert 1.3 * quasi_steady < calibration.params.d_ruu_ns3pm < 0.5 * quasi_steady
    assert calibration.yaw.r_squared > 0.7  # 0.46 with a yaw damping the same at every speed


@pytest.mark.parametrize("case", ["survey-30-port", "slow-30-stbd", "1hz-30-stbd"])
def test_a_30_percent_loss_at_sea_is_found_on_its_side_within_45_s(case):
    record = outcomes()[case]
    fault = record.spec.fault
    detection = metrics.detection(fault, record.transitions)
    assert detection.firing_delay_s is not None and detection.firing_delay_s <= 45.0, record.transitions
    assert metrics.other_side_silent(fault, record.transitions)
    assert not metrics.false_alarms(fault, record.transitions)["propulsion_efficiency"]
    side = ("port", "stbd").index(fault.side)
    assert final_loss(record)[side] == pytest.approx(0.30, abs=0.08)


def test_a_12_percent_loss_at_sea_reads_about_012_and_stays_below_the_warning():
    record = outcomes()["12-port"]
    assert final_loss(record)[0] == pytest.approx(0.12, abs=0.05)
    assert not [t for t in record.transitions if t[4] == "firing"], record.transitions


def test_a_dead_propeller_at_slow_speed_is_critical_within_30_s_and_the_other_side_stays_silent():
    record = outcomes()["dead-slow"]
    fault = record.spec.fault
    detection = metrics.detection(fault, record.transitions)
    assert detection.firing_delay_s is not None and detection.firing_delay_s <= 30.0, record.transitions
    assert metrics.other_side_silent(fault, record.transitions)


def test_healthy_survey_lines_at_sea_raise_no_propeller_alert():
    # at cruise; at slow speed in a moderate sea the twin still cries wolf (`propwatch evaluate`
    # measures how often: README, "Diagnosis at sea")
    record = outcomes()["healthy-survey"]
    assert not metrics.false_alarms(record.spec.fault, record.transitions)["propeller_loss"], record.transitions
    assert np.all(np.abs(final_loss(record)) < 0.1)
