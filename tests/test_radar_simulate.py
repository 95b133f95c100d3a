"""agents.radar.simulate: the FMCW beat signal of point targets, its noise, ghosts and target files."""

import json

import numpy as np
import pytest

from agents.radar import processing as P
from agents.radar.config import SPEED_OF_LIGHT, FrameCfg, ProfileCfg, RadarConfig
from agents.radar.simulate import (
    Multipath,
    Target,
    TargetsFileError,
    read_targets,
    simulate_frame,
)

# IWR1443, 3 Tx (Tx0, Tx2, Tx1), 16 loops × 12 channels × 64 samples.
RADAR = RadarConfig(profile=ProfileCfg(num_adc_samples=64, ramp_end_time_us=30.0), frame=FrameCfg(num_loops=16))


def test_the_frame_has_the_dca1000_shape_and_is_deterministic_for_a_seed():
    scene = [Target(range_m=2.0, azimuth_rad=0.2)]
    a = simulate_frame(RADAR, scene, snr_db=10.0, rng=7)
    b = simulate_frame(RADAR, scene, snr_db=10.0, rng=np.random.default_rng(7))
    c = simulate_frame(RADAR, scene, snr_db=10.0, rng=8)
    assert a.shape == (RADAR.num_chirps_per_frame, RADAR.num_rx, RADAR.num_samples) and a.dtype == np.complex64
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_the_beat_frequency_is_2_s_r_over_c():
    r = 3.0
    frame = simulate_frame(RADAR, [Target(range_m=r)], None)
    beat = np.diff(np.unwrap(np.angle(frame[0, 0]))) * RADAR.sample_rate_hz / (2 * np.pi)
    np.testing.assert_allclose(beat, 2 * RADAR.slope_hz_per_s * r / SPEED_OF_LIGHT, rtol=1e-4)
    spectrum = P.range_fft(P.virtual_cube(frame, RADAR))
    assert np.argmax(np.abs(spectrum[0, 0])) == round(r / RADAR.range_resolution_m)


def test_channel_phases_follow_the_shared_convention_exp_plus_j_pi_of_a_ux_plus_e_uz():
    target = Target(range_m=2.0, azimuth_rad=0.3, elevation_rad=0.2)
    ux, _, uz = target.direction
    cube = P.virtual_cube(simulate_frame(RADAR, [target], None), RADAR)
    array = RADAR.virtual_array
    # the first loop, first sample; remove the motion-free common phase of channel 0 (slot 0)
    phase = np.angle(cube[0, :, 0] * np.conj(cube[0, 0, 0]))
    expected = np.angle(np.exp(1j * np.pi * (array.azimuth * ux + array.elevation * uz)))
    np.testing.assert_allclose(np.angle(np.exp(1j * (phase - expected))), 0.0, atol=1e-4)


def test_the_doppler_phase_advances_4_pi_v_t_over_lambda_from_chirp_to_chirp():
    v = 1.7
    frame = simulate_frame(RADAR, [Target(range_m=2.0, velocity_mps=v)], None)
    chirp_s = (RADAR.profile.idle_time_us + RADAR.profile.ramp_end_time_us) * 1e-6
    step = np.angle(frame[1:, 0, 0] * np.conj(frame[:-1, 0, 0]))
    # consecutive chirps are different Tx slots: remove their array phase (boresight target: none) and compare
    expected = 4 * np.pi * v * chirp_s / RADAR.wavelength_m
    np.testing.assert_allclose(np.angle(np.exp(1j * (step - expected))), 0.0, atol=1e-4)


def test_snr_db_is_the_per_sample_ratio_of_a_unit_rcs_target_to_the_noise_power():
    rng = np.random.default_rng(0)
    noise = simulate_frame(RADAR, [], snr_db=6.0, rng=rng)
    assert np.mean(np.abs(noise) ** 2) == pytest.approx(10 ** (-0.6), rel=0.02)
    clean = simulate_frame(RADAR, [Target(range_m=2.0, rcs=2.0)], None)
    np.testing.assert_allclose(np.abs(clean), 2.0, rtol=1e-5)  # rcs is the amplitude factor


