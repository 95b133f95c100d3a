"""The MAVLink bridge: one vehicle's autopilot as a Python object that flies a leaf's waypoints.

`MavlinkBridge.fly_waypoints` reads like the procedure a ground station follows:

    wait_heartbeat                    autopilot dialect from HEARTBEAT.autopilot (PX4, ArduPilot, generic)
    survey_mission + upload_mission   take-off item first, speed item if asked, one NAV_WAYPOINT per waypoint,
                                      then one per bend of the way home (routed round the no-fly zones)
    PX4 / generic:                    arm → NAV_TAKEOFF (param7 AMSL) → climb → DO_SET_MODE AUTO.MISSION → MISSION_START
    ArduPilot Copter:                 DO_SET_MODE GUIDED → arm → NAV_TAKEOFF (param7 above home) → climb → AUTO → MISSION_START
    ArduPilot Plane:                  arm → DO_SET_MODE AUTO → MISSION_START (the mission's take-off item launches it)
    follow MISSION_ITEM_REACHED       until the last item, the timeout (→ abort), the caller's cancel event or
                                      interrupt (→ abort)
    after the last item               BridgeConfig.after_mission: RTL, land, or hold (nothing commanded); with
                                      the way home flown, RTL starts with home in sight

Completion does not hang on one message. MISSION_ITEM_REACHED travels once, over
UDP, and can be lost; the flight then completes from other evidence, and the items
concluded that way are reported with `ReachedItem.inferred = True`:

- MISSION_CURRENT.mission_state == MISSION_STATE_COMPLETE (MAVLink 2 extension
  fields, sent by PX4, ArduPilot and the skyfuse SITL): every item not yet reached is
  counted reached;
- MISSION_CURRENT (or a MISSION_ITEM_REACHED) moving past an item: the items before
  it are counted reached;
- for an autopilot whose MISSION_CURRENT has no mission_state (MAVSDK's server
  components): the last item is current (or every earlier item was reached) and
  the vehicle's position has been within the acceptance radius of the last
  waypoint for `BridgeConfig.reached_grace_s` of vehicle time.

Every command waits for its COMMAND_ACK with a timeout and retries (with the
`confirmation` field counting up, as the command protocol asks). MISSION_START is
the exception: some autopilots never ACK it (MAVSDK's server components, for one),
so a missing ACK is "unknown", and the start is confirmed from what the vehicle does
instead: its mode turns to the mission mode, MISSION_CURRENT moves, an item is
reached, or it moves.

Poses: `poses()` is the autopilot's estimate (GLOBAL_POSITION_INT + attitude),
`truth_poses()` the simulator's truth (SIM_STATE; None where there is none),
both ENU/FLU about home on the vehicle clock (see agents.mavlink.telemetry).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

from agents.mavlink.link import (
    DEFAULT_SOURCE_COMPONENT,
    DEFAULT_SOURCE_SYSTEM,
    LinkCounters,
    MavlinkLink,
    SigningConfig,
    mavlink,
)
from agents.mavlink.mission import (
    NO_MISSION_ITEM,
    MissionError,
    MissionItem,
    MissionPlan,
    download_mission,
    survey_mission,
    upload_mission,
)
from agents.mavlink.modes import (
    Autopilot,
    ModeError,
    autopilot_of,
    guided_mode,
    is_fixed_wing,
    mission_mode,
    mode_name,
    set_mode_params,
)
from agents.mavlink.samples import (
    Attitude,
    GnssFix,
    ImuSample,
    MissionProgress,
    SampleQueue,
    gnss_fix,
    imu_sample,
    mission_progress,
)
from agents.mavlink.telemetry import (
    Home,
    PoseSample,
    PoseStream,
    PoseTracker,
    enu_about,
)

if TYPE_CHECKING:
    from tst.model import Waypoint

log = logging.getLogger(__name__)


class BridgeConfig(BaseModel):
    """Timeouts, retries and choices of the bridge. The defaults suit a SITL on loopback and a telemetry radio."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    source_system: int = Field(
        DEFAULT_SOURCE_SYSTEM, ge=1, le=255, description="Our MAVLink system id (a ground station)."
    )
    source_component: int = Field(DEFAULT_SOURCE_COMPONENT, ge=0, le=255, description="Our MAVLink component id.")
    link_timeout_s: float = Field(3.0, gt=0, description="Silence after which the link counts as lost.")
    reconnect: bool = Field(True, description="Reopen the connection while the link is lost.")
    heartbeat_timeout_s: float = Field(10.0, gt=0, description="How long wait_heartbeat waits by default.")
    command_timeout_s: float = Field(1.0, gt=0, description="Wait for one COMMAND_ACK.")
    command_retries: int = Field(3, ge=0, description="Resends of a COMMAND_LONG that got no ACK.")
    mission_timeout_s: float = Field(1.5, gt=0, description="Wait for each mission-protocol answer.")
    mission_retries: int = Field(5, ge=0, description="Resends in the mission protocol.")
    start_ack_timeout_s: float = Field(
        1.5, gt=0, description="Wait for MISSION_START's ACK before treating it as unknown."
    )
    start_confirm_timeout_s: float = Field(
        10.0, gt=0, description="Wait for evidence that the mission started, when unACKed."
    )
    takeoff_timeout_s: float = Field(60.0, gt=0, description="Wait for the take-off altitude.")
    takeoff_reached_fraction: float = Field(
        0.9, gt=0, le=1, description="Fraction of the take-off altitude that counts as reached."
    )
    acceptance_radius_m: float = Field(2.0, gt=0, description="NAV_WAYPOINT acceptance radius.")
    abort_action: Literal["rtl", "land"] = Field("rtl", description="What abort() commands.")
    after_mission: Literal["hold", "rtl", "land"] = Field(
        "hold", description="What fly_waypoints does after the last item."
    )
    home_wait_s: float = Field(5.0, gt=0, description="Wait for a position fix (the ENU origin) before planning.")
    home_grace_s: float = Field(
        1.5, ge=0, description="After the first fix, wait this long for HOME_POSITION before using the fix as home."
    )
    ardupilot_home_item: bool = Field(
        True, description="ArduPilot: put home at mission seq 0 (ArduPilot's convention; it never flies item 0)."
    )
    reached_grace_s: float = Field(
        2.0,
        gt=0,
        description="Autopilots without MISSION_CURRENT.mission_state: vehicle seconds after entering the last "
        "waypoint's acceptance radius (with it current) before it counts as reached without "
        "MISSION_ITEM_REACHED.",
    )
    signing: SigningConfig = Field(default_factory=SigningConfig, description="MAVLink 2 signing on the link.")


