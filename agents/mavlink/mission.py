"""A leaf's waypoints as a MAVLink mission, and the mission protocol (upload and download).

The mission (MAVLink mission protocol, https://mavlink.io/en/services/mission.html):

- PX4 / generic: seq 0 is NAV_TAKEOFF to the take-off altitude, then
  DO_CHANGE_SPEED if a speed is given, then one NAV_WAYPOINT per waypoint, then
  one per bend of the way home (a leaf's `homing`, routed round the no-fly zones),
  so the vehicle flies them under the mission and an RTL after it starts where
  home is in sight.
- ArduPilot: seq 0 is the home position (ArduPilot overwrites it with home and
  never flies it), then the same items from seq 1.

Waypoint altitudes are above the take-off point (tst.model.Waypoint), which is
MAVLink's MAV_FRAME_GLOBAL_RELATIVE_ALT_INT; latitudes and longitudes go as degE7.

Upload, as the ground station: MISSION_COUNT → the vehicle requests each item
(MISSION_REQUEST_INT, or the deprecated MISSION_REQUEST, answered with the float
MISSION_ITEM it asks for) → MISSION_ITEM_INT → MISSION_ACK. Every wait has a
timeout; on one, the last message is sent again, up to `retries` times. A MISSION_ACK
other than MAV_MISSION_ACCEPTED fails the upload with the result's name.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from mapping.geo import LonLatAlt

if TYPE_CHECKING:
    from agents.mavlink.link import MavlinkLink
    from tst.model import Waypoint

mavlink = mavutil.mavlink

# MISSION_CURRENT.seq when the vehicle flies no item (UINT16_MAX).
NO_MISSION_ITEM = 0xFFFF

ItemKind = Literal["home", "takeoff", "speed", "waypoint", "homing"]


class MissionError(ValueError):
    """Waypoints or mission parameters that cannot make a mission."""


class MissionTransferError(RuntimeError):
    """The vehicle refused the mission, or stopped answering during a transfer."""


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT, and what it stands for in the leaf."""

    seq: int
    command: int
    frame: int
    x: int  # latitude degE7
    y: int  # longitude degE7
    z: float  # altitude, m, in `frame`
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    current: int = 0
    autocontinue: int = 1
    kind: ItemKind = "waypoint"
    waypoint_index: int | None = None  # index into the leaf's waypoints, for kind == "waypoint"

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7


@dataclass(frozen=True)
class MissionPlan:
    items: tuple[MissionItem, ...]
    dialect: str

    def __len__(self) -> int:
        return len(self.items)

    def item(self, seq: int) -> MissionItem | None:
        return self.items[seq] if 0 <= seq < len(self.items) else None

    @property
    def waypoint_seqs(self) -> list[int]:
        """The survey's waypoints (the way home's bends are not among them)."""
        return [it.seq for it in self.items if it.kind == "waypoint"]

    @property
    def homing_seqs(self) -> list[int]:
        return [it.seq for it in self.items if it.kind == "homing"]


def _e7(deg: float) -> int:
    return round(deg * 1e7)