def test_real_sampling_keeps_only_the_real_part():
    real = RADAR.model_copy(update={"adc": RADAR.adc.model_copy(update={"adc_output_fmt": 0})})
    frame = simulate_frame(real, [Target(range_m=2.0)], snr_db=10.0, rng=1)
    assert np.all(frame.imag == 0)
    spectrum = P.range_fft(P.virtual_cube(frame, real), complex_sampling=False)
    assert spectrum.shape[-1] == 32
    assert np.argmax(np.abs(spectrum[0, 0])) == round(2.0 / real.range_resolution_m)


def test_adc_scale_quantises_to_int16_counts():
    frame = simulate_frame(RADAR, [Target(range_m=2.0)], snr_db=20.0, rng=1, adc_scale=1000.0)
    np.testing.assert_array_equal(frame.real, np.round(frame.real))
    assert np.abs(frame.real).max() <= 32767
    loud = simulate_frame(RADAR, [Target(range_m=2.0, rcs=100.0)], None, adc_scale=1000.0)
    assert loud.real.max() == 32767  # clipped, as a saturated ADC is


def test_a_ground_bounce_ghost_appears_farther_weaker_and_mirrored_below_the_floor():
    target = Target.at((0.0, 2.0, 0.0))
    multipath = Multipath(height_m=1.0, reflection=0.5)
    (ghost,) = multipath.ghosts([target])
    np.testing.assert_allclose(ghost.position, [0.0, 2.0, -2.0], atol=1e-12)
    assert ghost.range_m == pytest.approx(np.hypot(2.0, 2.0))
    assert ghost.elevation_rad < 0 and ghost.rcs == pytest.approx(0.5)
    frame = simulate_frame(RADAR, [target], None, multipath=multipath)
    profile = np.abs(P.range_fft(P.virtual_cube(frame, RADAR))[0, 0])
    direct, mirror = round(2.0 / RADAR.range_resolution_m), round(ghost.range_m / RADAR.range_resolution_m)
    assert profile[mirror] == pytest.approx(0.5 * profile[direct], rel=0.15)


def test_target_direction_maps_azimuth_and_elevation_into_tis_frame():
    t = Target(range_m=1.0, azimuth_rad=0.4, elevation_rad=-0.3)
    np.testing.assert_allclose(t.direction, [np.cos(-0.3) * np.sin(0.4), np.cos(-0.3) * np.cos(0.4), np.sin(-0.3)])
    back = Target.at(t.position)
    assert (back.azimuth_rad, back.elevation_rad) == pytest.approx((0.4, -0.3))


def test_targets_are_read_from_a_json_list(tmp_path):
    path = tmp_path / "targets.json"
    path.write_text(
        json.dumps([{"range_m": 2.0, "azimuth_rad": 0.1}, {"range_m": 4.0, "velocity_mps": -1.0, "rcs": 0.5}])
    )
    targets = read_targets(path)
    assert [t.range_m for t in targets] == [2.0, 4.0]
    assert targets[1].velocity_mps == -1.0 and targets[0].rcs == 1.0


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"range_m": 2.0}), "expected a JSON list"),
        (json.dumps([{"range_m": 2.0}, {"azimuth_rad": 0.1}]), "target 1, range_m"),
        (json.dumps([{"range_m": -1.0}]), "target 0, range_m"),
        (json.dumps([{"range_m": 1.0, "speed": 3}]), "target 0, speed"),
        (json.dumps([3]), "target 0 must be an object"),
    ],
)
def test_bad_targets_files_name_the_target_and_field(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(TargetsFileError, match=message) as err:
        read_targets(path)
    assert str(path) in str(err.value)


def test_a_missing_targets_file_is_a_targets_file_error(tmp_path):
    with pytest.raises(TargetsFileError, match="cannot read"):
        read_targets(tmp_path / "none.json")
