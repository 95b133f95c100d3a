"""Geodesy as flat functions named after their transform (pymap3d style), on arrays.

World geometry lives in the UTM zone of the mission area, picked by pyproj
from the area's bounds (DESIGN.md, Frames). Points move between WGS84 with
ellipsoidal heights (EPSG:4979), ECEF (EPSG:4978), UTM and a local ENU frame
(PROJ's topocentric conversion, EPSG method 9837); `reproject_xyz` moves N×3
points between any two CRSs. Arguments are lon-first, like pyproj's always_xy
(pymap3d's are lat-first): points are arrays named in that order, and a local
frame's origin is a `LonLatAlt`, so that its order cannot be confused.
Transformers are cached: building one costs far more than transforming a few
thousand points with it.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
import pyproj
import shapely
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from pyproj.enums import TransformDirection

WGS84 = pyproj.CRS.from_epsg(4326)  # lon/lat, always_xy order below


class LonLat(NamedTuple):
    """A WGS84 position in degrees, longitude first as in GeoJSON; named so the order cannot be confused."""

    lon: float
    lat: float


class LonLatAlt(NamedTuple):
    """A WGS84 position in degrees with its altitude in metres: AMSL, except where the function taking it says
    otherwise (an ENU origin's is the ellipsoidal height)."""

    lon: float
    lat: float
    alt_m: float


# A zero-area area of interest (one point) makes pyproj's zone query return nothing;
# widen it to a tiny box instead.
_MIN_AOI_DEG = 1e-6


def utm_crs_for_bounds(lon_min: float, lat_min: float, lon_max: float, lat_max: float) -> pyproj.CRS:
    """The WGS84 UTM zone CRS for a lon/lat bounding box: the zone holding its centre.

    pyproj's zone query costs tens of milliseconds, and a plan asks once per
    part; so it runs once per candidate zone and is cached.
    """
    if lon_max - lon_min < _MIN_AOI_DEG:
        lon_min, lon_max = lon_min - _MIN_AOI_DEG, lon_max + _MIN_AOI_DEG
    if lat_max - lat_min < _MIN_AOI_DEG:
        lat_min, lat_max = lat_min - _MIN_AOI_DEG, lat_max + _MIN_AOI_DEG
    centre_lon = 0.5 * (lon_min + lon_max)
    centre_lat = 0.5 * (lat_min + lat_max)
    if not -80.0 <= centre_lat <= 84.0:
        raise ValueError(f"latitude {centre_lat:.4f} is outside the UTM zones (80°S to 84°N)")
    zone = int((centre_lon + 180.0) // 6.0) % 60 + 1
    return _utm_zone(zone, centre_lat >= 0.0)


@lru_cache(maxsize=128)
def _utm_zone(zone: int, north: bool) -> pyproj.CRS:
    """The zone's CRS, confirmed against pyproj's database of UTM zones over the zone's band."""
    west = -180.0 + 6.0 * (zone - 1)
    band = (west + 1.0, 1.0, west + 5.0, 83.0) if north else (west + 1.0, -79.0, west + 5.0, -1.0)
    found = {int(info.code) for info in query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(*band))}
    code = (32600 if north else 32700) + zone
    if code not in found:
        raise ValueError(f"pyproj knows no WGS 84 UTM zone {zone}{'N' if north else 'S'}")
    return pyproj.CRS.from_epsg(code)


def utm_crs_for_geometry(geom_lonlat: shapely.Geometry) -> pyproj.CRS:
    """The UTM zone CRS for a WGS84 lon/lat geometry."""
    return utm_crs_for_bounds(*(float(v) for v in geom_lonlat.bounds))


def transformer(src: pyproj.CRS, dst: pyproj.CRS) -> pyproj.Transformer:
    """A cached lon/lat-ordered (always_xy) transformer between two CRSs."""
    # Keyed by the CRS's text: hashing a pyproj.CRS renders its WKT every time.
    return _transformer(src.srs, dst.srs)


@lru_cache(maxsize=256)
def _transformer(src: str, dst: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(pyproj.CRS(src), pyproj.CRS(dst), always_xy=True)


def lonlat2utm(lon, lat, crs: pyproj.CRS) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) to easting/northing (metres) in the UTM CRS `crs`."""
    x, y = transformer(WGS84, crs).transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.asarray(x, float), np.asarray(y, float)


def utm2lonlat(x, y, crs: pyproj.CRS) -> tuple[np.ndarray, np.ndarray]:
    """Easting/northing (metres) in `crs` to WGS84 lon/lat (degrees)."""
    lon, lat = transformer(crs, WGS84).transform(np.asarray(x, float), np.asarray(y, float))
    return np.asarray(lon, float), np.asarray(lat, float)


def geometry_lonlat2utm(geom: shapely.Geometry, crs: pyproj.CRS) -> shapely.Geometry:
    """Project a lon/lat shapely geometry into `crs`, vectorised over all its vertices."""
    t = transformer(WGS84, crs)
    return shapely.transform(geom, lambda xy: np.column_stack(t.transform(xy[:, 0], xy[:, 1])))


def geometry_utm2lonlat(geom: shapely.Geometry, crs: pyproj.CRS) -> shapely.Geometry:
    """Project a shapely geometry in `crs` back to WGS84 lon/lat."""
    t = transformer(crs, WGS84)
    return shapely.transform(geom, lambda xy: np.column_stack(t.transform(xy[:, 0], xy[:, 1])))


# --- Points in 3D: WGS84 ellipsoidal heights, ECEF, local ENU, and any CRS to any CRS --------------

WGS84_3D = pyproj.CRS.from_epsg(4979)  # lon, lat (degrees), ellipsoidal height (metres)
ECEF = pyproj.CRS.from_epsg(4978)  # WGS84 geocentric X, Y, Z (metres)

# A degree of latitude, for sizing things given in degrees; accurate to 0.6 %.
METRES_PER_DEGREE = 111_320.0


def _arrays(a, b, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three coordinate inputs (scalars or arrays) as broadcast float64 arrays."""
    return np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (a, b, c)))


