import math

import numpy as np
import pytest

from services.twin.angles import unwrap_next_rad, wrap_pi, wrap_pi_one
from services.twin.inputs import (
    GnssInputEstimator,
    InputConfig,
    backward_difference_2,
    lowpass_step,
    saturate,
)

# With tau this small exp(-dt/tau) underflows to 0, so the low-pass passes the raw value through.
PASS_THROUGH = InputConfig(tau_a_s=1e-6, tau_r_s=1e-6)


def alternating_times(n_fixes, t0_s=0.0, dts=(0.15, 0.25)):
    steps = [dts[i % len(dts)] for i in range(n_fixes - 1)]
    return t0_s + np.concatenate([[0.0], np.cumsum(steps)])


def cog_of(course_rad):
    """COG as a receiver reports it: in [0, 2 pi)."""
    return float(np.mod(course_rad, 2.0 * np.pi))


def feed(estimator, times, speeds, cogs):
    return [estimator.update(float(t), float(u), float(c)) for t, u, c in zip(times, speeds, cogs)]


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (np.pi, np.pi),
        (-np.pi, np.pi),
        (3.0 * np.pi, np.pi),
        (-3.0 * np.pi, np.pi),
        (0.0, 0.0),
        (1.0, 1.0),
        (-1.0, -1.0),
    ],
)
def test_wrap_pi_special_values(angle, expected):
    assert wrap_pi(angle) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("angle", [2.0 * np.pi, -2.0 * np.pi, 4.0 * np.pi])
def test_wrap_pi_of_full_turns_is_zero(angle):
    assert wrap_pi(angle) == pytest.approx(0.0, abs=1e-12)


def test_wrap_pi_dense_sweep_lands_in_half_open_interval():
    angles = np.linspace(-20.0, 20.0, 200_001)

    wrapped = wrap_pi(angles)

    assert np.all(wrapped > -np.pi)
    assert np.all(wrapped <= np.pi)


def test_wrap_pi_dense_sweep_keeps_angle_modulo_two_pi():
    angles = np.linspace(-20.0, 20.0, 200_001)

    turns = (angles - wrap_pi(angles)) / (2.0 * np.pi)

    np.testing.assert_allclose(turns, np.round(turns), rtol=0.0, atol=1e-12)


def test_wrap_pi_of_one_float_is_wrap_pi():
    angles = np.concatenate([np.linspace(-20.0, 20.0, 4001), [np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0]])
    assert [wrap_pi_one(float(a)) for a in angles] == wrap_pi(angles).tolist()


def test_wrap_pi_is_identity_inside_the_interval():
    angles = np.linspace(-np.pi + 1e-9, np.pi, 1001)

    np.testing.assert_allclose(wrap_pi(angles), angles, rtol=0.0, atol=1e-12)


def test_wrap_pi_one_ulp_above_pi_stays_in_half_open_interval():
    angle = np.nextafter(np.pi, 4.0)

    assert -np.pi < wrap_pi(angle) <= np.pi


def test_unwrap_next_from_359_to_1_deg_gives_361_deg():
    assert unwrap_next_rad(np.radians(359.0), np.radians(1.0)) == pytest.approx(np.radians(361.0), abs=1e-12)


def test_unwrap_next_from_1_to_359_deg_gives_minus_1_deg():
    assert unwrap_next_rad(np.radians(1.0), np.radians(359.0)) == pytest.approx(np.radians(-1.0), abs=1e-12)


def test_unwrap_next_keeps_many_turns_of_history():
    previous = np.radians(3 * 360.0 + 359.0)

    assert unwrap_next_rad(previous, np.radians(2.0)) == pytest.approx(np.radians(4 * 360.0 + 2.0), abs=1e-12)


QUADRATICS = [(0.0, 0.0, 0.0), (2.0, 0.3, 0.0), (-1.5, 0.7, 0.25), (5.0, -2.0, 1.3), (100.0, 3.0, -0.8)]
SPACINGS = [(0.2, 0.2), (0.15, 0.25), (0.25, 0.15), (0.01, 1.0), (1.0, 0.01), (0.001, 0.3), (2.0, 0.05)]


@pytest.mark.parametrize(("d1", "d2"), SPACINGS)
@pytest.mark.parametrize(("c0", "c1", "c2"), QUADRATICS)
def test_backward_difference_2_is_exact_for_quadratics_at_non_uniform_spacing(c0, c1, c2, d1, d2):
    t_m = 3.7
    t_m1 = t_m - d1
    t_m2 = t_m1 - d2

    def v(t):
        return c0 + c1 * t + c2 * t * t

    derivative = backward_difference_2(v(t_m), v(t_m1), v(t_m2), d1, d2)

    assert derivative == pytest.approx(c1 + 2.0 * c2 * t_m, abs=1e-9)


