"""The INS/GNSS error-state Kalman filter (agents.estimation) against a known truth.

The truth is a lawnmower flown in coordinated turns (no sideslip): four 15 s
north/south legs at 8 m/s joined by alternating 10 s half-turns, with a
gentle ±2 m climb and descent, 90 s in all. Its IMU samples and GNSS fixes
come from the SITL's own error model (agents.sitl.errors): a receiver with a
bias of a few metres, a slow wander and white noise, and a MEMS IMU with
biases. The truth's exact body rates and specific force (derived from the
heading, bank and acceleration) check that the generator measures it right.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pydantic
import pytest

from agents.estimation import (
    EstimationError,
    GnssFixes,
    ImuSamples,
    InitialState,
    InsGnssConfig,
    InsGnssFilter,
    align_static,
    quat_from_euler_ned,
    run_ins_gnss,
)
from agents.platforms import euler_from_quat_ned
from agents.sim.flights import lawnmower, tilt_heading_errors
from agents.sitl.errors import ErrorModel, gnss_measurements, imu_measurements, true_imu
from mapping.pose import (
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
)

G = 9.80665
IMU_HZ, GNSS_HZ = 50.0, 20.0
# The SITL's error model (agents.sitl.errors): a biased receiver with a slow wander, a MEMS IMU with biases.
VEHICLE = ErrorModel.per_vehicle(seed=11)
NO_WANDER = VEHICLE.model_copy(update={"gnss_walk_m": 0.0})  # white noise + bias only: the noise is measurable
UNBIASED = NO_WANDER.model_copy(update={"gnss_bias_m": (0.0, 0.0, 0.0)})  # for consistency checks against truth


TRUTH = lawnmower(rate=IMU_HZ)


def measure(seed, model=VEHICLE):
    """The vehicle's IMU (50 Hz) and GNSS fixes (20 Hz) along the truth, by the SITL's own error model.

    Drawn once per seed and model (about a second each) and shared by the tests that read them."""
    key = (seed, model.model_dump_json())
    if key not in _MEASURED:
        _MEASURED[key] = _measure(seed, model)
    return _MEASURED[key]


_MEASURED: dict = {}


def _measure(seed, model):
    t, p, _, q, _, _ = TRUTH
    rng = np.random.default_rng(seed)
    imu = ImuSamples(*imu_measurements(t, p, q, model, rng))
    fix_times, fixes, sigma = gnss_measurements(p, t, model, rng)
    gnss = GnssFixes(fix_times, fixes, sigma)
    truth_at_fixes = np.stack([np.interp(fix_times, t, p[:, k]) for k in range(3)], 1)
    for shared in (imu.times, imu.gyro_frd, imu.accel_frd, gnss.times, gnss.position_ned, gnss.sigma_m, truth_at_fixes):
        shared.flags.writeable = False  # shared between tests: none may change them
    return imu, gnss, truth_at_fixes


def config(model=VEHICLE):
    return InsGnssConfig.matching(model)


def test_the_measurements_are_of_this_truth():
    t, p, _, q, gyro, force = TRUTH
    g, f = true_imu(t, p, q)
    inner = slice(1, -1)  # the generator's one-sided differences at the ends are first order
    np.testing.assert_allclose(g[inner], gyro[inner], atol=2e-3)
    np.testing.assert_allclose(f[inner], force[inner], atol=2e-2)


@functools.cache
def filtered(seed):
    """The filter on measure(seed) from rough_start(seed) with the vehicle's config: several tests read this run."""
    imu, gnss, _ = measure(seed)
    return run_ins_gnss(imu, gnss, rough_start(seed), config())


def rough_start(seed):
    """The truth's first state, off by ~1 m, 0.6° of tilt and 3° of heading: what a coarse alignment gives."""
    _, p, v, q, _, _ = TRUTH
    rng = np.random.default_rng(seed + 1000)
    return InitialState(
        0.0,
        p[0] + rng.normal(0, 1.0, 3),
        v[0],
        quat_multiply(q[0], quat_from_euler_ned(0.01, -0.01, 0.05)),
    )


def rms(x, axis=None):
    return float(np.sqrt(np.mean(np.square(x), axis=axis)))


