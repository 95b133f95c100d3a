"""A map version on the bus (issue 12, flow step 6): its meta, the query for it, its crop to a box.

A version is a pair of bulk payloads with one meta, `MapVersionMeta`:
`maps/<mid>/cloud` carries the fused cloud (`codec.encode_cloud`) and
`maps/<mid>/dem` the terrain layers as a north-up raster (`codec.encode_raster`:
elevation, variance and traversability, in the CRS's units, as the GeoTIFF
holds them). Versions count 1, 2, … per mission and only increase; the last
one of a mission that is done is `final`.

Pure pieces only, shared by the maps service and the robot's client, so
that neither imports the other: no bus, no files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError, field_validator

from mapping.cloud import PointCloud
from mapping.terrain.export import crs_bands, north_up_transform
from mapping.terrain.pipeline import TerrainResult
from services.bus.codec import Messages, Payload, PayloadError, Raster, decode_cloud, decode_raster
from services.common import describe

DEM_BANDS = ("elevation", "variance", "traversability")

# How an error reply starts, so the client can tell the cases apart (its exit codes) without a second schema.
UNKNOWN_MISSION = "unknown mission"
NO_MAP_YET = "no map yet"
BBOX_MISSES = "the bbox misses the map"

BBox = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax in the map's CRS


class MapVersionMeta(BaseModel):
    """The header meta of both layers of one version: which mission, which version, final or not, its points."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["map-version"] = "map-version"
    version: Literal[1] = 1
    mission: str = Field(min_length=1, max_length=128)
    map_version: int = Field(ge=1)
    final: bool = False
    points: int = Field(ge=0)


MAP_VERSIONS = Messages(MapVersionMeta)  # the answer of `maps/<mid>/version`


def version_meta(meta: dict[str, Any]) -> MapVersionMeta:
    """A bulk payload's meta as a MapVersionMeta; PayloadError naming the field otherwise."""
    try:
        return MapVersionMeta.model_validate(meta)
    except ValidationError as exc:
        raise PayloadError(f"map version header: {describe(exc)}") from None


class MapQuery(BaseModel):
    """A query on `maps/<mid>/<layer>` for the latest version cropped to `bbox` (the map's CRS)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["map-query"] = "map-query"
    version: Literal[1] = 1
    bbox: tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat]

    @field_validator("bbox")
    @classmethod
    def _ordered(cls, bbox: BBox) -> BBox:
        xmin, ymin, xmax, ymax = bbox
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"expected xmin < xmax and ymin < ymax, got {list(bbox)}")
        return bbox


MAP_QUERIES = Messages(MapQuery)


def decode_query(payload: Payload, encoding: zenoh.Encoding | None = None) -> MapQuery | None:
    """None for an empty payload (the whole latest version), else the MapQuery; PayloadError otherwise."""
    raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else payload
    if len(raw) == 0:
        return None
    return MAP_QUERIES.decode(raw, encoding)


def parse_bbox(text: str) -> BBox:
    """`xmin,ymin,xmax,ymax` as four numbers in order; ValueError saying what is wrong otherwise."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 4:
        raise ValueError(f"{text!r}: expected xmin,ymin,xmax,ymax (four numbers), got {len(parts)} values")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{text!r}: expected xmin,ymin,xmax,ymax, all numbers") from None
    try:
        return MapQuery(bbox=values).bbox  # type: ignore[arg-type]
    except ValidationError as exc:
        raise ValueError(f"{text!r}: {describe(exc, first_only=True)}") from None


def decode_cloud_layer(payload: Payload, encoding: zenoh.Encoding | None = None) -> tuple[MapVersionMeta, PointCloud]:
    """A `maps/<mid>/cloud` payload: its version meta and the fused cloud; PayloadError otherwise."""
    bulk = decode_cloud(payload, encoding)
    return version_meta(bulk.meta), bulk.data


def decode_dem_layer(payload: Payload, encoding: zenoh.Encoding | None = None) -> tuple[MapVersionMeta, Raster]:
    """A `maps/<mid>/dem` payload: its version meta and the raster with the DEM_BANDS; PayloadError otherwise."""
    bulk = decode_raster(payload, encoding)
    return version_meta(bulk.meta), check_dem_bands(bulk.data)


def paired_version(cloud: tuple[MapVersionMeta, PointCloud], dem: tuple[MapVersionMeta, Raster]) -> MapVersion:
    """The version the two layers make; PayloadError when they are of different versions or missions."""
    (cloud_meta, points), (dem_meta, raster) = cloud, dem
    if (cloud_meta.mission, cloud_meta.map_version) != (dem_meta.mission, dem_meta.map_version):
        raise PayloadError(
            f"the cloud is version {cloud_meta.map_version} of {cloud_meta.mission}, "
            f"the dem version {dem_meta.map_version} of {dem_meta.mission}"
        )
    return MapVersion(cloud_meta, points, raster)


