"""The MAVLink bridge: link, telemetry → ENU/FLU poses, missions, and flying a leaf (pymavlink, MAVLink 2).

- `link`: connection strings, the reader thread, liveness and reconnection, target_system filtering, signing.
- `telemetry`: PoseSample and the NED/FRD → ENU/FLU conversion, done once, here.
- `samples`: ImuSample, GnssFix, Attitude, MissionProgress: the raw sensors and progress, ENU/FLU, typed.
- `mission`: waypoints → MISSION_ITEM_INT, the upload/download protocol.
- `modes`: PX4 and ArduPilot custom modes (the one mode table: the SITL encodes and decodes with it too).
- `bridge`: MavlinkBridge, which flies a leaf's waypoints and reports progress.
"""

from agents.mavlink.bridge import (
    BridgeConfig,
    BridgeError,
    CommandError,
    CommandResult,
    FlightError,
    FlightReport,
    MavlinkBridge,
    ReachedItem,
    StartResult,
    VehicleInfo,
)
from agents.mavlink.link import (
    Endpoint,
    LinkCounters,
    LinkError,
    MavlinkLink,
    SigningConfig,
    parse_connection,
)
from agents.mavlink.mission import (
    MissionError,
    MissionItem,
    MissionPlan,
    MissionTransferError,
    survey_mission,
)
from agents.mavlink.modes import ModeError
from agents.mavlink.samples import Attitude, GnssFix, ImuSample, MissionProgress, SampleQueue
from agents.mavlink.telemetry import (
    Home,
    PoseSample,
    PoseStream,
    PoseTracker,
    samples_to_trajectory,
)

__all__ = [
    "Attitude",
    "GnssFix",
    "ImuSample",
    "MissionProgress",
    "SampleQueue",
    "BridgeConfig",
    "BridgeError",
    "CommandError",
    "CommandResult",
    "Endpoint",
    "FlightError",
    "FlightReport",
    "Home",
    "LinkCounters",
    "LinkError",
    "MavlinkBridge",
    "MavlinkLink",
    "MissionError",
    "MissionItem",
    "MissionPlan",
    "MissionTransferError",
    "ModeError",
    "PoseSample",
    "PoseStream",
    "PoseTracker",
    "ReachedItem",
    "SigningConfig",
    "StartResult",
    "VehicleInfo",
    "parse_connection",
    "survey_mission",
    "samples_to_trajectory",
]
