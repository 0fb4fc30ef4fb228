"""The Otter's propulsion: thrust law, shaft lag, allocation (DESIGN 3.3).

T = k n|n| with k = k_fwd for n >= 0 and k_rev below; |n| <= n_max. Surge force T_port + T_stbd,
yaw moment l (T_port - T_stbd): more port thrust turns the bow to starboard (r > 0).
Functions broadcast over numpy arrays, but ``mean_thrust_under_lag``, one shaft's, is for the
compiled loop of services.twin.shafts; shaft speeds are rad/s unless the name says rpm.
"""

import math

import numba
import numpy as np

SIDES = ("port", "stbd")  # the two propellers, in the order of every pair of values
RPM_PER_RADPS = 60.0 / (2.0 * np.pi)


@numba.vectorize(["float64(float64, float64, float64)"], cache=True)
def thrust_n(n_radps, k_fwd, k_rev):
    """Propeller thrust from shaft speed: a ufunc (floats or arrays, broadcast), so the shafts'
    compiled loop calls it on floats at no cost (np.where there would allocate per call)."""
    return (k_fwd if n_radps >= 0.0 else k_rev) * n_radps * abs(n_radps)


def shaft_speed_for_thrust(thrust, k_fwd: float, k_rev: float, n_max_radps: float):
    """The (saturated) shaft speed that gives a thrust: the inverse of ``thrust_n``."""
    k = np.where(thrust >= 0.0, k_fwd, k_rev)
    # minimum/maximum, not clip: clip costs ~5x more on the simulator's small arrays, every step
    return np.minimum(np.maximum(np.sign(thrust) * np.sqrt(np.abs(thrust) / k), -n_max_radps), n_max_radps)


@numba.njit(cache=True)
def _integral_n2(n_end, d, tau_s, a_s, b_s, e_a, e_b):
    """The integral over [a, b] of n(s)^2 for n(s) = n_end + d e^(-s/tau); e_a = e^(-a/tau),
    e_b = e^(-b/tau)."""
    return n_end**2 * (b_s - a_s) + 2.0 * n_end * d * tau_s * (e_a - e_b) + 0.5 * d**2 * tau_s * (e_a**2 - e_b**2)


@numba.njit(cache=True, error_model="numpy")
def mean_thrust_under_lag(n0_radps, n_cmd_radps, dt_s, tau_s, k_fwd, k_rev):
    """(mean thrust over dt, shaft speed at the end) of one shaft under a command held over dt:
    the exact mean of k n|n| along n(t) = n_cmd + (n0 - n_cmd) e^(-t/tau), not the thrust of the
    mean speed (thrust is quadratic: that would miss ~3 % in a step from 400 to 900 rpm over
    0.3 s). A shaft that reverses is integrated in two pieces, before and after it crosses
    zero at t* = tau ln((n_cmd - n0) / n_cmd), where e^(-t*/tau) = n_cmd / (n_cmd - n0)."""
    n0, n1 = n0_radps, n_cmd_radps
    d, e_dt = n0 - n1, math.exp(-dt_s / tau_s)
    reverses = n0 * n1 < 0.0 and n1 / (n1 - n0) > e_dt  # the crossing falls inside dt
    # the split point and its exponential: the crossing, else all of dt in the first piece
    # (all in the second when the shaft starts from a standstill)
    if reverses:
        e_split = n1 / (n1 - n0)
        split = -tau_s * math.log(e_split)
    elif n0 == 0.0:
        split, e_split = 0.0, 1.0
    else:
        split, e_split = dt_s, e_dt
    before = (k_fwd if n0 >= 0.0 else -k_rev) * _integral_n2(n1, d, tau_s, 0.0, split, 1.0, e_split)
    after = (k_fwd if n1 >= 0.0 else -k_rev) * _integral_n2(n1, d, tau_s, split, dt_s, e_split, e_dt)
    return (before + after) / dt_s, n1 + d * e_dt


def allocate(surge_force_n, yaw_moment_nm, lever_m: float):
    """(X, N) -> (T_port, T_stbd): T_port + T_stbd = X, l (T_port - T_stbd) = N."""
    half_diff = 0.5 * yaw_moment_nm / lever_m
    return 0.5 * surge_force_n + half_diff, 0.5 * surge_force_n - half_diff
