"""The water's current from a vessel's turns (services.twin.current): the fit on velocity
vectors alone, its gates, and the twin judging a voyage in the water's frame. The voyages come
from the project's simulator (a plant with sway, waves, a receiver with wandering error and
latency), not from the circle the fit assumes."""

import functools
import math
from types import SimpleNamespace

import numpy as np
import pytest

from schemas.codec import JSON, encode
from schemas.messages import FaultEstimate, GnssFix, PropulsionCommand
from services.analysis.batch import LogColumns, run_logs
from services.sim.otter_plant import Current
from services.sim.receiver import RECEIVERS
from services.sim.scenarios import lawnmower_path, parse_fault, s_turn_path, straight_path
from services.sim.sea import SEA_STATES
from services.sim.simulator import SimConfig, simulate_fleet
from services.twin.current import CurrentConfig, current_columns, to_water_frame
from services.twin.models import MODELS
from services.twin.otter_params import OtterParams
from services.twin.twin import STATUSES, TwinConfig
from tests.cores import ingest_command, ingest_fix

CROSS = Current(0.3, 135.0)  # square to the 45-degree base course
ON = CurrentConfig(enabled=True)
OTTER_IN_WATER = TwinConfig(model="otter", current=ON)
COLUMNS = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg", "port_rpm_cmd", "stbd_rpm_cmd")


def surge_law(params: OtterParams) -> SimpleNamespace:
    """A hull's surge drag as the columns to_water_frame takes (one row)."""
    names = ("d_u_nspm", "d_uu_ns2pm2", "surge_bias_n")
    return SimpleNamespace(**{name: np.array([getattr(params, name)]) for name in names})


BOOK = surge_law(OtterParams())
# a hull that makes 1.5 m/s on 140 N and 0.8 m/s on 50 N: d_u U + d_uu U^2 = T
HULL_1_5_AT_140 = surge_law(OtterParams(d_u_nspm=27.262, d_uu_ns2pm2=44.048))


def feed_vectors(velocities, rate_hz=5.0, thrust=None, cfg=ON, hull=BOOK):
    """The current used after each of these ground velocity vectors (k, 2), one fix each, under
    a steady thrust unless ``thrust`` (k,) is given (the propellers' total, shared equally)."""
    cols = current_columns()
    out = []
    for k, (v_n, v_e) in enumerate(velocities):
        t = np.array([k / rate_hz])
        total = 100.0 if thrust is None else thrust[k]
        *_, current, _ = to_water_frame(
            *(cols, np.zeros(1, np.intp), t, np.zeros(1), np.zeros(1)),
            np.array([math.hypot(v_n, v_e)]),
            np.array([math.atan2(v_e, v_n)]),
            *(np.full((1, 2), total / 2.0), hull, cfg, 0.2),
        )
        out.append(current[0])
    return np.array(out)


def weave(seconds, speed=0.8, current=(0.0, 0.0), noise=0.0, rate_hz=5.0, seed=0):
    """Velocity vectors of a hull weaving +-46 deg about 45 deg (period 190 s) at one speed."""
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    heading = np.radians(45.0 + 46.0 * np.sin(2.0 * np.pi * t / 190.0))
    v = speed * np.stack([np.cos(heading), np.sin(heading)], axis=1) + current
    return v + np.random.default_rng(seed).normal(0.0, noise, v.shape)


def test_a_weave_at_one_speed_through_a_current_gives_the_current():
    truth = np.array(CROSS.north_east_mps)
    exact = feed_vectors(weave(300.0, current=truth))
    assert np.abs(exact[-1] - truth).max() < 1e-3
    noisy = feed_vectors(weave(400.0, current=truth, noise=0.03))
    assert np.abs(noisy[-1] - truth).max() < 0.03