def test_filter_position_beats_raw_gnss_on_a_lawnmower():
    imu, gnss, truth_g = measure(seed=1)
    result = filtered(1)
    settled = result.times >= 10.0  # after the first half-turn has made the heading observable
    filt_rmse = rms(np.linalg.norm(result.position_ned - TRUTH[1], axis=1)[settled])
    gnss_rmse = rms(np.linalg.norm(gnss.position_ned - truth_g, axis=1)[gnss.times >= 10.0])
    assert filt_rmse < gnss_rmse, (
        f"filter position RMSE {filt_rmse:.3f} m is not below raw GNSS {gnss_rmse:.3f} m "
        f"(receiver bias {VEHICLE.gnss_bias_m} m, wander σ {VEHICLE.gnss_walk_m} m: shared by both)"
    )
    assert result.fixes_accepted == len(gnss) and result.fixes_rejected == 0


def test_filter_removes_most_of_the_fixes_noise_but_keeps_the_receiver_bias():
    # The bias is not observable from GNSS and an IMU: filter and fixes both carry it; the noise is what goes.
    bias = np.asarray(NO_WANDER.gnss_bias_m)
    imu, gnss, truth_g = measure(seed=2, model=NO_WANDER)
    result = run_ins_gnss(imu, gnss, rough_start(2), config(NO_WANDER))
    settled = result.times >= 10.0
    err = result.position_ned[settled] - TRUTH[1][settled]
    filt_noise = rms(np.linalg.norm(err - bias, axis=1))
    gnss_noise = rms(np.linalg.norm(gnss.position_ned - truth_g - bias, axis=1))
    assert filt_noise < 0.4 * gnss_noise, (
        f"filter position noise {filt_noise:.3f} m is not below 40% of the raw fixes' {gnss_noise:.3f} m"
    )
    offset = np.median(err, axis=0)
    assert np.all(np.abs(offset - bias) < 0.15), f"the filter's offset {offset} m is not the receiver bias {bias} m"


def test_filter_attitude_beats_the_course_over_ground_of_raw_gnss():
    imu, gnss, _ = measure(seed=3)
    result = filtered(3)
    q_true = TRUTH[3]
    tilt, heading = tilt_heading_errors(result.q_ned_frd, q_true)
    settled = result.times >= 30.0  # two turns in: heading and the accelerometer biases are separated
    tilt_rms, heading_rms = rms(tilt[settled]), rms(heading[settled])
    assert tilt_rms < math.radians(0.3), f"tilt RMS {math.degrees(tilt_rms):.3f}° ≥ 0.3°"
    # GNSS alone gives heading only as the course over ground (coordinated flight: course = heading),
    # here over a 1 s baseline of raw fixes.
    step = int(GNSS_HZ)
    d = gnss.position_ned[step:] - gnss.position_ned[:-step]
    course = np.arctan2(d[:, 1], d[:, 0])
    mid = 0.5 * (gnss.times[step:] + gnss.times[:-step])
    yaw_true = np.array([euler_from_quat_ned(q)[2] for q in q_true])
    yaw_at = np.unwrap(yaw_true)
    course_err = np.angle(np.exp(1j * (course - np.interp(mid, TRUTH[0], yaw_at))))
    course_rms = rms(course_err[mid >= 30.0])
    assert heading_rms < course_rms, (
        f"filter heading RMS {math.degrees(heading_rms):.2f}° is not below the raw GNSS course's "
        f"{math.degrees(course_rms):.2f}°"
    )
    assert heading_rms < math.radians(2.0), f"heading RMS {math.degrees(heading_rms):.2f}° ≥ 2°"


def test_biases_are_estimated():
    imu, gnss, _ = measure(seed=4)
    result = run_ins_gnss(imu, gnss, rough_start(4), config())
    gyro_err = np.abs(result.gyro_bias[-1] - VEHICLE.gyro_bias_rad_s)
    accel_err = np.abs(result.accel_bias[-1] - VEHICLE.accel_bias_mps2)
    assert np.all(gyro_err < 5e-4), f"gyro bias error {gyro_err} rad/s (true {VEHICLE.gyro_bias_rad_s})"
    assert np.all(accel_err < 0.02), f"accelerometer bias error {accel_err} m/s² (true {VEHICLE.accel_bias_mps2})"


