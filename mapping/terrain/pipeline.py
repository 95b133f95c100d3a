"""From a georeferenced cloud to the terrain layers ground robots plan on.

The steps follow the radar terrain paper's mesh pipeline (outlier removal,
ground segmentation, grid, piecewise-linear surface), extended with what
elevation_mapping / grid_map give a ground robot (variance, traversability):

    project → local metres → low-noise + outlier filters → ground → DEM → objects → traversability

Every step works in local float64 metres (`MetricFrame`); the files go back
to the cloud's CRS and units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from mapping.cloud import GROUND_CLASS, CloudError, PointCloud
from mapping.frame import MetricFrame
from mapping.terrain.dem import DEM, DEMConfig, Grid, build_dem
from mapping.terrain.ground import SMRFConfig
from mapping.terrain.traversability import TraversabilityConfig, traversability
from mapping.timing import Stopwatch

Progress = Callable[[str], None]


class OutlierConfig(BaseModel):
    """The pre-filters: ELM low noise, then one-sided statistical outlier removal.

    The statistical filter is off for LiDAR-like clouds: it drops sparse real
    objects (a car seen in one pass of four) before they can be marked, and SMRF
    needs only the low noise gone. Noisy clouds turn it on (see noise_adapted).
    """

    model_config = ConfigDict(extra="forbid")

    low_noise: bool = True
    low_noise_cell_m: float = Field(10.0, gt=0)
    low_noise_threshold_m: float = Field(1.0, gt=0)
    statistical: bool = False
    statistical_k: int = Field(8, ge=1)
    statistical_std_ratio: float = Field(3.0, gt=0)


class DBSCANGroundConfig(BaseModel):
    """The radar paper's ground segmentation: the largest DBSCAN cluster near the sensed ground level."""

    model_config = ConfigDict(extra="forbid")

    # None: 1.5 × the median distance to the min_points-th neighbour, so the clusters follow the
    # cloud's density (the paper gives no value).
    eps_m: float | None = Field(None, gt=0)
    min_points: int = Field(10, ge=1)
    tolerance_m: float = Field(0.2, gt=0)
    # The ground level the drone sensed (altimeter minus height above ground), in metres in the
    # cloud's vertical datum. None: the 5th percentile of z, a stand-in when no flight log comes with the cloud.
    sensed_ground_z_m: float | None = None


class TerrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    resolution_m: float = Field(0.5, gt=0, description="DEM cell size in metres")
    ground: Literal["smrf", "dbscan"] = "smrf"
    # Vertical noise of the points, 1σ in metres. None: per point, the sensor's `sigma` attribute, else
    # √variance, else measured from the cloud (mapping.terrain.noise). Above NOISY_SIGMA_M (their median)
    # the thresholds adapt (see noise_adapted).
    noise_sigma_m: float | None = Field(None, gt=0)
    outliers: OutlierConfig = OutlierConfig()
    smrf: SMRFConfig = SMRFConfig()
    dbscan: DBSCANGroundConfig = DBSCANGroundConfig()
    dem: DEMConfig = DEMConfig()
    traversability: TraversabilityConfig = TraversabilityConfig()
    # Non-ground points this far above the DEM, at least `object_min_points` in a cell, mark it
    # as an object (car, post, wall).
    object_height_m: float = Field(0.3, gt=0)
    object_min_points: int = Field(1, ge=1)
    # ... and at least this many in its 3 × 3 neighbourhood: a camera's lone mismatch floating metres above
    # open ground is no obstacle, while a tree crown's sparse points have neighbours.
    object_support_points: int = Field(1, ge=1)
    # Cells that saw no ground (no ground point fused) beside an object are taken as the object's, up to
    # this far from a cell with a return of its own, through such cells only: under a crown or an eave,
    # in the shadow a tall object casts, nothing says the ground is free, and the DEM there is interpolated.
    object_claim_m: float = Field(4.0, ge=0)
    # ... and a run of such cells along a row or a column with object cells at both ends, up to this long,
    # is the object too: a dark roof that returned nothing between the walls that did.
    object_span_m: float = Field(20.0, ge=0)


