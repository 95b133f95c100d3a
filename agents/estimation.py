"""INS/GNSS state estimation: an error-state (indirect) extended Kalman filter.

The collaborative reconstruction paper (§3.2, "State Estimation and
Point-Cloud Generation") georeferences the RMAX's laser returns with "a
Kalman filter algorithm which fuses inertial and GNSS position data", using
"a linear state-space error dynamic model derived from a perturbation
analysis of the equations of motion"; it "produces state estimation at 50 Hz
rate and performs the update step using GNSS measurement at 20 Hz rate".
This module is that filter:

- **Predict (every IMU sample, nominally 50 Hz).** Strapdown mechanisation of
  the gyro and accelerometer propagates the *nominal* state; the *error*
  state's covariance is propagated with the perturbation (error) model's
  Jacobian, discretised to first order over the sample interval.
- **Update (every GNSS fix, nominally 20 Hz).** A position fix (and, when given,
  a velocity) corrects the error state; the error is injected into the
  nominal state and reset to zero, and the covariance is reset with it.

Frames and state (everything in one local, flat navigation frame):

- Navigation frame **n = local NED** (north, east, down; metres) about a fixed
  origin, usually the vehicle's home, that the GNSS fixes are expressed in.
  Earth rotation and transport rate are neglected (a flat, non-rotating
  frame): over a survey of a few kilometres and minutes their effect is far
  below a MEMS gyro's noise, and the simulated vehicle flies a flat world.
- Body frame **b = FRD** (forward, right, down), the IMU's axes, as MAVLink's
  HIGHRES_IMU reports them. Gyro: rad/s; accelerometer: specific force, m/s²
  (reads (0, 0, −g) level at rest).
- Nominal state: position p (n, m), velocity v (n, m/s), attitude
  q = n-from-b (scalar-first, active; `mapping.pose` conventions), gyro bias
  b_g (b, rad/s), accelerometer bias b_a (b, m/s²).
- Error state δx (15): δp (0:3), δv (3:6), δθ (6:9; a *local* rotation error,
  q_true = q ⊗ Exp(δθ), in b), δb_g (9:12), δb_a (12:15). The biases are
  random walks.

Error dynamics (the perturbation analysis; continuous time, ω = ω_m − b_g,
f = f_m − b_a, R = R(q)):

    δṗ = δv
    δv̇ = −R [f]× δθ − R δb_a − R n_a
    δθ̇ = −[ω]× δθ − δb_g − n_g
    δḃ_g = n_bg,   δḃ_a = n_ba

The GNSS antenna may sit at a lever arm l (b) from the IMU: the fix measures
p + R l, so H = [I, 0, −R [l]×, 0, 0].

Magnetometer (optional: `ImuSamples.mag_frd`, `InsGnssStream.add_imu(mag_frd=)`;
HIGHRES_IMU's xmag/ymag/zmag, gauss, body FRD). Without it the heading is
observable only through horizontal acceleration (the turns): on a straight
leg it drifts on the gyro. A reading is m_b = R_trueᵀ m_n, m_n the local Earth
field in NED (`mag_field_ned_gauss`; the default is the SITL's, southern
Sweden, WMM); with q_true = q ⊗ Exp(δθ), m_b = Exp(−δθ) h ≈ h + [h]× δθ for
h = Rᵀ m_n, so the full-vector model has H_θ = [h]× (`mag_fusion = "vector"`).

By default it is fused *heading-only* (`mag_fusion = "heading"`): the reading,
rotated into n with the estimated attitude, is projected on u = d̂ × m̂_h, the
horizontal unit vector perpendicular to the horizontal field: z = uᵀ R m_b,
predicted uᵀ m_n = 0, H_θ = uᵀ R [h]× (≈ −|m_h| δψ plus a small tilt term).
Why: u is horizontal and ⊥ m_n, so an error in the assumed field's vertical
component or magnitude (inclination over a large survey, a wrong WMM value,
soft iron) does not bias the innovation (it only scales the tilt term of H),
and a single scalar per reading cannot drag roll and pitch, which gravity and
GNSS determine better than a magnetometer. Readings are decimated to
`mag_rate_hz` (10 Hz by default): a real magnetometer's errors are
correlated (hard/soft iron, motor currents), so fusing every 50 Hz sample as
independent would make the heading overconfident. Magnetometer updates are
counted apart from GNSS fixes (`mag_accepted`, `mag_rejected`).

The GNSS's own bias (a few metres for an uncorrected receiver) is not
observable from GNSS and an IMU alone: the filter's position follows the
GNSS frame, bias included, and removes only the noise. That residual offset
is exactly what registration removes later (DESIGN.md, the flow).

Time: every timestamp is seconds on the *measurements'* clock; for the
simulated vehicle that is its simulated time (MAVLink time_boot_ms / 1000 or
time_usec / 1e6). The filter never reads a wall clock.

Input in flight: `InsGnssStream` takes the bridge's typed samples
(`agents.mavlink.samples`: IMU in body FLU, fixes in WGS84) and changes their
basis into the mechanisation frame at its edge (FLU → FRD: y and z negated;
fixes → NED about the stream's origin): sign flips and a swap, exact, so the
filter's arithmetic is that of NED/FRD input.

Output: `InsGnssResult.trajectory()` is a `mapping.pose.Trajectory` in local
ENU / FLU about the same origin, converted once here (`ned2enu`,
`quat_ned_frd_to_enu_flu`), for `mapping.integrate` when the autopilot
provides no pose.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents.platforms import (
    euler_from_quat_ned,
    quat_from_euler_ned,  # also for callers: n(NED)-from-b(FRD) of ZYX Euler angles
)
from mapping.geo import LonLatAlt, geodetic2enu
from mapping.pose import (
    Trajectory,
    flu_to_frd,
    ned2enu,
    quat_enu_flu_to_ned_frd,
    quat_from_rotvec,
    quat_multiply,
    quat_ned_frd_to_enu_flu,
    quat_normalize,
    quat_to_matrix,
)

if TYPE_CHECKING:
    from agents.mavlink.samples import Attitude, GnssFix, ImuSample

STATE_SIZE = 15
_P, _V, _TH, _BG, _BA = (
    slice(0, 3),
    slice(3, 6),
    slice(6, 9),
    slice(9, 12),
    slice(12, 15),
)
_I3 = np.eye(3)


class EstimationError(ValueError):
    """Measurements or an initial state the filter cannot use (wrong shape, out of order, not finite, a gap)."""


Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Vector3 = tuple[float, float, float]


class InsGnssConfig(BaseModel):
    """Noise densities and initial uncertainties of the INS/GNSS filter (SI units throughout)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gyro_noise_density: Positive = Field(
        1e-3,
        description="Gyro white noise (angle random walk), rad/s/√Hz: per-sample σ = density·√rate.",
    )
    accel_noise_density: Positive = Field(
        1e-2, description="Accelerometer white noise (velocity random walk), m/s²/√Hz."
    )
    gyro_bias_random_walk: Positive = Field(1e-5, description="Gyro bias random walk, rad/s²/√Hz.")
    accel_bias_random_walk: Positive = Field(1e-4, description="Accelerometer bias random walk, m/s³/√Hz.")
    gnss_position_sigma_m: Positive = Field(
        1.0,
        description="σ of a GNSS position fix per axis, m, used when a fix carries no σ of its own.",
    )
    gnss_velocity_sigma_mps: Positive = Field(
        0.2,
        description="σ of a GNSS velocity per axis, m/s, used when a fix carries no σ of its own.",
    )
    gnss_lever_arm_m: Vector3 = Field(
        (0.0, 0.0, 0.0),
        description="GNSS antenna position in the IMU's body frame (FRD), m.",
    )
    gravity_mps2: Positive = Field(9.80665, description="Gravity, m/s², along +down in the NED frame.")
    initial_position_sigma_m: Positive = Field(2.0, description="Initial position σ per axis, m.")
    initial_velocity_sigma_mps: Positive = Field(0.5, description="Initial velocity σ per axis, m/s.")
    initial_tilt_sigma_rad: Positive = Field(0.02, description="Initial roll/pitch σ, rad.")
    initial_yaw_sigma_rad: Positive = Field(0.1, description="Initial heading σ, rad.")
    initial_gyro_bias_sigma: Positive = Field(2e-3, description="Initial gyro bias σ per axis, rad/s.")
    initial_accel_bias_sigma: Positive = Field(0.05, description="Initial accelerometer bias σ per axis, m/s².")
    innovation_gate: Positive | None = Field(
        21.1,
        description="Reject a fix whose position innovation, normalised by its covariance (χ², 3 dof), exceeds "
        "this: 21.1 is p = 1e-4 for a consistent filter. None accepts every fix.",
    )
    imu_samples: Literal["instant", "interval"] = Field(
        "instant",
        description="What an IMU sample at time t is: 'instant', the rate and specific force at t (a filtered "
        "MEMS output, PX4's HIGHRES_IMU), integrated at the midpoint between samples; or 'interval', the mean "
        "rate and specific force over the interval ending at t, the force in the body axes at t (an integrating "
        "IMU's Δθ/Δv per Δt, and skyfuse sitl's HIGHRES_IMU), integrated over that interval with the attitude "
        "at its end.",
    )
    mag_field_ned_gauss: Vector3 = Field(
        (0.16, 0.01, 0.48),
        description="The local Earth magnetic field in NED, gauss, that a magnetometer reads rotated into the body: "
        "the default is skyfuse sitl's (southern Sweden, WMM, roughly); elsewhere take the WMM value at the site.",
    )
    mag_sigma_gauss: Positive = Field(
        0.005,
        description="σ of a magnetometer reading per axis, gauss (noise plus what calibration leaves), used for the "
        "heading-only projection (≈ σ/|m_h| rad of heading) or for each component of the vector model.",
    )
    mag_fusion: Literal["heading", "vector", "off"] = Field(
        "heading",
        description="How magnetometer readings are fused: 'heading', their horizontal component perpendicular to "
        "the field (heading only; robust to errors in the field's vertical part); 'vector', all three components "
        "(h = Rᵀ m_n); 'off', ignored.",
    )
    mag_rate_hz: Positive = Field(
        10.0,
        description="At most this many magnetometer updates per second (readings in between are skipped): their "
        "errors are correlated in time, so every IMU-rate reading would make the filter overconfident.",
    )
    max_imu_gap_s: Positive = Field(
        0.5,
        description="Longest interval between IMU samples the mechanisation will bridge, s; longer is an error.",
    )

    @classmethod
    def matching(cls, error_model, **overrides) -> InsGnssConfig:
        """The noise model of a simulated vehicle (`agents.sitl.errors.ErrorModel`): per-sample σ → densities.

        A white sequence of per-sample σ at rate f has density σ/√f. The fixes'
        σ is their white noise only: the receiver's bias and slow wander are not
        observable, and telling the filter they were would make it overconfident.
        """
        imu_hz = float(error_model.imu_rate_hz)
        values = {
            "gyro_noise_density": max(error_model.gyro_noise_rad_s, 1e-6) / math.sqrt(imu_hz),
            "accel_noise_density": max(error_model.accel_noise_mps2, 1e-5) / math.sqrt(imu_hz),
            "gnss_position_sigma_m": max(float(np.max(error_model.gnss_sigma_m)), 0.01),
        }
        values.update(overrides)
        return cls(**values)


