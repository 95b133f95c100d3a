"""Agent profiles: what each UAV is, carries and can execute. A fleet file lists them.

The numbers follow the collaborative reconstruction paper's platforms: a
Yamaha RMAX rotary-wing with a SICK LMS511 2D LiDAR (48 m), a Techpod-like
fixed-wing with a camera (12 m/s, 100 m), and, from the radar terrain paper,
a multicopter carrying a TI mmWave radar flying low.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from delegation.keep_out import platform_keep_out
from tst.constraints import SensorType
from tst.model import ELEMENTARY_KINDS

Platform = Literal["rotary-wing", "fixed-wing", "multicopter"]

#: What each platform can execute unless its profile says otherwise.
DEFAULT_CAPABILITIES: dict[str, list[str]] = {
    "rotary-wing": ["take-off", "land", "fly-to", "fly-waypoints", "hover", "scan-map-single"],
    "multicopter": ["take-off", "land", "fly-to", "fly-waypoints", "hover", "scan-map-single"],
    "fixed-wing": ["take-off", "land", "fly-to", "fly-waypoints", "scan-map-single"],
}


#: Remission the planner assumes for the ground it scans: grass and soil at a LiDAR's 905 nm are 0.2–0.4
#: (the simulated world's ground is 0.30).
GROUND_REMISSION = 0.30


class Sensor(BaseModel):
    """A mapping sensor. fov_deg is the cross-track field of view that sets the swath.

    `range_m` is the farthest a return can come from. A LiDAR reaches it only on
    bright surfaces: its data sheet also gives the range on a dark target,
    `reference_range_m` at `reference_remission` (the SICK LMS511's 40 m at
    10 %), and that sets how far it sees the ground (`ground_range_m`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    type: SensorType
    fov_deg: Annotated[float, Field(gt=0, le=360)]
    range_m: Annotated[float, Field(gt=0)]
    rate_hz: Annotated[float, Field(gt=0)]
    name: str | None = None
    reference_range_m: Annotated[float, Field(gt=0)] | None = None
    reference_remission: Annotated[float, Field(gt=0, le=1)] = 0.10

    @model_validator(mode="after")
    def _reference_within_range(self) -> Sensor:
        if self.reference_range_m is not None and self.reference_range_m > self.range_m:
            raise ValueError(f"reference_range_m {self.reference_range_m} is beyond range_m {self.range_m}")
        return self

    def ground_range_m(self, altitude_m: float, ground_remission: float = GROUND_REMISSION) -> float:
        """The slant range within which the sensor sees flat ground of `ground_remission` from `altitude_m`.

        A return is detected while ρ · cos i / r² ≥ ρ_ref / r_ref² (the data sheet's figure, as
        agents.sim.lidar models it); on flat ground seen from height h, cos i = h / r, so
        r³ ≤ ρ · h · r_ref² / ρ_ref. Capped at range_m; range_m itself without a reference figure.
        """
        if self.reference_range_m is None:
            return self.range_m
        reach = (ground_remission * altitude_m * self.reference_range_m**2 / self.reference_remission) ** (1 / 3)
        return min(self.range_m, reach) if math.isfinite(reach) else self.range_m


class LonLat(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    lon: Annotated[float, Field(ge=-180, le=180)]
    lat: Annotated[float, Field(ge=-90, le=90)]


class AgentProfile(BaseModel):
    """One agent's capabilities, limits and start; bids and can-do checks read only this."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", min_length=1, max_length=64)]
    platform: Platform
    sensors: list[Sensor] = []
    cruise_speed_mps: Annotated[float, Field(gt=0)]
    endurance_s: Annotated[float, Field(gt=0)]
    min_altitude_m: Annotated[float, Field(ge=0)] = 0.0
    max_altitude_m: Annotated[float, Field(gt=0)] = 120.0
    survey_altitude_m: Annotated[float, Field(gt=0)] | None = None  # preferred scan altitude
    min_turn_radius_m: Annotated[float, Field(ge=0)] = 0.0
    start: LonLat
    capabilities: list[str] | None = None  # elementary kinds; None = the platform's defaults
    climb_rate_mps: Annotated[float, Field(gt=0)] = 2.0
    turn_time_s: Annotated[float, Field(ge=0)] = 4.0  # stop-and-turn overhead per lane, hovering platforms
    reserve_fraction: Annotated[float, Field(ge=0, lt=1)] = 0.2  # endurance kept back for contingencies
    keep_out_m: Annotated[float, Field(ge=0)] | None = None  # from no-fly zones; None: 30 m or the turn radius
    # "rtk": RTK-grade positioning (bias ≤ 0.05 m), an absolute anchor that registration aligns the others to
    positioning: Literal["gnss", "rtk"] = "gnss"

    @model_validator(mode="after")
    def _consistent(self) -> AgentProfile:
        if self.min_altitude_m > self.max_altitude_m:
            raise ValueError(f"min_altitude_m {self.min_altitude_m} is above max_altitude_m {self.max_altitude_m}")
        if (
            self.survey_altitude_m is not None
            and not self.min_altitude_m <= self.survey_altitude_m <= self.max_altitude_m
        ):
            raise ValueError(
                f"survey_altitude_m {self.survey_altitude_m} is outside [{self.min_altitude_m}, {self.max_altitude_m}]"
            )
        if self.platform == "fixed-wing" and self.min_turn_radius_m <= 0:
            raise ValueError("a fixed-wing needs min_turn_radius_m > 0")
        for kind in self.capabilities or []:
            if kind not in ELEMENTARY_KINDS:
                raise ValueError(
                    f"capability {kind!r} is not an elementary kind ({', '.join(sorted(ELEMENTARY_KINDS))})"
                )
        if self.platform == "fixed-wing" and "hover" in (self.capabilities or []):
            raise ValueError("a fixed-wing cannot hover")
        return self

    @property
    def can_hover(self) -> bool:
        return self.platform != "fixed-wing"

    @property
    def keep_out(self) -> float:
        """The margin this platform keeps from no-fly zones (`delegation.keep_out`)."""
        return platform_keep_out(self.keep_out_m, self.min_turn_radius_m)

    @property
    def kinds(self) -> frozenset[str]:
        return frozenset(self.capabilities if self.capabilities is not None else DEFAULT_CAPABILITIES[self.platform])

    def sensors_of(self, allowed: set[str] | None) -> list[Sensor]:
        return [s for s in self.sensors if allowed is None or s.type in allowed]


class Fleet(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    agents: Annotated[list[AgentProfile], Field(min_length=1)]

    @model_validator(mode="after")
    def _unique_ids(self) -> Fleet:
        ids = [a.id for a in self.agents]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"agent ids must be unique; repeated: {', '.join(dupes)}")
        return self

    def get(self, agent_id: str) -> AgentProfile:
        for agent in self.agents:
            if agent.id == agent_id:
                return agent
        raise KeyError(agent_id)