LIDAR_SIGMA_M = 0.03
# No point is weighted as if better than this (a grazing LiDAR beam's vertical error tends to zero).
MIN_POINT_SIGMA_M = 0.005
# Above this vertical noise (radar, σ ≈ 0.3 m) fixed LiDAR thresholds fail: SMRF's 0.5 m band
# rejects half the bare earth and the 0.3 m object height flags noise as obstacles.
NOISY_SIGMA_M = 0.1
# Above this (radar, σ ≈ 0.3 m) multipath ghosts are expected: the statistical filter runs, objects need 2 returns.
GHOST_SIGMA_M = 0.2
# SMRF's band and the object height in sigmas of the noise: 3σ keeps 99.7 % of Gaussian ground.
NOISE_BAND_SIGMAS = 3.0


def point_sigmas(cloud: PointCloud, frame: MetricFrame, xyz_m: np.ndarray, config: TerrainConfig) -> np.ndarray:
    """Each point's vertical 1σ noise in metres: configured (one figure), else the sensor's `sigma`, else
    the square root of its `variance`, else measured from the cloud itself (`estimate_point_sigma`)."""
    if config.noise_sigma_m is not None:
        return np.full(len(xyz_m), config.noise_sigma_m)
    sigma = cloud.attributes.get("sigma")
    if sigma is not None and np.isfinite(sigma).any():
        sigma = sigma.astype(np.float64)  # a copy, changed in place below
    elif (variance := cloud.attributes.get("variance")) is not None and np.isfinite(variance).any():
        sigma = np.sqrt(variance.astype(np.float64)) * frame.units.vertical_m
    else:
        from mapping.terrain.noise import estimate_point_sigma

        return estimate_point_sigma(xyz_m)
    # In place on that float64 copy: no further N-point arrays.
    finite = np.isfinite(sigma)
    if not finite.all():
        sigma[~finite] = float(np.median(sigma[~np.isnan(sigma)]))  # np.nanmedian's figure
    return np.maximum(sigma, MIN_POINT_SIGMA_M, out=sigma)


def noise_sigma(sigmas_m: np.ndarray) -> float:
    """The cloud's vertical noise, one figure for the thresholds: the median of its points' sigmas."""
    return float(np.median(sigmas_m)) if len(sigmas_m) else LIDAR_SIGMA_M


def noise_adapted(config: TerrainConfig, sigma_m: float) -> TerrainConfig:
    """The config with its thresholds widened to the noise, for clouds noisier than NOISY_SIGMA_M.

    Ghosts below the ground would become SMRF's minimum surface, so the
    low-noise filter works on 1 m cells with a 2σ gap; SMRF's band and the
    object height grow to 3σ; the DEM gates each cell at 3σ about its median
    and smooths by one cell (the radar paper's proposed improvement). Above
    GHOST_SIGMA_M (radar) the statistical filter runs and an object cell needs
    two returns (a lone multipath ghost above the ground is no obstacle);
    a camera cloud (σ ≈ 0.1–0.2 m) keeps both off, since they drop the sparse
    points of tree crowns, which a dense matcher reconstructs only in part.
    LiDAR-like clouds keep the published defaults.
    """
    if sigma_m <= NOISY_SIGMA_M:
        return config.model_copy(update={"dem": config.dem.model_copy(update={"default_variance_m2": sigma_m**2})})
    outliers = config.outliers.model_copy(
        update={
            "low_noise_cell_m": min(config.outliers.low_noise_cell_m, 1.0),
            "low_noise_threshold_m": 2 * sigma_m,
            "statistical": config.outliers.statistical or sigma_m > GHOST_SIGMA_M,
        }
    )
    smrf = config.smrf.model_copy(update={"threshold_m": max(config.smrf.threshold_m, 3 * sigma_m)})
    dem = config.dem.model_copy(
        update={
            "default_variance_m2": sigma_m**2,
            "outlier_gate_sigmas": config.dem.outlier_gate_sigmas or 3.0,
            "smoothing_sigma_cells": max(config.dem.smoothing_sigma_cells, 1.0),
        }
    )
    return config.model_copy(
        update={
            "outliers": outliers,
            "smrf": smrf,
            "dem": dem,
            "object_height_m": max(config.object_height_m, 3 * sigma_m),
            "object_min_points": max(config.object_min_points, 2 if sigma_m > GHOST_SIGMA_M else 1),
            "object_support_points": max(config.object_support_points, 2),
        }
    )


