"""Flight modes of PX4 and ArduPilot: names ↔ the HEARTBEAT `custom_mode` and the DO_SET_MODE parameters.

The tables are pymavlink's (`mavutil.px4_map`, `mode_mapping_acm`, `mode_mapping_apm`),
so they follow upstream. PX4 packs `custom_mode` as a union of
{reserved: u16, main_mode: u8, sub_mode: u8} (px4_custom_mode.h), so main mode
is bits 16–23 and sub mode bits 24–31. ArduPilot's `custom_mode` is the mode
number of the vehicle's own table (Copter and Plane differ).

This is the one mode table of skyfuse: the bridge names and commands modes with it,
and the SITL encodes its HEARTBEAT (`agents.sitl.streams`) and decodes DO_SET_MODE (`agents.sitl.commands`)
with it (`custom_mode_of`, `mode_from_set_mode`), so both ends agree by construction.

Autopilot dialects: "px4", "ardupilot", and "generic" for an autopilot whose
HEARTBEAT says MAV_AUTOPILOT_GENERIC. MAVSDK's server components (which act as the
autopilot in tests) say GENERIC but encode PX4 custom modes, so "generic" is
driven with PX4's modes and commands.
"""

from __future__ import annotations

import math
import os
from typing import Literal

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

mavlink = mavutil.mavlink

Autopilot = Literal["px4", "ardupilot", "generic"]


class ModeError(ValueError):
    """A mode name that the vehicle's autopilot does not have."""


def autopilot_of(heartbeat_autopilot: int) -> Autopilot:
    """The dialect for a HEARTBEAT's `autopilot` field."""
    if heartbeat_autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return "px4"
    if heartbeat_autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return "generic"


def is_fixed_wing(mav_type: int) -> bool:
    return mav_type in (mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_TYPE_FLAPPING_WING)


def _ardupilot_table(mav_type: int) -> dict[int, str]:
    return mavutil.mode_mapping_apm if is_fixed_wing(mav_type) else mavutil.mode_mapping_acm


# PX4 modes that pymavlink's px4_map lacks: AUTO.READY (px4_custom_mode.h, PX4_CUSTOM_SUB_MODE_AUTO_READY).
_PX4_EXTRA = {"READY": (29, 4, 1)}


def _px4_table() -> dict[str, tuple[int, int, int]]:
    return {**mavutil.px4_map, **_PX4_EXTRA}


def mode_name(autopilot: Autopilot, mav_type: int, base_mode: int, custom_mode: int) -> str:
    """The mode name a HEARTBEAT reports ("MISSION", "AUTO", "GUIDED", ...); "UNKNOWN(n)" if not in the table."""
    if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and custom_mode == 0:
        return "UNKNOWN(0)"
    if autopilot == "ardupilot":
        return _ardupilot_table(mav_type).get(custom_mode, f"UNKNOWN({custom_mode})")
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    for name, (_, m, s) in _px4_table().items():
        if m == main and s == sub:
            return name
    return f"UNKNOWN({custom_mode})"


def set_mode_params(autopilot: Autopilot, mav_type: int, name: str) -> tuple[float, float, float]:
    """(param1 base mode, param2, param3) of MAV_CMD_DO_SET_MODE for `name`.

    PX4: param2 = main mode, param3 = sub mode. ArduPilot: param2 = the mode number.
    """
    key = name.upper()
    custom = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot == "ardupilot":
        table = {v: k for k, v in _ardupilot_table(mav_type).items()}
        if key not in table:
            raise ModeError(
                f"ArduPilot {'Plane' if is_fixed_wing(mav_type) else 'Copter'} has no mode {name!r}; "
                f"known: {', '.join(sorted(table))}"
            )
        return custom, float(table[key]), 0.0
    aliases = {
        "HOLD": "LOITER",
        "AUTO": "MISSION",
        "AUTO.MISSION": "MISSION",
        "AUTO.LOITER": "LOITER",
        "AUTO.RTL": "RTL",
        "AUTO.LAND": "LAND",
        "AUTO.TAKEOFF": "TAKEOFF",
    }
    key = aliases.get(key, key)
    table = _px4_table()
    if key not in table:
        raise ModeError(f"PX4 has no mode {name!r}; known: {', '.join(sorted(table))}")
    _, main, sub = table[key]
    return custom, float(main), float(sub)


