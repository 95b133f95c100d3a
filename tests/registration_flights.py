"""Two agents' georeferenced chunks of one simulated world, for the registration tests.

The world is `World.generate`'s 240 × 160 m flight field (hills, houses, a
lamppost). The anchor flies the LiDAR over the west lanes at 40 m, the other
agent the camera over the east lanes at 80 m; their swaths meet over the
middle third, the overlap band registration aligns them on. Each flies its
lanes kinematically (`agents.sim.flights.path_trajectory`), and its chunks are
captured along the true trajectory and georeferenced with the biased one
(`agents.georeference.capture_chunk`), as an agent does.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from agents.georeference import capture_chunk
from agents.sensors import make_sensor
from agents.sim.flights import path_trajectory
from agents.sim.world import World
from mapping.cloud import PointCloud
from mapping.pose import Trajectory

ANCHOR_BIAS = np.array([0.02, -0.03, 0.01])  # RTK-grade: ≤ 0.05 m
AGENT_BIAS = np.array([1.8, -1.2, 0.6])  # GNSS-grade: 2.2 m
LIDAR = {"angular_resolution_deg": 1.0, "scan_rate_hz": 25.0}


@lru_cache(maxsize=1)
def field_world() -> World:
    return World.generate(3, (240.0, 160.0))


def lanes(x0: float, x1: float, spacing: float, height: float) -> np.ndarray:
    """A lawnmower over x0..x1 (local m): north, then south, lane after lane."""
    waypoints = []
    for i, x in enumerate(np.arange(x0, x1 + 1e-9, spacing)):
        south, north = (x, 10.0, height), (x, 150.0, height)
        waypoints += [south, north] if i % 2 == 0 else [north, south]
    return np.array(waypoints)


def flight(sensor: str, path: np.ndarray, speed_mps: float, bias: np.ndarray, seed: int, chunk_s: float = 2.0):
    """The chunks (world clouds in the world's UTM zone) of one flight along `path` with a constant position bias."""
    world = field_world()
    truth = path_trajectory(path, speed_mps, rate_hz=10.0)
    poses = Trajectory(truth.times, truth.rotations_wxyz, truth.translations + bias)
    capture = make_sensor(sensor, LIDAR if sensor == "lidar" else None)
    rng = np.random.default_rng(seed)
    chunks: list[PointCloud] = []
    for t0 in np.arange(truth.start, truth.end, chunk_s):
        got = capture_chunk(world, capture, truth, poses, float(t0), float(t0 + chunk_s), rng)
        if got is not None:
            chunks.append(got[0])
    return chunks


@lru_cache(maxsize=1)
def anchor_chunks() -> tuple[PointCloud, ...]:
    """The RTK anchor's LiDAR chunks, west lanes at 40 m."""
    return tuple(flight("lidar", lanes(20.0, 130.0, 30.0, 40.0), 6.0, ANCHOR_BIAS, seed=1))


@lru_cache(maxsize=1)
def agent_chunks() -> tuple[PointCloud, ...]:
    """The biased agent's camera chunks, east lanes at 80 m."""
    return tuple(flight("camera", lanes(110.0, 220.0, 50.0, 80.0), 10.0, AGENT_BIAS, seed=2))
