import numpy as np
import pymap3d
import pytest
from pymap3d.vincenty import vreckon

from services.twin.geodesy import (
    WGS84_A_M,
    WGS84_E2,
    NedOrigin,
    geodetic_to_ne_m,
    meridian_radius_m,
    prime_vertical_radius_m,
)

ORIGINS = {
    "mid_latitude": (63.43, 10.40),
    "southern": (-45.0, 170.0),
    "dateline": (0.0, 179.9),
    "dateline_mid_latitude": (45.0, 179.9),
    "high_latitude": (78.0, 15.0),
}
BEARINGS_DEG = np.arange(16) * 22.5
DISTANCES_M = np.array([10.0, 1e3, 1e4, 5e4])

# The requirement is 1 mm over 50 km. The measured error is a few nm, so a micrometre bound
# keeps ample headroom while still failing if the height iteration in to_geodetic is dropped
# (that leaves about 2 mm at 50 km).
ROUND_TRIP_TOL_M = 1e-6


def wrap_lon_deg(lon_deg):
    return (np.asarray(lon_deg) + 180.0) % 360.0 - 180.0


def ne_grid():
    """North/east offsets for every bearing x distance, shape (4, 16)."""
    bearing = np.radians(BEARINGS_DEG)[np.newaxis, :]
    distance = DISTANCES_M[:, np.newaxis]
    return distance * np.cos(bearing), distance * np.sin(bearing)


def geodetic_grid(lat0_deg, lon0_deg):
    """Points on the ellipsoid at every bearing x distance from the origin, shape (4, 16)."""
    lats, lons = [], []
    for distance in DISTANCES_M:
        lat, lon = vreckon(lat0_deg, lon0_deg, np.full(BEARINGS_DEG.shape, distance), BEARINGS_DEG)
        lats.append(np.asarray(lat))
        lons.append(wrap_lon_deg(lon))
    return np.array(lats), np.array(lons)


def geodetic_difference_m(lat_a, lon_a, lat_b, lon_b, h_m=0.0):
    """Horizontal distance between nearby geodetic points via the local radii of curvature."""
    lat_mid = (np.asarray(lat_a) + np.asarray(lat_b)) / 2.0
    d_north = np.radians(lat_a - lat_b) * (meridian_radius_m(lat_mid) + h_m)
    d_east = (
        np.radians(wrap_lon_deg(lon_a - lon_b)) * (prime_vertical_radius_m(lat_mid) + h_m) * np.cos(np.radians(lat_mid))
    )
    return np.hypot(d_north, d_east)


@pytest.mark.parametrize("origin", ORIGINS.values(), ids=ORIGINS.keys())
def test_exact_round_trip_ne_to_geodetic_to_ne(origin):
    frame = NedOrigin(*origin)
    north, east = ne_grid()

    lat, lon = frame.to_geodetic(north, east)
    north_back, east_back = frame.to_ne(lat, lon)

    assert np.max(np.hypot(north_back - north, east_back - east)) < ROUND_TRIP_TOL_M


@pytest.mark.parametrize("origin", ORIGINS.values(), ids=ORIGINS.keys())
def test_exact_round_trip_geodetic_to_ne_to_geodetic(origin):
    frame = NedOrigin(*origin)
    lat, lon = geodetic_grid(*origin)

    lat_back, lon_back = frame.to_geodetic(*frame.to_ne(lat, lon))

    assert np.max(geodetic_difference_m(lat_back, lon_back, lat, lon)) < ROUND_TRIP_TOL_M


@pytest.mark.parametrize("h0_m", [-20.0, 150.0])
def test_exact_round_trip_at_nonzero_origin_height(h0_m):
    frame = NedOrigin(63.43, 10.40, h0_m)
    north, east = ne_grid()

    north_back, east_back = frame.to_ne(*frame.to_geodetic(north, east))

    assert np.max(np.hypot(north_back - north, east_back - east)) < ROUND_TRIP_TOL_M