# ---------------------------------------------------------------------------
# The one rotation helper the filter needs beyond mapping.pose: the skew matrix [v]×, once per sample.


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# ---------------------------------------------------------------------------
# Inputs


def _array(values, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = "×".join(["N", *map(str, shape_tail)]) if shape_tail else "N"
        raise EstimationError(f"{name} must be {want}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise EstimationError(f"{name} has non-finite values")
    return a


def _increasing(times: np.ndarray, name: str) -> None:
    steps = np.diff(times)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise EstimationError(f"{name} must be strictly increasing: [{i}] = {times[i]!r} after {times[i - 1]!r}")


@dataclass(frozen=True)
class ImuSamples:
    """IMU samples in the body frame (FRD): gyro rad/s, specific force m/s², at times in s (measurement clock)."""

    times: np.ndarray  # (N,)
    gyro_frd: np.ndarray  # (N, 3)
    accel_frd: np.ndarray  # (N, 3)
    mag_frd: np.ndarray | None = None  # (N, 3) gauss; a row of NaN: no reading at that sample

    def __post_init__(self) -> None:
        t = _array(self.times, (), "IMU times")
        _increasing(t, "IMU times")
        g = _array(self.gyro_frd, (3,), "gyro_frd")
        a = _array(self.accel_frd, (3,), "accel_frd")
        if not len(t) == len(g) == len(a):
            raise EstimationError(f"IMU: {len(t)} times, {len(g)} gyro and {len(a)} accel samples; give one of each")
        if self.mag_frd is not None:
            m = np.asarray(self.mag_frd, dtype=np.float64)
            if m.shape != (len(t), 3):
                raise EstimationError(f"mag_frd must be {len(t)}×3 (one reading per IMU sample), got {m.shape}")
            if np.any(np.isinf(m)):
                raise EstimationError("mag_frd has infinite values (NaN marks a missing reading)")
            object.__setattr__(self, "mag_frd", m)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "gyro_frd", g)
        object.__setattr__(self, "accel_frd", a)


@dataclass(frozen=True)
class GnssFixes:
    """GNSS fixes in the local NED frame (m) at times in s, with an optional σ (N,) or (N, 3) and velocity."""

    times: np.ndarray  # (N,)
    position_ned: np.ndarray  # (N, 3)
    sigma_m: np.ndarray | None = None  # (N,) or (N, 3) per-axis σ
    velocity_ned: np.ndarray | None = None  # (N, 3)
    velocity_sigma_mps: np.ndarray | None = None  # (N,) or (N, 3)

    def __post_init__(self) -> None:
        t = _array(self.times, (), "GNSS times")
        _increasing(t, "GNSS times")
        p = _array(self.position_ned, (3,), "GNSS position_ned")
        if len(p) != len(t):
            raise EstimationError(f"GNSS: {len(t)} times but {len(p)} positions")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "position_ned", p)
        for name in ("sigma_m", "velocity_sigma_mps"):
            value = getattr(self, name)
            if value is not None:
                s = np.asarray(value, dtype=np.float64)
                s = _array(s, (3,), f"GNSS {name}") if s.ndim == 2 else _array(s, (), f"GNSS {name}")
                if len(s) != len(t) or np.any(s <= 0):
                    raise EstimationError(f"GNSS {name} must hold one positive σ per fix ({len(t)})")
                object.__setattr__(self, name, s)
        if self.velocity_ned is not None:
            v = _array(self.velocity_ned, (3,), "GNSS velocity_ned")
            if len(v) != len(t):
                raise EstimationError(f"GNSS: {len(t)} times but {len(v)} velocities")
            object.__setattr__(self, "velocity_ned", v)

    def __len__(self) -> int:
        return len(self.times)

    def without(self, t0: float, t1: float) -> GnssFixes:
        """The fixes outside [t0, t1]: a simulated outage."""
        keep = (self.times < t0) | (self.times > t1)
        pick = lambda a: None if a is None else a[keep]
        return GnssFixes(
            self.times[keep],
            self.position_ned[keep],
            pick(self.sigma_m),
            pick(self.velocity_ned),
            pick(self.velocity_sigma_mps),
        )