def survey_mission(
    waypoints: list[Waypoint],
    *,
    dialect: str = "px4",
    home_item: bool | None = None,
    takeoff_alt_m: float | None = None,
    speed_mps: float | None = None,
    fixed_wing: bool = False,
    home: LonLatAlt | None = None,
    acceptance_radius_m: float = 2.0,
    homing: list[Waypoint] = (),
) -> MissionPlan:
    """The mission for `waypoints` (lon, lat, alt above take-off), then the way home's bends `homing`.

    home_item: put home at seq 0 (default: for the "ardupilot" dialect), as ArduPilot expects.
    home: the take-off point (lon, lat, alt AMSL); the take-off item is placed
    there (else at the first waypoint's horizontal position). takeoff_alt_m defaults
    to the first waypoint's altitude. speed_mps adds a DO_CHANGE_SPEED (ground speed
    for rotorcraft, airspeed for fixed-wing) after the take-off. homing: the way home's bends, flown
    after the survey as items of kind "homing" (no waypoint_index: they are not the survey's).
    """
    if not waypoints:
        raise MissionError("a mission needs at least one waypoint")
    if speed_mps is not None and not (math.isfinite(speed_mps) and speed_mps > 0):
        raise MissionError(f"speed_mps must be a positive number, got {speed_mps}")
    alt = waypoints[0].alt if takeoff_alt_m is None else takeoff_alt_m
    if not (math.isfinite(alt) and alt > 0):
        raise MissionError(
            f"the take-off altitude must be positive, got {alt} m (set takeoff_alt_m, or a first waypoint above 0 m)"
        )
    if acceptance_radius_m <= 0:
        raise MissionError(f"acceptance_radius_m must be positive, got {acceptance_radius_m}")
    rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    to_lat, to_lon = (home.lat, home.lon) if home is not None else (waypoints[0].lat, waypoints[0].lon)
    items: list[MissionItem] = []
    with_home = dialect == "ardupilot" if home_item is None else home_item
    if with_home:
        h = home or LonLatAlt(lon=to_lon, lat=to_lat, alt_m=0.0)
        items.append(
            MissionItem(
                0,
                mavlink.MAV_CMD_NAV_WAYPOINT,
                mavlink.MAV_FRAME_GLOBAL_INT,
                _e7(h.lat),
                _e7(h.lon),
                h.alt_m,
                kind="home",
            )
        )
    # NAV_TAKEOFF: param1 pitch (fixed-wing), param4 yaw (NaN: keep).
    items.append(
        MissionItem(
            len(items),
            mavlink.MAV_CMD_NAV_TAKEOFF,
            rel,
            _e7(to_lat),
            _e7(to_lon),
            float(alt),
            param1=15.0 if fixed_wing else 0.0,
            param4=math.nan,
            kind="takeoff",
        )
    )
    if speed_mps is not None:
        speed_type = mavlink.SPEED_TYPE_AIRSPEED if fixed_wing else mavlink.SPEED_TYPE_GROUNDSPEED
        items.append(
            MissionItem(
                len(items),
                mavlink.MAV_CMD_DO_CHANGE_SPEED,
                mavlink.MAV_FRAME_MISSION,
                0,
                0,
                0.0,
                param1=float(speed_type),
                param2=float(speed_mps),
                param3=-1.0,
                kind="speed",
            )
        )
    legs = [("waypoint", waypoints), ("homing", homing)]
    for kind, points in legs:
        for i, wp in enumerate(points):
            # NAV_WAYPOINT: param1 hold s, param2 acceptance radius m, param3 pass radius, param4 yaw (NaN: autopilot's choice).
            items.append(
                MissionItem(
                    len(items),
                    mavlink.MAV_CMD_NAV_WAYPOINT,
                    rel,
                    _e7(wp.lat),
                    _e7(wp.lon),
                    float(wp.alt),
                    param2=acceptance_radius_m,
                    param4=math.nan,
                    kind=kind,
                    waypoint_index=i if kind == "waypoint" else None,
                )
            )
    items[0] = replace(items[0], current=1)
    return MissionPlan(tuple(items), dialect)


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT {result}"


