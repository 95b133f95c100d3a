"""The simulated vehicle's navigation errors: GNSS fixes, IMU samples and the autopilot's pose estimate.

The SITL flies the TRUE state; everything it reports as a measurement or an
estimate goes through this error model (issue 6, "Simulated estimation
error"). Per axis, in local NED (m) and body FRD:

- **GNSS fix** = truth + b_gnss + w(t) + n, with b_gnss a constant per-vehicle
  bias of a few metres, w a first-order Gauss–Markov process (the slowly
  wandering error of an uncorrected receiver: σ_w, correlation time τ_w) and
  n white noise (σ_h horizontal, σ_v vertical), at `gnss_rate_hz` (20 Hz, the
  rate of the collaborative reconstruction paper's GNSS update, §3.2).
- **IMU sample** = truth + bias + white noise: gyro (rad/s) and specific force
  (m/s², reads (0, 0, −g) level at rest), at `imu_rate_hz` (50 Hz, ibid.).
- **Autopilot estimate** (what GLOBAL_POSITION_INT, LOCAL_POSITION_NED and
  ATTITUDE_QUATERNION carry) = truth + b_gnss + w(t) + small white noise, and
  the attitude rotated by a constant body-frame bias R_b (roll, pitch, yaw of
  about 0.01 rad): R_est = R_true · R_b · Exp(noise). An EKF removes the
  white noise of the fixes but not their bias or slow wander, so the estimate
  shares those with GNSS: a cloud georeferenced with it is offset by the bias,
  which is what registration removes later.

The Gauss–Markov process is discretised exactly: w_k = φ w_{k−1} + σ_w √(1−φ²) ε,
φ = exp(−Δt/τ_w) (Gelb, *Applied Optimal Estimation*, §3.8).

Time is simulated seconds (the SITL's time_boot_ms / 1000).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents.platforms import GRAVITY, quat_from_euler_ned
from mapping.pose import (
    enu2ned,
    quat_conjugate,
    quat_enu_flu_to_ned_frd,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_rotvec,
)

Vec3 = tuple[float, float, float]
_MODEL = ConfigDict(extra="forbid", frozen=True)


class ErrorModelError(ValueError):
    """Inputs to the error model that cannot be used: mismatched shapes, unsorted times."""


class ErrorModel(BaseModel):
    """One vehicle's GNSS, IMU and estimate errors. `per_vehicle(seed)` draws a realistic biased one; `perfect()` has none."""

    model_config = _MODEL

    gnss_bias_m: Vec3 = Field((0.0, 0.0, 0.0), description="Constant GNSS (and estimate) position bias, NED metres.")
    gnss_noise_m: float = Field(0.4, ge=0, description="White noise σ of a GNSS fix, horizontal, per axis (m).")
    gnss_noise_vertical_m: float = Field(0.8, ge=0, description="White noise σ of a GNSS fix, vertical (m).")
    gnss_walk_m: float = Field(0.3, ge=0, description="Steady-state σ of the Gauss–Markov wander, per axis (m).")
    gnss_walk_tau_s: float = Field(120.0, gt=0, description="Correlation time of the wander (s).")
    gnss_rate_hz: float = Field(20.0, gt=0, description="GNSS fix rate (GPS_RAW_INT).")
    imu_rate_hz: float = Field(50.0, gt=0, description="IMU sample rate (HIGHRES_IMU).")
    gyro_noise_rad_s: float = Field(0.002, ge=0, description="Gyro white noise σ per sample (rad/s).")
    accel_noise_mps2: float = Field(0.03, ge=0, description="Accelerometer white noise σ per sample (m/s²).")
    gyro_bias_rad_s: Vec3 = Field((0.0, 0.0, 0.0), description="Constant gyro bias, body FRD (rad/s).")
    accel_bias_mps2: Vec3 = Field((0.0, 0.0, 0.0), description="Constant accelerometer bias, body FRD (m/s²).")
    attitude_bias_rad: Vec3 = Field(
        (0.0, 0.0, 0.0), description="Estimate's body-frame attitude bias (roll, pitch, yaw), rad."
    )
    attitude_noise_rad: float = Field(0.001, ge=0, description="Estimate's attitude white noise σ per axis (rad).")
    position_noise_m: float = Field(0.02, ge=0, description="Estimate's position white noise σ per axis (m).")
    velocity_noise_mps: float = Field(0.05, ge=0, description="White noise σ of reported velocities, per axis (m/s).")
    seed: int = Field(0, description="Seed of the noise processes (the biases above are fixed numbers).")

    @classmethod
    def per_vehicle(cls, seed: int) -> ErrorModel:
        """A vehicle's errors drawn from `seed` (e.g. its sysid): a GNSS bias of 2–4 m horizontally (and ~1 m
        vertically), an attitude bias of about 0.01 rad per axis, and MEMS-grade gyro and accelerometer biases."""
        rng = np.random.default_rng([int(seed), 6])
        direction = rng.uniform(0.0, 2.0 * math.pi)
        horizontal = rng.uniform(2.0, 4.0)
        bias = (
            horizontal * math.cos(direction),
            horizontal * math.sin(direction),
            float(np.clip(rng.normal(0, 1.0), -2, 2)),
        )
        attitude = rng.normal(0.0, 0.01, 3)
        return cls(
            gnss_bias_m=tuple(float(v) for v in bias),
            attitude_bias_rad=tuple(float(v) for v in attitude),
            gyro_bias_rad_s=tuple(float(v) for v in rng.normal(0.0, 0.002, 3)),
            accel_bias_mps2=tuple(float(v) for v in rng.normal(0.0, 0.05, 3)),
            seed=int(seed),
        )

    @classmethod
    def perfect(cls) -> ErrorModel:
        """No error at all: the estimate is the truth (for tests of georeferencing with a perfect pose)."""
        zero = (0.0, 0.0, 0.0)
        return cls(
            gnss_noise_m=0.0, gnss_noise_vertical_m=0.0, gnss_walk_m=0.0, gyro_noise_rad_s=0.0, accel_noise_mps2=0.0,
            attitude_noise_rad=0.0, position_noise_m=0.0, velocity_noise_mps=0.0,
            gnss_bias_m=zero, gyro_bias_rad_s=zero, accel_bias_mps2=zero, attitude_bias_rad=zero,
        )  # fmt: skip

    @property
    def gnss_sigma_m(self) -> np.ndarray:
        """σ of the fixes' white noise (north, east, down): what a filter's measurement covariance should use."""
        return np.array([self.gnss_noise_m, self.gnss_noise_m, self.gnss_noise_vertical_m])


