"""Process models for the AEKF (DESIGN 3.3), written entry by entry.

A model's ``entries(x, u, dt, hull, xp)`` gives, at once (they share their sines and cosines):
f(x), the input matrix B(x) of x+ = f(x) + B(x) u_eff with the effective input u_eff = (I -
diag theta) u, and the Jacobian of that whole transition, F = d(f + B u_eff)/dx (B depends on
x in the otter model: its yaw impulse passes through the damping step), as
lists (rows) of entries, where a structural zero or one is the plain number 0.0 or 1.0. The
entries are symbols when the AEKF traces its step (services.twin.straightline folds those zeros
and ones away), (V,) arrays for a fleet, or floats for one vessel: ``xp`` carries the functions.
``hull`` holds each vessel's model parameters (named by ``param_names``; none for the kinematic
model), so one bank serves hulls that differ. The measured states come first, so C = [I_m 0]
and the filter slices instead of multiplying by C. The filter never knows which model it runs.
``transition(x, u, dt, hull)`` stacks the entries into arrays x (V, n) -> (V, n), (V, n, n),
(V, n, p) for readers, tests and the plant.
"""

from typing import Protocol

import numpy as np

from services.twin.otter_params import OtterParams
from services.twin.straightline import VECTOR


class Model(Protocol):
    """What the AEKF needs of a process model (see the module docstring for the shapes).

    Rules for ``entries``, because the AEKF traces it (services.twin.straightline): it calls
    ``entries`` once per model and tuning with symbols in place of x, dt and hull, records every
    scalar operation into one straight-line program, and runs that on (V,) arrays or floats.
    - No branching on values. ``if``, ``and``/``or``/``not``, ``min``/``max`` or a comparison used
      as a truth value on an entry raise TypeError ("a traced value has no truth value") while
      tracing. Choose with ``xp.where(mask, a, b)``: both sides are computed for every vessel, so
      keep the side not taken finite (``OtterModel`` divides by ``xp.where(small, 1.0, d_r)``);
      combine masks with ``xp.lor`` and ``xp.lnot``.
    - Only ``xp`` functions: cos, sin, exp, expm1, sqrt, where, lor, lnot, isfinite, clip, floor;
      and the operators + - * / % (entry % number), unary -, abs() and < <= > >= (0/1 masks).
      Not numpy or math (np.cos of a symbol fails), not ``**`` (write r * r), and never ``==`` or
      ``!=`` on an entry: they are not traced and compare identity, silently.
    - Matrices are lists of rows of entries, not arrays. A structural zero or one is the plain
      number 0.0 or 1.0: the tracer folds it away (a product with 0.0 never reaches the program);
      a zero computed from entries is not folded.
    - Python loops and comprehensions over indices, Python numbers and the model's constants are
      fine: they unroll into the program. Repeated subexpressions are computed once, so share
      cos and sin between f and F freely.
    The same ``entries`` also runs untraced, on arrays (``VECTOR``: ``transition``, the plant) and
    on floats (``SCALAR``): what it computes must hold for symbols, arrays and floats alike.
    """

    name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    theta_names: tuple[str, ...]
    n_measured: int  # m: C = [I_m 0]
    angle_states: np.ndarray  # boolean (n,): states that are angles, kept in (-pi, pi]
    param_names: tuple[str, ...]
    default_params: np.ndarray  # (q,)

    def entries(self, x: list, u: list, dt_s, hull: list, xp) -> tuple[list, list, list]: ...

    def transition(
        self, x: np.ndarray, u: np.ndarray, dt_s: np.ndarray, hull: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _stacked(entries: list, vessels: int) -> np.ndarray:
    """A list (or a list of rows) of entries, arrays or numbers, as one array, vessels first."""
    rows = entries if isinstance(entries[0], list) else [entries]
    out = np.empty((vessels, len(rows), len(rows[0])))
    for i, row in enumerate(rows):
        for j, entry in enumerate(row):
            out[:, i, j] = entry
    return out if rows is entries else out[:, 0]


def _entries_of_arrays(model: Model, x, u, dt_s, hull):
    """``model.entries`` for stacked arrays x (V, n), u (V, p), dt (V,), hull (V, q): one (V,)
    column an entry."""
    return model.entries(
        list(x.T), list(np.asarray(u, dtype=float).T), np.asarray(dt_s, dtype=float), list(hull.T), VECTOR
    )


class _Stacked:
    """``transition`` from ``entries``, shared by the models."""

    def transition(self, x, u, dt_s, hull):
        vessels = len(x)
        fx, F, B = _entries_of_arrays(self, x, u, dt_s, hull)
        return _stacked(fx, vessels), _stacked(F, vessels), _stacked(B, vessels)


def measurement_matrix(model: Model) -> np.ndarray:
    """C as a dense matrix (m, n), for readers and tests; the filter slices instead."""
    return np.eye(len(model.state_names))[: model.n_measured]


def plant_step(model: Model, x, u, theta, dt_s, hull=None) -> np.ndarray:
    """x+ = f(x) + B (I - diag theta) u, the model used as a plant (stacked over V)."""
    hull = np.broadcast_to(model.default_params, (len(x), len(model.param_names))) if hull is None else hull
    effective = (1.0 - theta) * u
    fx, _, B = _entries_of_arrays(model, x, effective, dt_s, hull)
    effective = list(effective.T)
    return _stacked([f + sum(b * e for b, e in zip(row, effective)) for f, row in zip(fx, B)], len(x))


class KinematicModel(_Stacked):
    """Paper eqs 9-13: x = (N, E, U, psi), u = (a, r), theta = (theta_a, theta_r).

    f(x) = x + dt (U cos psi, U sin psi, 0, 0);  B = dt [[0,0],[0,0],[1,0],[0,1]];  C = I4.
    psi is the course over ground (COG), not the heading.
    """

    name = "kinematic"
    state_names = ("north_m", "east_m", "speed_mps", "course_rad")
    input_names = ("a_mps2", "r_radps")
    theta_names = ("theta_a", "theta_r")
    n_measured = 4
    angle_states = np.array([False, False, False, True])
    param_names = ()
    default_params = np.zeros(0)

    def entries(self, x, u, dt_s, hull, xp):  # B is constant: F does not depend on u
        north, east, speed, course = x
        dt_cos, dt_sin = dt_s * xp.cos(course), dt_s * xp.sin(course)
        fx = [north + speed * dt_cos, east + speed * dt_sin, speed, course]
        F = [
            [1.0, 0.0, dt_cos, -speed * dt_sin],
            [0.0, 1.0, dt_sin, speed * dt_cos],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
        B = [[0.0, 0.0], [0.0, 0.0], [dt_s, 0.0], [0.0, dt_s]]
        return fx, F, B


class OtterModel(_Stacked):
    """Command-aware (DESIGN 3.3): x = (N, E, U, psi, r), u = (T_port, T_stbd) from the commanded
    shaft speeds, theta = (port loss, stbd loss). In continuous time

        U' = (T_port + T_stbd - d_u U - d_uu |U| U + b) / m11,   psi' = r,
        r' = (l (T_port - T_stbd) - (d_r + d_ruu U^2) r - d_rr |r| r) / m33,

    with b the learned surge bias (0 for the book hull) and d_ruu U^2 the yaw damping a turning hull's
    sway adds (its Munk moment: quasi-steady, the sway follows u r within a second; learned, 0 for
    the book hull); GNSS measures N, E, U (SOG) and psi (COG).
    Thrust balances drag in steady state, so a weak propeller shows even on a straight line.

    Discretised over dt without the step-size limit of Euler (explicit Euler on the quadratic
    yaw damping diverges once |r| > m33 / (dt d_rr): 0.5 rad/s at 5 Hz, 0.1 rad/s at 1 Hz):
    surge by the exponential integrator of the drag linearised at U (exact for thrust held over
    dt when d_uu = 0, and its equilibrium is the exact one: d_u U + d_uu U^2 = T + b):
    with D = d_u + 2 d_uu |U|, E_u = exp(-D dt / m11) and g_u = (1 - E_u) / D,
    U+ = E_u U + g_u (d_uu |U| U + b + T), linear in T as the filter needs. Yaw by Strang
    splitting: half the moment's impulse c = dt l (T_port - T_stbd) / m33, then the exact solution of the damping alone,
    g(r) = E_r r / (1 + d_rr |r| h) with E_r = exp(-d dt / m33) and h = (1 - E_r) / d for the
    linear damping at this speed d = d_r + d_ruu U^2 (h -> dt / m33 as d -> 0; d may be negative on
    a learned hull), then the other half.
    Linear in u as the filter needs: r+ = g(r) + (1 + g'(r)) c / 2. A steady turn then settles
    within 3 % of the continuous equilibrium at 5 Hz and 16 % high at 1 Hz (adding the whole
    impulse after the damping was 17-27 % high at 5 Hz, 2-2.8x at 1 Hz). The course advances
    by the mean rate, psi+ = psi + dt (r + r+) / 2.
    """

    name = "otter"
    state_names = ("north_m", "east_m", "speed_mps", "course_rad", "rate_radps")
    input_names = ("thrust_port_n", "thrust_stbd_n")
    theta_names = ("port", "stbd")
    n_measured = 4
    angle_states = np.array([False, False, False, True, False])
    param_names = (
        "m11_kg", "m33_kgm2", "d_u_nspm", "d_r_nms", "d_rr_nms2", "lever_m",
        "surge_bias_n", "d_uu_ns2pm2", "d_ruu_ns3pm",
    )  # fmt: skip

    def __init__(self) -> None:
        self.default_params = self.params_row(OtterParams())

    def params_row(self, params) -> np.ndarray:
        """The hull columns for an OtterParams."""
        return np.array([getattr(params, name) for name in self.param_names])

    def entries(self, x, u, dt_s, hull, xp):
        north, east, speed, course, rate = x
        m11, m33, d_u, d_r, d_rr, lever, bias, d_uu, d_ruu = hull
        dt_cos, dt_sin = dt_s * xp.cos(course), dt_s * xp.sin(course)
        # surge: E_u and g_u depend on U through D = d_u + 2 d_uu |U| (dD/dU = 2 d_uu sign U),
        # and F_UU takes their slopes: dE_u/dD = -k E_u, dg_u/dD = (k E_u - g_u) / D, k = dt / m11
        k_u = dt_s / m11
        sign_u = xp.where(speed > 0.0, 1.0, xp.where(speed < 0.0, -1.0, 0.0))
        drag_slope = d_u + 2.0 * d_uu * abs(speed)  # D
        e_u = xp.exp(-drag_slope * k_u)
        g_u = -xp.expm1(-drag_slope * k_u) / drag_slope
        pushed = d_uu * abs(speed) * speed + bias + u[0] + u[1]
        d_slope = 2.0 * d_uu * sign_u
        f_uu = (
            e_u
            + (-k_u * e_u * speed + (k_u * e_u - g_u) / drag_slope * pushed) * d_slope
            + g_u * 2.0 * d_uu * abs(speed)
        )
        k_r = dt_s / m33
        d_lin = d_r + d_ruu * speed * speed  # the linear yaw damping at this speed
        a_r = d_lin * k_r
        e_r = xp.exp(-a_r)
        small = abs(a_r) < 1e-9
        h_r = xp.where(small, k_r, -xp.expm1(-a_r) / xp.where(small, 1.0, d_lin))
        denom = 1.0 + d_rr * abs(rate) * h_r
        damped = e_r * rate / denom  # g(r)
        slope = e_r / (denom * denom)  # g'(r)
        moment = dt_s * lever / m33
        yaw = 0.5 * (1.0 + slope) * moment  # the impulse, half before and half after the damping
        # B depends on r through g'(r): d(B u)/dr = (dyaw/dr)(u_port - u_stbd), with
        # g''(r) = -2 E_r d_rr h sign(r) / denom^3 (abs has no slope at 0: sign(0) = 0 there)
        sign = xp.where(rate > 0.0, 1.0, xp.where(rate < 0.0, -1.0, 0.0))
        torque = (-moment * e_r * d_rr * h_r * sign / (denom * denom * denom)) * (u[0] - u[1])
        # g and g' depend on U through d (dd/dU = 2 d_ruu U): dE_r/dd = -k E_r and
        # dh/dd = (k E_r - h) / d, whose limit -k^2 / 2 + k^3 d / 3 stands in where a_r is tiny
        tiny = abs(a_r) < 1e-4
        h_slope = xp.where(tiny, k_r * k_r * (a_r / 3.0 - 0.5), (k_r * e_r - h_r) / xp.where(tiny, 1.0, d_lin))
        denom_slope = d_rr * abs(rate) * h_slope
        damped_slope = -(k_r * e_r * rate + damped * denom_slope) / denom
        yaw_slope = -0.5 * moment * slope * (k_r + 2.0 * denom_slope / denom)
        rate_by_speed = (damped_slope + yaw_slope * (u[0] - u[1])) * 2.0 * d_ruu * speed
        fx = [
            north + speed * dt_cos,
            east + speed * dt_sin,
            e_u * speed + g_u * (d_uu * abs(speed) * speed + bias),
            course + 0.5 * dt_s * (rate + damped),
            damped,
        ]
        F = [
            [1.0, 0.0, dt_cos, -speed * dt_sin, 0.0],
            [0.0, 1.0, dt_sin, speed * dt_cos, 0.0],
            [0.0, 0.0, f_uu, 0.0, 0.0],
            [0.0, 0.0, 0.5 * dt_s * rate_by_speed, 1.0, 0.5 * dt_s * (1.0 + slope + torque)],
            [0.0, 0.0, rate_by_speed, 0.0, slope + torque],
        ]
        B = [[0.0, 0.0], [0.0, 0.0], [g_u, g_u], [0.5 * dt_s * yaw, -0.5 * dt_s * yaw], [yaw, -yaw]]
        return fx, F, B


MODELS = {"kinematic": KinematicModel, "otter": OtterModel}
