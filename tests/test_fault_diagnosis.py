"""Issue 3's targets, measured on the project's own simulator over several seeds.

The command-aware twin runs as deployed: with a hull learned once from a separate healthy
commissioning run of the same vessel (DESIGN 3.3b), or from the first minutes of the log.
"""

import functools
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest

from services.analysis.analyze import analyze
from services.sim.otter_plant import Current, OtterPlantParams
from services.sim.scenarios import SCENARIOS, parse_fault
from services.sim.simulator import SimConfig, simulate_fleet
from services.twin.angles import wrap_pi
from services.twin.calibration import calibrate
from services.twin.otter_params import OtterParams

ONSET_S = 60.0
BOOK = OtterParams()


def voyage(scenario, faults=(), seed=1, duration_s=150.0, current=Current(), plant=OtterPlantParams()):
    """A run's arguments, defaults filled in: the key of its log."""
    return scenario, tuple(faults), seed, duration_s, current, plant


def config_of(scenario, faults, seed, duration_s, current, plant) -> SimConfig:
    faults = [parse_fault(f) for f in faults]
    path = SCENARIOS[scenario]()
    return SimConfig(path, duration_s=duration_s, faults=faults, current=current, plant=plant, seed=seed)


@functools.cache
def fleet() -> dict:
    """Every voyage this module's tests sail, simulated as one fleet: a vessel's log is the
    same alone or in a batch (tests/test_sim_world.py), and a batch of them costs about what one
    vessel does."""
    sides = ["straight", "s-turn"]
    perturbed = [OtterPlantParams(hull=hull) for hull in PERTURBED.values()]
    runs = [voyage("s-turn", seed=99, duration_s=300.0, plant=plant) for plant in [OtterPlantParams(), *perturbed]]
    runs += [voyage(sc, ("port:0.3@60",), seed) for sc in sides for seed in (1, 2)]
    runs += [voyage(sc, ("stbd:0.3@60",), 3) for sc in sides] + [voyage(sc, ("stbd:dead@60",), 4) for sc in sides]
    runs += [voyage(sc, (), 5, 600.0, current) for sc, current in HEALTHY_CASES]
    runs += [voyage(sc, ("port:0.3@60",), 6, 150.0, Current(), plant) for sc in sides for plant in perturbed]
    return dict(zip(runs, simulate_fleet([config_of(*run) for run in runs])))


def run(*args, **kwargs):
    key = voyage(*args, **kwargs)
    assert key in fleet(), f"add {key} to fleet()"
    return fleet()[key]


def fixes(log, commands=True):
    keys = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")
    rows = []
    for i in range(len(log["t_s"])):
        row = {k: float(log[k][i]) for k in keys}
        row["port_rpm_cmd"] = float(log["port_rpm_cmd"][i]) if commands else None
        row["stbd_rpm_cmd"] = float(log["stbd_rpm_cmd"][i]) if commands else None
        rows.append(SimpleNamespace(**row))
    return rows


