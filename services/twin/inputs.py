"""Inputs u = (a, r) derived from GNSS alone (paper eqs 5-8, DESIGN 3.2).

When a vessel sends no propulsion commands, the kinematic model is driven by the surge
acceleration a and the course rate r that the fixes themselves imply: a non-uniform
second-order backward difference of speed and (unwrapped) course over the last three fixes,
saturated, then smoothed by first-order low-pass filters. The formulas take floats or numpy
arrays; ``update_inputs`` steps the histories of many vessels, held as columns, in one compiled
loop (numba), and ``GnssInputEstimator`` is one vessel's.
"""

import math
from dataclasses import dataclass

import numba
import numpy as np

from services.twin.angles import unwrap_next_rad, wrap_pi_one
from services.twin.columns import Columns
from services.twin.compiled import contiguous
from services.twin.straightline import VECTOR


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def lowpass_step(y_prev, x, dt_s, tau_s):
    """Eqs 5-6, y' = (x - y) / tau, discretised exactly for x held over dt (zero-order hold)."""
    return y_prev + (1.0 - np.exp(-dt_s / tau_s)) * (x - y_prev)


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


def input_columns(capacity: int = 1) -> Columns:
    """Each vessel's input history: its last three fix times, speeds and unwrapped courses
    (oldest first; ``n`` of them belong to the current history), the filtered (a, r) and
    whether the course is held (it comes from a low-speed, meaningless COG)."""
    return Columns(
        capacity,
        t=(np.nan, float, 3),
        speed=(0.0, float, 3),
        course=(0.0, float, 3),
        n=(0, np.int64),
        a=(0.0, float),
        r=(0.0, float),
        held=(False, bool),
    )


def update_inputs(cols: Columns, rows: np.ndarray, t_s, sog_mps, cog_rad, cfg: InputConfig, clear=None):
    """Add a fix a row, in row order (a vessel may have several, each after its last), and
    return (a, r, course_rad, low_speed, restarted) per row, all arrays. Where ``clear``, the
    vessel's history starts over at the fix (its clock moved back)."""
    k = len(rows)
    a, r, course = np.empty(k), np.empty(k), np.empty(k)
    low_speed, restarted = np.empty(k, bool), np.empty(k, bool)
    floats = (contiguous(v) for v in (t_s, sog_mps, cog_rad))
    limits = (cfg.max_gap_s, cfg.min_speed_mps, cfg.a_max_mps2, cfg.r_max_radps, cfg.tau_a_s, cfg.tau_r_s)
    _update_rows(
        *(cols.t, cols.speed, cols.course, cols.n, cols.a, cols.r, cols.held),
        contiguous(rows, np.intp),
        np.zeros(k, bool) if clear is None else contiguous(clear, bool),
        *floats,
        *limits,
        *(a, r, course, low_speed, restarted),
    )
    return a, r, course, low_speed, restarted


@numba.njit(cache=True, error_model="numpy")
def _update_rows(
    t,
    speed,
    course,
    n,
    a,
    r,
    held,
    rows,
    clear,
    t_s,
    sog,
    cog,
    max_gap_s,
    min_speed,
    a_max,
    r_max,
    tau_a,
    tau_r,
    a_out,
    r_out,
    course_out,
    low_out,
    restarted_out,
):
    """update_inputs' loop: each row's history shifts by one fix."""
    for i in range(rows.shape[0]):
        row = rows[i]
        if clear[i]:
            n[row], held[row] = 0, False
        restarted = n[row] == 0 or t_s[i] - t[row, 2] > max_gap_s
        low = sog[i] < min_speed
        # moving off a held course: it was never real, so differencing against it would invent
        # a turn; the history restarts from this course, as after a gap
        fresh = restarted or (held[row] and not low)
        if fresh:
            c = wrap_pi_one(cog[i])
        elif low:
            c = course[row, 2]
        else:
            c = unwrap_next_rad(course[row, 2], cog[i])
        if fresh and not restarted:
            course[row, 0] = course[row, 1] = course[row, 2] = c
        for j in range(2):
            t[row, j], speed[row, j], course[row, j] = t[row, j + 1], speed[row, j + 1], course[row, j + 1]
        t[row, 2], speed[row, 2], course[row, 2] = t_s[i], sog[i], c
        n[row] = 1 if restarted else min(n[row] + 1, 3)
        if restarted:
            a[row], r[row] = 0.0, 0.0
        elif n[row] >= 2:
            d1, d2 = t[row, 2] - t[row, 1], t[row, 1] - t[row, 0]
            if n[row] == 3:  # eqs 7-8 over three fixes, a first-order difference over two
                a_c = backward_difference_2(speed[row, 2], speed[row, 1], speed[row, 0], d1, d2)
                r_c = backward_difference_2(course[row, 2], course[row, 1], course[row, 0], d1, d2)
            else:
                a_c, r_c = (speed[row, 2] - speed[row, 1]) / d1, (course[row, 2] - course[row, 1]) / d1
            a[row] = lowpass_step(a[row], min(max(a_c, -a_max), a_max), d1, tau_a)
            r[row] = lowpass_step(r[row], min(max(r_c, -r_max), r_max), d1, tau_r)
        held[row] = low
        a_out[i], r_out[i], course_out[i], low_out[i], restarted_out[i] = a[row], r[row], c, low, restarted


class GnssInputEstimator:
    """One vessel's input estimator: feed fixes in time order, get the filtered (a, r)."""

    def __init__(self, config: InputConfig = InputConfig()) -> None:
        self.config = config
        self._cols = input_columns()

    def update(self, t_s: float, sog_mps: float, cog_rad: float) -> GnssInputs:
        """Add a fix. Raises ValueError on non-finite values or a time not after the last fix."""
        if not (math.isfinite(t_s) and math.isfinite(sog_mps) and math.isfinite(cog_rad)):
            raise ValueError("non-finite fix")
        t_last = self._cols.t[0, 2]
        if self._cols.n[0] and t_s <= t_last:
            raise ValueError(f"fix time {t_s} is not after the previous fix {t_last}")
        row, arrays = np.zeros(1, dtype=np.intp), (np.array([t_s]), np.array([sog_mps]), np.array([cog_rad]))
        a, r, course, low_speed, restarted = update_inputs(self._cols, row, *arrays, self.config)
        return GnssInputs(
            float(a[0]), float(r[0]), float(course[0]), int(self._cols.n[0]), bool(low_speed[0]), bool(restarted[0])
        )
