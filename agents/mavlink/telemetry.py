"""Telemetry → poses: where MAVLink's NED/FRD poses become skyfuse's ENU/FLU (DESIGN.md, Poses), once.

The raw sensors (HIGHRES_IMU, GPS_RAW_INT) become typed samples in `agents.mavlink.samples`.

MAVLink reports position as WGS84 (GLOBAL_POSITION_INT: lat/lon degE7, alt mm AMSL,
relative_alt mm above home, velocity cm/s NED) and attitude as the rotation from
body FRD to local NED (ATTITUDE_QUATERNION q1..q4 = w, x, y, z; or ATTITUDE's
roll/pitch/yaw, Z-Y-X Euler angles). A `PoseSample` is world(ENU about home)-from-
body(FLU), converted here with `mapping.pose.ned2enu` and `quat_ned_frd_to_enu_flu`
and nowhere else.

Time base: `PoseSample.time_s` is the *vehicle's* clock, `time_boot_ms / 1000` of
the GLOBAL_POSITION_INT that produced the sample (on `skyfuse sitl --speedup K` that
is simulated time, running K× wall time). `received_s` is the local
`time.monotonic()` at receipt, for latency and liveness only.

Truth (simulation only): SIM_STATE (msg 108) carries the simulator's true attitude
(q1..q4 NED/FRD), position (lat/lon: the int degE7 fields when set, else the float
degrees; alt m AMSL) and velocity (vn, ve, vd). It has no timestamp of its own, so a
truth sample takes the vehicle time of the most recent timestamped message; the
skyfuse SITL sends SIM_STATE in the same tick as GLOBAL_POSITION_INT. A real
autopilot does not send it.

Home (the ENU origin, fixed once chosen): the one given, else HOME_POSITION (the
bridge requests it when it first hears the vehicle), else, if none arrives within
`home_grace_s` of the first position fix, that fix's horizontal position with its
AMSL altitude minus its relative altitude (home's altitude by definition of
relative_alt). Position samples are held back during the grace period, so that every
sample of a stream is about the same origin. Heights are AMSL
throughout; the geoid's undulation is constant over a mission area, so ENU about a
home given in AMSL is metrically right.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np

from agents.mavlink.samples import Attitude, AttitudeSource
from agents.platforms import quat_from_euler_ned
from mapping.geo import LonLatAlt, geodetic2enu
from mapping.pose import (
    Pose,
    Trajectory,
    ned2enu,
    quat_ned_frd_to_enu_flu,
    quat_normalize,
)

_HDG_UNKNOWN = 65535  # GLOBAL_POSITION_INT.hdg: UINT16_MAX when the heading is not known


@dataclass(frozen=True, kw_only=True)
class Home:
    """The ENU origin: WGS84 lon/lat (degrees) and altitude (m AMSL); keyword-only, so the order cannot be confused."""

    lon_deg: float
    lat_deg: float
    alt_amsl_m: float

    @property
    def lonlatalt(self) -> LonLatAlt:
        return LonLatAlt(lon=self.lon_deg, lat=self.lat_deg, alt_m=self.alt_amsl_m)


@dataclass(frozen=True, eq=False)
class PoseSample:
    """One pose of the vehicle: world (ENU about home) from body (FLU), with its geodetic position.

    time_s: vehicle clock (time_boot_ms / 1000; simulated seconds on the skyfuse SITL).
    received_s: local time.monotonic() at receipt.
    """

    time_s: float
    received_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    position_enu_m: np.ndarray  # (3,) east, north, up about home
    quaternion_enu_flu: np.ndarray  # (4,) w, x, y, z: ENU-from-FLU, active
    velocity_enu_mps: np.ndarray  # (3,)
    attitude_source: AttitudeSource = "quaternion"

    @property
    def pose(self) -> Pose:
        return Pose(self.quaternion_enu_flu, self.position_enu_m)

    @property
    def position(self) -> LonLatAlt:
        return LonLatAlt(lon=self.lon_deg, lat=self.lat_deg, alt_m=self.alt_amsl_m)

    @property
    def attitude(self) -> Attitude:
        """The attitude this sample carries (the latest the autopilot sent, at this sample's time)."""
        return Attitude(self.time_s, self.quaternion_enu_flu, self.attitude_source)


# ---------------------------------------------------------------------------
# Conversions (vectorised over leading axes)


def enu_about(home: Home, *, lon_deg, lat_deg, alt_amsl_m) -> np.ndarray:
    """WGS84 positions (keyword-only: the order cannot be confused) as ENU metres about `home`, (..., 3)."""
    e, n, u = geodetic2enu(lon_deg, lat_deg, alt_amsl_m, home.lonlatalt)
    return np.stack([e, n, u], axis=-1)


def samples_to_trajectory(samples: list[PoseSample]) -> Trajectory:
    """The samples as a `mapping.pose.Trajectory` (ENU-from-FLU, vehicle time); repeated times keep the latest."""
    if not samples:
        raise ValueError("no pose samples to make a trajectory of")
    times = np.array([s.time_s for s in samples])
    order = np.argsort(times, kind="stable")
    times = times[order]
    keep = np.append(times[1:] != times[:-1], True)  # the last of each run of equal times
    idx = order[keep]
    return Trajectory(
        times[keep],
        np.array([samples[i].quaternion_enu_flu for i in idx]),
        np.array([samples[i].position_enu_m for i in idx]),
    )


# ---------------------------------------------------------------------------
# The tracker: messages in, samples out


class PoseTracker:
    """Turns GLOBAL_POSITION_INT + ATTITUDE_QUATERNION/ATTITUDE (+ HOME_POSITION) into `PoseSample`s,
    and SIM_STATE into truth samples. Feed it every message; it keeps the latest attitude."""

    def __init__(self, home: Home | None = None, home_grace_s: float = 1.5) -> None:
        self.home = home
        self.home_source: Literal["given", "home_position", "first_fix"] | None = "given" if home else None
        self.home_grace_s = home_grace_s
        self._first_fix_at: float | None = None
        self._q_ned_frd: np.ndarray | None = None
        self._attitude_source: AttitudeSource = "none"
        self._attitude_time_s: float | None = None
        self._last_time_s: float | None = None

    @property
    def vehicle_time_s(self) -> float | None:
        """time_boot_ms / 1000 of the latest timestamped message from the vehicle."""
        return self._last_time_s

    @property
    def attitude(self) -> Attitude | None:
        """The latest ATTITUDE_QUATERNION (or ATTITUDE) as ENU-from-FLU; converted when asked, not per message."""
        q, t = self._q_ned_frd, self._attitude_time_s
        if q is None or t is None:
            return None
        return Attitude(t, quat_ned_frd_to_enu_flu(quat_normalize(q)), self._attitude_source)

    def feed(self, msg) -> tuple[Literal["estimate", "truth"], PoseSample] | None:
        kind = msg.get_type()
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            self._last_time_s = boot_ms / 1000.0
        if kind == "HOME_POSITION" and self.home is None:
            self.home = Home(lon_deg=msg.longitude / 1e7, lat_deg=msg.latitude / 1e7, alt_amsl_m=msg.altitude / 1000.0)
            self.home_source = "home_position"
        elif kind == "ATTITUDE_QUATERNION":
            self._q_ned_frd = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            self._attitude_source, self._attitude_time_s = "quaternion", self._last_time_s
        elif kind == "ATTITUDE" and self._attitude_source != "quaternion":
            self._q_ned_frd = quat_from_euler_ned(msg.roll, msg.pitch, msg.yaw)
            self._attitude_source, self._attitude_time_s = "euler", self._last_time_s
        elif kind == "GLOBAL_POSITION_INT":
            sample = self._estimate(msg)
            return None if sample is None else ("estimate", sample)
        elif kind == "SIM_STATE" and self.home is not None and self._last_time_s is not None:
            return "truth", self._truth(msg)
        return None

    def _estimate(self, msg) -> PoseSample | None:
        lat, lon = msg.lat / 1e7, msg.lon / 1e7
        alt, rel = msg.alt / 1000.0, msg.relative_alt / 1000.0
        if self.home is None:
            now = time.monotonic()
            self._first_fix_at = self._first_fix_at or now
            if now - self._first_fix_at < self.home_grace_s:
                return None  # still hoping for HOME_POSITION
            self.home, self.home_source = Home(lon_deg=lon, lat_deg=lat, alt_amsl_m=alt - rel), "first_fix"
        q, source = self._q_ned_frd, self._attitude_source
        if q is None or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            # No attitude stream: the heading (cdeg from north, UINT16_MAX if unknown) gives yaw only.
            known = msg.hdg != _HDG_UNKNOWN
            yaw = math.radians(msg.hdg / 100.0) if known else 0.0
            q, source = quat_from_euler_ned(0.0, 0.0, yaw), ("heading" if known else "none")
        return PoseSample(
            time_s=msg.time_boot_ms / 1000.0,
            received_s=time.monotonic(),
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=alt,
            rel_alt_m=rel,
            position_enu_m=enu_about(self.home, lon_deg=lon, lat_deg=lat, alt_amsl_m=alt),
            quaternion_enu_flu=quat_ned_frd_to_enu_flu(quat_normalize(q)),
            velocity_enu_mps=ned2enu(np.array([msg.vx, msg.vy, msg.vz]) / 100.0),
            attitude_source=source,
        )

    def _truth(self, msg) -> PoseSample:
        lat = msg.lat_int / 1e7 if getattr(msg, "lat_int", 0) else float(msg.lat)
        lon = msg.lon_int / 1e7 if getattr(msg, "lon_int", 0) else float(msg.lon)
        alt = float(msg.alt)
        return PoseSample(
            time_s=self._last_time_s,
            received_s=time.monotonic(),
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=alt,
            rel_alt_m=alt - self.home.alt_amsl_m,
            position_enu_m=enu_about(self.home, lon_deg=lon, lat_deg=lat, alt_amsl_m=alt),
            quaternion_enu_flu=quat_ned_frd_to_enu_flu(np.array([msg.q1, msg.q2, msg.q3, msg.q4])),
            velocity_enu_mps=ned2enu(np.array([msg.vn, msg.ve, msg.vd])),
            attitude_source="quaternion",
        )


# ---------------------------------------------------------------------------
# Streams


class PoseStream:
    """A stream of `PoseSample`s: iterate (blocking until closed), `get(timeout)`, or read `samples`.

    It keeps every sample since it was opened (`samples`, `trajectory()`), and a
    bounded queue for iteration (the oldest are dropped if nobody reads).
    """

    def __init__(self, maxlen: int = 100_000, on_close: Callable[[], None] | None = None) -> None:
        self._queue: deque[PoseSample] = deque(maxlen=maxlen)
        self._all: list[PoseSample] = []
        self._cond = threading.Condition()
        self._closed = False
        self._on_close = on_close

    def push(self, sample: PoseSample) -> None:
        """Add a sample (the bridge's reader thread: the stream's one producer)."""
        with self._cond:
            self._queue.append(sample)
            self._all.append(sample)
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None) -> PoseSample | None:
        """The next sample, or None after `timeout_s` (or once closed and drained)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                if self._closed:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft()

    def __iter__(self) -> Iterator[PoseSample]:
        while (sample := self.get()) is not None:
            yield sample

    @property
    def samples(self) -> list[PoseSample]:
        with self._cond:
            return list(self._all)

    @property
    def latest(self) -> PoseSample | None:
        with self._cond:
            return self._all[-1] if self._all else None

    def trajectory(self) -> Trajectory:
        """Everything received so far as a Trajectory in local ENU (vehicle time)."""
        return samples_to_trajectory(self.samples)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._on_close is not None:
            self._on_close()

    def __enter__(self) -> PoseStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