def test_a_straight_leg_shows_no_current_and_the_frame_is_the_ground_frame():
    cols = current_columns()
    for k in range(600):  # 0.3 m/s of current along a straight leg: nothing a fit can see
        *out, current, _ = to_water_frame(
            *(cols, np.zeros(1, np.intp), np.array([0.2 * k]), np.array([1.0 * k]), np.array([2.0 * k])),
            *(np.array([1.8]), np.array([0.7]), np.full((1, 2), 60.0), BOOK, ON, 0.2),
        )
        assert current[0].tolist() == [0.0, 0.0]
        np.testing.assert_allclose([v[0] for v in out], [1.0 * k, 2.0 * k, 1.8, 0.7], atol=1e-12)


def test_a_short_noisy_arc_is_not_taken_for_a_current():
    # the first 40 s of the weave sweep 35 degrees: with 0.1 m/s of noise a small circle fits
    # them as well as the true one, so no fit may be taken (seen: 0.8 m/s of current before the
    # gates), however many fixes
    currents = feed_vectors(weave(40.0, current=np.array(CROSS.north_east_mps), noise=0.1))
    assert np.abs(currents).max() == 0.0


def test_a_change_of_speed_during_a_turn_is_no_current_when_the_thrust_shows_it():
    # a 180-degree turn in which the speed through the water drops from 1.5 to 0.8 m/s: points on
    # two circles about 0, which one circle fits with its centre shifted off 0
    half = 250
    heading = np.radians(np.linspace(0.0, 180.0, 2 * half))
    speed = np.r_[np.full(half, 1.5), np.full(half, 0.8)]
    v = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    thrust = np.r_[np.full(half, 140.0), np.full(half, 50.0)]
    blind = feed_vectors(v, thrust=np.full(2 * half, 100.0))  # a thrust that hides the change
    assert np.abs(blind[-1]).max() > 0.3  # measured 0.44
    # the thrust's change shows within ~6 s (its 10 s mean moving 30 %): fits taken before that
    # still leave a trace (measured 0.05 m/s at the end, 0.14 at most), a tenth of the blind one
    seen = feed_vectors(v, thrust=thrust, hull=HULL_1_5_AT_140)
    assert np.abs(seen[-1]).max() < 0.1 and np.abs(seen).max() < 0.2


def test_a_new_speed_the_thrust_shows_is_no_current_below_the_windows_restart():
    # a turn whose second half runs 15 % slower through the water (a survey line's next leg, a
    # loss the autopilot answers): too little a change of thrust (24 %) to start the window anew,
    # but the speed the hull's surge law gives it spreads by more than 5 % in the window, and two
    # circles are no current (measured: 0.13 m/s blind, none seen)
    heading = np.radians(np.linspace(0.0, 540.0, 1000))
    speed = np.where(np.arange(1000) < 500, 1.5, 1.275)
    v = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    v += np.random.default_rng(0).normal(0.0, 0.03, v.shape)
    hull = HULL_1_5_AT_140
    thrust = hull.d_u_nspm[0] * speed + hull.d_uu_ns2pm2[0] * speed * speed
    blind = feed_vectors(v, thrust=np.full(1000, 140.0), hull=hull)  # a thrust that hides it
    seen = feed_vectors(v, thrust=thrust, hull=hull)
    assert np.abs(blind[-1]).max() > 0.1 and np.abs(seen).max() < 0.02


def test_the_config_is_checked():
    with pytest.raises(ValueError, match="window_s"):
        CurrentConfig(window_s=0.0)
    with pytest.raises(ValueError, match="explained_min"):
        CurrentConfig(explained_min=1.0)


# --- at sea: the simulator's plant and receiver, in waves ---

VOYAGES = {  # name: (waypoints, current, sea, leg speeds, fault)
    "weave-across": (s_turn_path(45.0, length_m=1500.0), CROSS, "moderate", (), None),
    "weave-across-port": (s_turn_path(45.0, length_m=1500.0), CROSS, "moderate", (), "port:0.3@300"),
    "survey-still": (lawnmower_path(45.0, 150.0, 40.0, 8), Current(), "moderate", (0.6, 1.0, 1.4, 1.8), None),
    "straight-along": (straight_path(45.0, 2000.0), Current(0.2, 45.0), "moderate", (), None),
}


