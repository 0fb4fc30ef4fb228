"""The Otter's propulsion: thrust law, shaft lag, allocation (DESIGN 3.3).

T = k n|n| with k = k_fwd for n >= 0 and k_rev below; |n| <= n_max. Surge force T_port + T_stbd,
yaw moment l (T_port - T_stbd): more port thrust turns the bow to starboard (r > 0).
Functions broadcast over numpy arrays; shaft speeds are rad/s unless the name says rpm.
"""

import numpy as np

RPM_PER_RADPS = 60.0 / (2.0 * np.pi)


def thrust_n(n_radps, k_fwd: float, k_rev: float):
    """Propeller thrust from shaft speed."""
    return np.where(n_radps >= 0.0, k_fwd, k_rev) * n_radps * np.abs(n_radps)


def shaft_speed_for_thrust(thrust, k_fwd: float, k_rev: float, n_max_radps: float):
    """The (saturated) shaft speed that gives a thrust: the inverse of ``thrust_n``."""
    k = np.where(thrust >= 0.0, k_fwd, k_rev)
    return np.clip(np.sign(thrust) * np.sqrt(np.abs(thrust) / k), -n_max_radps, n_max_radps)


def shaft_lag_mean(n_radps, n_cmd_radps, dt_s, tau_s: float):
    """(mean shaft speed over dt, shaft speed at the end) for a command held over dt:
    n(t) = n_cmd + (n0 - n_cmd) e^(-t/tau), whose mean is n_cmd + (n0 - n_cmd) tau/dt (1 - e^(-dt/tau))."""
    decay = 1.0 - np.exp(-np.asarray(dt_s) / tau_s)
    mean = n_cmd_radps + (n_radps - n_cmd_radps) * tau_s / dt_s * decay
    return mean, n_radps + decay * (n_cmd_radps - n_radps)


def allocate(surge_force_n, yaw_moment_nm, lever_m: float):
    """(X, N) -> (T_port, T_stbd): T_port + T_stbd = X, l (T_port - T_stbd) = N."""
    half_diff = 0.5 * yaw_moment_nm / lever_m
    return 0.5 * surge_force_n + half_diff, 0.5 * surge_force_n - half_diff
