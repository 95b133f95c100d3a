"""The raw-ADC cube and its FFT stages: range FFT, clutter removal, Doppler FFT, integration, peak grouping.

These are the thesis's pre-processing steps (fmcw-raw-point-cloud, §4.2.1
range map, §4.2.2 range-Doppler map) and the radar paper's on-chip chain
(radar-terrain-mapping, §3.2: 1st and 2nd FFT, CFAR, peak grouping), on the
host, vectorised over the whole cube.

Cube conventions (shared by `simulate`, `dca1000`, `chain` and `angles`):

- ADC frame, as `dca1000.read_dca1000` returns one: (num_chirps_per_frame,
  num_rx, num_samples) complex64, chirps in time order, loop-major then the
  chirp slot of the loop (chirpStart..chirpEnd). With real sampling the
  imaginary part is zero.
- `virtual_cube(frame, config)`: (num_loops, num_virtual, num_samples), a
  reshape without copying. Virtual channel = chirp_slot·num_rx + rx, the
  order of `config.virtual_array` (TDM MIMO: the chirp slot says which Tx).
- `range_fft`: FFT along samples → (num_loops, num_virtual, num_range_bins)
  complex64. Window Hann by default (any name `scipy.signal.get_window`
  knows, or "rect"); real sampling uses an rfft and keeps the positive half,
  num_samples // 2 bins. Bin k is range k·range_resolution_m.
- `remove_static_clutter`: subtract the mean over loops, per channel and
  range bin (TI's clutterRemoval: the zero-Doppler component).
- `doppler_fft`: FFT along loops with fftshift → (num_doppler, num_virtual,
  num_range_bins); row num_loops // 2 is zero velocity, row d is velocity
  (d − num_loops//2)·velocity_resolution_mps, positive away from the radar.
  Window Hann by default: a rectangular window's −13 dB sidelobes, along a
  Doppler axis that a range-only CFAR never compares, pass as ghost points
  at a strong target's range with the wrong velocity; Hann's are −31 dB and
  fall off fast.
- `integrate`: non-coherent integration over channels → the range-Doppler
  map (num_doppler, num_range_bins) float32: Σ|X|² ("power"), or TI's
  detection matrix Σ log2|X| ("log2").

Time-division MIMO: the chirp of slot s starts s·T_chirp after slot 0, so
a moving target adds a Doppler phase 2π·f_d·s·T_chirp between the Tx slots
that looks like an angle. `tdm_phase_correction` removes it for a
detection's Doppler, which `interpolated_doppler_rows` estimates to a
fraction of a bin (the whole bin leaves up to half a bin's phase: about a
degree of elevation at 32 loops). It is only as good as that estimate, and
assumes the velocity lies inside the unambiguous interval (a target that
aliased past ±v_max gets the wrong slot phases). The chain applies it to
the channel vectors of its detections before the angle FFTs.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import numpy as np
import scipy.fft
from scipy.signal import get_window

from agents.radar.config import RadarConfig

Integration = Literal["power", "log2"]


class CubeError(ValueError):
    """An ADC frame or cube does not have the shape the config implies."""


# --------------------------------------------------------------------------- the cube


def virtual_cube(frame: np.ndarray, config: RadarConfig) -> np.ndarray:
    """(chirps, rx, samples) → (loops, virtual channels, samples); channel = chirp_slot·num_rx + rx."""
    expected = (config.num_chirps_per_frame, config.num_rx, config.num_samples)
    if frame.shape != expected:
        raise CubeError(f"ADC frame has shape {frame.shape}, but the config gives (chirps, rx, samples) = {expected}")
    return frame.reshape(config.num_loops, config.num_virtual, config.num_samples)


@lru_cache(maxsize=32)
def window(name: str, length: int) -> np.ndarray:
    """A periodic (DFT-even) window as float32, computed once per (name, length); read-only."""
    if name in ("rect", "none", "boxcar"):
        values = np.ones(length, dtype=np.float32)
    else:
        try:
            values = get_window(name, length, fftbins=True).astype(np.float32)
        except ValueError as exc:
            raise CubeError(f"unknown window {name!r}: {exc}") from None
    values.setflags(write=False)
    return values


def range_fft(
    cube: np.ndarray,
    *,
    window_name: str = "hann",
    complex_sampling: bool = True,
    num_range_bins: int | None = None,
) -> np.ndarray:
    """Windowed FFT along the last axis (samples): thesis §4.2.1, radar paper's 1st FFT.

    Complex samples: a full FFT, the first `num_range_bins` (default all)
    bins kept. Real samples (the real part of `cube`): an rfft, keeping the
    positive half, num_samples // 2 bins. Returns a new array; `SpectrumPlan`
    does the same into buffers it reuses.
    """
    n = cube.shape[-1]
    w = window(window_name, n)
    if complex_sampling:
        keep = _range_bins_kept(n, n, num_range_bins)
        tapered = np.multiply(cube, w, out=np.empty(cube.shape, dtype=np.complex64))
        spectrum = _fft_in_place(tapered, axis=-1)
    else:
        keep = _range_bins_kept(n // 2, n // 2 + 1, num_range_bins)
        real = np.ascontiguousarray(cube.real if np.iscomplexobj(cube) else cube, dtype=np.float32)
        spectrum = scipy.fft.rfft(real * w, axis=-1, overwrite_x=True, workers=1)
    return spectrum[..., :keep].astype(np.complex64, copy=False)


def remove_static_clutter(spectrum: np.ndarray) -> np.ndarray:
    """Subtract the mean over loops (axis 0) per channel and range bin: TI's static clutter removal.

    Static returns have the same phase in every loop, so their mean is the
    zero-Doppler component; removing it clears the static scene (and a
    standing subject, as the thesis warns in §6).
    """
    return spectrum - spectrum.mean(axis=0, keepdims=True)


def doppler_fft(spectrum: np.ndarray, *, window_name: str = "hann") -> np.ndarray:
    """FFT along loops (axis 0), zero velocity at row num_loops // 2 (thesis §4.2.2); a new array.

    The fftshift is folded into the window (`shifted_doppler_window`), so
    the FFT's output comes out centred without a copy.
    """
    tapered = _taper_loops(
        spectrum, shifted_doppler_window(window_name, spectrum.shape[0]), np.empty(spectrum.shape, dtype=np.complex64)
    )
    return _fft_in_place(tapered, axis=0)


def integrate(cube: np.ndarray, *, mode: Integration = "power") -> np.ndarray:
    """Non-coherent integration over channels (axis 1) → (doppler, range) float32.

    "power": Σ|X|², a linear power map. "log2": Σ log2|X|, the detection
    matrix of TI's xWR14xx demo; one unit of it is 20·log10(2)/num_channels
    dB of the per-channel magnitude, see `log2_map_unit_db`.
    """
    out = np.empty((cube.shape[0], cube.shape[2]), dtype=np.float32)
    if mode == "power":
        return _power_sum(cube, out)
    if mode == "log2":
        return _log2_sum(cube, out, np.empty(cube.shape, dtype=np.float32))
    raise CubeError(f"unknown integration {mode!r}; use 'power' or 'log2'")


# --------------------------------------------------------------------------- the kernels

# |X| below this counts as this (log2 = −49.8): an all-zero channel stays finite. The old
# formulation floored |X|² at 1e-30; this is its square root.
_MAGNITUDE_FLOOR = np.float32(1e-15)


def shifted_doppler_window(name: str, length: int) -> np.ndarray:
    """The Doppler window times the modulation that centres the FFT: fftshift for free.

    x[n]·exp(+2πj·n·m/N) has the spectrum X[k − m]; with m = N // 2 that is
    exactly `fftshift(X)`. For even N the modulation is (−1)^n, so the window
    stays real (float32); for odd N it is complex64.
    """
    return _shifted_doppler_window(name, length)


@lru_cache(maxsize=32)
def _shifted_doppler_window(name: str, length: int) -> np.ndarray:
    w = window(name, length)
    if length % 2 == 0:
        values = np.where(np.arange(length) % 2 == 0, w, -w).astype(np.float32)
    else:
        values = (w * np.exp(2j * np.pi * np.arange(length) * (length // 2) / length)).astype(np.complex64)
    values.setflags(write=False)
    return values


def _range_bins_kept(default: int, available: int, asked: int | None) -> int:
    keep = default if asked is None else asked
    if keep > available:
        raise CubeError(f"asked for {keep} range bins, but the FFT has {available}")
    return keep


def _fft_in_place(a: np.ndarray, axis: int) -> np.ndarray:
    """scipy's pocketfft on complex64 with overwrite_x: in place, complex64 out, one thread (the one-core goal)."""
    return scipy.fft.fft(a, axis=axis, overwrite_x=True, workers=1)