def test_dateline_origin_grid_really_crosses_to_negative_longitudes():
    # Guards the dateline round-trip tests: they only mean something if points cross.
    frame = NedOrigin(*ORIGINS["dateline"])
    north, east = ne_grid()

    _, lon = frame.to_geodetic(north, east)

    assert np.min(lon) < -179.5
    assert np.max(lon) > 179.9
    assert np.all(np.abs(lon) <= 180.0)


@pytest.mark.parametrize("lat0_deg", [89.9, -89.95])
def test_exact_round_trip_near_the_pole(lat0_deg):
    frame = NedOrigin(lat0_deg, 30.0)
    north, east = ne_grid()

    north_back, east_back = frame.to_ne(*frame.to_geodetic(north, east))

    assert np.max(np.hypot(north_back - north, east_back - east)) < ROUND_TRIP_TOL_M


@pytest.mark.parametrize("h0_m", [0.0, 35.0])
@pytest.mark.parametrize("origin", ORIGINS.values(), ids=ORIGINS.keys())
def test_exact_to_ne_matches_pymap3d_geodetic2ned_at_origin_height(origin, h0_m):
    frame = NedOrigin(*origin, h0_m)
    lat, lon = geodetic_grid(*origin)

    north, east = frame.to_ne(lat, lon)
    ref_n, ref_e, _ = pymap3d.geodetic2ned(lat, lon, h0_m, origin[0], origin[1], h0_m)

    np.testing.assert_allclose(north, ref_n, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(east, ref_e, rtol=0.0, atol=1e-9)


def test_exact_fleet_columns_one_origin_a_point_match_pymap3d():
    """The twin's call: a fleet's fixes, each at its own vessel's origin and height."""
    rng = np.random.default_rng(7)
    lat0, lon0, h0 = rng.uniform(-85.0, 85.0, 2000), rng.uniform(-180.0, 180.0, 2000), rng.uniform(-50.0, 500.0, 2000)
    lat, lon = lat0 + rng.normal(0.0, 0.4, 2000), wrap_lon_deg(lon0 + rng.normal(0.0, 0.4, 2000))

    north, east = geodetic_to_ne_m(lat, lon, lat0, lon0, h0)
    ref_n, ref_e, _ = pymap3d.geodetic2ned(lat, lon, h0, lat0, lon0, h0)

    np.testing.assert_allclose(north, ref_n, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(east, ref_e, rtol=0.0, atol=1e-9)


def test_exact_to_ne_of_origin_is_zero():
    frame = NedOrigin(63.43, 10.40, 12.0)

    north, east = frame.to_ne(63.43, 10.40)

    assert north == pytest.approx(0.0, abs=1e-9)
    assert east == pytest.approx(0.0, abs=1e-9)


def test_exact_to_ne_axes_point_north_and_east():
    frame = NedOrigin(63.43, 10.40)

    north_of_origin = frame.to_ne(63.44, 10.40)
    east_of_origin = frame.to_ne(63.43, 10.41)

    assert north_of_origin[0] > 1000.0 and abs(north_of_origin[1]) < 1e-6
    assert east_of_origin[1] > 400.0 and abs(east_of_origin[0]) < 1.0


def test_meridian_radius_at_equator_is_a_times_one_minus_e2():
    assert meridian_radius_m(0.0) == pytest.approx(WGS84_A_M * (1.0 - WGS84_E2), abs=1e-6)
    assert meridian_radius_m(0.0) == pytest.approx(6335439.327, abs=1e-3)


@pytest.mark.parametrize("pole_deg", [90.0, -90.0])
def test_meridian_radius_at_poles_is_a_over_sqrt_one_minus_e2(pole_deg):
    assert meridian_radius_m(pole_deg) == pytest.approx(WGS84_A_M / np.sqrt(1.0 - WGS84_E2), abs=1e-6)
    assert meridian_radius_m(pole_deg) == pytest.approx(6399593.626, abs=1e-3)


def test_prime_vertical_radius_at_equator_is_semi_major_axis():
    assert prime_vertical_radius_m(0.0) == pytest.approx(WGS84_A_M, abs=1e-6)


def test_prime_vertical_radius_at_pole_equals_meridian_radius():
    assert prime_vertical_radius_m(90.0) == pytest.approx(meridian_radius_m(90.0), abs=1e-6)


@pytest.mark.parametrize("lat_deg", [30.0, 45.0, 63.43, -45.0])
def test_meridian_radius_is_smaller_than_prime_vertical_radius_at_mid_latitude(lat_deg):
    assert meridian_radius_m(lat_deg) < prime_vertical_radius_m(lat_deg)


def test_meridian_radius_grows_from_equator_to_pole():
    radii = [meridian_radius_m(lat) for lat in np.linspace(0.0, 90.0, 19)]

    assert np.all(np.diff(radii) > 0.0)


@pytest.mark.parametrize("origin", ORIGINS.values(), ids=ORIGINS.keys())
def test_flat_earth_round_trip_ne_to_geodetic_to_ne(origin):
    frame = NedOrigin(*origin, flat_earth=True)
    north, east = ne_grid()

    north_back, east_back = frame.to_ne(*frame.to_geodetic(north, east))

    assert np.max(np.hypot(north_back - north, east_back - east)) < 1e-6


@pytest.mark.parametrize("origin", ORIGINS.values(), ids=ORIGINS.keys())
def test_flat_earth_round_trip_geodetic_to_ne_to_geodetic(origin):
    frame = NedOrigin(*origin, flat_earth=True)
    lat, lon = geodetic_grid(*origin)

    lat_back, lon_back = frame.to_geodetic(*frame.to_ne(lat, lon))

    assert np.max(geodetic_difference_m(lat_back, lon_back, lat, lon)) < 1e-6


def test_flat_earth_agrees_with_exact_path_within_1_km_at_mid_latitude():
    # Eqs 27-28 are linear in (lat, lon); the leading error is the meridian convergence,
    # about tan(lat0) d^2 / (2 R): 0.175 m measured at 1 km and 63.43 N.
    exact = NedOrigin(63.43, 10.40)
    flat = NedOrigin(63.43, 10.40, flat_earth=True)
    bearing = np.radians(BEARINGS_DEG)
    distance = np.array([10.0, 100.0, 500.0, 1000.0])[:, np.newaxis]
    north, east = distance * np.cos(bearing), distance * np.sin(bearing)

    flat_north, flat_east = flat.to_ne(*exact.to_geodetic(north, east))

    assert np.max(np.hypot(flat_north - north, flat_east - east)) < 0.2


def test_flat_earth_agrees_with_exact_path_near_the_origin_at_mid_latitude():
    exact = NedOrigin(63.43, 10.40)
    flat = NedOrigin(63.43, 10.40, flat_earth=True)
    bearing = np.radians(BEARINGS_DEG)
    north, east = 100.0 * np.cos(bearing), 100.0 * np.sin(bearing)

    flat_north, flat_east = flat.to_ne(*exact.to_geodetic(north, east))

    assert np.max(np.hypot(flat_north - north, flat_east - east)) < 0.002


def test_flat_earth_error_grows_quadratically_with_distance():
    exact = NedOrigin(63.43, 10.40)
    flat = NedOrigin(63.43, 10.40, flat_earth=True)
    bearing = np.radians(BEARINGS_DEG)

    def max_error_m(distance_m):
        north, east = distance_m * np.cos(bearing), distance_m * np.sin(bearing)
        flat_north, flat_east = flat.to_ne(*exact.to_geodetic(north, east))
        return np.max(np.hypot(flat_north - north, flat_east - east))

    assert max_error_m(1000.0) / max_error_m(500.0) == pytest.approx(4.0, rel=0.05)


def test_flat_earth_is_nearly_exact_at_the_equator_within_1_km():
    exact = NedOrigin(0.0, 30.0)
    flat = NedOrigin(0.0, 30.0, flat_earth=True)
    bearing = np.radians(BEARINGS_DEG)
    north, east = 1000.0 * np.cos(bearing), 1000.0 * np.sin(bearing)

    flat_north, flat_east = flat.to_ne(*exact.to_geodetic(north, east))

    assert np.max(np.hypot(flat_north - north, flat_east - east)) < 1e-4


def test_flat_earth_point_across_dateline_gives_small_westward_offset():
    frame = NedOrigin(10.0, -179.99, flat_earth=True)

    north, east = frame.to_ne(10.0, 179.99)

    expected_east = -np.radians(0.02) * prime_vertical_radius_m(10.0) * np.cos(np.radians(10.0))
    assert north == pytest.approx(0.0, abs=1e-9)
    assert east == pytest.approx(expected_east, rel=1e-9)
    assert -2500.0 < east < -2000.0


def test_flat_earth_point_across_dateline_eastward_gives_small_positive_offset():
    frame = NedOrigin(10.0, 179.99, flat_earth=True)

    _, east = frame.to_ne(10.0, -179.99)

    assert 2000.0 < east < 2500.0


def test_flat_earth_to_geodetic_across_dateline_wraps_longitude():
    frame = NedOrigin(10.0, -179.99, flat_earth=True)

    lat, lon = frame.to_geodetic(0.0, -2000.0)

    assert lat == pytest.approx(10.0, abs=1e-12)
    assert 179.98 < lon < 180.0


@pytest.mark.parametrize("lat0_deg", [np.nan, 90.0, -90.0, 90.5, -91.0, np.inf])
def test_origin_rejects_bad_latitude(lat0_deg):
    with pytest.raises(ValueError):
        NedOrigin(lat0_deg, 10.0)


@pytest.mark.parametrize("lon0_deg", [np.nan, 180.0001, -180.5, 361.0, np.inf, -np.inf])
def test_origin_rejects_bad_longitude(lon0_deg):
    with pytest.raises(ValueError):
        NedOrigin(63.0, lon0_deg)


@pytest.mark.parametrize("h0_m", [np.nan, np.inf, -np.inf])
def test_origin_rejects_non_finite_height(h0_m):
    with pytest.raises(ValueError):
        NedOrigin(63.0, 10.0, h0_m)


@pytest.mark.parametrize(("lat0_deg", "lon0_deg"), [(89.999, 0.0), (-89.999, 0.0), (0.0, 180.0), (0.0, -180.0)])
def test_origin_accepts_limits_inside_the_valid_range(lat0_deg, lon0_deg):
    frame = NedOrigin(lat0_deg, lon0_deg)

    assert frame.lat0_deg == lat0_deg and frame.lon0_deg == lon0_deg


@pytest.mark.parametrize("flat_earth", [False, True])
def test_to_ne_of_arrays_returns_arrays_of_same_shape(flat_earth):
    frame = NedOrigin(63.43, 10.40, flat_earth=flat_earth)
    lat = 63.43 + np.linspace(-0.01, 0.01, 12).reshape(3, 4)
    lon = 10.40 + np.linspace(0.02, -0.02, 12).reshape(3, 4)

    north, east = frame.to_ne(lat, lon)

    assert np.shape(north) == (3, 4) and np.shape(east) == (3, 4)
    assert np.all(np.diff(north.ravel()) > 0.0)
    assert np.all(np.diff(east.ravel()) < 0.0)


@pytest.mark.parametrize("flat_earth", [False, True])
def test_to_ne_of_arrays_matches_elementwise_scalar_calls(flat_earth):
    frame = NedOrigin(-45.0, 170.0, flat_earth=flat_earth)
    lat = np.array([-45.01, -44.99, -45.2])
    lon = np.array([170.0, 170.3, 169.9])

    north, east = frame.to_ne(lat, lon)

    for i in range(lat.size):
        n_i, e_i = frame.to_ne(float(lat[i]), float(lon[i]))
        assert north[i] == pytest.approx(n_i, abs=1e-9)
        assert east[i] == pytest.approx(e_i, abs=1e-9)


@pytest.mark.parametrize("flat_earth", [False, True])
def test_to_geodetic_of_arrays_returns_arrays_of_same_shape(flat_earth):
    frame = NedOrigin(63.43, 10.40, flat_earth=flat_earth)
    north, east = ne_grid()

    lat, lon = frame.to_geodetic(north, east)

    assert np.shape(lat) == north.shape and np.shape(lon) == north.shape
