"""The per-vessel Twin facade: bad fixes at the edge, statuses, and a fault it can see."""

import math

import numpy as np
import pytest

from services.twin.geodesy import NedOrigin
from services.twin.models import KinematicModel, plant_step
from services.twin.otter_params import OtterParams
from services.twin.twin import HELD_COURSE_VAR_RAD2, FixRejected, Twin, TwinConfig

ORIGIN = NedOrigin(63.43, 10.40)


def kinematic_fixes(duration_s, fault, fault_from_s, seed=1, rate_hz=5.0, inputs=None):
    """A kinematic plant driven by known inputs, sampled as noisy 5 Hz GNSS fixes
    (1 m, 0.05 m/s, 1 deg). Yields (t, lat, lon, sog, cog, u)."""
    rng = np.random.default_rng(seed)
    model, dt = KinematicModel(), 0.01
    inputs = inputs or (lambda t: (0.2 * math.sin(0.3 * t), 0.1 * math.sin(0.15 * t)))
    x = np.array([[0.0, 0.0, 1.0, 0.3]])
    every = round(1.0 / (rate_hz * dt))
    for k in range(round(duration_s / dt)):
        t = k * dt
        u = np.array([inputs(t)])
        theta = np.array([fault if t >= fault_from_s else (0.0, 0.0)])
        x = plant_step(model, x, u, theta, np.array([dt]))
        if k % every == 0:
            north, east, speed, course = x[0]
            lat, lon = ORIGIN.to_geodetic(north + rng.normal(0, 1.0), east + rng.normal(0, 1.0))
            sog = max(0.0, speed + rng.normal(0, 0.05))
            cog = math.degrees(course + rng.normal(0, math.radians(1.0))) % 360.0
            yield t + dt, float(lat), float(lon), sog, cog, tuple(u[0])


def test_known_inputs_let_the_kinematic_twin_find_the_fault():
    twin = Twin()
    for t, lat, lon, sog, cog, u in kinematic_fixes(180.0, (0.3, 0.2), 30.0):
        est = twin.feed(t, lat, lon, sog, cog, inputs=u)
    assert est.status == "ok"
    assert est.theta["theta_a"] == pytest.approx(0.3, abs=0.05)
    assert est.theta["theta_r"] == pytest.approx(0.2, abs=0.05)
    assert 0.0 < est.theta_std["theta_a"] < 0.1
    assert twin.origin.lat0_deg == pytest.approx(63.43, abs=1e-4)


def test_a_healthy_vessel_with_known_inputs_reads_no_fault():
    twin = Twin()
    for t, lat, lon, sog, cog, u in kinematic_fixes(120.0, (0.0, 0.0), 0.0, seed=5):
        est = twin.feed(t, lat, lon, sog, cog, inputs=u)
    assert abs(est.theta["theta_a"]) < 0.05 and abs(est.theta["theta_r"]) < 0.08


def test_statuses_through_start_warm_up_and_a_stop():
    twin = Twin(TwinConfig(warmup_s=1.0))
    statuses = [twin.feed(0.2 * k, 63.43 + 1e-5 * k, 10.40, 2.0, 0.0).status for k in range(1, 8)]
    # a steady straight leg gives the GNSS-only kinematic model nothing to see (DESIGN 3.3)
    assert statuses == ["warming_up"] * 5 + ["no_excitation"] * 2
    stopped = [twin.feed(2.0 + 0.2 * k, 63.4304, 10.40, 0.0, 123.0) for k in range(100)]  # 20 s: the
    # deceleration input has died away through its 2 s low-pass
    assert all(e.low_speed for e in stopped)
    assert stopped[-1].status == "no_excitation"
    assert not any(stopped[-1].excited.values())


def test_cog_across_north_does_not_jump_the_course_state():
    twin = Twin()
    course = []
    for k in range(1, 40):  # turning through north at ~2.5 deg/s
        cog = (350.0 + 0.5 * k) % 360.0
        course.append(twin.feed(0.2 * k, 63.43 + 1e-5 * k, 10.40, 2.0, cog).state["course_rad"])
    steps = np.abs(np.diff(np.unwrap(course)))
    assert steps.max() < math.radians(3.0)


def test_a_long_gap_restarts_the_state_but_keeps_the_fault_estimate():
    twin = Twin()
    for t, lat, lon, sog, cog, u in kinematic_fixes(120.0, (0.3, 0.2), 0.0):
        twin.feed(t, lat, lon, sog, cog, inputs=u)
    theta = twin.feed(t + 60.0, lat, lon, sog, cog, inputs=u)
    assert theta.status == "warming_up"
    assert theta.theta["theta_a"] == pytest.approx(0.3, abs=0.06)


