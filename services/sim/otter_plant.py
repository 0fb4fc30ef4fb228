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

import functools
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


_CROSS = (np.array([1, 0, 0]), np.array([2, 2, 1]))  # the Coriolis products v r, u r, u v
_RK4_WEIGHTS = np.array([1.0, 2.0, 2.0, 1.0])[:, None, None] / 6.0


class Plant:
    """The dynamics of V Otters, one OtterPlantParams and one Current each, on states (8, V).
    The body-frame accelerations are linear in the terms (u, v, r, |u|u, |v|v, |r|r, v r, u r,
    u v, T_port + T_stbd, T_port - T_stbd, X, Y, N): one coefficient matrix (3, 14) per vessel,
    so a step costs the same few numpy operations for one vessel or a hundred (their overhead,
    not the arithmetic, is the cost on arrays this small). Summed over the outer axis, not by
    matmul or along the inner axis (pairwise, for one vessel): a vessel's arithmetic is then the
    same in any batch, and equal thrusts give exactly no yaw (the open-loop hull is directionally
    unstable: a rounding error would grow)."""

    def __init__(self, params: list[OtterPlantParams], currents: list[Current]) -> None:
        p = stacked(params)
        h = p.hull
        self.hull = h  # stacked: the autopilot's too, as on the real vessel (it knows the hull)
        zero = np.zeros_like(h.m11_kg)
        surge = (-h.d_u_nspm, zero, zero, -p.d_uu_ns2pm2, zero, zero, p.m22_kg, zero, zero, 1.0, zero, 1.0, zero, zero)
        sway = (zero, -p.d_v_nspm, zero, zero, -p.d_vv_ns2pm2, zero, zero, -h.m11_kg, zero, zero, zero, zero, 1.0, zero)
        yaw = (zero, zero, -h.d_r_nms, zero, zero, -h.d_rr_nms2, zero, zero, h.m11_kg - p.m22_kg)
        yaw += (zero, h.lever_m, zero, zero, 1.0)
        rows = [
            np.array([c + zero for c in row]) / m
            for row, m in zip((surge, sway, yaw), (h.m11_kg, p.m22_kg, h.m33_kgm2))
        ]
        self._terms = np.ascontiguousarray(np.array(rows).transpose(1, 0, 2))  # (14, 3, V)
        # thrust_n's law, k = k_fwd for n >= 0 and k_rev below, as k_mid n|n| + k_half n^2 (the
        # same: sign(n) n|n| = n^2), without np.where's cost on small arrays
        self._k_mid, self._k_half = 0.5 * (h.k_fwd + h.k_rev), 0.5 * (h.k_fwd - h.k_rev)
        self._shaft_rate = 1.0 / h.shaft_tau_s
        self._current_n, self._current_e = (np.array(c) for c in zip(*(c.north_east_mps for c in currents)))

    def _dynamics(self, x, n_cmd, k_mid, k_half, force_n):
        """d/dt of x = (psi, u, v, r, n_port, n_stbd) (6, V): nothing here depends on the position."""
        nu, shafts = x[1:4], x[4:6]
        squared = x[1:6] * np.abs(x[1:6])  # |u| u, |v| v, |r| r, n_p |n_p|, n_s |n_s|
        t_p, t_s = k_mid * squared[3:5] + k_half * (shafts * shafts)
        terms = (nu, squared[0:3], nu[_CROSS[0]] * nu[_CROSS[1]], [t_p + t_s, t_p - t_s])
        terms = np.concatenate(terms + (() if force_n is None else (force_n,)))
        d_nu = (self._terms[: len(terms)] * terms[:, None]).sum(axis=0)  # term by term, as in any batch
        return np.concatenate((x[3:4], d_nu, (n_cmd - shafts) * self._shaft_rate))

    def _thrust_gains(self, losses):
        """(k_mid, k_half) of each propeller, (2, V), after its losses."""
        gains = 1.0 - losses
        return gains * self._k_mid, gains * self._k_half

    def derivatives(self, s, n_cmd, losses, force_n=None):
        """ds/dt for states s, shaft commands (2, V) rad/s, losses (2, V) and the sea's forces
        (X N, Y N, N N m) (3, V) in the body frame (None: none)."""
        return np.concatenate(
            (self.ground_velocity(s), self._dynamics(s[2:8], n_cmd, *self._thrust_gains(losses), force_n))
        )

    def step(self, s, n_cmd, losses, dt_s: float, force_n=None):
        """One RK4 step of the whole state with the commands, losses and sea forces held over dt.
        The position (N, E) feeds nothing back, so its four stages are evaluated together once
        the others' are known: the same RK4, fewer numpy calls."""
        gains = self._thrust_gains(losses)
        x = s[2:8]
        k1 = self._dynamics(x, n_cmd, *gains, force_n)
        x2 = x + 0.5 * dt_s * k1
        k2 = self._dynamics(x2, n_cmd, *gains, force_n)
        x3 = x + 0.5 * dt_s * k2
        k3 = self._dynamics(x3, n_cmd, *gains, force_n)
        x4 = x + dt_s * k3
        k4 = self._dynamics(x4, n_cmd, *gains, force_n)
        stages = np.array((x, x2, x3, x4))  # (4, 6, V)
        c, si = np.cos(stages[:, 0]), np.sin(stages[:, 0])
        u, v = stages[:, 1], stages[:, 2]
        north, east = c * u - si * v + self._current_n, si * u + c * v + self._current_e
        rates = np.concatenate((np.stack((north, east), axis=1), np.array((k1, k2, k3, k4))), axis=1)  # (4, 8, V)
        return s + (_RK4_WEIGHTS * dt_s * rates).sum(axis=0)  # over the outer axis: as in any batch

    def ground_velocity(self, s, vessels=slice(None)):
        """(north, east) velocity over ground (2, V), m/s, of the states s of these vessels:
        R(psi) nu_r + v_c."""
        c, si = np.cos(s[2]), np.sin(s[2])
        return np.array(
            (c * s[3] - si * s[4] + self._current_n[vessels], si * s[3] + c * s[4] + self._current_e[vessels])
        )


def _one(s, n_cmd, losses, force_n):
    """One vessel's arguments as a fleet of one's."""
    column = [np.asarray(a, dtype=float)[:, None] for a in (s, n_cmd, losses)]
    return (*column, None if force_n is None else np.asarray(force_n, dtype=float)[:, None])


@functools.lru_cache(maxsize=16)
def _plant(p: OtterPlantParams, current: Current) -> Plant:
    """One vessel's Plant (it holds only coefficients), kept for the next call: a loop of
    rk4_step would otherwise spend most of its time building it."""
    return Plant([p], [current])


def derivatives(s, n_cmd, losses, p: OtterPlantParams, current: Current, force_n=None):
    """ds/dt of one vessel: state (8,), commands and losses (port, stbd), sea forces (3,) or None."""
    return _plant(p, current).derivatives(*_one(s, n_cmd, losses, force_n))[:, 0]


def rk4_step(s, n_cmd, losses, p: OtterPlantParams, current: Current, dt_s: float, force_n=None):
    """One vessel's RK4 step (see Plant.step)."""
    s, n_cmd, losses, force_n = _one(s, n_cmd, losses, force_n)
    return _plant(p, current).step(s, n_cmd, losses, dt_s, force_n)[:, 0]
