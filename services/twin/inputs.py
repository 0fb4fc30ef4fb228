"""Inputs u = (a, r) derived from GNSS alone (paper eqs 5-8, DESIGN 3.2).

When a vessel sends no propulsion commands, the kinematic model is driven by the surge
acceleration a and the course rate r that the fixes themselves imply: a non-uniform
second-order backward difference of speed and (unwrapped) course over the last three fixes,
saturated, then smoothed by first-order low-pass filters. The functions broadcast over
numpy arrays (``xp`` = SCALAR runs them on floats, as ``GnssInputEstimator`` does for the one
vessel whose history it holds).
"""

import math
from dataclasses import dataclass

import numpy as np

from services.twin.straightline import SCALAR, VECTOR

TAU = 2.0 * math.pi


def wrap_pi(angle_rad, xp=VECTOR):
    """Wrap into (-pi, pi]; ``xp`` as in services.twin.straightline (the AEKF traces this)."""
    # angle + 2 pi k with k = floor((pi - angle) / 2 pi); floor, because np.remainder is ~100x
    # slower. Rounding can land a hair outside [-pi, pi], or on -pi: clip, then -pi is pi.
    wrapped = xp.clip(angle_rad + TAU * xp.floor((np.pi - angle_rad) / TAU), -np.pi, np.pi)
    return xp.where(wrapped <= -np.pi, np.pi, wrapped)


def unwrap_next_rad(previous_rad, angle_rad, xp=VECTOR):
    """The representative of ``angle_rad`` nearest to ``previous_rad`` (COG wraps at 360 deg)."""
    return previous_rad + wrap_pi(angle_rad - previous_rad, xp)


def backward_difference_2(v_m, v_m1, v_m2, d1_s, d2_s):
    """Eqs 7-8: derivative at t_m from three samples with d1 = t_m - t_m-1, d2 = t_m-1 - t_m-2.

    alpha = (d1 + d2)^2 / d1^2;  dv = ((1 - alpha) v_m + alpha v_m-1 - v_m-2) / ((1 - alpha) d1 + d2).
    Exact for any quadratic in t; reduces to (3 v_m - 4 v_m-1 + v_m-2) / (2 d) when d1 = d2 = d.
    """
    alpha = (d1_s + d2_s) ** 2 / d1_s**2
    return ((1.0 - alpha) * v_m + alpha * v_m1 - v_m2) / ((1.0 - alpha) * d1_s + d2_s)


def saturate(value, limit, xp=VECTOR):
    """Clip to [-limit, limit]."""
    return xp.clip(value, -limit, limit)


def lowpass_step(y_prev, x, dt_s, tau_s, xp=VECTOR):
    """Eqs 5-6, y' = (x - y) / tau, discretised exactly for x held over dt (zero-order hold)."""
    return y_prev + (1.0 - xp.exp(-dt_s / tau_s)) * (x - y_prev)


@dataclass(frozen=True, slots=True)
class InputConfig:
    tau_a_s: float = 2.0  # low-pass time constant of the acceleration input (0.5 s let 5 Hz noise through)
    tau_r_s: float = 2.0  # low-pass time constant of the course-rate input
    a_max_mps2: float = 4.0
    r_max_radps: float = 1.5
    min_speed_mps: float = 0.2  # below this COG is meaningless: course is held
    max_gap_s: float = 5.0  # a longer gap restarts the estimator instead of differencing across it

    def __post_init__(self) -> None:
        for name in ("tau_a_s", "tau_r_s", "a_max_mps2", "r_max_radps", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (math.isfinite(self.min_speed_mps) and self.min_speed_mps >= 0.0):
            raise ValueError(f"min_speed_mps must be finite and >= 0, got {self.min_speed_mps}")


@dataclass(frozen=True, slots=True)
class GnssInputs:
    a_mps2: float
    r_radps: float
    course_rad: float  # unwrapped course actually used (held at low speed)
    n_history: int  # fixes in the current history (1 after a start or a gap restart)
    low_speed: bool  # course held because speed < min_speed: no course excitation
    restarted: bool  # this fix started a new history (first fix or gap)


class GnssInputEstimator:
    """One vessel's input estimator: feed fixes in time order, get the filtered (a, r)."""

    def __init__(self, config: InputConfig = InputConfig()) -> None:
        self.config = config
        self._t: list[float] = []  # last three fix times, oldest first
        self._speed: list[float] = []
        self._course: list[float] = []  # unwrapped course, rad
        self._a = 0.0
        self._r = 0.0
        self._course_held = False  # the course history comes from a low-speed (meaningless) COG

    def update(self, t_s: float, sog_mps: float, cog_rad: float) -> GnssInputs:
        """Add a fix. Raises ValueError on non-finite values or a time not after the last fix."""
        if not (math.isfinite(t_s) and math.isfinite(sog_mps) and math.isfinite(cog_rad)):
            raise ValueError("non-finite fix")
        cfg = self.config
        restarted = not self._t or t_s - self._t[-1] > cfg.max_gap_s
        if not restarted and t_s <= self._t[-1]:
            raise ValueError(f"fix time {t_s} is not after the previous fix {self._t[-1]}")
        low_speed = sog_mps < cfg.min_speed_mps
        if restarted:
            self._t, self._speed, self._course = [], [], []
            self._a = self._r = 0.0
            course = wrap_pi(cog_rad, SCALAR)
        elif low_speed:
            course = self._course[-1]
        elif self._course_held:  # moving off: the held course was never real, so differencing
            course = wrap_pi(cog_rad, SCALAR)  # against it would invent a turn; restart from here
            self._course = [course] * len(self._course)
        else:
            course = unwrap_next_rad(self._course[-1], cog_rad, SCALAR)
        self._course_held = low_speed
        self._t = (self._t + [t_s])[-3:]
        self._speed = (self._speed + [sog_mps])[-3:]
        self._course = (self._course + [course])[-3:]

        if len(self._t) >= 2:
            dt = self._t[-1] - self._t[-2]
            a_c, r_c = self._raw_derivatives()
            a_c = saturate(a_c, cfg.a_max_mps2, SCALAR)
            r_c = saturate(r_c, cfg.r_max_radps, SCALAR)
            self._a = lowpass_step(self._a, a_c, dt, cfg.tau_a_s, SCALAR)
            self._r = lowpass_step(self._r, r_c, dt, cfg.tau_r_s, SCALAR)
        return GnssInputs(self._a, self._r, course, len(self._t), low_speed, restarted)

    def _raw_derivatives(self) -> tuple[float, float]:
        t, v, c = self._t, self._speed, self._course
        if len(t) == 2:  # two fixes: first-order difference until a third arrives
            d = t[1] - t[0]
            return (v[1] - v[0]) / d, (c[1] - c[0]) / d
        d1, d2 = t[2] - t[1], t[1] - t[0]
        return (
            backward_difference_2(v[2], v[1], v[0], d1, d2),
            backward_difference_2(c[2], c[1], c[0], d1, d2),
        )
