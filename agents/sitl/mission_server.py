"""The vehicle side of the MAVLink mission protocol (https://mavlink.io/en/services/mission.html).

Upload: MISSION_COUNT → MISSION_REQUEST_INT for each seq → MISSION_ITEM_INT (or
the deprecated float MISSION_ITEM) → MISSION_ACK, re-requesting a missing item
after `protocol_timeout_s` (wall seconds) up to `protocol_retries` times, then
MAV_MISSION_OPERATION_CANCELLED. Download: MISSION_REQUEST_LIST → MISSION_COUNT
→ the ground station's MISSION_REQUEST_INT / MISSION_REQUEST → the item → its
MISSION_ACK. Also MISSION_CLEAR_ALL and MISSION_SET_CURRENT. mission_type is
honoured: this vehicle holds no fence or rally points, so only empty ones are
accepted. With ArduPilot's convention (`home_offset` 1) whatever is uploaded
at seq 0 is stored as home, as AP_Mission does.

The server owns the stored mission and the transfer in progress; what the
autopilot does about a new, cleared or re-started mission is the `MissionHooks`'.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

from agents.mavlink.link import mavlink
from agents.mavlink.mission import MissionItem
from agents.sitl.autopilot import Mission
from agents.sitl.config import SitlConfig

_MISSION_BAD_LATITUDE, _MISSION_BAD_LONGITUDE = (
    mavlink.MAV_MISSION_INVALID_PARAM5_X,
    mavlink.MAV_MISSION_INVALID_PARAM6_Y,
)
_POSITIONAL = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND)
MISSION_COMMANDS = _POSITIONAL + (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_CHANGE_SPEED)
_GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
                  mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)  # fmt: skip


def item_from_message(msg) -> MissionItem:
    """A received MISSION_ITEM_INT (or the deprecated float MISSION_ITEM) as the stored item (x, y: degE7)."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":  # float degrees: the deprecated form
        x, y = round(x * 1e7), round(y * 1e7)
    return MissionItem(
        seq=msg.seq, command=msg.command, frame=msg.frame, x=int(x), y=int(y), z=float(msg.z),
        param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
        current=msg.current, autocontinue=msg.autocontinue,
    )  # fmt: skip


def check_item(item: MissionItem) -> int:
    """MAV_MISSION_RESULT of storing `item`: ACCEPTED, or why not."""
    if item.command not in MISSION_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED
    positional = item.command in _POSITIONAL
    if positional and item.frame not in _GLOBAL_FRAMES:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if positional and not -90e7 <= item.x <= 90e7:
        return _MISSION_BAD_LATITUDE
    if positional and not -180e7 <= item.y <= 180e7:
        return _MISSION_BAD_LONGITUDE
    if item.command == mavlink.MAV_CMD_NAV_WAYPOINT and (item.x == 0 and item.y == 0):
        return _MISSION_BAD_LATITUDE
    if positional and not math.isfinite(item.z):
        return mavlink.MAV_MISSION_ERROR
    return mavlink.MAV_MISSION_ACCEPTED


class MissionHooks(Protocol):
    """What the vehicle does when the mission changes."""

    def mission_uploaded(self) -> None: ...  # a whole new mission is stored (and acknowledged)
    def mission_cleared(self) -> None: ...  # the mission is now empty (before the acknowledgement)
    def mission_set_current(self, seq: int | None) -> None: ...  # MISSION_SET_CURRENT (None: out of range)
    def current_seq(self) -> int: ...
    def event(self, text: str) -> None: ...


@dataclass
class _Transfer:
    """A mission upload or download in progress (vehicle side)."""

    kind: Literal["upload", "download"]
    peer: tuple[int, int]
    mission_type: int
    count: int
    next_seq: int = 0
    deadline: float = 0.0
    retries: int = 0
    items: list | None = None


def _peer(msg) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


