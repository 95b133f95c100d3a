"""A stream parser for TI's mmWave demo UART output: magic-word framed TLV packets → RadarDetections.

Packet (mmWave SDK user guide, "Output through the UART"; ../shared/data/README.md):
magic word 02 01 04 03 06 05 08 07, then little-endian u32 version,
totalPacketLen, platform, frameNumber, timeCpuCycles, numDetectedObj,
numTLVs and, except on platform 0xA1443 (xWR14xx, 36-byte header),
subFrameNumber (40-byte header). Then numTLVs × {u32 type, u32 length of the
payload, payload}; the packet is padded to a multiple of 32 bytes.

The SDK is read from the version field, whose top byte is the SDK major
number (0x02010004 is SDK 2.1.0.4). Major ≤ 2: TLV 1 is a descriptor
{u16 numObj, u16 xyzQFormat} and 12 bytes per point {u16 rangeIdx,
i16 dopplerIdx, u16 peakVal, i16 x, i16 y, i16 z}, x, y, z in units of
2^-Q m. Major ≥ 3: TLV 1 is 16 bytes per point {f32 x, y, z, velocity}
and TLV 7 gives {i16 snr, i16 noise} per point in 0.1 dB.

SDK ≤ 2 points carry no velocity in m/s and no SNR: velocity is
dopplerIdx × RadarConfig.doppler_bin_mps when a config is given (the
loops rounded up to a power of two are the firmware's Doppler FFT size;
NaN without a config). dopplerIdx is used with the sign the firmware
writes, as TI's visualizer does; that a positive index means a receding
target (RadarDetections' convention) is TI's documented convention, not
something the shared recordings can confirm. peakVal is the detection-matrix value at
the peak (the log2 magnitude sum in a firmware-specific Q format), a signal
level rather than a signal-to-noise ratio, and the packet holds no noise
figure to divide by, so snr_db is NaN; the raw rangeIdx, dopplerIdx and
peakVal stay available on each UartFrame.

Resynchronisation: bytes are consumed from a buffer. Bytes that do not
start a packet are skipped up to the next magic word. A packet is dropped,
and its bytes counted as skipped, when its header is implausible, when a
magic word lies wholly inside its declared length (it was truncated and the
next packet began), or when its TLVs overrun it or do not decode. Bytes
before the first magic word are counted apart, as `leading_bytes`: a
capture that starts mid-packet (two of the three shared recordings do) has
lost nothing after it locked on. A partial packet left at the end of the
stream is counted as skipped by `finish()`. These rules look only at the
bytes, so feeding the stream in any chunk sizes gives the same result.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.radar.config import RadarConfig
from agents.radar.detections import RadarDetections

MAGIC = bytes((2, 1, 4, 3, 6, 5, 8, 7))
PLATFORM_XWR14XX = 0xA1443
TLV_POINTS = 1
TLV_SIDE_INFO = 7
MAX_PACKET_BYTES = 1 << 22  # larger declared lengths are taken as a false magic word

_HEADER = struct.Struct("<8x7I")  # magic, then version .. numTLVs
_SUBFRAME = struct.Struct("<I")
_TLV = struct.Struct("<2I")
_DESCRIPTOR = struct.Struct("<2H")
_POINT_SDK2 = np.dtype(
    [("range_idx", "<u2"), ("doppler_idx", "<i2"), ("peak_val", "<u2"), ("x", "<i2"), ("y", "<i2"), ("z", "<i2")]
)
_POINT_SDK3 = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("velocity", "<f4")])
_SIDE_INFO = np.dtype([("snr", "<i2"), ("noise", "<i2")])


class UartError(ValueError):
    """A UART source that cannot be read: a missing file, a serial port that does not open."""


@dataclass(frozen=True, eq=False)
class UartFrame:
    """One decoded packet: its header fields, its points and which TLVs it carried."""

    frame_number: int
    sdk_major: int
    platform: int
    subframe: int | None
    detections: RadarDetections
    tlv_counts: dict[int, int]
    # SDK ≤ 2 only (None for SDK 3.x): the firmware's indices and peak value per point.
    range_index: np.ndarray | None = None
    doppler_index: np.ndarray | None = None
    peak_value: np.ndarray | None = None


@dataclass
class UartSummary:
    """What a stream held: frames and points decoded, bytes discarded, TLVs seen by type."""

    frames: int = 0
    points: int = 0
    skipped_bytes: int = 0  # discarded after the first magic word: garbage, dropped packets, a truncated tail
    leading_bytes: int = 0  # before the first magic word (the capture began mid-packet)
    dropped_packets: int = 0
    tlv_counts: Counter = field(default_factory=Counter)


class _Malformed(Exception):
    """A packet whose contents do not decode; it is dropped."""


class UartStreamParser:
    """Incremental parser: `feed(chunk)` returns the frames completed so far; `finish()` ends the stream."""

    def __init__(self, config: RadarConfig | None = None, max_packet_bytes: int = MAX_PACKET_BYTES) -> None:
        self._buffer = bytearray()
        self._synced = False
        self._max_packet = max_packet_bytes
        self.summary = UartSummary()
        self._doppler_mps = math.nan if config is None else config.doppler_bin_mps

    def feed(self, data: bytes) -> list[UartFrame]:
        self._buffer += data
        frames = []
        while (step := self._step()) is not _NEED_MORE:
            if step is not _AGAIN:
                frames.append(step)
        return frames

    def finish(self) -> list[UartFrame]:
        """End of stream: the frames still decodable, then any partial packet counted as skipped."""
        frames = self.feed(b"")
        if self._buffer.startswith(MAGIC):
            self.summary.dropped_packets += 1
        self._discard(len(self._buffer))
        return frames

    # --- the state machine: each step decodes a packet, discards bytes, or needs more --------
    def _discard(self, n: int) -> None:
        if n <= 0:
            return
        if self._synced:
            self.summary.skipped_bytes += n
        else:
            self.summary.leading_bytes += n
        del self._buffer[:n]

    def _drop_packet(self, n: int) -> object:
        self.summary.dropped_packets += 1
        self._discard(n)
        return _AGAIN

    def _step(self) -> UartFrame | object:
        buf = self._buffer
        start = buf.find(MAGIC)
        if start < 0:
            self._discard(len(buf) - (len(MAGIC) - 1))  # keep a tail that may begin a magic word
            return _NEED_MORE
        self._discard(start)
        self._synced = True
        if len(buf) < _HEADER.size:
            return _NEED_MORE
        version, length, platform, frame_number, _, _, num_tlvs = _HEADER.unpack_from(buf)
        header_size = _HEADER.size + (0 if platform == PLATFORM_XWR14XX else _SUBFRAME.size)
        if not header_size <= length <= self._max_packet or num_tlvs > length // _TLV.size:
            self._discard(len(MAGIC))  # a false magic word (or a corrupt header): rescan after it
            return _AGAIN
        inner = buf.find(MAGIC, len(MAGIC), min(length, len(buf)))
        if inner >= 0:  # truncated: the next packet starts inside this one's declared length
            return self._drop_packet(inner)
        if len(buf) < length:
            return _NEED_MORE
        try:
            frame = self._decode(bytes(buf[:length]), version, platform, frame_number, num_tlvs, header_size)
        except _Malformed:
            return self._drop_packet(length)
        del buf[:length]
        self.summary.frames += 1
        self.summary.points += len(frame.detections)
        self.summary.tlv_counts.update(frame.tlv_counts)
        return frame

    # --- decoding ------------------------------------------------------------------------------
    def _decode(
        self, packet: bytes, version: int, platform: int, frame_number: int, num_tlvs: int, offset: int
    ) -> UartFrame:
        sdk_major = version >> 24
        subframe = None if offset == _HEADER.size else _SUBFRAME.unpack_from(packet, _HEADER.size)[0]
        payloads: dict[int, memoryview] = {}
        counts: Counter = Counter()
        view = memoryview(packet)
        for _ in range(num_tlvs):
            if offset + _TLV.size > len(packet):
                raise _Malformed
            kind, size = _TLV.unpack_from(packet, offset)
            offset += _TLV.size
            if offset + size > len(packet):
                raise _Malformed
            counts[kind] += 1
            payloads.setdefault(kind, view[offset : offset + size])
            offset += size
        if sdk_major >= 3:
            detections = self._points_sdk3(payloads.get(TLV_POINTS), payloads.get(TLV_SIDE_INFO), frame_number)
            extra: dict[str, np.ndarray] = {}
        else:
            detections, extra = self._points_sdk2(payloads.get(TLV_POINTS), frame_number)
        return UartFrame(frame_number, sdk_major, platform, subframe, detections, dict(counts), **extra)

    def _points_sdk2(self, payload: memoryview | None, frame_number: int) -> tuple[RadarDetections, dict]:
        if payload is None:
            return RadarDetections.empty(), {}
        if len(payload) < _DESCRIPTOR.size:
            raise _Malformed
        count, q_format = _DESCRIPTOR.unpack_from(payload)
        if len(payload) < _DESCRIPTOR.size + count * _POINT_SDK2.itemsize:
            raise _Malformed
        points = np.frombuffer(payload, dtype=_POINT_SDK2, count=count, offset=_DESCRIPTOR.size)
        scale = 2.0**-q_format
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1) * scale
        detections = RadarDetections(
            xyz=xyz,
            velocity=points["doppler_idx"] * self._doppler_mps,
            snr_db=np.full(count, np.nan),
            frame=np.full(count, frame_number, dtype=np.int64),
        )
        extra = {
            "range_index": points["range_idx"].astype(np.int64),
            "doppler_index": points["doppler_idx"].astype(np.int64),
            "peak_value": points["peak_val"].astype(np.int64),
        }
        return detections, extra

    def _points_sdk3(self, payload: memoryview | None, side: memoryview | None, frame_number: int) -> RadarDetections:
        if payload is None:
            return RadarDetections.empty()
        if len(payload) % _POINT_SDK3.itemsize:
            raise _Malformed
        points = np.frombuffer(payload, dtype=_POINT_SDK3)
        count = len(points)
        snr = np.full(count, np.nan)
        if side is not None:
            if len(side) != count * _SIDE_INFO.itemsize:
                raise _Malformed
            snr = np.frombuffer(side, dtype=_SIDE_INFO)["snr"] * 0.1
        return RadarDetections(
            xyz=np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64),
            velocity=points["velocity"].astype(np.float64),
            snr_db=snr,
            frame=np.full(count, frame_number, dtype=np.int64),
        )


_NEED_MORE = object()  # _step: the buffer ends before the next decision
_AGAIN = object()  # _step: bytes were discarded, step again


@dataclass(frozen=True, eq=False)
class UartRecording:
    """All frames of a finished stream and its summary."""

    frames: list[UartFrame]
    summary: UartSummary

    @property
    def detections(self) -> RadarDetections:
        return RadarDetections.concatenate([f.detections for f in self.frames])


def parse_stream(chunks: Iterable[bytes], config: RadarConfig | None = None) -> UartRecording:
    """Parse a whole byte stream given as chunks (any sizes)."""
    parser = UartStreamParser(config)
    frames = [frame for chunk in chunks for frame in parser.feed(chunk)]
    frames += parser.finish()
    return UartRecording(frames, parser.summary)


def read_uart_file(path: str | Path, config: RadarConfig | None = None) -> UartRecording:
    """Parse a recorded UART capture (.dat) file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UartError(f"cannot read UART recording {path}: {exc.strerror}") from None
    return parse_stream([data], config)


