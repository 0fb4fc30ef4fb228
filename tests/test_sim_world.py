"""The simulator's realism (docs/simulator.md): sea and wind, the receiver's errors, manoeuvres,
fouling of both propellers, the plant's own hull, and the batched fleet. Statistics are checked
against the presets' magnitudes with tolerances of four standard errors of the estimate for the
sample at hand."""

import dataclasses
import math

import numpy as np
import pytest

from services.sim.otter_plant import Current, OtterPlantParams, derivatives
from services.sim.receiver import RECEIVERS, GnssModel, multipath_offsets, outages, receive
from services.sim.scenarios import SCENARIOS, lawnmower_path, losses_at, parse_fault, straight_path
from services.sim.sea import SEA_STATES, WAVE_DAMPING, Sea, SeaState
from services.sim.simulator import LOG_COLUMNS, SimConfig, simulate, simulate_fleet
from services.twin.thrust import thrust_n

SEA_DT_S, SEA_HOURS, SEA_VESSELS = 0.1, 1.0, 8
QUIET = GnssModel(position_sigma_m=0.0, sog_sigma_mps=0.0, cog_sigma_deg=0.0)  # the truth, sampled


def autocorrelation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def ar1_autocorrelation_se(phi: float, lag: int, n: int) -> float:
    """Bartlett's standard error of the lag-h autocorrelation of an AR(1) series of n samples."""
    var = ((1 + phi**2) * (1 - phi ** (2 * lag)) / (1 - phi**2) - 2 * lag * phi ** (2 * lag)) / n
    return math.sqrt(var)


def std_tolerance(integral_rho2_s: float, span_s: float) -> float:
    """Four standard errors of a sample standard deviation (relative), from the integral of the
    squared autocorrelation over all lags: var(s^2) / sigma^4 = 2 int rho^2 / T."""
    return 4.0 * 0.5 * math.sqrt(2.0 * integral_rho2_s / span_s)


@pytest.fixture(scope="module")
def sea_forces():
    """Body forces of eight vessels heading north, in a moderate sea, for an hour."""
    sea = Sea([SEA_STATES["moderate"]] * SEA_VESSELS, [np.random.default_rng(s) for s in range(SEA_VESSELS)], SEA_DT_S)
    steps = round(SEA_HOURS * 3600 / SEA_DT_S)
    return np.array([sea.forces(np.zeros(SEA_VESSELS)) for _ in range(steps)])  # (steps, 3, V)


def test_wave_forces_have_the_stated_deviations_and_period(sea_forces):
    state = SEA_STATES["moderate"]
    w0 = 2 * math.pi / state.wave_period_s
    tolerance = std_tolerance(1.0 / (2 * WAVE_DAMPING * w0), SEA_HOURS * 3600 * SEA_VESSELS)
    # the gusts add their part along each axis to the waves' variance (heading north)
    towards = math.radians(state.wind_towards_deg)
    for axis, wave_std, gust_part in (
        (0, state.wave_surge_std_n, math.cos(towards)),
        (1, state.wave_sway_std_n, math.sin(towards)),
    ):
        gust_var = (state.gust_std_n * gust_part) ** 2
        # the variance's tolerance: twice the deviation's, and the gusts' own (tau 20 s) on their share
        rel = 2 * tolerance + gust_var / wave_std**2 * 2 * std_tolerance(
            state.gust_tau_s, SEA_HOURS * 3600 * SEA_VESSELS
        )
        assert np.var(sea_forces[:, axis]) - gust_var == pytest.approx(wave_std**2, rel=rel)
    assert np.std(sea_forces[:, 2]) == pytest.approx(state.wave_yaw_std_nm, rel=tolerance)
    # the spectral peak, from 10-minute segments (resolution 1/600 Hz, 0.5 % of the period)
    segments = sea_forces[:, 2].T.reshape(SEA_VESSELS, -1, round(600 / SEA_DT_S))
    power = (np.abs(np.fft.rfft(segments, axis=-1)) ** 2).mean(axis=(0, 1))
    peak_hz = np.fft.rfftfreq(segments.shape[-1], SEA_DT_S)[np.argmax(power)]
    resonance_s = state.wave_period_s / math.sqrt(1 - 2 * WAVE_DAMPING**2)
    assert 1 / peak_hz == pytest.approx(resonance_s, rel=0.03)


