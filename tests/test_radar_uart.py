"""TI UART TLV stream parsing (agents/radar/uart.py), checked against an independent decoding of the bytes."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from agents.radar.config import read_cfg
from agents.radar.uart import (
    UartError,
    UartStreamParser,
    parse_stream,
    read_serial,
    read_uart_file,
)

RADAR_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "radar"
RECORDINGS = ("scatterplot_only.dat", "raw_data_sample.dat", "heatmap_scatterplot.dat")
MAGIC = bytes([2, 1, 4, 3, 6, 5, 8, 7])


def shared(name: str) -> Path:
    path = RADAR_DATA / name
    if not path.exists():
        pytest.skip(f"shared radar data missing: {path} (see ../shared/data/README.md)")
    return path


def reference_packets(data: bytes) -> list[dict]:
    """The simplest decoding: every magic word starts a packet; walk its TLVs with struct."""
    packets = []
    start = data.find(MAGIC)
    while start >= 0:
        following = data.find(MAGIC, start + 8)
        _, length, platform, frame, _, _, num_tlvs = struct.unpack_from("<7I", data, start + 8)
        offset = start + (36 if platform == 0xA1443 else 40)
        points = []
        for _ in range(num_tlvs):
            kind, size = struct.unpack_from("<2I", data, offset)
            if kind == 1:
                count, q = struct.unpack_from("<2H", data, offset + 8)
                for i in range(count):
                    _, _, _, x, y, z = struct.unpack_from("<HhHhhh", data, offset + 12 + 12 * i)
                    points.append((x / 2**q, y / 2**q, z / 2**q))
            offset += 8 + size
        end = following if following >= 0 else len(data)
        assert offset <= start + length <= end, "the shared recordings hold whole packets only"
        packets.append({"start": start, "length": length, "frame": frame, "points": points})
        start = following
    return packets


@pytest.mark.parametrize("name", RECORDINGS)
def test_recordings_decode_to_the_frames_and_points_of_an_independent_decoding(name):
    data = shared(name).read_bytes()
    reference = reference_packets(data)
    recording = read_uart_file(shared(name))
    assert recording.summary.frames == len(recording.frames) == len(reference)
    assert recording.summary.points == sum(len(p["points"]) for p in reference)
    assert [f.frame_number for f in recording.frames] == [p["frame"] for p in reference]
    np.testing.assert_allclose(recording.detections.xyz, [pt for p in reference for pt in p["points"]])
    assert recording.summary.skipped_bytes == 0 and recording.summary.dropped_packets == 0
    # Two recordings begin mid-packet: those bytes precede the first magic word and are reported apart.
    assert recording.summary.leading_bytes == reference[0]["start"]


def test_recordings_are_sdk2_xwr14xx_with_z_zero_and_no_snr():
    recording = read_uart_file(shared("raw_data_sample.dat"))
    frame = recording.frames[0]
    assert (frame.sdk_major, frame.platform, frame.subframe) == (2, 0xA1443, None)
    assert frame.tlv_counts == {1: 1, 2: 1, 6: 1}  # points, range profile, stats
    assert dict(recording.summary.tlv_counts) == {1: 44, 2: 44, 6: 44}
    assert np.all(recording.detections.xyz[:, 2] == 0)  # 2 Tx: no elevation
    assert np.all(np.isnan(recording.detections.snr_db)) and np.all(np.isnan(recording.detections.velocity))


def test_points_lie_at_their_range_index_times_the_256_point_fft_bin():
    # 1443config.cfg: 240 samples, zero-padded by the firmware to a 256-point range FFT.
    cfg = read_cfg(shared("1443config.cfg"))
    recording = read_uart_file(shared("scatterplot_only.dat"), cfg)
    range_index = np.concatenate([f.range_index for f in recording.frames])
    measured = np.linalg.norm(recording.detections.xyz, axis=1)
    assert cfg.range_fft_size == 256
    np.testing.assert_allclose(measured, range_index * cfg.range_bin_m, atol=0.3 * cfg.range_bin_m)
    # The unpadded 240-sample bin would put the far points over half a metre out.
    assert np.max(np.abs(measured - range_index * cfg.range_resolution_m)) > 0.5


def test_sdk2_velocity_is_the_signed_doppler_index_times_the_doppler_bin():
    cfg = read_cfg(shared("1443config.cfg"))
    recording = read_uart_file(shared("scatterplot_only.dat"), cfg)
    doppler_index = np.concatenate([f.doppler_index for f in recording.frames])
    assert doppler_index.min() < 0 < doppler_index.max()
    np.testing.assert_allclose(recording.detections.velocity, doppler_index * cfg.doppler_bin_mps)
    assert cfg.doppler_bin_mps == pytest.approx(cfg.velocity_resolution_mps)  # 16 loops: already a power of two


# --- corruption and resynchronisation ------------------------------------------------------------


def test_corrupted_stream_resynchronises_and_counts_every_skipped_byte():
    data = shared("raw_data_sample.dat").read_bytes()
    packets = [data[p["start"] : p["start"] + p["length"]] for p in reference_packets(data)]
    reference = reference_packets(data)
    rng = np.random.default_rng(5)

    def garbage(n: int) -> bytes:
        noise = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert MAGIC not in noise
        return noise

    between = garbage(77)  # 1) noise between packets 0 and 1
    inside = garbage(40)  # 2) noise spliced into packet 2 where its second TLV header was
    tlv1_size = struct.unpack_from("<I", packets[2], 36 + 4)[0]
    cut = 36 + 8 + tlv1_size
    assert struct.unpack_from("<I", inside, 4)[0] > len(packets[2])  # read as TLV 2's length: overruns
    keep = 300  # 3) packet 5 loses its tail: the next magic word arrives inside its declared length
    tail = len(packets[-1]) // 2  # 4) the stream ends halfway through the last packet
    stream = (
        data[: reference[0]["start"]]
        + packets[0]
        + between
        + packets[1]
        + packets[2][:cut]
        + inside
        + packets[2][cut:]
        + packets[3]
        + packets[4]
        + packets[5][:keep]
        + b"".join(packets[6:-1])
        + packets[-1][:tail]
    )
    recording = parse_stream([stream])

    lost = {2, 5, len(packets) - 1}
    kept = [p for i, p in enumerate(reference) if i not in lost]
    assert [f.frame_number for f in recording.frames] == [p["frame"] for p in kept]
    assert recording.summary.points == sum(len(p["points"]) for p in kept)
    # Packet 2 is dropped at its declared length, then its shifted tail is skipped to the next magic word.
    expected = len(between) + (len(packets[2]) + len(inside)) + keep + tail
    assert recording.summary.skipped_bytes == expected
    assert recording.summary.dropped_packets == 3
    assert recording.summary.leading_bytes == reference[0]["start"]


def test_a_false_magic_word_in_noise_costs_only_the_noise():
    data = shared("scatterplot_only.dat").read_bytes()
    first = reference_packets(data)[1]["start"]
    # A magic word followed by an impossible header (length 5) inside 30 bytes of noise.
    noise = b"\x00" * 7 + MAGIC + struct.pack("<2I", 0x02010004, 5) + b"\xff" * 7
    recording = parse_stream([data[:first] + noise + data[first:]])
    assert recording.summary.frames == len(reference_packets(data))
    assert recording.summary.skipped_bytes == len(noise) and recording.summary.dropped_packets == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_feeding_random_chunks_gives_the_same_result_as_all_at_once(seed):
    data = shared("raw_data_sample.dat").read_bytes()
    data = data[:5000] + b"\x13" * 33 + data[5000:-100]  # noise inside a packet and a truncated end
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.choice(np.arange(1, len(data)), size=len(data) // 40, replace=False))
    chunks = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
    whole, pieces = parse_stream([data]), parse_stream(chunks)
    assert pieces.summary == whole.summary
    assert [f.frame_number for f in pieces.frames] == [f.frame_number for f in whole.frames]
    np.testing.assert_array_equal(pieces.detections.xyz, whole.detections.xyz)


def test_incremental_parser_yields_a_frame_as_soon_as_its_packet_is_complete():
    data = shared("scatterplot_only.dat").read_bytes()
    first_length = reference_packets(data)[0]["length"]
    parser = UartStreamParser()
    assert parser.feed(data[: first_length - 1]) == []
    (frame,) = parser.feed(data[first_length - 1 : first_length])
    assert frame.frame_number == reference_packets(data)[0]["frame"]


# --- SDK 3.x -------------------------------------------------------------------------------------


def sdk3_packet(frame: int, xyzv: np.ndarray, snr_tenths: np.ndarray, noise_tenths: np.ndarray) -> bytes:
    """A 40-byte-header SDK 3.x packet: float points (TLV 1), side info (TLV 7), a temperature TLV 9, padding."""
    points = xyzv.astype("<f4").tobytes()
    side = np.stack([snr_tenths, noise_tenths], axis=1).astype("<i2").tobytes()
    tlvs = b"".join(
        struct.pack("<2I", kind, len(body)) + body for kind, body in ((1, points), (7, side), (9, b"\0" * 12))
    )
    length = 40 + len(tlvs)
    length += -length % 32
    header = MAGIC + struct.pack("<8I", 0x03050004, length, 0xA1843, frame, 123456, len(xyzv), 3, 0)
    return (header + tlvs).ljust(length, b"\0")


def test_sdk3_stream_round_trips_float_points_and_side_info_snr():
    rng = np.random.default_rng(3)
    frames = []
    for frame in (7, 8):
        xyzv = rng.uniform(-5, 5, (4 + frame, 4)).astype(np.float32)
        snr = rng.integers(50, 400, len(xyzv))
        frames.append((frame, xyzv, snr, sdk3_packet(frame, xyzv, snr, rng.integers(0, 300, len(xyzv)))))
    recording = parse_stream([b"".join(f[3] for f in frames)])
    assert [f.frame_number for f in recording.frames] == [7, 8]
    assert recording.summary.skipped_bytes == 0 and recording.summary.tlv_counts == {1: 2, 7: 2, 9: 2}
    for decoded, (number, xyzv, snr, _) in zip(recording.frames, frames, strict=True):
        assert (decoded.sdk_major, decoded.subframe, decoded.range_index) == (3, 0, None)
        np.testing.assert_array_equal(decoded.detections.xyz, xyzv[:, :3].astype(np.float64))
        np.testing.assert_array_equal(decoded.detections.velocity, xyzv[:, 3].astype(np.float64))
        np.testing.assert_allclose(decoded.detections.snr_db, snr / 10.0)
        assert np.all(decoded.detections.frame == number)


def test_sdk3_side_info_that_does_not_match_the_points_drops_the_packet():
    xyzv = np.ones((3, 4), np.float32)
    bad = sdk3_packet(1, xyzv, np.arange(2), np.arange(2))  # 2 side-info entries for 3 points
    good = sdk3_packet(2, xyzv, np.arange(3), np.arange(3))
    recording = parse_stream([bad, good])
    assert [f.frame_number for f in recording.frames] == [2]
    assert recording.summary.skipped_bytes == len(bad) and recording.summary.dropped_packets == 1


# --- sources -------------------------------------------------------------------------------------


def test_read_serial_decodes_frames_from_an_open_port():
    serial = pytest.importorskip("serial")
    data = shared("scatterplot_only.dat").read_bytes()
    port = serial.serial_for_url("loop://", timeout=0.05)
    port.write(data[:3000])
    frames = list(read_serial(port, stop_when_idle=True))
    assert [f.frame_number for f in frames] == [
        p["frame"] for p in reference_packets(data) if p["start"] + p["length"] <= 3000
    ]
    port.write(data[3000:6000])
    assert len(list(read_serial(port, max_frames=2))) == 2
    port.close()


def test_unopenable_serial_port_and_missing_file_raise_uart_errors(tmp_path):
    with pytest.raises(UartError, match="cannot open serial port /nonexistent/ttyACM9"):
        next(read_serial("/nonexistent/ttyACM9"))
    with pytest.raises(UartError, match="cannot read UART recording .*absent.dat"):
        read_uart_file(tmp_path / "absent.dat")
