"""On-chip direction of arrival: the radar terrain paper's eqs. (1)–(6), vectorised.

For firmware that reports, per detected range-Doppler cell, the range index
and the antenna FFT values rather than x, y, z (radar-terrain-mapping,
§3.2–3.3, following TI's xWR14xx demo):

    R   = k_r · c·f_s / (2·S·N_range)            (1)  S the chirp slope
    w_x = 2π·k / N                               (2)  k the signed azimuth FFT peak
    w_z = −angle(P1 · conj(P2) · exp(+2j·w_x))   (3)
    x   = R · w_x / π                            (4)
    z   = R · w_z / π                            (5)
    y   = sqrt(R² − x² − z²)                     (6)

Eq. (1) as printed divides by f_c, but its text and Table 1 make f_c the
frequency slope (Hz/s): that is what is used. Eq. (3) as printed has
exp(−2j·w_x); the geometry needs exp(+2j·w_x), the sign issue 5 cites from
TI's xWR14xx code: the elevated row starts 2 (λ/2) to the right of the
azimuth row's start, and its extra phase 2·w_x must be taken back out. The leading minus follows from the
phase convention of config.VirtualArray (exp(+j·π·(a·ux + e·uz))), under
which P1·conj(P2)·exp(+2j·w_x) has phase −π·uz. tests/test_radar_onchip.py
shows both on a synthetic array, and that the printed sign is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.radar.config import SPEED_OF_LIGHT, RadarConfig, VirtualArray

AZIMUTH_FFT_SIZE = 64  # TI's xWR14xx demo zero-pads the azimuth FFT to 64
ELEVATION_OFFSET = 2  # λ/2 units from the azimuth row's first element to the elevated row's (IWR1443)


class OnChipError(ValueError):
    """Inputs to eqs. (1)–(6) that do not fit together (shapes, sizes, missing radar parameters)."""


@dataclass(frozen=True, eq=False)
class OnChipPoints:
    """Eqs. (1)–(6) per detection; `clipped` marks points where R² − x² − z² < 0 was set to y = 0."""

    xyz: np.ndarray  # (N, 3) m, radar frame: x right, y boresight, z up
    range_m: np.ndarray  # (N,) eq. (1)
    w_x: np.ndarray  # (N,) rad, eq. (2)
    w_z: np.ndarray  # (N,) rad, eq. (3)
    clipped: np.ndarray  # (N,) bool

    @property
    def num_clipped(self) -> int:
        return int(self.clipped.sum())


def signed_bin(k: np.ndarray, n: int) -> np.ndarray:
    """FFT bin index in [−n/2, n/2): bins past the middle are negative angles."""
    k = np.asarray(k, dtype=np.int64)
    return (k + n // 2) % n - n // 2


def onchip_xyz(
    range_index: np.ndarray,
    azimuth_index: np.ndarray,
    p1: np.ndarray,
    p2: np.ndarray | None,
    config: RadarConfig | None = None,
    *,
    sample_rate_hz: float | None = None,
    slope_hz_per_s: float | None = None,
    range_fft_size: int | None = None,
    azimuth_fft_size: int = AZIMUTH_FFT_SIZE,
    elevation_offset: int = ELEVATION_OFFSET,
    elevation_phase_sign: int = +1,
) -> OnChipPoints:
    """x, y, z of detections by the radar paper's eqs. (1)–(6).

    range_index k_r and azimuth_index k (signed or 0..N−1; from the
    log-magnitude azimuth FFT of size `azimuth_fft_size`) are per detection;
    p1 and p2 are the complex azimuth-row and elevation-row FFT values at
    that bin (p2 None: no elevation row, z = 0). The range scale comes from
    `config` (its range FFT size, c·fs/(2·S·N), RadarConfig.range_bin_m) or
    from explicit sample_rate_hz, slope_hz_per_s and range_fft_size, which
    override it. `elevation_phase_sign` −1 evaluates eq. (3) as printed in
    the paper, exp(−2j·w_x) (wrong; kept to show it).
    """
    fs = sample_rate_hz if sample_rate_hz is not None else (config.sample_rate_hz if config else None)
    slope = slope_hz_per_s if slope_hz_per_s is not None else (config.slope_hz_per_s if config else None)
    n_range = range_fft_size if range_fft_size is not None else (config.range_fft_size if config else None)
    if fs is None or slope is None or n_range is None:
        raise OnChipError("eq. (1) needs the sample rate, chirp slope and range FFT size: give a config or all three")
    if elevation_phase_sign not in (1, -1):
        raise OnChipError(f"elevation_phase_sign must be +1 or -1, got {elevation_phase_sign}")
    k_r = np.asarray(range_index, dtype=np.float64)
    k = signed_bin(azimuth_index, azimuth_fft_size)
    p1 = np.asarray(p1, dtype=np.complex128)
    shapes = {k_r.shape, k.shape, p1.shape} | ({np.shape(p2)} if p2 is not None else set())
    if len(shapes) != 1 or k_r.ndim != 1:
        raise OnChipError(
            f"range_index, azimuth_index, p1 and p2 must be 1-D of one length, got shapes {sorted(shapes)}"
        )

    r = k_r * SPEED_OF_LIGHT * fs / (2.0 * slope * n_range)  # (1)
    w_x = 2.0 * np.pi * k / azimuth_fft_size  # (2)
    if p2 is None:
        w_z = np.zeros_like(w_x)
    else:
        p2 = np.asarray(p2, dtype=np.complex128)
        w_z = -np.angle(p1 * np.conj(p2) * np.exp(elevation_phase_sign * 1j * elevation_offset * w_x))  # (3)
    x = r * w_x / np.pi  # (4)
    z = r * w_z / np.pi  # (5)
    y_sq = r**2 - x**2 - z**2
    clipped = y_sq < 0
    y = np.sqrt(np.where(clipped, 0.0, y_sq))  # (6)
    return OnChipPoints(np.stack([x, y, z], axis=1), r, w_x, w_z, clipped)


def antenna_ffts(
    channels: np.ndarray, array: VirtualArray, n_fft: int = AZIMUTH_FFT_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """k, P1, P2 of detections from their virtual-channel vectors, as TI's firmware computes them.

    channels is (M, num_virtual) complex, one range-Doppler cell per row, in
    VirtualArray order. The azimuth row and the elevated row are each placed
    at their azimuth positions (relative to the row's first element) in an
    `n_fft`-point zero-padded FFT; k is the peak of the azimuth row's
    magnitude (the log-magnitude peak), signed; P1 and P2 are both rows'
    FFTs at k. P2 is None when the array has no elevated row.
    """
    channels = np.asarray(channels, dtype=np.complex128)
    if channels.ndim != 2 or channels.shape[1] != len(array):
        raise OnChipError(f"channels must be (M, {len(array)}) for this array, got shape {channels.shape}")
    rows = np.arange(len(channels))
    p1_spectrum = _row_fft(channels, array, array.azimuth_channels, n_fft)
    k = np.argmax(np.abs(p1_spectrum), axis=1)
    p1 = p1_spectrum[rows, k]
    p2 = None
    if len(array.elevation_channels):
        p2 = _row_fft(channels, array, array.elevation_channels, n_fft)[rows, k]
    return signed_bin(k, n_fft), p1, p2


def _row_fft(channels: np.ndarray, array: VirtualArray, row: np.ndarray, n_fft: int) -> np.ndarray:
    positions = array.azimuth[row] - array.azimuth[row].min()
    if positions.max() >= n_fft:
        raise OnChipError(f"an FFT of {n_fft} points cannot hold an antenna row {positions.max() + 1} long")
    padded = np.zeros((len(channels), n_fft), dtype=np.complex128)
    padded[:, positions] = channels[:, row]
    return np.fft.fft(padded, axis=1)
