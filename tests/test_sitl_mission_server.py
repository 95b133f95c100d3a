"""The SITL's mission-protocol server in-process: its state machine against a recorded link and a hand-moved clock."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink

from agents.mavlink.mission import MissionItem
from agents.sitl.config import SitlConfig
from agents.sitl.mission_server import MissionServer, check_item

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
PARSER = mavlink.MAVLink(None)
MISSION = mavlink.MAV_MISSION_TYPE_MISSION


def received(name: str, *fields):
    """A message as the vehicle receives it from the ground station (sysid 255, compid 190)."""
    return PARSER.decode(bytearray(getattr(GCS, f"{name}_encode")(*fields).pack(GCS)))


class Link:
    """Records what the server sends: (message, fields)."""

    def __init__(self):
        self.sent = []

    def __getattr__(self, name):
        return lambda *fields: self.sent.append((name.removesuffix("_send"), fields))


class Hooks:
    def __init__(self):
        self.calls = []

    def mission_uploaded(self):
        self.calls.append("uploaded")

    def mission_cleared(self):
        self.calls.append("cleared")

    def mission_set_current(self, seq):
        self.calls.append(("set_current", seq))

    def current_seq(self):
        return 0

    def event(self, text):
        self.calls.append(text)


def item_message(seq: int, lat: float = 58.5, lon: float = 15.0, command=mavlink.MAV_CMD_NAV_WAYPOINT):
    return received("mission_item_int", 1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1,
                    0.0, 0.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), 20.0, MISSION)  # fmt: skip


def server(autopilot="px4", **fields):
    clock = [0.0]
    hooks = Hooks()
    config = SitlConfig(autopilot=autopilot, protocol_timeout_s=1.0, protocol_retries=2, **fields)
    return MissionServer(config, lambda: clock[0], hooks), Link(), hooks, clock


def test_an_upload_requests_each_item_then_acknowledges_and_stores_the_mission():
    s, link, hooks, _ = server()
    s.on_count(link, received("mission_count", 1, 1, 2, MISSION))
    s.on_item(link, item_message(0))
    s.on_item(link, item_message(1, lat=58.6))
    assert link.sent == [
        ("mission_request_int", (255, 190, 0, MISSION)),
        ("mission_request_int", (255, 190, 1, MISSION)),
        ("mission_ack", (255, 190, mavlink.MAV_MISSION_ACCEPTED, MISSION)),
    ]
    assert [i.x for i in s.mission.items] == [585_000_000, 586_000_000] and s.transfer is None
    assert hooks.calls == ["mission uploaded: 2 items", "uploaded"]


def test_a_lost_item_is_requested_again_after_the_timeout_then_the_upload_is_cancelled():
    s, link, _, clock = server()
    s.on_count(link, received("mission_count", 1, 1, 2, MISSION))
    for now in (0.5, 1.0, 2.0, 3.0):  # not yet at 0.5 s; then every second, twice, then give up
        clock[0] = now
        s.service(link)
    assert [m for m, _ in link.sent] == ["mission_request_int"] * 3 + ["mission_ack"]
    assert link.sent[-1][1][2] == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert s.transfer is None and s.mission.items == ()


def test_ardupilot_stores_its_home_at_seq_0_whatever_was_uploaded_there():
    s, link, _, _ = server(autopilot="ardupilot", home_lat=58.4, home_lon=15.6, home_alt_m=90.0)
    s.on_count(link, received("mission_count", 1, 1, 2, MISSION))
    s.on_item(link, item_message(0, lat=10.0, lon=20.0))
    s.on_item(link, item_message(1))
    home = s.mission.items[0]
    assert (home.x, home.y, home.z, home.frame) == (584_000_000, 156_000_000, 90.0, mavlink.MAV_FRAME_GLOBAL_INT)
    assert s.mission.first_item == 1


def test_an_empty_count_clears_and_fences_are_refused():
    s, link, hooks, _ = server()
    s.on_count(link, received("mission_count", 1, 1, 0, MISSION))
    s.on_count(link, received("mission_count", 1, 1, 3, mavlink.MAV_MISSION_TYPE_FENCE))
    assert [f[2] for _, f in link.sent] == [mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_UNSUPPORTED]
    assert hooks.calls == ["cleared"]


def test_items_are_checked_for_their_command_frame_and_coordinates():
    def item(**fields):
        base = dict(seq=0, command=mavlink.MAV_CMD_NAV_WAYPOINT, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                    x=585_000_000, y=150_000_000, z=20.0)  # fmt: skip
        return MissionItem(**{**base, **fields})

    assert check_item(item()) == mavlink.MAV_MISSION_ACCEPTED
    assert check_item(item(command=mavlink.MAV_CMD_DO_SET_SERVO)) == mavlink.MAV_MISSION_UNSUPPORTED
    assert check_item(item(frame=mavlink.MAV_FRAME_LOCAL_NED)) == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    assert check_item(item(x=910_000_000)) == mavlink.MAV_MISSION_INVALID_PARAM5_X  # latitude is x (param5)
    assert check_item(item(y=-1_810_000_000)) == mavlink.MAV_MISSION_INVALID_PARAM6_Y  # longitude is y (param6)
    assert check_item(item(z=float("nan"))) == mavlink.MAV_MISSION_ERROR
    take_off_here = item(command=mavlink.MAV_CMD_NAV_TAKEOFF, x=0, y=0)
    assert check_item(take_off_here) == mavlink.MAV_MISSION_ACCEPTED  # lat/lon 0: here
