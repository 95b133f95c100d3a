"""agents.radar.chain (with processing and angles): simulated ADC frames → points, checked against the truth."""

from pathlib import Path

import numpy as np
import pytest

from agents.radar import angles as A
from agents.radar import cfar as C
from agents.radar import chain as CH
from agents.radar import processing as P
from agents.radar.config import ChirpCfg, FrameCfg, ProfileCfg, RadarConfig, read_cfg
from agents.radar.simulate import Target, integration_gain_db, simulate_frame

RADAR_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "radar"
needs_cfgs = pytest.mark.skipif(not RADAR_DATA.is_dir(), reason=f"needs the shared radar configs in {RADAR_DATA}")

# A small IWR1443 3-Tx config (Tx0, Tx2, Tx1: 8 azimuth + 4 elevated channels): 32 loops × 12 channels × 128
# samples, 4.4 cm range bins to 5.7 m, 0.42 m/s Doppler bins to ±6.8 m/s.
SMALL = RadarConfig(
    profile=ProfileCfg(num_adc_samples=128, ramp_end_time_us=40.0, adc_start_time_us=6.0, idle_time_us=7.0),
    frame=FrameCfg(num_loops=32, frame_periodicity_ms=50.0),
)


def _near(det, target: Target, radar: RadarConfig, bins: float = 1.0) -> np.ndarray:
    """Which points lie within `bins` range bins and Doppler bins of a target."""
    r = np.linalg.norm(det.xyz, axis=1)
    return (np.abs(r - target.range_m) <= bins * radar.range_resolution_m + 1e-9) & (
        np.abs(det.velocity - target.velocity_mps) <= bins * radar.velocity_resolution_mps + 1e-9
    )


def _azimuth(xyz: np.ndarray) -> np.ndarray:
    return np.arctan2(xyz[:, 0], xyz[:, 1])


def _random_scene(rng: np.random.Generator, radar: RadarConfig, n: int = 3) -> list[Target]:
    """n targets in distinct range bins (≥ 12 apart), anywhere in ±50° azimuth and ±0.8 of the velocity span."""
    bins = rng.permutation(np.arange(10, radar.num_range_bins - 12, 12))[:n] + rng.uniform(-0.4, 0.4, n)
    return [
        Target(
            range_m=float(b * radar.range_resolution_m),
            azimuth_rad=float(rng.uniform(-0.87, 0.87)),
            velocity_mps=float(rng.uniform(-0.8, 0.8) * radar.max_velocity_mps),
        )
        for b in bins
    ]


# --------------------------------------------------------------------------- synthetic targets


def test_random_targets_come_back_within_one_range_bin_and_the_azimuth_resolution():
    rng = np.random.default_rng(2024)
    errors_r, errors_az, missed = [], [], 0
    for _ in range(30):
        scene = _random_scene(rng, SMALL)
        det = CH.process_frame(simulate_frame(SMALL, scene, snr_db=0.0, rng=rng), SMALL)
        for t in scene:
            near = _near(det, t, SMALL, bins=1.0)
            if not near.any():
                missed += 1
                continue
            best = np.flatnonzero(near)[np.argmin(np.abs(_azimuth(det.xyz[near]) - t.azimuth_rad))]
            errors_r.append(abs(np.linalg.norm(det.xyz[best]) - t.range_m))
            errors_az.append(abs(_azimuth(det.xyz[best : best + 1])[0] - t.azimuth_rad))
    assert missed == 0
    assert max(errors_r) <= SMALL.range_resolution_m
    assert max(errors_az) < SMALL.azimuth_resolution_rad  # 2/8 rad


