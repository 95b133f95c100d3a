"""DCA1000EVM raw ADC capture files (.bin): read and write the two LVDS layouts.

The DCA1000 records the radar's LVDS stream as little-endian int16 words,
without packet headers (mmWave Studio / DCA1000EVM_CLI "adc_data.bin"). TI's
"Mmwave Radar Device ADC Raw Data Capture" (SWRA581, §5 and §6) gives two
layouts; within one chirp:

- ``two_lane`` (xWR16xx, xWR18xx, IWR6843: 2 LVDS lanes, SWRA581 §6): receiver
  by receiver; each receiver's samples come in groups of four words
  I0 I1 Q0 Q1, two complex samples per group (lane 1 carries the I pair,
  lane 2 the Q pair). Real sampling: the samples one after another.
- ``four_lane`` (xWR12xx, xWR14xx: 4 LVDS lanes, SWRA581 §5): sample by
  sample; per sample the I words of lanes 0..3 then the Q words of lanes
  0..3 (eight words). Lane k carries receiver k; TI's note: "number of lanes
  is always 4 even if only 1 lane is used, unused lanes are populated with 0",
  so the file always holds four lanes and a disabled receiver's lane is
  zeros. Real sampling: the four lanes' words per sample.

`iq_order="qi"` reads and writes the Q word where the layout puts I and vice
versa (mmWave Studio's IQ-swap setting). Chirps follow each other in time
order (loop-major, then the chirp slot), and frames follow each other; the
file must hold a whole number of frames.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from agents.radar.config import RadarConfig

Layout = Literal["two_lane", "four_lane"]
IQOrder = Literal["iq", "qi"]
LAYOUTS: tuple[str, ...] = ("two_lane", "four_lane")
FOUR_LANES = 4


class DCA1000Error(ValueError):
    """A DCA1000 .bin file that does not match the config, or data that cannot be written as int16."""


def layout_for_platform(platform: str) -> Layout:
    """The LVDS layout of a TI device name such as "IWR1443", "xWR14xx" or "AWR1843"."""
    name = platform.upper()
    family = name[3:5] if len(name) >= 5 else ""
    if family in ("12", "14"):
        return "four_lane"
    if family in ("16", "18", "68"):
        return "two_lane"
    raise DCA1000Error(f"unknown TI platform {platform!r}; expected a name like IWR1443, xWR16xx or AWR1843")


def bytes_per_frame(config: RadarConfig, layout: Layout = "four_lane") -> int:
    """Bytes one frame occupies: chirps × lanes × samples × (2 words complex, 1 real) × 2 bytes."""
    _check_layout(layout)
    lanes = FOUR_LANES if layout == "four_lane" else config.num_rx
    words = 2 if config.complex_sampling else 1
    return config.num_chirps_per_frame * lanes * config.num_samples * words * 2


def read_dca1000(
    path: str | Path,
    config: RadarConfig,
    *,
    layout: Layout = "four_lane",
    iq_order: IQOrder = "iq",
) -> np.ndarray:
    """All frames of a capture: (num_frames, chirps, rx, samples) complex64 (zero imaginary part when real).

    The default layout is the IWR1443's (four lanes). A file that does not
    hold a whole number of frames raises DCA1000Error stating the expected
    bytes per frame, the size found and how many whole frames it would hold.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DCA1000Error(f"cannot read DCA1000 capture {path}: {exc.strerror}") from None
    return decode_dca1000(raw, config, layout=layout, iq_order=iq_order, source=str(path))


