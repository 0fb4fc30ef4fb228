"""The Otter's own guidance and control, as on the real vessel (it knows nothing of faults, so
its integrators compensate a weak propeller the way the sea trials' autopilot did).

- LOS path following of waypoints (Fossen): chi_d = pi_k - atan(e / Delta).
- Heading autopilot: a second-order reference model psi_d'' = w^2 (chi_d - psi_d) - 2 z w psi_d'
  with a rate limit, and PID with feed-forward N = m33 r_d' + d_r r_d + Kp e + Ki int e + Kd e'.
- Speed: PI with drag feed-forward, X = d_u U_d + Kp e + Ki int e, the set-point per leg.
- Allocation of (X, N) to two shaft-speed commands through the inverse thrust law.
Every quantity is an array (V,) over a fleet of vessels stepped together; the hull parameters
are OtterParams or their ``stacked`` arrays (services/sim/otter_plant.py).
"""

from dataclasses import dataclass, field

import numpy as np

from services.twin.otter_params import OtterParams
from services.twin.thrust import allocate, shaft_speed_for_thrust


def _wrap_pi(angle_rad):
    """Into [-pi, pi): services.twin.angles.wrap_pi's job at a third of its cost on small arrays
    (it runs twice every step of every run)."""
    return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi


def _limit(value, bound: float):
    """Clipped to [-bound, bound]; np.clip costs ~5x more on small arrays."""
    return np.minimum(np.maximum(value, -bound), bound)


class LineOfSight:
    """Follows the legs between waypoints (north_m, east_m), a path per vessel; past the last leg
    a vessel keeps its line."""

    def __init__(self, *paths: list[tuple[float, float]], lookahead_m: float = 10.0, accept_m: float = 5.0) -> None:
        if not paths or min(len(p) for p in paths) < 2:
            raise ValueError("a path needs at least two waypoints")
        width = max(len(p) for p in paths)
        # padded with each path's last point, never reached: a vessel stops at its last leg
        self.points = np.array([list(p) + [p[-1]] * (width - len(p)) for p in paths], dtype=float)
        self.last_leg = np.array([len(p) - 2 for p in paths])
        self.lookahead_m, self.accept_m = lookahead_m, accept_m
        self.leg = np.zeros(len(paths), dtype=int)
        self._load()

    def _load(self) -> None:
        """The current legs' geometry, kept until a vessel switches."""
        rows = np.arange(len(self.leg))
        start, end = self.points[rows, self.leg], self.points[rows, self.leg + 1]
        delta = end - start
        self._start_n, self._start_e = start[:, 0], start[:, 1]
        self.path_angle = np.arctan2(delta[:, 1], delta[:, 0])
        self._cos, self._sin = np.cos(self.path_angle), np.sin(self.path_angle)
        self._switch_at_m = np.hypot(delta[:, 0], delta[:, 1]) - self.accept_m

    def course(self, north, east):
        """(desired course, cross-track error), rad and m."""
        while True:
            d_north, d_east = north - self._start_n, east - self._start_e
            along = d_north * self._cos + d_east * self._sin
            switch = (along >= self._switch_at_m) & (self.leg < self.last_leg)
            if not switch.any():
                break
            self.leg = self.leg + switch
            self._load()
        cross = d_east * self._cos - d_north * self._sin
        return self.path_angle - np.arctan(cross / self.lookahead_m), cross


@dataclass
class HeadingAutopilot:
    params: OtterParams
    omega_radps: float = 0.4  # reference model bandwidth
    zeta: float = 1.0
    r_max_radps: float = 0.3
    kp: float = 42.65  # m33 w_c^2 with w_c = 1 rad/s
    kd: float = 42.65  # 2 z w_c m33 - d_r
    ki: float = 4.0
    psi_d: np.ndarray | None = None
    r_d: np.ndarray | float = 0.0
    integral: np.ndarray | float = 0.0

    def moment(self, chi_d, psi, r, dt_s: float):
        if self.psi_d is None:
            self.psi_d = np.array(psi, dtype=float)
        # reference model, on the unwrapped desired heading
        target = self.psi_d + _wrap_pi(chi_d - self.psi_d)
        a_d = self.omega_radps**2 * (target - self.psi_d) - 2.0 * self.zeta * self.omega_radps * self.r_d
        self.r_d = _limit(self.r_d + dt_s * a_d, self.r_max_radps)
        self.psi_d = self.psi_d + dt_s * self.r_d
        error = _wrap_pi(self.psi_d - psi)
        self.integral = _limit(self.integral + dt_s * error, 2.0)
        p = self.params
        return (
            p.m33_kgm2 * a_d
            + p.d_r_nms * self.r_d
            + self.kp * error
            + self.ki * self.integral
            + self.kd * (self.r_d - r)
        )


@dataclass
class SpeedController:
    params: OtterParams
    kp: float = 120.0
    ki: float = 30.0
    integral: np.ndarray | float = 0.0

    def force(self, speed_d, speed, dt_s: float):
        error = speed_d - speed
        self.integral = _limit(self.integral + dt_s * error, 4.0)
        return self.params.d_u_nspm * speed_d + self.kp * error + self.ki * self.integral


@dataclass
class OtterAutopilot:
    """Path, heading and speed control: states in, shaft-speed commands (2, V) rad/s out. Leg i of
    vessel v runs at leg_speeds_mps[v][i % len(leg_speeds_mps[v])]."""

    params: OtterParams
    path: LineOfSight
    leg_speeds_mps: list[tuple[float, ...]]
    heading: HeadingAutopilot = field(init=False)
    speed: SpeedController = field(init=False)
    _speeds: np.ndarray = field(init=False)
    _counts: np.ndarray = field(init=False)
    _speed_of_leg: np.ndarray | None = field(init=False, default=None)
    _speed_d: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.heading = HeadingAutopilot(self.params)
        self.speed = SpeedController(self.params)
        width = max(len(s) for s in self.leg_speeds_mps)
        self._speeds = np.array([list(s) + [0.0] * (width - len(s)) for s in self.leg_speeds_mps], dtype=float)
        self._counts = np.array([len(s) for s in self.leg_speeds_mps])

    def speed_setpoint(self):
        """Each vessel's speed set-point on its current leg, m/s."""
        if self._speed_of_leg is not self.path.leg:  # a new array when a vessel switches leg
            self._speed_of_leg = self.path.leg
            self._speed_d = self._speeds[np.arange(len(self._counts)), self.path.leg % self._counts]
        return self._speed_d

    def command(self, north, east, psi, u, r, dt_s: float):
        chi_d, _ = self.path.course(north, east)
        x = self.speed.force(self.speed_setpoint(), u, dt_s)
        n = self.heading.moment(chi_d, psi, r, dt_s)
        p = self.params
        return shaft_speed_for_thrust(np.array(allocate(x, n, p.lever_m)), p.k_fwd, p.k_rev, p.n_max_radps)