@pytest.mark.parametrize(
    ("fix", "reason"),
    [
        ((10.0, math.nan, 10.4, 1.0, 0.0), "non_finite"),
        ((10.0, 63.4, math.inf, 1.0, 0.0), "non_finite"),
        ((10.0, 63.4, 10.4, "1.0", 0.0), "non_finite"),
        ((10.0, 91.0, 10.4, 1.0, 0.0), "lat_out_of_range"),
        ((10.0, 63.4, 180.5, 1.0, 0.0), "lon_out_of_range"),
        ((10.0, 63.4, 10.4, 31.0, 0.0), "sog_out_of_range"),
        ((10.0, 63.4, 10.4, -0.1, 0.0), "sog_out_of_range"),
        ((10.0, 63.4, 10.4, 1.0, 361.0), "cog_out_of_range"),
        ((5.0, 63.4, 10.4, 1.0, 0.0), "repeated_timestamp"),
        ((4.0, 63.4, 10.4, 1.0, 0.0), "out_of_order"),
    ],
)
def test_bad_fixes_are_rejected_with_a_counted_reason(fix, reason):
    twin = Twin()
    twin.feed(4.8, 63.4, 10.4, 1.0, 0.0)
    twin.feed(5.0, 63.4, 10.4, 1.0, 0.0)
    with pytest.raises(FixRejected) as raised:
        twin.feed(*fix)
    assert raised.value.reason == reason
    assert twin.rejections == {reason: 1}
    assert twin.feed(5.2, 63.4, 10.4, 1.0, 0.0).t_s == 5.2  # the twin carries on


def test_supplied_inputs_are_saturated_like_derived_ones():
    twin = Twin()
    twin.feed(1.0, 63.43, 10.40, 1.0, 0.0)
    est = twin.feed(1.2, 63.43, 10.40, 1.0, 0.0, inputs=(1e308, -1e308))
    assert est.inputs == {"a_mps2": 4.0, "r_radps": -1.5}
    assert all(math.isfinite(v) for v in est.state.values())


def test_bad_inputs_are_rejected():
    twin = Twin()
    with pytest.raises(FixRejected, match="bad_inputs"):
        twin.feed(1.0, 63.4, 10.4, 1.0, 0.0, inputs=(0.1,))
    with pytest.raises(FixRejected, match="bad_inputs"):
        twin.feed(1.0, 63.4, 10.4, 1.0, 0.0, inputs=(0.1, math.nan))
    assert twin.rejections["bad_inputs"] == 2


def test_a_step_that_blows_up_is_reported_as_reset_and_the_twin_recovers():
    twin = Twin()
    for k in range(1, 5):
        twin.feed(0.2 * k, 63.43, 10.40, 1.0, 0.0, inputs=(0.0, 0.0))
    twin.bank.P[:] = np.nan  # nothing a vessel can send gets here; the guard is the last line
    est = twin.feed(1.2, 63.43, 10.40, 1.0, 0.0, inputs=(0.0, 0.0))
    assert est.status == "reset" and twin.resets == 1
    assert all(math.isfinite(v) for v in est.state.values())
    later = [twin.feed(1.2 + 0.2 * k, 63.43, 10.40, 1.0, 0.0, inputs=(0.0, 0.0)) for k in range(1, 80)]
    assert later[-1].status == "no_excitation"  # judged again after warm-up (and nothing moves)


def test_a_fix_at_a_pole_is_refused_not_a_crash():
    twin = Twin()
    with pytest.raises(FixRejected, match="lat_out_of_range"):
        twin.feed(1.0, 90.0, 10.0, 1.0, 0.0)


def test_one_bogus_future_fix_does_not_lock_the_vessel_out():
    twin = Twin()
    twin.feed(100.0, 63.43, 10.40, 1.0, 0.0)
    twin.feed(4e9, 63.43, 10.40, 1.0, 0.0)  # a receiver glitch, year 2096
    refused = 0
    for k in range(1, 40):
        try:
            twin.feed(100.0 + 0.2 * k, 63.43 + 1e-6 * k, 10.40, 1.0, 0.0)
        except FixRejected:
            refused += 1
    assert refused == 24 and twin.clock_restarts == 1 and "clock_restart" not in twin.rejections
    assert twin.rejections["out_of_order"] == 24