@functools.cache
def logs() -> dict:
    configs = [
        SimConfig(
            waypoints=waypoints,
            duration_s=900.0,
            speed_mps=0.8,
            leg_speeds_mps=speeds,
            faults=[parse_fault(fault)] if fault else [],
            current=current,
            sea=SEA_STATES[sea],
            gnss=RECEIVERS["typical"],
            seed=7 + i,
        )
        for i, (waypoints, current, sea, speeds, fault) in enumerate(VOYAGES.values())
    ]
    return dict(zip(VOYAGES, simulate_fleet(configs)))


def sail(name: str, config: TwinConfig = OTTER_IN_WATER):
    """(t from the start, current (k, 2), theta (k, 2)) of a twin fed the voyage."""
    return sailed(config)[name][:3]


def test_until_its_turns_pin_the_current_a_weaving_twin_does_not_judge_the_common_loss():
    # the weave through a current not yet found moves both losses with it: current_unknown (the
    # aggregator's rule then judges no propulsion_efficiency; the one-sided parts still count)
    t, current, _, status = sailed(OTTER_IN_WATER)["weave-across"]
    found = t[np.flatnonzero(np.abs(current).max(axis=1) > 0.0)[0]]  # measured 86 s
    unknown = t[status == "current_unknown"]
    assert 0.0 < found - unknown[0] < 60.0 and unknown[-1] < found  # measured from 44 s
    # a straight leg turns too little for a current to move its estimates: never unknown, the
    # common loss judged there as everywhere the hull runs straight
    assert "current_unknown" not in sailed(OTTER_IN_WATER)["straight-along"][3]


@functools.cache
def sailed(config: TwinConfig) -> dict:
    """Every voyage through one TwinGroup of this config, as ``propwatch analyze`` runs many logs
    (a vessel's estimates are the same alone or in a batch)."""
    columns = [
        LogColumns(*(log[c] for c in COLUMNS[:5]), rpm=np.stack([log["port_rpm_cmd"], log["stbd_rpm_cmd"]], axis=1))
        for log in logs().values()
    ]
    runs = run_logs(config, columns, [OtterParams()] * len(columns), list(VOYAGES))
    n = len(MODELS[config.model]().state_names)  # then the current (LogRun.x)
    return {
        name: (run.t_s - run.t_s[0], run.x[:, n : n + 2], run.loss, np.array(STATUSES)[run.status])
        for name, run in zip(VOYAGES, runs, strict=True)
    }


def test_a_vessel_weaving_across_a_current_finds_it_in_a_moderate_sea():
    t, current, _ = sail("weave-across")
    late = current[t > 400.0]
    np.testing.assert_allclose(late.mean(axis=0), CROSS.north_east_mps, atol=0.06)


def test_judged_in_the_water_the_weave_across_a_current_reads_nearer_healthy():
    # in the ground's frame (--no-current) the twin reads the weave as both propellers gaining and
    # losing thrust with it; in the water's frame, once the current is found, much less so
    # (measured: rms 0.07 against 0.24, at most 0.17 against 0.40)
    t, _, theta = sail("weave-across")
    _, _, blind = sail("weave-across", TwinConfig(model="otter", current=CurrentConfig(enabled=False)))
    late = t > 250.0

    def rms(a):
        return float(np.sqrt(np.mean(a[late] ** 2)))

    assert rms(theta) < 0.5 * rms(blind) and np.abs(theta[late]).max() < 0.25


def test_a_port_loss_in_the_weave_is_read_on_its_side_in_the_waters_frame():
    # measured: port 0.27, starboard -0.15 (in the ground's frame 0.35 and -0.02): the loss is
    # found, and the healthy side's error is what is left to bring down
    t, _, theta = sail("weave-across-port")
    settled = t > 400.0
    port, stbd = theta[settled].mean(axis=0)
    assert abs(port - 0.3) < 0.06 and abs(stbd) < 0.2


