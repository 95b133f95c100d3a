"""A 2-D line-scan LiDAR, SICK LMS511-like, swept over the world by the vehicle's motion.

The LMS511 (SICK's operating instructions) turns a mirror at the scan
frequency (25, 35, 50, 75 or 100 Hz, `SCAN_RATES_HZ`; the config accepts any
rate in that range) and measures over a 190° arc of each turn, at steps of
a sixth of a degree to 1° (0.5° at 50 Hz here), to 80 m, with a shorter
range on dark targets (`reference_range_m` at `reference_reflectivity`: 40 m
at 10 % remission by default, about the PRO variants' figure). Its data
sheet gives a systematic error of a few centimetres and a statistical one
below a centimetre, in the lab; from the air (the collaborative
reconstruction paper, section 4.1) issue 6 asks σ of 2–3 cm along the ray:
2.5 cm by default.

Timing. Beam k of the sweep that starts at t_s leaves at
t_s + (θ_k − θ_first) / (360° · f): the mirror turns a full circle per
period and the 190° arc is measured in its first 190/360 of it. Each return
carries that time, and its ray leaves from the sensor pose interpolated at
that time (mapping.pose.Trajectory.at, vectorised), so a flying scanner
draws a slanted line per sweep and dense strips over a flight; scan lines lie
speed / f apart along the track.

Sensor frame. Beams lie in the sensor's x-y plane, at angle θ from +x towards
+y (θ in [−95°, +95°], 0 the middle of the arc); z is the normal of the scan
plane. The default mount (pitch +90°) points +x down (body −z), keeps +y
left, and puts the scan plane's normal along the flight direction (body +x):
the plane is perpendicular to the track, as on the paper's RMAX.

Returns. The first surface within range, kept when its signal clears the
detection limit: reflectivity · |cos incidence| / r² ≥ ρ_ref / r_ref² with
10 % at 40 m (so a dark roof at 48 m is lost, as the
paper's figure 11 shows for the barn), not grazing, and past a random
dropout. Range noise is Gaussian along the ray; a return from a tree crown
can lie a little inside it (exponential depth, `crown_depth_m`, the paper's
note that crowns are penetrated). Intensity is the remission ρ·|cos i| with
a little noise. Each return carries its expected 1σ vertical error, σ_r · |cos|
of the ray to the vertical (extra "sigma").
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from agents.sim.world import (
    TREE,
    Mount,
    SensorReturns,
    World,
    sensor_rays,
    world_to_body,
)
from mapping.pose import Trajectory

SCAN_RATES_HZ = (25.0, 35.0, 50.0, 75.0, 100.0)  # what the LMS511 offers


class LidarError(ValueError):
    """A LiDAR configuration or capture request that cannot be met."""


def _down_mount() -> Mount:
    return Mount(rpy_deg=(0.0, 90.0, 0.0))


class LidarConfig(BaseModel):
    """The scanner's parameters and mount; defaults are an LMS511 at 50 Hz, 0.5°, σ 2.5 cm, looking down."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mount: Mount = Field(default_factory=_down_mount, description="body-from-sensor extrinsic")
    scan_rate_hz: float = Field(50.0, ge=25.0, le=100.0, description="mirror turns (sweeps) per second, 25–100 Hz")
    fov_deg: float = Field(190.0, gt=0, le=190.0, description="measured arc, degrees")
    angular_resolution_deg: float = Field(0.5, gt=0, le=5.0, description="step between beams, degrees")
    max_range_m: float = Field(80.0, gt=0, description="maximum range, m")
    min_range_m: float = Field(0.7, ge=0, description="closer returns are dropped (the window's near zone)")
    range_sigma_m: float = Field(0.025, ge=0, le=0.2, description="1σ range noise along the ray, m")
    reference_reflectivity: float = Field(0.10, gt=0, le=1, description="remission of the data sheet's range figure")
    reference_range_m: float = Field(40.0, gt=0, description="range reached at reference_reflectivity, m")
    min_incidence_cos: float = Field(0.1, ge=0, lt=1, description="grazing returns (|cos i| below this) are lost")
    dropout: float = Field(0.01, ge=0, lt=1, description="fraction of returns lost at random")
    crown_depth_m: float = Field(0.5, ge=0, description="mean depth of a return inside a tree crown, m (0: none)")
    intensity_sigma: float = Field(0.02, ge=0, description="noise on the reported remission")

    @model_validator(mode="after")
    def _range_order(self) -> LidarConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m {self.min_range_m} must be below max_range_m {self.max_range_m}")
        return self

    @property
    def beam_angles_rad(self) -> np.ndarray:
        """θ of each beam in one sweep, first to last, symmetric about the arc's middle."""
        half = self.fov_deg / 2
        n = int(np.floor(self.fov_deg / self.angular_resolution_deg + 1e-9)) + 1
        return np.radians(-half + self.angular_resolution_deg * np.arange(n))

    @property
    def line_spacing_per_mps(self) -> float:
        """Along-track spacing of scan lines per m/s of ground speed: 1 / scan rate (s)."""
        return 1.0 / self.scan_rate_hz