def test_at_least_95_percent_of_targets_are_detected_at_15_db_snr():
    """15 dB in one channel's range-Doppler cell: the per-sample SNR is 15 dB minus the FFT gains (≈34 dB here).

    At the simulator's per-sample definition 15 dB would be ≈49 dB in the cell; this is the demanding reading.
    The CFAR offset is 10 dB: the thesis's 15 dB threshold detects only ~10 % of 15 dB targets (straddle loss).
    """
    rng = np.random.default_rng(15)
    chain = CH.RawChainConfig(offset_db=10.0)
    per_sample = 15.0 - integration_gain_db(SMALL, chain.window, chain.doppler_window)
    hits = total = spurious = 0
    for _ in range(40):
        scene = _random_scene(rng, SMALL)
        det = CH.process_frame(simulate_frame(SMALL, scene, snr_db=per_sample, rng=rng), SMALL, chain)
        near = np.zeros(len(det), dtype=bool)
        for t in scene:
            found = _near(det, t, SMALL, bins=1.5)
            hits += bool(found.any())
            near |= np.abs(np.linalg.norm(det.xyz, axis=1) - t.range_m) <= 2 * SMALL.range_resolution_m
        total += len(scene)
        spurious += int((~near).sum())
    assert hits / total >= 0.95, f"{hits}/{total} detected"
    assert spurious <= 0.05 * total


def test_noise_alone_through_simulator_and_ffts_gives_the_design_false_alarm_rate():
    # one Tx, one Rx and rectangular windows: every range-Doppler cell is independent exponential noise power,
    # so the CA factor for the 2-D ring holds exactly; 4 frames × 64 × 512 cells ≈ 1.3·10⁵ cells
    radar = RadarConfig(
        profile=ProfileCfg(num_adc_samples=512, ramp_end_time_us=120.0),
        chirps=(ChirpCfg(start_index=0, end_index=0, tx_enable_mask=1),),
        frame=FrameCfg(chirp_start=0, chirp_end=0, num_loops=64),
        channel={"rx_mask": 1, "tx_mask": 1},
    )
    guard, training, pfa = (1, 2), (3, 6), 1e-3
    ring = (2 * 4 + 1) * (2 * 8 + 1) - 3 * 5
    chain = CH.RawChainConfig(
        window="rect",
        doppler_window="rect",
        guard=guard,
        training=training,
        offset_db=C.factor_to_offset_db(C.ca_threshold_factor(ring, pfa)),
        range_cyclic=True,
    )
    rng = np.random.default_rng(99)
    alarms = cells = 0
    for _ in range(4):
        products = CH.run_frame(simulate_frame(radar, [], snr_db=0.0, rng=rng), radar, chain)
        alarms += int(products.cfar.detections.sum())
        cells += products.cfar.detections.size
    rate = alarms / cells
    assert pfa / 2 < rate < pfa * 2, f"false-alarm rate {rate:.2e} for design {pfa:.0e}"


def test_the_theses_metric_puts_the_points_of_a_subject_2_m_in_front_inside_its_box():
    """Thesis §5: points within x ± 0.5 m, y ± 0.5 m, z ± 1 m of a subject 2 m in front of a radar at h = 1 m.

    Convention: the thesis's §4.2.5 axes (radar at (0, 0, h), Y forward, Z up), so the subject stands at
    (0, 2, 1). Scatterers over the body, radar frame (radar at the origin): chest, head, knees, feet, each in
    its own range cell (≥ 3 bins apart). Several scatterers in one cell mix their phases and the elevation
    from the phase fails, which is the thesis's §6 point about angle resolution.
    """
    h = 1.0
    body = [(0.1, 1.72, 0.3), (0.0, 1.93, 0.72), (-0.1, 2.3, -0.5), (0.05, 2.45, -0.95)]
    scene = [Target.at(p, rcs=1.0) for p in body]  # positions relative to the radar
    chain = CH.RawChainConfig(axes="thesis", height_m=h)
    rng = np.random.default_rng(3)
    inside = total = 0
    for frame in range(5):
        det = CH.process_frame(simulate_frame(SMALL, scene, snr_db=-10.0, rng=rng), SMALL, chain, frame)
        box = (np.abs(det.xyz[:, 0]) <= 0.5) & (np.abs(det.xyz[:, 1] - 2.0) <= 0.5) & (np.abs(det.xyz[:, 2] - h) <= 1.0)
        assert box.sum() >= 3
        inside += int(box.sum())
        total += len(det)
    assert inside == total


def test_mobf_separates_two_targets_in_one_range_doppler_cell():
    scene = [Target(range_m=3.0, azimuth_rad=-0.35), Target(range_m=3.0, azimuth_rad=0.4, rcs=0.8)]
    frame = simulate_frame(SMALL, scene, snr_db=0.0, rng=5)
    single = CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=False))
    both = CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=True, mobf_threshold=0.5))
    assert len(single) == 1
    assert len(both) == 2
    np.testing.assert_allclose(np.sort(_azimuth(both.xyz)), [-0.35, 0.4], atol=0.05)


