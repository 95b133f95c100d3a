"""The planning frame: the UTM zone a scan is planned in, with its region and no-fly zones in metres.

Regions arrive as WGS84 lon/lat GeoJSON. The delegator works the zone out
once, from the region's bounds (DESIGN.md, Frames), when it expands a
scan-map; the partition, the plan's per-agent figures and the plan's files
then measure in that frame instead of picking the zone and projecting the
region again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import pyproj
import shapely

from mapping.geo import LonLat, geometry_lonlat2utm, geometry_utm2lonlat, lonlat2utm, utm_crs_for_geometry
from tst.geojson import Area


@dataclass(frozen=True)
class PlanningFrame:
    """A UTM CRS, and the scan's region and no-fly zones (each as given) projected into it."""

    crs: pyproj.CRS
    region: shapely.Geometry | None = None  # metres; None for a frame around hand-written leaves
    no_fly_zones: tuple[shapely.Geometry, ...] = ()  # metres

    @classmethod
    def for_scan(cls, region: Area, no_fly: Sequence[Area] = ()) -> PlanningFrame:
        """The frame of a scan's region: the UTM zone holding the centre of its lon/lat bounds."""
        region_lonlat = region.to_shapely()
        crs = utm_crs_for_geometry(region_lonlat)
        zones = tuple(geometry_lonlat2utm(zone.to_shapely(), crs) for zone in no_fly)
        return cls(crs, geometry_lonlat2utm(region_lonlat, crs), zones)

    @classmethod
    def around(cls, geom_lonlat: shapely.Geometry) -> PlanningFrame:
        """A frame with no region, in the UTM zone of a lon/lat geometry (a plan without a scan-map)."""
        return cls(utm_crs_for_geometry(geom_lonlat))

    @cached_property
    def no_fly(self) -> shapely.Geometry | None:
        """The union of the no-fly zones in metres, None without any."""
        return shapely.union_all(self.no_fly_zones) if self.no_fly_zones else None

    def to_metric(self, geom_lonlat: shapely.Geometry) -> shapely.Geometry:
        """A lon/lat geometry in this frame's metres."""
        return geometry_lonlat2utm(geom_lonlat, self.crs)

    def to_lonlat(self, geom: shapely.Geometry) -> shapely.Geometry:
        """A geometry in this frame's metres back in WGS84 lon/lat."""
        return geometry_utm2lonlat(geom, self.crs)

    def xy(self, position: LonLat) -> tuple[float, float]:
        """Easting and northing (m) of a position: a LonLat, or anything with .lon and .lat (a bid's)."""
        x, y = lonlat2utm(position.lon, position.lat, self.crs)
        return float(x), float(y)