def _run(t: pyproj.Transformer, a, b, c, inverse: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply `t` to three coordinates of any (broadcast) shape; float64 arrays of that shape."""
    a, b, c = _arrays(a, b, c)
    direction = TransformDirection.INVERSE if inverse else TransformDirection.FORWARD
    out = t.transform(a.ravel(), b.ravel(), c.ravel(), direction=direction)
    return tuple(np.asarray(v, dtype=np.float64).reshape(a.shape) for v in out)


def geodetic2ecef(lon, lat, h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) and ellipsoidal height (m), EPSG:4979, to ECEF X, Y, Z (m), EPSG:4978."""
    return _run(transformer(WGS84_3D, ECEF), lon, lat, h)


def ecef2geodetic(x, y, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF X, Y, Z (m) to WGS84 lon/lat (degrees) and ellipsoidal height (m)."""
    return _run(transformer(ECEF, WGS84_3D), x, y, z)


def _origin(origin: LonLatAlt) -> tuple[float, float, float]:
    """The ENU origin as (lon, lat, ellipsoidal height) floats; its alt_m is taken as the WGS84 ellipsoidal height."""
    if not isinstance(origin, LonLatAlt):  # a bare tuple could be in either order
        raise TypeError(f"an ENU origin is a LonLatAlt(lon=, lat=, alt_m=), not {type(origin).__name__}")
    lon0, lat0, h0 = float(origin.lon), float(origin.lat), float(origin.alt_m)
    if not (np.isfinite(lon0) and np.isfinite(h0) and -90.0 <= lat0 <= 90.0):
        raise ValueError(f"ENU origin (lon {lon0}, lat {lat0}, h {h0}) is not a point on the ellipsoid")
    return lon0, lat0, h0


@lru_cache(maxsize=64)
def _topocentric(lon0: float, lat0: float, h0: float, from_geodetic: bool) -> pyproj.Transformer:
    """ECEF (or lon/lat/h, through +proj=cart) to ENU about the origin: PROJ's topocentric conversion."""
    topocentric = f"+step +proj=topocentric +ellps=WGS84 +lon_0={lon0!r} +lat_0={lat0!r} +h_0={h0!r}"
    cart = "+step +proj=cart +ellps=WGS84 " if from_geodetic else ""
    return pyproj.Transformer.from_pipeline(f"+proj=pipeline {cart}{topocentric}")


def ecef2enu(x, y, z, origin: LonLatAlt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF X, Y, Z (m) to east, north, up (m) about the WGS84 point `origin` (alt_m: ellipsoidal height)."""
    return _run(_topocentric(*_origin(origin), False), x, y, z)


def enu2ecef(e, n, u, origin: LonLatAlt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """East, north, up (m) about the WGS84 point `origin` (alt_m: ellipsoidal height) to ECEF X, Y, Z (m)."""
    return _run(_topocentric(*_origin(origin), False), e, n, u, inverse=True)


def geodetic2enu(lon, lat, h, origin: LonLatAlt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) and ellipsoidal height (m) to east, north, up (m) about `origin`."""
    return _run(_topocentric(*_origin(origin), True), lon, lat, h)


def enu2geodetic(e, n, u, origin: LonLatAlt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """East, north, up (m) about `origin` to WGS84 lon/lat (degrees) and ellipsoidal height (m)."""
    return _run(_topocentric(*_origin(origin), True), e, n, u, inverse=True)


@lru_cache(maxsize=64)
def _enu_crs(lon0: float, lat0: float, h0: float) -> pyproj.CRS:
    # EPSG method 9837 (geographic/topocentric) on WGS 84 3D: the same conversion as ecef2enu,
    # but as a CRS, so that an ENU cloud carries its frame like any other (DESIGN.md, Frames).
    degree = 'ANGLEUNIT["degree",0.0174532925199433]'
    metre = 'LENGTHUNIT["metre",1]'
    return pyproj.CRS(
        f'PROJCRS["Local ENU at lon {lon0!r}, lat {lat0!r}, h {h0!r} (WGS 84)",'
        'BASEGEOGCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563]],'
        f'PRIMEM["Greenwich",0],CS[ellipsoidal,3],AXIS["lat",north,{degree}],AXIS["lon",east,{degree}],'
        f'AXIS["h",up,{metre}]],'
        'CONVERSION["WGS 84 topocentric",METHOD["Geographic/topocentric conversions",ID["EPSG",9837]],'
        f'PARAMETER["Latitude of topocentric origin",{lat0!r},{degree},ID["EPSG",8834]],'
        f'PARAMETER["Longitude of topocentric origin",{lon0!r},{degree},ID["EPSG",8835]],'
        f'PARAMETER["Ellipsoidal height of topocentric origin",{h0!r},{metre},ID["EPSG",8836]]],'
        f'CS[Cartesian,3],AXIS["(E)",east,{metre}],AXIS["(N)",north,{metre}],AXIS["(U)",up,{metre}]]'
    )


def enu_crs(origin: LonLatAlt) -> pyproj.CRS:
    """The local ENU frame about the WGS84 point `origin` (alt_m: ellipsoidal height) as a CRS, for tagging
    simulated clouds."""
    return _enu_crs(*_origin(origin))


def geodetic2utm(lon, lat, h, crs: pyproj.CRS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) and ellipsoidal height (m) to easting, northing (m) and height (m) in `crs`."""
    return _run(transformer(WGS84_3D, _to_3d(crs)), lon, lat, h)


def utm2geodetic(x, y, z, crs: pyproj.CRS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Easting, northing and ellipsoidal height (m) in the UTM CRS `crs` to WGS84 lon/lat (degrees) and height (m)."""
    return _run(transformer(_to_3d(crs), WGS84_3D), x, y, z)


def _is_3d(crs: pyproj.CRS) -> bool:
    """Whether the CRS has a third axis (geocentric, geographic 3D, a 3D projected CRS or a compound CRS)."""
    return len(crs.axis_info) >= 3


def _to_3d(crs: pyproj.CRS) -> pyproj.CRS:
    return crs if _is_3d(crs) else _promoted(crs.srs)


@lru_cache(maxsize=64)
def _promoted(srs: str) -> pyproj.CRS:
    return pyproj.CRS(srs).to_3d()


def _height_unit_m(crs_2d: pyproj.CRS) -> float:
    """Metres per unit of z beside a 2D CRS: its horizontal unit, as mapping.cloud.crs_units says; metres
    beside degrees."""
    factor = crs_2d.axis_info[0].unit_conversion_factor
    return 1.0 if crs_2d.is_geographic else factor


def reproject_xyz(xyz: np.ndarray, src_crs, dst_crs) -> np.ndarray:
    """N×3 points from `src_crs` to `dst_crs` (lon/lat order for geographic CRSs), as float64.

    Heights follow the CRSs. When either side has a third axis (ECEF, EPSG:4979,
    a compound CRS, an ENU frame) the transform is 3D, and a 2D side's z is
    taken as an ellipsoidal height. Between two 2D CRSs z is only rescaled. A
    2D CRS's z is in its horizontal unit (metres beside degrees), as in
    `mapping.cloud.crs_units`: autzen's heights are in feet like its eastings.
    """
    src, dst = pyproj.CRS.from_user_input(src_crs), pyproj.CRS.from_user_input(dst_crs)
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be N×3, got shape {xyz.shape}")
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if not _is_3d(src) and not _is_3d(dst):
        out = transformer(src, dst).transform(x, y)
        out = (*out, z * (_height_unit_m(src) / _height_unit_m(dst)))
    else:
        z_in = z if _is_3d(src) else z * _height_unit_m(src)
        out = transformer(_to_3d(src), _to_3d(dst)).transform(x, y, z_in)
        if not _is_3d(dst):
            out = (out[0], out[1], np.asarray(out[2]) / _height_unit_m(dst))
    result = np.column_stack([np.asarray(v, dtype=np.float64) for v in out])
    broken = ~np.isfinite(result).all(axis=1) & np.isfinite(xyz).all(axis=1)
    if broken.any():
        raise ValueError(f"{int(broken.sum())} of {len(xyz)} points fall outside {dst.name!r}'s domain")
    return result


# Enough points to find a cloud's lon/lat bounds, plus each source axis's extremes.
_ZONE_SAMPLE = 4096


def utm_crs_for_xyz(xyz: np.ndarray, crs) -> pyproj.CRS:
    """The UTM zone CRS for N×3 points given in any CRS (ECEF, UTM, feet LCC, ENU): the zone holding
    their lon/lat bounds' centre."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise ValueError(f"need N×3 points, N ≥ 1, to choose a UTM zone; got shape {xyz.shape}")
    if len(xyz) > _ZONE_SAMPLE:
        picks = np.r_[np.linspace(0, len(xyz) - 1, _ZONE_SAMPLE).astype(int), xyz.argmin(0), xyz.argmax(0)]
        xyz = xyz[picks]
    lonlat = reproject_xyz(xyz, crs, WGS84_3D)
    (lon_min, lat_min), (lon_max, lat_max) = lonlat[:, :2].min(0), lonlat[:, :2].max(0)
    return utm_crs_for_bounds(float(lon_min), float(lat_min), float(lon_max), float(lat_max))
