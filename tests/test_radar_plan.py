"""The reusable FramePlan / SpectrumPlan path gives what the plain functions give, frame after frame."""

import numpy as np
import pytest
import scipy.fft

from agents.radar import cfar as C
from agents.radar import chain as CH
from agents.radar import processing as P
from agents.radar.config import RadarConfig
from agents.radar.simulate import Target, simulate_frame


@pytest.mark.parametrize("length", [16, 15])
def test_the_shifted_doppler_window_gives_the_fftshifted_spectrum(length):
    x = np.random.default_rng(0).standard_normal((length, 3)) + 1j * np.random.default_rng(1).standard_normal(
        (length, 3)
    )
    w = P.window("hann", length)
    expected = scipy.fft.fftshift(scipy.fft.fft(x * w[:, None], axis=0), axes=0)
    got = scipy.fft.fft(x * P.shifted_doppler_window("hann", length)[:, None], axis=0)
    np.testing.assert_allclose(got, expected, atol=1e-5 * np.abs(expected).max())


@pytest.mark.parametrize("clutter", [False, True])
@pytest.mark.parametrize("integration", ["log2", "power"])
def test_a_plan_matches_the_plain_stage_functions_over_several_frames(clutter, integration):
    radar = RadarConfig()
    chain = CH.RawChainConfig(clutter_removal=clutter, integration=integration, doppler_window="hann")
    plan = CH.FramePlan(radar, chain)
    for seed in range(3):  # the buffers are reused: every frame must still come out right
        frame = simulate_frame(radar, [Target(range_m=2.0 + seed, velocity_mps=0.5)], snr_db=0.0, rng=seed)
        cube = P.virtual_cube(frame, radar)
        spectrum = P.range_fft(cube, window_name=chain.window, num_range_bins=radar.num_range_bins)
        if clutter:
            spectrum = P.remove_static_clutter(spectrum)
        doppler = P.doppler_fft(spectrum, window_name=chain.doppler_window)
        rd_map = P.integrate(doppler, mode=integration)
        products = plan.run_frame(frame, seed)
        scale = np.abs(doppler).max()
        np.testing.assert_allclose(products.doppler_cube, doppler, atol=1e-5 * scale)
        np.testing.assert_allclose(products.range_doppler, rd_map, rtol=1e-4, atol=1e-3)
        fresh = CH.run_frame(frame, radar, chain, seed).detections
        np.testing.assert_allclose(products.detections.xyz, fresh.xyz)


def test_run_frame_products_are_the_callers_own_arrays():
    radar = RadarConfig()
    first = CH.run_frame(simulate_frame(radar, [Target(range_m=2.0)], 0.0, rng=1), radar)
    kept = first.range_doppler.copy()
    CH.run_frame(simulate_frame(radar, [Target(range_m=5.0)], 0.0, rng=2), radar)
    np.testing.assert_array_equal(first.range_doppler, kept)


def test_peak_grouping_matches_the_neighbour_by_neighbour_definition():
    rng = np.random.default_rng(3)
    rd_map = rng.standard_normal((16, 20)).astype(np.float32)
    d, r = np.nonzero(rng.random((16, 20)) < 0.3)
    for range_dim, doppler_dim in [(True, True), (True, False), (False, True)]:
        keep = P.peak_grouping(rd_map, d, r, range_dim=range_dim, doppler_dim=doppler_dim)
        for i in range(len(d)):
            ok = True
            for dd in (-1, 0, 1) if doppler_dim else (0,):
                for dr in (-1, 0, 1) if range_dim else (0,):
                    rn = r[i] + dr
                    if (dd, dr) != (0, 0) and 0 <= rn < 20:
                        ok &= bool(rd_map[d[i], r[i]] >= rd_map[(d[i] + dd) % 16, rn])
            assert keep[i] == ok


@pytest.mark.parametrize("width", [1, 2, 5, 8, 13])
@pytest.mark.parametrize("axis", [0, 1])
def test_box_sums_along_either_axis(width, axis):
    x = np.random.default_rng(width).standard_normal((21, 17))
    got = C._box_sums(x, width, axis)
    moved = np.moveaxis(x, axis, -1)
    expected = np.stack([moved[..., j : j + width].sum(axis=-1) for j in range(moved.shape[-1] - width + 1)], axis=-1)
    np.testing.assert_allclose(got, np.moveaxis(expected, -1, axis), atol=1e-12)
