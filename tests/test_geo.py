"""mapping.geo: the UTM zone pyproj picks, and transforms that round-trip."""

import numpy as np
import pyproj
import pytest
import shapely

from mapping.geo import (
    ECEF,
    WGS84_3D,
    LonLatAlt,
    ecef2enu,
    ecef2geodetic,
    enu2ecef,
    enu2geodetic,
    enu_crs,
    geodetic2ecef,
    geodetic2enu,
    geodetic2utm,
    geometry_lonlat2utm,
    geometry_utm2lonlat,
    lonlat2utm,
    reproject_xyz,
    utm2geodetic,
    utm2lonlat,
    utm_crs_for_bounds,
    utm_crs_for_xyz,
)

# WGS84, for the closed forms below.
A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)

# A few points near Motala, Sweden, some of them high: lon, lat (degrees), ellipsoidal height (m).
LON = np.array([15.0, 15.01, 15.02, 14.99])
LAT = np.array([58.53, 58.535, 58.54, 58.52])
H = np.array([100.0, 250.5, -30.0, 8000.0])
ORIGIN = LonLatAlt(lon=15.01, lat=58.535, alt_m=120.0)


@pytest.mark.parametrize(
    "bounds, epsg",
    [
        ((15.00, 58.53, 15.024, 58.539), 32633),  # Motala, Sweden
        ((15.01, 58.53, 15.01, 58.53), 32633),  # a zero-area area of interest: one point
        ((-123.08, 44.04, -123.06, 44.06), 32610),  # Autzen Stadium, Oregon
        ((151.20, -33.87, 151.21, -33.86), 32756),  # Sydney: southern hemisphere
        ((5.9, 50.0, 6.3, 50.1), 32632),  # straddles 6°E: the zone holding the centre
    ],
)
def test_the_utm_zone_is_the_one_holding_the_area(bounds, epsg):
    assert utm_crs_for_bounds(*bounds).to_epsg() == epsg


def test_polar_areas_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="outside the UTM zones"):
        utm_crs_for_bounds(10.0, 85.0, 11.0, 86.0)


def test_points_and_geometries_round_trip_at_millimetre_level():
    crs = utm_crs_for_bounds(15.0, 58.53, 15.02, 58.54)
    lon = np.linspace(15.0, 15.02, 50)
    lat = np.linspace(58.53, 58.54, 50)
    x, y = lonlat2utm(lon, lat, crs)
    assert x.dtype == np.float64 and 400_000 < x.min() < 600_000
    back_lon, back_lat = utm2lonlat(x, y, crs)
    assert np.abs(back_lon - lon).max() < 1e-9 and np.abs(back_lat - lat).max() < 1e-9
    square = shapely.box(15.0, 58.53, 15.01, 58.54)
    projected = geometry_lonlat2utm(square, crs)
    assert 6.3e5 < projected.area < 6.6e5  # 0.01° × 0.01° at 58.5°N is about 580 m × 1113 m
    assert geometry_utm2lonlat(projected, crs).equals_exact(square, 1e-9)


def ecef_closed_form(lon, lat, h):
    """ECEF from geodetic: the prime vertical radius N = a / sqrt(1 - e² sin²φ)."""
    lam, phi = np.radians(lon), np.radians(lat)
    n = A / np.sqrt(1 - E2 * np.sin(phi) ** 2)
    return (
        (n + h) * np.cos(phi) * np.cos(lam),
        (n + h) * np.cos(phi) * np.sin(lam),
        (n * (1 - E2) + h) * np.sin(phi),
    )


def enu_rotation(lon0, lat0):
    """Rows are the east, north and up unit vectors at the origin, in ECEF."""
    lam, phi = np.radians(lon0), np.radians(lat0)
    return np.array(
        [
            [-np.sin(lam), np.cos(lam), 0.0],
            [-np.sin(phi) * np.cos(lam), -np.sin(phi) * np.sin(lam), np.cos(phi)],
            [np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)],
        ]
    )