def test_mobf_reports_no_second_point_below_its_threshold():
    scene = [Target(range_m=3.0, azimuth_rad=-0.35), Target(range_m=3.0, azimuth_rad=0.4, rcs=0.5)]
    frame = simulate_frame(SMALL, scene, snr_db=0.0, rng=5)
    # power ratio 0.25 < 0.5
    assert len(CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=True, mobf_threshold=0.5))) == 1


def test_the_azimuth_elevation_map_returns_two_points_where_the_single_peak_path_returns_one():
    scene = [
        Target(range_m=2.5, azimuth_rad=-0.4, elevation_rad=0.1),
        Target(range_m=2.5, azimuth_rad=0.35, elevation_rad=0.1),
    ]
    frame = simulate_frame(SMALL, scene, snr_db=0.0, rng=6)
    single = CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=False))
    azel = CH.process_frame(frame, SMALL, CH.RawChainConfig(azel=True))
    assert len(single) == 1
    assert len(azel) == 2
    np.testing.assert_allclose(np.sort(_azimuth(azel.xyz)), [-0.4, 0.35], atol=0.06)


def test_azel_map_gives_one_point_for_one_target_with_its_elevation():
    target = Target(range_m=2.0, azimuth_rad=0.2, elevation_rad=0.3)
    det = CH.process_frame(simulate_frame(SMALL, [target], snr_db=0.0, rng=1), SMALL, CH.RawChainConfig(azel=True))
    assert len(det) == 1
    # elevation u-bin is 2/16: the 2-row aperture resolves it coarsely
    assert det.xyz[0, 2] / 2.0 == pytest.approx(np.sin(0.3), abs=1 / 16 + 0.02)


@pytest.mark.parametrize("velocity", [2.3, -3.1, 0.0])
def test_a_moving_target_has_the_right_velocity_sign_and_magnitude_within_one_doppler_bin(velocity):
    det = CH.process_frame(simulate_frame(SMALL, [Target(range_m=2.0, velocity_mps=velocity)], 0.0, rng=2), SMALL)
    assert len(det) == 1
    assert abs(det.velocity[0] - velocity) <= SMALL.velocity_resolution_mps


def test_elevation_from_the_phase_has_the_sign_of_tis_code_not_the_papers():
    target = Target(range_m=2.0, azimuth_rad=0.25, elevation_rad=0.2)
    frame = simulate_frame(SMALL, [target], snr_db=10.0, rng=1)
    det = CH.process_frame(frame, SMALL)
    assert len(det) == 1 and det.xyz[0] == pytest.approx(target.position, abs=0.05)
    # the same P1, P2 with the paper's exp(−2j·w_x) misses the elevation by 4·w_x/π in u
    products = CH.run_frame(frame, SMALL)
    vectors = CH.channel_vectors(
        products.doppler_cube, products.doppler_rows, products.range_bins, products.doppler, SMALL, CH.RawChainConfig()
    )
    array = SMALL.virtual_array
    spectrum = A.azimuth_spectrum(vectors, array, 64)
    k = int(np.argmax(np.abs(spectrum[0])))
    w_x = np.pi * A.bin_to_u(k, 64)
    p1 = spectrum[0, k]
    p2 = np.sum(vectors[0, array.elevation_channels] * np.exp(-1j * w_x * np.arange(4)))
    ti = -np.angle(p1 * np.conj(p2) * np.exp(+2j * w_x)) / np.pi
    paper = -np.angle(p1 * np.conj(p2) * np.exp(-2j * w_x)) / np.pi
    assert ti == pytest.approx(np.sin(0.2), abs=0.02)
    assert abs(paper - np.sin(0.2)) > 0.3


# Doppler offsets between bins, in bins: the whole bin is wrong by up to half a bin, which the TDM correction turns
# into up to 2π·0.5·2/(32·3) rad of motion phase on the elevated slot, about a degree of elevation on SMALL.
BETWEEN_BINS = (-7.5, -6.75, -3.25, 2.25, 2.5, 5.5, 5.75, 9.4)


