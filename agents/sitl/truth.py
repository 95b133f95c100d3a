"""The simulator's truth: the true track at every physics step, and the true IMU of the last step."""

from __future__ import annotations

import threading

import numpy as np

from agents.platforms import GRAVITY, VehicleState
from mapping.pose import quat_conjugate, quat_multiply, quat_rotate, quat_to_rotvec


class TruthRecorder:
    """Times (simulated s), positions (NED m) and attitudes (q NED-from-FRD) of every step, from `start`; and
    the last step's true body rates (FRD rad/s) and specific force (FRD m/s², (0, 0, −g) level at rest)."""

    def __init__(self, start: VehicleState):
        self._lock = threading.Lock()  # the loop appends while other threads read
        self._times: list[float] = [0.0]
        self._positions: list[np.ndarray] = [start.position_ned_m.copy()]
        self._attitudes: list[np.ndarray] = [start.attitude_ned_frd.copy()]
        self.gyro = np.zeros(3)
        self.accel = np.array([0.0, 0.0, -GRAVITY])

    def record(self, before: VehicleState, new: VehicleState, dt: float) -> None:
        """One step from `before` to `new`: its rates and specific force, and the new state on the track."""
        dq = quat_multiply(quat_conjugate(before.attitude_ned_frd), new.attitude_ned_frd)
        self.gyro = quat_to_rotvec(dq) / dt
        accel = (new.velocity_ned_mps - before.velocity_ned_mps) / dt
        self.accel = quat_rotate(quat_conjugate(new.attitude_ned_frd), accel - np.array([0.0, 0.0, GRAVITY]))
        with self._lock:
            self._times.append(new.time_s)
            self._positions.append(new.position_ned_m.copy())
            self._attitudes.append(new.attitude_ned_frd.copy())

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(times (N,), positions NED (N, 3), q NED-from-FRD (N, 4)) so far."""
        with self._lock:
            return np.array(self._times), np.array(self._positions), np.array(self._attitudes)
