"""Constraints a TST node carries: the Context of Delegate(A1, A2, Task, Context).

A node's constraints hold for the node and everything below it (the
collaborative reconstruction paper, §3.1: "temporal constraints or
restrictions on flight altitudes"). Temporal constraints become edges of a
simple temporal network over the nodes' start and end times (TS, TE).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, model_validator

SensorType = Literal["lidar", "camera", "radar"]


class _Constraint(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _ordered_bounds(lo, hi, lo_name: str, hi_name: str, strict: bool = False) -> None:
    """At least one bound given, and the lower one not above the upper one."""
    if lo is None and hi is None:
        raise ValueError(f"give {lo_name}, {hi_name} or both")
    if lo is not None and hi is not None and (lo >= hi if strict else lo > hi):
        raise ValueError(f"{lo_name} {lo} is {'not before' if strict else 'above'} {hi_name} {hi}")


class AltitudeConstraint(_Constraint):
    """Flight altitude in metres above the take-off point, inclusive bounds."""

    type: Literal["altitude"] = "altitude"
    min_m: Annotated[float, Field(ge=0)] | None = None
    max_m: Annotated[float, Field(gt=0)] | None = None

    @model_validator(mode="after")
    def _ordered(self) -> AltitudeConstraint:
        _ordered_bounds(self.min_m, self.max_m, "min_m", "max_m")
        return self

    def describe(self) -> str:
        lo = "0" if self.min_m is None else f"{self.min_m:g}"
        hi = "∞" if self.max_m is None else f"{self.max_m:g}"
        return f"altitude {lo}–{hi} m"


class TimeWindowConstraint(_Constraint):
    """Absolute window: the node starts no earlier than not_before, ends no later than not_after."""

    type: Literal["time-window"] = "time-window"
    not_before: AwareDatetime | None = None
    not_after: AwareDatetime | None = None

    @model_validator(mode="after")
    def _ordered(self) -> TimeWindowConstraint:
        _ordered_bounds(self.not_before, self.not_after, "not_before", "not_after", strict=True)
        return self

    def describe(self) -> str:
        parts = []
        if self.not_before:
            parts.append(f"not before {_clock(self.not_before)}")
        if self.not_after:
            parts.append(f"by {_clock(self.not_after)}")
        return " and ".join(parts)


class DurationConstraint(_Constraint):
    """Bounds on TE − TS of the node, seconds."""

    type: Literal["duration"] = "duration"
    min_s: Annotated[float, Field(ge=0)] | None = None
    max_s: Annotated[float, Field(gt=0)] | None = None

    @model_validator(mode="after")
    def _ordered(self) -> DurationConstraint:
        _ordered_bounds(self.min_s, self.max_s, "min_s", "max_s")
        return self

    def describe(self) -> str:
        lo = "" if self.min_s is None else f"at least {self.min_s:g} s"
        hi = "" if self.max_s is None else f"at most {self.max_s:g} s"
        return "lasting " + " and ".join(p for p in (lo, hi) if p)


class SensorConstraint(_Constraint):
    """The node must be done with one of these sensor types."""

    type: Literal["sensor"] = "sensor"
    any_of: Annotated[list[SensorType], Field(min_length=1)]

    def describe(self) -> str:
        return "sensor " + " or ".join(self.any_of)


class TimeRef(BaseModel):
    """One end of a node: its start (TS) or end (TE). `node` is a node's id or name."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    node: str
    point: Literal["start", "end"] = "end"


class TemporalConstraint(_Constraint):
    """An explicit STN edge: min_s <= t(to) − t(from) <= max_s, between any two node ends."""

    type: Literal["temporal"] = "temporal"
    from_: TimeRef = Field(alias="from")
    to: TimeRef
    min_s: float | None = None
    max_s: float | None = None

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    @model_validator(mode="after")
    def _ordered(self) -> TemporalConstraint:
        _ordered_bounds(self.min_s, self.max_s, "min_s", "max_s")
        return self

    def describe(self) -> str:
        return (
            f"{self.to.point} of {self.to.node} after {self.from_.point} of {self.from_.node}"
            f" by [{self.min_s if self.min_s is not None else '-∞'}, "
            f"{self.max_s if self.max_s is not None else '∞'}] s"
        )


Constraint = Annotated[
    AltitudeConstraint | TimeWindowConstraint | DurationConstraint | SensorConstraint | TemporalConstraint,
    Field(discriminator="type"),
]


def _clock(t: datetime) -> str:
    return t.strftime("%Y-%m-%d %H:%M:%S %Z").strip()