@dataclass(frozen=True)
class InitialState:
    """Where the filter starts: time (s), position and velocity (NED), attitude n-from-b, biases (FRD)."""

    time_s: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    q_ned_frd: np.ndarray
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if not math.isfinite(self.time_s):
            raise EstimationError(f"initial time must be finite, got {self.time_s!r}")
        for name in ("position_ned", "velocity_ned", "gyro_bias", "accel_bias"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise EstimationError(f"initial {name} must be 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        q = np.asarray(self.q_ned_frd, dtype=np.float64)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise EstimationError(f"initial q_ned_frd must be a quaternion (w, x, y, z), got {self.q_ned_frd!r}")
        object.__setattr__(self, "q_ned_frd", quat_normalize(q))


def yaw_ned(q_enu_flu: np.ndarray) -> float:
    """The heading (rad from north, clockwise: the filter's NED yaw) of an ENU-from-FLU attitude."""
    return euler_from_quat_ned(quat_enu_flu_to_ned_frd(np.asarray(q_enu_flu)))[2]


def align_static(
    imu: ImuSamples,
    gnss: GnssFixes,
    yaw_rad: float,
    *,
    duration_s: float = 1.0,
    gravity_mps2: float = 9.80665,
) -> InitialState:
    """Coarse alignment of a vehicle at rest over the first `duration_s`: the INS's textbook initialisation.

    Roll and pitch come from the mean specific force (level: f = Rᵀ(0, 0, −g)),
    the gyro bias from the mean angular rate (the frame does not rotate),
    position from the mean fix, velocity zero. Heading is not observable from
    a static IMU without a magnetometer: it is `yaw_rad` (from a compass, the
    autopilot, or the take-off heading), uncertain by `initial_yaw_sigma_rad`.
    """
    t0 = float(imu.times[0])
    window = imu.times <= t0 + duration_s
    fixes = gnss.times <= t0 + duration_s
    if not np.any(fixes):
        raise EstimationError(f"no GNSS fix within the first {duration_s} s of IMU data to align on")
    f = imu.accel_frd[window].mean(axis=0)
    norm = float(np.linalg.norm(f))
    if abs(norm - gravity_mps2) > 0.05 * gravity_mps2:
        raise EstimationError(
            f"static alignment needs the vehicle at rest: mean specific force {norm:.3f} m/s² is not gravity"
        )
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    return InitialState(
        time_s=t0,
        position_ned=gnss.position_ned[fixes].mean(axis=0),
        velocity_ned=np.zeros(3),
        q_ned_frd=quat_from_euler_ned(roll, pitch, float(yaw_rad)),
        gyro_bias=imu.gyro_frd[window].mean(axis=0),
    )


# ---------------------------------------------------------------------------
# The filter


class InsGnssFilter:
    """The error-state EKF, one sample at a time: `predict_imu` at the IMU rate, `update_gnss` at each fix."""

    def __init__(self, config: InsGnssConfig | None = None, initial: InitialState | None = None):
        self.config = config or InsGnssConfig()
        self._lever = np.array(self.config.gnss_lever_arm_m, dtype=np.float64)
        self._g = np.array([0.0, 0.0, self.config.gravity_mps2])
        self._time: float | None = None
        self.accepted = 0
        self.rejected = 0
        self.mag_accepted = 0
        self.mag_rejected = 0
        self._m_n = np.array(self.config.mag_field_ned_gauss, dtype=np.float64)
        self._last_mag = -math.inf
        if initial is not None:
            self.initialize(initial)

    # --- state -------------------------------------------------------------

    def initialize(self, initial: InitialState) -> None:
        c = self.config
        self._time = float(initial.time_s)
        self._p = initial.position_ned.copy()
        self._v = initial.velocity_ned.copy()
        self._q = initial.q_ned_frd.copy()
        self._bg = initial.gyro_bias.copy()
        self._ba = initial.accel_bias.copy()
        self._held: tuple[float, np.ndarray, np.ndarray] | None = None  # the last IMU sample (t, gyro, accel)
        # The attitude's initial σ is given as tilt and heading in n; the error state lives in b.
        r = quat_to_matrix(self._q)
        att_n = np.diag(
            [
                c.initial_tilt_sigma_rad**2,
                c.initial_tilt_sigma_rad**2,
                c.initial_yaw_sigma_rad**2,
            ]
        )
        p = np.zeros((STATE_SIZE, STATE_SIZE))
        p[_P, _P] = c.initial_position_sigma_m**2 * _I3
        p[_V, _V] = c.initial_velocity_sigma_mps**2 * _I3
        p[_TH, _TH] = r.T @ att_n @ r
        p[_BG, _BG] = c.initial_gyro_bias_sigma**2 * _I3
        p[_BA, _BA] = c.initial_accel_bias_sigma**2 * _I3
        self._cov = p

    def _require(self) -> None:
        if self._time is None:
            raise EstimationError("the filter has no state yet: initialize it first (InitialState or align_static)")

    @property
    def time_s(self) -> float:
        self._require()
        return self._time

    @property
    def has_imu_sample(self) -> bool:
        """An IMU sample is held: the state can be propagated (to a fix's time, or over a gap)."""
        return self._time is not None and self._held is not None

    @property
    def position_ned(self) -> np.ndarray:
        self._require()
        return self._p.copy()

    @property
    def velocity_ned(self) -> np.ndarray:
        self._require()
        return self._v.copy()

    @property
    def q_ned_frd(self) -> np.ndarray:
        self._require()
        return self._q.copy()

    @property
    def gyro_bias(self) -> np.ndarray:
        self._require()
        return self._bg.copy()

    @property
    def accel_bias(self) -> np.ndarray:
        self._require()
        return self._ba.copy()

    @property
    def covariance(self) -> np.ndarray:
        """The 15×15 error-state covariance (order δp, δv, δθ (body), δb_g, δb_a)."""
        self._require()
        return self._cov.copy()

    def position_sigma_m(self) -> np.ndarray:
        return np.sqrt(np.diag(self._cov)[_P])

    def attitude_sigma_rad(self) -> np.ndarray:
        """σ of the attitude error about north, east and down (tilt, tilt, heading)."""
        r = quat_to_matrix(self._q)
        return np.sqrt(np.diag(r @ self._cov[_TH, _TH] @ r.T))

    # --- predict -----------------------------------------------------------

    def predict_imu(self, time_s: float, gyro_frd: np.ndarray, accel_frd: np.ndarray) -> None:
        """Mechanise up to this IMU sample, then hold it for the next interval.

        Over [t_state, t] the rate and specific force are taken at the
        interval's midpoint, interpolated between the held sample and this
        one (second-order accurate for smooth motion).
        """
        self._require()
        t = float(time_s)
        gyro = np.asarray(gyro_frd, dtype=np.float64)
        accel = np.asarray(accel_frd, dtype=np.float64)
        if self.config.imu_samples == "interval":
            self._propagate(t, gyro, accel, force_at_end=True)
            self._held = (t, gyro, accel)
            return
        if self._held is None:
            mid_gyro, mid_accel = gyro, accel
        else:
            t_held, g_held, a_held = self._held
            span = t - t_held
            u = 0.5 * ((self._time - t_held) + span) / span if span > 0 else 1.0
            mid_gyro = g_held + u * (gyro - g_held)
            mid_accel = a_held + u * (accel - a_held)
        self._propagate(t, mid_gyro, mid_accel)
        self._held = (t, gyro, accel)

    def propagate_to(self, time_s: float) -> None:
        """Mechanise up to `time_s` on the held IMU sample (zero-order hold), e.g. to a fix's time."""
        self._require()
        if self._held is None:
            raise EstimationError("no IMU sample yet to propagate with")
        self._propagate(float(time_s), self._held[1], self._held[2])

    def coast(self, time_s: float, *, accel_sigma_mps2: float = 2.0, rate_sigma_rad_s: float = 0.2) -> None:
        """Bridge an IMU outage (lost samples) up to `time_s`: mechanise on the held sample, then widen the covariance.

        The held sample stands in for the unseen motion, in steps of at most
        `max_imu_gap_s`; what the vehicle may have done meanwhile is modelled as
        a constant unknown acceleration and rate of σ `accel_sigma_mps2` and
        `rate_sigma_rad_s` over the gap T (position σ ½·a·T², velocity σ a·T,
        attitude σ ω·T), so the next fixes pull the state back.
        """
        self._require()
        if self._held is None:
            raise EstimationError("no IMU sample yet to coast on")
        gap = float(time_s) - self._time
        if gap <= 0:
            return
        steps = max(1, math.ceil(gap / self.config.max_imu_gap_s))
        t0 = self._time
        for k in range(1, steps + 1):
            self._propagate(t0 + gap * k / steps, self._held[1], self._held[2])
        idx = np.arange(3)
        self._cov[idx, idx] += (0.5 * accel_sigma_mps2 * gap * gap) ** 2
        self._cov[3 + idx, 3 + idx] += (accel_sigma_mps2 * gap) ** 2
        self._cov[6 + idx, 6 + idx] += (rate_sigma_rad_s * gap) ** 2

    def _propagate(self, t: float, gyro: np.ndarray, accel: np.ndarray, force_at_end: bool = False) -> None:
        dt = t - self._time
        if dt < 0:
            raise EstimationError(f"measurement at t = {t!r} s is older than the filter's state (t = {self._time!r} s)")
        if dt > self.config.max_imu_gap_s:
            raise EstimationError(
                f"an IMU gap of {dt:.3f} s (to t = {t!r} s) exceeds max_imu_gap_s = {self.config.max_imu_gap_s} s"
            )
        if dt == 0:
            return
        c = self.config
        omega = gyro - self._bg
        f_b = accel - self._ba
        r = quat_to_matrix(self._q)
        step = quat_from_rotvec(omega * dt)
        q = quat_multiply(self._q, step)
        q = q / math.sqrt(q @ q)
        if force_at_end:  # the specific force is in the body axes at the interval's end
            r = quat_to_matrix(q)
        a_n = r @ f_b + self._g

        # Nominal state: strapdown mechanisation in the flat NED frame.
        self._p += self._v * dt + 0.5 * dt * dt * a_n
        self._v += a_n * dt
        self._q = q

        # Error state: F = I + A·dt (first order), Φ_θθ = Exp(−ω dt) exactly.
        f = np.eye(STATE_SIZE)
        f[_P, _V] = _I3 * dt
        f[_V, _TH] = -(r @ _skew(f_b)) * dt
        f[_V, _BA] = -r * dt
        f[_TH, _TH] = quat_to_matrix(step).T  # Exp(−ω dt) = Exp(ω dt)ᵀ
        f[_TH, _BG] = -_I3 * dt
        cov = f @ self._cov @ f.T
        # White noise densities integrate to variances proportional to dt.
        idx = np.arange(3)
        cov[3 + idx, 3 + idx] += c.accel_noise_density**2 * dt
        cov[6 + idx, 6 + idx] += c.gyro_noise_density**2 * dt
        cov[9 + idx, 9 + idx] += c.gyro_bias_random_walk**2 * dt
        cov[12 + idx, 12 + idx] += c.accel_bias_random_walk**2 * dt
        self._cov = 0.5 * (cov + cov.T)
        self._time = t

    # --- update ------------------------------------------------------------

    def update_gnss(
        self,
        time_s: float,
        position_ned: np.ndarray,
        sigma_m: float | np.ndarray | None = None,
        velocity_ned: np.ndarray | None = None,
        velocity_sigma_mps: float | np.ndarray | None = None,
    ) -> bool:
        """Correct with a GNSS fix taken at `time_s` (propagated to first); False if the innovation gate refused it."""
        self._require()
        if time_s > self._time:
            self.propagate_to(time_s)
        elif time_s < self._time - 1e-9:
            raise EstimationError(
                f"GNSS fix at t = {time_s!r} s is older than the filter's state (t = {self._time!r} s)"
            )
        c = self.config
        r = quat_to_matrix(self._q)
        sigma = np.broadcast_to(
            np.asarray(c.gnss_position_sigma_m if sigma_m is None else sigma_m, float),
            (3,),
        )
        h = np.zeros((3, STATE_SIZE))
        h[:, _P] = _I3
        h[:, _TH] = -r @ _skew(self._lever)
        y = np.asarray(position_ned, dtype=np.float64) - (self._p + r @ self._lever)
        noise = sigma**2
        if velocity_ned is not None:
            sv = c.gnss_velocity_sigma_mps if velocity_sigma_mps is None else velocity_sigma_mps
            hv = np.zeros((3, STATE_SIZE))
            hv[:, _V] = _I3
            h = np.vstack([h, hv])
            y = np.concatenate([y, np.asarray(velocity_ned, dtype=np.float64) - self._v])
            noise = np.concatenate([noise, np.broadcast_to(np.asarray(sv, float), (3,)) ** 2])
        ok = self._correct(h, y, np.diag(noise))
        if ok:
            self.accepted += 1
        else:
            self.rejected += 1
        return ok

    def mag_measurement(self, mag_frd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The magnetometer's innovation y, its Jacobian H (k×15) and noise (k×k) at the current state.

        'vector': y = m_b − Rᵀ m_n, H_θ = [Rᵀ m_n]×. 'heading': y = uᵀ R m_b
        (predicted 0), H_θ = uᵀ R [Rᵀ m_n]×, u = d̂ × m̂_h (horizontal, ⊥ the field).
        """
        c = self.config
        r = quat_to_matrix(self._q)
        m_b = np.asarray(mag_frd, dtype=np.float64).reshape(3)
        h_b = r.T @ self._m_n
        if c.mag_fusion == "vector":
            h = np.zeros((3, STATE_SIZE))
            h[:, _TH] = _skew(h_b)
            return m_b - h_b, h, np.eye(3) * c.mag_sigma_gauss**2
        horizontal = math.hypot(self._m_n[0], self._m_n[1])
        if horizontal < 1e-6:
            raise EstimationError("mag_field_ned_gauss has no horizontal component: it gives no heading")
        u = np.array([-self._m_n[1], self._m_n[0], 0.0]) / horizontal  # d̂ × m̂_h
        h = np.zeros((1, STATE_SIZE))
        h[0, _TH] = u @ r @ _skew(h_b)
        return np.array([u @ r @ m_b]), h, np.array([[c.mag_sigma_gauss**2]])

    def update_mag(self, time_s: float, mag_frd: np.ndarray) -> bool | None:
        """Correct with a magnetometer reading (gauss, FRD) at `time_s`, decimated to `mag_rate_hz`.

        None when skipped (fusion off, a NaN reading, or within 1/mag_rate_hz of
        the last one used); False if the innovation gate refused it.
        """
        self._require()
        c = self.config
        m = np.asarray(mag_frd, dtype=np.float64).reshape(3)
        if c.mag_fusion == "off" or not np.all(np.isfinite(m)):
            return None
        t = float(time_s)
        if t < self._last_mag + 1.0 / c.mag_rate_hz - 1e-6:
            return None
        if t > self._time:
            self.propagate_to(t)
        elif t < self._time - 1e-9:
            raise EstimationError(
                f"magnetometer reading at t = {t!r} s is older than the filter's state (t = {self._time!r} s)"
            )
        self._last_mag = t
        y, h, noise = self.mag_measurement(m)
        ok = self._correct(h, y, noise)
        if ok:
            self.mag_accepted += 1
        else:
            self.mag_rejected += 1
        return ok

    def _correct(self, h: np.ndarray, y: np.ndarray, noise: np.ndarray) -> bool:
        ph = self._cov @ h.T
        s = h @ ph + noise
        s_inv = np.linalg.inv(s)
        gate = self.config.innovation_gate
        k_gate = min(3, len(y))  # GNSS: the position's 3 dof; magnetometer: its 1 or 3
        if gate is not None and float(y[:k_gate] @ np.linalg.solve(s[:k_gate, :k_gate], y[:k_gate])) > gate:
            return False
        k = ph @ s_inv
        dx = k @ y
        ikh = np.eye(STATE_SIZE) - k @ h
        cov = ikh @ self._cov @ ikh.T + k @ noise @ k.T  # Joseph form: stays symmetric positive definite
        self._inject(dx)
        # Reset: the new error is measured about the corrected attitude, G = I − [δθ/2]×.
        g = np.eye(STATE_SIZE)
        g[_TH, _TH] = _I3 - _skew(0.5 * dx[_TH])
        cov = g @ cov @ g.T
        self._cov = 0.5 * (cov + cov.T)
        return True

    def _inject(self, dx: np.ndarray) -> None:
        self._p += dx[_P]
        self._v += dx[_V]
        q = quat_multiply(self._q, quat_from_rotvec(dx[_TH]))
        self._q = q / math.sqrt(q @ q)
        self._bg += dx[_BG]
        self._ba += dx[_BA]


# ---------------------------------------------------------------------------
# A whole log at once


@dataclass(frozen=True)
class InsGnssResult:
    """The filter's state after every IMU sample (NED/FRD), its σ, and the fixes it took or refused."""

    times: np.ndarray  # (M,) s, the IMU samples' clock
    position_ned: np.ndarray  # (M, 3)
    velocity_ned: np.ndarray  # (M, 3)
    q_ned_frd: np.ndarray  # (M, 4)
    gyro_bias: np.ndarray  # (M, 3)
    accel_bias: np.ndarray  # (M, 3)
    position_sigma_m: np.ndarray  # (M, 3)
    attitude_sigma_rad: np.ndarray  # (M, 3) about north, east, down
    fixes_accepted: int
    fixes_rejected: int
    mag_accepted: int = 0
    mag_rejected: int = 0

    def trajectory(self) -> Trajectory:
        """World(local ENU)-from-body(FLU) poses about the fixes' origin, for `mapping.integrate`."""
        return Trajectory(
            self.times,
            quat_ned_frd_to_enu_flu(self.q_ned_frd),
            ned2enu(self.position_ned),
        )


def run_ins_gnss(
    imu: ImuSamples,
    gnss: GnssFixes,
    initial: InitialState,
    config: InsGnssConfig | None = None,
) -> InsGnssResult:
    """Filter a whole log: every IMU sample from `initial.time_s` on, each fix at its own time, in time order."""
    filt = InsGnssFilter(config, initial)
    start = int(np.searchsorted(imu.times, initial.time_s, side="left"))
    n = len(imu.times) - start
    if n < 1:
        raise EstimationError(f"no IMU sample at or after the initial time {initial.time_s!r} s")
    out = {
        name: np.empty((n, k))
        for name, k in (
            ("p", 3),
            ("v", 3),
            ("q", 4),
            ("bg", 3),
            ("ba", 3),
            ("sp", 3),
            ("sa", 3),
        )
    }
    fix = int(np.searchsorted(gnss.times, initial.time_s, side="left"))
    pick = lambda a, i: None if a is None else a[i]
    for j, k in enumerate(range(start, len(imu.times))):
        t = imu.times[k]
        while fix < len(gnss) and gnss.times[fix] <= t:
            if filt.has_imu_sample or gnss.times[fix] <= filt.time_s:  # else nothing to propagate with
                filt.update_gnss(
                    gnss.times[fix],
                    gnss.position_ned[fix],
                    pick(gnss.sigma_m, fix),
                    pick(gnss.velocity_ned, fix),
                    pick(gnss.velocity_sigma_mps, fix),
                )
            fix += 1
        filt.predict_imu(t, imu.gyro_frd[k], imu.accel_frd[k])
        if imu.mag_frd is not None:
            filt.update_mag(t, imu.mag_frd[k])
        out["p"][j], out["v"][j], out["q"][j] = filt.position_ned, filt.velocity_ned, filt.q_ned_frd
        out["bg"][j], out["ba"][j] = filt.gyro_bias, filt.accel_bias
        out["sp"][j], out["sa"][j] = filt.position_sigma_m(), filt.attitude_sigma_rad()
    return InsGnssResult(
        imu.times[start:].copy(),
        out["p"],
        out["v"],
        out["q"],
        out["bg"],
        out["ba"],
        out["sp"],
        out["sa"],
        filt.accepted,
        filt.rejected,
        filt.mag_accepted,
        filt.mag_rejected,
    )


# ---------------------------------------------------------------------------
# Measurements as they arrive


class InsGnssStream:
    """The filter fed in real time: measurements arrive in bursts (a MAVLink link), possibly a little out of order.

    `add_imu` / `add_gnss` buffer the bridge's samples (`agents.mavlink.samples`:
    `ImuSample` in body FLU, `GnssFix` in WGS84), which enter the filter's
    mechanisation frame here: body FLU → FRD (`flu_to_frd`, y and z negated),
    fixes → local NED about `origin` (`mapping.geo.geodetic2enu`, batched, then
    the axis swap), both exact changes of basis that leave the filter's
    arithmetic as it was. `align` runs `align_static` on what is buffered (the
    vehicle at rest), its heading from the autopilot's `Attitude`, and starts
    the filter there; `process`
    then feeds the filter, in time order, every buffered sample older than the
    newest IMU time minus `hold_back_s` (so a fix that arrives just after the
    IMU sample of the same instant is still applied in order). IMU samples
    at or before the filter's time (repeats) are dropped and counted; so are
    fixes older than the filter's state (`late_fixes`). An IMU outage longer
    than `max_imu_gap_s` (lost packets) is coasted over (`InsGnssFilter.coast`)
    and counted (`imu_gaps`, `imu_gap_s`) rather than stopping the filter.

    The output is the filter's state after every IMU sample (the paper's
    50 Hz pose stream): `trajectory(t0, t1)` as a `mapping.pose.Trajectory`
    in local ENU / FLU about `origin`. Single-threaded: the caller hands
    samples over from its reader thread.
    """

    def __init__(self, origin: LonLatAlt, config: InsGnssConfig | None = None, *, hold_back_s: float = 0.2):
        if not hold_back_s >= 0:
            raise EstimationError(f"hold_back_s must be ≥ 0, got {hold_back_s!r}")
        self.origin = LonLatAlt(*(float(v) for v in origin))
        self.config = config or InsGnssConfig()
        self.hold_back_s = float(hold_back_s)
        self.filter: InsGnssFilter | None = None
        self.initial: InitialState | None = None
        self._imu: list[tuple[float, np.ndarray, np.ndarray, np.ndarray | None]] = []  # pending (t, gyro, accel, mag)
        self._gnss: list[tuple[float, np.ndarray, np.ndarray | None]] = []  # pending (t, position NED, σ)
        self._newest_imu = -math.inf
        self._times: list[float] = []
        self._p: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self.imu_received = 0
        self.fixes_received = 0
        self.dropped_imu = 0
        self.late_fixes = 0
        self.imu_gaps = 0  # IMU outages longer than max_imu_gap_s, coasted over (InsGnssFilter.coast)
        self.imu_gap_s = 0.0

    # --- in ---------------------------------------------------------------

    def add_imu(self, sample: ImuSample) -> None:
        """An IMU sample (body FLU), with the magnetometer reading of the same instant if it has one."""
        t = float(sample.time_s)
        gyro = flu_to_frd(np.asarray(sample.gyro_flu, dtype=np.float64).reshape(3))
        accel = flu_to_frd(np.asarray(sample.accel_flu, dtype=np.float64).reshape(3))
        if not (math.isfinite(t) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            self.dropped_imu += 1
            return
        mag = None if sample.mag_flu is None else flu_to_frd(np.asarray(sample.mag_flu, dtype=np.float64).reshape(3))
        if mag is not None and not np.all(np.isfinite(mag)):
            mag = None
        self._imu.append((t, gyro, accel, mag))
        self._newest_imu = max(self._newest_imu, t)
        self.imu_received += 1

    def add_gnss(self, fixes: Sequence[GnssFix]) -> None:
        """GNSS fixes (WGS84, with their σ along east, north, up if known), as local NED about `origin`, batched."""
        fixes = list(fixes)
        if not fixes:
            return
        lon, lat, alt = (np.array([f.position[i] for f in fixes], dtype=np.float64) for i in range(3))
        e, n, u = geodetic2enu(lon, lat, alt, self.origin)
        for fix, p in zip(fixes, np.column_stack([n, e, -u])):
            t = float(fix.time_s)
            if not (math.isfinite(t) and np.all(np.isfinite(p))):
                continue
            s = (
                None if fix.sigma_enu_m is None else np.array(fix.sigma_enu_m, dtype=np.float64)[[1, 0, 2]]
            )  # σ: N, E, D
            self._gnss.append((t, p, s))
            self.fixes_received += 1

    # --- alignment --------------------------------------------------------

    @property
    def aligned(self) -> bool:
        return self.filter is not None

    @property
    def buffered_imu_start(self) -> float | None:
        """The oldest IMU time waiting (measurement clock); before alignment, where `align` would start."""
        return min(s[0] for s in self._imu) if self._imu else None

    def buffered_span_s(self) -> float:
        """Seconds (measurement clock) of IMU data waiting; before alignment, what `align` would use."""
        if not self._imu:
            return 0.0
        times = [s[0] for s in self._imu]
        return max(times) - min(times)

    def align(self, heading: Attitude, *, duration_s: float = 1.0) -> InitialState:
        """Static coarse alignment (`align_static`) on the buffered samples, yaw from `heading`; the filter starts there.

        `heading` is the autopilot's attitude (ENU-from-FLU): only its yaw is used, the rest the IMU gives.
        """
        if self.filter is not None:
            raise EstimationError("the stream is aligned already")
        imu = sorted(self._imu, key=lambda s: s[0])
        gnss = sorted(self._gnss, key=lambda s: s[0])
        if len(imu) < 2 or not gnss:
            raise EstimationError(
                f"alignment needs IMU samples and a GNSS fix; have {len(imu)} IMU samples and {len(gnss)} fixes"
            )
        imu = [s for i, s in enumerate(imu) if i == 0 or s[0] > imu[i - 1][0]]
        gnss = [s for i, s in enumerate(gnss) if i == 0 or s[0] > gnss[i - 1][0]]
        initial = align_static(
            ImuSamples(np.array([s[0] for s in imu]), np.array([s[1] for s in imu]), np.array([s[2] for s in imu])),
            GnssFixes(np.array([s[0] for s in gnss]), np.array([s[1] for s in gnss])),
            yaw_ned(heading.quaternion_enu_flu),
            duration_s=duration_s,
            gravity_mps2=self.config.gravity_mps2,
        )
        self.initial = initial
        self.filter = InsGnssFilter(self.config, initial)
        return initial

    # --- run --------------------------------------------------------------

    def process(self) -> int:
        """Filter every pending sample older than the newest IMU time − hold_back_s; the number of IMU samples used."""
        filt = self.filter
        if filt is None:
            raise EstimationError("the stream is not aligned yet: call align() first")
        horizon = self._newest_imu - self.hold_back_s
        ready_imu = sorted((s for s in self._imu if s[0] <= horizon), key=lambda s: s[0])
        if not ready_imu:
            return 0
        self._imu = [s for s in self._imu if s[0] > horizon]
        last = ready_imu[-1][0]
        ready_gnss = sorted((s for s in self._gnss if s[0] <= last), key=lambda s: s[0])
        self._gnss = [s for s in self._gnss if s[0] > last]
        fix, used = 0, 0
        for t, gyro, accel, mag in ready_imu:
            if t <= filt.time_s:
                self.dropped_imu += 1  # a repeat, or older than the state
                continue
            fix = self._fixes(filt, ready_gnss, fix, lambda tf, t=t: tf < t)  # fixes between samples
            self._bridge(filt, t)
            filt.predict_imu(t, gyro, accel)
            if mag is not None:
                filt.update_mag(t, mag)
            fix = self._fixes(
                filt, ready_gnss, fix, lambda tf, t=t: tf <= t
            )  # a fix at the sample's own time: after it
            self._times.append(t)
            self._p.append(filt.position_ned)
            self._q.append(filt.q_ned_frd)
            used += 1
        return used

    def _fixes(self, filt: InsGnssFilter, fixes: list, i: int, due) -> int:
        while i < len(fixes) and due(fixes[i][0]):
            tf, p, s = fixes[i]
            i += 1
            if tf < filt.time_s - 1e-9 or not filt.has_imu_sample and tf > filt.time_s:
                self.late_fixes += 1  # older than the state, or nothing to propagate to it with yet
                continue
            self._bridge(filt, tf)
            filt.update_gnss(tf, p, s)
        return i

    def _bridge(self, filt: InsGnssFilter, t: float) -> None:
        """Coast over lost IMU samples (a link drops packets): a gap beyond max_imu_gap_s up to `t`."""
        gap = t - filt.time_s
        if gap > self.config.max_imu_gap_s and filt.has_imu_sample:
            filt.coast(t)
            self.imu_gaps += 1
            self.imu_gap_s += gap

    # --- out --------------------------------------------------------------

    @property
    def first_time(self) -> float | None:
        return self._times[0] if self._times else None

    @property
    def latest_time(self) -> float | None:
        return self._times[-1] if self._times else None

    def __len__(self) -> int:
        return len(self._times)

    def trajectory(self, t0: float = -math.inf, t1: float = math.inf) -> Trajectory | None:
        """The filter's poses within [t0, t1] and one either side (ENU/FLU), or None with fewer than two."""
        lo = max(bisect.bisect_left(self._times, t0) - 1, 0)
        hi = min(bisect.bisect_right(self._times, t1) + 1, len(self._times))
        if hi - lo < 2:
            return None
        return Trajectory(
            np.array(self._times[lo:hi]),
            quat_ned_frd_to_enu_flu(np.array(self._q[lo:hi])),
            ned2enu(np.array(self._p[lo:hi])),
        )
