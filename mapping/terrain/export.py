"""A DEM's files: a multi-band GeoTIFF (rasterio) and a surface mesh (PLY, Open3D).

Both go back from the DEM's local metres to the CRS, through the
`MetricFrame` the DEM was built in: x_crs = origin_x + x_m / metres-per-unit,
and likewise for y and z. A DEM of autzen_trim, whose CRS is in feet, thus
has pixels of resolution_m / 0.3048 ft and elevations in feet.

- **GeoTIFF.** Float32 bands, one per layer, each named in its band
  description. Row 0 is the north edge, as in the DEM, so the affine
  transform is a plain north-up one. Nodata is NaN, and every band is NaN
  where the DEM has no elevation, but for traversability 0 where an object
  claimed such a cell (nothing seen of the ground, something seen standing
  on it: blocked, not unknown). Elevation
  is in the CRS's vertical unit and variance in that unit squared. Other
  layers (count, filled as 0/1, traversability) have no unit and are
  written as given. A layer may be NaN where the elevation is not:
  traversability is unknown where its window holds too few cells for a
  plane. GDAL's nodata is per band, so QGIS and other GDAL readers see such
  cells as nodata in that band alone. The traversability and filled bands
  say what their NaN means in a `meaning` tag.
- **Mesh.** One vertex per cell centre with an elevation, and two triangles
  per 2 × 2 block of such cells (one if only three hold data). Triangles
  wind anticlockwise seen from above, so the normals point up. Vertices are
  absolute CRS coordinates: Open3D 0.20 writes PLY vertices as `double`
  (checked in tests/test_terrain_export.py), so UTM eastings keep
  sub-millimetre precision and no offset is needed. Only `.ply` is
  accepted: Open3D's STL and OBJ writers would round to float32 or text.

Files are written to a temporary name in the target folder and then renamed
over the target, so a failed write never leaves a partial file. The ground
points as LAZ are `mapping.io.write_cloud`'s job.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pyproj

from mapping.atomic import replaced_atomically
from mapping.cloud import Units, crs_units
from mapping.frame import MetricFrame
from mapping.terrain.dem import DEM

# Layers that are lengths or squared lengths, and so change with the CRS's vertical unit.
ELEVATION_LAYERS = frozenset({"elevation"})
VARIANCE_LAYERS = frozenset({"variance"})
# Layers in which a cell without elevation may still be known blocked (0): an object stands where no ground
# was seen (pipeline.object_cells claims it). Elsewhere, no elevation is unknown in every band.
BLOCKED_WITHOUT_ELEVATION = frozenset({"traversability"})
# What a band's values mean, for layers whose NaN is a state of its own, not a missing value.
BAND_MEANINGS = {
    "traversability": "0 blocked .. 1 free (0 also where an object stands on unseen ground); NaN (nodata) "
    "unknown: no data within the DEM's fill distance, or too few cells for a plane",
    "filled": "1 interpolated from the TIN, 0 observed; NaN (nodata) unknown",
}


def write_geotiff(
    path: os.PathLike | str,
    dem: DEM,
    layers: Mapping[str, np.ndarray] | None = None,
    crs: pyproj.CRS | str | int | None = None,
    frame: MetricFrame | None = None,
) -> Path:
    """Write `layers` (default: elevation, variance, count, filled) as a north-up float32 GeoTIFF.

    `crs` defaults to the frame's; `frame` defaults to local metres at the
    CRS origin, which suits a DEM built on coordinates already in a metric CRS.
    """
    import rasterio
    from rasterio.transform import Affine

    crs, frame = _crs_and_frame(crs, frame)
    if layers is None:
        layers = {"elevation": dem.elevation, "variance": dem.variance, "count": dem.count, "filled": dem.filled}
    bands = list(crs_bands(dem, layers, frame).values())
    grid = dem.grid
    west, pixel, _, north, _, _ = north_up_transform(dem, frame)
    profile = dict(
        driver="GTiff",
        width=grid.nx,
        height=grid.ny,
        count=len(bands),
        dtype="float32",
        crs=rasterio.crs.CRS.from_wkt(crs.to_wkt()),
        transform=Affine(pixel, 0.0, west, 0.0, -pixel, north),
        nodata=np.nan,
        compress="deflate",
        predictor=3,  # the floating-point predictor
    )
    if grid.nx >= 256 and grid.ny >= 256:
        profile.update(tiled=True, blockxsize=256, blockysize=256)
    vertical = _unit_name(crs, vertical=True)
    with replaced_atomically(path) as tmp:
        with rasterio.open(tmp, "w", **profile) as tif:
            for index, (name, band) in enumerate(zip(layers, bands), start=1):
                tif.write(band, index)
                tif.set_band_description(index, name)
                if name in ELEVATION_LAYERS:
                    tif.set_band_unit(index, vertical)
                elif name in VARIANCE_LAYERS:
                    tif.set_band_unit(index, f"{vertical}^2")
                if name in BAND_MEANINGS:
                    tif.update_tags(index, meaning=BAND_MEANINGS[name])
            tif.update_tags(resolution_m=f"{grid.resolution:g}", nodata="NaN where the DEM has no elevation")
    return Path(path)


def crs_bands(dem: DEM, layers: Mapping[str, np.ndarray], frame: MetricFrame) -> dict[str, np.ndarray]:
    """`layers` as the GeoTIFF's float32 bands: in the CRS's units, NaN where the DEM has no elevation
    (traversability keeps its 0 there: blocked, not unknown). The map service sends these on the bus."""
    if not layers:
        raise ValueError("no layers to write")
    outside = ~np.isfinite(dem.elevation)
    bands = {}
    for name, layer in layers.items():
        array = np.asarray(layer, dtype=np.float64)
        if array.shape != dem.grid.shape:
            raise ValueError(f"layer {name!r} has shape {array.shape}, the DEM's grid {dem.grid.shape}")
        unknown = outside & ~(array == 0.0) if name in BLOCKED_WITHOUT_ELEVATION else outside
        bands[name] = np.where(unknown, np.nan, _to_crs_units(name, array, frame)).astype(np.float32)
    return bands


def north_up_transform(dem: DEM, frame: MetricFrame) -> tuple[float, float, float, float, float, float]:
    """GDAL's geotransform of the DEM's grid in the CRS: (west, pixel, 0, north, 0, −pixel)."""
    grid, units = dem.grid, frame.units
    pixel = grid.resolution / units.horizontal_m
    west = float(frame.origin[0] + grid.x0 / units.horizontal_m)
    north = float(frame.origin[1] + grid.y0 / units.horizontal_m)
    return (west, pixel, 0.0, north, 0.0, -pixel)


def write_mesh(path: os.PathLike | str, dem: DEM, frame: MetricFrame | None = None) -> Path:
    """Write the DEM's surface as a PLY triangle mesh in absolute CRS coordinates (float64 vertices)."""
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"a mesh is written as PLY (float64 vertices); {path.name!r} is not a .ply path")
    frame = frame or MetricFrame(np.zeros(3), Units(1.0, 1.0), None)
    vertices, triangles = surface_mesh(dem)
    if len(triangles) == 0:
        raise ValueError("the DEM has no 2 × 2 block with three cells of elevation: there is no surface to mesh")
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(frame.to_world(vertices)), o3d.utility.Vector3iVector(triangles)
    )
    with replaced_atomically(path) as tmp:
        ok = o3d.io.write_triangle_mesh(
            str(tmp),
            mesh,
            write_ascii=False,
            compressed=False,
            write_vertex_normals=False,
            write_vertex_colors=False,
            write_triangle_uvs=False,
            print_progress=False,
        )
        if not ok:
            raise OSError(f"Open3D could not write the mesh to {tmp}")
    return path


