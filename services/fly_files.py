"""What `skyfuse fly` writes: one LAZ per chunk (or one merged cloud.laz), poses.csv and flight.json.

The command writes them into a `mapping.atomic.staged_folder`, so a failed
flight leaves nothing.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

POSES_HEADER = (
    "time_s,x,y,z,qw,qx,qy,qz  # vehicle seconds; x, y, z in the cloud's CRS; q world(ENU grid)-from-body(FLU)"
)
TIME_BASE = "vehicle seconds (MAVLink time_boot_ms / 1000; simulated on skyfuse sitl)"


def write_chunks(chunks: Iterable, folder: Path, merge: bool) -> list:
    """Each chunk's cloud as `chunk_NNNN.laz` as it comes (empty ones skipped), or, with `merge`, none yet.

    Returns the chunks, for `write_merged`, `write_poses` and the summary.
    """
    from mapping.io import write_cloud

    captured = []
    for chunk in chunks:
        if not merge and len(chunk.cloud):
            write_cloud(chunk.cloud, Path(folder) / f"chunk_{chunk.seq:04d}.laz")
        captured.append(chunk)
    return captured


def write_merged(chunks: list, path: Path) -> None:
    """Every chunk's cloud as one cloud."""
    from mapping.cloud import PointCloud
    from mapping.io import write_cloud

    write_cloud(PointCloud.concatenate([c.cloud for c in chunks]), path)


def pose_table(chunks: list) -> np.ndarray:
    """Rows time, x, y, z, qw, qx, qy, qz of every chunk's poses, sorted by time; a shared time: the last chunk's."""
    times = np.concatenate([c.poses.times for c in chunks])
    xyz = np.concatenate([c.poses.translations + c.origin for c in chunks])
    q = np.concatenate([c.poses.rotations_wxyz for c in chunks])
    _, last = np.unique(times[::-1], return_index=True)  # sorted times, each from the last chunk that has it
    keep = len(times) - 1 - last
    return np.column_stack([times[keep], xyz[keep], q[keep]])


def write_poses(path: Path, chunks: list) -> None:
    """The estimated poses of every chunk (deduplicated by time) in the cloud's CRS: time, x, y, z, qw..qz (ENU/FLU)."""
    np.savetxt(
        path,
        pose_table(chunks),
        delimiter=",",
        header=POSES_HEADER,
        fmt=["%.6f", "%.4f", "%.4f", "%.4f", "%.8f", "%.8f", "%.8f", "%.8f"],
    )


def flight_summary(leaf, agent_id: str, config, crs, report, chunks: list, vehicle, home, on_complete: str) -> dict:
    """flight.json's content: the leaf, agent, sensor, CRS, items reached, chunks, the vehicle and its home."""
    return {
        "leaf": str(leaf.id),
        "agent": agent_id,
        "sensor": config.sensor,
        "pose_source": config.pose_source,
        "crs": f"EPSG:{crs.to_epsg()}",
        "time_base": TIME_BASE,
        "items_reached": len(report.reached),
        "items_total": len(report.mission),
        "homing_items": len(report.mission.homing_seqs),  # the way home's bends, flown after the survey
        "chunks": len(chunks),
        "points": int(sum(len(c) for c in chunks)),
        "vehicle": {"sysid": vehicle.system_id, "autopilot": vehicle.autopilot},
        "on_complete": {  # commanded by the bridge once the last item was reached (hold: nothing)
            "action": on_complete,
            "result": report.after_mission.result if report.after_mission is not None else None,
        },
        "home": {
            "lon": home.lon_deg,
            "lat": home.lat_deg,
            "alt_amsl_m": home.alt_amsl_m,
        },
        "chunk_times_s": [[c.t0, c.t1] for c in chunks],
    }


def write_summary(path: Path, summary: dict) -> None:
    Path(path).write_text(json.dumps(summary, indent=2))
