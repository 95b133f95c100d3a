"""Angle of arrival from the virtual array, and the step from (range, angles) to Cartesian points.

Conventions: TI's radar frame (x right, y boresight, z up) and the phase
convention of `config.VirtualArray`: a target in direction u gives the
channel at (azimuth a, elevation e), in λ/2 units, the phase
exp(+j·π·(a·ux + e·uz)). Spectra here are fftshifted, so bin i of an
N-point angle FFT is w = 2π·(i − N/2)/N and u = w/π ∈ [−1, 1).

Methods:

- Azimuth (thesis §4.2.4; radar paper eq. 2): a zero-padded FFT (default
  64) over the azimuth row at each detection; the peak bin gives w_x and
  ux = w_x/π. `range_azimuth_map` is the whole range-angle map for one
  Doppler row (thesis Fig. 5), for plotting.
- Elevation from the phase (radar paper eq. 3 with TI's xWR14xx sign): with
  P1 the azimuth-row FFT and P2 the elevated-row FFT at the peak bin, and
  the elevated row starting `offset` λ/2 along x from the azimuth row's
  start (2 on the IWR1443), w_z = −angle(P1·conj(P2)·exp(+j·offset·w_x)) and
  uz = w_z/π. The paper prints exp(−2j·w_x); with this convention that sign
  would leave 4·w_x in the phase (tests/test_radar_chain.py shows it).
- Multi-object beamforming (TI's multiObjBeamForming; thesis §6): the
  highest other local maximum of the azimuth power spectrum becomes a
  second point when its power exceeds `threshold` × the highest peak's.
- Beyond the seeds (the thesis's future work, §6): `azimuth_elevation_map`
  places all channels on their 2-D grid and takes a zero-padded 2-D FFT;
  `estimate_angles_azel` keeps the local maxima of that map that pass a
  CFAR along azimuth and exceed a fraction of the map's peak, so one
  range-Doppler cell can give several points. The CFAR runs along azimuth
  only: the IWR1443 has two elevation rows, whose lobe spans the whole
  elevation axis, so an elevation training window would hold the target.
- Cartesian (`to_cartesian`): the radar paper's eqs. 4–6 in TI's frame,
  x = R·ux, z = R·uz, y = √(R² − x² − z²); or the thesis's §4.2.5,
  X = r·sin(ele)·cos(azi), Y = r·sin(ele)·sin(azi), Z = r·cos(ele) + h. The
  thesis's figures put the radar at (0, 0, h) looking along +Y, so its "ele"
  is the polar angle from the vertical, 90° − TI's elevation, and its "azi"
  is measured from +X, 90° − TI's azimuth: the same axes as TI's frame,
  shifted up by the radar's height h.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.fft
from scipy.ndimage import maximum_filter

from agents.radar.cfar import cfar_1d
from agents.radar.config import VirtualArray

AxisConvention = Literal["ti", "thesis"]


class AngleError(ValueError):
    """Angle estimation cannot run: an array without an azimuth row, or a bad FFT size."""


@dataclass(frozen=True)
class AngleEstimates:
    """Directions found for a set of detections; one detection may give several.

    `source[i]` is the index of the detection that point i came from;
    ux, uz are direction cosines; `power` is the angle-spectrum peak power.
    """

    source: np.ndarray  # (M,) int64
    ux: np.ndarray  # (M,) float64
    uz: np.ndarray  # (M,) float64
    power: np.ndarray  # (M,) float64


# --------------------------------------------------------------------------- rows and spectra


def _row(vectors: np.ndarray, array: VirtualArray, channels: np.ndarray) -> tuple[np.ndarray, int]:
    """Channels placed at their azimuth positions (gaps zero): (n, length) and the row's first position."""
    positions = array.azimuth[channels]
    start = int(positions.min())
    row = np.zeros((vectors.shape[0], int(positions.max()) - start + 1), dtype=np.complex64)
    row[:, positions - start] = vectors[:, channels]
    return row, start


def _check_fft(fft_size: int, length: int, name: str) -> None:
    if fft_size < length:
        raise AngleError(f"{name} FFT size {fft_size} is shorter than the {length}-element row")


