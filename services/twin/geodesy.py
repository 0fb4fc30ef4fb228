"""Local North-East frames for one vessel (DESIGN 3.1).

Each vessel gets a local North-East-Down frame tangent to the WGS-84 ellipsoid at its
origin (its first fix, or a configured point). The default path is the exact WGS-84
transformation, pymap3d's ``geodetic2ned``/``ned2geodetic``: to the frame as a compiled loop
over the points (pymap3d's operations in its order, held to it by tests/test_geodesy.py), since
pymap3d's numpy calls cost ~200 us a call however few points a fleet's step holds; back from
it by pymap3d itself. The paper's flat-earth eqs 27-28 are kept as an option for parity with
the authors' code.
"""

import math
from dataclasses import dataclass

import numba
import numpy as np
import pymap3d

WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared
WGS84 = pymap3d.Ellipsoid.from_name("wgs84")  # pymap3d's default, built once (it is rebuilt per call otherwise)
_A_M, _B_M = WGS84.semimajor_axis, WGS84.semiminor_axis


def meridian_radius_m(lat0_deg: float) -> float:
    """R_M = a (1 - e^2) / (1 - e^2 sin^2 mu0)^(3/2); the paper's seed text misprints it."""
    s = np.sin(np.radians(lat0_deg))
    return WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s * s) ** 1.5


def prime_vertical_radius_m(lat0_deg: float) -> float:
    """R_N = a / sqrt(1 - e^2 sin^2 mu0)."""
    s = np.sin(np.radians(lat0_deg))
    return WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)


def geodetic_to_ne_m(lat_deg, lon_deg, lat0_deg, lon0_deg, h0_m, flat_earth: bool = False):
    """(north_m, east_m) of points at their origin's height, in the tangent frame at
    (lat0, lon0, h0); every argument a scalar or an array (one origin per point: a fleet)."""
    if flat_earth:  # eqs 27-28: dN = dmu R_M, dE = dl R_N cos(mu0), with the corrected meridian radius
        r_m = meridian_radius_m(lat0_deg) + h0_m
        r_n = prime_vertical_radius_m(lat0_deg) + h0_m
        d_lon = (np.asarray(lon_deg) - lon0_deg + 180.0) % 360.0 - 180.0
        return np.radians(np.asarray(lat_deg) - lat0_deg) * r_m, np.radians(d_lon) * r_n * np.cos(np.radians(lat0_deg))
    columns = [np.asarray(c, dtype=float) for c in (lat_deg, lon_deg, lat0_deg, lon0_deg, h0_m)]
    if any(c.shape != columns[0].shape for c in columns):  # a fleet's columns are alike already
        columns = np.broadcast_arrays(*columns)
    north, east = np.empty(columns[0].shape), np.empty(columns[0].shape)
    _tangent_ne_m(*(c.ravel() for c in columns), north.reshape(-1), east.reshape(-1))
    return north[()], east[()]


@numba.njit(cache=True)
def _ecef_m(lat_rad, lon_rad, h_m):
    """pymap3d's geodetic2ecef on WGS-84: N, the prime vertical radius, as a^2 / hypot."""
    n = _A_M**2 / math.hypot(_A_M * math.cos(lat_rad), _B_M * math.sin(lat_rad))
    return (
        (n + h_m) * math.cos(lat_rad) * math.cos(lon_rad),
        (n + h_m) * math.cos(lat_rad) * math.sin(lon_rad),
        (n * (_B_M / _A_M) ** 2 + h_m) * math.sin(lat_rad),
    )


@numba.njit(cache=True)
def _tangent_ne_m(lat_deg, lon_deg, lat0_deg, lon0_deg, h_m, north, east):
    """pymap3d's geodetic2ned per point (at the origin's height ``h_m``): the ECEF difference
    to the origin turned into the origin's frame (uvw2enu)."""
    for i in range(len(lat_deg)):
        lat0, lon0 = math.radians(lat0_deg[i]), math.radians(lon0_deg[i])
        x, y, z = _ecef_m(math.radians(lat_deg[i]), math.radians(lon_deg[i]), h_m[i])
        x0, y0, z0 = _ecef_m(lat0, lon0, h_m[i])
        u, v, w = x - x0, y - y0, z - z0
        t = math.cos(lon0) * u + math.sin(lon0) * v
        east[i] = -math.sin(lon0) * u + math.cos(lon0) * v
        north[i] = -math.sin(lat0) * t + math.cos(lat0) * w


@dataclass(frozen=True, slots=True)
class NedOrigin:
    """A tangent-plane origin; positions are (north_m, east_m) on the ellipsoid at ``h0_m``.

    ``flat_earth=True`` selects the paper's eqs 27-28 (linear in latitude and longitude,
    good to a few metres over a few km) instead of the exact WGS-84 transformation.
    """

    lat0_deg: float
    lon0_deg: float
    h0_m: float = 0.0
    flat_earth: bool = False

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lat0_deg) and abs(self.lat0_deg) < 90.0):
            raise ValueError(f"origin latitude must be finite and within (-90, 90): {self.lat0_deg}")
        if not (np.isfinite(self.lon0_deg) and abs(self.lon0_deg) <= 180.0):
            raise ValueError(f"origin longitude must be finite and within [-180, 180]: {self.lon0_deg}")
        if not np.isfinite(self.h0_m):
            raise ValueError(f"origin height must be finite: {self.h0_m}")

    def to_ne(self, lat_deg, lon_deg):
        """Geodetic (at the origin's height) -> (north_m, east_m). Scalars or arrays."""
        return geodetic_to_ne_m(lat_deg, lon_deg, self.lat0_deg, self.lon0_deg, self.h0_m, self.flat_earth)

    def to_geodetic(self, north_m, east_m):
        """(north_m, east_m) -> (lat_deg, lon_deg) of the point at the origin's height."""
        if self.flat_earth:
            return self._flat_to_geodetic(north_m, east_m)
        # The tangent plane leaves the ellipsoid as the distance grows (about 196 m down at
        # 50 km), so find the depth d along the origin's down axis at which the point lies on
        # the ellipsoid again. Moving along that axis keeps (N, E) exact; h changes ~1:1 with d.
        d = (np.square(north_m) + np.square(east_m)) / (2.0 * WGS84_A_M)
        for _ in range(4):
            lat, lon, h = pymap3d.ned2geodetic(north_m, east_m, d, self.lat0_deg, self.lon0_deg, self.h0_m, ell=WGS84)
            d = d + (h - self.h0_m)
        return lat, lon

    def _flat_to_geodetic(self, north_m, east_m):
        r_m = meridian_radius_m(self.lat0_deg) + self.h0_m
        r_n = prime_vertical_radius_m(self.lat0_deg) + self.h0_m
        lat = self.lat0_deg + np.degrees(np.asarray(north_m) / r_m)
        lon = self.lon0_deg + np.degrees(np.asarray(east_m) / (r_n * np.cos(np.radians(self.lat0_deg))))
        return lat, (lon + 180.0) % 360.0 - 180.0
