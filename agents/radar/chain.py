"""The host-side raw-ADC chain: one frame of ADC samples → radar points.

`FramePlan.run_frame` (which `run_frame` calls) reads like the method of the thesis (fmcw-raw-point-cloud §4.2)
and of the radar paper's on-chip chain (radar-terrain-mapping §3.2):

    virtual cube → range FFT → static clutter removal → Doppler FFT →
    non-coherent integration → CFAR → range gate and peak grouping →
    interpolated Doppler → TDM phase correction → angles (azimuth FFT, elevation phase, MOBF, or the
    2-D az-el map) → Cartesian points.

Each step is one call into `processing`, `cfar` or `angles`; `FramePlan`
runs them with the FFT windows and cube-sized buffers set up once per
configuration, as a stream of frames needs. `RawChainConfig`
holds the choices, with working defaults (the thesis's 15 dB CA-CFAR), and
`RawChainConfig.from_radar_config` takes them from a TI .cfg's cfarCfg,
peakGrouping, multiObjBeamForming and clutterRemoval so that the host
chain runs what the firmware would. `run_frame` returns a `FrameProducts`
with the range-Doppler map, the CFAR result and the Doppler cube for
plotting and benchmarks; `process_frame` returns only the points.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from agents.radar import angles, processing
from agents.radar.cfar import CFARKind, CFARResult, cfar_1d, cfar_2d
from agents.radar.config import RadarConfig
from agents.radar.detections import RadarDetections

CFARDimensions = Literal["2d", "range", "range_doppler"]
_AVERAGE_MODE: dict[int, CFARKind] = {0: "ca", 1: "cago", 2: "caso", 3: "os"}


class RawChainConfig(BaseModel):
    """Choices of the raw chain; defaults follow the thesis (§4.2, 15 dB CA-CFAR, 64-point angle FFT)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    window: str = Field("hann", description="range FFT window (scipy.signal.get_window name, or 'rect')")
    doppler_window: str = Field(
        "hann", description="Doppler FFT window; 'rect' leaves −13 dB sidelobes, ghosts to a range-only CFAR"
    )
    clutter_removal: bool = Field(False, description="subtract the mean over loops (removes static returns)")
    integration: processing.Integration = Field("power", description="'power' Σ|X|² or TI's 'log2' Σ log2|X|")
    cfar_kind: CFARKind = Field("ca", description="ca | caso | cago | os")
    cfar_dimensions: CFARDimensions = Field(
        "2d",
        description="'2d' ring over the range-Doppler map; 'range' 1-D per Doppler row (TI xWR14xx); "
        "'range_doppler' both 1-D passes must detect",
    )
    guard: tuple[int, int] = Field((1, 4), description="guard cells per side, (Doppler, range)")
    training: tuple[int, int] = Field((4, 8), description="training cells per side, (Doppler, range)")
    offset_db: float = Field(15.0, description="CFAR threshold above the noise estimate, dB (thesis: 15)")
    os_rank: int | None = Field(None, ge=1, description="k for OS-CFAR; None: 3/4 of the training cells")
    range_cyclic: bool = Field(False, description="range CFAR window wraps (cfarCfg cyclicMode)")
    min_range_bin: int = Field(1, ge=0, description="first range bin reported (skips the DC bin)")
    max_range_bin: int | None = Field(None, ge=0, description="last range bin reported; None: the last bin")
    peak_grouping: bool = Field(True, description="keep only local maxima of the integrated map")
    peak_grouping_range: bool = Field(True, description="peak grouping compares range neighbours")
    peak_grouping_doppler: bool = Field(True, description="peak grouping compares Doppler neighbours")
    tdm_correction: bool = Field(True, description="undo the Doppler phase between TDM-MIMO chirp slots")
    angle_fft_size: int = Field(64, ge=2, description="zero-padded azimuth FFT length")
    mobf: bool = Field(True, description="multi-object beamforming: a second azimuth peak per cell")
    mobf_threshold: float = Field(0.5, gt=0, le=1, description="second peak's power over the first's")
    azel: bool = Field(False, description="2-D azimuth-elevation FFT map with CFAR instead of azimuth+phase")
    azel_elevation_fft: int = Field(16, ge=2, description="zero-padded elevation FFT length of the az-el map")
    azel_guard: int = Field(6, ge=0, description="az-el CFAR guard cells along azimuth, per side")
    azel_training: int = Field(8, ge=1, description="az-el CFAR training cells along azimuth, per side")
    azel_offset_db: float = Field(3.0, description="az-el CFAR offset, dB")
    azel_relative_threshold: float = Field(0.5, gt=0, le=1, description="az-el peaks must exceed this × the map's peak")
    height_m: float = Field(0.0, description="radar height added to z (thesis §4.2.5's h)")
    axes: angles.AxisConvention = Field("ti", description="'ti' radar paper eqs. 4–6, or 'thesis' §4.2.5 spherical")

    @field_validator("window", "doppler_window")
    @classmethod
    def _known_window(cls, name: str) -> str:
        processing.window(name, 8)  # CubeError, a ValueError, names the window scipy does not know
        return name

    @model_validator(mode="after")
    def _ranges(self) -> RawChainConfig:
        if self.max_range_bin is not None and self.max_range_bin < self.min_range_bin:
            raise ValueError(f"max_range_bin {self.max_range_bin} is below min_range_bin {self.min_range_bin}")
        if min(self.guard) < 0 or min(self.training) < 1:
            raise ValueError(f"need guard ≥ 0 and training ≥ 1 cells, got guard {self.guard}, training {self.training}")
        return self

    @classmethod
    def from_radar_config(cls, cfg: RadarConfig, **overrides) -> RawChainConfig:
        """The chain the .cfg asks the firmware for: cfarCfg, peakGrouping, multiObjBeamForming, clutterRemoval.

        A range-direction cfarCfg alone (xWR14xx) gives a 1-D range CFAR; a
        second, Doppler-direction line gives 'range_doppler' with its own
        window. The threshold is `RadarConfig.cfar_threshold_db`. Keyword
        overrides win.
        """
        by_direction = {c.proc_direction: c for c in cfg.cfar}
        rng = by_direction.get(0, cfg.cfar[0])
        dop = by_direction.get(1)
        pg = cfg.peak_grouping
        values: dict[str, object] = {
            "cfar_kind": _AVERAGE_MODE[rng.average_mode],
            "cfar_dimensions": "range_doppler" if dop is not None else "range",
            "guard": (dop.guard_len if dop else 1, rng.guard_len),
            "training": (max(dop.win_len, 1) if dop else 4, max(rng.win_len, 1)),
            "offset_db": rng.threshold_db,
            "range_cyclic": bool(rng.cyclic_mode),
            "clutter_removal": cfg.clutter_removal,
            "peak_grouping": pg.range_dim or pg.doppler_dim,
            "peak_grouping_range": pg.range_dim,
            "peak_grouping_doppler": pg.doppler_dim,
            "min_range_bin": pg.start_range_index,
            "max_range_bin": min(pg.end_range_index, cfg.num_range_bins - 1),
            "mobf": cfg.multi_object_beamforming.enabled,
            "mobf_threshold": cfg.multi_object_beamforming.threshold,
        }
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True, eq=False)
class FrameProducts:
    """What one frame went through: the maps, the CFAR and the final points.

    `doppler_cube` is (num_doppler, num_virtual, num_range_bins) complex64;
    `range_doppler` its integration (num_doppler, num_range_bins); `cfar` the
    detector's mask, threshold and noise over that map; `doppler_rows` and
    `range_bins` the cells left after the range gate and peak grouping;
    `doppler` their fractional Doppler rows (`processing.interpolated_doppler_rows`);
    `angles` the directions found for them; `detections` the points.
    """

    doppler_cube: np.ndarray
    range_doppler: np.ndarray
    cfar: CFARResult
    doppler_rows: np.ndarray
    range_bins: np.ndarray
    doppler: np.ndarray
    angles: angles.AngleEstimates
    detections: RadarDetections