@pytest.mark.parametrize("seed", [5, 6])
def test_a_gnss_outage_grows_the_error_within_its_sigma_and_the_fixes_pull_it_back(
    seed,
):
    imu, gnss, _ = measure(seed, model=UNBIASED)  # no bias: the filter's σ is about the truth
    start, stop = 50.0, 58.0  # 8 s without fixes, from the end of a turn into a leg
    result = run_ins_gnss(imu, gnss.without(start, stop), rough_start(seed), config(UNBIASED))
    t, p = result.times, TRUTH[1]
    err = np.linalg.norm(result.position_ned - p, axis=1)
    sigma = result.position_sigma_m
    at = lambda x: int(np.searchsorted(t, x))
    during = slice(at(start), at(stop))
    # The filter knows it is dead-reckoning: its σ grows at every step of the outage ...
    assert np.all(np.diff(np.linalg.norm(sigma[during], axis=1)) > 0)
    before = err[at(start - 2) : at(start)].mean()
    end = err[at(stop - 0.5) : at(stop)].mean()
    assert end > 2 * before, f"error at the outage's end {end:.2f} m did not grow from {before:.2f} m"
    # ... and the error stays within what it claims (3σ per axis), through the outage and after it.
    axis_err = np.abs(result.position_ned - p)
    within = np.mean(axis_err[at(10.0) :] <= 3 * sigma[at(10.0) :])
    assert within > 0.99, f"only {within:.3f} of the position errors lie within 3σ"
    assert np.all(axis_err[during] <= 3 * sigma[during]), "an error outside 3σ during the outage"
    # Recovery: a few seconds of fixes bring both back to their pre-outage level.
    after = err[at(stop + 3) : at(stop + 6)].mean()
    assert after < max(2 * before, 0.5), f"error {after:.2f} m 3 s after the outage (before: {before:.2f} m)"
    assert np.linalg.norm(sigma[at(stop + 5)]) < 1.2 * np.linalg.norm(sigma[at(start)])


def test_trajectory_is_enu_flu_about_the_same_origin():
    imu, gnss, _ = measure(seed=7)
    result = filtered(7)
    traj = result.trajectory()
    k = len(traj) // 3  # on the second leg (flying south)
    rotations, translations = traj.at(traj.times[[k]])
    n, e, d = result.position_ned[k]
    np.testing.assert_allclose(translations[0], [e, n, -d])
    forward_enu = rotations[0] @ [1.0, 0.0, 0.0]  # FLU x: the nose
    v = result.velocity_ned[k]
    np.testing.assert_allclose(
        forward_enu[:2] / np.linalg.norm(forward_enu[:2]),
        [v[1], v[0]] / np.hypot(v[0], v[1]),
        atol=0.03,
    )
    up_enu = rotations[0] @ [0.0, 0.0, 1.0]  # FLU z: the roof, upward in level flight
    assert up_enu[2] > 0.99


def test_static_alignment_levels_on_gravity_and_takes_the_gyro_bias():
    roll, pitch, yaw = math.radians(2.0), math.radians(-3.0), math.radians(40.0)
    q = quat_from_euler_ned(roll, pitch, yaw)
    n = 100
    rng = np.random.default_rng(7)
    force = np.tile(quat_rotate(quat_conjugate(q), [0.0, 0.0, -G]), (n, 1)) + rng.normal(0, 0.01, (n, 3))
    gyro_bias = np.asarray(VEHICLE.gyro_bias_rad_s)
    imu = ImuSamples(np.arange(n) / IMU_HZ, gyro_bias + rng.normal(0, 1e-4, (n, 3)), force)
    gnss = GnssFixes(np.arange(0.0, 2.0, 0.05), np.tile([10.0, -5.0, -1.0], (40, 1)))
    start = align_static(imu, gnss, yaw_rad=yaw)
    tilt, heading = tilt_heading_errors(start.q_ned_frd[None], q[None])
    assert tilt[0] < math.radians(0.05) and heading[0] < 1e-4  # heading is given, not estimated
    np.testing.assert_allclose(start.gyro_bias, gyro_bias, atol=5e-5)
    np.testing.assert_allclose(start.position_ned, [10.0, -5.0, -1.0])
    np.testing.assert_array_equal(start.velocity_ned, 0.0)

    moving = ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd + [5.0, 0.0, 0.0])
    with pytest.raises(EstimationError, match="at rest"):
        align_static(moving, gnss, yaw_rad=yaw)


