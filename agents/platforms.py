"""Platform models: kinematics, battery and endurance of the agents' airframes.

Three airframes, after the vehicles of the collaborative reconstruction work:

- **rotary** (`PlatformModel.rmax()`): a Yamaha RMAX-like helicopter; hovers,
  cruises at 5–10 m/s.
- **fixed_wing** (`PlatformModel.techpod()`): a Techpod-like glider-style
  aircraft; 12 m/s cruise, a stall speed it never flies below once launched,
  a minimum turn radius, and no hover: without a target it loiters (circles).
- **multicopter** (`PlatformModel.quad()`): a small quadrotor carrying the radar.

The model is kinematic, not aerodynamic (the SITL needs believable motion, not
a flight-dynamics model): speed, heading and climb follow their commands as
first-order lags bounded by acceleration, turn-rate and climb-rate limits.
Attitude follows from the motion: a fixed-wing banks by the coordinated-turn
relation tan φ = v·ω/g and pitches with its flight-path angle; a rotorcraft
tilts its thrust axis along the specific force a − g.

Frames and units: local NED (metres, about home: the ground is down = 0),
body FRD, quaternions NED-from-FRD scalar-first (`mapping.pose`
conventions), SI units, time in simulated seconds.

Energy: a battery (for the RMAX, its fuel as an equivalent energy store) of
`battery_wh`, drained by `power_w(speed, climb)`: an empirical bathtub curve
fitted to hover and cruise power for rotors, P ∝ v³ + 1/v (parasitic + induced)
for the fixed-wing, plus the climb's potential-energy rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mapping.pose import matrix_to_quat

GRAVITY = 9.80665  # m/s²

_MODEL = ConfigDict(extra="forbid", frozen=True)


class PlatformError(ValueError):
    """A platform model or state that cannot be flown: inconsistent limits, a bad target or time step."""


class PlatformModel(BaseModel):
    """An airframe's kinematic limits, battery and power curve. Use `rmax()`, `techpod()` or `quad()` for the presets."""

    model_config = _MODEL

    name: str = Field("rmax", description="Preset name (rmax, techpod, quad) or any label.")
    kind: Literal["rotary", "fixed_wing", "multicopter"] = Field("rotary", description="Airframe class.")
    cruise_speed_mps: float = Field(
        8.0, gt=0, description="Horizontal speed flown between waypoints unless told otherwise."
    )
    max_speed_mps: float = Field(10.0, gt=0, description="Upper bound on any commanded horizontal speed.")
    min_speed_mps: float = Field(0.0, ge=0, description="Minimum airspeed in flight (stall margin); 0 for rotorcraft.")
    max_accel_mps2: float = Field(
        2.5, gt=0, description="Bound on horizontal acceleration (speed changes and braking)."
    )
    climb_rate_mps: float = Field(3.0, gt=0, description="Maximum climb rate.")
    sink_rate_mps: float = Field(2.0, gt=0, description="Maximum descent rate.")
    max_yaw_rate_rad_s: float = Field(math.radians(45.0), gt=0, description="Rotorcraft yaw-rate limit.")
    min_turn_radius_m: float = Field(
        0.0, ge=0, description="Fixed-wing minimum turn radius (at any speed); 0 for rotorcraft."
    )
    max_tilt_rad: float = Field(math.radians(25.0), gt=0, lt=math.pi / 2, description="Rotorcraft thrust-tilt limit.")
    loiter_radius_m: float = Field(
        0.0, ge=0, description="Fixed-wing loiter radius (>= min_turn_radius_m); 0 for rotorcraft."
    )
    speed_tau_s: float = Field(1.0, gt=0, description="Time constant of the first-order speed response.")
    vertical_tau_s: float = Field(1.0, gt=0, description="Time constant of the first-order climb-rate response.")
    turn_tau_s: float = Field(0.5, gt=0, description="Time constant of the turn-rate (roll) response, fixed-wing.")
    mass_kg: float = Field(94.0, gt=0, description="Take-off mass; sets the climb power m·g·ḣ.")
    battery_wh: float = Field(
        4000.0, gt=0, description="Usable energy at full charge (fuel as its energy equivalent for the RMAX)."
    )
    battery_cells: int = Field(12, ge=1, description="Series cells, for the reported voltage (3.5–4.2 V per cell).")
    hover_power_w: float = Field(4000.0, ge=0, description="Rotorcraft power at hover; 0 for the fixed-wing.")
    cruise_power_w: float = Field(4200.0, gt=0, description="Power in level flight at cruise speed.")
    idle_power_w: float = Field(20.0, ge=0, description="Avionics power when armed on the ground.")
    reserve_fraction: float = Field(
        0.2, ge=0, lt=1, description="Battery fraction kept in reserve: endurance stops there."
    )

    @model_validator(mode="after")
    def _consistent(self) -> PlatformModel:
        if self.max_speed_mps < self.cruise_speed_mps:
            raise ValueError(f"max_speed_mps {self.max_speed_mps} is below cruise_speed_mps {self.cruise_speed_mps}")
        if self.kind == "fixed_wing":
            if not 0 < self.min_speed_mps < self.cruise_speed_mps:
                raise ValueError("a fixed_wing needs 0 < min_speed_mps < cruise_speed_mps (its stall margin)")
            if self.min_turn_radius_m <= 0:
                raise ValueError("a fixed_wing needs min_turn_radius_m > 0")
            if self.loiter_radius_m < self.min_turn_radius_m:
                raise ValueError(
                    f"loiter_radius_m {self.loiter_radius_m} is tighter than min_turn_radius_m {self.min_turn_radius_m}"
                )
        elif self.min_speed_mps != 0 or self.min_turn_radius_m != 0:
            raise ValueError(f"a {self.kind} hovers: min_speed_mps and min_turn_radius_m must be 0")
        return self

    # --- presets -------------------------------------------------------------------------------

    @classmethod
    def rmax(cls) -> PlatformModel:
        """Yamaha RMAX-like: 94 kg helicopter, 5–10 m/s survey speed, about an hour aloft."""
        return cls(
            name="rmax", kind="rotary", cruise_speed_mps=8.0, max_speed_mps=10.0, max_accel_mps2=2.0,
            climb_rate_mps=3.0, sink_rate_mps=2.0, max_yaw_rate_rad_s=math.radians(40.0),
            max_tilt_rad=math.radians(20.0), speed_tau_s=0.8, vertical_tau_s=1.0, mass_kg=94.0,
            battery_wh=5000.0, battery_cells=12, hover_power_w=5000.0, cruise_power_w=4600.0, idle_power_w=50.0,
        )  # fmt: skip

    @classmethod
    def techpod(cls) -> PlatformModel:
        """Techpod-like: 2.6 kg fixed-wing, 12 m/s cruise, stalls below 9 m/s, 25 m minimum turn radius, ~2.5 h."""
        return cls(
            name="techpod", kind="fixed_wing", cruise_speed_mps=12.0, max_speed_mps=18.0, min_speed_mps=9.0,
            max_accel_mps2=1.5, climb_rate_mps=2.5, sink_rate_mps=2.0, min_turn_radius_m=25.0, loiter_radius_m=40.0,
            speed_tau_s=2.0, vertical_tau_s=1.5, turn_tau_s=0.7, mass_kg=2.6, battery_wh=266.0, battery_cells=4,
            hover_power_w=0.0, cruise_power_w=70.0, idle_power_w=3.0,
        )  # fmt: skip

    @classmethod
    def quad(cls) -> PlatformModel:
        """A 2 kg radar quadrotor: 5 m/s survey speed, 12 m/s top speed, about 20 minutes."""
        return cls(
            name="quad", kind="multicopter", cruise_speed_mps=5.0, max_speed_mps=12.0, max_accel_mps2=3.0,
            climb_rate_mps=3.0, sink_rate_mps=1.5, max_yaw_rate_rad_s=math.radians(90.0),
            max_tilt_rad=math.radians(30.0), speed_tau_s=0.7, vertical_tau_s=0.5, mass_kg=2.0,
            battery_wh=100.0, battery_cells=4, hover_power_w=240.0, cruise_power_w=230.0, idle_power_w=5.0,
        )  # fmt: skip

    @classmethod
    def preset(cls, name: str) -> PlatformModel:
        presets = {"rmax": cls.rmax, "techpod": cls.techpod, "quad": cls.quad}
        if name not in presets:
            raise PlatformError(f"unknown platform {name!r}; use one of {', '.join(presets)}")
        return presets[name]()

    # --- derived ---------------------------------------------------------------------------------

    @property
    def can_hover(self) -> bool:
        return self.kind != "fixed_wing"

    def power_w(self, speed_mps: float, climb_rate_mps: float = 0.0) -> float:
        """Electrical (or fuel) power in flight at horizontal speed `speed_mps` and climb rate `climb_rate_mps`.

        Rotors: P = P_h·(1 − 0.3x + 0.3x³) + (P_c − P_h)·x² with x = v/v_cruise, so that P(0) = hover_power_w
        and P(v_cruise) = cruise_power_w; the dip between is translational lift. Fixed-wing: P = P_c·(x³ + 1/x)/2 (parasitic + induced),
        evaluated at no less than the stall speed. Climbing adds m·g·ḣ (descending recovers nothing).
        """
        v = max(float(speed_mps), 0.0)
        x = v / self.cruise_speed_mps
        if self.can_hover:
            shape = 1.0 - 0.3 * x + 0.3 * x**3  # 1 at hover and at cruise, a dip between
            level = self.hover_power_w * shape + (self.cruise_power_w - self.hover_power_w) * x**2
        else:
            x = max(x, self.min_speed_mps / self.cruise_speed_mps)
            level = self.cruise_power_w * 0.5 * (x**3 + 1.0 / x)
        return float(level + self.mass_kg * GRAVITY * max(float(climb_rate_mps), 0.0))

    def endurance_s(self, speed_mps: float | None = None, battery_fraction: float = 1.0) -> float:
        """Seconds of level flight at `speed_mps` (default: cruise) from `battery_fraction` down to the reserve."""
        usable = max(float(battery_fraction) - self.reserve_fraction, 0.0) * self.battery_wh * 3600.0
        return usable / self.power_w(self.cruise_speed_mps if speed_mps is None else speed_mps)

    def range_m(self, speed_mps: float | None = None, battery_fraction: float = 1.0) -> float:
        v = self.cruise_speed_mps if speed_mps is None else float(speed_mps)
        return v * self.endurance_s(v, battery_fraction)

    def battery_voltage_v(self, battery_fraction: float) -> float:
        """Pack voltage from charge: 3.5 V (empty) to 4.2 V (full) per cell, linear."""
        return self.battery_cells * (3.5 + 0.7 * float(np.clip(battery_fraction, 0.0, 1.0)))