def azimuth_spectrum(vectors: np.ndarray, array: VirtualArray, fft_size: int = 64) -> np.ndarray:
    """(n, fft_size) fftshifted azimuth spectrum of each channel vector (n, num_virtual)."""
    if len(array.azimuth_channels) == 0:
        raise AngleError("the virtual array has no azimuth row")
    row, _ = _row(vectors, array, array.azimuth_channels)
    _check_fft(fft_size, row.shape[1], "azimuth")
    return scipy.fft.fftshift(scipy.fft.fft(row, n=fft_size, axis=-1), axes=-1)


def range_azimuth_map(
    doppler_cube: np.ndarray, doppler_row: int, array: VirtualArray, fft_size: int = 64
) -> np.ndarray:
    """(range bins, fft_size) azimuth power for one Doppler row of the (doppler, channel, range) cube (thesis Fig. 5)."""
    vectors = doppler_cube[doppler_row].T  # (range, channel)
    spectrum = azimuth_spectrum(vectors, array, fft_size)
    return (spectrum.real**2 + spectrum.imag**2).astype(np.float32)


def bin_to_u(bins: np.ndarray, fft_size: int) -> np.ndarray:
    """Direction cosine of an fftshifted angle bin: u = w/π = 2·(i − N/2)/N."""
    return 2.0 * (np.asarray(bins, dtype=np.float64) - fft_size // 2) / fft_size


# --------------------------------------------------------------------------- single peak, MOBF, elevation


def estimate_angles(
    vectors: np.ndarray,
    array: VirtualArray,
    *,
    fft_size: int = 64,
    mobf_threshold: float | None = None,
) -> AngleEstimates:
    """Azimuth peak (and a MOBF second peak) with elevation from the phase, for each channel vector.

    `vectors` is (n, num_virtual), already corrected for the TDM motion phase.
    `mobf_threshold` None reports one point per detection.
    """
    n = vectors.shape[0]
    p1_spectrum = azimuth_spectrum(vectors, array, fft_size)
    power = p1_spectrum.real**2 + p1_spectrum.imag**2
    rows = np.arange(n)
    first = np.argmax(power, axis=1)
    source, bins = rows, first
    if mobf_threshold is not None and n:
        peaks = (power > np.roll(power, 1, axis=1)) & (power >= np.roll(power, -1, axis=1))
        peaks[rows, first] = False
        candidate = np.where(peaks, power, -np.inf)
        second = np.argmax(candidate, axis=1)
        accept = candidate[rows, second] > mobf_threshold * power[rows, first]
        source = np.concatenate([rows, rows[accept]])
        bins = np.concatenate([first, second[accept]])
    ux = bin_to_u(bins, fft_size)
    uz = _elevation_from_phase(vectors[source], array, p1_spectrum[source, bins], ux, fft_size)
    return AngleEstimates(source=source.astype(np.int64), ux=ux, uz=uz, power=power[source, bins].astype(np.float64))


def _elevation_from_phase(vectors, array: VirtualArray, p1: np.ndarray, ux: np.ndarray, fft_size: int) -> np.ndarray:
    """uz from the radar paper's eq. 3 with TI's sign; zero when the array has no elevated row."""
    if len(array.elevation_channels) == 0 or len(vectors) == 0:
        return np.zeros(len(ux))
    row, start = _row(vectors, array, array.elevation_channels)
    offset = start - int(array.azimuth[array.azimuth_channels].min())
    w_x = np.pi * ux
    # P2 at the same (signed) bin as P1: a DFT of the short row at w_x, no FFT needed
    positions = np.arange(row.shape[1])
    p2 = np.sum(row * np.exp(-1j * w_x[:, None] * positions[None, :]), axis=1)
    w_z = -np.angle(p1 * np.conj(p2) * np.exp(1j * offset * w_x))
    return w_z / np.pi


# --------------------------------------------------------------------------- 2-D azimuth-elevation


def azimuth_elevation_map(
    vectors: np.ndarray, array: VirtualArray, *, azimuth_fft: int = 64, elevation_fft: int = 16
) -> np.ndarray:
    """(n, elevation_fft, azimuth_fft) power of the zero-padded 2-D FFT over the channel grid, fftshifted both ways."""
    az0, el0 = int(array.azimuth.min()), int(array.elevation.min())
    width = int(array.azimuth.max()) - az0 + 1
    height = int(array.elevation.max()) - el0 + 1
    _check_fft(azimuth_fft, width, "azimuth")
    _check_fft(elevation_fft, height, "elevation")
    grid = np.zeros((vectors.shape[0], height, width), dtype=np.complex64)
    grid[:, array.elevation - el0, array.azimuth - az0] = vectors
    spectrum = scipy.fft.fft2(grid, s=(elevation_fft, azimuth_fft), axes=(-2, -1))
    spectrum = scipy.fft.fftshift(spectrum, axes=(-2, -1))
    return (spectrum.real**2 + spectrum.imag**2).astype(np.float32)


def estimate_angles_azel(
    vectors: np.ndarray,
    array: VirtualArray,
    *,
    azimuth_fft: int = 64,
    elevation_fft: int = 16,
    guard: int = 6,
    training: int = 8,
    offset_db: float = 3.0,
    relative_threshold: float = 0.5,
) -> AngleEstimates:
    """Every local maximum of the az-el map that passes a CA-CFAR along azimuth and ≥ relative_threshold × the map's peak."""
    n = vectors.shape[0]
    if n == 0:
        empty = np.empty(0)
        return AngleEstimates(np.empty(0, dtype=np.int64), empty, empty, empty)
    power = azimuth_elevation_map(vectors, array, azimuth_fft=azimuth_fft, elevation_fft=elevation_fft)
    local_max = power >= maximum_filter(power, size=(1, 3, 3), mode="wrap")
    cfar = cfar_1d(power, guard=guard, training=training, offset_db=offset_db, edge="wrap", axis=-1)
    strong = power >= relative_threshold * power.max(axis=(1, 2), keepdims=True)
    source, el_bin, az_bin = np.nonzero(local_max & cfar.detections & strong)
    return AngleEstimates(
        source=source.astype(np.int64),
        ux=bin_to_u(az_bin, azimuth_fft),
        uz=bin_to_u(el_bin, elevation_fft),
        power=power[source, el_bin, az_bin].astype(np.float64),
    )


# --------------------------------------------------------------------------- Cartesian


def to_cartesian(
    range_m: np.ndarray,
    ux: np.ndarray,
    uz: np.ndarray,
    *,
    convention: AxisConvention = "ti",
    height_m: float = 0.0,
) -> np.ndarray:
    """(M, 3) points from range and direction cosines.

    "ti" (default): the radar paper's eqs. 4–6 in TI's sensor frame,
    x = R·ux, z = R·uz, y = √(R² − x² − z²) (clipped at 0 when noise pushes
    ux² + uz² past 1), plus `height_m` on z (0: the radar at the origin).
    "thesis": §4.2.5's spherical formulas with azi from +X and ele from
    the vertical, Z = r·cos(ele) + h; the same axes as "ti".
    """
    r = np.asarray(range_m, dtype=np.float64)
    ux = np.asarray(ux, dtype=np.float64)
    uz = np.asarray(uz, dtype=np.float64)
    if convention == "ti":
        x, z = r * ux, r * uz
        y = np.sqrt(np.maximum(r * r - x * x - z * z, 0.0))
        return np.column_stack([x, y, z + height_m])
    if convention == "thesis":
        uz_c = np.clip(uz, -1.0, 1.0)
        ele = np.arccos(uz_c)  # polar angle from the vertical
        uy = np.sqrt(np.maximum(1.0 - ux * ux - uz_c * uz_c, 0.0))
        azi = np.arctan2(uy, ux)  # from +X towards +Y (boresight)
        return np.column_stack(
            [
                r * np.sin(ele) * np.cos(azi),
                r * np.sin(ele) * np.sin(azi),
                r * np.cos(ele) + height_m,
            ]
        )
    raise AngleError(f"unknown axis convention {convention!r}; use 'ti' or 'thesis'")
