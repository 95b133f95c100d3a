"""GeoJSON geometry in TST parameters: WGS84 lon/lat polygons, checked on load.

Regions and no-fly zones reach the planner as GeoJSON (RFC 7946) geometry
objects. They are validated here, once, so that every later stage can assume
closed rings, coordinates in range and a valid (OGC simple-feature) polygon.
"""

from __future__ import annotations

from typing import Annotated, Literal

import shapely
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from shapely.geometry import shape
from shapely.validation import explain_validity

Position = Annotated[list[float], Field(min_length=2, max_length=3)]
Ring = Annotated[list[Position], Field(min_length=4)]


def _check_ring(ring: list[list[float]], what: str) -> None:
    for i, pos in enumerate(ring):
        lon, lat = pos[0], pos[1]
        if not -180.0 <= lon <= 180.0:
            raise ValueError(f"{what} position {i}: longitude {lon} is outside [-180, 180]")
        if not -90.0 <= lat <= 90.0:
            raise ValueError(f"{what} position {i}: latitude {lat} is outside [-90, 90]")
    if ring[0][:2] != ring[-1][:2]:
        raise ValueError(f"{what} is not closed: the first and last positions differ")


class GeoPolygon(BaseModel):
    """A GeoJSON Polygon: an exterior ring followed by optional holes."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    type: Literal["Polygon"] = "Polygon"
    coordinates: Annotated[list[Ring], Field(min_length=1)]

    @field_validator("coordinates")
    @classmethod
    def _rings_are_sane(cls, rings: list[list[list[float]]]) -> list[list[list[float]]]:
        for k, ring in enumerate(rings):
            _check_ring(ring, "exterior ring" if k == 0 else f"hole {k}")
        return rings

    @model_validator(mode="after")
    def _is_valid_polygon(self) -> GeoPolygon:
        geom = self.to_shapely()
        if not geom.is_valid:
            raise ValueError(f"polygon is not valid: {explain_validity(geom)}")
        if geom.area == 0.0:
            raise ValueError("polygon has zero area")
        return self

    def to_shapely(self) -> shapely.Polygon:
        return shape(self.model_dump())

    @classmethod
    def from_shapely(cls, geom: shapely.Polygon) -> GeoPolygon:
        """The polygon wound as RFC 7946 §3.1.6 asks: exterior counter-clockwise, holes clockwise."""
        return cls.model_validate(shapely.geometry.mapping(shapely.orient_polygons(geom, exterior_cw=False)))


class GeoMultiPolygon(BaseModel):
    """A GeoJSON MultiPolygon (used for no-fly zones)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    type: Literal["MultiPolygon"] = "MultiPolygon"
    coordinates: Annotated[list[Annotated[list[Ring], Field(min_length=1)]], Field(min_length=1)]

    @field_validator("coordinates")
    @classmethod
    def _rings_are_sane(cls, polygons):
        for p, rings in enumerate(polygons):
            for k, ring in enumerate(rings):
                _check_ring(ring, f"polygon {p} " + ("exterior ring" if k == 0 else f"hole {k}"))
        return polygons

    @model_validator(mode="after")
    def _is_valid_polygon(self) -> GeoMultiPolygon:
        geom = self.to_shapely()
        if not geom.is_valid:
            raise ValueError(f"multipolygon is not valid: {explain_validity(geom)}")
        return self

    def to_shapely(self) -> shapely.MultiPolygon:
        return shape(self.model_dump())


Area = Annotated[GeoPolygon | GeoMultiPolygon, Field(discriminator="type")]