def test_geodetic2ecef_matches_the_closed_form():
    x, y, z = geodetic2ecef(LON, LAT, H)
    ex, ey, ez = ecef_closed_form(LON, LAT, H)
    assert x.dtype == np.float64 and x.shape == LON.shape
    assert np.abs(np.c_[x - ex, y - ey, z - ez]).max() < 1e-6


def test_the_equator_and_pole_land_on_the_axes():
    x, y, z = geodetic2ecef([0.0, 90.0, 0.0], [0.0, 0.0, 90.0], [0.0, 0.0, 0.0])
    assert np.allclose(x, [A, 0, 0], atol=1e-6) and np.allclose(y, [0, A, 0], atol=1e-6)
    assert np.isclose(z[2], A * (1 - F), atol=1e-6)  # the polar radius b


def test_ecef2geodetic_inverts_geodetic2ecef():
    lon, lat, h = ecef2geodetic(*geodetic2ecef(LON, LAT, H))
    assert np.abs(lon - LON).max() < 1e-11 and np.abs(lat - LAT).max() < 1e-11 and np.abs(h - H).max() < 1e-6


def test_scalars_and_broadcast_arrays_are_accepted():
    x, y, z = geodetic2ecef(15.0, 58.53, 100.0)
    assert x.shape == () and np.isclose(float(x), ecef_closed_form(15.0, 58.53, 100.0)[0])
    x, _, _ = geodetic2ecef(LON.reshape(2, 2), LAT.reshape(2, 2), 0.0)  # one height for a 2×2 grid
    assert x.shape == (2, 2)


def test_a_point_above_the_origin_is_straight_up_in_enu():
    lon0, lat0, h0 = ORIGIN
    e, n, u = geodetic2enu(lon0, lat0, h0 + 75.0, ORIGIN)
    assert abs(e) < 1e-6 and abs(n) < 1e-6 and abs(u - 75.0) < 1e-6


def test_ecef2enu_is_the_rotation_of_the_offset_from_the_origin():
    ecef = np.column_stack(geodetic2ecef(LON, LAT, H))
    origin = np.array(ecef_closed_form(*ORIGIN))
    expected = (ecef - origin) @ enu_rotation(*ORIGIN[:2]).T
    enu = np.column_stack(ecef2enu(*ecef.T, ORIGIN))
    assert np.abs(enu - expected).max() < 1e-6


def test_east_and_north_point_east_and_north():
    lon0, lat0, h0 = ORIGIN
    e, n, _ = geodetic2enu(lon0 + 0.001, lat0, h0, ORIGIN)
    assert 55 < e < 60 and abs(n) < 0.01  # 0.001° of longitude at 58.5°N is about 58 m
    e, n, _ = geodetic2enu(lon0, lat0 + 0.001, h0, ORIGIN)
    assert abs(e) < 1e-6 and 111 < n < 112


def test_enu_round_trips_to_ecef_and_geodetic():
    e, n, u = geodetic2enu(LON, LAT, H, ORIGIN)
    lon, lat, h = enu2geodetic(e, n, u, ORIGIN)
    assert np.abs(lon - LON).max() < 1e-11 and np.abs(lat - LAT).max() < 1e-11 and np.abs(h - H).max() < 1e-6
    ecef = np.column_stack(geodetic2ecef(LON, LAT, H))
    back = np.column_stack(enu2ecef(*ecef2enu(*ecef.T, ORIGIN), ORIGIN))
    assert np.abs(back - ecef).max() < 1e-6


def test_an_enu_frame_is_a_crs_that_agrees_with_ecef2enu():
    crs = enu_crs(ORIGIN)
    ecef = np.column_stack(geodetic2ecef(LON, LAT, H))
    through_crs = reproject_xyz(ecef, ECEF, crs)
    assert np.abs(through_crs - np.column_stack(ecef2enu(*ecef.T, ORIGIN))).max() < 1e-6
    assert enu_crs(ORIGIN) is crs  # cached


