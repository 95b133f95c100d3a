"""The radar paper's on-chip eqs. (1)–(6) (agents/radar/onchip.py) on a synthetic array with known angles."""

from __future__ import annotations

import numpy as np
import pytest

from agents.radar.config import SPEED_OF_LIGHT, RadarConfig
from agents.radar.onchip import OnChipError, antenna_ffts, onchip_xyz, signed_bin

CONFIG = RadarConfig()  # IWR1443, 3 Tx: 8 azimuth channels + 4 elevated over azimuth 2..5
N = 64


def directions(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vectors in the radar frame (x right, y boresight, z up)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1)


def steering(u: np.ndarray) -> np.ndarray:
    """The shared phase convention: channel (a, e) sees exp(+j·π·(a·ux + e·uz))."""
    va = CONFIG.virtual_array
    return np.exp(1j * np.pi * (u[:, :1] * va.azimuth + u[:, 2:] * va.elevation))


# A fan of targets: off-bin azimuths, elevations up to ±30°.
AZIMUTH = np.array([-50.0, -31.3, -12.7, 0.0, 3.9, 17.2, 28.0, 44.4])
ELEVATION = np.array([10.0, -25.0, 0.0, 30.0, -7.5, 21.0, -14.0, 5.0])
RANGE_INDEX = np.array([10, 40, 75, 100, 120, 150, 200, 250])


def test_eq1_range_uses_the_chirp_slope_and_range_fft_size():
    u = directions(AZIMUTH, ELEVATION)
    k, p1, p2 = antenna_ffts(steering(u), CONFIG.virtual_array)
    points = onchip_xyz(RANGE_INDEX, k, p1, p2, sample_rate_hz=5e6, slope_hz_per_s=65.998e12, range_fft_size=256)
    np.testing.assert_allclose(points.range_m, RANGE_INDEX * SPEED_OF_LIGHT * 5e6 / (2 * 65.998e12 * 256))
    assert points.range_m[3] == pytest.approx(100 * 0.044, rel=0.01)  # thesis Table 1: 4.4 cm bins
    from_config = onchip_xyz(RANGE_INDEX, k, p1, p2, CONFIG)
    np.testing.assert_allclose(from_config.range_m, RANGE_INDEX * CONFIG.range_bin_m)
    np.testing.assert_allclose(np.linalg.norm(from_config.xyz, axis=1), from_config.range_m)


def test_azimuth_and_elevation_of_a_synthetic_array_are_recovered():
    u = directions(AZIMUTH, ELEVATION)
    k, p1, p2 = antenna_ffts(steering(u), CONFIG.virtual_array)
    points = onchip_xyz(RANGE_INDEX, k, p1, p2, CONFIG)
    r = points.range_m
    # Azimuth: w_x/π = ux to within half a 64-point bin (1/64 in ux).
    assert np.all(np.abs(points.w_x / np.pi - u[:, 0]) <= 1.0 / N + 1e-12)
    np.testing.assert_allclose(points.xyz[:, 0], r * u[:, 0], atol=r.max() / N)
    # Elevation: for one target the bin's phase error cancels in eq. (3), so uz comes back exactly.
    np.testing.assert_allclose(points.w_z / np.pi, u[:, 2], atol=1e-9)
    np.testing.assert_allclose(points.xyz[:, 2], r * u[:, 2], atol=1e-9)
    assert not points.clipped.any()
    assert np.all(points.xyz[:, 1] > 0)  # in front of the radar


def test_elevation_survives_noise_within_a_few_degrees():
    rng = np.random.default_rng(1)
    u = directions(AZIMUTH, ELEVATION)
    noise = (rng.normal(size=(len(u), 12)) + 1j * rng.normal(size=(len(u), 12))) * 0.05  # ~23 dB per channel
    k, p1, p2 = antenna_ffts(steering(u) + noise, CONFIG.virtual_array)
    points = onchip_xyz(RANGE_INDEX, k, p1, p2, CONFIG)
    elevation = np.degrees(np.arcsin(points.xyz[:, 2] / points.range_m))
    np.testing.assert_allclose(elevation, ELEVATION, atol=3.0)


def test_the_papers_printed_minus_sign_gives_a_wrong_elevation():
    u = directions(AZIMUTH, ELEVATION)
    k, p1, p2 = antenna_ffts(steering(u), CONFIG.virtual_array)
    ti = onchip_xyz(RANGE_INDEX, k, p1, p2, CONFIG)
    printed = onchip_xyz(RANGE_INDEX, k, p1, p2, CONFIG, elevation_phase_sign=-1)
    wrapped = np.angle(np.exp(1j * (printed.w_z - ti.w_z)))
    # The printed sign leaves a 4·w_x phase error: right only on boresight (w_x = 0).
    np.testing.assert_allclose(wrapped, np.angle(np.exp(1j * 4 * ti.w_x)), atol=1e-9)
    off_boresight = k != 0
    assert np.all(np.abs(printed.w_z / np.pi - u[:, 2])[off_boresight] > 0.05)
    assert np.abs(printed.w_z[~off_boresight] - ti.w_z[~off_boresight]).max() < 1e-9


def test_points_outside_the_sphere_are_clipped_to_y_zero_and_marked():
    # w_x near π and a large elevation phase: x² + z² > R².
    points = onchip_xyz(
        np.array([100, 100]),
        np.array([31, 0]),
        np.array([1 + 0j, 1 + 0j]),
        np.exp(-1j * np.array([2.5, 0.5])),
        CONFIG,
        elevation_offset=0,
    )
    np.testing.assert_array_equal(points.clipped, [True, False])
    assert points.num_clipped == 1 and points.xyz[0, 1] == 0.0 and points.xyz[1, 1] > 0


def test_two_tx_arrays_have_no_elevation_row_and_give_z_zero():
    two_tx = RadarConfig(
        chirps=[
            {"start_index": 0, "end_index": 0, "tx_enable_mask": 1},
            {"start_index": 1, "end_index": 1, "tx_enable_mask": 4},
        ],
        frame={"chirp_start": 0, "chirp_end": 1},
        channel={"tx_mask": 5},
    )
    va = two_tx.virtual_array
    u = directions(np.array([20.0]), np.array([0.0]))
    k, p1, p2 = antenna_ffts(np.exp(1j * np.pi * u[:, :1] * va.azimuth), va)
    assert p2 is None
    points = onchip_xyz(np.array([50]), k, p1, p2, two_tx)
    assert points.xyz[0, 2] == 0.0
    assert points.w_x[0] / np.pi == pytest.approx(u[0, 0], abs=1.0 / N)


def test_azimuth_indices_past_the_middle_are_negative_angles():
    np.testing.assert_array_equal(signed_bin(np.array([0, 1, 31, 32, 33, 63]), 64), [0, 1, 31, -32, -31, -1])
    a = onchip_xyz(np.array([10]), np.array([60]), np.array([1 + 0j]), None, CONFIG)
    b = onchip_xyz(np.array([10]), np.array([-4]), np.array([1 + 0j]), None, CONFIG)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert a.xyz[0, 0] < 0


def test_inputs_that_do_not_fit_raise_onchip_errors():
    with pytest.raises(OnChipError, match="sample rate, chirp slope and range FFT size"):
        onchip_xyz(np.array([1]), np.array([0]), np.array([1j]), None)
    with pytest.raises(OnChipError, match="one length"):
        onchip_xyz(np.array([1, 2]), np.array([0]), np.array([1j]), None, CONFIG)
    with pytest.raises(OnChipError, match=r"channels must be \(M, 12\)"):
        antenna_ffts(np.ones((3, 8)), CONFIG.virtual_array)
