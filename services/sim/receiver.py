"""The GNSS receiver: what it reports of the true track, with the errors of a real one.

Position: white noise, a random walk, a Gauss-Markov wander per axis (sigma, tau) and
multipath jumps (Poisson events per hour, each an offset of a few metres in a random direction
for a few seconds). Velocity: the true north/east velocity plus white and Gauss-Markov noise
per axis; SOG and COG are that vector's length and direction (so COG noise grows as the speed
falls), plus optional white SOG/COG noise (the "ideal" receiver's only velocity error). Fixes
are lost one at a time (dropout_probability) and in outages (Poisson per hour, a few seconds
each); timestamps jitter. The latency (the fix dated t is of the vessel at t - latency_s) is
the simulator's to apply: it hands ``receive`` the track as it was.
"""

import math
from dataclasses import dataclass, replace
from itertools import accumulate

import numpy as np


@dataclass(frozen=True, slots=True)
class GnssModel:
    rate_hz: float = 5.0
    position_sigma_m: float = 1.0  # white, per axis
    sog_sigma_mps: float = 0.05  # white, on SOG
    cog_sigma_deg: float = 1.0  # white, on COG
    random_walk_m_per_sqrt_s: float = 0.0
    dropout_probability: float = 0.0  # each fix lost independently
    time_jitter_s: float = 0.0
    wander_sigma_m: float = 0.0  # Gauss-Markov position error, per axis
    wander_tau_s: float = 60.0
    multipath_per_hour: float = 0.0
    multipath_jump_m: float = 3.0  # mean size: uniform in [0.5, 1.5] x this
    multipath_duration_s: tuple[float, float] = (5.0, 30.0)  # uniform in
    outages_per_hour: float = 0.0
    outage_duration_s: tuple[float, float] = (2.0, 5.0)  # uniform in
    latency_s: float = 0.0
    velocity_sigma_mps: float = 0.0  # white north/east velocity noise, per axis
    velocity_wander_sigma_mps: float = 0.0  # Gauss-Markov north/east velocity noise, per axis
    velocity_tau_s: float = 5.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError("dropout probability must be in [0, 1]")
        if min(self.wander_tau_s, self.velocity_tau_s) <= 0.0 or self.latency_s < 0.0:
            raise ValueError("GNSS time constants must be > 0 and the latency >= 0")
        for low, high in (self.multipath_duration_s, self.outage_duration_s):
            if not 0.0 <= low <= high:
                raise ValueError("a duration range needs 0 <= low <= high")


_TYPICAL = GnssModel(
    rate_hz=5.0,
    position_sigma_m=0.3,
    sog_sigma_mps=0.0,
    cog_sigma_deg=0.0,
    wander_sigma_m=1.0,
    wander_tau_s=60.0,
    multipath_per_hour=6.0,
    multipath_jump_m=3.0,
    outages_per_hour=4.0,
    latency_s=0.2,
    velocity_sigma_mps=0.03,
    velocity_wander_sigma_mps=0.025,
    velocity_tau_s=5.0,
)
RECEIVERS = {"ideal": GnssModel(), "typical": _TYPICAL, "typical-1hz": replace(_TYPICAL, rate_hz=1.0)}


@dataclass(frozen=True, slots=True)
class Fixes:
    t_s: np.ndarray  # reported time
    north_m: np.ndarray
    east_m: np.ndarray
    sog_mps: np.ndarray
    cog_deg: np.ndarray
    kept: np.ndarray  # False: the fix was lost


def gauss_markov(n: int, step_s: float, tau_s: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """n samples, step_s apart, of a stationary first-order Gauss-Markov process."""
    a = math.exp(-step_s / tau_s)
    w = sigma * rng.standard_normal(n)
    w[1:] *= math.sqrt(1.0 - a * a)
    return np.fromiter(accumulate(w, lambda x, e: a * x + e), float, n)


def _events(t_s: np.ndarray, per_hour: float, duration_s: tuple[float, float], rng: np.random.Generator):
    """Index ranges [i0, i1) of the fixes inside Poisson events over the span of t_s."""
    first_s, span_s = (t_s[0], t_s[-1] - t_s[0]) if len(t_s) else (0.0, 0.0)
    starts = first_s + rng.uniform(0.0, span_s, rng.poisson(per_hour * span_s / 3600.0))
    ends = starts + rng.uniform(*duration_s, len(starts))
    return np.searchsorted(t_s, starts), np.searchsorted(t_s, ends)


def multipath_offsets(t_s: np.ndarray, model: GnssModel, rng: np.random.Generator) -> np.ndarray:
    """(2, n) north/east position offsets of the multipath events (overlapping ones add)."""
    first, last = _events(t_s, model.multipath_per_hour, model.multipath_duration_s, rng)
    size = model.multipath_jump_m * rng.uniform(0.5, 1.5, len(first))
    angle = rng.uniform(0.0, 2.0 * np.pi, len(first))
    offsets = np.zeros((2, len(t_s)))
    for i0, i1, d_north, d_east in zip(first, last, size * np.cos(angle), size * np.sin(angle)):
        offsets[:, i0:i1] += ((d_north,), (d_east,))
    return offsets


def outages(t_s: np.ndarray, model: GnssModel, rng: np.random.Generator) -> np.ndarray:
    """True for the fixes lost in an outage."""
    lost = np.zeros(len(t_s), dtype=bool)
    for i0, i1 in zip(*_events(t_s, model.outages_per_hour, model.outage_duration_s, rng)):
        lost[i0:i1] = True
    return lost


def receive(model: GnssModel, t_s, north_m, east_m, v_north_mps, v_east_mps, rng: np.random.Generator) -> Fixes:
    """What the receiver reports of the track at fix times t_s (s, evenly spaced at its rate)."""
    n, step_s = len(t_s), 1.0 / model.rate_hz
    white = rng.standard_normal((6, n))
    walk = np.cumsum(rng.normal(0.0, model.random_walk_m_per_sqrt_s * math.sqrt(step_s), (2, n)), axis=1)
    wander = [gauss_markov(n, step_s, model.wander_tau_s, model.wander_sigma_m, rng) for _ in range(2)]
    velocity = [gauss_markov(n, step_s, model.velocity_tau_s, model.velocity_wander_sigma_mps, rng) for _ in range(2)]
    multipath = multipath_offsets(t_s, model, rng)
    lost = outages(t_s, model, rng) | (rng.random(n) < model.dropout_probability)
    jitter = rng.normal(0.0, model.time_jitter_s, n) if model.time_jitter_s > 0.0 else 0.0
    error = model.position_sigma_m * white[0:2] + walk + np.array(wander) + multipath
    v_north = v_north_mps + model.velocity_sigma_mps * white[2] + velocity[0]
    v_east = v_east_mps + model.velocity_sigma_mps * white[3] + velocity[1]
    return Fixes(
        t_s=t_s + jitter,
        north_m=north_m + error[0],
        east_m=east_m + error[1],
        sog_mps=np.maximum(0.0, np.hypot(v_north, v_east) + model.sog_sigma_mps * white[4]),
        cog_deg=(np.degrees(np.arctan2(v_east, v_north)) + model.cog_sigma_deg * white[5]) % 360.0,
        kept=~lost,
    )