def test_interpolated_doppler_rows_meet_the_vertex_of_a_log_parabola():
    rows = np.arange(8)
    true = 3.3
    power = np.exp(-((rows - true) ** 2))[:, None]  # a Gaussian lobe: its log is a parabola, vertex at 3.3
    got = P.interpolated_doppler_rows(power, np.array([3, 4]), np.array([0, 0]))
    np.testing.assert_allclose(got, [true, true], atol=1e-9)  # from the peak and from the cell beside it
    log_map = np.log2(power)
    np.testing.assert_allclose(P.interpolated_doppler_rows(log_map, np.array([3]), np.array([0]), log_map=True), [true])
    valley = (1.0 + (rows - 3.0) ** 2)[:, None]  # no peak: the cell keeps its row
    assert P.interpolated_doppler_rows(valley, np.array([3]), np.array([0]))[0] == 3.0


@pytest.mark.parametrize("integration", ["power", "log2"])
def test_a_target_between_doppler_bins_gets_its_fractional_velocity(integration):
    chain = CH.RawChainConfig(mobf=False, integration=integration, offset_db=10.0)
    for k in BETWEEN_BINS:
        target = Target(range_m=2.0, velocity_mps=k * SMALL.velocity_resolution_mps, azimuth_rad=0.1)
        det = CH.process_frame(simulate_frame(SMALL, [target], snr_db=10.0, rng=3), SMALL, chain)
        assert len(det) == 1
        # Hann's lobe is nearly Gaussian: 0.016 bin at worst from the interpolation, the rest noise
        assert det.velocity[0] / SMALL.velocity_resolution_mps == pytest.approx(k, abs=0.03)


@pytest.mark.parametrize("elevation_deg", [12.0, 0.0])
def test_the_elevation_of_a_target_between_doppler_bins_is_within_half_a_degree(elevation_deg):
    """The TDM correction uses the fractional Doppler: with the whole bin a 12° target read 11.1–13.0° here.

    (10.0–13.9° on short_range_3D.cfg's 16 loops, the issue's 10.2°; now 11.8–12.2° there.)
    """
    errors = []
    for k in BETWEEN_BINS:
        for azimuth in (-0.3, 0.1):
            target = Target(
                range_m=2.0,
                velocity_mps=k * SMALL.velocity_resolution_mps,
                azimuth_rad=azimuth,
                elevation_rad=np.radians(elevation_deg),
            )
            frame = simulate_frame(SMALL, [target], snr_db=10.0, rng=4)
            det = CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=False))
            assert len(det) == 1
            errors.append(np.degrees(np.arcsin(det.xyz[0, 2] / np.linalg.norm(det.xyz[0]))) - elevation_deg)
    assert np.max(np.abs(errors)) < 0.5, np.round(errors, 2)


@pytest.mark.parametrize("strong_rcs", [5.0, 20.0, 100.0])
def test_a_strong_and_a_weak_target_on_one_range_give_exactly_two_points(strong_rcs):
    """Range-only CFAR (TI's xWR14xx cfarCfg): nothing compares Doppler rows, so Doppler sidelobes must be low.

    The strong target sits half-way between bins, where a rectangular window's sidelobes are highest; the
    weak one is 14, 26 or 40 dB below it at the same range. Hann's sidelobes (−31 dB, falling fast) stay out.
    """
    dv = SMALL.velocity_resolution_mps
    scene = [
        Target(range_m=2.5, velocity_mps=2.5 * dv, azimuth_rad=0.2, rcs=strong_rcs),
        Target(range_m=2.5, velocity_mps=-4.0 * dv, azimuth_rad=-0.3, rcs=1.0),
    ]
    chain = CH.RawChainConfig(cfar_dimensions="range", cfar_kind="caso")
    for seed in range(3):
        det = CH.process_frame(simulate_frame(SMALL, scene, snr_db=0.0, rng=seed), SMALL, chain)
        assert len(det) == 2, np.round(det.velocity / dv, 2)
        np.testing.assert_allclose(np.sort(det.velocity) / dv, [-4.0, 2.5], atol=0.05)