def _bias_quat(model: ErrorModel) -> np.ndarray:
    return quat_from_euler_ned(*model.attitude_bias_rad)


# ------------------------------------------------------------------------------------------------
# The stateful part: the Gauss–Markov wander and the random stream, shared by fixes and estimates


class ErrorState:
    """The error processes' state for one vehicle: a random generator and the GNSS wander at its last time.

    The SITL keeps one and feeds it times in increasing order; the estimate and the GNSS fixes share its
    wander (both follow the same receiver). A time earlier than the last one reuses the last wander.
    """

    def __init__(self, model: ErrorModel, rng: np.random.Generator | None = None):
        self.model = model
        self.rng = rng if rng is not None else np.random.default_rng(model.seed)
        self.walk = self.rng.normal(0.0, model.gnss_walk_m, 3)  # start in the stationary distribution
        self.time_s: float | None = None

    def walk_at(self, times: np.ndarray) -> np.ndarray:
        """The wander (N, 3) at increasing `times` (N,), advancing the state to the last one."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        out = np.empty((len(times), 3))
        sigma, tau = self.model.gnss_walk_m, self.model.gnss_walk_tau_s
        shocks = self.rng.standard_normal((len(times), 3))
        for i, t in enumerate(times):  # a recursion; N is small per SITL call (one sample)
            if self.time_s is not None and t > self.time_s:
                phi = math.exp(-(t - self.time_s) / tau)
                self.walk = phi * self.walk + sigma * math.sqrt(1.0 - phi * phi) * shocks[i]
            if self.time_s is None or t > self.time_s:
                self.time_s = float(t)
            out[i] = self.walk
        return out


# ------------------------------------------------------------------------------------------------
# The functions of the agreed interface


def _positions(points: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,) or p.ndim > 2:
        raise ErrorModelError(f"{name} must be (3,) or (N, 3) NED metres, got shape {p.shape}")
    return p


def estimated_pose(
    truth_position_ned: np.ndarray, truth_q_ned_frd: np.ndarray, t, model: ErrorModel, state: ErrorState
) -> tuple[np.ndarray, np.ndarray]:
    """The autopilot's estimate of a true pose at simulated time(s) `t`: position NED (m) and q NED-from-FRD.

    Shapes follow the input: (3,) and (4,) for one pose, (N, 3) and (N, 4) for N poses at increasing times.
    """
    p = _positions(truth_position_ned, "truth_position_ned")
    q = np.asarray(truth_q_ned_frd, dtype=np.float64)
    if q.shape[:-1] != p.shape[:-1] or q.shape[-1] != 4:
        raise ErrorModelError(
            f"truth_q_ned_frd must be (4,) or (N, 4) matching the positions, got {q.shape} for {p.shape}"
        )
    single = p.ndim == 1
    p2, q2 = p.reshape(-1, 3), q.reshape(-1, 4)
    times = np.broadcast_to(np.asarray(t, dtype=np.float64), (len(p2),))
    rng = state.rng
    position = (
        p2 + np.asarray(model.gnss_bias_m) + state.walk_at(times) + rng.normal(0.0, model.position_noise_m, p2.shape)
    )
    noise = quat_from_rotvec(rng.normal(0.0, model.attitude_noise_rad, (len(q2), 3)))
    quat = quat_normalize(quat_multiply(quat_multiply(q2, np.broadcast_to(_bias_quat(model), q2.shape)), noise))
    return (position[0], quat[0]) if single else (position, quat)


def gnss_fix(
    truth_position_ned: np.ndarray, t: float, model: ErrorModel, state: ErrorState
) -> tuple[np.ndarray, np.ndarray]:
    """One GNSS fix (NED m) of a true position at time `t`, and its white-noise σ (3,): the SITL's GPS_RAW_INT."""
    p = _positions(truth_position_ned, "truth_position_ned").reshape(3)
    sigma = model.gnss_sigma_m
    fix = p + np.asarray(model.gnss_bias_m) + state.walk_at([t])[0] + state.rng.normal(0.0, 1.0, 3) * sigma
    return fix, sigma