def check_dem_bands(raster: Raster) -> Raster:
    """`raster` if it has the DEM_BANDS; PayloadError naming the missing ones otherwise."""
    missing = [name for name in DEM_BANDS if name not in raster.bands]
    if missing:
        raise PayloadError(f"the dem lacks the band(s) {', '.join(missing)}; a map dem has {', '.join(DEM_BANDS)}")
    return raster


def terrain_raster(result: TerrainResult) -> Raster:
    """The terrain layers the robots get (DEM_BANDS), as the GeoTIFF holds them: CRS units, NaN unknown."""
    dem = result.dem
    layers = {"elevation": dem.elevation, "variance": dem.variance, "traversability": result.traversability}
    bands = crs_bands(dem, layers, result.frame)
    return Raster(bands, north_up_transform(dem, result.frame), result.cloud.crs)


def crop_cloud(cloud: PointCloud, bbox: BBox) -> PointCloud:
    """The points whose x, y lie in `bbox` (edges included)."""
    xy = cloud.world_xyz[:, :2]
    xmin, ymin, xmax, ymax = bbox
    inside = (xy[:, 0] >= xmin) & (xy[:, 0] <= xmax) & (xy[:, 1] >= ymin) & (xy[:, 1] <= ymax)
    return cloud.select(inside)


def crop_raster(raster: Raster, bbox: BBox) -> Raster | None:
    """The cells of `raster` that `bbox` touches, with their geotransform; None when it touches none."""
    west, px, _, north, _, neg_py = raster.geotransform
    py = -neg_py
    rows, cols = raster.shape
    xmin, ymin, xmax, ymax = bbox
    c0, c1 = max(0, math.floor((xmin - west) / px)), min(cols, math.ceil((xmax - west) / px))
    r0, r1 = max(0, math.floor((north - ymax) / py)), min(rows, math.ceil((north - ymin) / py))
    if c1 <= c0 or r1 <= r0:
        return None
    bands = {name: band[r0:r1, c0:c1] for name, band in raster.bands.items()}
    return Raster(bands, (west + c0 * px, px, 0.0, north - r0 * py, 0.0, neg_py), raster.crs)


def raster_bounds(raster: Raster) -> BBox:
    """The raster's extent (xmin, ymin, xmax, ymax) in its CRS."""
    west, px, _, north, _, neg_py = raster.geotransform
    rows, cols = raster.shape
    return (west, north + rows * neg_py, west + cols * px, north)


def cloud_bounds(cloud: PointCloud) -> BBox:
    """The cloud's x, y extent in its CRS."""
    xy = cloud.world_xyz[:, :2]
    if len(xy) == 0:
        return (0.0, 0.0, 0.0, 0.0)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


@dataclass(frozen=True)
class MapVersion:
    """One version as the service holds it and a client receives it: the fused cloud and the terrain raster."""

    meta: MapVersionMeta
    cloud: PointCloud
    dem: Raster

    def cropped(self, bbox: BBox) -> MapVersion:
        """This version inside `bbox`; PayloadError when the box misses the map."""
        dem = crop_raster(self.dem, bbox)
        if dem is None:
            extent = ", ".join(f"{v:.2f}" for v in raster_bounds(self.dem))
            raise PayloadError(
                f"{BBOX_MISSES} of mission {self.meta.mission}: bbox {list(bbox)}, map extent [{extent}]"
            )
        cloud = crop_cloud(self.cloud, bbox)
        return MapVersion(self.meta.model_copy(update={"points": len(cloud)}), cloud, dem)


def is_final(
    done: bool,
    leaf_agents: frozenset[str],
    finished_agents: frozenset[str],
    quiet_for_s: float,
    grace_s: float,
    pending: frozenset[str] = frozenset(),
) -> bool:
    """Whether the next version is the mission's last (flow step 6).

    Once the mission is done, every leaf agent's last registered chunk is in.
    Should one be lost, the grace ends the wait: nothing came for `grace_s`
    since done and since the last chunk, and registration holds no agent's
    chunks (`pending`: it may be minutes into a backlog when the agents land,
    and quiet while one registration runs). A plan not heard names no leaf
    agents: then only the grace ends the wait.
    """
    if not done:
        return False
    if leaf_agents and leaf_agents <= finished_agents:
        return True
    return quiet_for_s >= grace_s and not pending


def publish_due(now: float, last_publish: float | None, interval_s: float, new_points: bool, final_ready: bool) -> bool:
    """Whether a version is due: new points and `interval_s` since the last one, or the final one is ready."""
    if final_ready:
        return True
    return new_points and (last_publish is None or now - last_publish >= interval_s)
