"""Sea and wind: the forces the Otter feels beyond its own thrust and drag (body frame).

Waves: surge force, sway force and yaw moment, each a narrow-band process, x'' + 2 z w0 x' +
w0^2 x = white noise with w0 = 2 pi / wave_period_s and z = WAVE_DAMPING (its spectrum peaks
at w0 sqrt(1 - 2 z^2), 1 % below w0), scaled to its standard deviation. Wind: a force of
wind_mean_n + gust towards wind_towards_deg (from north), so its surge and sway parts change
with the heading; the gust is Gauss-Markov (first order) with gust_std_n and gust_tau_s.
Every process is started stationary and stepped exactly: x_k+1 = Phi x_k + w_k with the
transition Phi of the step and w_k ~ N(0, P - Phi P Phi^T), P the stationary covariance.
"""

import math
from dataclasses import dataclass

import numpy as np

WAVE_DAMPING = 0.1  # relative damping of the wave oscillators: a band about 10 % wide
CHUNK_STEPS = 500  # noise drawn this many steps at a time, per vessel: the same in any batch
_NOISE = 7  # per step: two per wave oscillator (surge, sway, yaw), one for the gust


@dataclass(frozen=True, slots=True)
class SeaState:
    name: str
    wave_surge_std_n: float = 0.0
    wave_sway_std_n: float = 0.0
    wave_yaw_std_nm: float = 0.0
    wave_period_s: float = 3.0
    wind_mean_n: float = 0.0
    wind_towards_deg: float = 0.0  # where the wind blows to, from north
    gust_std_n: float = 0.0
    gust_tau_s: float = 20.0

    def __post_init__(self) -> None:
        if not (self.wave_period_s > 0.0 and self.gust_tau_s > 0.0):
            raise ValueError("wave period and gust time constant must be > 0")


SEA_STATES = {
    s.name: s
    for s in (
        SeaState("calm"),
        SeaState("moderate", 8.0, 12.0, 2.5, 3.0, 4.0, 60.0, 3.0, 20.0),
        SeaState("rough", 20.0, 30.0, 6.0, 4.0, 10.0, 60.0, 6.0, 20.0),
    )
}


def oscillator_step(period_s, dt_s: float):
    """(Phi, (l11, l21, l22)): the exact step of a unit-variance wave oscillator in (x, x' / w0),
    whose stationary covariance is the identity, and the Cholesky factor of its step's noise."""
    w0 = 2.0 * np.pi / np.asarray(period_s, dtype=float)
    z = WAVE_DAMPING
    wd = w0 * math.sqrt(1.0 - z * z)
    decay, c, s = np.exp(-z * w0 * dt_s), np.cos(wd * dt_s), np.sin(wd * dt_s)
    phi = decay * np.array([[c + z * w0 / wd * s, w0 / wd * s], [-w0 / wd * s, c - z * w0 / wd * s]])
    q11 = 1.0 - phi[0, 0] ** 2 - phi[0, 1] ** 2
    q21 = -(phi[0, 0] * phi[1, 0] + phi[0, 1] * phi[1, 1])
    q22 = 1.0 - phi[1, 0] ** 2 - phi[1, 1] ** 2
    l11 = np.sqrt(q11)
    l21 = q21 / l11
    return phi, (l11, l21, np.sqrt(q22 - l21 * l21))


class Sea:
    """The disturbances of V vessels, one SeaState and one random generator each, a step at a
    time: ``forces(psi)`` gives (X N, Y N, N N m) (3, V), held over the step (None if all are
    calm), then advances."""

    def __init__(self, states: list[SeaState], rngs: list[np.random.Generator], dt_s: float) -> None:
        def column(name):
            return np.array([getattr(s, name) for s in states], dtype=float)

        self._rngs = rngs
        self._wave_std = np.array([column("wave_surge_std_n"), column("wave_sway_std_n"), column("wave_yaw_std_nm")])
        self._phi, self._chol = oscillator_step(column("wave_period_s"), dt_s)
        self._gust_a = np.exp(-dt_s / column("gust_tau_s"))
        self._gust_b = np.sqrt(1.0 - self._gust_a**2)
        self._wind_mean, self._gust_std = column("wind_mean_n"), column("gust_std_n")
        self._wind_towards = np.radians(column("wind_towards_deg"))
        start = np.array([rng.standard_normal(_NOISE) for rng in rngs]).T  # stationary: unit variance
        self._x, self._v, self._gust = start[0:3], start[3:6], start[6]
        self._step = 0
        # nothing to add (all calm): skip the work, not the meaning (each vessel's stream is its own)
        self._still = not (self._wave_std.any() or self._wind_mean.any() or self._gust_std.any())

    def _noise(self) -> np.ndarray:
        if self._step % CHUNK_STEPS == 0:
            self._chunk = np.stack([rng.standard_normal((CHUNK_STEPS, _NOISE)) for rng in self._rngs], axis=-1)
        return self._chunk[self._step % CHUNK_STEPS]

    def forces(self, psi):
        if self._still:
            return None
        w = self._noise()
        wind = self._wind_mean + self._gust_std * self._gust
        angle = self._wind_towards - psi
        waves = self._wave_std * self._x
        out = np.array((waves[0] + wind * np.cos(angle), waves[1] + wind * np.sin(angle), waves[2]))
        (f11, f12), (f21, f22) = self._phi
        l11, l21, l22 = self._chol
        x, v = self._x, self._v
        self._x = f11 * x + f12 * v + l11 * w[0:3]
        self._v = f21 * x + f22 * v + l21 * w[0:3] + l22 * w[3:6]
        self._gust = self._gust_a * self._gust + self._gust_b * w[6]
        self._step += 1
        return out