def gnss_measurements(
    truth_positions_ned: np.ndarray, times: np.ndarray, model: ErrorModel, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GNSS fixes at `model.gnss_rate_hz` over the span of a true track: (fix times (M,), positions NED (M, 3), σ (M, 3)).

    The truth (N, 3) at increasing `times` (N,) is interpolated linearly at the fix times (on the rate's grid,
    k / rate). Each fix = truth + bias + Gauss–Markov wander + white noise; σ is the white noise's (the bias and
    wander are not observable from the fixes, and a filter must not be told they are).
    """
    p = _positions(truth_positions_ned, "truth_positions_ned").reshape(-1, 3)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(t) != len(p) or len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ErrorModelError(
            f"need ≥ 2 strictly increasing times, one per position; got {len(t)} times for {len(p)} positions"
        )
    step = 1.0 / model.gnss_rate_hz
    fix_times = np.arange(math.ceil(t[0] / step - 1e-9), math.floor(t[-1] / step + 1e-9) + 1) * step
    truth = np.column_stack([np.interp(fix_times, t, p[:, k]) for k in range(3)])
    walk = _gauss_markov_uniform(len(fix_times), step, model, rng)
    sigma = np.broadcast_to(model.gnss_sigma_m, truth.shape).copy()
    fixes = truth + np.asarray(model.gnss_bias_m) + walk + rng.standard_normal(truth.shape) * sigma
    return fix_times, fixes, sigma


def _gauss_markov_uniform(n: int, dt: float, model: ErrorModel, rng: np.random.Generator) -> np.ndarray:
    """n samples (n, 3) of the stationary first-order Gauss–Markov wander at a fixed interval, by a linear filter."""
    from scipy.signal import lfilter

    if n == 0:
        return np.zeros((0, 3))
    phi = math.exp(-dt / model.gnss_walk_tau_s)
    x0 = rng.normal(0.0, model.gnss_walk_m, 3)
    shocks = rng.standard_normal((n, 3)) * model.gnss_walk_m * math.sqrt(1.0 - phi * phi)
    out, _ = lfilter([1.0], [1.0, -phi], shocks, axis=0, zi=(phi * x0)[None, :])
    return out


def true_imu(times: np.ndarray, positions_ned: np.ndarray, q_ned_frd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Error-free IMU readings of a sampled trajectory: body rates (N, 3) FRD rad/s and specific force (N, 3) FRD m/s².

    Velocity and acceleration are central differences (numpy.gradient) of the positions; the body rate of
    interval k is log(q_kᵀ q_{k+1}) / Δt, and each sample takes the mean of its two intervals.
    """
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    p = _positions(positions_ned, "positions_ned").reshape(-1, 3)
    q = np.asarray(q_ned_frd, dtype=np.float64).reshape(-1, 4)
    if not (len(t) == len(p) == len(q)) or len(t) < 3 or np.any(np.diff(t) <= 0):
        raise ErrorModelError(
            f"need ≥ 3 strictly increasing samples with one position and quaternion each; got {len(t)}, {len(p)}, {len(q)}"
        )
    velocity = np.gradient(p, t, axis=0)
    accel = np.gradient(velocity, t, axis=0)
    rates = quat_to_rotvec(quat_multiply(quat_conjugate(q[:-1]), q[1:])) / np.diff(t)[:, None]
    gyro = np.empty_like(p)
    gyro[0], gyro[-1] = rates[0], rates[-1]
    gyro[1:-1] = 0.5 * (rates[:-1] + rates[1:])
    specific_force = quat_rotate(quat_conjugate(q), accel - np.array([0.0, 0.0, GRAVITY]))  # NED → body
    return gyro, specific_force