@pytest.mark.parametrize("name", ["survey-still", "straight-along"])
def test_no_current_is_invented_where_the_turns_cannot_show_one(name):
    # survey lines at four speeds in still water (the speed changes at the turns), and a current
    # along a straight leg (which no fit can tell from the hull's speed): the current used stays 0
    _, current, _ = sail(name)
    assert np.abs(current).max() < 0.05


def test_a_gnss_only_twin_fits_no_current():
    # without the thrust nothing tells a change of speed from a current: the frame is the ground's
    cols = current_columns()
    for k, (v_n, v_e) in enumerate(weave(300.0, current=np.array(CROSS.north_east_mps))):
        _, _, speed, _, current, _ = to_water_frame(
            *(cols, np.zeros(1, np.intp), np.array([0.2 * k]), np.zeros(1), np.zeros(1)),
            *(np.array([math.hypot(v_n, v_e)]), np.array([math.atan2(v_e, v_n)]), None, BOOK),
            *(ON, 0.2),
        )
        assert current[0].tolist() == [0.0, 0.0] and speed[0] == pytest.approx(math.hypot(v_n, v_e))


def test_the_estimator_judges_in_the_water_when_its_settings_say_so(tmp_path, monkeypatch):
    from services.estimator.core import EstimatorCore
    from services.settings import EstimatorSettings, load_settings

    config = tmp_path / "propwatch.toml"
    config.write_text("[estimator]\ncurrent = false\n")
    monkeypatch.delenv("PROPWATCH_CURRENT", raising=False)
    assert load_settings(EstimatorSettings, "estimator").current is True  # on by default
    assert load_settings(EstimatorSettings, "estimator", str(config)).current is False
    monkeypatch.setenv("PROPWATCH_CURRENT", "yes")
    settings = load_settings(EstimatorSettings, "estimator", str(config))
    assert settings.current is True  # env over TOML
    core = EstimatorCore("w1", current=CurrentConfig(enabled=settings.current))
    command = PropulsionCommand(t_s=0.0, port_rpm_cmd=690.0, stbd_rpm_cmd=690.0)
    ingest_command(core, "fleet/v1/propulsion", encode(command, JSON), JSON, 0.0)
    for k in range(30):
        fix = GnssFix(t_s=0.2 * k, lat_deg=63.43 + 1e-5 * k, lon_deg=10.40, sog_mps=1.5, cog_deg=0.0, seq=k)
        ingest_fix(core, "fleet/v1/gnss", encode(fix, JSON), JSON, 0.2 * k)
    fault = [m for _, m in core.step(10.0) if isinstance(m, FaultEstimate)][0]
    assert core.fleet.twins["v1"].config.current.enabled
    assert fault.state["current_north_mps"] == 0.0 and fault.state["current_east_mps"] == 0.0  # a straight leg


def test_analyze_judges_a_log_in_the_water_unless_told_not_to(tmp_path, capsys):
    # `propwatch analyze` on the weave's log (as CSV with its commands): the trace's estimates
    # carry the current found; `--no-current` keeps the ground's frame
    from services import cli

    log = logs()["weave-across"]
    path = tmp_path / "weave.csv"
    rows = zip(*(log[c].tolist() for c in COLUMNS))
    path.write_text(",".join(COLUMNS) + "\n" + "".join(",".join(repr(v) for v in row) + "\n" for row in rows))
    finals = {}
    for flags in (["--no-current"], []):
        trace = tmp_path / f"trace{len(flags)}.csv"
        assert cli.main(["analyze", str(path), "--model", "otter", "--trace", str(trace), *flags]) == 0
        header, *lines = trace.read_text().splitlines()
        finals[not flags] = dict(zip(header.split(","), lines[-1].split(",")))
    capsys.readouterr()
    assert float(finals[False]["current_north_mps"]) == float(finals[False]["current_east_mps"]) == 0.0
    found = float(finals[True]["current_north_mps"]), float(finals[True]["current_east_mps"])
    np.testing.assert_allclose(found, CROSS.north_east_mps, atol=0.06)
