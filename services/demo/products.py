"""The demo's files in `out/`: plan, tracks, each agent's clouds, and the final map the robot received.

Everything comes from what the demo heard on the bus (`MissionRecorder`)
and what the robot's `skyfuse map follow` wrote: the products are what an
operator and a ground robot of a real deployment would have.

- `plan.{json,geojson,png}`: the plan the delegation service published, drawn
  as `skyfuse plan` draws one;
- `agents/<id>/track.geojson`: the agent's positions while it flew its leaf;
- `agents/<id>/{raw,registered}.laz`: its chunks as published, and as the
  registration service sent them out corrected;
- `map.laz`, `dem.tif`, `mesh.ply`: the robot's last version (its cloud and
  DEM layers), and the DEM's surface mesh.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from delegation.profiles import Fleet
from mapping.atomic import replaced_atomically
from mapping.cloud import PointCloud
from services.demo.recorder import AgentRecord
from services.map_files import version_folder
from tst.model import Node


def write_plan_files(out: Path, goal: Node, plan: Node, fleet: Fleet) -> list[Path]:
    """`plan.json`, `plan.geojson` and `plan.png` of the plan the delegation service made."""
    from services.plan_files import plan_result_from_tree, write_plan

    return write_plan(goal, plan_result_from_tree(goal, plan, fleet), fleet, out)


def track_geojson(record: AgentRecord, platform: str, sensor: str) -> dict:
    """RFC 7946: one LineString of the agent's positions while it flew its leaf (lon, lat[, alt AMSL])."""
    coords = [[p.lon, p.lat] + ([p.alt_m] if p.alt_m is not None else []) for p in record.track]
    if coords and any(len(c) != len(coords[0]) for c in coords):
        coords = [c[:2] for c in coords]  # one dimension throughout
    return {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coords},
                "properties": {
                    "agent": record.agent,
                    "platform": platform,
                    "sensor": sensor,
                    "started_at": record.started_at.isoformat() if record.started_at else None,
                    "ended_at": record.ended_at.isoformat() if record.ended_at else None,
                    "samples": len(coords),
                },
            }
        ],
    }


def agent_cloud(chunks: dict[int, PointCloud]) -> PointCloud | None:
    """An agent's chunks in sequence order as one cloud; None when there are none."""
    if not chunks:
        return None
    return PointCloud.concatenate([chunks[seq] for seq in sorted(chunks)])


def write_agent_files(out: Path, record: AgentRecord, platform: str, sensor: str) -> list[Path]:
    """`agents/<id>/track.geojson`, and `raw.laz` and `registered.laz` where it sent and got chunks."""
    from mapping.io import write_cloud

    folder = out / "agents" / record.agent
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "track.geojson"]
    with replaced_atomically(written[0]) as tmp:
        tmp.write_text(json.dumps(track_geojson(record, platform, sensor)) + "\n")
    for name, chunks in (("raw.laz", record.raw), ("registered.laz", record.registered)):
        cloud = agent_cloud(chunks)
        if cloud is not None:
            write_cloud(cloud, folder / name)
            written.append(folder / name)
    return written


def robot_versions(robot_dir: Path) -> list[int]:
    """The map versions the robot wrote (`v<NNNN>` folders that are whole), rising."""
    versions = []
    for folder in Path(robot_dir).glob("v[0-9][0-9][0-9][0-9]"):
        if (folder / "version.json").is_file():
            versions.append(int(folder.name[1:]))
    return sorted(versions)


def copy_final_map(out: Path, robot_dir: Path, map_version: int) -> list[Path]:
    """The robot's `map_version` as `map.laz` and `dem.tif`, and the DEM's surface as `mesh.ply`."""
    from mapping.terrain.export import write_mesh
    from services.map_files import raster_dem

    folder = version_folder(robot_dir, map_version)
    written = []
    for source, name in (("cloud.laz", "map.laz"), ("dem.tif", "dem.tif")):
        with replaced_atomically(out / name) as tmp:
            shutil.copyfile(folder / source, tmp)
        written.append(out / name)
    dem, _, frame = raster_dem(read_raster(out / "dem.tif"))
    written.append(write_mesh(out / "mesh.ply", dem, frame))
    return written


def read_raster(path: Path):
    """A map version's GeoTIFF back as the bus's `Raster` (bands by their descriptions)."""
    import pyproj
    import rasterio

    from services.bus.codec import Raster

    with rasterio.open(path) as tif:
        names = [d or f"band{i}" for i, d in enumerate(tif.descriptions, start=1)]
        bands = {name: tif.read(i).astype(np.float32) for i, name in enumerate(names, start=1)}
        return Raster(bands, tuple(tif.transform.to_gdal()), pyproj.CRS.from_wkt(tif.crs.to_wkt()))