class MissionServer:
    """The stored mission (`mission`) and the mission protocol's vehicle side; `clock` is the wall clock."""

    def __init__(self, config: SitlConfig, clock: Callable[[], float], hooks: MissionHooks):
        self.config = config
        self.clock = clock
        self.hooks = hooks
        self.home_offset = 1 if config.autopilot == "ardupilot" else 0  # ArduPilot: seq 0 is home
        self.mission = Mission((), self.home_offset)
        self.transfer: _Transfer | None = None

    def _home_item(self, uploaded: MissionItem) -> MissionItem:
        """ArduPilot's seq 0: the vehicle's home (absolute altitude), whatever was uploaded there."""
        home = self.config.home
        return MissionItem(seq=0, command=mavlink.MAV_CMD_NAV_WAYPOINT, frame=mavlink.MAV_FRAME_GLOBAL_INT,
                           x=round(home.lat * 1e7), y=round(home.lon * 1e7), z=float(home.alt_m),
                           current=uploaded.current)  # fmt: skip

    def clear(self) -> None:
        self.mission = Mission((), self.home_offset)
        self.hooks.mission_cleared()

    # --- upload ----------------------------------------------------------------------------------------

    def on_count(self, mav, msg) -> None:
        peer, mission_type = _peer(msg), getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION:  # no fence or rally storage: only an empty one
            result = mavlink.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
            mav.mission_ack_send(*peer, result, mission_type)
            return
        if msg.count == 0:
            self.clear()
            mav.mission_ack_send(*peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)
            return
        self.transfer = _Transfer("upload", peer, mission_type, msg.count, items=[])
        self._request_next(mav)

    def _request_next(self, mav) -> None:
        t = self.transfer
        mav.mission_request_int_send(t.peer[0], t.peer[1], t.next_seq, t.mission_type)
        t.deadline = self.clock() + self.config.protocol_timeout_s

    def on_item(self, mav, msg) -> None:
        t = self.transfer
        if t is None or t.kind != "upload" or _peer(msg) != t.peer:
            return
        if msg.seq != t.next_seq:  # a duplicate or one from the future: ask again for the one we need
            self._request_next(mav)
            return
        item = item_from_message(msg)
        if msg.seq == 0 and self.home_offset:
            item = self._home_item(item)  # ArduPilot: seq 0 is home
        check = check_item(item)
        if check != mavlink.MAV_MISSION_ACCEPTED:
            mav.mission_ack_send(t.peer[0], t.peer[1], check, t.mission_type)
            self.hooks.event(f"mission upload refused at item {msg.seq} (MAV_MISSION_RESULT {check})")
            self.transfer = None
            return
        t.items.append(item)
        t.next_seq += 1
        t.retries = 0
        if t.next_seq < t.count:
            self._request_next(mav)
            return
        self.mission = Mission(tuple(t.items), self.home_offset)
        self.transfer = None
        mav.mission_ack_send(t.peer[0], t.peer[1], mavlink.MAV_MISSION_ACCEPTED, t.mission_type)
        self.hooks.event(f"mission uploaded: {len(t.items)} items")
        self.hooks.mission_uploaded()

    # --- download ----------------------------------------------------------------------------------------

    def on_request_list(self, mav, msg) -> None:
        peer, mission_type = _peer(msg), getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        count = len(self.mission.items) if mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        mav.mission_count_send(peer[0], peer[1], count, mission_type)
        if count:
            deadline = self.clock() + self.config.protocol_timeout_s
            self.transfer = _Transfer("download", peer, mission_type, count, deadline=deadline)

    def on_request(self, mav, msg) -> None:
        peer, mission_type = _peer(msg), getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        items = self.mission.items
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(items):
            mav.mission_ack_send(peer[0], peer[1], mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        i = items[msg.seq]
        current = int(i.seq == self.hooks.current_seq())
        if msg.get_type() == "MISSION_REQUEST":  # the deprecated float form
            mav.mission_item_send(peer[0], peer[1], i.seq, i.frame, i.command, current, i.autocontinue,
                                  i.param1, i.param2, i.param3, i.param4, i.x * 1e-7, i.y * 1e-7, i.z, mission_type)  # fmt: skip
        else:
            mav.mission_item_int_send(peer[0], peer[1], i.seq, i.frame, i.command, current, i.autocontinue,
                                      i.param1, i.param2, i.param3, i.param4, i.x, i.y, i.z, mission_type)  # fmt: skip
        if self.transfer is not None and self.transfer.kind == "download":
            self.transfer.next_seq = msg.seq + 1
            self.transfer.deadline = self.clock() + self.config.protocol_timeout_s

    def on_ack(self, mav, msg) -> None:
        if self.transfer is not None and self.transfer.kind == "download" and _peer(msg) == self.transfer.peer:
            self.transfer = None  # the ground station has the whole mission

    # --- the rest ----------------------------------------------------------------------------------------

    def on_clear_all(self, mav, msg) -> None:
        peer, mission_type = _peer(msg), getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if mission_type in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self.clear()
        mav.mission_ack_send(peer[0], peer[1], mavlink.MAV_MISSION_ACCEPTED, mission_type)

    def on_set_current(self, mav, msg) -> None:
        in_range = 0 <= msg.seq < len(self.mission.items)
        self.hooks.mission_set_current(max(msg.seq, self.mission.first_item) if in_range else None)

    def service(self, mav) -> None:
        """Vehicle-side timeouts: re-request a missing upload item (or re-send the download's count), then give up."""
        t = self.transfer
        if t is None or self.clock() < t.deadline:
            return
        if t.retries >= self.config.protocol_retries:
            if t.kind == "upload":
                mav.mission_ack_send(t.peer[0], t.peer[1], mavlink.MAV_MISSION_OPERATION_CANCELLED, t.mission_type)
                self.hooks.event(f"mission upload timed out at item {t.next_seq}")
            self.transfer = None
            return
        t.retries += 1
        if t.kind == "upload":
            self._request_next(mav)
        elif t.next_seq == 0:  # the count may have been lost
            mav.mission_count_send(t.peer[0], t.peer[1], t.count, t.mission_type)
            t.deadline = self.clock() + self.config.protocol_timeout_s
        else:
            self.transfer = None  # downloads are driven by the ground station: it re-requests

    HANDLERS = {
        "MISSION_COUNT": on_count, "MISSION_ITEM_INT": on_item, "MISSION_ITEM": on_item,
        "MISSION_REQUEST_LIST": on_request_list, "MISSION_REQUEST_INT": on_request, "MISSION_REQUEST": on_request,
        "MISSION_ACK": on_ack, "MISSION_CLEAR_ALL": on_clear_all, "MISSION_SET_CURRENT": on_set_current,
    }  # fmt: skip
