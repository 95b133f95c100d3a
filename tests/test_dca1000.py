"""agents.radar.dca1000: the DCA1000 .bin layouts, byte for byte, and their round trips."""

import numpy as np
import pytest

from agents.radar import dca1000 as D
from agents.radar.config import ChirpCfg, FrameCfg, ProfileCfg, RadarConfig

# The smallest frame that shows a layout: 1 chirp, 4 receivers, 4 complex samples.
TINY = RadarConfig(
    profile=ProfileCfg(num_adc_samples=4),
    chirps=(ChirpCfg(start_index=0, end_index=0, tx_enable_mask=1),),
    frame=FrameCfg(chirp_start=0, chirp_end=0, num_loops=1),
    channel={"rx_mask": 15, "tx_mask": 1},
)
# 2 Tx, 8 loops, 16 samples: 16 chirps a frame.
SMALL = RadarConfig(
    profile=ProfileCfg(num_adc_samples=16),
    chirps=(
        ChirpCfg(start_index=0, end_index=0, tx_enable_mask=1),
        ChirpCfg(start_index=1, end_index=1, tx_enable_mask=4),
    ),
    frame=FrameCfg(chirp_start=0, chirp_end=1, num_loops=8),
    channel={"rx_mask": 15, "tx_mask": 5},
)


def _real(config: RadarConfig) -> RadarConfig:
    return config.model_copy(update={"adc": config.adc.model_copy(update={"adc_output_fmt": 0})})


def _tiny_frame() -> np.ndarray:
    """Sample n of rx r is I = 10·r + n, Q = −(10·r + n): every word says where it came from."""
    value = 10 * np.arange(4)[:, None] + np.arange(4)[None, :]
    return (value - 1j * value)[None].astype(np.complex64)  # (chirp, rx, sample)


def _counts(rng: np.random.Generator, config: RadarConfig, frames: int) -> np.ndarray:
    shape = (frames, config.num_chirps_per_frame, config.num_rx, config.num_samples)
    x = rng.integers(-32768, 32768, shape) + 1j * rng.integers(-32768, 32768, shape)
    return (x if config.complex_sampling else x.real + 0j).astype(np.complex64)


def test_two_lane_layout_packs_each_receivers_samples_as_i0_i1_q0_q1():
    words = np.frombuffer(D.encode_dca1000(_tiny_frame(), TINY, layout="two_lane"), dtype="<i2")
    # rx 0: I0 I1 Q0 Q1 I2 I3 Q2 Q3, then rx 1 ...
    assert words[:8].tolist() == [0, 1, 0, -1, 2, 3, -2, -3]
    assert words[8:12].tolist() == [10, 11, -10, -11]


def test_four_lane_layout_interleaves_the_lanes_i_then_q_per_sample():
    words = np.frombuffer(D.encode_dca1000(_tiny_frame(), TINY, layout="four_lane"), dtype="<i2")
    # sample 0: I of rx0..3, Q of rx0..3; then sample 1
    assert words[:8].tolist() == [0, 10, 20, 30, 0, -10, -20, -30]
    assert words[8:12].tolist() == [1, 11, 21, 31]


def test_qi_order_swaps_the_i_and_q_words():
    iq = np.frombuffer(D.encode_dca1000(_tiny_frame(), TINY, layout="two_lane"), dtype="<i2")
    qi = np.frombuffer(D.encode_dca1000(_tiny_frame(), TINY, layout="two_lane", iq_order="qi"), dtype="<i2")
    assert qi[:4].tolist() == [iq[2], iq[3], iq[0], iq[1]]


@pytest.mark.parametrize("iq_order", ["iq", "qi"])
@pytest.mark.parametrize("layout", ["two_lane", "four_lane"])
@pytest.mark.parametrize("complex_sampling", [True, False], ids=["complex", "real"])
def test_layouts_round_trip_through_a_file(tmp_path, layout, iq_order, complex_sampling):
    config = SMALL if complex_sampling else _real(SMALL)
    frames = _counts(np.random.default_rng(1), config, frames=3)
    path = tmp_path / "adc_data.bin"
    written = D.write_dca1000(path, frames, config, layout=layout, iq_order=iq_order)
    assert written == path.stat().st_size == 3 * D.bytes_per_frame(config, layout)
    back = D.read_dca1000(path, config, layout=layout, iq_order=iq_order)
    assert back.shape == frames.shape and back.dtype == np.complex64
    np.testing.assert_array_equal(back, frames)


def test_real_sampling_stores_one_word_per_sample():
    real = _real(TINY)
    words = np.frombuffer(D.encode_dca1000(_tiny_frame().real, real, layout="two_lane"), dtype="<i2")
    assert words.tolist() == (10 * np.arange(4)[:, None] + np.arange(4)).ravel().tolist()
    assert D.bytes_per_frame(real, "four_lane") == 4 * 4 * 2


def test_four_lane_files_always_hold_four_lanes_with_zeros_for_disabled_receivers():
    two_rx = TINY.model_copy(update={"channel": TINY.channel.model_copy(update={"rx_mask": 0b0101})})
    frame = _tiny_frame()[:, :2]  # the enabled Rx0 and Rx2
    words = np.frombuffer(D.encode_dca1000(frame, two_rx, layout="four_lane"), dtype="<i2")
    assert words[:8].tolist() == [0, 0, 10, 0, 0, 0, -10, 0]  # Rx2's data on lane 2
    np.testing.assert_array_equal(D.decode_dca1000(words.tobytes(), two_rx, layout="four_lane"), frame[None])


def test_a_file_that_is_not_whole_frames_gets_an_error_with_the_sizes(tmp_path):
    per_frame = D.bytes_per_frame(SMALL, "four_lane")
    path = tmp_path / "short.bin"
    path.write_bytes(bytes(2 * per_frame + 100))
    with pytest.raises(D.DCA1000Error) as err:
        D.read_dca1000(path, SMALL)
    message = str(err.value)
    assert str(path) in message
    assert f"{per_frame} bytes per frame" in message
    assert f"{2 * per_frame + 100} bytes" in message
    assert "2 whole frames" in message


def test_values_outside_int16_are_refused_rather_than_wrapped():
    with pytest.raises(D.DCA1000Error, match="outside int16"):
        D.encode_dca1000(np.full((1, 1, 4, 4), 40000.0 + 0j), TINY)


def test_frames_of_the_wrong_shape_are_refused():
    with pytest.raises(D.DCA1000Error, match="expected"):
        D.encode_dca1000(np.zeros((1, 2, 4, 4), np.complex64), TINY)


def test_layout_names_and_platforms():
    assert D.layout_for_platform("IWR1443") == "four_lane"
    assert D.layout_for_platform("xWR12xx") == "four_lane"
    assert D.layout_for_platform("AWR1843") == "two_lane"
    assert D.layout_for_platform("IWR6843") == "two_lane"
    with pytest.raises(D.DCA1000Error, match="unknown TI platform"):
        D.layout_for_platform("XYZ")
    with pytest.raises(D.DCA1000Error, match="unknown DCA1000 layout"):
        D.bytes_per_frame(TINY, "three_lane")
