"""Flight-time estimates an agent uses to bid and to check Can-do.

Bids must be cheap, because a sequential single-item auction over n parts
asks n agents each: `quick_sweep_length` estimates a boustrophedon from the
part's minimum rotated rectangle. The winner then plans the real path
(`delegation.coverage`) and checks it again before it accepts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from delegation.coverage import CoverageError, swath_width
from delegation.dubins import dubins_shortest
from delegation.messages import Check
from delegation.profiles import AgentProfile, Sensor


@dataclass(frozen=True)
class SurveyChoice:
    """How an agent would scan: which sensor, at what altitude, with what swath."""

    sensor: Sensor
    altitude_m: float
    swath_m: float
    spacing_m: float


def choose_survey(
    agent: AgentProfile, allowed_sensors: set[str] | None, altitude: tuple[float, float], overlap: float
) -> SurveyChoice | tuple[Check, str]:
    """The agent's best way to scan within the altitude interval, or the failed check and why."""
    sensors = agent.sensors_of(allowed_sensors)
    if not sensors:
        wanted = " or ".join(sorted(allowed_sensors)) if allowed_sensors else "mapping"
        return "capability", f"{agent.id} carries no {wanted} sensor"
    lo = max(altitude[0], agent.min_altitude_m)
    hi = min(altitude[1], agent.max_altitude_m)
    if lo > hi:
        return "constraints", (
            f"{agent.id} flies {agent.min_altitude_m:g}–{agent.max_altitude_m:g} m, "
            f"outside the required altitude {altitude[0]:g}–{_m(altitude[1])} m"
        )
    preferred = agent.survey_altitude_m if agent.survey_altitude_m is not None else lo
    alt = float(np.clip(preferred, lo, hi))
    best: SurveyChoice | None = None
    why = ""
    for sensor in sensors:
        try:
            swath = swath_width(sensor.type, sensor.fov_deg, sensor.ground_range_m(alt), alt)
        except CoverageError as exc:
            why = f"{agent.id}'s {sensor.type} at {alt:g} m: {exc}"
            continue
        choice = SurveyChoice(sensor, alt, swath, swath * (1.0 - overlap))
        if best is None or choice.swath_m > best.swath_m:
            best = choice
    return best if best is not None else ("capability", why)


def quick_sweep_length(part: shapely.Geometry, spacing: float, turn_radius: float) -> tuple[float, int]:
    """Path length and lane count of a boustrophedon over the part's minimum rotated rectangle."""
    rect = shapely.minimum_rotated_rectangle(part)
    xy = np.asarray(rect.exterior.coords)[:4]
    sides = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)[:2]
    width, length = float(sides.min()), float(sides.max())
    lanes = max(1, math.ceil(width / spacing))
    # Lanes cover the area, not the rectangle: scale the straight part by the fill ratio.
    fill = part.area / max(width * length, 1e-9)
    straight = lanes * length * fill
    return straight + (lanes - 1) * turn_length(spacing, turn_radius), lanes


def turn_length(spacing: float, turn_radius: float) -> float:
    """Length of one lane-to-lane reversal: straight for hovering platforms, Dubins for fixed-wings."""
    if turn_radius <= 0:
        return spacing
    return dubins_shortest((0.0, 0.0, 0.0), (0.0, spacing, math.pi), turn_radius).length


def _m(value: float) -> str:
    return "∞" if math.isinf(value) else f"{value:g}"