def surface_mesh(dem: DEM) -> tuple[np.ndarray, np.ndarray]:
    """(vertices N×3 in local metres, triangles M×3) of the cells with elevation, anticlockwise from above.

    Vertices no triangle uses (an isolated cell) are left out.
    """
    valid = np.isfinite(dem.elevation)
    x, y = dem.grid.centres()
    index = np.full(valid.shape, -1, dtype=np.int64)
    index[valid] = np.arange(int(valid.sum()))
    # The corners of each 2 × 2 block, in anticlockwise order seen from above: SW, SE, NE, NW.
    corners = np.stack([index[1:, :-1], index[1:, 1:], index[:-1, 1:], index[:-1, :-1]], axis=-1).reshape(-1, 4)
    present = corners >= 0
    full = corners[present.all(axis=1)]
    # Any three corners taken in that cyclic order still wind anticlockwise.
    three = corners[present.sum(axis=1) == 3]
    three = three[three >= 0].reshape(-1, 3)
    triangles = np.concatenate([full[:, [0, 1, 2]], full[:, [0, 2, 3]], three])
    rows, cols = np.nonzero(valid)
    vertices = np.column_stack([x[cols], y[rows], dem.elevation[valid]])
    used = np.zeros(len(vertices), dtype=bool)
    used[triangles.ravel()] = True
    renumber = np.cumsum(used) - 1
    return vertices[used], renumber[triangles]


def _crs_and_frame(crs, frame: MetricFrame | None) -> tuple[pyproj.CRS, MetricFrame]:
    """The CRS to tag and the frame to convert through; they must agree on units."""
    if crs is None and frame is not None:
        crs = frame.crs
    if crs is None:
        raise ValueError("a GeoTIFF needs a CRS: pass crs, or a frame that has one")
    crs = pyproj.CRS.from_user_input(crs)
    units = crs_units(crs)
    if frame is None:
        frame = MetricFrame(np.zeros(3), units, crs)
    elif not np.allclose([frame.units.horizontal_m, frame.units.vertical_m], [units.horizontal_m, units.vertical_m]):
        raise ValueError(
            f"the frame's units ({frame.units.horizontal_m} m, {frame.units.vertical_m} m per unit) are not "
            f"those of CRS {crs.name!r} ({units.horizontal_m} m, {units.vertical_m} m)"
        )
    return crs, frame


def _to_crs_units(name: str, layer: np.ndarray, frame: MetricFrame) -> np.ndarray:
    if name in ELEVATION_LAYERS:
        return frame.origin[2] + layer / frame.units.vertical_m
    if name in VARIANCE_LAYERS:
        return layer / frame.units.vertical_m**2
    return layer


def _unit_name(crs: pyproj.CRS, vertical: bool) -> str:
    """The name of the CRS's vertical axis unit (its horizontal one when it has no vertical axis)."""
    axes = crs.axis_info
    wanted = [a for a in axes if a.direction in ("up", "down")] if vertical else []
    return (wanted or axes)[0].unit_name if axes else "metre"