def test_an_origin_in_a_bare_tuple_is_refused_since_its_order_cannot_be_told():
    with pytest.raises(TypeError, match="LonLatAlt"):
        geodetic2enu(15.0, 58.5, 0.0, (58.5, 15.0, 0.0))


def test_an_origin_off_the_ellipsoid_is_refused():
    with pytest.raises(ValueError, match="not a point on the ellipsoid"):
        ecef2enu(0.0, 0.0, 0.0, LonLatAlt(lon=15.0, lat=91.0, alt_m=0.0))


def test_geodetic2utm_keeps_the_ellipsoidal_height_and_round_trips():
    crs = utm_crs_for_bounds(LON.min(), LAT.min(), LON.max(), LAT.max())
    x, y, z = geodetic2utm(LON, LAT, H, crs)
    x2, y2 = lonlat2utm(LON, LAT, crs)
    assert np.abs(x - x2).max() < 1e-9 and np.abs(y - y2).max() < 1e-9 and np.array_equal(z, H)
    lon, lat, h = utm2geodetic(x, y, z, crs)
    assert np.abs(lon - LON).max() < 1e-11 and np.abs(lat - LAT).max() < 1e-11 and np.abs(h - H).max() < 1e-9


def test_reproject_xyz_from_ecef_to_utm_matches_the_geodetic_path():
    crs = pyproj.CRS.from_epsg(32633)
    ecef = np.column_stack(geodetic2ecef(LON, LAT, H))
    utm = reproject_xyz(ecef, ECEF, crs)
    assert utm.shape == (4, 3) and utm.dtype == np.float64
    assert np.abs(utm - np.column_stack(geodetic2utm(LON, LAT, H, crs))).max() < 1e-6


def test_reproject_xyz_converts_heights_with_the_horizontal_unit_of_a_2d_crs():
    # Oregon Lambert (EPSG:2992) is in international feet and has no vertical axis: z is in feet too.
    feet = pyproj.CRS.from_epsg(2992)
    xyz_ft = np.array([[636_500.0, 849_000.0, 400.0], [637_500.0, 850_000.0, 500.0]])  # Autzen Stadium
    utm = reproject_xyz(xyz_ft, feet, 32610)
    assert np.allclose(utm[:, 2], xyz_ft[:, 2] * 0.3048)
    assert np.isclose(np.hypot(*(utm[1, :2] - utm[0, :2])), np.hypot(1000, 1000) * 0.3048, rtol=1e-3)
    assert np.abs(reproject_xyz(utm, 32610, feet) - xyz_ft).max() < 1e-6


def test_reproject_xyz_refuses_a_bad_shape():
    with pytest.raises(ValueError, match="N×3"):
        reproject_xyz(np.zeros((3, 2)), ECEF, WGS84_3D)


@pytest.mark.parametrize(
    "crs, to_points, epsg",
    [
        (ECEF, lambda: np.column_stack(geodetic2ecef(LON, LAT, H)), 32633),
        (WGS84_3D, lambda: np.column_stack([LON, LAT, H]), 32633),
        (pyproj.CRS.from_epsg(32633), lambda: np.column_stack(lonlat2utm(LON, LAT, pyproj.CRS(32633)) + (H,)), 32633),
        (enu_crs(LonLatAlt(-123.07, 44.05, 0.0)), lambda: np.array([[10.0, -20.0, 5.0]]), 32610),  # Autzen, one point
        (ECEF, lambda: np.column_stack(geodetic2ecef(151.2, -33.87, 0.0)).reshape(1, 3), 32756),
    ],
)
def test_utm_crs_for_xyz_finds_the_zone_from_any_crs(crs, to_points, epsg):
    assert utm_crs_for_xyz(to_points(), crs).to_epsg() == epsg


def test_utm_crs_for_xyz_needs_points():
    with pytest.raises(ValueError, match="N ≥ 1"):
        utm_crs_for_xyz(np.empty((0, 3)), ECEF)