@functools.cache
def commissioned_hull(plant=OtterPlantParams()) -> OtterParams:
    """The hull learned from a separate healthy 5-minute s-turn run (its own seed)."""
    log = run("s-turn", seed=99, duration_s=300.0, plant=plant)
    rows = zip(*(log[k] for k in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg", "port_rpm_cmd", "stbd_rpm_cmd")))
    return calibrate(rows, BOOK).params


def judged(result, side):
    t0, estimates = result.trace[0].estimate.t_s, [p.estimate for p in result.trace]
    return np.array([(e.t_s - t0, getattr(e, f"{side}_loss")) for e in estimates if getattr(e, f"{side}_excited")])


def propeller_alerts(result, side):
    return [a for a in result.alerts if a["kind"] == "propeller_loss" and a["side"] == side]


def assert_finds_30_percent(result, faulty, healthy):
    bad, good = judged(result, faulty), judged(result, healthy)
    settled = bad[bad[:, 0] >= ONSET_S + 20.0, 1]
    assert len(settled) > 200 and np.all(np.abs(settled - 0.30) <= 0.05)  # within 20 s, and stays
    assert np.all(np.abs(good[:, 1]) <= 0.08)
    assert propeller_alerts(result, faulty) and not propeller_alerts(result, healthy)
    assert not [a for a in result.alerts if a["kind"] == "propulsion_efficiency"]


@pytest.mark.parametrize("scenario", ["straight", "s-turn"])
@pytest.mark.parametrize("seed", [1, 2])
def test_a_30_percent_port_loss_is_found_and_isolated(scenario, seed):
    result = analyze(fixes(run(scenario, ("port:0.3@60",), seed)), model="otter", hull=commissioned_hull())
    assert_finds_30_percent(result, "port", "stbd")


@pytest.mark.parametrize("scenario", ["straight", "s-turn"])
def test_a_30_percent_stbd_loss_is_found_and_isolated(scenario):
    result = analyze(fixes(run(scenario, ("stbd:0.3@60",), 3)), model="otter", hull=commissioned_hull())
    assert_finds_30_percent(result, "stbd", "port")


@pytest.mark.parametrize("scenario", ["straight", "s-turn"])
def test_a_dead_propeller_is_critical(scenario):
    result = analyze(fixes(run(scenario, ("stbd:dead@60",), 4)), model="otter", hull=commissioned_hull())
    levels = {a["level"] for a in propeller_alerts(result, "stbd")}
    assert "critical" in levels
    assert not propeller_alerts(result, "port")


HEALTHY_CASES = [
    ("straight", Current()),
    ("s-turn", Current()),
    ("straight", Current(0.3, 225.0)),
    ("s-turn", Current(0.3, 135.0)),
]


@pytest.mark.parametrize(
    ("scenario", "current"), HEALTHY_CASES, ids=["straight", "s-turn", "straight-head-current", "s-turn-cross-current"]
)
def test_ten_healthy_minutes_raise_nothing(scenario, current):
    # learned from the log's own first two minutes: the hull in the water it is sailing in
    result = analyze(fixes(run(scenario, (), 5, 600.0, current)), model="otter", learn_s=120.0)
    assert result.alerts == []
    for side in ("port", "stbd"):
        assert np.all(np.abs(judged(result, side)[:, 1]) <= 0.08)


def test_a_head_current_on_book_values_is_a_common_loss_not_a_propeller_fault():
    # GNSS cannot tell a head current from fouling on a straight leg (DESIGN 3.3b): without
    # learning it reads as lost efficiency on both sides, and no propeller alert comes of it
    result = analyze(fixes(run("straight", (), 5, 600.0, Current(0.3, 225.0))), model="otter")
    assert {(a["kind"], a["level"]) for a in result.alerts} == {("propulsion_efficiency", "warning")}
    assert result.sides["port"]["loss_final"] == pytest.approx(0.2, abs=0.03)
    assert result.sides["stbd"]["loss_final"] == pytest.approx(0.2, abs=0.03)


PERTURBED = {
    "heavier": msgspec.structs.replace(
        BOOK,
        d_u_nspm=BOOK.d_u_nspm * 1.3,
        m33_kgm2=BOOK.m33_kgm2 * 1.5,
        d_r_nms=BOOK.d_r_nms * 1.5,
        d_rr_nms2=BOOK.d_rr_nms2 * 1.5,
    ),
    "lighter": msgspec.structs.replace(
        BOOK,
        d_u_nspm=BOOK.d_u_nspm * 0.7,
        m33_kgm2=BOOK.m33_kgm2 * 0.5,
        d_r_nms=BOOK.d_r_nms * 0.5,
        d_rr_nms2=BOOK.d_rr_nms2 * 0.5,
    ),
}


@pytest.mark.parametrize("hull", PERTURBED, ids=str)
@pytest.mark.parametrize("scenario", ["straight", "s-turn"])
def test_a_hull_unlike_the_book_is_misjudged_until_it_is_learned(hull, scenario):
    plant = OtterPlantParams(hull=PERTURBED[hull])
    log = run(scenario, ("port:0.3@60",), 6, 150.0, Current(), plant)
    naive = analyze(fixes(log), model="otter", hull=BOOK)
    healthy_before = judged(naive, "stbd")
    assert np.median(np.abs(healthy_before[healthy_before[:, 0] < ONSET_S, 1])) > 0.15  # badly wrong
    learned = analyze(fixes(log), model="otter", hull=commissioned_hull(plant))
    assert_finds_30_percent(learned, "port", "stbd")


@pytest.mark.parametrize("scenario", ["straight", "s-turn"])
def test_gnss_only_records_what_the_papers_method_achieves(scenario):
    """The kinematic model on the same 30 % port runs. Its inputs come from the fixes and are
    ~0 at cruise, so it never has the excitation to judge a propeller and says so (no loss,
    no alert), while its raw estimate stays near 0 (the paper saw 0.12 on a straight line and
    nothing in an S-manoeuvre; the README gives these figures beside the command-aware ones)."""
    result = analyze(fixes(run(scenario, ("port:0.3@60",), 1), commands=False), model="kinematic")
    assert result.model == "kinematic"
    assert result.sides["port"]["loss_final"] is None and result.sides["stbd"]["loss_final"] is None
    assert result.alerts == []
    t0, estimates = result.trace[0].estimate.t_s, [p.estimate for p in result.trace]
    raw = [e.port_loss for e in estimates if e.t_s - t0 > ONSET_S + 20.0]  # excited or not
    assert len(raw) > 300 and np.median(raw) < 0.05
    # and it is at work, not silent: it follows the vessel (speed and course from the fixes)
    moving = [p for p in result.trace if p.fix.sog_mps > 1.0]
    speed_err = [p.estimate.state["speed_mps"] - p.fix.sog_mps for p in moving]
    course_err = [abs(wrap_pi(p.estimate.state["course_rad"] - np.radians(p.fix.cog_deg))) for p in moving]
    assert (
        len(moving) > 500 and np.sqrt(np.mean(np.square(speed_err))) < 0.1 and np.median(course_err) < np.radians(3.0)
    )
