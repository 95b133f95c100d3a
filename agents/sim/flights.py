"""Synthetic flights with an exact truth, for scoring state estimation: a coordinated-turn lawnmower.

`lawnmower` flies north/south legs at constant speed joined by half-turns in
coordinated flight (no sideslip), with a gentle climb and descent, and gives
the exact body rates and specific force along it, so an IMU model can be
checked against it. `tilt_heading_errors` scores an attitude estimate.
`tests/test_estimation.py` and `benchmarks/estimation_accuracy.py` use both.
`path_trajectory` flies a planned coverage path kinematically, for the sensors.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from agents.platforms import GRAVITY as G
from agents.platforms import quat_from_euler_ned
from mapping.pose import Trajectory, quat_conjugate, quat_multiply, quat_rotate


class FlightTruth(NamedTuple):
    """A flight in NED/FRD at one rate: times (s), position, velocity, attitude (NED-from-FRD), gyro (rad/s),
    specific force (m/s²)."""

    times: np.ndarray
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    q_ned_frd: np.ndarray
    gyro_frd: np.ndarray
    force_frd: np.ndarray


def lawnmower(
    rate: float = 50.0,
    speed: float = 8.0,
    leg_s: float = 15.0,
    turn_s: float = 10.0,
    legs: int = 4,
    height: float = 40.0,
    amp: float = 2.0,
    nu: float = 0.2,
    fine: int = 20,
) -> FlightTruth:
    """`legs` north/south legs of `leg_s` at `speed` m/s joined by `turn_s` half-turns, `height` m up ± `amp` m
    (angular rate `nu`), sampled at `rate` Hz: the truth in NED/FRD.

    Turns ramp their yaw rate as a raised cosine (so the bank, and the roll
    rate, are smooth); the position is the velocity integrated on a grid
    `fine` times denser than the output.
    """
    dt = 1.0 / (rate * fine)
    period = leg_s + turn_s
    t = np.arange(0.0, legs * leg_s + (legs - 1) * turn_s + 0.5 * dt, dt)
    leg = np.floor(t / period)
    tau = np.mod(t, period) - leg_s  # time into the turn; negative on a leg
    turning = (tau >= 0) & (leg < legs - 1)
    side = np.where(leg % 2 == 0, 1.0, -1.0)  # right, then left
    w = 2 * np.pi / turn_s
    yaw_rate = np.where(turning, side * (np.pi / turn_s) * (1 - np.cos(w * tau)), 0.0)
    yaw_acc = np.where(turning, side * (np.pi / turn_s) * w * np.sin(w * tau), 0.0)
    into_turn = np.where(turning, (np.pi / turn_s) * (tau - np.sin(w * tau) / w), 0.0)
    yaw = np.where(np.minimum(leg, legs - 1) % 2 == 1, np.pi, 0.0) + side * into_turn
    vn, ve, vd = speed * np.cos(yaw), speed * np.sin(yaw), -amp * nu * np.cos(nu * t)
    pn = np.concatenate([[0.0], np.cumsum(0.5 * (vn[1:] + vn[:-1]) * dt)])
    pe = np.concatenate([[0.0], np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt)])
    pd = -(height + amp * np.sin(nu * t))
    accel = np.stack(
        [
            -speed * np.sin(yaw) * yaw_rate,
            speed * np.cos(yaw) * yaw_rate,
            amp * nu**2 * np.sin(nu * t),
        ],
        1,
    )
    roll = np.arctan(speed * yaw_rate / G)  # coordinated turn
    roll_rate = (speed * yaw_acc / G) / (1 + (speed * yaw_rate / G) ** 2)
    s = slice(None, None, fine)
    q = np.array([quat_from_euler_ned(r, 0.0, y) for r, y in zip(roll[s], yaw[s])])
    gyro = np.stack([roll_rate, yaw_rate * np.sin(roll), yaw_rate * np.cos(roll)], 1)[s]  # body rates, pitch 0
    force = quat_rotate(quat_conjugate(q), accel[s] - np.array([0.0, 0.0, G]))
    return FlightTruth(
        t[s],
        np.stack([pn, pe, pd], 1)[s],
        np.stack([vn, ve, vd], 1)[s],
        q,
        gyro,
        force,
    )


def tilt_heading_errors(q_est, q_true):
    """Rotation of the estimate from the truth, in n (NED): tilt (about north/east) and heading (about down), rad."""
    dq = quat_multiply(q_est, quat_conjugate(q_true))  # n-frame error: q_est = dq ⊗ q_true
    dq = dq * np.where(dq[:, :1] < 0, -1.0, 1.0)
    rotvec = 2 * dq[:, 1:]  # small angles
    return np.hypot(rotvec[:, 0], rotvec[:, 1]), np.abs(rotvec[:, 2])


def path_trajectory(
    path_local: np.ndarray, speed_mps: float, rate_hz: float = 50.0, bank: bool = True, turn_s: float = 2.0
) -> Trajectory:
    """A level flight along a waypoint polyline (local ENU, N×3 m) at constant speed: world-from-body (FLU) poses.

    Kinematic, not the SITL's dynamics: the position moves along the polyline at
    `speed_mps`; the heading follows the track, its turn at each waypoint eased
    over `turn_s` (a rotary-wing's pivot at a line end, or the arcs a planner
    sampled for a fixed-wing); with `bank`, the roll is a coordinated turn's,
    atan(v·ω / g). What a sensor needs to sweep a planned coverage path with
    no navigation error in the way (benchmarks/sensor_terrain.py).
    """
    p = np.asarray(path_local, dtype=np.float64).reshape(-1, 3)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    p = p[np.concatenate([[True], step > 1e-6])]
    if len(p) < 2:
        raise ValueError("a path needs at least two distinct waypoints")
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    times = np.arange(0.0, along[-1] / speed_mps, 1.0 / rate_hz)
    s = times * speed_mps
    position = np.column_stack([np.interp(s, along, p[:, k]) for k in range(3)])
    segment = np.diff(p, axis=0)
    heading = np.unwrap(np.arctan2(segment[:, 1], segment[:, 0]))  # ENU yaw, counter-clockwise from east
    index = np.clip(np.searchsorted(along, s, side="right") - 1, 0, len(segment) - 1)
    yaw = heading[index]
    window = max(int(round(turn_s * rate_hz)), 1)
    if window > 1 and len(yaw) > window:
        kernel = np.ones(window) / window
        yaw = np.convolve(np.pad(yaw, (window // 2, window - 1 - window // 2), mode="edge"), kernel, mode="valid")
    roll = np.zeros_like(yaw)
    if bank:
        rate = np.gradient(yaw, times) if len(yaw) > 1 else np.zeros_like(yaw)
        roll = -np.arctan(speed_mps * rate / G)  # left turn (ω > 0): left wing down, a negative FLU roll
    q = np.column_stack(
        [
            np.cos(yaw / 2) * np.cos(roll / 2),
            np.cos(yaw / 2) * np.sin(roll / 2),
            np.sin(yaw / 2) * np.sin(roll / 2),
            np.sin(yaw / 2) * np.cos(roll / 2),
        ]
    )
    return Trajectory(times, q, position)