class FramePlan:
    """The chain for one (RadarConfig, RawChainConfig), set up once and run frame after frame.

    It holds a `processing.SpectrumPlan` (the windows, with the Doppler
    window carrying the fftshift, and the cube-sized buffers), so a frame
    allocates only small arrays: fresh multi-megabyte temporaries cost more
    in page faults than the FFTs do. The products of `run_frame` therefore
    live in the plan's buffers until its next frame; `process_frame` returns
    only the points, which are the caller's. A plan is not thread-safe: one
    per thread.
    """

    def __init__(self, radar: RadarConfig, chain: RawChainConfig | None = None) -> None:
        self.radar = radar
        self.chain = chain or RawChainConfig()
        self.spectra = processing.SpectrumPlan.for_config(
            radar, window_name=self.chain.window, doppler_window_name=self.chain.doppler_window
        )

    def run_frame(self, frame: np.ndarray, frame_number: int = 0) -> FrameProducts:
        """One ADC frame (chirps, rx, samples) → FrameProducts, step by step as in the thesis §4.2."""
        radar, chain, spectra = self.radar, self.chain, self.spectra
        cube = processing.virtual_cube(frame, radar)
        spectrum = spectra.range_fft(cube)
        if chain.clutter_removal:
            spectrum = spectra.remove_static_clutter(spectrum)
        doppler_cube = spectra.doppler_fft(spectrum)
        rd_map = spectra.integrate(doppler_cube, mode=chain.integration)
        cfar = detect(rd_map, chain, radar.num_virtual)
        rows, bins = candidate_cells(cfar, rd_map, chain)
        doppler = processing.interpolated_doppler_rows(rd_map, rows, bins, log_map=chain.integration == "log2")
        vectors = channel_vectors(doppler_cube, rows, bins, doppler, radar, chain)
        found = find_angles(vectors, radar, chain)
        detections = to_detections(found, rows, bins, doppler, cfar, rd_map, radar, chain, frame_number)
        return FrameProducts(doppler_cube, rd_map, cfar, rows, bins, doppler, found, detections)

    def process_frame(self, frame: np.ndarray, frame_number: int = 0) -> RadarDetections:
        """One ADC frame → its RadarDetections (new arrays, not the plan's)."""
        return self.run_frame(frame, frame_number).detections


