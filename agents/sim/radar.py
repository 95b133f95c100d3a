"""The FMCW radar sensor over the world: issue 5's raw-ADC simulator and chain, or the on-chip demo's point list.

What the radar sees. Per frame, the world is sampled by a fan of rays over the
antenna's field of view (a grid in direction cosines ux, uz of TI's sensor
frame, jittered each frame); each hit is a distributed scatterer of radar
cross-section σ = σ0 · r² · Ω (σ0 the backscatter coefficient per unit area,
with a cos-incidence law, and Ω the ray's solid angle), `metal_gain` × more
on cars and the lamppost. The world's point scatterers (corner reflectors,
lamp heads: `World.point_scatterers`) are added where the radar has a line
of sight. Amplitude follows the radar equation, a = √(σ / 1 m²) · (r_ref / r)²,
so `snr_db` is the per-ADC-sample SNR of a 1 m² target at `reference_range_m`.
A static scatterer's radial velocity is −v_radar · u (positive away). Ranges
beyond `max_range_fraction` of the config's IF-bandwidth limit are dropped
(the IF filter; the simulator would alias them).

Modes.
- "raw": `agents.radar.simulate.simulate_frame` synthesises the ADC frame of
  those scatterers (thermal noise at `snr_db`), and `agents.radar.chain.process_frame`
  turns it into points (range FFT, Doppler FFT, CFAR, angles): issue 5's chain.
- "onchip": detections as TI's out-of-box demo emits them, without the
  signal synthesis: scatterers are binned into range-Doppler cells (range
  index × `range_bin_m`, Doppler index × the velocity resolution, wrapping
  at ±v_max like the FFT); a cell is detected when its SNR after the FFT and
  channel integration gains clears the CFAR threshold; its direction is the
  power-weighted mean of its scatterers' directions, with noise from the
  array's resolution: azimuth 2/N_az in ux (N_az = 8 for IWR1443's 3-Tx array,
  so 2/8) times `angle_noise_fraction`, snapped to the demo's 64-point
  azimuth FFT grid, and `elevation_sigma_u` in uz (one λ/2 row offset:
  coarser). x, y, z follow eqs. (4)–(6) of the radar paper. Each point carries
the expected 1σ vertical error those resolutions give
(`RadarSensorConfig.vertical_sigma_m`, extra "sigma"). At most
  `max_points_per_frame` cells are reported (TI's demo caps its point list;
  the strongest cells are kept here). The paper's post-filters (0.5 m, 1.5 ×
  altitude, 25° cone, DBSCAN) are not applied here: `agents.radar.filters` does that.

Frames. Points are in TI's sensor frame (x right, y boresight, z up) and
moved to the body frame by the mount; the default mount looks down
(boresight = body −z) with the sensor's x to the body's right and its z
forward. Every point of a frame carries the frame's time: the middle of its
chirps, frame_start + chirps · chirp_period / 2.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents.radar.chain import RawChainConfig, process_frame
from agents.radar.config import RadarConfig
from agents.radar.detections import RadarDetections
from agents.radar.simulate import Target, integration_gain_db, simulate_frame
from agents.sim.world import CAR, LAMPPOST, Mount, SensorReturns, World
from mapping.pose import Trajectory

# Columns: TI's x (right), y (boresight), z (up) in the body frame (FLU), looking down.
_DOWN = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class RadarSensorError(ValueError):
    """A radar sensor configuration or capture request that cannot be met."""


def _down_mount() -> Mount:
    return Mount.from_matrix(_DOWN)


class RadarSensorConfig(BaseModel):
    """The radar on the body, its scene sampling, and the on-chip mode's detection model."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["raw", "onchip"] = Field(
        "onchip", description="'raw' ADC simulation + issue 5's chain, or 'onchip' TI-demo-like detections"
    )
    mount: Mount = Field(default_factory=_down_mount, description="body-from-sensor (TI axes) extrinsic")
    radar: RadarConfig = Field(default_factory=RadarConfig, description="the TI demo configuration")
    chain: RawChainConfig | None = Field(
        None, description="raw mode's chain; None: from the radar config's cfarCfg etc."
    )
    snr_db: float = Field(0.0, description="per-ADC-sample SNR of a 1 m² target at reference_range_m, dB")
    reference_range_m: float = Field(5.0, gt=0, description="range at which snr_db holds, m")
    sigma0: float = Field(0.1, gt=0, description="backscatter coefficient of the ground at normal incidence (−10 dB)")
    metal_gain: float = Field(10.0, ge=1, description="σ0 factor on cars and the lamppost")
    fov_half_angle_deg: float = Field(60.0, gt=0, lt=90, description="half-angle of the sampled field of view")
    scatter_rays: int = Field(10, ge=2, le=64, description="rays per axis of the scene-sampling grid")
    max_range_fraction: float = Field(0.95, gt=0, le=1, description="fraction of the IF limit kept")
    max_points_per_frame: int = Field(100, ge=1, description="on-chip: the demo's per-frame point cap")
    cfar_threshold_db: float = Field(15.0, description="on-chip: detection threshold above noise, dB")
    angle_noise_fraction: float = Field(0.15, ge=0, description="on-chip: σ of ux as a fraction of 2/N_az")
    elevation_sigma_u: float = Field(0.08, ge=0, description="on-chip: σ of uz")

    def vertical_sigma_m(self, xyz_sensor: np.ndarray) -> np.ndarray:
        """The expected 1σ error of each point (TI frame, N×3) along the boresight, the vertical of a down-looking
        radar: y = √(r² − x² − z²) moves by uy·δr from the range bin (σ = bin / √12) and by (r / uy)·(ux·δux +
        uz·δuz) from the angles (σ_ux: the array's noise and the 64-point FFT grid; σ_uz: elevation_sigma_u)."""
        radar = self.radar
        xyz = np.asarray(xyz_sensor, dtype=np.float64).reshape(-1, 3)
        r = np.maximum(np.linalg.norm(xyz, axis=1), 1e-9)
        ux, uy, uz = (xyz / r[:, None]).T
        uy = np.maximum(np.abs(uy), 0.1)  # a point near the horizon: its vertical error is no longer the boresight's
        n_az = max(len(radar.virtual_array.azimuth_channels), 1)
        sigma_r2 = radar.range_bin_m**2 / 12.0
        sigma_ux2 = (self.angle_noise_fraction * 2.0 / n_az) ** 2 + (2.0 / 64) ** 2 / 12.0
        sigma_uz2 = self.elevation_sigma_u**2
        return np.sqrt(uy**2 * sigma_r2 + (r / uy) ** 2 * (ux**2 * sigma_ux2 + uz**2 * sigma_uz2))


