"""Per-vessel state as columns: rows stay apart, and many rows in one call equal each alone."""

import functools
import math

import numpy as np
import pytest

from services.twin.columns import Columns
from services.twin.inputs import GnssInputEstimator, InputConfig, input_columns, update_inputs
from services.twin.otter_params import OtterParams
from services.twin.shafts import fix_shafts, set_command, shaft_columns
from services.twin.thrust import RPM_PER_RADPS, thrust_n
from services.twin.twin import HULL_FIELDS


def test_columns_grow_with_defaults_and_clear_rows():
    cols = Columns(2, t=(np.nan, float), speed=(0.0, float, 2), n=(0, np.int64))
    cols.t[:] = [1.0, 2.0]
    cols.speed[1] = [3.0, 4.0]
    cols.grow(5)
    assert cols.capacity == 5 and cols.speed.shape == (5, 2)
    assert cols.t[:2].tolist() == [1.0, 2.0] and np.isnan(cols.t[2:]).all()
    cols.clear([1])
    assert math.isnan(cols.t[1]) and cols.speed[1].tolist() == [0.0, 0.0] and cols.t[0] == 1.0
    cols.grow(3)  # never shrinks
    assert cols.capacity == 5


def fix_streams(rows: int, fixes: int, seed: int):
    """Per row, fixes with jittered gaps (some past max_gap_s), stops below the COG speed floor
    and courses across north; (t, sog, cog_rad), each (fixes, rows)."""
    rng = np.random.default_rng(seed)
    gaps = rng.choice([0.2, 0.2, 0.2, 0.05, 1.0, 7.0], size=(fixes, rows)) * rng.uniform(0.8, 1.2, (fixes, rows))
    t = np.cumsum(gaps, axis=0)
    sog = np.where(rng.random((fixes, rows)) < 0.15, 0.05, rng.uniform(0.5, 3.0, (fixes, rows)))
    cog = np.mod(np.cumsum(rng.normal(0.0, 0.4, (fixes, rows)), axis=0), 2 * np.pi)
    return t, sog, cog


def test_many_vessels_inputs_in_one_call_equal_each_vessel_alone():
    cfg, rows = InputConfig(), 40
    t, sog, cog = fix_streams(rows, 200, seed=3)
    cols, alone = input_columns(rows), [GnssInputEstimator(cfg) for _ in range(rows)]
    every = np.arange(rows)
    for k in range(len(t)):
        a, r, course, low, restarted = update_inputs(cols, every, t[k], sog[k], cog[k], cfg)
        for i in range(rows):
            ref = alone[i].update(t[k, i], sog[k, i], cog[k, i])
            assert (a[i], r[i], course[i]) == pytest.approx((ref.a_mps2, ref.r_radps, ref.course_rad), abs=1e-12)
            assert (low[i], restarted[i]) == (ref.low_speed, ref.restarted)


def test_a_subset_of_rows_steps_and_the_others_keep_their_history():
    cfg = InputConfig()
    cols = input_columns(3)
    for k in range(3):
        update_inputs(cols, np.arange(3), np.full(3, 0.2 * k), np.full(3, 1.0 + 0.1 * k), np.zeros(3), cfg)
    before = cols.t[1].copy()
    update_inputs(cols, np.array([0, 2]), np.full(2, 0.6), np.full(2, 1.3), np.zeros(2), cfg)
    assert cols.t[1].tolist() == before.tolist() and cols.t[0, 2] == 0.6 == cols.t[2, 2]


def hulls(*params: OtterParams):
    from types import SimpleNamespace

    rows = np.array([[getattr(p, f) for f in HULL_FIELDS] for p in params])
    return SimpleNamespace(**dict(zip(HULL_FIELDS, rows.T)))


def test_the_mean_thrust_under_a_step_command_is_the_exact_integral_per_row():
    """Shafts settled at 400 rpm are commanded 900 rpm at t = 1 s; the mean thrust over
    [1, 1.3] s against a fine numerical integral of T(n(t)), on two hulls at once."""
    light, heavy = OtterParams(), OtterParams(k_fwd=0.02, shaft_tau_s=0.3)
    hull, rows = hulls(light, heavy), np.arange(2)
    cols = shaft_columns(2)
    set_command(cols, rows, np.array([0.0, 0.0]), np.full((2, 2), 400.0), hull)
    fix_shafts(cols, rows, np.array([1.0, 1.0]), hull)  # the fix at 1 s: steady so far
    set_command(cols, rows, np.array([1.0, 1.0]), np.array([[900.0, 400.0], [900.0, 400.0]]), hull)
    u = fix_shafts(cols, rows, np.array([1.3, 1.3]), hull)
    for row, params in enumerate((light, heavy)):
        s = np.linspace(0.0, 0.3, 300_001)
        n0, n1 = 400.0 / RPM_PER_RADPS, 900.0 / RPM_PER_RADPS
        n = n1 + (n0 - n1) * np.exp(-s / params.shaft_tau_s)
        exact = np.trapezoid(thrust_n(n, params.k_fwd, params.k_rev), s) / 0.3
        assert u[row, 0] == pytest.approx(exact, rel=1e-8)
        assert u[row, 1] == pytest.approx(thrust_n(n0, params.k_fwd, params.k_rev), rel=1e-12)  # stbd held


