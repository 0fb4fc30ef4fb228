"""The shafts between propulsion commands and the otter model's input u = mean thrust (DESIGN 3.3).

A command (commanded shaft speeds) is in force from its time on; the shafts follow it through
their first-order lag. Each filter step uses the mean thrust of the shafts since the previous
fix, integrated exactly under each command in force. Commands and fixes travel apart, so a
message older than the shafts' clock moves nothing. State is one row per vessel (``Columns``);
``hull`` is any object whose k_fwd, k_rev, n_max_radps and shaft_tau_s are per-row arrays.
The work per row is a compiled loop (numba): as numpy it was ~60 calls on small arrays a batch.
"""

import numba
import numpy as np

from services.twin.columns import Columns
from services.twin.compiled import contiguous
from services.twin.thrust import RPM_PER_RADPS, mean_thrust_under_lag, thrust_n

SETTLED_TAUS = 50.0  # e^-50 ~ 2e-22: after 50 time constants the shafts run at their command


def shaft_columns(capacity: int = 1) -> Columns:
    """The command in force (rad/s), the shafts' speed at their clock t, and the mean thrust (N)
    over the time (s) since the last fix. A running mean, not an integral: any finite gap
    between a vessel's messages keeps it finite."""
    return Columns(
        capacity,
        n_cmd=(0.0, float, 2),
        commanded=(False, bool),
        speed=(0.0, float, 2),
        t=(-np.inf, float),
        thrust_mean=(0.0, float, 2),
        thrust_time=(0.0, float),
    )


@numba.njit(cache=True, error_model="numpy")
def _advance_row(n_cmd, speed, t, thrust_mean, thrust_time, row, t_s, k_fwd, k_rev, tau_s) -> None:
    """Run one row's shafts (commanded, t_s after their clock) up to t_s, integrating the thrust."""
    dt = t_s - t[row]
    # the lag integrated until the shafts have settled, the settled thrust after: a gap of any
    # length stays finite
    lag_s = min(dt, SETTLED_TAUS * tau_s)
    time_s = thrust_time[row] + dt  # inf only past 1e308 s: then the old mean holds
    for side in range(2):
        lag_thrust, speed[row, side] = mean_thrust_under_lag(
            speed[row, side], n_cmd[row, side], lag_s, tau_s, k_fwd, k_rev
        )
        settled = thrust_n(n_cmd[row, side], k_fwd, k_rev)
        thrust = settled + (lag_s / dt) * (lag_thrust - settled)
        thrust_mean[row, side] += (dt / time_s) * (thrust - thrust_mean[row, side])
    thrust_time[row], t[row] = time_s, t_s


@numba.njit(cache=True, error_model="numpy")
def _set_row(n_cmd, commanded, speed, t, thrust_mean, thrust_time, row, t_s, rpm, rpm_meas, k_fwd, k_rev, n_max, tau_s):
    """One command (rpm, (2,); measured speeds rpm_meas, NaN where not) in force on row from t_s on."""
    if not commanded[row]:  # the first command we hear of: take the shafts as settled on it
        for side in range(2):
            speed[row, side] = min(max(rpm[side] / RPM_PER_RADPS, -n_max), n_max)
        t[row] = t_s
    elif t_s > t[row]:
        _advance_row(n_cmd, speed, t, thrust_mean, thrust_time, row, t_s, k_fwd, k_rev, tau_s)
    for side in range(2):
        # a measured speed replaces the lag model's at that instant (an old one says nothing of now)
        if np.isfinite(rpm_meas[side]) and t_s >= t[row]:
            speed[row, side] = min(max(rpm_meas[side] / RPM_PER_RADPS, -n_max), n_max)
        n_cmd[row, side] = min(max(rpm[side] / RPM_PER_RADPS, -n_max), n_max)
    commanded[row] = True


@numba.njit(cache=True, error_model="numpy")
def _take_row(n_cmd, commanded, speed, t, thrust_mean, thrust_time, row, t_s, k_fwd, k_rev, tau_s, u):
    """Row's mean thrust since its last fix into u ((2,)); the integral starts over."""
    if commanded[row] and t_s > t[row]:
        _advance_row(n_cmd, speed, t, thrust_mean, thrust_time, row, t_s, k_fwd, k_rev, tau_s)
    for side in range(2):
        if thrust_time[row] > 0.0:
            u[side] = thrust_mean[row, side]
        else:
            u[side] = thrust_n(speed[row, side], k_fwd, k_rev)
        thrust_mean[row, side] = 0.0
    thrust_time[row] = 0.0


