"""How to run one simulated vehicle (`SitlConfig`), and the error a config that cannot run raises."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from agents.mavlink.link import parse_connection
from agents.sitl.errors import ErrorModel
from mapping.geo import LonLatAlt

_MODEL = ConfigDict(extra="forbid", frozen=True)


class SitlError(ValueError):
    """A SITL configuration that cannot run: a bad connection string, platform or home."""


class SitlConfig(BaseModel):
    """How to run one simulated vehicle. Defaults run a PX4-style RMAX over Motala talking to udpout:127.0.0.1:14550."""

    model_config = _MODEL

    platform: Literal["rmax", "techpod", "quad"] = Field("rmax", description="Airframe preset (agents.platforms).")
    sysid: int = Field(1, ge=1, le=255, description="MAVLink system id of the vehicle.")
    compid: int = Field(1, ge=1, le=255, description="MAVLink component id (1: MAV_COMP_ID_AUTOPILOT1).")
    connect: str = Field(
        "udpout:127.0.0.1:14550", description="pymavlink connection string: udpout|udpin|tcp|tcpin:HOST:PORT."
    )
    autopilot: Literal["px4", "ardupilot"] = Field(
        "px4", description="Whose mode numbers and parameter names to imitate."
    )
    # Home by name, never by position: `skyfuse sitl --home` takes them as LAT,LON,ALT (latitude first).
    home_lat: float = Field(
        58.5, ge=-90, le=90, description="Home latitude, degrees (WGS84); --home LAT,LON,ALT gives it first."
    )
    home_lon: float = Field(
        15.0, ge=-180, le=180, description="Home longitude, degrees (WGS84); --home LAT,LON,ALT gives it second."
    )
    home_alt_m: float = Field(
        100.0, description="Home altitude AMSL, metres (also its ellipsoidal height here); --home's third number."
    )
    speedup: float = Field(1.0, gt=0, le=1000, description="Simulated seconds per wall second.")
    errors: ErrorModel | None = Field(None, description="Navigation errors; None draws ErrorModel.per_vehicle(sysid).")
    physics_rate_hz: float = Field(50.0, gt=0, le=1000, description="Kinematics step rate (simulated).")
    telemetry_rate_hz: float = Field(
        10.0, gt=0, le=200, description="Rate of the estimate streams and SIM_STATE (simulated)."
    )
    vfr_hud_rate_hz: float = Field(
        4.0,
        gt=0,
        le=200,
        description="Rate of VFR_HUD (simulated): what MAVProxy, QGC "
        "and Mission Planner read speed and climb from. PX4 and ArduPilot send it at 4 Hz.",
    )
    raw_sensors: bool = Field(True, description="Send HIGHRES_IMU and GPS_RAW_INT.")
    takeoff_alt_m: float = Field(10.0, gt=0, description="Take-off altitude above home when a command gives none.")
    rtl_alt_m: float = Field(30.0, gt=0, description="Minimum return altitude above home.")
    acceptance_radius_m: float = Field(
        2.0, gt=0, description="Waypoint acceptance radius of rotorcraft (fixed-wing: its turn radius)."
    )
    auto_disarm_s: float | None = Field(
        2.0, ge=0, description="Disarm this many simulated seconds after landing; None: never."
    )
    protocol_timeout_s: float = Field(
        1.0, gt=0, description="Wall seconds to wait for a mission-protocol reply before retrying."
    )
    protocol_retries: int = Field(
        5, ge=0, description="Retries of a mission-protocol request before the transfer is cancelled."
    )
    signing_key_hex: str | None = Field(
        None, description="64 hex digits: sign outgoing messages and reject unsigned ones."
    )
    drop_item_reached: tuple[int, ...] = Field(
        (),
        description="FOR TESTS ONLY: mission seqs whose MISSION_ITEM_REACHED is not sent, as if the link lost it "
        "(to test a ground station's recovery from MISSION_CURRENT). The mission is flown as usual.",
    )

    @property
    def home(self) -> LonLatAlt:
        """Home as named lon-first coordinates (degrees, degrees, metres AMSL)."""
        return LonLatAlt(lon=self.home_lon, lat=self.home_lat, alt_m=self.home_alt_m)

    @field_validator("connect")
    @classmethod
    def _connection(cls, value: str) -> str:
        endpoint = parse_connection(value)  # the bridge's parser: one grammar for both ends of the link
        if endpoint.scheme not in ("udpin", "udpout", "tcp", "tcpin"):
            raise ValueError(
                f"{value!r}: the simulated vehicle talks over the network (udpout|udpin|tcp|tcpin:HOST:PORT)"
            )
        return value

    @field_validator("signing_key_hex")
    @classmethod
    def _key(cls, value: str | None) -> str | None:
        if value is not None and not re.fullmatch(r"[0-9A-Fa-f]{64}", value):
            raise ValueError("signing_key_hex must be 64 hex digits (a 32-byte key)")
        return value

    @classmethod
    def make(cls, **fields) -> SitlConfig:
        """Build a config, raising SitlError (a ValueError naming the field) instead of pydantic's ValidationError."""
        from pydantic import ValidationError

        from services.common import describe

        try:
            return cls(**fields)
        except ValidationError as exc:
            raise SitlError(describe(exc)) from None