_THREAD_PLANS = threading.local()


def _plan_for(radar: RadarConfig, chain: RawChainConfig) -> FramePlan:
    """This thread's plan for (radar, chain): the last one when the same configs come again, else a new one."""
    plan = getattr(_THREAD_PLANS, "plan", None)
    if (
        plan is None
        or not (plan.radar is radar or plan.radar == radar)
        or not (plan.chain is chain or plan.chain == chain)
    ):
        plan = _THREAD_PLANS.plan = FramePlan(radar, chain)
    return plan


def run_frame(
    frame: np.ndarray, radar: RadarConfig, chain: RawChainConfig | None = None, frame_number: int = 0
) -> FrameProducts:
    """One ADC frame (chirps, rx, samples) → FrameProducts, step by step as in the thesis §4.2.

    The products are the caller's own arrays (a plan of their own); to run
    many frames without new buffers each time use `FramePlan.run_frame`.
    """
    return FramePlan(radar, chain).run_frame(frame, frame_number)


def process_frame(
    frame: np.ndarray, radar: RadarConfig, chain: RawChainConfig | None = None, frame_number: int = 0
) -> RadarDetections:
    """One ADC frame → its RadarDetections (see `run_frame` for the intermediate products).

    Runs on this thread's cached `FramePlan` for (radar, chain), so a stream
    of frames with the same configs reuses its buffers; only the returned
    points, which are new arrays, leave it.
    """
    return _plan_for(radar, chain or RawChainConfig()).process_frame(frame, frame_number)


def process_frames(
    frames: np.ndarray | Iterable[np.ndarray],
    radar: RadarConfig,
    chain: RawChainConfig | None = None,
    first_frame: int = 0,
) -> RadarDetections:
    """Frames (num_frames, chirps, rx, samples), or any iterable of frames → all their points, numbered from `first_frame`."""
    plan = FramePlan(radar, chain)
    return RadarDetections.concatenate([plan.process_frame(f, first_frame + i) for i, f in enumerate(frames)])


# --------------------------------------------------------------------------- the steps