class BridgeError(RuntimeError):
    """The vehicle did not do what was asked."""


class CommandError(BridgeError):
    def __init__(self, name: str, result: CommandResult) -> None:
        super().__init__(f"{name}: the vehicle answered {result.result}" if result.acked else f"{name}: no COMMAND_ACK")
        self.result = result


class FlightError(BridgeError):
    pass


@dataclass(frozen=True)
class VehicleInfo:
    system_id: int
    component_id: int
    autopilot: Autopilot  # the dialect the bridge drives it with
    autopilot_reported: int  # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    mav_type: int  # HEARTBEAT.type (MAV_TYPE)

    @property
    def fixed_wing(self) -> bool:
        return is_fixed_wing(self.mav_type)


@dataclass(frozen=True)
class CommandResult:
    command: int
    result: str  # "accepted", "temporarily_rejected", "denied", "unsupported", "failed", "in_progress", "cancelled", ... or "no_ack"
    acked: bool

    @property
    def accepted(self) -> bool:
        return self.result == "accepted"


@dataclass(frozen=True)
class StartResult:
    ack: Literal["accepted", "unknown"]  # "unknown": no COMMAND_ACK for MISSION_START within the timeout
    confirmed_by: Literal["ack", "mode", "mission_current", "item_reached", "position"]


@dataclass(frozen=True)
class ReachedItem:
    """One mission item done.

    inferred: False when the vehicle's MISSION_ITEM_REACHED for it arrived; True when the bridge concluded it
    without that message (it was lost): from MISSION_CURRENT.mission_state == COMPLETE, from MISSION_CURRENT or
    a later MISSION_ITEM_REACHED moving past it, or (last waypoint, autopilots without mission_state) from the
    vehicle's position. time_s is then when the next item became current, if MISSION_CURRENT said so, else
    when the bridge concluded it.
    """

    seq: int
    kind: str  # "takeoff", "speed", "waypoint", "homing", "home"
    waypoint_index: int | None
    time_s: float | None  # vehicle clock (time_boot_ms / 1000 of the latest timestamped message when it came)
    received_s: float  # local time.monotonic()
    inferred: bool = False