def test_wind_blows_one_way_over_ground_whatever_the_heading():
    state = SeaState("wind only", wind_mean_n=10.0, wind_towards_deg=120.0, gust_std_n=3.0, gust_tau_s=20.0)
    for heading_deg in (0.0, 90.0, 200.0):
        psi = math.radians(heading_deg)
        sea = Sea([state] * SEA_VESSELS, [np.random.default_rng(s) for s in range(SEA_VESSELS)], SEA_DT_S)
        forces = np.array([sea.forces(np.full(SEA_VESSELS, psi))[:2] for _ in range(round(3600 / SEA_DT_S))])
        north = forces[:, 0] * math.cos(psi) - forces[:, 1] * math.sin(psi)
        east = forces[:, 0] * math.sin(psi) + forces[:, 1] * math.cos(psi)
        along = north * math.cos(math.radians(120.0)) + east * math.sin(math.radians(120.0))
        across = -north * math.sin(math.radians(120.0)) + east * math.cos(math.radians(120.0))
        assert np.abs(across).max() < 1e-9
        # the mean's standard error: sigma sqrt(2 tau / T) of a Gauss-Markov process
        assert along.mean() == pytest.approx(10.0, abs=4 * 3.0 * math.sqrt(2 * 20.0 / (3600 * SEA_VESSELS)))
        assert np.std(along) == pytest.approx(3.0, rel=std_tolerance(20.0, 3600 * SEA_VESSELS))
        lag = round(20.0 / SEA_DT_S)
        rho = np.mean([autocorrelation(along.T[v], lag) for v in range(SEA_VESSELS)])
        n = along.shape[0]
        se = ar1_autocorrelation_se(math.exp(-SEA_DT_S / 20.0), lag, n) / math.sqrt(SEA_VESSELS)
        assert rho == pytest.approx(math.exp(-1), abs=4 * se + 0.5 * lag / n)  # + the estimator's bias


def test_the_sea_and_the_plants_own_drag_enter_the_derivatives():
    plant = OtterPlantParams(d_uu_ns2pm2=20.0)
    h = plant.hull
    state = (0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 70.0, 70.0)
    calm = derivatives(state, (70.0, 70.0), (0.0, 0.0), plant, Current())
    pushed = derivatives(state, (70.0, 70.0), (0.0, 0.0), plant, Current(), (10.0, -20.0, 3.0))
    thrust = 2 * thrust_n(70.0, h.k_fwd, h.k_rev)
    assert calm[3] == pytest.approx((thrust - h.d_u_nspm * 1.5 - 20.0 * 1.5**2) / h.m11_kg, rel=1e-12)
    assert (pushed - calm)[3:6] == pytest.approx([10.0 / h.m11_kg, -20.0 / plant.m22_kg, 3.0 / h.m33_kgm2], rel=1e-12)
    assert derivatives(state, (70.0, 70.0), (0.0, 0.0), OtterPlantParams(), Current())[3] > calm[3]


def quiet(model: GnssModel, **errors) -> GnssModel:
    """The model with no white noise: only the errors given."""
    return dataclasses.replace(model, position_sigma_m=0.0, sog_sigma_mps=0.0, cog_sigma_deg=0.0, **errors)


def test_position_wander_has_its_sigma_and_correlation_time():
    hours, tau_s = 20, 60.0
    t = np.arange(hours * 3600.0)
    zero = np.zeros_like(t)
    got = receive(
        quiet(GnssModel(rate_hz=1.0), wander_sigma_m=1.0, wander_tau_s=tau_s),
        t,
        zero,
        zero,
        zero,
        zero,
        np.random.default_rng(3),
    )
    for error in (got.north_m, got.east_m):
        assert np.std(error) == pytest.approx(1.0, rel=std_tolerance(tau_s, t.size))
        lag = round(tau_s)
        se = ar1_autocorrelation_se(math.exp(-1 / tau_s), lag, t.size)
        assert autocorrelation(error, lag) == pytest.approx(math.exp(-1), abs=4 * se)
    assert np.corrcoef(got.north_m, got.east_m)[0, 1] == pytest.approx(0.0, abs=4 * math.sqrt(2 * tau_s / t.size))


def test_multipath_jumps_come_at_their_rate_with_their_size_and_duration():
    model = GnssModel(rate_hz=1.0, multipath_per_hour=5.0, multipath_jump_m=3.0, multipath_duration_s=(5.0, 30.0))
    hours = 200
    t = np.arange(hours * 3600.0)
    offsets = multipath_offsets(t, model, np.random.default_rng(4))
    size = np.hypot(*offsets)
    changes = np.flatnonzero(np.any(np.diff(offsets, axis=1) != 0.0, axis=0))
    expected = model.multipath_per_hour * hours
    assert len(changes) / 2 == pytest.approx(expected, abs=4 * math.sqrt(expected) + 1)
    # isolated events, from nothing to a jump of 1.5-4.5 m, back to nothing 5-30 s later (the
    # longer ones overlap more often: a bias of ~0.2 s)
    on = np.flatnonzero((size[:-1] == 0.0) & (size[1:] > 0.0)) + 1
    off = np.flatnonzero((size[:-1] > 0.0) & (size[1:] == 0.0)) + 1
    assert np.all((size[on] >= 1.5 - 1e-9) & (size[on] <= 4.5 + 1e-9))
    on = on[on < off[-1]]  # not one still on at the end
    single = [(a, b) for a, b in zip(on, off[np.searchsorted(off, on)]) if np.all(np.diff(size[a:b]) == 0.0)]
    durations = np.array([b - a for a, b in single])
    assert len(single) > 0.7 * expected and durations.min() >= 5 and durations.max() <= 31
    assert durations.mean() == pytest.approx(17.5, abs=4 * 25 / math.sqrt(12 * len(single)) + 0.5)


