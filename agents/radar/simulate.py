"""FMCW radar simulator: the raw ADC frame a TI mmWave config produces for point targets.

Signal model (the de-chirped beat signal of an FMCW radar; TI's "Introduction
to mmWave sensing: FMCW radars", and the thesis §3.1 and §4.2.1). For a
point target at range R, radial velocity v (positive away), direction u and
amplitude a, ADC sample n of chirp c on receiver r is

    a · exp(j·2π·(f_b·t_n + 2·(R + v·t_c)/λ)) · exp(+j·π·(az_ch·ux + el_ch·uz))

- f_b = 2·S·R/c the beat frequency (so the range FFT peaks in bin
  R / range_resolution_m), t_n = n / fs;
- t_c = c·(idle + rampEnd) the start of chirp c, with c counting every chirp
  of the frame in time order, so the Tx slots of one loop are staggered and
  the Doppler phase 4π·v·t_c/λ carries the TDM-MIMO motion phase the raw
  chain must undo (`processing.tdm_phase_correction`);
- (az_ch, el_ch) the position of the virtual channel (chirp slot, rx) in λ/2
  units from `config.virtual_array`, and the shared phase convention of
  `config.VirtualArray`: exp(+j·π·(a·ux + e·uz));
- u from azimuth and elevation in TI's frame (x right, y boresight, z up):
  ux = cos(el)·sin(az), uy = cos(el)·cos(az), uz = sin(el); azimuth is
  measured from boresight towards +x, elevation up from the x-y plane.

Range migration over the frame and the Doppler shift inside one chirp are
left out (both are below a bin for the speeds a mapping UAV sees).

Amplitude and SNR. `Target.rcs` is a linear amplitude factor (not dBsm and
without the radar equation's R⁻² path loss): a target of rcs 1 has amplitude
1 in every sample. `snr_db` is the per-sample SNR of an rcs-1 target:
complex white Gaussian thermal noise with E|n|² = 10^(−snr_db/10), i.e.
SNR = a²/E|n|² per complex ADC sample, before any FFT gain. The range FFT
adds about 10·log10(N_samples) dB, the Doppler FFT 10·log10(N_loops) and the
integration over channels more; `integration_gain_db` gives the sum. With
real sampling (adcCfg 0) only the real part is kept, which keeps the same
per-sample ratio (both halves lose half their power).

Quantisation. With `adc_scale`, the frame is multiplied by `adc_scale`
(ADC counts for amplitude 1), rounded and clipped to int16, as the DCA1000
records it; values stay complex64.

Multipath. `Multipath` adds one ground-bounce ghost per target: the target
mirrored in a reflecting plane n·p = −h (default: a floor h below the radar,
n = +z). The ghost's double bounce (radar → plane → target → plane → radar)
has the mirrored geometry: range |p'|, the same azimuth side, the elevation
mirrored below the plane, the same radial velocity, and amplitude
`reflection` × the target's. The mixed single-bounce paths, whose transmit
and receive directions differ, are not modelled.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from agents.radar.config import SPEED_OF_LIGHT, RadarConfig
from agents.radar.processing import window
from services.common import describe

_MODEL = ConfigDict(extra="forbid", frozen=True)


class TargetsFileError(ValueError):
    """A targets JSON file that cannot be read or has an invalid target (named by index and field)."""


class Target(BaseModel):
    """A point scatterer in TI's radar frame (x right, y boresight, z up)."""

    model_config = _MODEL

    range_m: float = Field(gt=0, description="distance from the radar, m")
    velocity_mps: float = Field(0.0, description="radial velocity, m/s, positive away from the radar")
    azimuth_rad: float = Field(0.0, ge=-np.pi / 2, le=np.pi / 2, description="from boresight towards +x, rad")
    elevation_rad: float = Field(0.0, ge=-np.pi / 2, le=np.pi / 2, description="up from the x-y plane, rad")
    rcs: float = Field(1.0, gt=0, description="linear amplitude factor: rcs 1 has amplitude 1 per sample")

    @property
    def direction(self) -> np.ndarray:
        """Unit vector u = (cos el · sin az, cos el · cos az, sin el)."""
        ce = np.cos(self.elevation_rad)
        return np.array([ce * np.sin(self.azimuth_rad), ce * np.cos(self.azimuth_rad), np.sin(self.elevation_rad)])

    @property
    def position(self) -> np.ndarray:
        return self.range_m * self.direction

    @staticmethod
    def at(position_m: Sequence[float], velocity_mps: float = 0.0, rcs: float = 1.0) -> Target:
        """A target at a point of the radar frame."""
        x, y, z = (float(v) for v in position_m)
        r = float(np.sqrt(x * x + y * y + z * z))
        if r == 0:
            raise ValueError("a target cannot sit at the radar")
        return Target(
            range_m=r,
            velocity_mps=velocity_mps,
            azimuth_rad=float(np.arctan2(x, y)),
            elevation_rad=float(np.arcsin(z / r)),
            rcs=rcs,
        )