@dataclass
class TerrainResult:
    """The terrain of one cloud, with the figures a user checks it by."""

    cloud: PointCloud  # in a projected CRS (reprojected if the input was geographic or geocentric)
    frame: MetricFrame
    kept: np.ndarray  # bool per point: survived the outlier filters
    ground: np.ndarray  # bool per point: ground (implies kept)
    dem: DEM
    objects: np.ndarray  # bool per cell: a non-ground point stands above the surface here
    traversability: np.ndarray  # per cell in [0, 1], NaN where unknown
    noise_sigma_m: float  # the vertical noise the thresholds were set for
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def ground_cloud(self) -> PointCloud:
        ground = self.cloud.select(self.ground)
        classes = np.full(len(ground), GROUND_CLASS, dtype=np.uint8)
        return PointCloud(ground.xyz, ground.crs, ground.origin, {**ground.attributes, "classification": classes})

    def summary(self) -> dict[str, int | float]:
        dem = self.dem
        observed = dem.count > 0
        known = np.isfinite(self.traversability)
        return {
            "points": len(self.cloud),
            "noise σ (m)": round(self.noise_sigma_m, 3),
            "outliers removed": int((~self.kept).sum()),
            "ground points": int(self.ground.sum()),
            "cells": dem.elevation.size,
            "cells observed": int(observed.sum()),
            "cells filled": int(dem.filled.sum()),
            "object cells": int(self.objects.sum()),
            "traversable cells (≥0.5)": int((self.traversability[known] >= 0.5).sum()),
            "unknown cells (no score)": int((~known).sum()),
        }


def projected_cloud(cloud: PointCloud) -> PointCloud:
    """The cloud in a projected CRS: geographic and geocentric (ECEF) clouds go to their UTM zone."""
    from mapping.geo import reproject_xyz, utm_crs_for_xyz

    crs = cloud.require_crs("a georeferenced terrain model")
    if crs.is_projected:
        return cloud
    if crs.is_geocentric:
        check_geocentric(cloud.world_xyz, crs)
    elif crs.is_geographic:
        check_geographic(cloud.world_xyz, crs)
    utm = utm_crs_for_xyz(cloud.world_xyz, crs)
    return cloud.with_xyz(reproject_xyz(cloud.world_xyz, crs, utm), utm)


# Terrain lies within this much of the ellipsoid (Dead Sea −430 m, Everest +8.8 km, plus geoid).
_MAX_TERRAIN_HEIGHT_M = 20_000.0