def corrupt_imu(
    gyro: np.ndarray, accel: np.ndarray, model: ErrorModel, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Add the model's biases and white noise to true IMU readings (N, 3) or (3,)."""
    g = np.asarray(gyro, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    g = g + np.asarray(model.gyro_bias_rad_s) + rng.normal(0.0, model.gyro_noise_rad_s, g.shape)
    a = a + np.asarray(model.accel_bias_mps2) + rng.normal(0.0, model.accel_noise_mps2, a.shape)
    return g, a


def imu_measurements(
    times: np.ndarray, positions_ned: np.ndarray, q_ned_frd: np.ndarray, model: ErrorModel, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMU samples of a true trajectory sampled at the IMU rate: (times (N,), gyro FRD rad/s (N, 3), accel FRD m/s² (N, 3)).

    Use `sample_truth_ned(trajectory, model.imu_rate_hz)` to sample a `mapping.pose.Trajectory` first.
    """
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    gyro, accel = true_imu(t, positions_ned, q_ned_frd)
    gyro, accel = corrupt_imu(gyro, accel, model, rng)
    return t, gyro, accel


def sample_truth_ned(trajectory, rate_hz: float, t0: float | None = None, t1: float | None = None):
    """Sample a local ENU world-from-body (FLU) `mapping.pose.Trajectory` at `rate_hz` as NED/FRD:
    (times (N,), positions NED (N, 3), q NED-from-FRD (N, 4)), on the grid k / rate_hz within [t0, t1]."""
    t0 = trajectory.start if t0 is None else float(t0)
    t1 = trajectory.end if t1 is None else float(t1)
    step = 1.0 / float(rate_hz)
    times = np.arange(math.ceil(t0 / step - 1e-9), math.floor(t1 / step + 1e-9) + 1) * step
    times = times[(times >= trajectory.start) & (times <= trajectory.end)]
    rotations, translations = trajectory.at(times, as_matrix=False)
    return times, enu2ned(translations), quat_enu_flu_to_ned_frd(rotations)
