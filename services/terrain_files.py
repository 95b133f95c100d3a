"""What `skyfuse terrain` writes: dem.tif, mesh.ply, ground.laz and terrain.png.

All four are written into a `mapping.atomic.staged_folder` and renamed into
place only when every one succeeded, so a failure never leaves a partial set
behind. ground.laz, the slow one (LAZ compression of
most of the cloud), is written on a thread while the others are made: lazrs
releases the GIL while it compresses.
"""

from __future__ import annotations

import io
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mapping.atomic import staged_folder
from mapping.cloud import GROUND_CLASS, PointCloud
from mapping.terrain.pipeline import TerrainResult

OUTPUT_NAMES = ("dem.tif", "mesh.ply", "ground.laz", "terrain.png")
# Unknown cells (NaN: unobserved and beyond the fill distance) get a colour of their own, outside both
# colour maps, as Nav2's and grid_map's viewers show unknown apart from free and blocked.
UNKNOWN_COLOUR = "#b0c4de"  # lightsteelblue


def write_terrain(result: TerrainResult, out_dir: Path) -> list[Path]:
    """Write the four terrain files into out_dir; returns their paths."""
    from mapping.terrain.export import write_geotiff, write_mesh

    out_dir = Path(out_dir)
    with staged_folder(out_dir) as staging:
        with ThreadPoolExecutor(max_workers=1) as background:
            ground_laz = background.submit(write_ground_cloud, result, staging / "ground.laz")
            dem = result.dem
            layers = {
                "elevation": dem.elevation,
                "variance": dem.variance,
                "count": dem.count.astype(np.float32),
                "filled": dem.filled.astype(np.float32),
                "traversability": result.traversability,
            }
            write_geotiff(staging / "dem.tif", dem, layers, result.cloud.crs, result.frame)
            write_mesh(staging / "mesh.ply", dem, result.frame)
            (staging / "terrain.png").write_bytes(terrain_png(result))
            ground_laz.result()
        sidecars = sorted(p.name for p in staging.iterdir() if p.name not in OUTPUT_NAMES)  # e.g. mesh.ply.prj
    return [out_dir / name for name in (*OUTPUT_NAMES, *sidecars)]


def write_ground_cloud(result: TerrainResult, path: Path) -> None:
    """The ground points as class 2 (`result.ground_cloud`), picked chunk by chunk: no copy of the cloud."""
    from mapping.io import write_cloud

    cloud = result.cloud
    classes = np.full(len(cloud), GROUND_CLASS, dtype=np.uint8)  # only the ground points' are written
    labelled = PointCloud(cloud.xyz, cloud.crs, cloud.origin, {**cloud.attributes, "classification": classes})
    write_cloud(labelled, path, keep=result.ground)


def terrain_png(result: TerrainResult) -> bytes:
    """A hillshade of the DEM beside its traversability layer, in metres from the terrain frame's origin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LightSource
    from matplotlib.patches import Patch

    dem, grid = result.dem, result.dem.grid
    extent = (grid.x0, grid.x0 + grid.nx * grid.resolution, grid.y0 - grid.ny * grid.resolution, grid.y0)
    # heights above the CRS's vertical datum, in metres, so the colour bar reads as real elevations
    elevation = dem.elevation + result.frame.origin[2] * result.frame.units.vertical_m
    finite = np.isfinite(elevation)
    fill_value = float(np.nanmin(elevation)) if finite.any() else 0.0
    shade = LightSource(azdeg=315, altdeg=45).hillshade(
        np.where(finite, elevation, fill_value), vert_exag=1.0, dx=grid.resolution, dy=grid.resolution
    )
    shade = np.where(finite, shade, np.nan)

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5.5), constrained_layout=True)
    left.imshow(shade, cmap="gray", extent=extent, interpolation="nearest")
    contour = left.imshow(elevation, cmap="terrain", alpha=0.35, extent=extent, interpolation="nearest")
    fig.colorbar(contour, ax=left, label="elevation (m)")
    left.set_title(f"hillshade, {grid.resolution:g} m cells")
    score = result.traversability
    colours = plt.get_cmap("RdYlGn").with_extremes(bad=UNKNOWN_COLOUR)
    image = right.imshow(score, cmap=colours, vmin=0, vmax=1, extent=extent, interpolation="nearest")
    fig.colorbar(image, ax=right, label="traversability")
    unknown = float(np.isnan(score).mean())
    right.legend(
        handles=[Patch(color=UNKNOWN_COLOUR, label=f"unknown: not observed ({unknown:.0%} of cells)")],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16),
        frameon=False,
    )
    right.set_title("traversability (0 blocked, 1 free; objects in red)")
    for ax in (left, right):
        ax.set_xlabel("east of the origin (m)")
        ax.set_ylabel("north of the origin (m)")
        ax.set_aspect("equal")
    crs = result.cloud.crs
    fig.suptitle(
        f"terrain: {len(result.cloud):,} points, {int(result.ground.sum()):,} ground; CRS {crs.name if crs else 'none'}"
    )
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()