class FmcwRadar:
    """`capture(world, trajectory, t0, t1, rng)`: the radar points of every frame that starts in [t0, t1)."""

    sensor = "radar"

    def __init__(self, config: RadarSensorConfig | None = None):
        self.config = config or RadarSensorConfig()
        self._chain = self.config.chain or RawChainConfig.from_radar_config(self.config.radar)
        radar = self.config.radar  # the on-chip mode's per-frame constants, derived once (each is a computed property)
        self._onchip_gain_db = integration_gain_db(radar) + 10.0 * np.log10(radar.num_virtual)
        self._azimuth_channels = max(len(radar.virtual_array.azimuth_channels), 1)

    def frame_times(self, trajectory: Trajectory, t0: float, t1: float) -> np.ndarray:
        """The timestamp of each frame starting in [t0, t1) whose time lies on the trajectory."""
        if not t1 > t0:
            raise RadarSensorError(f"capture needs t1 > t0, got t0 {t0}, t1 {t1}")
        radar = self.config.radar
        period = radar.frame_period_s
        chirp_s = (radar.profile.idle_time_us + radar.profile.ramp_end_time_us) * 1e-6
        starts = t0 + period * np.arange(int(np.ceil((t1 - t0) / period - 1e-9)))
        times = starts + 0.5 * radar.num_chirps_per_frame * chirp_s
        return times[(times >= trajectory.start) & (times <= trajectory.end)]

    def capture(
        self, world: World, trajectory: Trajectory, t0: float, t1: float, rng: np.random.Generator | int | None = None
    ) -> SensorReturns:
        rng = np.random.default_rng(rng)  # a Generator is returned as it is
        times = self.frame_times(trajectory, t0, t1)
        if len(times) == 0:
            raise RadarSensorError(
                f"no frame of [{t0}, {t1}) falls on the trajectory [{trajectory.start}, {trajectory.end}]"
            )
        extrinsic = self.config.mount.pose()
        frames = []
        scenes = self._scenes(
            world, trajectory, times, rng
        )  # one raycast for all the frames: per-frame calls cost more
        for k, (t, (positions, amplitude, velocity)) in enumerate(zip(times, scenes)):
            # a frame is one ADC cube: per-frame work is the signal chain itself
            if self.config.mode == "raw":
                found = self._raw(positions, amplitude, velocity, k, rng)
            else:
                found = self._onchip(positions, amplitude, velocity, k, rng)
            frames.append((found, t))
        detections = RadarDetections.concatenate([f for f, _ in frames])
        stamp = np.concatenate([np.full(len(f), t) for f, t in frames])
        body = extrinsic.apply(detections.xyz) if len(detections) else np.empty((0, 3))
        sigma = self.config.vertical_sigma_m(detections.xyz) if len(detections) else np.empty(0)
        return SensorReturns(
            body,
            stamp,
            detections.snr_db,
            self.sensor,
            {"velocity": detections.velocity, "frame": detections.frame, "sigma": sigma},
        )

    # ---- the scene as the radar sees it ------------------------------------------------------

    def scatterers(self, world: World, trajectory: Trajectory, t: float, rng: np.random.Generator):
        """(positions in TI's sensor frame K×3, amplitudes K, radial velocities K) of what the radar sees at `t`."""
        return self._scenes(world, trajectory, np.array([t], dtype=np.float64), rng)[0]

    def _scenes(self, world: World, trajectory: Trajectory, times: np.ndarray, rng: np.random.Generator):
        """`scatterers` at each of `times`, the rays of all frames cast together (one raycast, one pose lookup)."""
        c, radar = self.config, self.config.radar
        times = np.asarray(times, dtype=np.float64)
        r_wb, t_wb = trajectory.at(times)
        extrinsic = c.mount.pose()
        r_ws = r_wb @ extrinsic.rotation_matrix  # F×3×3
        origins = r_wb @ extrinsic.translation + t_wb  # F×3
        velocities = _velocities(trajectory, times)
        max_range = c.max_range_fraction * radar.max_range_m

        # Distributed scatterers: per frame, a jittered grid of rays in (ux, uz) over the field of view.
        s = np.sin(np.radians(c.fov_half_angle_deg))
        step = 2 * s / c.scatter_rays
        g = -s + step * (np.arange(c.scatter_rays) + 0.5)
        grid = [a.ravel() for a in np.meshgrid(g, g)]
        d_sensor, frame_of = [], []
        for k in range(len(times)):
            ux, uz = (a + rng.uniform(-step / 2, step / 2, a.size) for a in grid)
            inside = ux**2 + uz**2 <= s**2
            ux, uz = ux[inside], uz[inside]
            d_sensor.append(np.column_stack([ux, np.sqrt(1.0 - ux**2 - uz**2), uz]))
            frame_of.append(np.full(len(ux), k))
        d_sensor, frame_of = np.vstack(d_sensor), np.concatenate(frame_of)
        hits = world.raycast(origins[frame_of], np.einsum("nij,nj->ni", r_ws[frame_of], d_sensor), max_range)
        hit = hits.hit
        r = hits.distance[hit]
        solid_angle = step * step / d_sensor[hit, 1]
        gain = np.where(np.isin(hits.kind[hit], (CAR, LAMPPOST)), c.metal_gain, 1.0)
        # σ0 per unit area with a cos-incidence law over the patch r²Ω / cos i: the cosines cancel.
        sigma = c.sigma0 * gain * r**2 * solid_angle
        hit_frame = frame_of[hit]
        hit_positions = r[:, None] * d_sensor[hit]
        points, point_rcs = world.point_scatterers()

        scenes = []
        for k in range(len(times)):
            mine = hit_frame == k
            positions, rcs = [hit_positions[mine]], [sigma[mine]]
            if len(points):  # point scatterers with a line of sight
                rel = points - origins[k]
                rng_m = np.linalg.norm(rel, axis=1)
                u_s = (rel @ r_ws[k]) / np.maximum(rng_m, 1e-9)[:, None]
                seen = (u_s[:, 1] >= np.cos(np.radians(c.fov_half_angle_deg))) & (rng_m <= max_range) & (rng_m > 0.1)
                if seen.any():
                    idx = np.flatnonzero(seen)
                    los = world.raycast(np.tile(origins[k], (len(idx), 1)), rel[idx], max_range)
                    clear = ~los.hit | (los.distance >= rng_m[idx] - 0.5)
                    idx = idx[clear]
                    positions.append(rng_m[idx, None] * u_s[idx])
                    rcs.append(point_rcs[idx])
            positions = np.vstack(positions)
            rcs = np.concatenate(rcs)
            ranges = np.linalg.norm(positions, axis=1)
            amplitude = np.sqrt(rcs) * (c.reference_range_m / ranges) ** 2
            u_world = (positions / ranges[:, None]) @ r_ws[k].T
            radial = -(u_world @ velocities[k])
            scenes.append((positions, amplitude, radial))
        return scenes

    # ---- the two modes ------------------------------------------------------------------------

    def _raw(self, positions, amplitude, velocity, frame_number, rng) -> RadarDetections:
        targets = [Target.at(p, velocity_mps=float(v), rcs=float(a)) for p, a, v in zip(positions, amplitude, velocity)]
        adc = simulate_frame(self.config.radar, targets, self.config.snr_db, rng)
        return process_frame(adc, self.config.radar, self._chain, frame_number)

    def _onchip(self, positions, amplitude, velocity, frame_number, rng) -> RadarDetections:
        c, radar = self.config, self.config.radar
        if len(positions) == 0:
            return RadarDetections.empty()
        r = np.linalg.norm(positions, axis=1)
        u = positions / r[:, None]
        range_bin = np.rint(r / radar.range_bin_m).astype(np.int64)
        n_dop = radar.num_loops
        dop_bin = (np.rint(velocity / radar.velocity_resolution_mps).astype(np.int64) + n_dop // 2) % n_dop - n_dop // 2
        cell_key = range_bin * n_dop + (dop_bin + n_dop // 2)
        cells, cell = np.unique(cell_key, return_inverse=True)
        power = amplitude**2
        cell_power = np.bincount(cell, power, len(cells))
        ux = np.bincount(cell, power * u[:, 0], len(cells)) / cell_power
        uz = np.bincount(cell, power * u[:, 2], len(cells)) / cell_power
        snr = 10.0 * np.log10(cell_power) + c.snr_db + self._onchip_gain_db
        detected = snr >= c.cfar_threshold_db
        order = np.flatnonzero(detected)[np.argsort(-snr[detected], kind="stable")][: c.max_points_per_frame]
        n = len(order)
        cell_range = (cells[order] // n_dop) * radar.range_bin_m
        cell_velocity = ((cells[order] % n_dop) - n_dop // 2) * radar.velocity_resolution_mps
        n_az = self._azimuth_channels
        grid = 2.0 / 64  # the demo's 64-point azimuth FFT, in ux
        ux_m = np.rint((ux[order] + rng.normal(0.0, c.angle_noise_fraction * 2.0 / n_az, n)) / grid) * grid
        uz_m = uz[order] + rng.normal(0.0, c.elevation_sigma_u, n)
        x, z = cell_range * np.clip(ux_m, -1, 1), cell_range * np.clip(uz_m, -1, 1)
        y = np.sqrt(np.maximum(cell_range**2 - x**2 - z**2, 0.0))  # eqs. (4)–(6)
        return RadarDetections(
            np.column_stack([x, y, z]), cell_velocity, snr[order], np.full(n, frame_number, dtype=np.int64)
        )


def _velocities(trajectory: Trajectory, times: np.ndarray, h: float = 0.02) -> np.ndarray:
    """The body's world velocity at each of `times` (F×3), a central difference on the trajectory (one-sided at
    its ends)."""
    a, b = np.maximum(times - h, trajectory.start), np.minimum(times + h, trajectory.end)
    _, p = trajectory.at(np.concatenate([a, b]))
    span = b - a
    out = (p[len(times) :] - p[: len(times)]) / np.where(span > 0, span, 1.0)[:, None]
    out[span <= 0] = 0.0
    return out
