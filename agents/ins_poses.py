"""The agent's own INS/GNSS poses in flight: the bridge's raw IMU and GNSS samples through `agents.estimation`."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from agents.errors import AgentError
from agents.estimation import EstimationError, InsGnssStream
from agents.mavlink.samples import ImuSample
from mapping.pose import Trajectory

if TYPE_CHECKING:
    from agents.agent import AgentConfig


class InsPoses:
    """The agent's own INS/GNSS poses: the vehicle's raw IMU and GNSS, from the bridge, filtered as they come.

    - **In.** The bridge's `raw_sensors()` queue: `ImuSample`s (HIGHRES_IMU,
      body FLU) and `GnssFix`es (GPS_RAW_INT, WGS84, σ when given; fixes below
      3D are skipped), decoded on the link's reader thread and drained here, on
      the caller's thread, into `agents.estimation.InsGnssStream` about the
      bridge's home.
    - **Streams.** Both are asked for at the vehicle's default rate
      (`bridge.set_raw_sensor_streams(0)`), so a stream that an
      earlier autopilot-pose flight stopped comes back; on the skyfuse SITL that
      is 50 Hz and 20 Hz. A vehicle that sends neither within `raw_wait_s`
      fails with an AgentError naming what is missing.
    - **Alignment** (`align`, before take-off): `agents.estimation.align_static`
      over `ins_align_s` of IMU data with the vehicle at rest (roll, pitch and
      gyro bias from the IMU, position from the fixes). Heading is not
      observable from a static IMU without a magnetometer; it is taken from the
      autopilot's `Attitude` at that moment (its ATTITUDE_QUATERNION yaw: on the
      SITL the true heading plus the vehicle's ~0.01 rad attitude bias, within
      the filter's `initial_yaw_sigma_rad`), not from GNSS course, which needs
      the vehicle to move.
    - **Filter** (`update`): `agents.estimation.InsGnssStream`, 50 Hz predict,
      20 Hz update, holding back 0.2 s of vehicle time so a fix is applied in
      order with the IMU samples around it.
    - **Magnetometer.** HIGHRES_IMU's xmag/ymag/zmag (gauss, FRD) go to the
      filter with their IMU sample when its `fields_updated` marks all three
      valid (bits 6–8; the skyfuse SITL sets 0x1FFF, a noise-free
      Rᵀ·(0.16, 0.01, 0.48) of its true attitude); the filter fuses them as a
      heading measurement at `ins.mag_rate_hz` (`InsGnssConfig.mag_fusion`),
      which holds the heading on straight legs where GNSS alone cannot.
    - **Time.** time_usec / 1e6 must be the vehicle's boot clock, the clock of
      the poses' time_boot_ms (simulated seconds on `skyfuse sitl`); a vehicle
      stamping UNIX time is refused.

    The GNSS bias is common to the fixes and the autopilot's estimate (one
    receiver), and not observable: a biased vehicle's INS cloud is offset by
    the bias, as its autopilot cloud is.
    """

    MESSAGES = ("HIGHRES_IMU", "GPS_RAW_INT")

    def __init__(self, bridge, config: AgentConfig, to_local: Callable[[np.ndarray], np.ndarray]):
        self.bridge, self.config, self.to_local = bridge, config, to_local
        self.stream: InsGnssStream | None = None  # made in align(), about the vehicle's home once it is known
        self._seen: set[str] = set()
        self._sensors = bridge.raw_sensors()  # ImuSample and GnssFix, queued on the link's reader thread

    def close(self) -> None:
        self._sensors.close()

    def request_streams(self) -> None:
        self.bridge.set_raw_sensor_streams(0.0)  # the vehicle may send them anyway; missing ones fail in align()

    def _drain(self) -> None:
        """Hand what the reader thread queued to the filter's buffers (fixes below 3D are skipped)."""
        fixes = []
        for sample in self._sensors.drain():
            if isinstance(sample, ImuSample):
                self._seen.add("HIGHRES_IMU")
                self.stream.add_imu(sample)
            else:
                self._seen.add("GPS_RAW_INT")
                if sample.is_3d:
                    fixes.append(sample)
        self.stream.add_gnss(fixes)

    def align(self) -> None:
        """Wait (wall `raw_wait_s`) for the raw streams and `ins_align_s` of them, then align on the ground."""
        c, bridge = self.config, self.bridge
        try:
            pose = bridge.wait_position(c.raw_wait_s)
        except Exception as exc:  # noqa: BLE001  BridgeError: no position, so no home either
            raise AgentError(f"pose_source='ins': {exc}") from None
        home = bridge.home
        if home is None:
            raise AgentError("pose_source='ins': the vehicle's home (the NED origin of its GNSS fixes) is unknown")
        self.stream = InsGnssStream(home.lonlatalt, c.ins, hold_back_s=0.2)
        speed = float(np.linalg.norm(pose.velocity_enu_mps))
        if speed > 0.5:
            raise AgentError(
                f"pose_source='ins' aligns the INS at rest before take-off, but the vehicle moves at {speed:.1f} m/s"
            )
        if pose.attitude_source == "none":
            raise AgentError("pose_source='ins' takes the initial heading from the autopilot, which sends no attitude")
        deadline = time.monotonic() + c.raw_wait_s
        while True:
            self._drain()
            missing = [m for m in self.MESSAGES if m not in self._seen]
            enough = self.stream.buffered_span_s() >= c.ins_align_s and self.stream.fixes_received > 0
            if not missing and enough:
                break
            if time.monotonic() > deadline:
                if missing:
                    raise AgentError(
                        f"pose_source='ins' needs the vehicle's raw {' and '.join(self.MESSAGES)}; "
                        f"no {' or '.join(missing)} arrived within {c.raw_wait_s:g} s"
                    )
                raise AgentError(
                    f"pose_source='ins': only {self.stream.buffered_span_s():.2f} s of IMU data and "
                    f"{self.stream.fixes_received} GNSS fixes within {c.raw_wait_s:g} s; "
                    f"the alignment needs {c.ins_align_s:g} s"
                )
            time.sleep(0.01)
        first = self.stream.buffered_imu_start
        if abs(first - pose.time_s) > 60.0:
            raise AgentError(
                f"HIGHRES_IMU time_usec ({first:.1f} s) is not on the vehicle's boot clock "
                f"(time_boot_ms {pose.time_s:.1f} s): the INS poses could not be matched to the returns"
            )
        try:
            self.stream.align(pose.attitude, duration_s=c.ins_align_s)  # its heading: the autopilot's, at rest
        except EstimationError as exc:
            raise AgentError(f"the INS alignment failed: {exc}") from None

    def update(self) -> int:
        """Filter what has arrived; the number of IMU samples used."""
        self._drain()
        try:
            return self.stream.process()
        except EstimationError as exc:
            raise AgentError(f"the INS/GNSS filter stopped: {exc}") from None

    def finish(self) -> None:
        """The flight is over: filter everything that came (no more holding back for late fixes)."""
        self.stream.hold_back_s = 0.0
        self.update()

    @property
    def first_time(self) -> float:
        t = self.stream.first_time
        return np.inf if t is None else float(t)

    @property
    def latest_time(self) -> float | None:
        return self.stream.latest_time

    def window(self, t0: float, t1: float) -> Trajectory | None:
        """The filter's poses over [t0, t1] (one either side) in the world's local frame, via WGS84."""
        from mapping.geo import enu2geodetic

        traj = self.stream.trajectory(t0, t1)
        if traj is None:
            return None
        e, n, u = traj.translations.T
        lon, lat, h = enu2geodetic(e, n, u, self.stream.origin)
        return Trajectory(traj.times, traj.rotations_wxyz, self.to_local(np.column_stack([lon, lat, h])))