def custom_mode_of(autopilot: Autopilot, mav_type: int, name: str) -> int:
    """HEARTBEAT.custom_mode of the mode `name` (the inverse of `mode_name`; raises ModeError if unknown).

    PX4: main << 16 | sub << 24 (px4_custom_mode.h's union). ArduPilot: the mode number.
    """
    _, p2, p3 = set_mode_params(autopilot, mav_type, name)
    if autopilot == "ardupilot":
        return int(p2)
    return (int(p2) << 16) | (int(p3) << 24)


def mode_from_set_mode(
    autopilot: Autopilot, mav_type: int, base_mode: float, param2: float, param3: float
) -> str | None:
    """The mode name that MAV_CMD_DO_SET_MODE (param1 base mode, param2/param3) asks for (the inverse of
    `set_mode_params`), or None: no CUSTOM_MODE_ENABLED flag, or a mode not in the table."""
    if not (math.isfinite(base_mode) and math.isfinite(param2) and math.isfinite(param3)):
        return None
    if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    if autopilot == "ardupilot":
        return _ardupilot_table(mav_type).get(int(param2))
    main, sub = int(param2), int(param3)
    for name, (_, m, s) in _px4_table().items():
        if m == main and s == sub:
            return name
    return None


def mission_mode(autopilot: Autopilot) -> str:
    """The mode in which the vehicle flies the uploaded mission."""
    return "AUTO" if autopilot == "ardupilot" else "MISSION"


def guided_mode(autopilot: Autopilot) -> str:
    return "GUIDED" if autopilot == "ardupilot" else "LOITER"


# HEARTBEAT.base_mode of each mode, as the autopilots compute it (flags beyond CUSTOM_MODE_ENABLED and SAFETY_ARMED).
# PX4 (mavlink_messages.cpp, get_mavlink_navigation_mode): AUTO.* and OFFBOARD set AUTO|GUIDED|STABILIZE; the manual
# modes set MANUAL_INPUT, with STABILIZE (and POSCTL GUIDED too); MANUAL is stabilised on rotorcraft only.
_PX4_MANUAL_FLAGS = {
    "MANUAL": mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,  # | STABILIZE on rotorcraft, below
    "ACRO": mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    "RATTITUDE": mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    "STABILIZED": mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED,
    "ALTCTL": mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED,
    "POSCTL": mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED,
}
_PX4_AUTO_FLAGS = (
    mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
)
# ArduPilot (GCS_MAVLINK_{Copter,Plane}::base_mode): never AUTO ("the system finds its own goal positions", which it
# does not claim); STABILIZE and MANUAL_INPUT (stick mixing, on by default) in every mode; GUIDED in the modes that
# fly to positions. Copter's list is its mode table's (newer releases ask the position controller, which agrees).
_COPTER_GUIDED = {"AUTO", "AUTO_RTL", "RTL", "LOITER", "AVOID_ADSB", "FOLLOW", "GUIDED", "CIRCLE", "POSHOLD", "BRAKE",
                  "SMART_RTL"}  # fmt: skip
_PLANE_GUIDED = {"AUTO", "RTL", "LOITER", "THERMAL", "AVOID_ADSB", "GUIDED", "CIRCLE", "TAKEOFF", "AUTOLAND", "QRTL",
                 "LOITERALTQLAND"}  # fmt: skip


def base_mode_of(autopilot: Autopilot, mav_type: int, name: str, armed: bool) -> int:
    """HEARTBEAT.base_mode that PX4 or ArduPilot sends in the mode `name` (a name of `mode_name`'s tables)."""
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    key = name.upper()
    if autopilot == "ardupilot":
        if is_fixed_wing(mav_type) and key == "INITIALISING":
            return flags & ~mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        guided = _PLANE_GUIDED if is_fixed_wing(mav_type) else _COPTER_GUIDED
        flags |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        return flags | (mavlink.MAV_MODE_FLAG_GUIDED_ENABLED if key in guided else 0)
    if key in _PX4_MANUAL_FLAGS:
        flags |= _PX4_MANUAL_FLAGS[key]
        if key == "MANUAL" and not is_fixed_wing(mav_type):
            flags |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        return flags
    return flags | _PX4_AUTO_FLAGS