@pytest.mark.parametrize("d", [0.01, 0.2, 1.0, 7.5])
def test_backward_difference_2_reduces_to_uniform_formula_for_equal_spacing(d):
    v_m, v_m1, v_m2 = 1.3, -0.4, 2.9

    derivative = backward_difference_2(v_m, v_m1, v_m2, d, d)

    assert derivative == pytest.approx((3.0 * v_m - 4.0 * v_m1 + v_m2) / (2.0 * d), rel=1e-12)


def test_backward_difference_2_broadcasts_over_sample_arrays():
    t = np.array([0.0, 0.25, 0.4])
    c1 = np.array([0.5, -1.0, 2.0, 0.0])
    c2 = np.array([0.1, 0.3, -0.2, 1.0])
    v = c1[:, np.newaxis] * t + c2[:, np.newaxis] * t**2

    derivative = backward_difference_2(v[:, 2], v[:, 1], v[:, 0], 0.15, 0.25)

    assert derivative.shape == (4,)
    np.testing.assert_allclose(derivative, c1 + 2.0 * c2 * 0.4, rtol=0.0, atol=1e-9)


def test_backward_difference_2_broadcasts_over_spacing_arrays():
    d1 = np.array([0.1, 0.01, 1.0])
    d2 = np.array([0.3, 1.0, 0.01])
    t_m = 2.0

    def v(t):
        return 1.0 - 0.5 * t + 0.75 * t * t

    derivative = backward_difference_2(v(t_m), v(t_m - d1), v(t_m - d1 - d2), d1, d2)

    assert derivative.shape == (3,)
    np.testing.assert_allclose(derivative, -0.5 + 1.5 * t_m, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize(("value", "expected"), [(5.0, 4.0), (-5.0, -4.0), (3.9, 3.9), (-4.0, -4.0), (0.0, 0.0)])
def test_saturate_clips_to_symmetric_limit(value, expected):
    assert saturate(value, 4.0) == expected


def test_saturate_broadcasts_over_arrays():
    clipped = saturate(np.array([-10.0, -1.0, 0.5, 2.0]), 1.5)

    np.testing.assert_array_equal(clipped, [-1.5, -1.0, 0.5, 1.5])


@pytest.mark.parametrize(
    "dts", [[1.0], [0.25, 0.25, 0.25, 0.25], [0.1, 0.2, 0.7], [0.05, 0.9, 0.05], [0.15, 0.25] * 2 + [0.2]]
)
def test_lowpass_step_response_is_exact_whatever_the_split(dts):
    tau = 0.5
    y = 0.0

    for dt in dts:
        y = lowpass_step(y, 1.0, dt, tau)

    assert y == pytest.approx(1.0 - math.exp(-sum(dts) / tau), abs=1e-12)


def test_lowpass_step_stays_at_held_value():
    assert lowpass_step(2.5, 2.5, 0.3, 0.5) == 2.5


def test_lowpass_step_decays_towards_new_value_without_overshoot():
    y = lowpass_step(0.0, -3.0, 0.2, 0.5)

    assert -3.0 < y < 0.0


def test_lowpass_step_broadcasts_over_arrays():
    y = lowpass_step(np.zeros(3), np.array([1.0, 2.0, -1.0]), np.array([0.5, 1.0, 2.0]), 0.5)

    np.testing.assert_allclose(y, [1.0, 2.0, -1.0] * (1.0 - np.exp(-np.array([1.0, 2.0, 4.0]))), rtol=1e-12)


def test_input_config_defaults_are_valid():
    cfg = InputConfig()

    assert (cfg.a_max_mps2, cfg.r_max_radps, cfg.min_speed_mps, cfg.max_gap_s) == (4.0, 1.5, 0.2, 5.0)


@pytest.mark.parametrize("bad", [0.0, -0.5, math.nan, math.inf])
@pytest.mark.parametrize("field", ["tau_a_s", "tau_r_s", "a_max_mps2", "r_max_radps", "max_gap_s"])
def test_input_config_rejects_non_positive_or_non_finite(field, bad):
    with pytest.raises(ValueError):
        InputConfig(**{field: bad})


def test_first_fix_gives_zero_inputs_and_restarts():
    out = GnssInputEstimator().update(0.0, 2.0, 0.3)

    assert (out.a_mps2, out.r_radps) == (0.0, 0.0)
    assert out.n_history == 1
    assert out.restarted is True
    assert out.low_speed is False
    assert out.course_rad == pytest.approx(0.3)


def test_first_fix_course_is_wrapped_into_half_open_interval():
    out = GnssInputEstimator().update(0.0, 2.0, np.radians(350.0))

    assert out.course_rad == pytest.approx(np.radians(-10.0), abs=1e-12)


def test_second_fix_uses_first_order_difference():
    est = GnssInputEstimator(PASS_THROUGH)
    est.update(0.0, 2.0, 0.30)

    out = est.update(0.2, 2.5, 0.34)

    assert out.a_mps2 == pytest.approx(2.5, abs=1e-9)
    assert out.r_radps == pytest.approx(0.2, abs=1e-9)
    assert out.n_history == 2
    assert out.restarted is False


def test_third_fix_uses_second_order_difference():
    # Quadratic speed and course: the second-order difference is exact, a first-order one is not.
    est = GnssInputEstimator(PASS_THROUGH)
    times = [0.0, 0.15, 0.4]
    speeds = [1.0 + 0.5 * t + 0.8 * t * t for t in times]
    courses = [0.2 + 0.1 * t - 0.3 * t * t for t in times]

    out = feed(est, times, speeds, courses)[-1]

    assert out.a_mps2 == pytest.approx(0.5 + 1.6 * 0.4, abs=1e-9)
    assert out.r_radps == pytest.approx(0.1 - 0.6 * 0.4, abs=1e-9)
    assert out.n_history == 3
    assert out.a_mps2 != pytest.approx((speeds[2] - speeds[1]) / 0.25, abs=1e-3)


def test_history_is_capped_at_three_fixes():
    est = GnssInputEstimator(PASS_THROUGH)
    times = alternating_times(6)

    outs = feed(est, times, 2.0 + 0.3 * times, 0.5 + 0.0 * times)

    assert [o.n_history for o in outs] == [1, 2, 3, 3, 3, 3]


def test_constant_acceleration_non_uniform_fixes_is_recovered_exactly_with_small_tau():
    est = GnssInputEstimator(PASS_THROUGH)
    times = alternating_times(20)

    outs = feed(est, times, 2.0 + 0.3 * times, np.full(times.shape, 0.5))

    np.testing.assert_allclose([o.a_mps2 for o in outs[1:]], 0.3, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose([o.r_radps for o in outs[1:]], 0.0, rtol=0.0, atol=1e-9)


def test_constant_turn_rate_non_uniform_fixes_is_recovered_exactly_with_small_tau():
    est = GnssInputEstimator(PASS_THROUGH)
    times = alternating_times(20)

    outs = feed(est, times, np.full(times.shape, 3.0), [cog_of(0.4 - 0.08 * t) for t in times])

    np.testing.assert_allclose([o.r_radps for o in outs[1:]], -0.08, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose([o.a_mps2 for o in outs[1:]], 0.0, rtol=0.0, atol=1e-9)


def test_constant_acceleration_and_turn_follow_exact_first_order_response_with_default_tau():
    # The raw derivatives are exact from the second fix on, so the filtered output is the
    # zero-order-hold step response a (1 - exp(-(t - t1 + dt1) / tau)) = a (1 - exp(-(t - t0) / tau)).
    est = GnssInputEstimator()
    times = alternating_times(30)

    outs = feed(est, times, 2.0 + 0.3 * times, [cog_of(1.0 + 0.1 * t) for t in times])

    response = 1.0 - np.exp(-(times - times[0]) / InputConfig().tau_a_s)
    np.testing.assert_allclose([o.a_mps2 for o in outs], 0.3 * response, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose([o.r_radps for o in outs], 0.1 * response, rtol=0.0, atol=1e-9)


def test_constant_acceleration_and_turn_converge_with_default_tau():
    est = GnssInputEstimator()
    times = alternating_times(300)  # 60 s: 30 time constants

    out = feed(est, times, 2.0 + 0.3 * times, [cog_of(1.0 + 0.1 * t) for t in times])[-1]

    assert out.a_mps2 == pytest.approx(0.3, abs=1e-6)
    assert out.r_radps == pytest.approx(0.1, abs=1e-6)


def test_cog_wrapping_through_north_gives_steady_positive_turn_rate():
    est = GnssInputEstimator()
    times = alternating_times(300)
    course = np.radians(355.0) + 0.1 * times  # passes 359 -> 1 deg after about 0.9 s

    outs = feed(est, times, np.full(times.shape, 3.0), [cog_of(c) for c in course])

    rates = np.array([o.r_radps for o in outs])
    assert np.all(rates >= 0.0)
    assert np.all(rates <= 0.1 + 1e-9)
    assert np.all(np.diff(rates) >= -1e-12)
    assert rates[-1] == pytest.approx(0.1, abs=1e-6)


def test_cog_wrapping_through_north_gives_continuous_unwrapped_course():
    est = GnssInputEstimator(PASS_THROUGH)
    times = alternating_times(40)
    course = np.radians(355.0) + 0.1 * times

    outs = feed(est, times, np.full(times.shape, 3.0), [cog_of(c) for c in course])

    used = np.array([o.course_rad for o in outs])
    np.testing.assert_allclose(np.diff(used), 0.1 * np.diff(times), rtol=0.0, atol=1e-9)
    np.testing.assert_allclose([o.r_radps for o in outs[1:]], 0.1, rtol=0.0, atol=1e-9)


def test_cog_wrapping_through_north_turning_to_port():
    est = GnssInputEstimator(PASS_THROUGH)
    times = alternating_times(40)
    course = np.radians(5.0) - 0.1 * times

    outs = feed(est, times, np.full(times.shape, 3.0), [cog_of(c) for c in course])

    np.testing.assert_allclose([o.r_radps for o in outs[1:]], -0.1, rtol=0.0, atol=1e-9)
    assert outs[-1].course_rad < 0.0


def test_cog_reported_in_minus_180_to_180_wrapping_through_south():
    est = GnssInputEstimator(PASS_THROUGH)
    times = alternating_times(40)
    course = np.radians(175.0) + 0.1 * times

    outs = feed(est, times, np.full(times.shape, 3.0), [float(wrap_pi(c)) for c in course])

    used = np.array([o.course_rad for o in outs])
    np.testing.assert_allclose(np.diff(used), 0.1 * np.diff(times), rtol=0.0, atol=1e-9)
    np.testing.assert_allclose([o.r_radps for o in outs[1:]], 0.1, rtol=0.0, atol=1e-9)


def test_acceleration_above_limit_is_clipped_to_exactly_the_limit():
    est = GnssInputEstimator(PASS_THROUGH)
    est.update(0.0, 1.0, 0.5)

    out = est.update(0.2, 3.0, 0.5)  # raw 10 m/s^2

    assert out.a_mps2 == 4.0


def test_deceleration_above_limit_is_clipped_to_exactly_minus_the_limit():
    est = GnssInputEstimator(PASS_THROUGH)
    est.update(0.0, 5.0, 0.5)

    out = est.update(0.2, 3.0, 0.5)

    assert out.a_mps2 == -4.0


def test_turn_rate_above_limit_is_clipped_to_exactly_the_limit():
    est = GnssInputEstimator(PASS_THROUGH)
    est.update(0.0, 3.0, 0.5)

    out = est.update(0.2, 3.0, 1.0)  # raw 2.5 rad/s

    assert out.r_radps == 1.5


def test_saturation_applies_to_second_order_difference_too():
    est = GnssInputEstimator(PASS_THROUGH)
    est.update(0.0, 1.0, 0.0)
    est.update(0.2, 1.0, 0.0)

    out = est.update(0.4, 3.0, -0.6)

    assert out.a_mps2 == 4.0
    assert out.r_radps == -1.5


def test_custom_limits_are_used_for_saturation():
    est = GnssInputEstimator(InputConfig(tau_a_s=1e-6, tau_r_s=1e-6, a_max_mps2=0.5, r_max_radps=0.05))
    est.update(0.0, 1.0, 0.0)

    out = est.update(0.2, 2.0, 0.1)

    assert (out.a_mps2, out.r_radps) == (0.5, 0.05)


@pytest.mark.parametrize("cog", [0.0, 2.0, 4.0, 6.2])
def test_low_speed_holds_previous_course_whatever_cog_says(cog):
    est = GnssInputEstimator()
    est.update(0.0, 2.0, 1.0)
    before = est.update(0.2, 2.0, 1.02)

    out = est.update(0.4, 0.1, cog)

    assert out.course_rad == before.course_rad
    assert out.low_speed is True


def test_low_speed_keeps_holding_course_over_several_fixes():
    est = GnssInputEstimator()
    held = est.update(0.0, 2.0, 1.0).course_rad

    outs = [est.update(0.2 * k, 0.05, cog) for k, cog in enumerate([3.0, -2.0, 5.5, 0.1], start=1)]

    assert [o.course_rad for o in outs] == [held] * 4
    assert all(o.low_speed for o in outs)


def test_speed_at_min_speed_is_not_low_speed():
    est = GnssInputEstimator()
    est.update(0.0, 2.0, 1.0)

    out = est.update(0.2, 0.2, 1.1)

    assert out.low_speed is False
    assert out.course_rad == pytest.approx(1.1)


@pytest.mark.parametrize("bad_t", [1.0, 0.5, -3.0])
def test_non_increasing_timestamp_raises(bad_t):
    est = GnssInputEstimator()
    est.update(0.0, 2.0, 0.3)
    est.update(1.0, 2.2, 0.4)

    with pytest.raises(ValueError):
        est.update(bad_t, 2.4, 0.5)


@pytest.mark.parametrize("bad_t", [0.4, 0.3])
def test_rejected_timestamp_leaves_history_unchanged(bad_t):
    reference = GnssInputEstimator()
    est = GnssInputEstimator()
    good = [(0.0, 2.0, 0.3), (0.15, 2.1, 0.32), (0.4, 2.3, 0.35)]
    feed(reference, *zip(*good))
    feed(est, *zip(*good))

    with pytest.raises(ValueError):
        est.update(bad_t, 9.0, 2.0)

    assert est.update(0.55, 2.4, 0.37) == reference.update(0.55, 2.4, 0.37)


@pytest.mark.parametrize(
    "fix",
    [
        (math.nan, 2.0, 0.3),
        (math.inf, 2.0, 0.3),
        (0.2, math.nan, 0.3),
        (0.2, -math.inf, 0.3),
        (0.2, 2.0, math.nan),
        (0.2, 2.0, math.inf),
    ],
)
def test_non_finite_fix_raises_and_leaves_history_unchanged(fix):
    reference = GnssInputEstimator()
    est = GnssInputEstimator()
    reference.update(0.0, 2.0, 0.3)
    est.update(0.0, 2.0, 0.3)

    with pytest.raises(ValueError):
        est.update(*fix)

    assert est.update(0.25, 2.1, 0.35) == reference.update(0.25, 2.1, 0.35)


def test_non_finite_first_fix_raises():
    est = GnssInputEstimator()

    with pytest.raises(ValueError):
        est.update(0.0, math.nan, 0.3)

    assert est.update(0.0, 2.0, 0.3).restarted is True


def test_gap_longer_than_max_gap_restarts():
    est = GnssInputEstimator(PASS_THROUGH)
    feed(est, [0.0, 0.2, 0.4], [1.0, 1.2, 1.4], [0.1, 0.2, 0.3])

    out = est.update(0.4 + 5.01, 2.0, np.radians(350.0))

    assert out.restarted is True
    assert out.n_history == 1
    assert (out.a_mps2, out.r_radps) == (0.0, 0.0)
    assert out.course_rad == pytest.approx(np.radians(-10.0), abs=1e-12)


def test_after_gap_restart_differences_do_not_span_the_gap():
    est = GnssInputEstimator(PASS_THROUGH)
    feed(est, [0.0, 0.2, 0.4], [1.0, 1.2, 1.4], [0.1, 0.2, 0.3])
    est.update(10.0, 2.0, 1.0)

    out = est.update(10.2, 2.1, 1.01)

    assert out.n_history == 2
    assert out.a_mps2 == pytest.approx(0.5, abs=1e-9)
    assert out.r_radps == pytest.approx(0.05, abs=1e-9)


def test_gap_just_under_max_gap_does_not_restart():
    est = GnssInputEstimator(PASS_THROUGH)
    feed(est, [0.0, 0.2, 0.4], [1.0, 1.2, 1.4], [0.1, 0.2, 0.3])

    out = est.update(0.4 + 4.99, 1.4, 0.3)

    assert out.restarted is False
    assert out.n_history == 3


def test_gap_equal_to_max_gap_does_not_restart():
    est = GnssInputEstimator()
    est.update(1.0, 2.0, 0.3)

    out = est.update(6.0, 2.0, 0.3)

    assert out.restarted is False
    assert out.n_history == 2


def test_custom_max_gap_is_used():
    est = GnssInputEstimator(InputConfig(max_gap_s=0.5))
    est.update(0.0, 2.0, 0.3)

    out = est.update(0.6, 2.0, 0.3)

    assert out.restarted is True


def test_moving_off_from_low_speed_invents_no_turn():
    est = GnssInputEstimator(InputConfig(tau_a_s=1e-6, tau_r_s=1e-6))
    est.update(0.0, 0.05, 5.0)  # drifting: COG meaningless
    est.update(0.2, 0.05, 2.0)
    rates = [est.update(0.2 * k, 1.0, 1.0).r_radps for k in range(2, 6)]  # away straight at 1 rad
    assert rates == pytest.approx([0.0] * 4, abs=1e-12)


def test_min_speed_must_be_finite_and_not_negative():
    for bad in (-0.1, math.nan):
        with pytest.raises(ValueError):
            InputConfig(min_speed_mps=bad)