def test_a_rectangular_doppler_window_lets_a_strong_targets_sidelobes_through_as_ghosts():
    dv = SMALL.velocity_resolution_mps
    scene = [
        Target(range_m=2.5, velocity_mps=2.5 * dv, azimuth_rad=0.2, rcs=5.0),
        Target(range_m=2.5, velocity_mps=-4.0 * dv, azimuth_rad=-0.3, rcs=1.0),
    ]
    chain = CH.RawChainConfig(cfar_dimensions="range", cfar_kind="caso", doppler_window="rect")
    det = CH.process_frame(simulate_frame(SMALL, scene, snr_db=0.0, rng=0), SMALL, chain)
    ghosts = np.min(np.abs(det.velocity[:, None] / dv - np.array([2.5, -4.0])), axis=1) > 1.0
    assert ghosts.any() and np.all(np.abs(np.linalg.norm(det.xyz[ghosts], axis=1) - 2.5) < SMALL.range_resolution_m)


def test_an_unknown_window_name_is_refused_by_the_chain_config():
    with pytest.raises(ValueError, match="unknown window 'hanning-ish'"):
        CH.RawChainConfig(doppler_window="hanning-ish")


def test_tdm_phase_correction_keeps_a_fast_target_at_its_azimuth():
    # 6 m/s is 14 Doppler bins: slot 1 (Tx2, the row's right half) lags slot 0 by 0.93 rad of motion phase
    target = Target(range_m=2.0, azimuth_rad=0.0, velocity_mps=6.0)
    frame = simulate_frame(SMALL, [target], snr_db=10.0, rng=1)
    corrected = CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=False))
    raw = CH.process_frame(frame, SMALL, CH.RawChainConfig(mobf=False, tdm_correction=False))
    assert len(corrected) == len(raw) == 1
    assert abs(_azimuth(corrected.xyz)[0]) < 0.02  # within half an angle-FFT bin
    assert abs(_azimuth(raw.xyz)[0]) > 0.06


def test_clutter_removal_drops_a_static_target_and_keeps_a_moving_one():
    scene = [Target(range_m=2.0), Target(range_m=3.0, velocity_mps=1.5)]
    frame = simulate_frame(SMALL, scene, snr_db=-5.0, rng=4)
    kept = CH.process_frame(frame, SMALL, CH.RawChainConfig(clutter_removal=True))
    assert np.any(_near(kept, scene[1], SMALL))
    assert not np.any(_near(kept, scene[0], SMALL, bins=2))


def test_peak_grouping_keeps_one_cell_of_a_target_that_spreads_into_its_neighbours():
    target = Target(
        range_m=2.0 + 0.5 * SMALL.range_resolution_m, velocity_mps=0.5 * SMALL.velocity_resolution_mps, rcs=30.0
    )
    frame = simulate_frame(SMALL, [target], snr_db=0.0, rng=8)
    grouped = CH.run_frame(frame, SMALL, CH.RawChainConfig(peak_grouping=True, mobf=False))
    ungrouped = CH.run_frame(frame, SMALL, CH.RawChainConfig(peak_grouping=False, mobf=False))
    assert len(ungrouped.range_bins) > 2
    assert len(grouped.range_bins) == 1


def test_thesis_axes_are_tis_axes_raised_by_the_radar_height():
    target = Target(range_m=3.0, azimuth_rad=-0.3, elevation_rad=0.15)
    frame = simulate_frame(SMALL, [target], snr_db=10.0, rng=1)
    ti = CH.process_frame(frame, SMALL, CH.RawChainConfig())
    thesis = CH.process_frame(frame, SMALL, CH.RawChainConfig(axes="thesis", height_m=1.2))
    np.testing.assert_allclose(thesis.xyz, ti.xyz + [0.0, 0.0, 1.2], atol=1e-9)


def test_to_cartesian_follows_the_radar_papers_equations_4_to_6():
    r, ux, uz = np.array([2.0, 4.0]), np.array([0.5, -0.25]), np.array([0.0, 0.5])
    xyz = A.to_cartesian(r, ux, uz)
    np.testing.assert_allclose(xyz[:, 0], r * ux)
    np.testing.assert_allclose(xyz[:, 2], r * uz)
    np.testing.assert_allclose(xyz[:, 1], np.sqrt(r**2 - (r * ux) ** 2 - (r * uz) ** 2))


