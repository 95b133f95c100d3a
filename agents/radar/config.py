"""TI mmWave demo configuration (.cfg) → RadarConfig, its derived radar quantities and virtual array.

A .cfg file is the list of CLI commands the host sends to the radar, one per
line; `%` starts a comment. The commands that shape the data are parsed into
pydantic models; sensorStop, flushCfg, sensorStart and the other commands
that do not change what the data means are kept as text and ignored.

Several commands changed their field count between SDKs (mmWave SDK user
guides 1.x–3.x, "Configuration (.cfg) File Format"). The layout is picked by
the count; any other count is an error naming the line:

| command             | xWR14xx SDK 2.x     | xWR16xx/18xx SDK 2.x    | SDK 3.x                      |
|---------------------|---------------------|-------------------------|------------------------------|
| cfarCfg             | 7: procDirection…   | 8: subFrameIdx + the 7  | 9: the 8 + peakGroupingEn    |
| peakGrouping        | 5                   | 6: subFrameIdx + the 5  | (removed; in cfarCfg)        |
| multiObjBeamForming | 2                   | 3: subFrameIdx + the 2  | 3                            |
| clutterRemoval      | 1                   | 2: subFrameIdx + the 1  | 2                            |

profileCfg (14), chirpCfg (8), frameCfg (7), channelCfg (3) and adcCfg (2)
have the same fields in all of them. Checked against: the shared
1443config.cfg (xWR14xx, SDK 2.1), a transcription of the SDK 2.1 user
guide's CLI table (its xWR16xx rows add subFrameIdx) and published SDK 3.x
profiles ("cfarCfg -1 0 2 8 4 3 0 15 1", "multiObjBeamForming -1 1 0.5",
"clutterRemoval -1 0"). SDK 1.x files were not seen; if their layouts
differ they are refused, not misread.

Derived quantities follow the thesis (fmcw-raw-point-cloud, §4.2.1 and
Table 1) and TI's FMCW relations; where TI's mmWave Demo Visualizer uses
another formula, the property's docstring says which and by how much they
differ (tests/test_radar_config.py checks both against short_range_3D.cfg's
header).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from services.common import describe

SPEED_OF_LIGHT = 299_792_458.0  # m/s

# IWR1443 BOOST antenna geometry in λ/2 units (azimuth, elevation): Rx0..3 at azimuth 0..3; the
# transmitters shift the Rx row by these offsets, so Tx0 and Tx2 make an 8-element azimuth row and
# Tx1 a 4-element row one λ/2 up, over azimuth 2..5 (TI's xWR14xx demo, AoA with elevation).
TX_OFFSETS: dict[int, tuple[int, int]] = {0: (0, 0), 1: (2, 1), 2: (4, 0)}
RX_AZIMUTH: tuple[int, ...] = (0, 1, 2, 3)
ADC_BITS = {0: 12, 1: 14, 2: 16}


class RadarConfigError(ValueError):
    """A .cfg that cannot be used: a malformed line (named by number and command) or inconsistent commands."""


_MODEL = ConfigDict(extra="forbid", frozen=True)


class ProfileCfg(BaseModel):
    """profileCfg: the chirp's RF profile (14 fields). Defaults: the thesis's Table 1 (77 GHz, 65.998 MHz/µs, 256 @ 5 Msps)."""

    model_config = _MODEL

    profile_id: int = Field(0, ge=0, description="profile id that chirpCfg lines refer to")
    start_frequency_ghz: float = Field(77.0, gt=0, description="chirp start frequency, GHz")
    idle_time_us: float = Field(7.0, ge=0, description="idle time between chirps, µs")
    adc_start_time_us: float = Field(6.0, ge=0, description="ADC start after the ramp starts, µs")
    ramp_end_time_us: float = Field(60.0, gt=0, description="ramp duration, µs")
    tx_out_power: int = Field(0, description="Tx output power back-off code")
    tx_phase_shifter: int = Field(0, description="Tx phase shifter code")
    freq_slope_mhz_per_us: float = Field(65.998, gt=0, description="chirp slope S, MHz/µs")
    tx_start_time_us: float = Field(1.0, description="Tx start time relative to the ramp, µs")
    num_adc_samples: int = Field(256, gt=0, description="ADC samples per chirp")
    dig_out_sample_rate_ksps: float = Field(5000.0, gt=0, description="ADC sampling rate, ksps")
    hpf_corner1: int = Field(0, description="high-pass filter 1 corner code")
    hpf_corner2: int = Field(0, description="high-pass filter 2 corner code")
    rx_gain_db: float = Field(30.0, description="Rx gain, dB")

    @model_validator(mode="after")
    def _sampling_fits_in_the_ramp(self) -> ProfileCfg:
        window_us = self.adc_start_time_us + self.num_adc_samples / (self.dig_out_sample_rate_ksps * 1e-3)
        if window_us > self.ramp_end_time_us + 1e-9:
            raise ValueError(
                f"ADC sampling ends at {window_us:.2f} µs (adcStartTime {self.adc_start_time_us} + "
                f"{self.num_adc_samples} samples at {self.dig_out_sample_rate_ksps} ksps), after the ramp ends "
                f"at rampEndTime {self.ramp_end_time_us} µs"
            )
        return self


class ChirpCfg(BaseModel):
    """chirpCfg: chirps start..end use a profile and one transmit mask (8 fields)."""

    model_config = _MODEL

    start_index: int = Field(ge=0, description="first chirp index this line defines")
    end_index: int = Field(ge=0, description="last chirp index this line defines (inclusive)")
    profile_id: int = Field(0, ge=0, description="profileCfg id these chirps use")
    start_freq_var_mhz: float = Field(0.0, description="start frequency variation, MHz")
    slope_var_khz_per_us: float = Field(0.0, description="slope variation, kHz/µs")
    idle_var_us: float = Field(0.0, description="idle time variation, µs")
    adc_start_var_us: float = Field(0.0, description="ADC start time variation, µs")
    tx_enable_mask: int = Field(ge=0, le=7, description="transmitters of these chirps: 1 → Tx0, 2 → Tx1, 4 → Tx2")

    @model_validator(mode="after")
    def _ordered(self) -> ChirpCfg:
        if self.end_index < self.start_index:
            raise ValueError(f"chirp end index {self.end_index} is before start index {self.start_index}")
        return self


def _default_chirps() -> tuple[ChirpCfg, ...]:
    # TI's 3-Tx xWR14xx order: Tx0, Tx2 (the 8-element azimuth row), then Tx1 (elevation).
    return tuple(ChirpCfg(start_index=i, end_index=i, tx_enable_mask=m) for i, m in enumerate((1, 4, 2)))


class FrameCfg(BaseModel):
    """frameCfg: the chirps of one loop, the loops per frame and the frame period (7 fields)."""

    model_config = _MODEL

    chirp_start: int = Field(0, ge=0, description="first chirp index of a loop")
    chirp_end: int = Field(2, ge=0, description="last chirp index of a loop (inclusive)")
    num_loops: int = Field(128, ge=1, description="loops per frame: the Doppler FFT length")
    num_frames: int = Field(0, ge=0, description="frames to send; 0 is endless")
    frame_periodicity_ms: float = Field(100.0, gt=0, description="frame period, ms")
    trigger_select: int = Field(1, description="1 software trigger, 2 hardware trigger")
    trigger_delay_ms: float = Field(0.0, ge=0, description="frame trigger delay, ms")

    @model_validator(mode="after")
    def _ordered(self) -> FrameCfg:
        if self.chirp_end < self.chirp_start:
            raise ValueError(f"chirpEnd {self.chirp_end} is before chirpStart {self.chirp_start}")
        return self


class ChannelCfg(BaseModel):
    """channelCfg: enabled receivers and transmitters (3 fields)."""

    model_config = _MODEL

    rx_mask: int = Field(15, ge=1, le=15, description="enabled receivers, bit i → Rx i")
    tx_mask: int = Field(7, ge=1, le=7, description="enabled transmitters, bit i → Tx i")
    cascading: int = Field(0, description="0: single chip")


class AdcCfg(BaseModel):
    """adcCfg: ADC bits and output format (2 fields)."""

    model_config = _MODEL

    num_adc_bits: int = Field(2, ge=0, le=2, description="0: 12, 1: 14, 2: 16 bits")
    adc_output_fmt: int = Field(1, ge=0, le=2, description="0 real, 1 complex 1x, 2 complex 2x (image band)")


class CfarCfg(BaseModel):
    """cfarCfg: one CFAR pass (range or Doppler direction); see the module table for the layouts."""

    model_config = _MODEL

    sub_frame_idx: int | None = Field(None, description="subframe (xWR16xx/18xx, SDK 3.x); -1 all; None on xWR14xx")
    proc_direction: int = Field(0, ge=0, le=1, description="0 range direction, 1 Doppler direction")
    average_mode: int = Field(2, ge=0, le=3, description="0 CA, 1 CAGO, 2 CASO (3 OS on HWA 2.0)")
    win_len: int = Field(8, ge=0, description="noise averaging window length (cells, one side)")
    guard_len: int = Field(4, ge=0, description="guard cells (one side)")
    noise_div_shift: int = Field(3, ge=0, description="noise sum divided by 2^shift")
    cyclic_mode: int = Field(0, ge=0, le=1, description="1: the window wraps around")
    threshold_scale: float = Field(1280.0, ge=0, description="threshold as written (units depend on the layout)")
    peak_grouping_en: int | None = Field(None, description="SDK 3.x only: CFAR peak grouping on/off")

    @property
    def threshold_db(self) -> float:
        """The threshold in dB.

        SDK 3.x (9 fields) writes dB. The older layouts compare the log2
        detection matrix in Q9 (TI's visualizer writes dB·512/6, so 1280
        is short_range_3D.cfg's "15 dB"): dB = scale·6/512. For the 8-field
        xWR16xx SDK 2.x layout the same conversion is assumed; whether its
        non-coherent sum over antennas adds a factor has not been checked.
        """
        if self.peak_grouping_en is not None:
            return float(self.threshold_scale)
        return float(self.threshold_scale) * 6.0 / 512.0


class PeakGroupingCfg(BaseModel):
    """peakGrouping: report only local maxima of neighbouring detections (5 or 6 fields)."""

    model_config = _MODEL

    sub_frame_idx: int | None = Field(None, description="subframe (xWR16xx/18xx); None on xWR14xx")
    scheme: int = Field(1, ge=1, le=2, description="1 detection-matrix neighbours, 2 CFAR-detected neighbours")
    range_dim: bool = Field(True, description="group in the range direction")
    doppler_dim: bool = Field(True, description="group in the Doppler direction")
    start_range_index: int = Field(1, ge=0, description="first range bin reported")
    end_range_index: int = Field(254, ge=0, description="last range bin reported")


class MultiObjBeamFormingCfg(BaseModel):
    """multiObjBeamForming: report a second azimuth peak above threshold × the highest (2 or 3 fields)."""

    model_config = _MODEL

    sub_frame_idx: int | None = Field(None, description="subframe (xWR16xx/18xx, SDK 3.x); None on xWR14xx")
    enabled: bool = Field(True, description="look for a second object in the same range-Doppler cell")
    threshold: float = Field(0.5, gt=0, le=1, description="second peak must exceed this fraction of the first")


@dataclass(frozen=True, eq=False)
class VirtualArray:
    """The MIMO virtual array of a TDM config: one entry per virtual channel.

    Channels are ordered tx-major in chirp order, then rx:
    channel = chirp_slot·num_rx + rx_slot (the order of the samples in the
    radar cube). Positions are in λ/2 units (IWR1443 geometry, TX_OFFSETS).

    Phase convention (shared by the simulator, the raw chain and onchip.py):
    the radar frame is TI's, x right, y boresight, z up. A target in unit
    direction u = (ux, uy, uz) gives the channel at (azimuth a, elevation e)
    the phase exp(+j·π·(a·ux + e·uz)). A numpy FFT over the azimuth row then
    peaks at bin k with w_x = 2πk/N = π·ux, and x = R·w_x/π (radar paper,
    eq. 4). The elevated row sits over azimuth 2..5, so with P1 the
    azimuth-row FFT and P2 the elevated-row FFT at that bin,
    P1·conj(P2)·exp(+2j·w_x) = |·|·exp(−j·π·uz): w_z = −angle(·) = π·uz and
    z = R·w_z/π (eqs. 3 and 5; tests/test_radar_onchip.py verifies it).
    """

    azimuth: np.ndarray  # int, λ/2 units along x
    elevation: np.ndarray  # int, λ/2 units along z (0 for the main row)
    azimuth_channels: np.ndarray  # the elevation-0 channels, sorted by azimuth
    elevation_channels: np.ndarray  # the elevated channels, sorted by azimuth (empty with no elevation Tx)

    @staticmethod
    def from_tx_rx(chirp_tx: tuple[int, ...], rx: tuple[int, ...]) -> VirtualArray:
        """The array that transmitters `chirp_tx` (in chirp order) and receivers `rx` make."""
        tx_az = np.array([TX_OFFSETS[t][0] for t in chirp_tx], dtype=np.int64)
        tx_el = np.array([TX_OFFSETS[t][1] for t in chirp_tx], dtype=np.int64)
        rx_az = np.array([RX_AZIMUTH[r] for r in rx], dtype=np.int64)
        azimuth = (tx_az[:, None] + rx_az[None, :]).ravel()
        elevation = np.repeat(tx_el, len(rx_az))
        main = np.flatnonzero(elevation == 0)
        high = np.flatnonzero(elevation == 1)
        return VirtualArray(
            azimuth=azimuth,
            elevation=elevation,
            azimuth_channels=main[np.argsort(azimuth[main], kind="stable")],
            elevation_channels=high[np.argsort(azimuth[high], kind="stable")],
        )

    def __len__(self) -> int:
        return len(self.azimuth)


class RadarConfig(BaseModel):
    """A TI mmWave demo configuration and what follows from it.

    The defaults are a working IWR1443 setup: the thesis's Table 1 profile
    (77 GHz, 256 complex samples at 5 Msps, 65.998 MHz/µs → 4.4 cm range
    bins), 3 Tx in TI's order (Tx0, Tx2, Tx1: 8 azimuth + 4 elevation
    channels) and 128 loops.
    """

    model_config = _MODEL

    profile: ProfileCfg = Field(default_factory=ProfileCfg, description="profileCfg")
    chirps: tuple[ChirpCfg, ...] = Field(default_factory=_default_chirps, description="chirpCfg lines")
    frame: FrameCfg = Field(default_factory=FrameCfg, description="frameCfg")
    channel: ChannelCfg = Field(default_factory=ChannelCfg, description="channelCfg")
    adc: AdcCfg = Field(default_factory=AdcCfg, description="adcCfg")
    cfar: tuple[CfarCfg, ...] = Field(
        default_factory=lambda: (CfarCfg(),), description="cfarCfg lines (one per direction when given twice)"
    )
    peak_grouping: PeakGroupingCfg = Field(default_factory=PeakGroupingCfg, description="peakGrouping")
    multi_object_beamforming: MultiObjBeamFormingCfg = Field(
        default_factory=MultiObjBeamFormingCfg, description="multiObjBeamForming"
    )
    clutter_removal: bool = Field(False, description="clutterRemoval: subtract the mean over chirps")
    other_commands: tuple[str, ...] = Field((), description="commands kept as text and ignored")

    @model_validator(mode="after")
    def _consistent(self) -> RadarConfig:
        problem = _inconsistency(self)
        if problem is not None:
            raise ValueError(problem[2])
        return self

    # --- the profile in SI units -------------------------------------------------------------
    @property
    def start_frequency_hz(self) -> float:
        return self.profile.start_frequency_ghz * 1e9

    @property
    def slope_hz_per_s(self) -> float:
        return self.profile.freq_slope_mhz_per_us * 1e12

    @property
    def sample_rate_hz(self) -> float:
        return self.profile.dig_out_sample_rate_ksps * 1e3

    @property
    def num_samples(self) -> int:
        """ADC samples per chirp."""
        return self.profile.num_adc_samples

    @property
    def complex_sampling(self) -> bool:
        """adcCfg adcOutputFmt 1 or 2 (complex) rather than 0 (real)."""
        return self.adc.adc_output_fmt != 0

    @property
    def adc_bits(self) -> int:
        """Bits per ADC sample (adcCfg numADCBits 0, 1, 2 → 12, 14, 16)."""
        return ADC_BITS[self.adc.num_adc_bits]

    @property
    def num_range_bins(self) -> int:
        """Range FFT bins kept: all of them for complex samples, the positive half for real ones."""
        return self.num_samples if self.complex_sampling else self.num_samples // 2

    @property
    def range_resolution_m(self) -> float:
        """c·fs / (2·S·N): the range bin (thesis §4.2.1; Table 1's 4.4 cm; TI's visualizer, the same).

        Real sampling keeps half the bins but the same bin width.
        """
        return SPEED_OF_LIGHT * self.sample_rate_hz / (2.0 * self.slope_hz_per_s * self.num_samples)

    @property
    def max_range_m(self) -> float:
        """The IF bandwidth limit: fs·c/(2S) for complex sampling, fs·c/(4S) for real.

        TI's visualizer reports 0.9·fs·c/(2S) (a 10 % margin for the IF
        filter roll-off) whatever the sampling; for short_range_3D.cfg that
        is 5.02 m against 5.58 m here.
        """
        divisor = 2.0 if self.complex_sampling else 4.0
        return self.sample_rate_hz * SPEED_OF_LIGHT / (divisor * self.slope_hz_per_s)

    @property
    def range_fft_size(self) -> int:
        """TI's range FFT length: the samples rounded up to a power of two (the firmware zero-pads)."""
        return 1 << max(0, (self.num_samples - 1).bit_length())

    @property
    def range_bin_m(self) -> float:
        """Metres per range-FFT index, c·fs/(2·S·range_fft_size): what the firmware's rangeIdx counts.

        It equals range_resolution_m only when the samples are a power of
        two: 1443config.cfg's 240 samples make 256-point FFT bins of 4.09 cm
        against a 4.36 cm resolution (the shared recordings' |xyz| confirm
        the 4.09 cm, tests/test_radar_uart.py).
        """
        return SPEED_OF_LIGHT * self.sample_rate_hz / (2.0 * self.slope_hz_per_s * self.range_fft_size)

    @property
    def wavelength_m(self) -> float:
        """c / the centre frequency, start + S·(adcStart + rampEnd)/2.

        TI's visualizer uses the start frequency: at 77 GHz and 70 MHz/µs
        over 7..57 µs (short_range_3D.cfg) its λ is 2.9 % longer, and so are
        its velocity figures.
        """
        centre_s = (self.profile.adc_start_time_us + self.profile.ramp_end_time_us) * 0.5e-6
        return SPEED_OF_LIGHT / (self.start_frequency_hz + self.slope_hz_per_s * centre_s)

    # --- the frame -----------------------------------------------------------------------------
    @property
    def chirp_tx(self) -> tuple[int, ...]:
        """Transmitter index of each chirp of one loop, in frame order (chirpStart..chirpEnd)."""
        return tuple(
            _mask_bits(_chirp_at(self.chirps, i).tx_enable_mask)[0]
            for i in range(self.frame.chirp_start, self.frame.chirp_end + 1)
        )

    @property
    def rx(self) -> tuple[int, ...]:
        """Enabled receiver indices, ascending."""
        return _mask_bits(self.channel.rx_mask)

    @property
    def num_tx(self) -> int:
        return len(self.chirp_tx)

    @property
    def num_rx(self) -> int:
        return len(self.rx)

    @property
    def num_virtual(self) -> int:
        return self.num_tx * self.num_rx

    @property
    def num_loops(self) -> int:
        """frameCfg loops: the Doppler bins."""
        return self.frame.num_loops

    @property
    def num_chirps_per_frame(self) -> int:
        return self.num_loops * self.num_tx

    @property
    def chirp_repeat_s(self) -> float:
        """Time between two chirps of the same Tx: num_tx·(idle + rampEnd)."""
        return self.num_tx * (self.profile.idle_time_us + self.profile.ramp_end_time_us) * 1e-6

    @property
    def velocity_resolution_mps(self) -> float:
        """λ / (2·num_loops·chirp_repeat): the Doppler bin (λ at the centre frequency, see wavelength_m)."""
        return self.wavelength_m / (2.0 * self.num_loops * self.chirp_repeat_s)

    @property
    def doppler_fft_size(self) -> int:
        """TI's Doppler FFT length: the loops rounded up to a power of two."""
        return 1 << max(0, (self.num_loops - 1).bit_length())

    @property
    def doppler_bin_mps(self) -> float:
        """m/s per Doppler-FFT index, λ/(2·doppler_fft_size·chirp_repeat): what the firmware's dopplerIdx counts."""
        return self.wavelength_m / (2.0 * self.doppler_fft_size * self.chirp_repeat_s)

    @property
    def max_velocity_mps(self) -> float:
        """λ / (4·chirp_repeat): the unambiguous radial speed, ±."""
        return self.wavelength_m / (4.0 * self.chirp_repeat_s)

    @property
    def frame_period_s(self) -> float:
        return self.frame.frame_periodicity_ms * 1e-3

    # --- angles --------------------------------------------------------------------------------
    @property
    def virtual_array(self) -> VirtualArray:
        return VirtualArray.from_tx_rx(self.chirp_tx, self.rx)

    @property
    def azimuth_resolution_rad(self) -> float:
        """2/N with N the azimuth row's length (thesis §3.2: 2/8 rad ≈ 14.3° for the 8-channel row)."""
        return 2.0 / len(self.virtual_array.azimuth_channels)

    @property
    def elevation_resolution_rad(self) -> float:
        """2/N with N the channels aligned in elevation (thesis §3.2); inf when no transmitter is elevated.

        The IWR1443 has two elevation positions (the main row and the row
        one λ/2 up), so 2/2 rad ≈ 57.3°, the thesis's figure.
        """
        n = len(np.unique(self.virtual_array.elevation))
        return 2.0 / n if n > 1 else float("inf")

    @property
    def cfar_threshold_db(self) -> float:
        """The first (range-direction) cfarCfg threshold in dB; see CfarCfg.threshold_db."""
        return self.cfar[0].threshold_db