class LineScanLidar:
    """`capture(world, trajectory, t0, t1, rng)`: the returns of every sweep that starts in [t0, t1)."""

    sensor = "lidar"

    def __init__(self, config: LidarConfig | None = None):
        self.config = config or LidarConfig()

    def beam_times(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(times N, beam angle θ N, sweep index N) of every beam of the sweeps starting in [t0, t1), time order."""
        c = self.config
        if not t1 > t0:
            raise LidarError(f"capture needs t1 > t0, got t0 {t0}, t1 {t1}")
        period = 1.0 / c.scan_rate_hz
        starts = t0 + period * np.arange(int(np.ceil((t1 - t0) / period - 1e-9)))
        theta = c.beam_angles_rad
        offset = (theta - theta[0]) / (2 * np.pi) * period  # the mirror's turn from the arc's first beam
        times = (starts[:, None] + offset[None, :]).ravel()
        sweep = np.repeat(np.arange(len(starts)), len(theta))
        return times, np.tile(theta, len(starts)), sweep

    def capture(
        self, world: World, trajectory: Trajectory, t0: float, t1: float, rng: np.random.Generator | int | None = None
    ) -> SensorReturns:
        c = self.config
        rng = np.random.default_rng(rng)  # a Generator is returned as it is
        times, theta, sweep = self.beam_times(t0, t1)
        inside = (times >= trajectory.start) & (times <= trajectory.end)
        if not inside.any():
            raise LidarError(f"no beam of [{t0}, {t1}) falls on the trajectory [{trajectory.start}, {trajectory.end}]")
        times, theta, sweep = times[inside], theta[inside], sweep[inside]
        d_sensor = np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
        origins, directions, r_wb, t_wb = sensor_rays(trajectory, times, c.mount, d_sensor)
        hits = world.raycast(origins, directions, c.max_range_m)

        r = hits.distance
        with np.errstate(invalid="ignore", divide="ignore"):
            signal = hits.reflectivity * hits.incidence_cos / r**2
        keep = hits.hit & (r >= c.min_range_m)
        keep &= np.nan_to_num(signal) >= c.reference_reflectivity / c.reference_range_m**2
        keep &= np.nan_to_num(hits.incidence_cos) >= c.min_incidence_cos
        keep &= rng.random(len(r)) >= c.dropout
        idx = np.flatnonzero(keep)

        measured = r[idx] + rng.normal(0.0, c.range_sigma_m, len(idx))
        crown = hits.kind[idx] == TREE
        if c.crown_depth_m > 0:
            measured[crown] += rng.exponential(c.crown_depth_m, int(crown.sum()))
        points_world = origins[idx] + measured[:, None] * directions[idx]
        points_body = world_to_body(points_world, r_wb[idx], t_wb[idx])
        remission = hits.reflectivity[idx] * hits.incidence_cos[idx]
        intensity = np.clip(remission + rng.normal(0.0, c.intensity_sigma, len(idx)), 0.0, 1.0)
        # Range noise along the ray, seen vertically: σ_r · |d_z| (the crown depth is not foreseen).
        sigma = c.range_sigma_m * np.abs(directions[idx, 2])
        return SensorReturns(
            points_body,
            times[idx],
            intensity,
            self.sensor,
            {"sweep": sweep[idx], "beam_angle_rad": theta[idx], "sigma": sigma},
        )
