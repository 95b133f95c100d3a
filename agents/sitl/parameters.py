"""The SITL's parameters: a few that drive the simulation, in the imitated autopilot's names, over MAVLink.

Take-off and RTL altitudes, the acceptance radius, the cruise speed and the
(read-only) system id. PX4 names them MIS_TAKEOFF_ALT, RTL_RETURN_ALT,
NAV_ACC_RAD, MPC_XY_CRUISE (FW_AIRSPD_TRIM) and MAV_SYS_ID; ArduPilot
PILOT_TKOFF_ALT, RTL_ALT (ArduPlane: RTL_ALTITUDE), WPNAV_RADIUS, WPNAV_SPEED
and SYSID_THISMAV, several of them in centimetres. Values are kept in SI units;
the wire value is value × scale, and integers travel as the autopilot encodes
them (its AUTOPILOT_VERSION capabilities say which).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace

from agents.mavlink.link import mavlink
from agents.platforms import PlatformModel
from agents.sitl.config import SitlConfig


@dataclass
class Param:
    """One parameter: what it drives (`key`), its value in SI units and the range a PARAM_SET may set, and how it
    travels: wire value = value × scale (ArduPilot's centimetres), as `param_type`."""

    key: str
    value: float
    low: float
    high: float
    scale: float = 1.0
    param_type: int = mavlink.MAV_PARAM_TYPE_REAL32
    writable: bool = True


def parameter_table(config: SitlConfig, model: PlatformModel) -> dict[str, Param]:
    """The parameters by the autopilot's names, with the ranges a PARAM_SET may set (PX4's NAV_ACC_RAD range;
    the others sensible bounds of this simulation)."""
    c, m = config, model
    fixed_wing = not m.can_hover
    altitude = {"low": 1.0, "high": 1000.0}
    table = {
        "takeoff_alt": Param("takeoff_alt", c.takeoff_alt_m, **altitude),
        "rtl_alt": Param("rtl_alt", c.rtl_alt_m, **altitude),
        "acceptance": Param("acceptance", c.acceptance_radius_m, 0.05, 200.0),
        "cruise": Param("cruise", m.cruise_speed_mps, m.min_speed_mps or 0.1, m.max_speed_mps),
        "sysid": Param("sysid", float(c.sysid), 1.0, 255.0, writable=False),  # fixed for the vehicle's life
    }
    if c.autopilot == "px4":
        speed = "FW_AIRSPD_TRIM" if fixed_wing else "MPC_XY_CRUISE"
        names = {"MIS_TAKEOFF_ALT": "takeoff_alt", "RTL_RETURN_ALT": "rtl_alt", "NAV_ACC_RAD": "acceptance",
                 speed: "cruise", "MAV_SYS_ID": "sysid"}  # fmt: skip
        table["sysid"] = replace(table["sysid"], param_type=mavlink.MAV_PARAM_TYPE_INT32)
    else:
        rtl = "RTL_ALTITUDE" if fixed_wing else "RTL_ALT"
        names = {"PILOT_TKOFF_ALT": "takeoff_alt", rtl: "rtl_alt", "WPNAV_RADIUS": "acceptance",
                 "WPNAV_SPEED": "cruise", "SYSID_THISMAV": "sysid"}  # fmt: skip
        centimetres = {"takeoff_alt", "acceptance", "cruise"} | ({"rtl_alt"} if not fixed_wing else set())
        for key in centimetres:
            table[key] = replace(table[key], scale=100.0)
        table["sysid"] = replace(table["sysid"], param_type=mavlink.MAV_PARAM_TYPE_INT16)  # AP_Int16
    return {name: table[key] for name, key in names.items()}


def param_name(msg) -> str:
    """PARAM_REQUEST_READ / PARAM_SET's param_id as text (pymavlink gives str or bytes, NUL-padded)."""
    name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
    return name.rstrip("\x00")


class Parameters:
    """The vehicle's parameter table and the parameter protocol (PARAM_REQUEST_LIST / _READ, PARAM_SET)."""

    def __init__(self, config: SitlConfig, model: PlatformModel):
        self.autopilot = config.autopilot
        self.table = parameter_table(config, model)

    def value(self, key: str) -> float:
        """The value (SI units) of the parameter that drives `key` (takeoff_alt, rtl_alt, acceptance, ...)."""
        for param in self.table.values():
            if param.key == key:
                return param.value
        raise KeyError(key)

    def wire_value(self, param: Param) -> float:
        """PARAM_VALUE.param_value: REAL32 as is; an integer as the autopilot encodes it: PX4 copies the int's
        bytes into the float (PARAM_ENCODE_BYTEWISE), ArduPilot casts it (PARAM_ENCODE_C_CAST)."""
        value = param.value * param.scale
        if param.param_type == mavlink.MAV_PARAM_TYPE_REAL32:
            return float(value)
        if self.autopilot == "px4":
            return struct.unpack("<f", struct.pack("<i", round(value)))[0]
        return float(round(value))

    def send(self, mav, index: int) -> None:
        name = list(self.table)[index]
        param = self.table[name]
        mav.param_value_send(name.encode(), self.wire_value(param), param.param_type, len(self.table), index)

    def on_request_list(self, mav, msg) -> None:
        for index in range(len(self.table)):
            self.send(mav, index)

    def on_request_read(self, mav, msg) -> None:
        name = param_name(msg)
        names = list(self.table)
        if msg.param_index >= 0 and msg.param_index < len(names):
            self.send(mav, msg.param_index)
        elif name in self.table:
            self.send(mav, names.index(name))  # an unknown name gets no answer, as on PX4

    def on_set(self, mav, msg, on_cruise: Callable[[float], None], event: Callable[[str], None]) -> None:
        """Set a writable parameter to a finite value within its range. Every PARAM_SET of a known parameter is
        answered with PARAM_VALUE holding the value now in force, as PX4 and ArduPilot do: a refused one (out
        of range, NaN, read-only) thus reads back unchanged. An unknown name gets no answer, as on PX4.
        `on_cruise(speed)` applies a new cruise speed; `event(text)` reports a refusal."""
        name = param_name(msg)
        if name not in self.table:
            return
        param = self.table[name]
        value = msg.param_value / param.scale  # (the only integer parameter is read-only: no decoding needed)
        if param.writable and math.isfinite(value) and param.low <= value <= param.high:
            param.value = value
            if param.key == "cruise":
                on_cruise(value)
        else:
            event(f"PARAM_SET {name} {msg.param_value:g} refused")
        self.send(mav, list(self.table).index(name))
