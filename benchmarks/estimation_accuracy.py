"""INS/GNSS filter (agents.estimation) against the raw GNSS fixes it starts from, on a known truth.

The truth is `agents.sim.flights.lawnmower` (four 15 s legs at 8 m/s joined by
coordinated half-turns, 90 s); its IMU samples (50 Hz) and GNSS fixes (20 Hz)
come from the SITL's own error model (`agents.sitl.errors`, per-vehicle seed
11: a receiver bias of a few metres, a slow wander, white noise; a MEMS IMU
with biases). The baseline is the raw fixes. Per run (a seed of the noise):

- position RMSE against the truth, with the full error model (bias and wander
  are shared by filter and fixes, and unobservable);
- position noise with the receiver bias removed and no wander;
- tilt RMS, and heading RMS on the straight legs, without and with a
  magnetometer (readings from the truth attitude + 5 mgauss, fused
  heading-only) — GNSS alone gives no heading on a straight leg.

    python benchmarks/estimation_accuracy.py            # 5 seeds
    python benchmarks/estimation_accuracy.py --runs 12
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

MAG_FIELD_NED = np.array([0.16, 0.01, 0.48])  # gauss: the SITL's field, the filter's default
MAG_SIGMA = 0.005


def one_run(seed: int) -> dict[str, float]:
    from agents.estimation import (
        GnssFixes,
        ImuSamples,
        InitialState,
        InsGnssConfig,
        run_ins_gnss,
    )
    from agents.platforms import quat_from_euler_ned
    from agents.sim.flights import lawnmower, tilt_heading_errors
    from agents.sitl.errors import ErrorModel, gnss_measurements, imu_measurements
    from mapping.pose import quat_conjugate, quat_multiply, quat_rotate

    truth = lawnmower(rate=50.0)
    t, p, v, q = truth.times, truth.position_ned, truth.velocity_ned, truth.q_ned_frd
    vehicle = ErrorModel.per_vehicle(seed=11)
    no_wander = vehicle.model_copy(update={"gnss_walk_m": 0.0})
    rng_start = np.random.default_rng(seed + 1000)
    start = InitialState(
        0.0, p[0] + rng_start.normal(0, 1.0, 3), v[0], quat_multiply(q[0], quat_from_euler_ned(0.01, -0.01, 0.05))
    )  # ~1 m, 0.6° tilt, 3° heading
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731

    def flown(model, magnetometer=False):
        rng = np.random.default_rng(seed)
        imu = ImuSamples(*imu_measurements(t, p, q, model, rng))
        fix_t, fixes, sigma = gnss_measurements(p, t, model, rng)
        if magnetometer:
            mag_rng = np.random.default_rng(seed + 2000)
            field = np.broadcast_to(MAG_FIELD_NED, (len(q), 3))
            mag = quat_rotate(quat_conjugate(q), field) + mag_rng.normal(0.0, MAG_SIGMA, (len(q), 3))
            imu = ImuSamples(imu.times, imu.gyro_frd, imu.accel_frd, mag)
        config = InsGnssConfig.matching(model).model_copy(update={"mag_sigma_gauss": MAG_SIGMA})
        result = run_ins_gnss(imu, GnssFixes(fix_t, fixes, sigma), start, config)
        truth_at_fixes = np.stack([np.interp(fix_t, t, p[:, k]) for k in range(3)], 1)
        return result, fix_t, fixes - truth_at_fixes

    settled = t >= 10.0  # after the first half-turn has made the heading observable
    legs = (np.abs(truth.gyro_frd[:, 2]) < 1e-9) & settled
    result, fix_t, gnss_err = flown(vehicle)
    out = {
        "gnss_rmse": rms(np.linalg.norm(gnss_err, axis=1)[fix_t >= 10.0]),
        "ins_rmse": rms(np.linalg.norm(result.position_ned - p, axis=1)[settled]),
    }
    tilt, heading = tilt_heading_errors(result.q_ned_frd, q)
    out["tilt_mrad"], out["heading_legs_mrad"] = 1e3 * rms(tilt[settled]), 1e3 * rms(heading[legs])
    bias = np.asarray(no_wander.gnss_bias_m)
    result, fix_t, gnss_err = flown(no_wander)
    out["gnss_noise"] = rms(np.linalg.norm(gnss_err - bias, axis=1))
    out["ins_noise"] = rms(np.linalg.norm(result.position_ned[settled] - p[settled] - bias, axis=1))
    result, _, _ = flown(vehicle, magnetometer=True)
    out["heading_legs_mag_mrad"] = 1e3 * rms(tilt_heading_errors(result.q_ned_frd, q)[1][legs])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="noise seeds; the table shows each and the median")
    args = parser.parse_args()
    runs = [one_run(seed) for seed in range(1, args.runs + 1)]
    rows = [
        ("position RMSE vs truth, m", "gnss_rmse", "ins_rmse"),
        ("position noise (bias removed), m", "gnss_noise", "ins_noise"),
    ]
    print(f"median over {args.runs} seed(s); raw GNSS fixes are the baseline\n")
    header = f"{'quantity':<36}{'raw GNSS':>10}{'INS/GNSS':>10}{'ratio':>8}   per seed (INS/GNSS)"
    print(header)
    print("-" * len(header))
    for label, base, ours in rows:
        b, o = statistics.median(r[base] for r in runs), statistics.median(r[ours] for r in runs)
        print(f"{label:<36}{b:>10.3f}{o:>10.3f}{o / b:>8.2f}   " + " ".join(f"{r[ours]:.3f}" for r in runs))
    for label, key in (
        ("tilt RMS, mrad", "tilt_mrad"),
        ("heading RMS on straight legs, mrad", "heading_legs_mrad"),
        ("  … with the magnetometer, mrad", "heading_legs_mag_mrad"),
    ):
        o = statistics.median(r[key] for r in runs)
        print(f"{label:<36}{'—':>10}{o:>10.2f}{'':>8}   " + " ".join(f"{r[key]:.1f}" for r in runs))
    print(
        "\nThe receiver's bias and slow wander are shared by fixes and filter (GNSS cannot observe them), which is"
        "\nwhy the RMSE gains little while the noise drops."
    )


if __name__ == "__main__":
    main()