def test_outages_are_bursts_of_their_rate_and_length():
    model = GnssModel(rate_hz=5.0, outages_per_hour=10.0, outage_duration_s=(2.0, 5.0))
    hours = 200
    t = np.arange(hours * 3600.0 * 5) / 5.0
    lost = outages(t, model, np.random.default_rng(5))
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    lengths_s = (ends - starts) / 5.0
    expected = model.outages_per_hour * hours
    merged = expected * model.outages_per_hour * 3.5 * 2 / 3600  # two bursts overlapping count as one
    assert len(starts) == pytest.approx(expected - merged, abs=4 * math.sqrt(expected) + 1)
    assert np.mean((lengths_s >= 2.0 - 0.2) & (lengths_s <= 5.0 + 0.2)) > 0.97
    # the median's standard error: 1 / (2 f sqrt(n)), the uniform density f = 1/3 per s
    assert np.median(lengths_s) == pytest.approx(3.5, abs=0.2 + 4 * 1.5 / math.sqrt(len(lengths_s)))


def test_cog_noise_from_the_velocity_vector_grows_as_the_speed_falls():
    typical = RECEIVERS["typical"]
    model = quiet(dataclasses.replace(typical, rate_hz=1.0, multipath_per_hour=0.0, outages_per_hour=0.0))
    t = np.arange(20 * 3600.0)
    zero = np.zeros_like(t)
    sigma = math.hypot(typical.velocity_sigma_mps, typical.velocity_wander_sigma_mps)
    # the white part has a correlation time of one fix, the coloured one of velocity_tau_s
    share = typical.velocity_wander_sigma_mps**2 / sigma**2
    tolerance = std_tolerance((1 - share) ** 2 + share**2 * typical.velocity_tau_s, t.size)
    for speed in (0.5, 2.0):
        got = receive(model, t, zero, zero, zero + speed, zero, np.random.default_rng(6))
        cog_error = np.radians((got.cog_deg + 180.0) % 360.0 - 180.0)
        assert np.std(got.sog_mps) == pytest.approx(sigma, rel=tolerance + 0.01)
        # small angles: the across-track velocity error over the speed (+ its third-order term)
        assert np.std(cog_error) == pytest.approx(sigma / speed, rel=tolerance + (sigma / speed) ** 2)


def test_the_presets():
    assert RECEIVERS["ideal"] == GnssModel()
    assert RECEIVERS["typical"].rate_hz == 5.0 and RECEIVERS["typical-1hz"].rate_hz == 1.0
    assert dataclasses.replace(RECEIVERS["typical-1hz"], rate_hz=5.0) == RECEIVERS["typical"]
    assert 0.1 <= RECEIVERS["typical"].latency_s <= 0.3
    assert SEA_STATES["calm"] == SeaState("calm")
    assert SEA_STATES["rough"].wave_surge_std_n > SEA_STATES["moderate"].wave_surge_std_n > 0
    assert "lawnmower" in SCENARIOS


def test_fouling_of_both_propellers():
    fouling = parse_fault("both:ramp:0.25@60-1860")
    assert losses_at([fouling], 960.0) == pytest.approx((0.125, 0.125))
    assert losses_at([fouling, parse_fault("port:0.5@0")], 3000.0) == pytest.approx((1 - 0.75 * 0.5, 0.25))
    times = np.array([0.0, 960.0, 3000.0])
    np.testing.assert_allclose(losses_at([fouling], times), [[0.0, 0.125, 0.25]] * 2)
    with pytest.raises(ValueError):
        parse_fault("both:ramp:0.25@60")


def test_lawnmower_geometry():
    points = np.array(lawnmower_path(course_deg=0.0, leg_m=400.0, spacing_m=40.0, legs=6))
    assert len(points) == 12
    np.testing.assert_allclose(points[:4], [(0, 0), (400, 0), (400, 40), (0, 40)])
    assert points[:, 1].max() == pytest.approx(200.0)