# ------------------------------------------------------------------------------------------------
# State and one step of the kinematics


def quat_from_euler_ned(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """NED-from-FRD quaternion (w, x, y, z) of aerospace ZYX Euler angles (yaw ψ from north, clockwise)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def euler_from_quat_ned(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians of a NED-from-FRD quaternion (w, x, y, z); yaw in (−π, π]."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _lag(value: float, command: float, dt: float, tau: float, max_rate: float) -> float:
    """First-order response toward `command` with time constant `tau`, its rate bounded by `max_rate`."""
    change = (command - value) * (1.0 - math.exp(-dt / tau))
    return value + max(-max_rate * dt, min(max_rate * dt, change))


@dataclass(frozen=True)
class VehicleState:
    """The true kinematic state. Position and velocity in local NED about home (m, m/s); attitude NED-from-FRD.

    `heading_rad` is the course (fixed-wing) or yaw (rotorcraft) from north, clockwise; `speed_mps` the horizontal
    speed the model holds (airspeed = ground speed: no wind); `turn_rate_rad_s` the fixed-wing's heading rate;
    `loiter_center_ned` the circle a fixed-wing orbits when it has no target (set on the first such step).
    """

    time_s: float = 0.0
    position_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    attitude_ned_frd: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    battery_fraction: float = 1.0
    armed: bool = False
    mode: str = "hold"
    landed: bool = True
    heading_rad: float = 0.0
    speed_mps: float = 0.0
    turn_rate_rad_s: float = 0.0
    loiter_center_ned: np.ndarray | None = None
    speed_setpoint_mps: float | None = None

    @property
    def altitude_m(self) -> float:
        """Height above home (m, up)."""
        return -float(self.position_ned_m[2])


def step(
    model: PlatformModel,
    state: VehicleState,
    target_ned: np.ndarray | None,
    dt: float,
    *,
    speed_mps: float | None = None,
) -> VehicleState:
    """Advance the true state by `dt` seconds toward `target_ned` (local NED, m), or hold/loiter when it is None.

    Rotorcraft fly straight at the target at `speed_mps` (default: the state's speed setpoint, else cruise),
    braking within max_accel to stop on it, and hover when it is None. A fixed-wing keeps its airspeed in
    [min_speed, max_speed], turns toward the target at no more than v / min_turn_radius, and when the target is
    None orbits `loiter_center_ned` at loiter_radius (Beard & McLain, *Small Unmanned Aircraft*, §10.2, orbit
    following). Disarmed vehicles on the ground do not move; the ground (down = 0) is never crossed.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise PlatformError(f"time step must be positive and finite, got {dt!r}")
    if target_ned is not None:
        target_ned = np.asarray(target_ned, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(target_ned)):
            raise PlatformError(f"target {target_ned.tolist()} is not finite")
    if speed_mps is None:
        speed_mps = state.speed_setpoint_mps if state.speed_setpoint_mps is not None else model.cruise_speed_mps
    speed_mps = float(np.clip(speed_mps, model.min_speed_mps, model.max_speed_mps))

    if state.landed and (not state.armed or target_ned is None or -target_ned[2] <= 0.05):
        new = replace(state, velocity_ned_mps=np.zeros(3), speed_mps=0.0, turn_rate_rad_s=0.0, loiter_center_ned=None)
        new = _level_attitude(new)
    elif not state.armed:
        new = _fall(model, state, dt)  # disarmed in the air: no thrust, a kinematic descent to the ground
    elif model.can_hover:
        new = _step_rotor(model, state, target_ned, dt, speed_mps)
    else:
        new = _step_fixed_wing(model, state, target_ned, dt, speed_mps)
    return _drain(model, state, new, dt)


def _level_attitude(state: VehicleState) -> VehicleState:
    return replace(state, attitude_ned_frd=quat_from_euler_ned(0.0, 0.0, state.heading_rad))


def _fall(model: PlatformModel, state: VehicleState, dt: float) -> VehicleState:
    p = state.position_ned_m + np.array([0.0, 0.0, model.sink_rate_mps * dt])
    landed = p[2] >= 0.0
    p[2] = min(p[2], 0.0)
    v = np.zeros(3) if landed else np.array([0.0, 0.0, model.sink_rate_mps])
    return _level_attitude(
        replace(state, time_s=state.time_s + dt, position_ned_m=p, velocity_ned_mps=v, landed=landed, speed_mps=0.0)
    )


def _vertical(model: PlatformModel, state: VehicleState, down_target: float, dt: float) -> float:
    """Commanded-and-lagged down velocity toward `down_target` (proportional, saturated at climb/sink rates)."""
    dz = down_target - float(state.position_ned_m[2])
    command = float(np.clip(dz / max(2.0 * model.vertical_tau_s, dt), -model.climb_rate_mps, model.sink_rate_mps))
    accel_limit = 0.5 * GRAVITY
    return _lag(float(state.velocity_ned_mps[2]), command, dt, model.vertical_tau_s, accel_limit)


def _land_clamp(p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    if p[2] >= 0.0:
        p = p.copy()
        p[2] = 0.0
        return p, np.zeros(3), True
    return p, v, False


_BRAKING = 0.6  # fraction of max_accel planned for braking, so that the lagged speed still stops on the target


def _step_rotor(
    model: PlatformModel, state: VehicleState, target: np.ndarray | None, dt: float, speed: float
) -> VehicleState:
    p, v = state.position_ned_m, state.velocity_ned_mps
    v_h = v[:2]
    if target is None:
        target = p.copy()
    offset = target[:2] - p[:2]
    dist = float(np.hypot(*offset))
    # Speed command: cruise, but slow enough to stop on the target within the acceleration bound
    # (v² = 2·a·d, with a margin for the lag), and proportional in the last metres.
    v_cmd_mag = min(speed, math.sqrt(2.0 * _BRAKING * model.max_accel_mps2 * dist), dist / max(model.speed_tau_s, dt))
    v_cmd = offset / dist * v_cmd_mag if dist > 1e-9 else np.zeros(2)
    dv = (v_cmd - v_h) * (1.0 - math.exp(-dt / model.speed_tau_s))
    dv_norm = float(np.hypot(*dv))
    if dv_norm > model.max_accel_mps2 * dt:
        dv *= model.max_accel_mps2 * dt / dv_norm
    v_h_new = v_h + dv
    vd = _vertical(model, state, float(target[2]), dt)
    v_new = np.array([v_h_new[0], v_h_new[1], vd])
    p_new = p + 0.5 * (v + v_new) * dt
    p_new, v_new, touched = _land_clamp(p_new, v_new)
    landed = touched and vd >= 0.0
    # Yaw toward the direction of travel (PX4's default yaw mode), rate-limited; hold it when slow.
    heading = state.heading_rad
    ground_speed = float(np.hypot(*v_new[:2]))
    if ground_speed > 1.0:
        error = _wrap(math.atan2(v_new[1], v_new[0]) - heading)
        heading = _wrap(heading + max(-model.max_yaw_rate_rad_s * dt, min(model.max_yaw_rate_rad_s * dt, error)))
    accel = (v_new - v) / dt
    q = _rotor_attitude(model, accel, heading) if not landed else quat_from_euler_ned(0.0, 0.0, heading)
    return replace(
        state, time_s=state.time_s + dt, position_ned_m=p_new, velocity_ned_mps=v_new, attitude_ned_frd=q,
        landed=landed, heading_rad=heading, speed_mps=ground_speed, turn_rate_rad_s=0.0, loiter_center_ned=None,
    )  # fmt: skip


def _rotor_attitude(model: PlatformModel, accel_ned: np.ndarray, yaw: float) -> np.ndarray:
    """Thrust along −z_body = (a − g)/|a − g|, tilt bounded by max_tilt; then the yaw about it."""
    z_body = np.array([0.0, 0.0, GRAVITY]) - accel_ned  # body z (down) opposes the specific force
    horizontal = float(np.hypot(z_body[0], z_body[1]))
    max_h = math.tan(model.max_tilt_rad) * max(z_body[2], 1e-6)
    if horizontal > max_h:
        z_body[:2] *= max_h / horizontal
    z_body /= np.linalg.norm(z_body)
    x_course = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_body = np.cross(z_body, x_course)
    y_body /= np.linalg.norm(y_body)
    x_body = np.cross(y_body, z_body)
    return matrix_to_quat(np.column_stack([x_body, y_body, z_body]))


def _step_fixed_wing(
    model: PlatformModel, state: VehicleState, target: np.ndarray | None, dt: float, speed: float
) -> VehicleState:
    p = state.position_ned_m
    heading = state.heading_rad
    loiter_center = state.loiter_center_ned
    if state.landed:  # hand or catapult launch: leaves the ground at the stall margin, on its heading
        v_air = max(state.speed_mps, model.min_speed_mps)
    else:
        v_air = state.speed_mps
    v_air = float(
        np.clip(
            _lag(v_air, speed, dt, model.speed_tau_s, model.max_accel_mps2), model.min_speed_mps, model.max_speed_mps
        )
    )
    if target is None:
        if loiter_center is None:  # orbit clockwise about a centre abeam to the right: the current track is tangent
            right = np.array([-math.sin(heading), math.cos(heading), 0.0])
            loiter_center = p + model.loiter_radius_m * right
        desired = _orbit_heading(p, loiter_center, model.loiter_radius_m, heading)
        down_target = float(loiter_center[2])
        feedforward = v_air / model.loiter_radius_m  # the orbit's own turn rate (clockwise: positive)
    else:
        loiter_center = None
        offset = target[:2] - p[:2]
        desired = math.atan2(offset[1], offset[0]) if np.hypot(*offset) > 1e-6 else heading
        down_target = float(target[2])
        feedforward = 0.0
    max_rate = v_air / model.min_turn_radius_m  # never tighter than the minimum radius at the current speed
    rate_cmd = float(
        np.clip(feedforward + _wrap(desired - heading) / max(2.0 * model.turn_tau_s, dt), -max_rate, max_rate)
    )
    rate = _lag(state.turn_rate_rad_s, rate_cmd, dt, model.turn_tau_s, math.inf)
    rate = float(np.clip(rate, -max_rate, max_rate))
    heading_new = _wrap(heading + rate * dt)
    vd = _vertical(model, state, down_target, dt)
    mean_heading = heading + 0.5 * rate * dt
    v_new = np.array([v_air * math.cos(heading_new), v_air * math.sin(heading_new), vd])
    v_mid = np.array(
        [v_air * math.cos(mean_heading), v_air * math.sin(mean_heading), 0.5 * (vd + state.velocity_ned_mps[2])]
    )
    p_new = p + v_mid * dt
    landed = False
    if p_new[2] >= 0.0:
        if down_target >= 0.0:  # touchdown: the target is on the ground (landing)
            p_new[2], v_new, landed, v_air, rate = 0.0, np.zeros(3), True, 0.0, 0.0
        else:  # the ground is not crossed while flying
            p_new[2] = 0.0
            v_new[2] = min(v_new[2], 0.0)
    bank = math.atan2(v_air * rate, GRAVITY)
    path_angle = math.atan2(-v_new[2], max(v_air, 1e-6))
    q = quat_from_euler_ned(bank, path_angle, heading_new)
    return replace(
        state, time_s=state.time_s + dt, position_ned_m=p_new, velocity_ned_mps=v_new, attitude_ned_frd=q,
        landed=landed, heading_rad=heading_new, speed_mps=v_air, turn_rate_rad_s=rate, loiter_center_ned=loiter_center,
    )  # fmt: skip


def _orbit_heading(p: np.ndarray, center: np.ndarray, radius: float, heading: float, gain: float = 2.0) -> float:
    """Clockwise orbit guidance: χ_d = φ + π/2 + atan(k·(d − R)/R), φ the bearing from the centre (Beard & McLain §10.2)."""
    d_n, d_e = p[0] - center[0], p[1] - center[1]
    d = math.hypot(d_n, d_e)
    if d < 1e-6:
        return heading
    bearing = math.atan2(d_e, d_n)
    return _wrap(bearing + math.pi / 2 + math.atan(gain * (d - radius) / radius))


def _drain(model: PlatformModel, old: VehicleState, new: VehicleState, dt: float) -> VehicleState:
    if not old.armed:
        power = 0.0
    elif new.landed:
        power = model.idle_power_w
    else:
        climb = -0.5 * float(old.velocity_ned_mps[2] + new.velocity_ned_mps[2])
        power = model.power_w(
            new.speed_mps, climb
        )  # speed_mps: the rotorcraft's ground speed, the fixed-wing's airspeed
    fraction = max(0.0, old.battery_fraction - power * dt / (model.battery_wh * 3600.0))
    time_s = old.time_s + dt
    return replace(new, time_s=time_s, battery_fraction=fraction)