def test_real_sampling_runs_the_chain_on_the_positive_half_of_the_spectrum():
    real = SMALL.model_copy(update={"adc": SMALL.adc.model_copy(update={"adc_output_fmt": 0})})
    target = Target(range_m=1.5, azimuth_rad=0.2)
    products = CH.run_frame(simulate_frame(real, [target], snr_db=0.0, rng=9), real)
    assert products.range_doppler.shape == (32, 64)
    assert len(products.detections) == 1
    assert np.linalg.norm(products.detections.xyz[0]) == pytest.approx(1.5, abs=real.range_resolution_m)


def test_process_frames_numbers_each_frames_points():
    frames = np.stack([simulate_frame(SMALL, [Target(range_m=2.0)], 0.0, rng=i) for i in range(3)])
    det = CH.process_frames(frames, SMALL, first_frame=10)
    assert sorted(set(det.frame.tolist())) == [10, 11, 12]


def test_the_range_doppler_map_has_zero_velocity_in_the_middle_row():
    products = CH.run_frame(simulate_frame(SMALL, [Target(range_m=2.0)], None), SMALL)
    row, col = np.unravel_index(np.argmax(products.range_doppler), products.range_doppler.shape)
    assert row == SMALL.num_loops // 2
    assert col == round(2.0 / SMALL.range_resolution_m)


def test_log2_integration_runs_with_the_threshold_in_db():
    det = CH.process_frame(
        simulate_frame(SMALL, [Target(range_m=2.0)], 0.0, rng=3),
        SMALL,
        CH.RawChainConfig(integration="log2", offset_db=10.0),
    )
    assert len(det) == 1 and det.snr_db[0] > 10.0


def test_range_azimuth_map_peaks_at_the_targets_range_and_azimuth():
    target = Target(range_m=2.5, azimuth_rad=0.3)
    products = CH.run_frame(simulate_frame(SMALL, [target], None), SMALL)
    cube = products.doppler_cube * P.tdm_phase_correction(np.full(1, SMALL.num_loops // 2), SMALL)[0][None, :, None]
    ra = A.range_azimuth_map(cube, SMALL.num_loops // 2, SMALL.virtual_array, 64)
    r, k = np.unravel_index(np.argmax(ra), ra.shape)
    assert r == round(2.5 / SMALL.range_resolution_m)
    assert np.arcsin(A.bin_to_u(k, 64)) == pytest.approx(0.3, abs=0.04)


@needs_cfgs
def test_chain_settings_come_from_the_cfg_commands():
    cfg = read_cfg(RADAR_DATA / "1443config.cfg")
    chain = CH.RawChainConfig.from_radar_config(cfg)
    # cfarCfg 0 2 8 4 3 0 1280: range direction, CASO, 8 training, 4 guard, 15 dB
    assert (chain.cfar_kind, chain.cfar_dimensions, chain.training[1], chain.guard[1]) == ("caso", "range", 8, 4)
    assert chain.offset_db == pytest.approx(15.0)
    assert (chain.min_range_bin, chain.max_range_bin) == (1, 229)  # peakGrouping 1 1 1 1 229
    assert chain.mobf and chain.mobf_threshold == 0.5  # multiObjBeamForming 1 0.5
    assert not chain.clutter_removal
    target = Target(range_m=3.0, azimuth_rad=0.2)
    det = CH.process_frame(simulate_frame(cfg, [target], 0.0, rng=1), cfg, chain)
    assert len(det) == 1 and det.xyz[0] == pytest.approx(target.position, abs=0.1)


@needs_cfgs
def test_the_3_tx_cfg_runs_end_to_end_with_elevation():
    cfg = read_cfg(RADAR_DATA / "short_range_3D.cfg")
    target = Target(range_m=2.0, azimuth_rad=-0.2, elevation_rad=0.25, velocity_mps=1.2)
    det = CH.process_frame(simulate_frame(cfg, [target], 0.0, rng=1), cfg, CH.RawChainConfig.from_radar_config(cfg))
    assert len(det) == 1
    assert det.xyz[0] == pytest.approx(target.position, abs=0.1)
    assert det.velocity[0] == pytest.approx(1.2, abs=cfg.velocity_resolution_mps)


def test_a_frame_of_the_wrong_shape_is_refused():
    with pytest.raises(P.CubeError, match="shape"):
        CH.process_frame(np.zeros((10, 4, 128), np.complex64), SMALL)