class CaptureSimulation(BaseModel):
    """How `skyfuse radar simulate` synthesises a capture: frames, noise and the DCA1000 file's layout."""

    model_config = _MODEL

    frames: int = Field(1, ge=1, description="frames, each with its own noise")
    snr_db: float = Field(15.0, description="per-sample SNR of an rcs-1 target, dB")
    seed: int = Field(0, description="noise seed: the same seed gives the same file")
    adc_scale: float = Field(1000.0, ge=1e-9, description="ADC counts per unit amplitude (int16 capture)")
    layout: Literal["four_lane", "two_lane"] = Field(
        "four_lane", description="LVDS layout: four_lane (xWR12xx/14xx) or two_lane (xWR16xx/18xx)"
    )
    iq_order: Literal["iq", "qi"] = Field("iq", description="iq, or qi for a swapped capture")


class Multipath(BaseModel):
    """One ground-bounce ghost per target: the target mirrored in the plane n·p = −height_m."""

    model_config = _MODEL

    height_m: float = Field(1.0, gt=0, description="distance of the reflecting plane from the radar, m")
    normal: tuple[float, float, float] = Field((0.0, 0.0, 1.0), description="plane normal towards the radar")
    reflection: float = Field(0.5, gt=0, le=1, description="ghost amplitude as a fraction of the target's")

    @field_validator("normal")
    @classmethod
    def _unit(cls, normal: tuple[float, float, float]) -> tuple[float, float, float]:
        norm = float(np.linalg.norm(normal))
        if not np.isfinite(norm) or norm == 0:
            raise ValueError("the plane normal must be a finite, non-zero vector")
        return tuple(float(v) / norm for v in normal)  # type: ignore[return-value]

    def ghosts(self, targets: Sequence[Target]) -> list[Target]:
        n = np.asarray(self.normal)
        out = []
        for t in targets:  # a handful of targets per scene: building the list is not the signal chain
            p = t.position
            mirrored = p - 2.0 * (p @ n + self.height_m) * n
            out.append(Target.at(mirrored, velocity_mps=t.velocity_mps, rcs=t.rcs * self.reflection))
        return out