@dataclass
class FlightReport:
    mission: MissionPlan
    reached: list[ReachedItem] = field(default_factory=list)
    arm: CommandResult | None = None
    takeoff: CommandResult | None = None
    start: StartResult | None = None
    completed: bool = False
    aborted: bool = False
    abort_reason: str | None = None
    links_lost: int = 0  # link-lost events during the flight (the link reconnects on its own)
    # What showed the last item done: "item_reached" (its MISSION_ITEM_REACHED), "mission_state" (MISSION_CURRENT
    # said COMPLETE), "mission_current" (MISSION_CURRENT moved past it), "position" (at the last waypoint); None: not.
    completed_by: Literal["item_reached", "mission_state", "mission_current", "position"] | None = None
    # The answer to config.after_mission's command (RTL or land) once completed; None: hold (nothing commanded).
    after_mission: CommandResult | None = None

    @property
    def inferred_seqs(self) -> list[int]:
        """The items counted reached without their MISSION_ITEM_REACHED."""
        return [r.seq for r in self.reached if r.inferred]

    @property
    def reached_seqs(self) -> list[int]:
        return [r.seq for r in self.reached]

    @property
    def waypoints_reached(self) -> list[int]:
        return [r.waypoint_index for r in self.reached if r.waypoint_index is not None]


_RESULTS = {
    mavlink.MAV_RESULT_ACCEPTED: "accepted",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily_rejected",
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_IN_PROGRESS: "in_progress",
    6: "cancelled",  # MAV_RESULT_CANCELLED (MAVLink 2023+; pymavlink 2.4.x's dialect has no name for it)
}


# The raw sensor streams, by name: what `raw_sensors` hands out.
_RAW_SENSOR_MESSAGES = {
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
}


class _Cancelled(Exception):
    """fly_waypoints' cancel event was set (internal: turned into an aborted report)."""


@dataclass
class _VehicleState:
    heartbeat: object | None = None
    mission_current: int | None = None
    mission_current_changes: int = 0
    # Vehicle times, taken on the reader thread in the order the messages came (the worker that follows the
    # mission may read them later): each item's MISSION_ITEM_REACHED, and when MISSION_CURRENT first named it.
    reached_at: dict = field(default_factory=dict)
    current_from: dict = field(default_factory=dict)