def detect(rd_map: np.ndarray, chain: RawChainConfig, num_channels: int) -> CFARResult:
    """CFAR over the (Doppler, range) map: Doppler wraps, range is clipped unless cyclic (thesis §4.2.3)."""
    domain = "linear" if chain.integration == "power" else "log"
    unit = 1.0 if domain == "linear" else processing.log2_map_unit_db(num_channels)
    common = {
        "offset_db": chain.offset_db,
        "kind": chain.cfar_kind,
        "domain": domain,
        "log_unit_db": unit,
        "os_rank": chain.os_rank,
    }
    range_edge = "wrap" if chain.range_cyclic else "clip"
    if chain.cfar_dimensions == "2d":
        return cfar_2d(rd_map, guard=chain.guard, training=chain.training, edge=("wrap", range_edge), **common)
    along_range = cfar_1d(rd_map, guard=chain.guard[1], training=chain.training[1], edge=range_edge, axis=1, **common)
    if chain.cfar_dimensions == "range":
        return along_range
    along_doppler = cfar_1d(rd_map, guard=chain.guard[0], training=chain.training[0], edge="wrap", axis=0, **common)
    return CFARResult(
        detections=along_range.detections & along_doppler.detections,
        threshold=np.maximum(along_range.threshold, along_doppler.threshold),
        noise=along_range.noise,  # TI reports the range-direction noise as the detection's noise
    )


def candidate_cells(cfar: CFARResult, rd_map: np.ndarray, chain: RawChainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(Doppler rows, range bins) of the detections inside the range gate that survive peak grouping."""
    last = rd_map.shape[1] - 1 if chain.max_range_bin is None else min(chain.max_range_bin, rd_map.shape[1] - 1)
    gated = cfar.detections[:, chain.min_range_bin : last + 1]
    rows, bins = np.nonzero(gated)
    bins = bins + chain.min_range_bin
    if chain.peak_grouping:
        keep = processing.peak_grouping(
            rd_map, rows, bins, range_dim=chain.peak_grouping_range, doppler_dim=chain.peak_grouping_doppler
        )
        rows, bins = rows[keep], bins[keep]
    return rows, bins


def channel_vectors(
    doppler_cube: np.ndarray,
    rows: np.ndarray,
    bins: np.ndarray,
    doppler: np.ndarray,
    radar: RadarConfig,
    chain: RawChainConfig,
) -> np.ndarray:
    """(n, num_virtual) channel values of each detection, without the TDM motion phase of its fractional Doppler."""
    vectors = doppler_cube[rows, :, bins]
    if chain.tdm_correction and radar.num_tx > 1:
        vectors = vectors * processing.tdm_phase_correction(doppler, radar)
    return vectors


def find_angles(vectors: np.ndarray, radar: RadarConfig, chain: RawChainConfig) -> angles.AngleEstimates:
    """Azimuth FFT + elevation phase (+ MOBF), or the 2-D az-el map with CFAR."""
    array = radar.virtual_array
    if chain.azel:
        return angles.estimate_angles_azel(
            vectors,
            array,
            azimuth_fft=chain.angle_fft_size,
            elevation_fft=chain.azel_elevation_fft,
            guard=chain.azel_guard,
            training=chain.azel_training,
            offset_db=chain.azel_offset_db,
            relative_threshold=chain.azel_relative_threshold,
        )
    return angles.estimate_angles(
        vectors, array, fft_size=chain.angle_fft_size, mobf_threshold=chain.mobf_threshold if chain.mobf else None
    )


def to_detections(
    found: angles.AngleEstimates,
    rows: np.ndarray,
    bins: np.ndarray,
    doppler: np.ndarray,
    cfar: CFARResult,
    rd_map: np.ndarray,
    radar: RadarConfig,
    chain: RawChainConfig,
    frame_number: int,
) -> RadarDetections:
    """Points in the chosen axes, with the fractional Doppler's radial velocity and the CFAR SNR (cell/noise, dB)."""
    r_src, d_src = bins[found.source], rows[found.source]
    range_m = processing.range_of_bin(r_src, radar)
    xyz = angles.to_cartesian(range_m, found.ux, found.uz, convention=chain.axes, height_m=chain.height_m)
    cell, noise = rd_map[d_src, r_src].astype(np.float64), cfar.noise[d_src, r_src]
    if chain.integration == "power":
        snr = 10.0 * np.log10(np.maximum(cell, 1e-30) / np.maximum(noise, 1e-30))
    else:
        snr = (cell - noise) * processing.log2_map_unit_db(radar.num_virtual)
    return RadarDetections(
        xyz=xyz,
        velocity=processing.velocity_of_bin(doppler[found.source], radar),
        snr_db=snr,
        frame=np.full(len(xyz), frame_number, dtype=np.int64),
    )