def simulate_frame(
    config: RadarConfig,
    targets: Sequence[Target],
    snr_db: float | None,
    rng: np.random.Generator | int | None = None,
    *,
    multipath: Multipath | None = None,
    adc_scale: float | None = None,
) -> np.ndarray:
    """One raw ADC frame, (num_chirps_per_frame, num_rx, num_samples) complex64, as DCA1000 records it.

    `snr_db` None simulates no noise. Deterministic for a given seed or
    Generator state. The synthesis is one outer product per target over
    (chirp, rx, sample), a few targets per frame.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    scene = list(targets) + (multipath.ghosts(targets) if multipath is not None else [])
    chirps, num_rx, num_samples = config.num_chirps_per_frame, config.num_rx, config.num_samples
    lam = config.wavelength_m
    t_n = np.arange(num_samples) / config.sample_rate_hz
    chirp_period_s = (config.profile.idle_time_us + config.profile.ramp_end_time_us) * 1e-6
    t_c = np.arange(chirps) * chirp_period_s
    array = config.virtual_array
    # (chirp, rx) → virtual channel position: chirp slot c mod num_tx, then rx
    slot = np.arange(chirps) % config.num_tx
    channel = slot[:, None] * num_rx + np.arange(num_rx)[None, :]
    az_pos, el_pos = array.azimuth[channel], array.elevation[channel]

    frame = np.zeros((chirps, num_rx, num_samples), dtype=np.complex128)
    for target in scene:
        ux, _, uz = target.direction
        f_beat = 2.0 * config.slope_hz_per_s * target.range_m / SPEED_OF_LIGHT
        fast = np.exp(2j * np.pi * f_beat * t_n)  # (samples,)
        slow = np.exp(4j * np.pi * (target.range_m + target.velocity_mps * t_c) / lam)  # (chirps,)
        spatial = np.exp(1j * np.pi * (az_pos * ux + el_pos * uz))  # (chirps, rx)
        frame += target.rcs * (slow[:, None] * spatial)[:, :, None] * fast[None, None, :]
    if snr_db is not None:
        sigma = np.sqrt(10.0 ** (-snr_db / 10.0) / 2.0)  # per real component
        frame += sigma * (gen.standard_normal(frame.shape) + 1j * gen.standard_normal(frame.shape))
    if not config.complex_sampling:
        frame = frame.real + 0j
    if adc_scale is not None:
        frame = _quantised(frame, adc_scale)
    return frame.astype(np.complex64)


def simulate_frames(
    config: RadarConfig,
    targets: Sequence[Target],
    snr_db: float | None,
    num_frames: int,
    rng: np.random.Generator | int | None = None,
    **options,
) -> np.ndarray:
    """`num_frames` frames of the same scene with independent noise: (frames, chirps, rx, samples)."""
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    return np.stack([simulate_frame(config, targets, snr_db, gen, **options) for _ in range(num_frames)])


def integration_gain_db(config: RadarConfig, window_name: str = "hann", doppler_window_name: str = "rect") -> float:
    """SNR gain from one ADC sample to one channel's range-Doppler cell: coherent FFT gains less the window losses.

    10·log10(N_samples · N_loops) minus each window's processing loss (1.76
    dB for Hann). The Doppler window is rect unless named: pass the chain's
    `doppler_window` (Hann by default) for the cells of `chain.process_frame`.
    The non-coherent sum over channels adds up to 10·log10(num_virtual) on top.
    """
    efficiency = _window_efficiency(window(window_name, config.num_samples))
    efficiency *= _window_efficiency(window(doppler_window_name, config.num_loops))
    return float(10.0 * np.log10(config.num_samples * config.num_loops * efficiency))


def _window_efficiency(w: np.ndarray) -> float:
    """A window's coherent gain on a tone over its noise gain, ≤ 1 (1 for rect)."""
    w = w.astype(np.float64)
    return float(w.sum() ** 2 / (len(w) * np.sum(w * w)))


def _quantised(frame: np.ndarray, adc_scale: float) -> np.ndarray:
    if not adc_scale > 0:
        raise ValueError(f"adc_scale must be positive (ADC counts per unit amplitude), got {adc_scale}")
    limit = np.iinfo(np.int16)
    re = np.clip(np.round(frame.real * adc_scale), limit.min, limit.max)
    im = np.clip(np.round(frame.imag * adc_scale), limit.min, limit.max)
    return re + 1j * im


# --------------------------------------------------------------------------- targets files


def read_targets(path: str | Path) -> list[Target]:
    """Targets from a JSON file: a list of objects with Target's fields.

    Example: [{"range_m": 2.0, "azimuth_rad": 0.1, "velocity_mps": -0.5, "rcs": 1.0}].
    TargetsFileError names the file, the target's index and the field.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise TargetsFileError(f"cannot read targets file {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise TargetsFileError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    if not isinstance(data, list):
        raise TargetsFileError(f"{path}: expected a JSON list of targets, got {type(data).__name__}")
    targets = []
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise TargetsFileError(f"{path}: target {i} must be an object with range_m etc., got {item!r}")
        try:
            targets.append(Target.model_validate(item))
        except ValidationError as exc:
            raise TargetsFileError(f"{path}: target {i}, {describe(exc, first_only=True)}") from None
    return targets