def test_a_command_dated_far_ahead_is_refused():
    twin = Twin(TwinConfig(model="otter"))
    twin.feed(10.0, 63.43, 10.40, 1.5, 0.0, commands=(690.0, 690.0))
    with pytest.raises(FixRejected, match="command_time_ahead"):
        twin.command(10.0 + 3600.0, 900.0, 900.0)
    twin.command(10.1, 0.0, 0.0)
    est = twin.feed(10.2, 63.43, 10.40, 1.5, 0.0)
    assert est.inputs["thrust_port_n"] < 50.0  # the shafts slow on the real command


def test_the_thrust_over_an_immense_gap_is_the_settled_thrust_not_an_overflow():
    # found by the fuzz tests: a command at t = 0 and a fix dated the largest float integrated
    # n^2 over 1.8e308 s into inf; the shafts have long settled, so the mean is their thrust
    twin = Twin(TwinConfig(model="otter"))
    twin.command(0.0, 700.0, 700.0)
    twin.feed(1.0, 63.43, 10.40, 1.5, 0.0)
    settled = twin.feed(2.0, 63.43, 10.40, 1.5, 0.0).inputs["thrust_port_n"]
    twin.command(0.0, 700.0, 700.0)  # dated before the shafts' clock: moves nothing
    est = twin.feed(np.finfo(float).max, 63.43, 10.40, 1.5, 0.0)
    assert math.isfinite(est.inputs["thrust_port_n"]) and est.inputs["thrust_port_n"] == pytest.approx(
        settled, rel=1e-6
    )


def spin_on_the_spot(twin, seconds=60.0, seed=2):
    """A vessel turning on the spot: propellers opposed, speed near 0, COG meaningless noise."""
    rng = np.random.default_rng(seed)
    lat, lon = ORIGIN.lat0_deg, ORIGIN.lon0_deg
    for k in range(1, round(5 * seconds)):
        est = twin.feed(0.2 * k, lat, lon, abs(rng.normal(0.0, 0.05)), rng.uniform(0.0, 360.0), commands=(300, -300))
    return est


@pytest.mark.parametrize("held_course_var", [None, 0.0])
def test_a_vessel_turning_on_the_spot_does_not_push_theta(monkeypatch, held_course_var):
    # Below the COG floor the course is held: fed as a measurement it says "not turning" while
    # the opposed propellers say "turning", and the difference of the losses takes the blame.
    # The held course adds HELD_COURSE_VAR_RAD2 to its row instead; with 0 (the old way) both
    # losses go past 0.8.
    if held_course_var is not None:
        monkeypatch.setattr("services.twin.twin.HELD_COURSE_VAR_RAD2", held_course_var)
    est = spin_on_the_spot(Twin(TwinConfig(model="otter")))
    assert est.low_speed
    pushed = max(abs(v) for v in est.theta.values())  # what is left: the surge row's own word
    if held_course_var is None:
        assert pushed < 0.15
    else:
        assert pushed > 0.5


def test_beyond_the_speeds_its_hull_was_learned_at_the_twin_says_so():
    hull = OtterParams(u_min_mps=1.3, u_max_mps=1.7)
    speeds = {}
    for sog, rpm in ((1.5, 730.0), (0.8, 520.0)):
        twin = Twin(TwinConfig(model="otter", hull=hull, warmup_s=1.0))
        for k in range(1, 60):
            north = 0.2 * k * sog
            lat, lon = ORIGIN.to_geodetic(north, 0.0)
            est = twin.feed(0.2 * k, float(lat), float(lon), sog, 0.0, commands=(rpm, rpm))
        speeds[sog] = est.status
    assert speeds == {1.5: "ok", 0.8: "hull_out_of_range"}


def test_the_course_weighs_less_as_the_speed_falls_and_nothing_once_held():
    # a receiver's COG is the direction of the velocity whose length is its SOG: its error is
    # about the SOG error over the speed, so a slow vessel's COG is worth less (and a held one nothing)
    group = Twin(TwinConfig(model="otter")).group
    sog = np.array([3.0, 1.5, 0.8, 0.3, 0.1])
    extra = group._course_extra_var(sog, sog < 0.2)
    assert extra[0] == 0.0  # R's 1 deg is more than 0.05 m/s over 3 m/s
    assert extra[2] == pytest.approx(0.05**2 / 0.8**2 - math.radians(1.0) ** 2)
    assert np.all(np.diff(extra[:4]) > 0.0) and extra[4] == HELD_COURSE_VAR_RAD2
