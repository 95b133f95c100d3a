"""A map version's files: `DIR/v<NNNN>/{dem.tif, cloud.laz, version.json}`, whole or absent (flow step 7).

The robot's `skyfuse map get|follow` writes them, and the maps service with
`--store` writes the same beside its store. They go through a
`mapping.atomic.staged_folder`, so a reader never sees half a version. The
GeoTIFF is `mapping.terrain.export.write_geotiff`'s: the raster's bands are
already in the CRS's units, so it is written through a frame at the raster's
north-west corner with no vertical offset, which gives back the same values.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from mapping.atomic import staged_folder
from mapping.cloud import crs_units
from mapping.frame import MetricFrame
from mapping.terrain.dem import DEM, Grid
from services.bus.codec import Raster
from services.map_versions import MapVersion, cloud_bounds, raster_bounds

FILE_NAMES = ("dem.tif", "cloud.laz", "version.json")


def version_folder(out_dir: Path, map_version: int) -> Path:
    """`out_dir/v<NNNN>`: four digits, so the folders sort by version up to 9999."""
    return Path(out_dir) / f"v{map_version:04d}"


def write_map_version(out_dir: Path, version: MapVersion, bbox=None) -> Path:
    """Write `version` into `out_dir/v<NNNN>/`; returns that folder. OSError or CloudFileError leave it absent."""
    from mapping.io import write_cloud
    from mapping.terrain.export import write_geotiff

    folder = version_folder(out_dir, version.meta.map_version)
    with staged_folder(folder) as staging:
        dem, layers, frame = raster_dem(version.dem)
        write_geotiff(staging / "dem.tif", dem, layers, version.dem.crs, frame)
        if len(version.cloud):
            write_cloud(version.cloud, staging / "cloud.laz")
        info = {
            **version.meta.model_dump(mode="json"),
            "crs": version.dem.crs.to_string(),
            "dem_bounds": list(raster_bounds(version.dem)),
            "dem_shape": list(version.dem.shape),
            "cloud_bounds": list(cloud_bounds(version.cloud)) if len(version.cloud) else None,
            "bbox": None if bbox is None else list(bbox),
            "written_at": datetime.now(UTC).isoformat(),
        }
        (staging / "version.json").write_text(json.dumps(info, indent=2) + "\n")
    return folder


def raster_dem(raster: Raster) -> tuple[DEM, dict[str, np.ndarray], MetricFrame]:
    """The DEM, layers and frame that `write_geotiff` turns back into `raster`'s bands and geotransform."""
    west, px, _, north, _, _ = raster.geotransform
    units = crs_units(raster.crs)
    frame = MetricFrame(np.array([west, north, 0.0]), units, raster.crs)
    rows, cols = raster.shape
    grid = Grid(0.0, 0.0, px * units.horizontal_m, cols, rows)
    bands = raster.bands
    # write_geotiff converts metres to the CRS's units; these bands are in them already, so go to metres first.
    layers = {
        "elevation": bands["elevation"].astype(np.float64) * units.vertical_m,
        "variance": bands["variance"].astype(np.float64) * units.vertical_m**2,
        **{name: band for name, band in bands.items() if name not in ("elevation", "variance")},
    }
    zeros = np.zeros(raster.shape)
    dem = DEM(layers["elevation"], layers["variance"], zeros.astype(np.int64), zeros.astype(bool), grid)
    return dem, layers, frame