def _send_item(link: MavlinkLink, target: tuple[int, int], item: MissionItem, as_int: bool) -> None:
    if as_int:
        link.send(
            lambda mav: mav.mission_item_int_send(
                target[0],
                target[1],
                item.seq,
                item.frame,
                item.command,
                item.current,
                item.autocontinue,
                item.param1,
                item.param2,
                item.param3,
                item.param4,
                item.x,
                item.y,
                item.z,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
        )
    else:  # the deprecated float form, for a vehicle that asked with MISSION_REQUEST (≈1e-7° float32 rounding)
        frame = {
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
        }.get(item.frame, item.frame)
        link.send(
            lambda mav: mav.mission_item_send(
                target[0],
                target[1],
                item.seq,
                frame,
                item.command,
                item.current,
                item.autocontinue,
                item.param1,
                item.param2,
                item.param3,
                item.param4,
                item.x / 1e7,
                item.y / 1e7,
                item.z,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
        )


def upload_mission(
    link: MavlinkLink, target: tuple[int, int], plan: MissionPlan, *, timeout_s: float = 1.5, retries: int = 5
) -> None:
    """Upload `plan` to (system, component); raises MissionTransferError unless the vehicle ACKs MAV_MISSION_ACCEPTED."""
    kinds = ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"]
    mission = lambda m: getattr(m, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION
    with link.inbox(kinds) as box:
        resend = lambda: link.send(
            lambda mav: mav.mission_count_send(target[0], target[1], len(plan), mavlink.MAV_MISSION_TYPE_MISSION)
        )
        resend()
        misses, highest = 0, -1
        while True:
            msg = box.get(timeout_s, mission)
            if msg is None:
                misses += 1
                if misses > retries:
                    where = "MISSION_COUNT" if highest < 0 else f"item {highest}"
                    raise MissionTransferError(
                        f"mission upload to system {target[0]} timed out: no answer after {where} "
                        f"({retries} retries, {timeout_s} s each)"
                    )
                resend()
                continue
            if msg.get_type() == "MISSION_ACK":
                if msg.type == mavlink.MAV_MISSION_ACCEPTED and highest == len(plan) - 1:
                    return
                if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                    continue  # a stale ACK (e.g. of an earlier transfer): keep waiting for requests
                raise MissionTransferError(f"the vehicle refused the mission: {_result_name(msg.type)}")
            seq = msg.seq
            if not 0 <= seq < len(plan):
                raise MissionTransferError(f"the vehicle requested item {seq} of a {len(plan)}-item mission")
            misses, highest = 0, max(highest, seq)
            as_int = msg.get_type() == "MISSION_REQUEST_INT"
            item = plan.items[seq]
            _send_item(link, target, item, as_int)
            resend = lambda item=item, as_int=as_int: _send_item(link, target, item, as_int)


def download_mission(
    link: MavlinkLink, target: tuple[int, int], *, timeout_s: float = 1.5, retries: int = 5
) -> list[MissionItem]:
    """The vehicle's mission: MISSION_REQUEST_LIST → COUNT → REQUEST_INT/ITEM_INT per item → our ACK."""
    mission = lambda m: getattr(m, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION
    with link.inbox(["MISSION_COUNT", "MISSION_ITEM_INT"]) as box:
        count_msg = None
        for _ in range(retries + 1):
            link.send(lambda mav: mav.mission_request_list_send(target[0], target[1], mavlink.MAV_MISSION_TYPE_MISSION))
            count_msg = box.get(timeout_s, lambda m: m.get_type() == "MISSION_COUNT" and mission(m))
            if count_msg is not None:
                break
        if count_msg is None:
            raise MissionTransferError(f"mission download from system {target[0]} timed out waiting for MISSION_COUNT")
        items: list[MissionItem] = []
        for seq in range(count_msg.count):
            for _ in range(retries + 1):
                link.send(
                    lambda mav, seq=seq: mav.mission_request_int_send(
                        target[0], target[1], seq, mavlink.MAV_MISSION_TYPE_MISSION
                    )
                )
                m = box.get(
                    timeout_s, lambda m, seq=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == seq and mission(m)
                )
                if m is not None:
                    break
            else:
                raise MissionTransferError(f"mission download from system {target[0]} timed out at item {seq}")
            items.append(
                MissionItem(
                    m.seq,
                    m.command,
                    m.frame,
                    m.x,
                    m.y,
                    m.z,
                    m.param1,
                    m.param2,
                    m.param3,
                    m.param4,
                    m.current,
                    m.autocontinue,
                )
            )
        link.send(
            lambda mav: mav.mission_ack_send(
                target[0], target[1], mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION
            )
        )
    return items
