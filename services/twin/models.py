"""Process models for the AEKF (DESIGN 3.3), batched over V vessels.

A model is a small object whose ``transition(x, dt, hull)`` gives, at once (they share their
sines and cosines): f(x), its Jacobian F = df/dx and the input matrix B of
x+ = f(x) + B (I - diag theta) u. ``hull`` holds each vessel's model parameters (columns named
by ``param_names``; none for the kinematic model), so one bank serves hulls that differ.
The measured states come first, so C = [I_m 0] and the filter slices instead of multiplying by
C. The filter never knows which model it runs.
Arrays: x (V, n), u (V, p), dt (V,), hull (V, q); transition returns (V, n), (V, n, n), (V, n, p).
"""

from typing import Protocol

import numpy as np

from services.twin.otter_params import OtterParams


class Model(Protocol):
    name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    theta_names: tuple[str, ...]
    n_measured: int  # m: C = [I_m 0]
    angle_states: np.ndarray  # boolean (n,): states that are angles, kept in (-pi, pi]
    param_names: tuple[str, ...]
    default_params: np.ndarray  # (q,)

    def transition(self, x: np.ndarray, dt_s: np.ndarray, hull: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def measurement_matrix(model: Model) -> np.ndarray:
    """C as a dense matrix (m, n), for readers and tests; the filter slices instead."""
    return np.eye(len(model.state_names))[: model.n_measured]


def plant_step(model: Model, x, u, theta, dt_s, hull=None) -> np.ndarray:
    """x+ = f(x) + B (I - diag theta) u, the model used as a plant (stacked over V)."""
    hull = np.broadcast_to(model.default_params, (len(x), len(model.param_names))) if hull is None else hull
    fx, _, B = model.transition(x, dt_s, hull)
    return fx + (B @ ((1.0 - theta) * u)[:, :, None])[:, :, 0]


class KinematicModel:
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

    _B_UNIT = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    _EYE_FLAT = np.eye(4).ravel()
    _F_ENTRIES = np.array([2, 3, 6, 7])  # (0, 2), (0, 3), (1, 2), (1, 3) of the flattened 4 x 4

    def transition(self, x, dt_s, hull):
        speed, course = x[:, 2], x[:, 3]
        dt_cos, dt_sin = dt_s * np.cos(course), dt_s * np.sin(course)
        fx = x.copy()
        fx[:, 0] += speed * dt_cos
        fx[:, 1] += speed * dt_sin
        F = np.tile(self._EYE_FLAT, (len(x), 1))
        F[:, self._F_ENTRIES] = np.stack((dt_cos, -speed * dt_sin, dt_sin, speed * dt_cos), axis=1)
        return fx, F.reshape(-1, 4, 4), dt_s[:, None, None] * self._B_UNIT


class OtterModel:
    """Command-aware (DESIGN 3.3): x = (N, E, U, psi, r), u = (T_port, T_stbd) from the commanded
    shaft speeds, theta = (port loss, stbd loss). In continuous time

        U' = (T_port + T_stbd - d_u U + b) / m11,   psi' = r,
        r' = (l (T_port - T_stbd) - d_r r - d_rr |r| r) / m33,

    with b the learned surge bias (0 for the book hull); GNSS measures N, E, U (SOG) and psi (COG).
    Thrust balances drag in steady state, so a weak propeller shows even on a straight line.

    Discretised over dt without the step-size limit of Euler (explicit Euler on the quadratic
    yaw damping diverges once |r| > m33 / (dt d_rr): 0.5 rad/s at 5 Hz, 0.1 rad/s at 1 Hz):
    surge exactly for thrust held over dt, U+ = E_u U + (1 - E_u)(T + b) / d_u with
    E_u = exp(-d_u dt / m11); yaw by Strang splitting: half the moment's impulse
    c = dt l (T_port - T_stbd) / m33, then the exact solution of the damping alone,
    g(r) = E_r r / (1 + d_rr |r| h) with E_r = exp(-d_r dt / m33) and h = (1 - E_r) / d_r
    (-> dt / m33 as d_r -> 0; d_r may be negative on a learned hull), then the other half.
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
    param_names = ("m11_kg", "m33_kgm2", "d_u_nspm", "d_r_nms", "d_rr_nms2", "lever_m", "surge_bias_n")

    def __init__(self) -> None:
        self.default_params = self.params_row(OtterParams())

    def params_row(self, params) -> np.ndarray:
        """The hull columns for an OtterParams."""
        return np.array([getattr(params, name) for name in self.param_names])

    def transition(self, x, dt_s, hull):
        m11, m33, d_u, d_r, d_rr, lever, bias = hull.T
        speed, course, rate = x[:, 2], x[:, 3], x[:, 4]
        dt_cos, dt_sin = dt_s * np.cos(course), dt_s * np.sin(course)
        e_u = np.exp(-d_u * dt_s / m11)
        g_u = -np.expm1(-d_u * dt_s / m11) / d_u  # (1 - E_u) / d_u
        a_r = d_r * dt_s / m33
        e_r = np.exp(-a_r)
        small = np.abs(a_r) < 1e-9
        h_r = np.where(small, dt_s / m33, -np.expm1(-a_r) / np.where(small, 1.0, d_r))
        denom = 1.0 + d_rr * np.abs(rate) * h_r
        damped = e_r * rate / denom  # g(r)
        slope = e_r / denom**2  # g'(r)
        fx = x.copy()
        fx[:, 0] += speed * dt_cos
        fx[:, 1] += speed * dt_sin
        fx[:, 2] = e_u * speed + g_u * bias
        fx[:, 3] += 0.5 * dt_s * (rate + damped)
        fx[:, 4] = damped
        F = np.tile(np.eye(5).ravel(), (len(x), 1))
        F[:, self._F_ENTRIES] = np.stack(
            (dt_cos, -speed * dt_sin, dt_sin, speed * dt_cos, e_u, 0.5 * dt_s * (1.0 + slope), slope), axis=1
        )
        B = np.zeros((len(x), 5, 2))
        B[:, 2, :] = g_u[:, None]
        yaw = 0.5 * (1.0 + slope) * dt_s * lever / m33  # the impulse, half before and half after the damping
        B[:, 4, 0], B[:, 4, 1] = yaw, -yaw
        B[:, 3, :] = 0.5 * dt_s[:, None] * B[:, 4, :]
        return fx, F.reshape(-1, 5, 5), B

    # (0,2) (0,3) (1,2) (1,3) (2,2) (3,4) (4,4) of the flattened 5 x 5
    _F_ENTRIES = np.array([2, 3, 7, 8, 12, 19, 24])


MODELS = {"kinematic": KinematicModel, "otter": OtterModel}