def _taper_loops(spectrum: np.ndarray, w: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = spectrum · w along axis 0 (loops)."""
    if w.dtype == np.float32 and spectrum.dtype == np.complex64 and spectrum.flags.c_contiguous:
        # a real window on complex64: scale the interleaved (re, im) floats row by row, the fast
        # float32 × scalar loop, instead of numpy's complex × broadcast float path (2× slower here)
        rows = spectrum.shape[0]
        np.multiply(spectrum.view(np.float32).reshape(rows, -1), w[:, None], out=out.view(np.float32).reshape(rows, -1))
        return out
    return np.multiply(spectrum, w.reshape((-1,) + (1,) * (spectrum.ndim - 1)), out=out)


def _power_sum(cube: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Σ over channels (axis 1) of re² + im², into `out` (doppler, range) float32."""
    # one einsum over the interleaved float view, no |X|² temporary
    c = np.ascontiguousarray(cube, dtype=np.complex64)
    pairs = c.view(np.float32)  # (doppler, channel, 2·range): re, im, re, im, ...
    summed = np.einsum("dvr,dvr->dr", pairs, pairs)
    return np.sum(summed.reshape(c.shape[0], c.shape[2], 2), axis=-1, dtype=np.float32, out=out)


def _log2_sum(cube: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """Σ over channels (axis 1) of log2|X|, into `out` (doppler, range), with `scratch` (the cube's shape) float32."""
    np.abs(cube, out=scratch)  # |X| directly (hypot): no re², im² temporaries, no overflow
    if scratch.min() < _MAGNITUDE_FLOOR:  # a read, not a write: the floor is rarely needed
        np.maximum(scratch, _MAGNITUDE_FLOOR, out=scratch)
    np.log2(scratch, out=scratch)
    return np.sum(scratch, axis=1, dtype=np.float32, out=out)


class SpectrumPlan:
    """The FFT stages for one cube shape and pair of windows, with buffers reused from frame to frame.

    Same results as `range_fft`, `remove_static_clutter`, `doppler_fft` and
    `integrate`, but a new frame writes into the plan's arrays instead of
    fresh ones: a 3 MB temporary is mapped and page-faulted in on every
    call (glibc serves large blocks with mmap), which cost more than the
    FFTs' own arithmetic. So each returned array is valid until the plan's
    next call of the same step; copy what must outlive it. A plan is not
    safe to share between threads. Real sampling (an rfft) is not
    buffered: the plan passes it to `range_fft`.
    """

    def __init__(
        self,
        num_loops: int,
        num_virtual: int,
        num_samples: int,
        *,
        window_name: str = "hann",
        doppler_window_name: str = "hann",
        complex_sampling: bool = True,
        num_range_bins: int | None = None,
    ) -> None:
        self.shape = (num_loops, num_virtual, num_samples)
        self.window_name, self.complex_sampling = window_name, complex_sampling
        self.num_range_bins = num_range_bins
        available = num_samples if complex_sampling else num_samples // 2 + 1
        keep = _range_bins_kept(num_samples if complex_sampling else num_samples // 2, available, num_range_bins)
        self._range_window = window(window_name, num_samples)
        self._doppler_window = shifted_doppler_window(doppler_window_name, num_loops)
        self._range = np.empty(self.shape, dtype=np.complex64)  # windowed samples, then their range FFT
        self._doppler = np.empty((num_loops, num_virtual, keep), dtype=np.complex64)
        self._magnitude = np.empty((num_loops, num_virtual, keep), dtype=np.float32)
        self._map = np.empty((num_loops, keep), dtype=np.float32)

    @classmethod
    def for_config(
        cls, config: RadarConfig, *, window_name: str = "hann", doppler_window_name: str = "hann"
    ) -> SpectrumPlan:
        return cls(
            config.num_loops,
            config.num_virtual,
            config.num_samples,
            window_name=window_name,
            doppler_window_name=doppler_window_name,
            complex_sampling=config.complex_sampling,
            num_range_bins=config.num_range_bins,
        )

    def range_fft(self, cube: np.ndarray) -> np.ndarray:
        """`range_fft` of a (loops, channels, samples) cube, into the plan's range buffer."""
        if cube.shape != self.shape:
            raise CubeError(f"cube has shape {cube.shape}, the plan was made for {self.shape}")
        if not self.complex_sampling:
            return range_fft(
                cube, window_name=self.window_name, complex_sampling=False, num_range_bins=self.num_range_bins
            )
        np.multiply(cube, self._range_window, out=self._range)
        spectrum = _fft_in_place(self._range, axis=-1)
        return spectrum[..., : self._doppler.shape[-1]]

    def remove_static_clutter(self, spectrum: np.ndarray) -> np.ndarray:
        """`remove_static_clutter`, in place on `spectrum` (the range step's output, which it returns)."""
        spectrum -= spectrum.mean(axis=0, keepdims=True)
        return spectrum

    def doppler_fft(self, spectrum: np.ndarray) -> np.ndarray:
        """`doppler_fft` of a range spectrum, into the plan's Doppler buffer (the input is not changed)."""
        if spectrum.shape != self._doppler.shape:
            raise CubeError(f"spectrum has shape {spectrum.shape}, the plan was made for {self._doppler.shape}")
        return _fft_in_place(_taper_loops(spectrum, self._doppler_window, self._doppler), axis=0)

    def integrate(self, doppler_cube: np.ndarray, mode: Integration = "power") -> np.ndarray:
        """`integrate`, into the plan's map buffer."""
        if doppler_cube.shape != self._doppler.shape:
            raise CubeError(f"Doppler cube has shape {doppler_cube.shape}, the plan was made for {self._doppler.shape}")
        if mode == "power":
            return _power_sum(doppler_cube, self._map)
        if mode == "log2":
            return _log2_sum(doppler_cube, self._map, self._magnitude)
        raise CubeError(f"unknown integration {mode!r}; use 'power' or 'log2'")


def log2_map_unit_db(num_channels: int) -> float:
    """dB per unit of the Σ log2|X| map: the mean per-channel log2 magnitude is 6.02 dB a unit."""
    return 20.0 * np.log10(2.0) / num_channels


# --------------------------------------------------------------------------- bins to physics


def range_of_bin(bins: np.ndarray, config: RadarConfig) -> np.ndarray:
    """Range of a range bin: k·c·fs/(2·S·N) (radar paper, eq. 1; thesis eq. 3)."""
    return np.asarray(bins, dtype=np.float64) * config.range_resolution_m


def velocity_of_bin(doppler_rows: np.ndarray, config: RadarConfig) -> np.ndarray:
    """Radial velocity of an fftshifted Doppler row, positive away from the radar."""
    signed = np.asarray(doppler_rows, dtype=np.float64) - config.num_loops // 2
    return signed * config.velocity_resolution_mps


def interpolated_doppler_rows(
    rd_map: np.ndarray, doppler_rows: np.ndarray, range_bins: np.ndarray, *, log_map: bool = False
) -> np.ndarray:
    """Fractional Doppler row of each cell: the vertex of a parabola through the log power there and a row either side.

    Gaussian interpolation (Gasior & Gonzalez 2004, "Improving FFT frequency
    measurement resolution by parabolic and Gaussian spectrum interpolation"):
    a tapered window's main lobe is close to a Gaussian, whose logarithm a
    parabola fits. On a 32-loop tone its worst error is 0.016 bin with Hann,
    0.007 Blackman and 0.17 rect (a sinc's lobe is no Gaussian), against 0.5
    for the whole bin; fitting the magnitude itself does worse (0.05 with
    Hann, 0.23 rect). Every channel of a cell
    has the same Doppler response, so the channel-integrated map serves.
    `log_map` says the map is logarithmic already (TI's Σ log2|X|). Neighbours
    wrap around the Doppler axis, as the FFT does. A cell whose rows do not
    bend down (no peak) keeps its row; the offset is clipped to ±1 bin, so
    a cell next to the peak (no peak grouping along Doppler) points at it.
    """
    d = np.asarray(doppler_rows, dtype=np.int64)
    r = np.asarray(range_bins, dtype=np.int64)
    values = rd_map[(d[:, None] + np.arange(-1, 2)) % rd_map.shape[0], r[:, None]].astype(np.float64)
    if not log_map:
        values = np.log(np.maximum(values, 1e-30))
    below, centre, above = values.T
    curvature = below - 2.0 * centre + above
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(curvature < 0, 0.5 * (below - above) / curvature, 0.0)
    return d + np.clip(offset, -1.0, 1.0)


def tdm_phase_correction(doppler_rows: np.ndarray, config: RadarConfig) -> np.ndarray:
    """(n, num_virtual) unit phasors that undo the Doppler phase between TDM chirp slots.

    Slot s transmits s/num_tx of a loop after slot 0, so a target in signed
    Doppler bin k gains 2π·k·s/(num_loops·num_tx) there; multiply the
    channel vectors by the returned conjugate phase. Pass the fractional
    rows of `interpolated_doppler_rows`: an error of δ bins leaves
    2π·δ·s/(num_loops·num_tx) of motion phase, read as angle.
    """
    k = np.asarray(doppler_rows, dtype=np.float64) - config.num_loops // 2
    slot = np.repeat(np.arange(config.num_tx), config.num_rx)
    phase = -2.0 * np.pi * k[:, None] * slot[None, :] / (config.num_loops * config.num_tx)
    return np.exp(1j * phase).astype(np.complex64)


# --------------------------------------------------------------------------- peak grouping


def peak_grouping(
    rd_map: np.ndarray,
    doppler_rows: np.ndarray,
    range_bins: np.ndarray,
    *,
    range_dim: bool = True,
    doppler_dim: bool = True,
) -> np.ndarray:
    """Keep-mask for detections that are local maxima of the integrated map (TI's peakGrouping scheme 1).

    A detection survives when its value is ≥ its neighbours in the map (not
    only the other detections): the two range neighbours when `range_dim`,
    the two Doppler neighbours (circular) when `doppler_dim`, and the four
    diagonal cells when both. Cells beyond the first or last range bin do
    not exist and do not compete. The radar paper (§3.2) and the thesis (§6)
    describe it: of a cluster of neighbouring cells only the strongest is kept.
    """
    d = np.asarray(doppler_rows, dtype=np.int64)
    r = np.asarray(range_bins, dtype=np.int64)
    if not (range_dim or doppler_dim) or len(d) == 0:
        return np.ones(len(d), dtype=bool)
    num_doppler, num_range = rd_map.shape
    # all (at most 8) neighbours of all detections in one gather, (detections, neighbours):
    # a handful of array calls however many detections, instead of 8 rounds of them
    d_offsets, r_offsets = _neighbour_offsets(range_dim, doppler_dim)
    rn = r[:, None] + r_offsets
    inside = (rn >= 0) & (rn < num_range)
    neighbours = rd_map[(d[:, None] + d_offsets) % num_doppler, np.clip(rn, 0, num_range - 1)]
    return np.all(~inside | (rd_map[d, r][:, None] >= neighbours), axis=1)


@lru_cache(maxsize=4)
def _neighbour_offsets(range_dim: bool, doppler_dim: bool) -> tuple[np.ndarray, np.ndarray]:
    """(Doppler, range) offsets of the cells a peak competes with; the cell itself is left out."""
    d_offsets = (-1, 0, 1) if doppler_dim else (0,)
    r_offsets = (-1, 0, 1) if range_dim else (0,)
    pairs = np.array([(dd, dr) for dd in d_offsets for dr in r_offsets if (dd, dr) != (0, 0)], dtype=np.int64)
    d_off, r_off = pairs[:, 0].copy(), pairs[:, 1].copy()
    d_off.setflags(write=False)
    r_off.setflags(write=False)
    return d_off, r_off