def read_serial(
    port,
    baudrate: int = 921_600,
    config: RadarConfig | None = None,
    *,
    max_frames: int | None = None,
    timeout_s: float = 1.0,
    stop_when_idle: bool = False,
    parser: UartStreamParser | None = None,
) -> Iterator[UartFrame]:
    """Yield frames from the radar's data port as they arrive (pyserial).

    `port` is a device name or pyserial URL (opened here, at `baudrate`, and
    closed at the end) or an already open serial object (left open). Stops
    after `max_frames`, or when a read waits `timeout_s` with no byte and
    `stop_when_idle` is set. Pass a `parser` to read its summary afterwards.
    """
    parser = parser or UartStreamParser(config)
    owned = isinstance(port, (str, Path))
    if owned:
        try:
            import serial
        except ImportError:  # pragma: no cover - pyserial is a dependency
            raise UartError("reading a serial port needs pyserial: pip install pyserial") from None
        try:
            stream = serial.serial_for_url(str(port), baudrate=baudrate, timeout=timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise UartError(f"cannot open serial port {port}: {exc}") from None
    else:
        stream = port
    produced = 0
    try:
        while max_frames is None or produced < max_frames:
            chunk = stream.read(max(1, getattr(stream, "in_waiting", 0)))
            if not chunk:
                if stop_when_idle:
                    break
                continue  # the read timed out: keep listening
            for frame in parser.feed(chunk):
                yield frame
                produced += 1
                if max_frames is not None and produced >= max_frames:
                    return
    finally:
        if owned:
            stream.close()