# --- consistency -------------------------------------------------------------------------------


def _mask_bits(mask: int) -> tuple[int, ...]:
    return tuple(i for i in range(mask.bit_length()) if mask >> i & 1)


def _chirp_at(chirps: tuple[ChirpCfg, ...], index: int) -> ChirpCfg:
    for chirp in chirps:
        if chirp.start_index <= index <= chirp.end_index:
            return chirp
    raise KeyError(index)


def _inconsistency(cfg: RadarConfig) -> tuple[str, int, str] | None:
    """The first contradiction between commands as (command, which occurrence, message), or None."""
    for i, chirp in enumerate(cfg.chirps):
        if chirp.profile_id != cfg.profile.profile_id:
            return (
                "chirpCfg",
                i,
                (
                    f"chirps {chirp.start_index}..{chirp.end_index} use profile {chirp.profile_id}, "
                    f"but the only profileCfg is profile {cfg.profile.profile_id}"
                ),
            )
        stray = chirp.tx_enable_mask & ~cfg.channel.tx_mask
        if stray:
            return (
                "chirpCfg",
                i,
                (
                    f"chirps {chirp.start_index}..{chirp.end_index} transmit on Tx mask "
                    f"{chirp.tx_enable_mask}, but channelCfg enables only Tx mask {cfg.channel.tx_mask}"
                ),
            )
        for j in range(i):
            other = cfg.chirps[j]
            if chirp.start_index <= other.end_index and other.start_index <= chirp.end_index:
                return (
                    "chirpCfg",
                    i,
                    (
                        f"chirps {chirp.start_index}..{chirp.end_index} overlap chirps "
                        f"{other.start_index}..{other.end_index} of an earlier chirpCfg"
                    ),
                )
    seen: dict[int, int] = {}
    for index in range(cfg.frame.chirp_start, cfg.frame.chirp_end + 1):
        try:
            chirp = _chirp_at(cfg.chirps, index)
        except KeyError:
            return (
                "frameCfg",
                0,
                (
                    f"frame uses chirps {cfg.frame.chirp_start}..{cfg.frame.chirp_end}, "
                    f"but no chirpCfg defines chirp {index}"
                ),
            )
        bits = _mask_bits(chirp.tx_enable_mask)
        if len(bits) != 1:
            return (
                "chirpCfg",
                cfg.chirps.index(chirp),
                (
                    f"chirp {index} has Tx mask {chirp.tx_enable_mask}; "
                    "time-division MIMO needs exactly one transmitter per chirp (BPM is not supported)"
                ),
            )
        if bits[0] in seen:
            return (
                "frameCfg",
                0,
                (
                    f"chirps {seen[bits[0]]} and {index} both transmit on Tx{bits[0]}; "
                    "each transmitter may appear once per loop"
                ),
            )
        seen[bits[0]] = index
    azimuth = VirtualArray.from_tx_rx(tuple(seen), _mask_bits(cfg.channel.rx_mask))
    if len(azimuth.azimuth_channels) == 0:
        return "frameCfg", 0, "no chirp of the frame uses an azimuth transmitter (Tx0 or Tx2)"
    chirp_us = cfg.profile.idle_time_us + cfg.profile.ramp_end_time_us
    active_ms = cfg.frame.num_loops * len(seen) * chirp_us * 1e-3
    if active_ms > cfg.frame.frame_periodicity_ms:
        return (
            "frameCfg",
            0,
            (
                f"{cfg.frame.num_loops} loops × {len(seen)} chirps × {chirp_us:g} µs = "
                f"{active_ms:.3f} ms of chirps do not fit the {cfg.frame.frame_periodicity_ms:g} ms frame period"
            ),
        )
    return None


