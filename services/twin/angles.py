"""Angles: wrapping and unwrapping, in radians (functions broadcast; ``xp`` as in
services.twin.straightline, so the AEKF can trace them; ``wrap_pi_one`` is ``wrap_pi`` for a
compiled loop's float, as ``unwrap_next_rad`` takes floats)."""

import math

import numba
import numpy as np

from services.twin.straightline import VECTOR

TAU = 2.0 * math.pi


def wrap_pi(angle_rad, xp=VECTOR):
    """Wrap into (-pi, pi]; ``xp`` as in services.twin.straightline (the AEKF traces this)."""
    # angle + 2 pi k with k = floor((pi - angle) / 2 pi); floor, because np.remainder is ~100x
    # slower. Rounding can land a hair outside [-pi, pi], or on -pi: clip, then -pi is pi.
    wrapped = xp.clip(angle_rad + TAU * xp.floor((np.pi - angle_rad) / TAU), -np.pi, np.pi)
    return xp.where(wrapped <= -np.pi, np.pi, wrapped)


@numba.njit(cache=True)
def wrap_pi_one(angle_rad: float) -> float:
    """``wrap_pi`` of one float, for compiled loops (numba): the same steps."""
    wrapped = min(max(angle_rad + TAU * math.floor((np.pi - angle_rad) / TAU), -np.pi), np.pi)
    return np.pi if wrapped <= -np.pi else wrapped


@numba.njit(cache=True)
def unwrap_next_rad(previous_rad: float, angle_rad: float) -> float:
    """The representative of ``angle_rad`` nearest to ``previous_rad`` (COG wraps at 360 deg)."""
    return previous_rad + wrap_pi_one(angle_rad - previous_rad)