# one batch for the closed-loop tests: a lawnmower with speeds per leg, a latency pair, a rough
# sea with a typical receiver and slow running
LAWNMOWER = SimConfig(
    lawnmower_path(course_deg=0.0, leg_m=150.0, spacing_m=40.0, legs=3),
    duration_s=480.0,
    leg_speeds_mps=(1.5, 1.5, 0.8, 1.5),
    gnss=QUIET,
    seed=11,
)
LATENCY_S = 0.3
PROMPT = SimConfig(straight_path(0.0), duration_s=60.0, gnss=QUIET, seed=12)
LATE = dataclasses.replace(PROMPT, gnss=dataclasses.replace(QUIET, latency_s=LATENCY_S))
ROUGH = SimConfig(
    straight_path(30.0),
    duration_s=90.0,
    speed_mps=0.8,
    sea=SEA_STATES["rough"],
    gnss=RECEIVERS["typical-1hz"],
    plant=OtterPlantParams(d_uu_ns2pm2=20.0),
    faults=[parse_fault("both:ramp:0.2@10-80")],
    seed=13,
)
CALM_SLOW = dataclasses.replace(ROUGH, sea=SEA_STATES["calm"], gnss=QUIET, seed=14)
BATCH = [LAWNMOWER, PROMPT, LATE, ROUGH, CALM_SLOW]


@pytest.fixture(scope="module")
def batch():
    return dict(zip(("lawnmower", "prompt", "late", "rough", "calm_slow"), simulate_fleet(BATCH)))


def test_a_vessel_is_the_same_alone_as_in_a_batch(batch):
    alone = simulate(ROUGH)
    assert set(alone) == set(LOG_COLUMNS)
    for name in LOG_COLUMNS:
        np.testing.assert_array_equal(alone[name], batch["rough"][name])
    assert not np.array_equal(alone["lat_deg"], simulate(dataclasses.replace(ROUGH, seed=99))["lat_deg"])


def test_the_fleet_needs_one_integration_step():
    with pytest.raises(ValueError, match="dt_s"):
        simulate_fleet([PROMPT, dataclasses.replace(PROMPT, dt_s=0.01)])
    assert simulate_fleet([]) == []


def test_the_lawnmower_turns_round_and_follows_each_leg_at_its_speed(batch):
    log = batch["lawnmower"]
    north, east = LAWNMOWER.origin.to_ne(log["lat_deg"], log["lon_deg"])
    heading = log["heading_deg_true"]
    # the second long leg runs south 40 m east of the first, at 0.8 m/s; the third north again
    for leg_east, heading_deg, speed in ((0.0, 0.0, 1.5), (40.0, 180.0, 0.8), (80.0, 0.0, 1.5)):
        on_leg = (np.abs(east - leg_east) < 10.0) & (north > 40.0) & (north < 110.0)
        settled = on_leg & (np.abs((heading - heading_deg + 180.0) % 360.0 - 180.0) < 20.0)
        assert settled.sum() > 30 / 0.2, leg_east  # at least 30 s on it
        assert np.abs(east[settled] - leg_east).max() < 1.0
        assert np.median(log["sog_mps"][settled]) == pytest.approx(speed, abs=0.03)


def test_latency_reports_the_vessel_as_it_was(batch):
    prompt, late = batch["prompt"], batch["late"]
    assert late["t_s"][0] - prompt["t_s"][0] == pytest.approx(0.4)  # the first fix after the latency
    north_then, _ = PROMPT.origin.to_ne(prompt["lat_deg"], prompt["lon_deg"])
    north_late, _ = PROMPT.origin.to_ne(late["lat_deg"], late["lon_deg"])
    lags = np.arange(0.0, 0.61, 0.01)
    misfit = [np.abs(np.interp(late["t_s"] - lag, prompt["t_s"], north_then) - north_late)[50:].max() for lag in lags]
    assert lags[np.argmin(misfit)] == pytest.approx(LATENCY_S, abs=0.011)
    np.testing.assert_array_equal(late["port_rpm_cmd"], prompt["port_rpm_cmd"][2:])  # commands of the fix's date


def test_a_rough_sea_shakes_the_vessel_and_fouling_slows_both_shafts(batch):
    rough, calm = batch["rough"], batch["calm_slow"]
    settled = rough["t_s"] - rough["t_s"][0] > 30
    assert np.std(rough["heading_deg_true"][settled]) > 1.0 > 10 * np.std(calm["heading_deg_true"][20 * 5 :])
    for log in (rough, calm):
        np.testing.assert_allclose(log["port_loss_true"], log["stbd_loss_true"])
    early, late = calm["t_s"] - calm["t_s"][0] < 10, calm["t_s"] - calm["t_s"][0] > 85
    # the autopilot holds 0.8 m/s: both shafts turn faster as the propellers foul (loss 0.2)
    assert np.median(calm["port_rpm_cmd"][late]) / np.median(calm["port_rpm_cmd"][early]) > 1.05