# --- parsing -----------------------------------------------------------------------------------

_TABLES: dict[str, dict[int, tuple[str, ...]]] = {
    "profileCfg": {14: tuple(ProfileCfg.model_fields)},
    "chirpCfg": {8: tuple(ChirpCfg.model_fields)},
    "frameCfg": {7: tuple(FrameCfg.model_fields)},
    "channelCfg": {3: tuple(ChannelCfg.model_fields)},
    "adcCfg": {2: tuple(AdcCfg.model_fields)},
    "cfarCfg": {
        7: (
            "proc_direction",
            "average_mode",
            "win_len",
            "guard_len",
            "noise_div_shift",
            "cyclic_mode",
            "threshold_scale",
        ),
        8: (
            "sub_frame_idx",
            "proc_direction",
            "average_mode",
            "win_len",
            "guard_len",
            "noise_div_shift",
            "cyclic_mode",
            "threshold_scale",
        ),
        9: (
            "sub_frame_idx",
            "proc_direction",
            "average_mode",
            "win_len",
            "guard_len",
            "noise_div_shift",
            "cyclic_mode",
            "threshold_scale",
            "peak_grouping_en",
        ),
    },
    "peakGrouping": {
        5: ("scheme", "range_dim", "doppler_dim", "start_range_index", "end_range_index"),
        6: ("sub_frame_idx", "scheme", "range_dim", "doppler_dim", "start_range_index", "end_range_index"),
    },
    "multiObjBeamForming": {2: ("enabled", "threshold"), 3: ("sub_frame_idx", "enabled", "threshold")},
    "clutterRemoval": {1: ("enabled",), 2: ("sub_frame_idx", "enabled")},
}
_MODELS: dict[str, type[BaseModel]] = {
    "profileCfg": ProfileCfg,
    "chirpCfg": ChirpCfg,
    "frameCfg": FrameCfg,
    "channelCfg": ChannelCfg,
    "adcCfg": AdcCfg,
    "cfarCfg": CfarCfg,
    "peakGrouping": PeakGroupingCfg,
    "multiObjBeamForming": MultiObjBeamFormingCfg,
}
_REQUIRED = ("profileCfg", "chirpCfg", "frameCfg", "channelCfg", "adcCfg")
_REPEATABLE = ("chirpCfg", "cfarCfg")


