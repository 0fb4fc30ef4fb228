"""Process models for the AEKF (DESIGN 3.3), batched over V vessels.

A model is a small object whose ``transition(x, dt)`` gives, at once (they share their sines
and cosines): f(x), its Jacobian F = df/dx and the input matrix B of
x+ = f(x) + B (I - diag theta) u. The measured states come first, so C = [I_m 0] and the
filter slices instead of multiplying by C. The filter never knows which model it runs.
Arrays: x (V, n), u (V, p), dt (V,); transition returns (V, n), (V, n, n), (V, n, p).
"""

from typing import Protocol

import numpy as np


class Model(Protocol):
    name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    theta_names: tuple[str, ...]
    n_measured: int  # m: C = [I_m 0]
    angle_states: np.ndarray  # boolean (n,): states that are angles, kept in (-pi, pi]

    def transition(self, x: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def measurement_matrix(model: Model) -> np.ndarray:
    """C as a dense matrix (m, n), for readers and tests; the filter slices instead."""
    return np.eye(len(model.state_names))[: model.n_measured]


def plant_step(model: Model, x: np.ndarray, u: np.ndarray, theta: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """x+ = f(x) + B (I - diag theta) u, the model used as a plant (stacked over V)."""
    fx, _, B = model.transition(x, dt_s)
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

    _B_UNIT = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    _EYE_FLAT = np.eye(4).ravel()
    _F_ENTRIES = np.array([2, 3, 6, 7])  # (0, 2), (0, 3), (1, 2), (1, 3) of the flattened 4 x 4

    def transition(self, x, dt_s):
        speed, course = x[:, 2], x[:, 3]
        dt_cos, dt_sin = dt_s * np.cos(course), dt_s * np.sin(course)
        fx = x.copy()
        fx[:, 0] += speed * dt_cos
        fx[:, 1] += speed * dt_sin
        F = np.tile(self._EYE_FLAT, (len(x), 1))
        F[:, self._F_ENTRIES] = np.stack((dt_cos, -speed * dt_sin, dt_sin, speed * dt_cos), axis=1)
        return fx, F.reshape(-1, 4, 4), dt_s[:, None, None] * self._B_UNIT


MODELS = {"kinematic": KinematicModel}
