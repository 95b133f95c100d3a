"""An agent: a profile, a delegation module that bids, and an executor that flies `scan-map-single` leaves.

The collaborative reconstruction paper's agents (§3.1, Fig. 3) each run a
delegation module beside the platform's executor. Here:

- **Delegation.** `Agent.bid` / `Agent.accept` are the agent's
  `delegation.module.DelegationModule` (issue 2's cost model: a quick Can-do
  with an estimated completion time, then the exact coverage path).
- **Execution** (`Agent.fly` → `agents.executor.LeafFlight`): a
  `scan-map-single` leaf's `params.path` (the winning bid's coverage
  waypoints, WGS84 with altitude above take-off; `agents.leaf.load_leaf`),
  then its way home's bends `params.homing`, is flown through the MAVLink
  bridge (`agents.mavlink.bridge.MavlinkBridge`: upload, arm, take off, start,
  progress from MISSION_ITEM_REACHED; abort → RTL). From the first waypoint to
  the path's last (not on the way home; `agents.capture_clock`), the sensor
  (`agents.sensors.make_sensor`) captures the world along the SITL's *true*
  trajectory (the bridge's `truth_poses()`, simulation only), and every return
  is georeferenced with the *estimated* pose interpolated at its own timestamp
  (`agents.georeference`, the paper's direct georeferencing, §3.2). A vehicle
  whose estimate is biased therefore yields a cloud offset by that bias:
  exactly what registration removes later.
- **Pose source** (`AgentConfig.pose_source`). "autopilot" georeferences with
  the autopilot's estimate (GLOBAL_POSITION_INT + ATTITUDE_QUATERNION). "ins"
  runs the agent's own INS/GNSS filter (`agents.estimation`, the paper's 50 Hz
  predict / 20 Hz update) on the vehicle's raw HIGHRES_IMU and GPS_RAW_INT,
  as the bridge decodes them (`agents.mavlink.samples`) during the flight: the
  pose for georeferencing when the autopilot provides none
  (`agents.ins_poses.InsPoses`).
- **Radar.** What the radar captures passes the radar paper's post-filter
  (§3.4: 0.5 m minimum range, 1.5 × altitude maximum, 25° cone, DBSCAN;
  `AgentConfig.radar_post_filter`) before it is georeferenced and published,
  with the height above ground the radar measures from its near-nadir
  returns (`agents.sensors.height_above_ground`).
- **Output.** `CloudChunk`s: a `mapping.cloud.PointCloud` in the mission's
  UTM CRS (the world's) with per-point time and sensor attributes, the
  estimated poses used (and, in simulation, the true ones), and the leaf id.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from agents.errors import AgentError, LeafError
from agents.estimation import InsGnssConfig
from agents.executor import FlightProgress, LeafFlight
from agents.leaf import load_leaf
from agents.radar.filters import RadarPostFilterConfig
from agents.sensors import SensorKind, make_sensor
from delegation.messages import Bid, CallForProposals, DelegateReply, DelegateRequest
from delegation.module import DelegationModule
from delegation.profiles import AgentProfile


class AgentConfig(BaseModel):
    """How an agent flies and captures a leaf."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensor: SensorKind = Field("lidar", description="Which simulated sensor captures: lidar, camera or radar.")
    sensor_config: dict[str, Any] | None = Field(
        None,
        description="The sensor's config fields (agents.sim LidarConfig, CameraConfig or RadarSensorConfig).",
    )
    chunk_s: float = Field(2.0, gt=0, le=60, description="Vehicle seconds of capture per cloud chunk.")
    seed: int = Field(0, description="Seed of the sensor noise.")
    flight_timeout_s: float = Field(600.0, gt=0, description="Wall seconds the whole flight may take.")
    speed_mps: float | None = Field(None, gt=0, description="Mission speed; default the leaf's speed_mps.")
    capture_during_transit: bool = Field(
        False,
        description="Also capture before the first waypoint is reached (take-off and transit).",
    )
    pose_source: Literal["autopilot", "ins"] = Field(
        "autopilot",
        description="Georeference with the autopilot's estimate, or with the agent's own INS/GNSS filter run on "
        "the vehicle's HIGHRES_IMU and GPS_RAW_INT (agents.estimation).",
    )
    ins: InsGnssConfig = Field(
        default_factory=lambda: InsGnssConfig(imu_samples="interval"),
        description="The INS/GNSS filter's noise model (pose_source='ins'). The default reads HIGHRES_IMU as "
        "skyfuse sitl writes it (each sample the mean over the physics step ending at it: imu_samples="
        "'interval'); for a PX4 vehicle's filtered samples use imu_samples='instant'.",
    )
    ins_align_s: float = Field(
        1.0,
        gt=0,
        le=30,
        description="Vehicle seconds of IMU data, at rest before take-off, for the static alignment (pose_source='ins').",
    )
    raw_wait_s: float = Field(
        5.0,
        gt=0,
        description="Wall seconds to wait for HIGHRES_IMU and GPS_RAW_INT (and the alignment data) before failing.",
    )
    radar_post_filter: RadarPostFilterConfig = Field(
        default_factory=RadarPostFilterConfig,
        description="The radar paper's post-filter on what the radar captures (agents.radar.filters: 0.5 m, "
        "1.5 × the height above ground, 25° cone, DBSCAN); its apply_* fields turn parts off.",
    )


class Agent:
    """One UAV: its profile, its delegation module (bids, accepts), and the leaf executor (`fly`)."""

    def __init__(
        self,
        profile: AgentProfile,
        *,
        config: AgentConfig | None = None,
        world=None,
        delegation: DelegationModule | None = None,
    ):
        self.profile = profile
        self.config = config or AgentConfig()
        self.world = world
        self.delegation = delegation or DelegationModule(profile)

    @property
    def id(self) -> str:
        return self.profile.id

    def bid(self, cfp: CallForProposals) -> Bid:
        """The delegation module's bid: estimated completion time by issue 2's cost model, or why not."""
        return self.delegation.bid(cfp)

    def accept(self, request: DelegateRequest) -> DelegateReply:
        """Delegate(A1, self, Task, Context): plan the leaf's coverage path and take it if Can-do holds."""
        return self.delegation.accept(request)

    # --- the executor ------------------------------------------------------

    def fly(
        self,
        leaf,
        bridge,
        *,
        on_progress: Callable[[FlightProgress], None] | None = None,
    ) -> LeafFlight:
        """Fly `leaf` (anything `load_leaf` takes) through `bridge` and capture it: iterate for `CloudChunk`s.

        The leaf is validated here, before anything is sent: a malformed leaf, or
        one allocated to another agent, raises `LeafError`.
        """
        leaf = load_leaf(leaf)
        if leaf.agent is not None and leaf.agent != self.id:
            raise LeafError(f"leaf {leaf.label} is allocated to {leaf.agent!r}, not to this agent ({self.id!r})")
        if self.world is None:
            raise AgentError("the agent has no world to capture in: give Agent(world=...) (agents.sim.World)")
        sensor = make_sensor(self.config.sensor, self.config.sensor_config)
        return LeafFlight(self, leaf, bridge, sensor, on_progress)