def test_a_message_older_than_the_shafts_clock_moves_nothing():
    hull, rows = hulls(OtterParams()), np.arange(1)
    cols = shaft_columns(1)
    set_command(cols, rows, np.array([2.0]), np.full((1, 2), 600.0), hull)
    fix_shafts(cols, rows, np.array([3.0]), hull)
    speed = cols.speed.copy()
    set_command(cols, rows, np.array([2.5]), np.full((1, 2), 0.0), hull)  # late: in force from now on
    assert cols.speed.tolist() == speed.tolist() and cols.t[0] == 3.0
    assert cols.n_cmd[0].tolist() == [0.0, 0.0]


def test_a_measured_shaft_speed_replaces_the_lag_models_at_its_time():
    """Commanded 900 rpm, measured 600 on port (a fouled propeller that cannot reach speed):
    from the measurement on, the shafts run from 600 towards 900; stbd, not measured, from the
    lag model's speed; a measurement older than the shafts' clock says nothing."""
    params = OtterParams()
    hull, rows = hulls(params), np.arange(1)
    cols = shaft_columns(1)
    set_command(cols, rows, np.array([0.0]), np.full((1, 2), 900.0), hull)
    fix_shafts(cols, rows, np.array([1.0]), hull)  # the fix at 1 s
    set_command(cols, rows, np.array([1.0]), np.full((1, 2), 900.0), hull, np.array([[600.0, np.nan]]))
    assert (cols.speed[0] * RPM_PER_RADPS).tolist() == pytest.approx([600.0, 900.0])
    u = fix_shafts(cols, rows, np.array([1.2]), hull)
    s = np.linspace(0.0, 0.2, 200_001)
    n = (900.0 + (600.0 - 900.0) * np.exp(-s / params.shaft_tau_s)) / RPM_PER_RADPS
    assert u[0, 0] == pytest.approx(np.trapezoid(thrust_n(n, params.k_fwd, params.k_rev), s) / 0.2, rel=1e-8)
    set_command(cols, rows, np.array([1.1]), np.full((1, 2), 900.0), hull, np.array([[0.0, 0.0]]))  # late
    assert cols.t[0] == 1.2 and (cols.speed[0] * RPM_PER_RADPS).min() > 600.0


def awkward_voyage():
    """``_awkward_voyage``, simulated once a session; copies, for a test may change them."""
    cols, rpm = _awkward_voyage()
    return cols.copy(), rpm.copy()