@numba.njit(cache=True, error_model="numpy")
def _set_commands(
    n_cmd, commanded, speed, t, thrust_mean, thrust_time, rows, t_s, rpm, rpm_meas, k_fwd, k_rev, n_max, tau_s
):
    for i in range(rows.shape[0]):
        state = (n_cmd, commanded, speed, t, thrust_mean, thrust_time)
        _set_row(*state, rows[i], t_s[i], rpm[i], rpm_meas[i], k_fwd[i], k_rev[i], n_max[i], tau_s[i])


@numba.njit(cache=True, error_model="numpy")
def _fix_rows(
    n_cmd,
    commanded,
    speed,
    t,
    thrust_mean,
    thrust_time,
    rows,
    t_s,
    restart,
    take,
    given,
    rpm,
    rpm_meas,
    k_fwd,
    k_rev,
    n_max,
    tau_s,
    u,
):
    """Per fix, in row order: a clock restart, the mean thrust (``take``) and the fix's own
    command (``given``, with its measured shaft speeds, NaN where not)."""
    for i in range(rows.shape[0]):
        state = (n_cmd, commanded, speed, t, thrust_mean, thrust_time)
        row = rows[i]
        if restart[i]:  # the clock moved back: the shafts' clock starts over, the integral empty
            t[row], thrust_mean[row, 0], thrust_mean[row, 1], thrust_time[row] = t_s[i], 0.0, 0.0, 0.0
        if take:
            _take_row(*state, row, t_s[i], k_fwd[i], k_rev[i], tau_s[i], u[i])
        if given[i]:
            _set_row(*state, row, t_s[i], rpm[i], rpm_meas[i], k_fwd[i], k_rev[i], n_max[i], tau_s[i])


def _state(cols: Columns) -> tuple:
    return cols.n_cmd, cols.commanded, cols.speed, cols.t, cols.thrust_mean, cols.thrust_time


def set_command(
    cols: Columns, rows: np.ndarray, t_s: np.ndarray, rpm: np.ndarray, hull, rpm_meas: np.ndarray | None = None
) -> None:
    """Commands (port, stbd rpm), one per row (distinct), in force from t_s on: the shafts
    first run under the command they had up to t_s. ``rpm_meas`` (NaN where not measured):
    the shaft speeds the vessel measured at t_s, which replace the lag model's at that
    instant; between measurements the lag carries them towards the command."""
    meas = np.full((len(rows), 2), np.nan) if rpm_meas is None else contiguous(rpm_meas)
    k_fwd, k_rev, n_max, tau = (contiguous(v) for v in (hull.k_fwd, hull.k_rev, hull.n_max_radps, hull.shaft_tau_s))
    _set_commands(
        *_state(cols), contiguous(rows, np.intp), contiguous(t_s), contiguous(rpm), meas, k_fwd, k_rev, n_max, tau
    )


def fix_shafts(cols: Columns, rows, t_s, hull, take: bool = True, restart=None, commands=None) -> np.ndarray:
    """The shafts' work for fixes ``rows`` at t_s, a row at a time in order (a vessel may have
    several): where ``restart``, the vessel's clock moved back and the shafts' clock starts over
    at t_s, the integral empty; with ``take``, u for the step that ends at the fix, the mean
    thrust (port, stbd) since the vessel's last fix (the thrust now when no time has passed on
    the shafts' clock), the integral then starting over; ``commands`` = (rpm (k, 2), given
    (k,), measured (k, 2) or None): the fix's own command, where given, in force from t_s on,
    with the shaft speeds the vessel measured then (NaN where not), which replace the lag
    model's at that instant."""
    k = len(rows)
    u = np.empty((k, 2))
    rpm, given, meas = (np.zeros((k, 2)), np.zeros(k, bool), None) if commands is None else commands
    meas = np.full((k, 2), np.nan) if meas is None else contiguous(meas)
    restart = np.zeros(k, bool) if restart is None else restart
    k_fwd, k_rev, n_max, tau = (contiguous(v) for v in (hull.k_fwd, hull.k_rev, hull.n_max_radps, hull.shaft_tau_s))
    flags = contiguous(restart, bool), take, contiguous(given, bool)
    _fix_rows(
        *_state(cols),
        contiguous(rows, np.intp),
        contiguous(t_s),
        *flags,
        contiguous(rpm),
        meas,
        k_fwd,
        k_rev,
        n_max,
        tau,
        u,
    )
    return u