def _number(token: str) -> int | float:
    value = float(token)  # ValueError names the token
    return int(value) if value.is_integer() and "." not in token and "e" not in token.lower() else value


def parse_cfg(text: str, source: str = "<cfg>") -> RadarConfig:
    """Parse the text of a TI demo .cfg into a RadarConfig.

    Raises RadarConfigError naming `source`, the line number and the command
    for a malformed line, a field count no SDK uses, a missing required
    command, or commands that contradict each other (a chirp on an undefined
    profile, frame chirps no chirpCfg covers, a Tx mask channelCfg does not
    enable, ADC sampling past the ramp's end, ...).
    """
    found: dict[str, list[tuple[int, BaseModel | bool]]] = {}
    others: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("%", 1)[0].strip()
        if not line:
            continue
        command, *tokens = line.split()
        where = f"{source} line {number} ({command})"
        if command not in _TABLES:
            others.append(line)
            continue
        layouts = _TABLES[command]
        if len(tokens) not in layouts:
            expected = " or ".join(str(n) for n in sorted(layouts))
            raise RadarConfigError(f"{where}: {len(tokens)} fields, expected {expected}")
        try:
            values = dict(zip(layouts[len(tokens)], (_number(t) for t in tokens), strict=True))
        except ValueError as exc:
            raise RadarConfigError(f"{where}: not a number ({exc})") from None
        if command == "clutterRemoval":
            item: BaseModel | bool = bool(values["enabled"])
        else:
            try:
                item = _MODELS[command].model_validate(values)
            except ValidationError as exc:
                raise RadarConfigError(f"{where}: {describe(exc, first_only=True)}") from None
        if found.get(command) and command not in _REPEATABLE:
            raise RadarConfigError(f"{where}: {command} was already given on line {found[command][0][0]}")
        found.setdefault(command, []).append((number, item))
    missing = [c for c in _REQUIRED if c not in found]
    if missing:
        raise RadarConfigError(f"{source}: no {', '.join(missing)} line")

    fields: dict[str, object] = {
        "profile": found["profileCfg"][0][1],
        "chirps": tuple(item for _, item in found["chirpCfg"]),
        "frame": found["frameCfg"][0][1],
        "channel": found["channelCfg"][0][1],
        "adc": found["adcCfg"][0][1],
        "other_commands": tuple(others),
    }
    optional = {
        "cfarCfg": "cfar",
        "peakGrouping": "peak_grouping",
        "multiObjBeamForming": "multi_object_beamforming",
        "clutterRemoval": "clutter_removal",
    }
    for command, name in optional.items():
        if command in found:
            items = [item for _, item in found[command]]
            fields[name] = tuple(items) if command == "cfarCfg" else items[0]
    problem = _inconsistency(RadarConfig.model_construct(**fields))
    if problem is not None:
        command, occurrence, message = problem
        line = found[command][occurrence][0]
        raise RadarConfigError(f"{source} line {line} ({command}): {message}")
    return RadarConfig(**fields)


def read_cfg(path: str | Path) -> RadarConfig:
    """Read and parse a .cfg file; RadarConfigError names the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise RadarConfigError(f"cannot read radar config {path}: {exc.strerror}") from None
    return parse_cfg(text, source=str(path))