@functools.cache
def _awkward_voyage():
    """A simulated otter voyage (S-turns in a moderate sea, a port loss at 100 s) with what a
    vessel also sends: refused fixes (non-finite, repeated time, out of range, a bad command),
    a gap past the inputs' max_gap_s, and a receiver clock that steps back an hour for good."""
    from services.sim.receiver import RECEIVERS
    from services.sim.scenarios import parse_fault, s_turn_path
    from services.sim.sea import SEA_STATES
    from services.sim.simulator import SimConfig, simulate

    log = simulate(
        SimConfig(
            waypoints=s_turn_path(length_m=500.0),
            duration_s=240.0,
            faults=[parse_fault("port:0.3@100")],
            sea=SEA_STATES["moderate"],
            gnss=RECEIVERS["typical"],
            seed=4,
        )
    )
    cols = np.stack([log[c] for c in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")], axis=1)
    rpm = np.stack([log["port_rpm_cmd"], log["stbd_rpm_cmd"]], axis=1)
    keep = (cols[:, 0] - cols[0, 0] < 60.0) | (cols[:, 0] - cols[0, 0] > 68.0)  # an 8 s gap
    cols, rpm = cols[keep], rpm[keep]
    cols[700:, 0] -= 3600.0  # the clock steps back: refused, then restarted
    cols[50, 1] = np.nan
    cols[51, 0] = cols[49, 0]
    cols[52, 3] = 99.0
    rpm[53, 0] = 5000.0
    return cols, rpm


@pytest.mark.parametrize("model", ["otter", "kinematic"])
def test_a_log_fed_in_one_call_or_in_chunks_equals_one_fix_a_call(model):
    """TwinGroup.feed takes a vessel's rows in order: a whole log in one call, in chunks, or
    interleaved with another vessel's, gives what one fix a call gives, fix for fix."""
    from services.twin.twin import STATUSES, TwinConfig, TwinGroup

    cols, rpm = awkward_voyage()
    n = len(cols)
    commands = model == "otter"

    def run(chunks, vessels=1):
        group = TwinGroup(TwinConfig(model=model))
        slots = np.array([group.add(OtterParams()) for _ in range(vessels)])
        fed = []
        for rows in chunks:
            s = slots[rows % vessels]
            k = rows // vessels
            out = group.feed(s, *cols[k].T, commands=(rpm[k], np.ones(len(k), bool)) if commands else None)
            fed.append((rows, out))
        return group, fed

    def columns(fed, vessel=0, vessels=1):
        names = ("t_s", "status", "x", "theta", "theta_std", "excitation", "excited", "u", "loss", "side_excited")
        rows = {name: [] for name in names + ("reason",)}
        for batch_rows, out in fed:
            mine = batch_rows % vessels == vessel
            acc = np.zeros(len(batch_rows), bool)
            acc[out.accepted] = True
            rows["reason"] += [r for r, m in zip(out.reason, mine) if m]
            for name in names:
                rows[name].append(getattr(out, name)[mine[acc]])
        return {k: (v if k == "reason" else np.concatenate(v)) for k, v in rows.items()}

    alone_group, alone = run([np.array([k]) for k in range(n)])
    want = columns(alone)
    assert want["reason"].count(None) < n - 20 and alone_group.cols.clock_restarts[0] == 1
    # stepped, mostly: ok, or current_unknown while its S-turns have not pinned the current
    stepped = np.isin(want["status"], [STATUSES.index("ok"), STATUSES.index("current_unknown")])
    assert alone_group.cols.resets[0] == 0 and stepped.sum() > n // 2
    assert {"non_finite", "repeated_timestamp", "sog_out_of_range", "out_of_order"} <= set(want["reason"])
    cases = {
        "one call": ([np.arange(n)], 1),
        "chunks": (np.array_split(np.arange(n), 7), 1),
        "two vessels interleaved": ([np.arange(2 * n)], 2),
    }
    for case, (chunks, vessels) in cases.items():
        group, fed = run(chunks, vessels)
        for vessel in range(vessels):
            got = columns(fed, vessel, vessels)
            assert got["reason"] == want["reason"], case
            for name, value in want.items():
                if name != "reason":
                    np.testing.assert_array_equal(got[name], value, err_msg=f"{case}: {name}")
            assert group.rejections[vessel] == alone_group.rejections[0], case
            assert group.cols.clock_restarts[vessel] == 1, case


def test_measured_shaft_speeds_with_the_fixes_command_equal_a_command_before_the_fix():
    """A fix's command carrying measured shaft speeds (an NMEA RPM, ESC telemetry) in feed's own
    commands, a whole log in one call, gives what TwinGroup.command with them and then the fix
    gives, one fix a call: the measurement replaces the lag model's speed at the fix's time."""
    from services.twin.twin import TwinConfig, TwinGroup

    cols, rpm = awkward_voyage()
    n = len(cols)
    meas = np.full((n, 2), np.nan)
    rows = np.arange(100, 700, 3)  # accepted fixes, before the clock steps back
    meas[rows, 0] = 0.8 * rpm[rows, 0]  # a fouled port shaft that cannot reach its command
    meas[rows[::2], 1] = rpm[rows[::2], 1]
    given = np.ones(n, bool)

    one_call = TwinGroup(TwinConfig(model="otter"))
    s = one_call.add(OtterParams())
    whole = one_call.feed(np.full(n, s), *cols.T, commands=(rpm, given, meas))

    alone = TwinGroup(TwinConfig(model="otter"))
    a = alone.add(OtterParams())
    theta, u = [], []
    for k in range(n):
        slot = np.array([a])
        if np.isfinite(meas[k]).any():
            assert alone.command(slot, cols[k : k + 1, 0], rpm[k : k + 1], meas[k : k + 1]) == [None]
        fed = alone.feed(slot, *cols[k : k + 1].T, commands=(rpm[k : k + 1], given[:1]))
        theta += list(fed.theta)
        u += list(fed.u)
    np.testing.assert_array_equal(whole.theta, np.array(theta))
    np.testing.assert_array_equal(whole.u, np.array(u))
    unmeasured = TwinGroup(TwinConfig(model="otter"))
    b = unmeasured.add(OtterParams())
    plain = unmeasured.feed(np.full(n, b), *cols.T, commands=(rpm, given))
    assert np.abs(plain.u - whole.u).max() > 1.0  # the measurements moved the thrust
