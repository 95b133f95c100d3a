"""The simulated world and its sensors: a georeferenced ray-castable scene, a line-scan LiDAR, a photogrammetric
camera and an FMCW radar, each returning body-frame points with per-return timestamps (issue 6)."""

from agents.sim.world import (
    KIND_NAMES,
    LAMPPOST,
    CornerReflector,
    Hill,
    Lamppost,
    Mount,
    RayHits,
    Reflectivity,
    SensorReturns,
    World,
    WorldError,
)

__all__ = [
    "KIND_NAMES",
    "LAMPPOST",
    "CornerReflector",
    "Hill",
    "Lamppost",
    "Mount",
    "RayHits",
    "Reflectivity",
    "SensorReturns",
    "World",
    "WorldError",
]
