"""The typed samples the bridge publishes: MAVLink's NED/FRD made ENU/FLU once, here, each on the vehicle's clock.

- `ImuSample` ← HIGHRES_IMU: angular rate (rad/s), specific force (m/s²) and,
  when `fields_updated` marks all three valid, the magnetic field (gauss), in
  body FLU; time_usec / 1e6.
- `GnssFix` ← GPS_RAW_INT: the WGS84 position (`mapping.geo.LonLatAlt`, alt
  AMSL), the fix type, and the fix's σ along east, north and up when the
  receiver gives h_acc and v_acc; time_usec / 1e6.
- `Attitude` ← ATTITUDE_QUATERNION (or ATTITUDE's Euler angles, or the
  heading alone): ENU-from-FLU, active, scalar first; time_boot_ms / 1000.
- `MissionProgress` ← MISSION_ITEM_REACHED and MISSION_CURRENT: the item
  reached, or the item now flown to, at the vehicle time of the latest
  timestamped message (neither message carries a time of its own).

Body vectors go FRD → FLU with `mapping.pose.frd_to_flu` (y and z negated:
exact in floating point), attitudes with `quat_ned_frd_to_enu_flu`.

A `SampleQueue` hands samples from the link's reader thread to one consumer
(`get` with a timeout, or `drain` all that came), like the link's inboxes.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

import numpy as np

from agents.mavlink.link import mavlink
from mapping.geo import LonLatAlt
from mapping.pose import frd_to_flu

AttitudeSource = Literal["quaternion", "euler", "heading", "none"]

# HIGHRES_IMU.fields_updated: the magnetometer's three axes (bits 6–8).
_MAG_BITS = mavlink.HIGHRES_IMU_UPDATED_XMAG | mavlink.HIGHRES_IMU_UPDATED_YMAG | mavlink.HIGHRES_IMU_UPDATED_ZMAG


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One IMU sample in body FLU: rate (rad/s), specific force (m/s², (0, 0, +g) level at rest), field (gauss)."""

    time_s: float
    gyro_flu: np.ndarray  # (3,)
    accel_flu: np.ndarray  # (3,)
    mag_flu: np.ndarray | None = None  # (3,); None: no valid reading with this sample


@dataclass(frozen=True)
class GnssFix:
    """One GNSS fix: WGS84 position (alt AMSL), the GPS_FIX_TYPE, and its σ along east, north, up (m) if given."""

    time_s: float
    position: LonLatAlt
    fix_type: int
    sigma_enu_m: tuple[float, float, float] | None = None

    @property
    def is_3d(self) -> bool:
        """A 3D fix or better: the only kind that gives a position in all three axes."""
        return self.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX


@dataclass(frozen=True, eq=False)
class Attitude:
    """The autopilot's attitude: ENU-from-FLU (w, x, y, z), and what it was made from."""

    time_s: float
    quaternion_enu_flu: np.ndarray  # (4,)
    source: AttitudeSource = "quaternion"


@dataclass(frozen=True)
class MissionProgress:
    """A mission item reached ("reached", MISSION_ITEM_REACHED), or now flown to ("current", MISSION_CURRENT)."""

    time_s: float | None  # vehicle clock of the latest timestamped message; None before any
    seq: int
    event: Literal["reached", "current"]


def imu_sample(msg) -> ImuSample:
    """HIGHRES_IMU (body FRD) as an `ImuSample` (body FLU)."""
    mag = None
    if getattr(msg, "fields_updated", 0) & _MAG_BITS == _MAG_BITS:
        mag = frd_to_flu(np.array([msg.xmag, msg.ymag, msg.zmag], dtype=np.float64))
    return ImuSample(
        msg.time_usec * 1e-6,
        frd_to_flu(np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64)),
        frd_to_flu(np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64)),
        mag,
    )


def gnss_fix(msg) -> GnssFix:
    """GPS_RAW_INT (degE7, mm AMSL, h_acc/v_acc mm; 0 when unknown) as a `GnssFix`."""
    h_acc, v_acc = getattr(msg, "h_acc", 0), getattr(msg, "v_acc", 0)
    sigma = (h_acc / 1000.0, h_acc / 1000.0, v_acc / 1000.0) if h_acc > 0 and v_acc > 0 else None
    return GnssFix(msg.time_usec * 1e-6, LonLatAlt(lon=msg.lon * 1e-7, lat=msg.lat * 1e-7, alt_m=msg.alt * 1e-3),
                   msg.fix_type, sigma)  # fmt: skip


def mission_progress(msg, time_s: float | None) -> MissionProgress:
    """MISSION_ITEM_REACHED or MISSION_CURRENT as a `MissionProgress` at vehicle time `time_s`."""
    return MissionProgress(time_s, msg.seq, "reached" if msg.get_type() == "MISSION_ITEM_REACHED" else "current")


T = TypeVar("T")


class SampleQueue(Generic[T]):
    """Samples queued for one consumer by the reader thread; `close()` stops them (register before you need them).

    Unbounded unless `maxlen` is given (then the oldest are dropped): the INS
    must see every IMU sample, however long its consumer was busy.
    """

    def __init__(self, maxlen: int | None = None, on_close: Callable[[], None] | None = None) -> None:
        self._queue: deque[T] = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self._on_close = on_close

    def put(self, sample: T) -> None:
        with self._cond:
            self._queue.append(sample)
            self._cond.notify_all()

    def get(self, timeout_s: float = 0.0) -> T | None:
        """The oldest sample (removed), or None after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft()

    def drain(self) -> list[T]:
        """Every sample queued so far, oldest first (removed)."""
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def close(self) -> None:
        if self._on_close is not None:
            self._on_close()

    def __enter__(self) -> SampleQueue[T]:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
