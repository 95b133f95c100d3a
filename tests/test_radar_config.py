"""TI demo .cfg parsing and the radar quantities derived from it (agents/radar/config.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from agents.radar.config import (
    SPEED_OF_LIGHT,
    RadarConfig,
    RadarConfigError,
    parse_cfg,
    read_cfg,
)

RADAR_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "radar"

# The smallest complete xWR14xx SDK 2.x config: 2 Tx (Tx0, Tx2), 4 Rx, complex ADC.
MINIMAL = """\
% a comment line
channelCfg 15 5 0
adcCfg 2 1
profileCfg 0 77 429 7 57.14 0 0 70 1 240 4884 0 0 30
chirpCfg 0 0 0 0 0 0 0 1

chirpCfg 1 1 0 0 0 0 0 4   % trailing comment
frameCfg 0 1 16 0 100 1 0
sensorStart
"""


def shared_cfg(name: str) -> Path:
    path = RADAR_DATA / name
    if not path.exists():
        pytest.skip(f"shared radar data missing: {path} (see ../shared/data/README.md)")
    return path


def replace_line(text: str, command: str, new: str) -> str:
    return "\n".join(new if line.split()[:1] == [command] else line for line in text.splitlines())


# --- derived quantities --------------------------------------------------------------------------


def test_thesis_table1_example_gives_4_4_cm_range_bins():
    # 77 GHz, 256 samples, 65.998 MHz/µs, 5000 ksps, 128 chirps (fmcw-raw-point-cloud, Table 1).
    cfg = parse_cfg(
        "channelCfg 15 1 0\nadcCfg 2 1\nprofileCfg 0 77 7 6 60 0 0 65.998 1 256 5000 0 0 30\n"
        "chirpCfg 0 0 0 0 0 0 0 1\nframeCfg 0 0 128 0 100 1 0\n"
    )
    assert cfg.num_chirps_per_frame == 128
    assert cfg.range_resolution_m == pytest.approx(0.044, abs=0.0005)
    assert cfg.range_resolution_m == pytest.approx(SPEED_OF_LIGHT * 5e6 / (2 * 65.998e12 * 256))


def test_default_config_is_the_thesis_profile_on_three_transmitters():
    cfg = RadarConfig()
    assert cfg.range_resolution_m == pytest.approx(0.0444, abs=0.0001)
    assert cfg.chirp_tx == (0, 2, 1)
    assert (cfg.num_tx, cfg.num_rx, cfg.num_virtual, cfg.num_loops) == (3, 4, 12, 128)


def test_real_sampling_halves_the_range_bins_and_the_max_range_but_not_the_bin_width():
    complex_cfg = parse_cfg(MINIMAL)
    real_cfg = parse_cfg(replace_line(MINIMAL, "adcCfg", "adcCfg 2 0"))
    assert complex_cfg.complex_sampling and not real_cfg.complex_sampling
    assert (complex_cfg.num_range_bins, real_cfg.num_range_bins) == (240, 120)
    assert real_cfg.range_resolution_m == complex_cfg.range_resolution_m
    assert real_cfg.max_range_m == pytest.approx(complex_cfg.max_range_m / 2)
    # The IF bandwidth limit equals bins × bin width.
    assert complex_cfg.max_range_m == pytest.approx(240 * complex_cfg.range_resolution_m)


def test_velocity_figures_follow_the_time_between_chirps_of_one_transmitter():
    cfg = parse_cfg(MINIMAL)
    # 2 Tx × (429 + 57.14) µs between chirps of the same Tx; 16 loops.
    assert cfg.chirp_repeat_s == pytest.approx(2 * 486.14e-6)
    assert cfg.max_velocity_mps == pytest.approx(cfg.wavelength_m / (4 * 2 * 486.14e-6))
    assert cfg.velocity_resolution_mps == pytest.approx(2 * cfg.max_velocity_mps / 16)
    # λ at the sampled band's centre: 77 GHz + 70 MHz/µs × (7 + 57.14)/2 µs.
    assert cfg.wavelength_m == pytest.approx(SPEED_OF_LIGHT / (77e9 + 70e12 * 32.07e-6))
    assert cfg.frame_period_s == pytest.approx(0.1)


def test_short_range_3d_header_matches_ti_visualizer_formulas():
    """The header's figures are TI's visualizer's, which differ from ours in two places.

    Range resolution agrees. The visualizer's max range is 0.9·fs·c/(2S)
    (5.02 m; the header's 5.03 is the value asked for in the GUI), ours the
    full IF limit fs·c/(2S) = 5.58 m. Its velocity figures use λ at the
    start frequency (77 GHz); ours use the centre frequency (79.2 GHz),
    2.9 % lower. Its 0.64 m/s resolution is the GUI's request: 16 loops give
    0.633 m/s by its own formula.
    """
    cfg = read_cfg(shared_cfg("short_range_3D.cfg"))
    header = {}
    for line in shared_cfg("short_range_3D.cfg").read_text().splitlines():
        if line.startswith("%") and ":" in line:
            key, _, value = line[1:].partition(":")
            header[key.strip()] = value.strip()
    fs, slope = cfg.sample_rate_hz, cfg.slope_hz_per_s
    lambda_start = 3e8 / cfg.start_frequency_hz  # the visualizer's c and λ
    visualizer = {
        "Range Resolution(m)": 3e8 * fs / (2 * slope * cfg.num_samples),
        "Maximum unambiguous Range(m)": 0.9 * 3e8 * fs / (2 * slope),
        "Maximum Radial Velocity(m/s)": lambda_start / (4 * cfg.chirp_repeat_s),
        "Radial velocity resolution(m/s)": lambda_start / (2 * cfg.num_loops * cfg.chirp_repeat_s),
        "Range Detection Threshold (dB)": cfg.cfar_threshold_db,
        "Frame Duration(msec)": cfg.frame_period_s * 1e3,
    }
    assert visualizer["Range Resolution(m)"] == pytest.approx(float(header["Range Resolution(m)"]), abs=5e-4)
    assert visualizer["Maximum unambiguous Range(m)"] == pytest.approx(5.022, abs=1e-3)
    assert float(header["Maximum unambiguous Range(m)"]) == pytest.approx(5.03)
    assert visualizer["Maximum Radial Velocity(m/s)"] == pytest.approx(
        float(header["Maximum Radial Velocity(m/s)"]), abs=5e-3
    )
    assert visualizer["Radial velocity resolution(m/s)"] == pytest.approx(0.633, abs=1e-3)
    assert float(header["Radial velocity resolution(m/s)"]) == 0.64
    assert visualizer["Range Detection Threshold (dB)"] == float(header["Range Detection Threshold (dB)"]) == 15
    assert visualizer["Frame Duration(msec)"] == pytest.approx(float(header["Frame Duration(msec)"]))
    # Ours: same range bin, the full IF limit, centre-frequency λ.
    assert cfg.range_resolution_m == pytest.approx(0.0436, abs=1e-4)
    assert cfg.max_range_m == pytest.approx(5.576, abs=1e-3)
    assert cfg.max_velocity_mps == pytest.approx(4.915, abs=1e-3)
    assert cfg.velocity_resolution_mps == pytest.approx(0.614, abs=1e-3)


# --- the shared files and the virtual array ------------------------------------------------------


def test_1443config_parses_with_two_tx_and_the_sdk2_cfar_layout():
    cfg = read_cfg(shared_cfg("1443config.cfg"))
    assert cfg.chirp_tx == (0, 2)
    assert cfg.num_virtual == 8 and cfg.num_loops == 16 and cfg.num_samples == 240
    (cfar,) = cfg.cfar  # "cfarCfg 0 2 8 4 3 0 1280": procDirection averageMode winLen guardLen divShift cyclic scale
    assert (cfar.sub_frame_idx, cfar.proc_direction, cfar.average_mode, cfar.win_len, cfar.guard_len) == (
        None,
        0,
        2,
        8,
        4,
    )
    assert (cfar.noise_div_shift, cfar.cyclic_mode, cfar.threshold_scale) == (3, 0, 1280)
    assert cfg.cfar_threshold_db == pytest.approx(15.0)
    assert cfg.peak_grouping.end_range_index == 229 and cfg.peak_grouping.range_dim
    assert cfg.multi_object_beamforming.enabled and cfg.multi_object_beamforming.threshold == 0.5
    assert cfg.clutter_removal is False
    va = cfg.virtual_array
    np.testing.assert_array_equal(va.azimuth, np.arange(8))
    assert len(va.elevation_channels) == 0
    assert cfg.azimuth_resolution_rad == pytest.approx(0.25) and cfg.elevation_resolution_rad == np.inf
    assert "sensorStop" in cfg.other_commands and "lowPower 0 1" in cfg.other_commands


def test_short_range_3d_has_an_8_element_row_and_4_elevated_channels_over_azimuth_2_to_5():
    cfg = read_cfg(shared_cfg("short_range_3D.cfg"))
    assert cfg.chirp_tx == (0, 2, 1)  # chirp masks 1, 4, 2
    va = cfg.virtual_array
    np.testing.assert_array_equal(va.azimuth, [0, 1, 2, 3, 4, 5, 6, 7, 2, 3, 4, 5])
    np.testing.assert_array_equal(va.elevation, [0] * 8 + [1] * 4)
    np.testing.assert_array_equal(va.azimuth_channels, np.arange(8))
    np.testing.assert_array_equal(va.elevation_channels, [8, 9, 10, 11])
    # Thesis §3.2: 8 channels in azimuth (2/8 rad ≈ 14.3°), 2 aligned in elevation (2/2 rad ≈ 57.3°).
    assert np.degrees(cfg.azimuth_resolution_rad) == pytest.approx(14.3, abs=0.05)
    assert np.degrees(cfg.elevation_resolution_rad) == pytest.approx(57.3, abs=0.05)


def test_channels_are_ordered_by_chirp_then_rx_and_rows_sorted_by_azimuth():
    # Tx2 chirps first: channels 0..3 sit at azimuth 4..7, so the row lists them after channels 4..7.
    text = MINIMAL.replace("chirpCfg 0 0 0 0 0 0 0 1", "chirpCfg 0 0 0 0 0 0 0 4")
    cfg = parse_cfg(text.replace("chirpCfg 1 1 0 0 0 0 0 4", "chirpCfg 1 1 0 0 0 0 0 1"))
    assert cfg.chirp_tx == (2, 0)
    np.testing.assert_array_equal(cfg.virtual_array.azimuth, [4, 5, 6, 7, 0, 1, 2, 3])
    np.testing.assert_array_equal(cfg.virtual_array.azimuth_channels, [4, 5, 6, 7, 0, 1, 2, 3])


def test_receiver_mask_selects_receivers():
    cfg = parse_cfg(replace_line(MINIMAL, "channelCfg", "channelCfg 3 5 0"))
    assert cfg.rx == (0, 1) and cfg.num_virtual == 4
    np.testing.assert_array_equal(cfg.virtual_array.azimuth, [0, 1, 4, 5])


# --- SDK layouts ---------------------------------------------------------------------------------


def test_xwr16xx_sdk2_and_sdk3_layouts_carry_a_subframe_index():
    sdk2 = parse_cfg(
        MINIMAL + "cfarCfg -1 0 2 8 4 3 0 1280\ncfarCfg -1 1 0 4 2 3 1 1280\npeakGrouping -1 1 1 1 1 229\n"
        "multiObjBeamForming -1 1 0.5\nclutterRemoval -1 1\n"
    )
    assert [c.proc_direction for c in sdk2.cfar] == [0, 1]
    assert sdk2.cfar[0].sub_frame_idx == -1 and sdk2.cfar[0].peak_grouping_en is None
    assert sdk2.peak_grouping.sub_frame_idx == -1 and sdk2.peak_grouping.end_range_index == 229
    assert sdk2.multi_object_beamforming.sub_frame_idx == -1
    assert sdk2.clutter_removal is True
    sdk3 = parse_cfg(MINIMAL + "cfarCfg -1 0 2 8 4 3 0 15 1\ncfarCfg -1 1 0 4 2 3 1 15 1\n")
    assert sdk3.cfar[0].peak_grouping_en == 1
    assert sdk3.cfar_threshold_db == 15.0  # SDK 3.x writes dB


@pytest.mark.parametrize(
    ("line", "count", "expected"),
    [
        ("cfarCfg 2 8 4 3 0 1280", 6, "7 or 8 or 9"),
        ("peakGrouping 1 1 1 1", 4, "5 or 6"),
        ("multiObjBeamForming 1", 1, "2 or 3"),
        ("clutterRemoval", 0, "1 or 2"),
        ("profileCfg 0 77 429 7 57.14 0 0 70 1 240 4884 0 0", 13, "14"),
        ("chirpCfg 2 2 0 0 0 0 4", 7, "8"),
    ],
)
def test_unknown_field_counts_are_refused_naming_line_command_and_counts(line, count, expected):
    with pytest.raises(RadarConfigError) as err:
        parse_cfg(MINIMAL + line + "\n")
    message = str(err.value)
    assert "line 10" in message and f"({line.split()[0]})" in message
    assert f"{count} fields, expected {expected}" in message


# --- inconsistent configs ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("original", "replacement", "blamed", "says"),
    [
        ("frameCfg 0 1 16", "frameCfg 0 2 16", "line 8 (frameCfg)", "no chirpCfg defines chirp 2"),
        (
            "channelCfg 15 5 0",
            "channelCfg 15 1 0",
            "line 7 (chirpCfg)",
            "Tx mask 4, but channelCfg enables only Tx mask 1",
        ),
        ("chirpCfg 0 0 0 0 0 0 0 1", "chirpCfg 0 0 1 0 0 0 0 1", "line 5 (chirpCfg)", "use profile 1"),
        ("chirpCfg 0 0 0 0 0 0 0 1", "chirpCfg 0 0 0 0 0 0 0 5", "line 5 (chirpCfg)", "exactly one transmitter"),
        ("chirpCfg 1 1 0 0 0 0 0 4", "chirpCfg 1 1 0 0 0 0 0 1", "line 8 (frameCfg)", "both transmit on Tx0"),
        ("chirpCfg 1 1 0", "chirpCfg 0 1 0", "line 7 (chirpCfg)", "overlap chirps 0..0"),
        ("frameCfg 0 1 16", "frameCfg 0 1 255", "line 8 (frameCfg)", "do not fit the 100 ms frame period"),
    ],
)
def test_contradicting_commands_are_refused_with_the_offending_line(original, replacement, blamed, says):
    assert original in MINIMAL
    with pytest.raises(RadarConfigError, match=says) as err:
        parse_cfg(MINIMAL.replace(original, replacement, 1))
    assert blamed in str(err.value)


@pytest.mark.parametrize(
    ("profile", "says"),
    [
        ("profileCfg 0 77 429 7 57.14 0 0 70 1 0 4884 0 0 30", "num_adc_samples"),
        ("profileCfg 0 77 429 7 57.14 0 0 70 1 256 4884 0 0 30", "after the ramp ends"),
        ("profileCfg 0 77 429 7 57.14 0 0 -70 1 240 4884 0 0 30", "freq_slope_mhz_per_us"),
        ("profileCfg 0 77 429 7 57.14 0 0 70 1 240.5 4884 0 0 30", "num_adc_samples"),
        ("profileCfg 0 77 429 7 57.14 0 0 70 1 two 4884 0 0 30", "not a number"),
    ],
)
def test_impossible_profiles_are_refused(profile, says):
    with pytest.raises(RadarConfigError, match=says) as err:
        parse_cfg(replace_line(MINIMAL, "profileCfg", profile))
    assert "line 4 (profileCfg)" in str(err.value)


def test_missing_required_commands_and_repeated_single_commands_are_refused():
    with pytest.raises(RadarConfigError, match="no frameCfg line"):
        parse_cfg(replace_line(MINIMAL, "frameCfg", "sensorStop"))
    with pytest.raises(RadarConfigError, match="adcCfg was already given on line 3"):
        parse_cfg(MINIMAL + "adcCfg 2 0\n")


def test_read_cfg_names_the_file(tmp_path):
    bad = tmp_path / "bad.cfg"
    bad.write_text("adcCfg 2\n")
    with pytest.raises(RadarConfigError, match=r"bad\.cfg line 1 \(adcCfg\): 1 fields, expected 2"):
        read_cfg(bad)
    with pytest.raises(RadarConfigError, match="cannot read radar config .*absent.cfg"):
        read_cfg(tmp_path / "absent.cfg")


def test_config_is_frozen_and_forbids_unknown_fields():
    cfg = RadarConfig()
    with pytest.raises(ValidationError):
        cfg.clutter_removal = True
    with pytest.raises(ValidationError):
        RadarConfig(unknown=1)
    with pytest.raises(ValidationError, match="no chirpCfg defines chirp 2"):
        RadarConfig(
            frame={"chirp_start": 0, "chirp_end": 2},
            chirps=[
                {"start_index": 0, "end_index": 0, "tx_enable_mask": 1},
                {"start_index": 1, "end_index": 1, "tx_enable_mask": 4},
            ],
        )