@pytest.mark.parametrize(
    "field, value, reason",
    [
        ("gyro_noise_density", 0.0, "greater than 0"),
        ("accel_noise_density", -1e-2, "greater than 0"),
        ("gnss_position_sigma_m", float("nan"), "finite"),
        ("gnss_lever_arm_m", (0.1, 0.2), "3 items|at least 3|Field required"),
        ("gyro_noise", 1e-3, "Extra inputs are not permitted"),
    ],
)
def test_bad_config_is_refused_naming_the_field(field, value, reason):
    with pytest.raises(pydantic.ValidationError, match=reason) as info:
        InsGnssConfig(**{field: value})
    assert field in str(info.value)
    assert isinstance(info.value, ValueError)


def test_bad_measurements_are_refused_with_a_reason():
    with pytest.raises(EstimationError, match="strictly increasing"):
        ImuSamples([0.0, 0.02, 0.01], np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(EstimationError, match="gyro_frd must be N×3"):
        ImuSamples([0.0, 0.02], np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(EstimationError, match="non-finite"):
        GnssFixes([0.0], [[0.0, np.nan, 0.0]])
    with pytest.raises(EstimationError, match="positive σ"):
        GnssFixes([0.0, 1.0], np.zeros((2, 3)), sigma_m=[1.0, 0.0])

    filt = InsGnssFilter()
    with pytest.raises(EstimationError, match="initialize it first"):
        filt.predict_imu(0.0, np.zeros(3), [0.0, 0.0, -G])
    filt.initialize(InitialState(0.0, np.zeros(3), np.zeros(3), [1.0, 0.0, 0.0, 0.0]))
    filt.predict_imu(0.02, np.zeros(3), [0.0, 0.0, -G])
    with pytest.raises(EstimationError, match="older than the filter's state"):
        filt.predict_imu(0.01, np.zeros(3), [0.0, 0.0, -G])
    with pytest.raises(EstimationError, match="exceeds max_imu_gap_s"):
        filt.predict_imu(5.0, np.zeros(3), [0.0, 0.0, -G])


def test_a_wild_fix_is_gated_out_and_counted():
    filt = InsGnssFilter(
        InsGnssConfig(),
        InitialState(0.0, np.zeros(3), np.zeros(3), [1.0, 0.0, 0.0, 0.0]),
    )
    for k in range(1, 51):  # a second at rest, fixes at the origin
        filt.predict_imu(k / IMU_HZ, np.zeros(3), [0.0, 0.0, -G])
        assert filt.update_gnss(k / IMU_HZ, np.zeros(3), 0.5)
    assert not filt.update_gnss(1.0, [80.0, 0.0, 0.0], 0.5)  # a multipath jump of 80 m
    assert filt.rejected == 1 and np.linalg.norm(filt.position_ned) < 0.5


# ---------------------------------------------------------------------------
# Magnetometer

# The SITL's field (agents/sitl/streams.py _EARTH_FIELD_GAUSS), the config's default.
EARTH_FIELD_NED = np.array([0.16, 0.01, 0.48])
MAG_SIGMA = 0.005  # gauss: a calibrated MEMS magnetometer's noise (the SITL's own readings are noise-free)


def magnetometer(seed, sigma=MAG_SIGMA):
    """Magnetometer readings (gauss, FRD) at the truth's IMU samples: Rᵀ(q_true)·m_n plus white noise of σ `sigma`."""
    q = TRUTH[3]
    rng = np.random.default_rng(seed + 2000)
    field = np.broadcast_to(EARTH_FIELD_NED, (len(q), 3))
    return quat_rotate(quat_conjugate(q), field) + rng.normal(0.0, sigma, (len(q), 3))


@pytest.mark.parametrize("fusion", ["heading", "vector"])
def test_the_magnetometer_jacobian_matches_a_numerical_one(fusion):
    # The filter's attitude error is local (q_true = q ⊗ Exp(δθ)); the innovation y(δθ) of the reading the true
    # attitude gives must be H·δθ to first order: central differences of y over δθ against the analytic H.
    cfg = InsGnssConfig(mag_fusion=fusion)
    q = quat_from_euler_ned(0.3, -0.2, 2.0)
    filt = InsGnssFilter(cfg, InitialState(0.0, np.zeros(3), np.zeros(3), q))
    reading = lambda dth: quat_rotate(quat_conjugate(quat_multiply(q, quat_from_rotvec(dth))), EARTH_FIELD_NED)
    y0, h, _ = filt.mag_measurement(reading(np.zeros(3)))
    np.testing.assert_allclose(y0, 0.0, atol=1e-12)  # the predicted reading is the reading of the estimate
    assert not np.any(np.delete(h, np.s_[6:9], axis=1)), "only the attitude error may enter the magnetometer's H"
    eps = 1e-6
    numeric = np.stack(
        [
            (filt.mag_measurement(reading(eps * e))[0] - filt.mag_measurement(reading(-eps * e))[0]) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )
    np.testing.assert_allclose(h[:, 6:9], numeric, atol=1e-8)
    if fusion == "heading":  # mostly heading: −|m_h| per rad about down (n), small tilt terms
        r = quat_to_matrix(q)
        about_down = h[0, 6:9] @ r.T @ np.array([0.0, 0.0, 1.0])
        assert about_down == pytest.approx(-math.hypot(*EARTH_FIELD_NED[:2]), rel=1e-9)


def test_the_magnetometer_holds_the_heading_on_the_straight_legs():
    # On a straight, level leg at constant speed the heading is unobservable from position fixes (no horizontal
    # acceleration): it drifts on the gyro until the next turn. A magnetometer (readings from the truth attitude
    # + 5 mgauss noise, fused heading-only at 10 Hz) holds it. Measured (seeds 1, 2, 3, 7, 8): heading RMS on the
    # legs after 10 s 24–28 mrad without, 3–8 mrad with it.
    t, q_true = TRUTH[0], TRUTH[3]
    legs = (np.abs(TRUTH[4][:, 2]) < 1e-9) & (t >= 10.0)  # zero yaw rate, after the first leg's start
    for seed in (1, 2, 3, 7, 8):
        imu, gnss, _ = measure(seed)
        without = filtered(seed)
        with_mag = ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd, magnetometer(seed))
        result = run_ins_gnss(
            with_mag, gnss, rough_start(seed), config().model_copy(update={"mag_sigma_gauss": MAG_SIGMA})
        )
        before = rms(tilt_heading_errors(without.q_ned_frd, q_true)[1][legs])
        after = rms(tilt_heading_errors(result.q_ned_frd, q_true)[1][legs])
        assert after < 0.5 * before and after < 0.010, (
            f"seed {seed}: heading RMS on the legs {1e3 * after:.1f} mrad with the magnetometer, "
            f"{1e3 * before:.1f} mrad without (want < 0.5× and < 10 mrad)"
        )
        assert result.mag_accepted == pytest.approx(10.0 * (t[-1] - t[0]), abs=2) and result.mag_rejected == 0
        assert result.fixes_accepted == without.fixes_accepted  # the GNSS counts are the fixes' own


def test_the_heading_fusion_ignores_an_error_in_the_fields_vertical_part():
    # The assumed field's vertical component 0.02 gauss off (4%, a wrong WMM inclination): the heading-only
    # projection is ⊥ the field and horizontal, so its innovation stays unbiased; the vector model is biased
    # and the gate refuses many readings. Measured (seed 1): heading 6.3 vs 8.2 mrad, 0 vs ~280 refused.
    imu, gnss, _ = measure(1)
    with_mag = ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd, magnetometer(1))
    wrong = (0.16, 0.01, 0.50)
    out = {}
    for fusion in ("heading", "vector"):
        cfg = config().model_copy(update={"mag_fusion": fusion, "mag_field_ned_gauss": wrong})
        out[fusion] = run_ins_gnss(with_mag, gnss, rough_start(1), cfg)
    assert out["heading"].mag_rejected == 0 and out["vector"].mag_rejected > 100, (
        f"refused: heading {out['heading'].mag_rejected}, vector {out['vector'].mag_rejected}"
    )
    legs = (np.abs(TRUTH[4][:, 2]) < 1e-9) & (TRUTH[0] >= 10.0)
    heading = rms(tilt_heading_errors(out["heading"].q_ned_frd, TRUTH[3])[1][legs])
    assert heading < 0.010, f"heading RMS on the legs {1e3 * heading:.1f} mrad with a 0.02 gauss vertical field error"


def test_magnetometer_readings_are_optional_and_checked():
    imu, gnss, _ = measure(1)
    with pytest.raises(EstimationError, match="mag_frd"):
        ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd, np.zeros((3, 3)))
    gaps = magnetometer(1)
    gaps[::2] = np.nan  # NaN: no reading at that sample
    result = run_ins_gnss(ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd, gaps), gnss, rough_start(1), config())
    assert result.mag_accepted > 0 and result.mag_rejected == 0
    off = config().model_copy(update={"mag_fusion": "off"})
    result = run_ins_gnss(ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd, gaps), gnss, rough_start(1), off)
    assert result.mag_accepted == 0