def check_geocentric(xyz: np.ndarray, crs) -> None:
    """Refuse a 'geocentric' cloud whose points are not near the Earth's surface: its CRS label is wrong.

    A file labelled EPSG:4978 that actually holds UTM metres (lone-star.copc.laz
    does) would otherwise be gridded 1,400 km underground, in the wrong zone.
    """
    from mapping.geo import ecef2geodetic

    sample = xyz[:: max(1, len(xyz) // 1000)]
    _, _, height = ecef2geodetic(sample[:, 0], sample[:, 1], sample[:, 2])
    worst = float(np.max(np.abs(height)))
    if worst > _MAX_TERRAIN_HEIGHT_M:
        raise CloudError(
            f"the CRS says geocentric ({crs.name}), but points lie {worst / 1000:,.0f} km from the ellipsoid; "
            "the file's CRS label is wrong: pass the right one with --crs (e.g. a UTM zone)"
        )


# No UAV survey spans a degree (111 km); a "geographic" cloud that does is metres read as degrees.
_MAX_GEOGRAPHIC_SPAN_DEG = 1.0


def check_geographic(xyz: np.ndarray, crs) -> None:
    """Refuse a 'geographic' cloud whose x, y are not longitudes and latitudes: its CRS label is wrong.

    `--crs EPSG:4326` on a cloud in metres would otherwise reach the UTM
    projection with "latitudes" of 6,480,000 or spread 50 m over 50°.
    """
    from mapping.geo import METRES_PER_DEGREE

    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    ranges = f"x {lo[0]:,.2f}…{hi[0]:,.2f}, y {lo[1]:,.2f}…{hi[1]:,.2f}"
    fix = "pass the cloud's projected CRS with --crs (e.g. its UTM zone, EPSG:326xx)"
    if lo[0] < -180 or hi[0] > 360 or lo[1] < -90 or hi[1] > 90:
        raise CloudError(
            f"the CRS {crs.name} is geographic (longitude, latitude in degrees), but the points lie outside "
            f"±180°/±90° ({ranges}): these are not degrees but likely metres; {fix}"
        )
    span = hi - lo
    if span.max() > _MAX_GEOGRAPHIC_SPAN_DEG:
        raise CloudError(
            f"the CRS {crs.name} is geographic (degrees), but the points span {span[0]:.3g}° × {span[1]:.3g}° "
            f"({ranges}), {span.max() * METRES_PER_DEGREE / 1000:,.0f} km, no UAV survey's extent: "
            f"are they metres? {fix}"
        )


def build_terrain(
    cloud: PointCloud, config: TerrainConfig | None = None, progress: Progress | None = None, aligned: bool = False
) -> TerrainResult:
    """Filter, segment, grid and score one cloud; see the module docstring for the steps.

    `aligned` puts the cells on the CRS's lattice of `resolution_m` (edges at whole multiples of it), so the
    DEMs of a growing cloud (the map service's versions) share their cells instead of following its corner.
    """
    config = config or TerrainConfig()
    progress = progress or (lambda step: None)
    if len(cloud) == 0:
        raise CloudError("the cloud is empty: no points to build a terrain from")
    stopwatch = Stopwatch()

    progress("projecting")
    with stopwatch.stage("project"):
        cloud = projected_cloud(cloud)
        frame = MetricFrame.for_cloud(cloud)
        if aligned:
            step = config.resolution_m / frame.units.horizontal_m
            corner = np.floor(frame.origin[:2] / step) * step
            frame = MetricFrame.for_cloud(cloud, np.array([*corner, frame.origin[2]]))
        xyz = frame.to_metric(cloud.world_xyz)
        # The DEM's size is known now: refuse a resolution too fine before the slow steps, not after.
        Grid.covering(xyz[:, 0], xyz[:, 1], config.resolution_m, config.dem.max_cells)
        sigmas = point_sigmas(cloud, frame, xyz, config)
        sigma_m = noise_sigma(sigmas)
        config = noise_adapted(config, sigma_m)

    progress("removing outliers")
    with stopwatch.stage("outliers"):
        kept = remove_outliers(xyz, config.outliers)
    if kept.sum() < 3:
        raise CloudError(f"only {int(kept.sum())} of {len(xyz)} points survive the outlier filters")

    progress(f"segmenting ground ({config.ground})")
    with stopwatch.stage("ground"):
        ground = np.zeros(len(xyz), dtype=bool)
        if not kept.all():  # the outliers let go: the metric arrays packed to the kept points, not copied
            xyz, sigmas = packed_rows(xyz, kept), packed_rows(sigmas, kept)
        # Per-point bands on noisy clouds only: a LiDAR cloud keeps SMRF's published band everywhere.
        bands = None if sigma_m <= NOISY_SIGMA_M else sigmas
        ground[kept] = segment_ground(xyz, config, frame, progress, bands)
    if ground.sum() < 3:
        raise CloudError(f"ground segmentation kept only {int(ground.sum())} points; a DEM needs at least 3")

    progress(f"gridding at {config.resolution_m:g} m")
    with stopwatch.stage("dem"):
        # Inverse-variance fusion with each point's own sigma: a camera point seen from far counts for less.
        # The points split once, the ground packed into the front of the whole-cloud metric arrays themselves
        # (no second 30 M-point copy beside them): build_dem's temporaries take the rest's place.
        kept_ground = ground[kept]  # xyz and sigmas hold the kept points
        other_xyz = xyz[~kept_ground]
        ground_xyz, ground_variance = packed_rows(xyz, kept_ground), packed_rows(sigmas, kept_ground)
        del xyz, sigmas
        dem = build_dem(
            ground_xyz,
            config.resolution_m,
            np.square(ground_variance, out=ground_variance),
            config.dem,
            progress=progress,
        )
        del ground_xyz, ground_variance

    progress("scoring traversability")
    with stopwatch.stage("traversability"):
        objects = object_cells(
            dem,
            other_xyz,
            config.object_height_m,
            config.object_min_points,
            config.object_support_points,
            config.object_claim_m,
            config.object_span_m,
        )
        score = traversability(
            dem.elevation, config.resolution_m, config.traversability, variance=dem.variance, object_mask=objects
        )

    return TerrainResult(cloud, frame, kept, ground, dem, objects, score, sigma_m, stopwatch.as_dict())


def remove_outliers(xyz_m: np.ndarray, config: OutlierConfig) -> np.ndarray:
    """Keep mask after ELM low-noise removal, then one-sided statistical outlier removal."""
    from mapping.filters import elm_low_noise, statistical_outliers

    kept = np.ones(len(xyz_m), dtype=bool)
    if config.low_noise:
        kept &= elm_low_noise(xyz_m, config.low_noise_cell_m, config.low_noise_threshold_m)
    if config.statistical and kept.sum() > config.statistical_k:
        index = np.flatnonzero(kept)
        kept[index] = statistical_outliers(xyz_m[index], config.statistical_k, config.statistical_std_ratio)
    return kept


def packed_rows(array: np.ndarray, mask: np.ndarray, chunk: int = 2_000_000) -> np.ndarray:
    """`array[mask]`, written over the front of `array` itself, which it consumes: no second N-row array.

    Chunk by chunk in order, each chunk's rows copied out before they are written: a row only moves
    towards the front, over rows already read.
    """
    filled = 0
    for start in range(0, len(array), chunk):
        rows = array[start : start + chunk][mask[start : start + chunk]]
        array[filled : filled + len(rows)] = rows
        filled += len(rows)
    return array[:filled]


def segment_ground(
    xyz_m: np.ndarray,
    config: TerrainConfig,
    frame: MetricFrame,
    progress: Progress | None = None,
    sigmas_m: np.ndarray | None = None,
) -> np.ndarray:
    """Ground mask by the configured method: SMRF for real aerial data, the paper's DBSCAN for radar.

    With `sigmas_m` (each point's vertical noise), SMRF's band around its provisional DEM is at least
    `NOISE_BAND_SIGMAS` × the point's own sigma: a far, noisy camera point is judged by its own noise.
    """
    from mapping.terrain.ground import dbscan_ground, smrf_ground

    if config.ground == "smrf":
        band = None if sigmas_m is None else np.maximum(config.smrf.threshold_m, NOISE_BAND_SIGMAS * sigmas_m)
        return smrf_ground(xyz_m, config.smrf, progress, threshold_m=band)
    db = config.dbscan
    if db.sensed_ground_z_m is not None:  # metres in the cloud's vertical datum → the local frame
        sensed = db.sensed_ground_z_m - frame.origin[2] * frame.units.vertical_m
    else:
        sensed = float(np.percentile(xyz_m[:, 2], 5))
    eps = db.eps_m if db.eps_m is not None else density_eps(xyz_m, db.min_points)
    try:
        return dbscan_ground(xyz_m, sensed, eps_m=eps, min_points=db.min_points, tolerance_m=db.tolerance_m)
    except ValueError as exc:  # no cluster near the sensed ground: a finding about this cloud, not a bug
        raise CloudError(f"DBSCAN ground segmentation failed: {exc}") from None


def density_eps(xyz_m: np.ndarray, min_points: int, sample: int = 20_000) -> float:
    """A DBSCAN radius from the cloud's density: 1.5 × the median distance to the min_points-th neighbour."""
    from scipy.spatial import cKDTree

    picked = xyz_m[np.random.default_rng(0).choice(len(xyz_m), min(sample, len(xyz_m)), replace=False)]
    distances, _ = cKDTree(xyz_m).query(picked, k=min(min_points + 1, len(xyz_m)))
    return 1.5 * float(np.median(distances[:, -1]))


def object_cells(
    dem: DEM,
    other_xyz_m: np.ndarray,
    height_m: float,
    min_points: int = 1,
    support_points: int = 1,
    claim_m: float = 0.0,
    span_m: float = 0.0,
) -> np.ndarray:
    """Cells where a non-ground point stands more than `height_m` above the surface, with the cells beside
    them that saw no ground: within `claim_m` of them, and spans up to `span_m` between them (TerrainConfig)."""
    objects = np.zeros(dem.elevation.shape, dtype=bool)
    if len(other_xyz_m) == 0:
        return objects
    rows, cols, inside = dem.grid.cell_of(other_xyz_m[:, 0], other_xyz_m[:, 1])
    rows, cols, z = rows[inside], cols[inside], other_xyz_m[inside, 2]
    surface = dem.elevation[rows, cols]
    above = np.isfinite(surface) & (z - surface > height_m)
    hits = np.bincount(rows[above] * dem.grid.nx + cols[above], minlength=objects.size).reshape(objects.shape)
    objects = hits >= min_points
    if support_points > 1:
        objects &= ndimage.convolve(hits, np.ones((3, 3), hits.dtype), mode="constant") >= support_points
    if not objects.any():
        return objects
    unobserved = dem.count == 0
    # A sparse object leaves cells with no return of its own; where the cells beside it saw no ground
    # either (its elevation is interpolated: under a crown, an eave), the object claims them: always the
    # adjacent ones, and on through unobserved cells up to claim_m.
    steps = max(1, int(round(claim_m / dem.grid.resolution)))
    objects = ndimage.binary_dilation(objects, np.ones((3, 3), bool), iterations=steps, mask=unobserved | objects)
    span = int(round(span_m / dem.grid.resolution))
    if span > 0:
        objects |= unobserved_spans(objects, unobserved, span) | unobserved_spans(objects.T, unobserved.T, span).T
    return objects


def unobserved_spans(objects: np.ndarray, unobserved: np.ndarray, max_cells: int) -> np.ndarray:
    """Runs of unobserved non-object cells along each row, at most `max_cells` long, with an object cell at
    both ends."""
    gap = unobserved & ~objects
    rows, cols = gap.shape
    edges = np.diff(np.pad(gap, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    row, start = np.nonzero(edges == 1)  # a run covers columns start … end − 1; nonzero keeps them paired
    _, end = np.nonzero(edges == -1)
    closed = (start > 0) & (end < cols) & (end - start <= max_cells)
    row, start, end = row[closed], start[closed], end[closed]
    bounded = objects[row, start - 1] & objects[row, end]
    row, start, end = row[bounded], start[bounded], end[bounded]
    marks = np.zeros((rows, cols + 1), dtype=np.int32)
    np.add.at(marks, (row, start), 1)
    np.add.at(marks, (row, end), -1)
    return np.cumsum(marks, axis=1)[:, :cols] > 0