class MavlinkBridge:
    """One vehicle behind a MAVLink connection. Use as a context manager, or call `close()`."""

    def __init__(
        self,
        connection: str,
        *,
        target_system: int | None = None,
        autopilot: Literal["auto", "px4", "ardupilot", "generic"] = "auto",
        signing: SigningConfig | None = None,
        config: BridgeConfig | None = None,
        home: Home | None = None,
    ) -> None:
        self.config = config or BridgeConfig()
        self._autopilot_choice = autopilot
        self.link = MavlinkLink(
            connection,
            target_system=target_system,
            source_system=self.config.source_system,
            source_component=self.config.source_component,
            signing=signing or self.config.signing,
            link_timeout_s=self.config.link_timeout_s,
            reconnect=self.config.reconnect,
        )
        self.vehicle: VehicleInfo | None = None
        self._tracker = PoseTracker(home, home_grace_s=self.config.home_grace_s)
        self._state = _VehicleState()
        self._lock = threading.Lock()
        self._streams: list[PoseStream] = []
        self._truth_streams: list[PoseStream] = []
        self._progress_queues: list[SampleQueue[MissionProgress]] = []
        self._sensor_queues: list[SampleQueue[ImuSample | GnssFix]] = []
        self._latest: PoseSample | None = None
        self._latest_truth: PoseSample | None = None
        self._cancel: threading.Event | None = None  # fly_waypoints' cancel event, while it runs
        self.link.open()
        self._unsubscribe = self.link.subscribe(self._on_message)

    # -- lifecycle ---------------------------------------------------------

    def close(self) -> None:
        self._unsubscribe()
        for stream in self._streams + self._truth_streams:
            stream.close()
        self._progress_queues.clear()
        self._sensor_queues.clear()
        self.link.close()

    def __enter__(self) -> MavlinkBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- incoming ----------------------------------------------------------

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                if self._state.heartbeat is None and self._tracker.home is None:
                    self._request_home(msg.get_srcSystem(), msg.get_srcComponent())
                self._state.heartbeat = msg
            return
        if kind == "MISSION_ITEM_REACHED" or kind == "MISSION_CURRENT":
            if kind == "MISSION_ITEM_REACHED":
                self._state.reached_at[msg.seq] = self._tracker.vehicle_time_s
            else:
                if msg.seq != self._state.mission_current:
                    self._state.mission_current_changes += 1
                    self._state.current_from.setdefault(msg.seq, self._tracker.vehicle_time_s)
                self._state.mission_current = msg.seq
            for queue in list(self._progress_queues):
                queue.put(mission_progress(msg, self._tracker.vehicle_time_s))
            return
        if kind == "HIGHRES_IMU" or kind == "GPS_RAW_INT":
            queues = list(self._sensor_queues)
            if queues:  # decoded only while someone listens: at a high --speedup they are most of the traffic
                sample = imu_sample(msg) if kind == "HIGHRES_IMU" else gnss_fix(msg)
                for queue in queues:
                    queue.put(sample)
            return
        out = self._tracker.feed(msg)
        if out is None:
            return
        which, sample = out
        with self._lock:
            if which == "estimate":
                self._latest = sample
                streams = list(self._streams)
            else:
                self._latest_truth = sample
                streams = list(self._truth_streams)
        for stream in streams:
            stream.push(sample)

    def _request_home(self, sysid: int, compid: int) -> None:
        """Ask for HOME_POSITION (MAV_CMD_REQUEST_MESSAGE), the ENU origin; the ACK is not waited for."""
        self.link.send(
            lambda mav: mav.command_long_send(
                sysid,
                compid,
                mavlink.MAV_CMD_REQUEST_MESSAGE,
                0,
                mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )

    # -- state -------------------------------------------------------------

    def wait_heartbeat(self, timeout_s: float | None = None) -> VehicleInfo:
        """The vehicle's identity from its first autopilot HEARTBEAT; raises BridgeError after the timeout."""
        timeout_s = self.config.heartbeat_timeout_s if timeout_s is None else timeout_s
        hb = self._state.heartbeat
        if hb is None:
            hb = self.link.wait_for(["HEARTBEAT"], timeout_s, lambda m: m.autopilot != mavlink.MAV_AUTOPILOT_INVALID)
        if hb is None:
            raise BridgeError(f"no vehicle HEARTBEAT on {self.link.endpoint} within {timeout_s} s")
        chosen = autopilot_of(hb.autopilot) if self._autopilot_choice == "auto" else self._autopilot_choice
        self.vehicle = VehicleInfo(hb.get_srcSystem(), hb.get_srcComponent(), chosen, hb.autopilot, hb.type)
        return self.vehicle

    def _require_vehicle(self) -> VehicleInfo:
        return self.vehicle if self.vehicle is not None else self.wait_heartbeat()

    @property
    def target(self) -> tuple[int, int]:
        v = self._require_vehicle()
        return v.system_id, v.component_id

    @property
    def armed(self) -> bool:
        hb = self._state.heartbeat
        return bool(hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str | None:
        """The mode name from the latest HEARTBEAT, in the vehicle's dialect."""
        hb, v = self._state.heartbeat, self.vehicle
        if hb is None or v is None:
            return None
        return mode_name(v.autopilot, v.mav_type, hb.base_mode, hb.custom_mode)

    @property
    def home(self) -> Home | None:
        return self._tracker.home

    @property
    def latest_pose(self) -> PoseSample | None:
        return self._latest

    @property
    def latest_attitude(self) -> Attitude | None:
        """The autopilot's latest attitude (ATTITUDE_QUATERNION or ATTITUDE), ENU-from-FLU, vehicle time."""
        return self._tracker.attitude

    @property
    def counters(self) -> LinkCounters:
        return self.link.counters

    def poses(self) -> PoseStream:
        """A new stream of estimated poses (ENU/FLU about home, vehicle time) from now on."""
        stream = PoseStream(on_close=lambda: self._drop(self._streams, stream))
        with self._lock:
            self._streams.append(stream)
        return stream

    def truth_poses(self, wait_s: float = 2.0) -> PoseStream | None:
        """A stream of the simulator's true poses (SIM_STATE), or None if none arrives within `wait_s` (a real vehicle)."""
        stream = PoseStream(on_close=lambda: self._drop(self._truth_streams, stream))
        with self._lock:
            self._truth_streams.append(stream)
        deadline = time.monotonic() + wait_s
        while self._latest_truth is None and time.monotonic() < deadline:
            time.sleep(0.02)
        if self._latest_truth is None:
            stream.close()
            return None
        return stream

    def mission_progress(self) -> SampleQueue[MissionProgress]:
        """A queue of every MISSION_ITEM_REACHED and MISSION_CURRENT from now on, in the order they came."""
        queue: SampleQueue[MissionProgress] = SampleQueue(
            2048, on_close=lambda: self._drop(self._progress_queues, queue)
        )
        with self._lock:
            self._progress_queues.append(queue)
        return queue

    def raw_sensors(self) -> SampleQueue[ImuSample | GnssFix]:
        """A queue of the vehicle's raw IMU (HIGHRES_IMU) and GNSS (GPS_RAW_INT) samples from now on, in body FLU."""
        queue: SampleQueue[ImuSample | GnssFix] = SampleQueue(on_close=lambda: self._drop(self._sensor_queues, queue))
        with self._lock:
            self._sensor_queues.append(queue)
        return queue

    def set_raw_sensor_streams(self, interval: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for HIGHRES_IMU and GPS_RAW_INT: 0 their default rate, −1 off.

        Best effort: refusals are logged (a vehicle that refuses keeps sending, or sends nothing, as before).
        """
        for name, msg_id in _RAW_SENSOR_MESSAGES.items():
            result = self.command(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval, timeout_s=0.5, retries=1
            )
            if not result.accepted:
                log.info("setting %s's interval to %g: %s", name, interval, result.result)

    def _drop(self, streams: list, stream) -> None:
        with self._lock:
            if stream in streams:
                streams.remove(stream)

    def wait_position(self, timeout_s: float | None = None) -> PoseSample:
        timeout_s = self.config.home_wait_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while self._latest is None:
            if time.monotonic() > deadline:
                raise BridgeError(f"no GLOBAL_POSITION_INT from the vehicle within {timeout_s} s")
            time.sleep(0.02)
        return self._latest

    # -- commands ----------------------------------------------------------

    def command(
        self, command: int, *params: float, timeout_s: float | None = None, retries: int | None = None
    ) -> CommandResult:
        """COMMAND_LONG with up to seven params; waits for the matching COMMAND_ACK (IN_PROGRESS extends the wait)."""
        sysid, compid = self.target
        p = (list(params) + [0.0] * 7)[:7]
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        retries = self.config.command_retries if retries is None else retries
        with self.link.inbox(["COMMAND_ACK"]) as box:
            for confirmation in range(retries + 1):
                self.link.send(lambda mav, c=confirmation: mav.command_long_send(sysid, compid, command, c, *p))
                deadline = time.monotonic() + timeout_s
                while (remaining := deadline - time.monotonic()) > 0:
                    ack = box.get(remaining, lambda m: m.command == command)
                    if ack is None:
                        break
                    name = _RESULTS.get(ack.result, f"result_{ack.result}")
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + timeout_s
                        continue
                    return CommandResult(command, name, True)
        return CommandResult(command, "no_ack", False)

    def _must(self, name: str, result: CommandResult) -> CommandResult:
        if not result.accepted:
            raise CommandError(name, result)
        return result

    def set_mode(self, name: str) -> CommandResult:
        """MAV_CMD_DO_SET_MODE with the custom mode of `name` in the vehicle's dialect (raises ModeError if unknown)."""
        v = self._require_vehicle()
        base, p2, p3 = set_mode_params(v.autopilot, v.mav_type, name)
        if self.armed:
            base += mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, base, p2, p3)

    def arm(self) -> CommandResult:
        return self._must("arm", self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))

    def disarm(self) -> CommandResult:
        return self._must("disarm", self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0))

    def takeoff(self, alt_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to `alt_m` above home. PX4 reads param7 as AMSL, ArduPilot as above home."""
        v = self._require_vehicle()
        if v.autopilot == "ardupilot":
            params = (0.0, 0.0, 0.0, math.nan, 0.0, 0.0, float(alt_m))
        else:
            if self.home is None:
                self.wait_position()  # the first fix sets home
            home = self.home
            params = (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, home.alt_amsl_m + float(alt_m))
        return self._must("takeoff", self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *params))

    def return_to_launch(self) -> CommandResult:
        result = self.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        return result if result.accepted else self.set_mode("RTL")

    def land(self) -> CommandResult:
        v = self._require_vehicle()
        here = 0.0 if v.autopilot == "ardupilot" else math.nan  # both mean "where it is"
        result = self.command(mavlink.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, math.nan, here, here, 0.0)
        return result if result.accepted else self.set_mode("LAND")

    def abort(self) -> CommandResult:
        """Stop the mission: RTL or land, as `config.abort_action` says."""
        return self.return_to_launch() if self.config.abort_action == "rtl" else self.land()

    def start_mission(self) -> StartResult:
        """MAV_CMD_MISSION_START; without an ACK, confirm the start from mode, MISSION_CURRENT, items or motion."""
        v = self._require_vehicle()
        before_changes = self._state.mission_current_changes
        before_pose = self._latest
        with self.link.inbox(["MISSION_ITEM_REACHED"]) as reached:
            result = self.command(
                mavlink.MAV_CMD_MISSION_START, 0.0, 0.0, timeout_s=self.config.start_ack_timeout_s, retries=0
            )
            if result.accepted:
                return StartResult("accepted", "ack")
            if result.acked:
                raise CommandError("mission start", result)
            log.info(
                "MISSION_START got no ACK within %.1f s; confirming from the vehicle's behaviour",
                self.config.start_ack_timeout_s,
            )
            deadline = time.monotonic() + self.config.start_confirm_timeout_s
            while time.monotonic() < deadline:
                self._check_cancel()
                if self.armed and self.mode == mission_mode(v.autopilot):
                    return StartResult("unknown", "mode")
                if self._state.mission_current_changes != before_changes:
                    return StartResult("unknown", "mission_current")
                if reached.get(0.05) is not None:
                    return StartResult("unknown", "item_reached")
                now = self._latest
                if (
                    before_pose is not None
                    and now is not None
                    and math.dist(now.position_enu_m[:2], before_pose.position_enu_m[:2])
                    > 2 * self.config.acceptance_radius_m
                ):
                    return StartResult("unknown", "position")
        raise FlightError(
            f"MISSION_START was not ACKed and the vehicle showed no sign of starting within {self.config.start_confirm_timeout_s} s"
        )

    # -- missions ----------------------------------------------------------

    def plan(
        self,
        waypoints: list[Waypoint],
        *,
        speed_mps: float | None = None,
        takeoff_alt_m: float | None = None,
        homing: list[Waypoint] = (),
    ) -> MissionPlan:
        v = self._require_vehicle()
        home = self.home
        return survey_mission(
            waypoints,
            dialect=v.autopilot,
            home_item=v.autopilot == "ardupilot" and self.config.ardupilot_home_item,
            takeoff_alt_m=takeoff_alt_m,
            speed_mps=speed_mps,
            fixed_wing=v.fixed_wing,
            home=home.lonlatalt if home is not None else None,
            acceptance_radius_m=self.config.acceptance_radius_m,
            homing=homing,
        )

    def upload_mission(
        self,
        waypoints: list[Waypoint],
        speed_mps: float | None = None,
        *,
        takeoff_alt_m: float | None = None,
        homing: list[Waypoint] = (),
    ) -> MissionPlan:
        """Plan and upload the mission for `waypoints` (then `homing`); returns the plan that the vehicle ACKed."""
        plan = self.plan(waypoints, speed_mps=speed_mps, takeoff_alt_m=takeoff_alt_m, homing=homing)
        upload_mission(
            self.link, self.target, plan, timeout_s=self.config.mission_timeout_s, retries=self.config.mission_retries
        )
        return plan

    def download_mission(self) -> list[MissionItem]:
        return download_mission(
            self.link, self.target, timeout_s=self.config.mission_timeout_s, retries=self.config.mission_retries
        )

    def fly_leaf(self, leaf, **kwargs) -> FlightReport:
        """Fly a `scan-map-single` (params.path, then its way home params.homing) or `fly-waypoints`
        (params.waypoints) leaf; see fly_waypoints (keyword arguments, e.g. on_progress, timeout_s and cancel,
        are passed on to it)."""
        kind = getattr(leaf, "kind", None)
        label = getattr(leaf, "label", repr(leaf))
        if kind == "scan-map-single":
            waypoints = list(leaf.params.path)
            if not waypoints:
                raise MissionError(f"leaf {label}: params.path is empty (no coverage path yet: has it been delegated?)")
        elif kind == "fly-waypoints":
            waypoints = list(leaf.params.waypoints)
        else:
            raise MissionError(f"leaf {label}: the bridge flies scan-map-single or fly-waypoints leaves, not {kind!r}")
        kwargs.setdefault("speed_mps", leaf.params.speed_mps)
        if kind == "scan-map-single" and leaf.params.altitude_m is not None:
            kwargs.setdefault("takeoff_alt_m", leaf.params.altitude_m)
        if kind == "scan-map-single":
            kwargs.setdefault("homing", list(leaf.params.homing))
        return self.fly_waypoints(waypoints, **kwargs)

    def _check_cancel(self) -> None:
        cancel = self._cancel
        if cancel is not None and cancel.is_set():
            raise _Cancelled

    def _wait_altitude(self, alt_m: float) -> None:
        target = self.config.takeoff_reached_fraction * alt_m
        deadline = time.monotonic() + self.config.takeoff_timeout_s
        while (pose := self._latest) is None or pose.rel_alt_m < target:
            self._check_cancel()
            if time.monotonic() > deadline:
                got = "no position" if pose is None else f"{pose.rel_alt_m:.1f} m"
                raise FlightError(f"take-off to {alt_m} m not reached within {self.config.takeoff_timeout_s} s ({got})")
            time.sleep(0.05)

    def _launch(self, report: FlightReport, alt_m: float) -> None:
        """Arm, take off and start, in the dialect's order."""
        v = self._require_vehicle()
        if v.autopilot == "ardupilot" and v.fixed_wing:
            report.arm = self.arm()
            self._check_cancel()
            self._must("set mode AUTO", self.set_mode("AUTO"))
        else:
            if v.autopilot == "ardupilot":
                self._must("set mode GUIDED", self.set_mode(guided_mode(v.autopilot)))
            self._check_cancel()
            report.arm = (
                self.arm() if not self.armed else CommandResult(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, "accepted", False)
            )
            self._check_cancel()
            report.takeoff = self.takeoff(alt_m)
            self._wait_altitude(alt_m)
            mode = self.set_mode(mission_mode(v.autopilot))
            if not mode.accepted:  # MISSION_START switches the mode on its own on both autopilots
                log.info("set mode %s: %s; relying on MISSION_START", mission_mode(v.autopilot), mode.result)
        self._check_cancel()
        report.start = self.start_mission()

    def fly_waypoints(
        self,
        waypoints: list[Waypoint],
        *,
        speed_mps: float | None = None,
        takeoff_alt_m: float | None = None,
        homing: list[Waypoint] = (),
        on_progress: Callable[[ReachedItem, FlightReport], None] | None = None,
        timeout_s: float = 900.0,
        cancel: threading.Event | None = None,
    ) -> FlightReport:
        """Upload, arm, take off, start, and follow the mission to its last item (the way home's last bend,
        when `homing` is given: the survey's `waypoints` come first).

        on_progress runs on the calling thread for each newly reached item (inferred ones too, in seq order).
        Set-up failures (upload refused, arm denied, no take-off) raise; once the vehicle is armed, a timeout
        (wall seconds) or an interrupt aborts (config.abort_action) and the report says so. `cancel`, when set
        (from any thread), aborts the same way within about 0.1 s and returns with aborted=True and
        abort_reason="cancelled" (set before anything was armed, nothing is commanded). Completion is
        concluded as the module docstring says, so a lost MISSION_ITEM_REACHED does not stall the flight.
        """
        self._require_vehicle()
        self.wait_position()
        report = FlightReport(self.upload_mission(waypoints, speed_mps, takeoff_alt_m=takeoff_alt_m, homing=homing))
        self._state.reached_at.clear()  # an earlier mission's
        self._state.current_from.clear()
        lost_before = self.link.counters.links_lost
        alt = next(it.z for it in report.mission.items if it.kind == "takeoff")
        flown = [it.seq for it in report.mission.items if it.kind != "home"]  # ArduPilot never flies its home item
        last = flown[-1]
        deadline = time.monotonic() + timeout_s
        seen: set[int] = set()

        def mark(upto: int, inferred: bool, including: bool = False) -> None:
            """Count the flown items before `upto` (and `upto` itself if `including`) reached, in order."""
            for seq in flown:
                if seq > upto or (seq == upto and not including):
                    break
                if seq in seen:
                    continue
                seen.add(seq)
                item = report.mission.items[seq]
                concluded = inferred or seq != upto
                done = ReachedItem(
                    seq, item.kind, item.waypoint_index, self._reached_time(seq), time.monotonic(), inferred=concluded
                )
                report.reached.append(done)
                if on_progress is not None:
                    on_progress(done, report)

        self._cancel = cancel
        with self.link.inbox(["MISSION_ITEM_REACHED", "MISSION_CURRENT"]) as inbox:
            try:
                self._launch(report, alt)
                has_state = False  # the autopilot fills MISSION_CURRENT.mission_state
                near_since: float | None = None  # vehicle time of entering the last waypoint's acceptance radius
                while last not in seen:
                    self._check_cancel()
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return self._abort_flight(report, f"timeout after {timeout_s} s")
                    msg = inbox.get(min(remaining, 0.1))
                    report.links_lost = self.link.counters.links_lost - lost_before
                    if msg is not None and msg.get_type() == "MISSION_ITEM_REACHED":
                        if report.mission.item(msg.seq) is not None and msg.seq in flown:
                            mark(msg.seq, False, including=True)
                            if msg.seq == last:
                                report.completed_by = "item_reached"
                    elif msg is not None:  # MISSION_CURRENT
                        state = getattr(msg, "mission_state", 0)
                        has_state = has_state or state != 0
                        if state == mavlink.MISSION_STATE_COMPLETE and self._plausible_total(
                            getattr(msg, "total", 0), report, flown
                        ):
                            mark(last, True, including=True)
                            report.completed_by = "mission_state"
                        elif last < msg.seq < NO_MISSION_ITEM:
                            mark(last, True, including=True)
                            report.completed_by = "mission_current"
                        else:
                            mark(msg.seq, True)
                    if last not in seen and not has_state:
                        near_since = self._near_last(report, flown, seen, near_since)
                        pose = self._latest
                        if (
                            near_since is not None
                            and pose is not None
                            and pose.time_s - near_since >= self.config.reached_grace_s
                        ):
                            mark(last, True, including=True)
                            report.completed_by = "position"
            except _Cancelled:
                return self._abort_flight(report, "cancelled")
            except KeyboardInterrupt:
                report.aborted, report.abort_reason = True, "interrupted"
                self.abort()
                raise
            finally:
                self._cancel = None
        report.completed = True
        report.after_mission = self._after_mission()
        return report

    def _reached_time(self, seq: int) -> float | None:
        """When item `seq` was reached, on the vehicle clock: its MISSION_ITEM_REACHED's arrival, else when the
        next item became current, else (neither came yet, e.g. both lost) now."""
        for known in (self._state.reached_at.get(seq), self._state.current_from.get(seq + 1)):
            if known is not None:
                return known
        return self._tracker.vehicle_time_s

    def _after_mission(self) -> CommandResult | None:
        """Command config.after_mission once the last item is done: RTL, land, or nothing ("hold": the vehicle
        holds on its own, as PX4 and ArduPilot do at a mission's end). A refusal is returned, not raised: the
        mission was flown."""
        action = self.config.after_mission
        if action == "hold":
            return None
        try:
            result = self.return_to_launch() if action == "rtl" else self.land()
        except ModeError as exc:  # no such mode on this autopilot (ArduPlane has no LAND mode, for one)
            log.warning("after the mission, %s: %s", action, exc)
            return CommandResult(mavlink.MAV_CMD_DO_SET_MODE, "unsupported", False)
        if not result.accepted:
            log.warning("after the mission, %s: the vehicle answered %s", action, result.result)
        return result

    def _abort_flight(self, report: FlightReport, reason: str) -> FlightReport:
        """Mark the report aborted and, if the vehicle is armed, command the abort action (RTL or land)."""
        report.aborted, report.abort_reason = True, reason
        if self.armed:
            self.abort()
        return report

    @staticmethod
    def _plausible_total(total: int, report: FlightReport, flown: list[int]) -> bool:
        """MISSION_CURRENT.total agrees with our mission: 0 (not supported), its length, or its length without home."""
        return total in (0, len(report.mission), len(flown))

    def _near_last(
        self, report: FlightReport, flown: list[int], seen: set[int], near_since: float | None
    ) -> float | None:
        """Vehicle time since which the vehicle has been near the last waypoint with it current (None: it is not)."""
        item = report.mission.items[flown[-1]]
        pose, home, current = self._latest, self.home, self._state.mission_current
        if item.kind not in ("waypoint", "homing") or pose is None or home is None:
            return None
        if current != item.seq and not (current is None and all(seq in seen for seq in flown[:-1])):
            return None
        goal = enu_about(home, lon_deg=item.lon_deg, lat_deg=item.lat_deg, alt_amsl_m=home.alt_amsl_m + item.z)
        radius = max(item.param2, self.config.acceptance_radius_m)
        horizontal = math.dist(pose.position_enu_m[:2], goal[:2])
        if horizontal > radius or abs(pose.position_enu_m[2] - goal[2]) > max(radius, 1.5):
            return near_since if near_since is not None and self._fixed_wing_passed() else None
        return pose.time_s if near_since is None else near_since

    def _fixed_wing_passed(self) -> bool:
        """A fixed-wing passes through a waypoint (it cannot stop in it): once inside counts."""
        return self.vehicle is not None and self.vehicle.fixed_wing