def decode_dca1000(
    raw: bytes,
    config: RadarConfig,
    *,
    layout: Layout = "four_lane",
    iq_order: IQOrder = "iq",
    source: str = "<bytes>",
) -> np.ndarray:
    """`read_dca1000` on bytes already in memory."""
    _check_layout(layout)
    _check_iq(iq_order)
    per_frame = bytes_per_frame(config, layout)
    if len(raw) == 0 or len(raw) % per_frame:
        raise DCA1000Error(
            f"{source}: {len(raw)} bytes is not a whole number of frames: the config gives "
            f"{per_frame} bytes per frame ({config.num_chirps_per_frame} chirps × "
            f"{FOUR_LANES if layout == 'four_lane' else config.num_rx} lanes × {config.num_samples} samples × "
            f"{'complex' if config.complex_sampling else 'real'} int16, {layout}); the file would hold "
            f"{len(raw) // per_frame} whole frames and {len(raw) % per_frame} bytes left over"
        )
    words = np.frombuffer(raw, dtype="<i2")
    frames = len(raw) // per_frame
    chirps, rx, n = config.num_chirps_per_frame, config.num_rx, config.num_samples
    if layout == "two_lane":
        if config.complex_sampling:
            if n % 2:
                raise DCA1000Error(
                    f"{source}: the two-lane layout packs samples in pairs; {n} samples per chirp is odd"
                )
            g = words.reshape(frames, chirps, rx, n // 2, 2, 2)  # (…, pair, I|Q, sample of the pair)
            first, second = (g[..., 0, :], g[..., 1, :]) if iq_order == "iq" else (g[..., 1, :], g[..., 0, :])
            out = (first + 1j * second.astype(np.float32)).reshape(frames, chirps, rx, n)
        else:
            out = words.reshape(frames, chirps, rx, n).astype(np.complex64)
    else:
        lanes = _lanes(config, source)
        if config.complex_sampling:
            g = words.reshape(frames, chirps, n, 2, FOUR_LANES)  # (…, sample, I|Q, lane)
            i_part, q_part = (g[..., 0, :], g[..., 1, :]) if iq_order == "iq" else (g[..., 1, :], g[..., 0, :])
            per_lane = i_part + 1j * q_part.astype(np.float32)
        else:
            per_lane = words.reshape(frames, chirps, n, FOUR_LANES).astype(np.complex64)
        out = np.moveaxis(per_lane[..., lanes], -1, 2)  # (…, rx, sample)
    return np.ascontiguousarray(out, dtype=np.complex64)


def write_dca1000(
    path: str | Path,
    frames: np.ndarray,
    config: RadarConfig,
    *,
    layout: Layout = "four_lane",
    iq_order: IQOrder = "iq",
) -> int:
    """Write frames (num_frames or none, chirps, rx, samples) as a DCA1000 .bin; returns the bytes written.

    Values must already be ADC counts (simulate with `adc_scale`); they are
    rounded, and DCA1000Error is raised if any exceed the int16 range. With
    real sampling the imaginary part is dropped.
    """
    data = encode_dca1000(frames, config, layout=layout, iq_order=iq_order)
    Path(path).write_bytes(data)
    return len(data)


def encode_dca1000(
    frames: np.ndarray, config: RadarConfig, *, layout: Layout = "four_lane", iq_order: IQOrder = "iq"
) -> bytes:
    """The bytes `write_dca1000` writes."""
    _check_layout(layout)
    _check_iq(iq_order)
    x = np.asarray(frames)
    shape = (config.num_chirps_per_frame, config.num_rx, config.num_samples)
    if x.shape == shape:
        x = x[None]
    if x.ndim != 4 or x.shape[1:] != shape:
        raise DCA1000Error(f"frames have shape {np.shape(frames)}, expected (frames, chirps, rx, samples) with {shape}")
    re = _int16(x.real)
    im = _int16(x.imag) if np.iscomplexobj(x) and config.complex_sampling else np.zeros(x.shape, np.int16)
    frames_n, chirps, rx, n = x.shape
    if layout == "two_lane":
        if config.complex_sampling:
            if n % 2:
                raise DCA1000Error(f"the two-lane layout packs samples in pairs; {n} samples per chirp is odd")
            first, second = (re, im) if iq_order == "iq" else (im, re)
            pair_shape = (frames_n, chirps, rx, n // 2, 2)
            words = np.stack([first.reshape(pair_shape), second.reshape(pair_shape)], axis=-2)  # I0 I1 Q0 Q1
        else:
            words = re
    else:
        lanes = _lanes(config, "<frames>")
        full_re = np.zeros((frames_n, chirps, n, FOUR_LANES), np.int16)
        full_re[..., lanes] = np.moveaxis(re, 2, -1)
        if config.complex_sampling:
            full_im = np.zeros_like(full_re)
            full_im[..., lanes] = np.moveaxis(im, 2, -1)
            first, second = (full_re, full_im) if iq_order == "iq" else (full_im, full_re)
            words = np.stack([first, second], axis=-2)  # (…, sample, I|Q, lane)
        else:
            words = full_re
    return np.ascontiguousarray(words, dtype="<i2").tobytes()


def _int16(values: np.ndarray) -> np.ndarray:
    rounded = np.round(values)
    limit = np.iinfo(np.int16)
    if rounded.size and (rounded.max() > limit.max or rounded.min() < limit.min):
        raise DCA1000Error(
            f"ADC values span {rounded.min():.0f}..{rounded.max():.0f}, outside int16 "
            f"{limit.min}..{limit.max}; scale the frames to ADC counts first (simulate_frame's adc_scale)"
        )
    return rounded.astype(np.int16)


def _lanes(config: RadarConfig, source: str) -> list[int]:
    """LVDS lane of each enabled receiver in the four-lane layout: lane k carries Rx k."""
    lanes = list(config.rx)
    if max(lanes) >= FOUR_LANES:
        raise DCA1000Error(f"{source}: receiver {max(lanes)} has no LVDS lane in the four-lane layout")
    return lanes


def _check_layout(layout: str) -> None:
    if layout not in LAYOUTS:
        raise DCA1000Error(
            f"unknown DCA1000 layout {layout!r}; choose two_lane (xWR16xx/18xx/68xx) or four_lane (xWR12xx/14xx)"
        )


def _check_iq(iq_order: str) -> None:
    if iq_order not in ("iq", "qi"):
        raise DCA1000Error(f"unknown I/Q order {iq_order!r}; choose 'iq' or 'qi'")
