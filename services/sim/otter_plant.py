"""3-DOF Otter plant (surge, sway, yaw) for the simulator, integrated with RK4.

M nu_r' + C(nu_r) nu_r + D(nu_r) nu_r = tau + tau_ext, with nu_r = nu - nu_c the velocity through
the water (a constant current nu_c in NED), M = diag(m11, m22, m33) and, for a diagonal M,
    C(nu) nu = (-m22 v r,  m11 u r,  (m22 - m11) u v)
    D(nu) nu = (d_u u + d_uu |u| u,  d_v v + d_vv |v| v,  d_r r + d_rr |r| r)
tau = (T_port + T_stbd, 0, l (T_port - T_stbd)), each thrust (1 - loss) k n|n| from a shaft
speed that lags its command (first order); tau_ext = (X, Y, N) the sea's (services/sim/sea.py).
eta' = R(psi) nu_r + v_c. State s = (N, E, psi, u_r, v_r, r, n_port, n_stbd): an array (8,) for
one vessel or (8, V) for a fleet, whose parameters are then ``stacked`` arrays (V,).
"""

import math
from dataclasses import dataclass
from types import SimpleNamespace

import msgspec
import numpy as np

from services.twin.otter_params import OtterParams


class OtterPlantParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    hull: OtterParams = OtterParams()
    m22_kg: float = 162.5  # sway mass incl. added mass (Y_vdot = -1.5 x 55 kg)
    d_v_nspm: float = 162.5  # linear sway damping (sway time constant 1 s)
    d_vv_ns2pm2: float = 133.0  # cross-flow drag, 0.5 rho Cd L T with Cd 1, T 0.13 m
    # quadratic surge drag: 0 is the twin's linear hull; a real one has ~15-25 (the evaluation's)
    d_uu_ns2pm2: float = 0.0


@dataclass(frozen=True, slots=True)
class Current:
    speed_mps: float = 0.0
    towards_deg: float = 0.0  # the direction the water flows to, from north

    @property
    def north_east_mps(self) -> tuple[float, float]:
        angle = math.radians(self.towards_deg)
        return self.speed_mps * math.cos(angle), self.speed_mps * math.sin(angle)


def stacked(structs: list[msgspec.Struct]) -> SimpleNamespace:
    """V parameter Structs as one with an array (V,) per field (nested Structs likewise)."""
    out = SimpleNamespace()
    for name in structs[0].__struct_fields__:
        values = [getattr(s, name) for s in structs]
        setattr(out, name, stacked(values) if isinstance(values[0], msgspec.Struct) else np.array(values, float))
    return out


_CROSS = ([1, 0, 0], [2, 2, 1])  # the Coriolis products v r, u r, u v


class Plant:
    """The dynamics of V Otters, one OtterPlantParams and one Current each, on states (8, V):
    the equations above as coefficient arrays (3, V) per term, so a step costs the same number
    of numpy operations for one vessel or a hundred."""

    def __init__(self, params: list[OtterPlantParams], currents: list[Current]) -> None:
        p = stacked(params)
        h = p.hull
        m = np.array([h.m11_kg, p.m22_kg, h.m33_kgm2])
        self.hull = h
        self._linear = -np.array([h.d_u_nspm, p.d_v_nspm, h.d_r_nms]) / m
        self._quadratic = -np.array([p.d_uu_ns2pm2, p.d_vv_ns2pm2, h.d_rr_nms2]) / m
        self._coriolis = np.array([p.m22_kg, -h.m11_kg, h.m11_kg - p.m22_kg]) / m
        self._thrust_sum, self._thrust_diff = 1.0 / h.m11_kg, h.lever_m / h.m33_kgm2
        self._force = 1.0 / m
        self._shaft_rate = 1.0 / h.shaft_tau_s
        self._current = [np.array(c) for c in zip(*(c.north_east_mps for c in currents))]

    def derivatives(self, s, n_cmd, losses, force_n=None):
        """ds/dt for states s, shaft commands (2, V) rad/s, losses (2, V) and the sea's forces
        (X N, Y N, N N m) (3, V) in the body frame (None: none)."""
        nu, shafts = s[3:6], s[6:8]
        squared = s[3:8] * np.abs(s[3:8])  # |u| u, |v| v, |r| r, n_p |n_p|, n_s |n_s|
        # thrust_n's law (services/twin/thrust.py) on the n|n| above
        t_p, t_s = (1.0 - losses) * np.where(shafts >= 0.0, self.hull.k_fwd, self.hull.k_rev) * squared[3:5]
        d_nu = self._linear * nu + self._quadratic * squared[0:3] + self._coriolis * (nu[_CROSS[0]] * nu[_CROSS[1]])
        d_nu[0] += self._thrust_sum * (t_p + t_s)
        d_nu[2] += self._thrust_diff * (t_p - t_s)
        if force_n is not None:
            d_nu += self._force * force_n
        out = np.empty_like(s)
        out[0:2] = self.ground_velocity(s)
        out[2] = s[5]
        out[3:6] = d_nu
        out[6:8] = (n_cmd - shafts) * self._shaft_rate
        return out

    def step(self, s, n_cmd, losses, dt_s: float, force_n=None):
        """One RK4 step with the commands, losses and sea forces held over dt."""
        k1 = self.derivatives(s, n_cmd, losses, force_n)
        k2 = self.derivatives(s + 0.5 * dt_s * k1, n_cmd, losses, force_n)
        k3 = self.derivatives(s + 0.5 * dt_s * k2, n_cmd, losses, force_n)
        k4 = self.derivatives(s + dt_s * k3, n_cmd, losses, force_n)
        return s + dt_s / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)

    def ground_velocity(self, s):
        """(north, east) velocity over ground (2, V), m/s: R(psi) nu_r + v_c."""
        c, si = np.cos(s[2]), np.sin(s[2])
        u, v = s[3], s[4]
        return np.array((c * u - si * v + self._current[0], si * u + c * v + self._current[1]))


def _one(s, n_cmd, losses, force_n):
    """One vessel's arguments as a fleet of one's."""
    column = [np.asarray(a, dtype=float)[:, None] for a in (s, n_cmd, losses)]
    return (*column, None if force_n is None else np.asarray(force_n, dtype=float)[:, None])


def derivatives(s, n_cmd, losses, p: OtterPlantParams, current: Current, force_n=None):
    """ds/dt of one vessel: state (8,), commands and losses (port, stbd), sea forces (3,) or None."""
    return Plant([p], [current]).derivatives(*_one(s, n_cmd, losses, force_n))[:, 0]


def rk4_step(s, n_cmd, losses, p: OtterPlantParams, current: Current, dt_s: float, force_n=None):
    """One vessel's RK4 step (see Plant.step)."""
    s, n_cmd, losses, force_n = _one(s, n_cmd, losses, force_n)
    return Plant([p], [current]).step(s, n_cmd, losses, dt_s, force_n)[:, 0]
