"""The leaf executor: a `scan-map-single` leaf flown through the MAVLink bridge on a worker thread, captured as it goes.

`LeafFlight` is what `Agent.fly` returns and what the agent service will host:
the bridge flies the mission on a worker thread (`MavlinkBridge.fly_waypoints`:
upload, arm, take off, start, MISSION_ITEM_REACHED), while the iterating
thread turns the pose streams into `CloudChunk`s: the `CaptureClock` says
which windows to capture, the sensor captures each along the SITL's *true*
trajectory (the bridge's `truth_poses()`, simulation only), and every return
is georeferenced with the *estimated* pose at its own timestamp (the
autopilot's, or the agent's own INS/GNSS filter, `InsPoses`).

Time. Every timestamp is the vehicle's clock: MAVLink time_boot_ms / 1000,
which on `skyfuse sitl --speedup K` is simulated seconds (PoseSample.time_s).
Point times in the clouds are on that clock too.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from agents.capture_clock import CaptureClock
from agents.errors import AgentError
from agents.georeference import CloudChunk, capture_chunk, local_window
from agents.ins_poses import InsPoses

if TYPE_CHECKING:
    from agents.agent import Agent
    from tst.model import ScanMapSingleNode

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FlightProgress:
    """Where a flight stands: mission items reached of the total, points and chunks captured, vehicle time (s)."""

    items_reached: int
    items_total: int
    points: int
    chunks: int
    vehicle_time_s: float | None
    state: str  # "flying", "capturing", "homing" (the way home's bends, not captured), "done", "aborted"


class LeafFlight:
    """One leaf being flown: iterate it for `CloudChunk`s; `report` is the bridge's FlightReport when done.

    The bridge flies the mission on a worker thread (`MavlinkBridge.fly_waypoints`:
    upload, arm, take off, start, MISSION_ITEM_REACHED), while the iterating
    thread turns the pose streams into chunks: every `chunk_s` of vehicle time
    that the truth and the estimate both cover (the `CaptureClock`'s windows,
    the survey only), the sensor captures along the
    truth and the returns are georeferenced with the estimate (the autopilot's,
    or with pose_source="ins" the agent's INS/GNSS filter, `InsPoses`, aligned
    before the worker starts). Leaving the iteration early (break, `close()`,
    an exception, the generator collected) sets the bridge's `cancel` event:
    fly_waypoints aborts (RTL or land) and returns, and the worker thread is
    joined before the iteration ends, so nothing is left running.
    """

    def __init__(self, agent: Agent, leaf: ScanMapSingleNode, bridge, sensor, on_progress):
        self.agent, self.leaf, self.bridge, self.sensor = agent, leaf, bridge, sensor
        self.on_progress = on_progress
        self.report = None
        self.error: BaseException | None = None
        self.points = 0
        self.chunks = 0
        self.ins: InsPoses | None = None
        self._events: queue.Queue = queue.Queue()
        self._done = threading.Event()
        self._cancel = threading.Event()
        self._worker: threading.Thread | None = None
        self._started = False
        self._gen: weakref.ref | None = None

    # The flight, on the worker thread: the bridge's own procedure, its progress forwarded.
    def _fly(self) -> None:
        c = self.agent.config
        try:
            self.report = self.bridge.fly_waypoints(
                list(self.leaf.params.path),
                speed_mps=c.speed_mps or self.leaf.params.speed_mps,
                homing=list(self.leaf.params.homing),  # flown after the path, under the mission: not captured
                on_progress=lambda item, report: self._events.put(
                    (item, len(report.mission), report.mission.waypoint_seqs[-1])
                ),
                timeout_s=c.flight_timeout_s,
                cancel=self._cancel,  # set when the iteration is left early: the bridge aborts (RTL or land)
            )
        except BaseException as exc:  # noqa: BLE001  handed to the iterating thread, which raises it
            self.error = exc
        finally:
            self._done.set()

    def __iter__(self) -> Iterator[CloudChunk]:
        if self._started:
            raise AgentError("a LeafFlight can be iterated once")
        self._started = True
        gen = self._iterate()
        self._gen = weakref.ref(gen)  # weak: a `break` still drops (and so closes) the generator at once
        return gen

    def __enter__(self) -> LeafFlight:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _iterate(self) -> Iterator[CloudChunk]:
        bridge, world, c = self.bridge, self.agent.world, self.agent.config
        truth = bridge.truth_poses()
        if truth is None:
            raise AgentError("the vehicle sends no simulator truth (SIM_STATE): the simulated sensors need it")
        estimate = bridge.poses()
        to_local = world.lonlatalt_to_local
        try:
            if c.pose_source == "ins":
                self.ins = InsPoses(bridge, c, to_local)
                self.ins.request_streams()
                self.ins.align()  # on the ground, before the worker arms and takes off
            else:
                bridge.set_raw_sensor_streams(
                    -1.0
                )  # best effort: an autopilot that refuses keeps sending; nothing breaks
        except BaseException:
            if self.ins is not None:
                self.ins.close()
            truth.close()
            estimate.close()
            raise
        yield from self._run(truth, estimate, to_local)

    def _latest_pose_time(self, estimate) -> float | None:
        return self.ins.latest_time if self.ins is not None else _latest_time(estimate)

    def _first_pose_time(self, estimate) -> float:
        return self.ins.first_time if self.ins is not None else _first_time(estimate)

    def _run(self, truth, estimate, to_local) -> Iterator[CloudChunk]:
        bridge, c = self.bridge, self.agent.config
        rng = np.random.default_rng(c.seed)
        self._worker = threading.Thread(target=self._fly, name=f"fly-{self.leaf.id.hex[:8]}", daemon=True)
        # The link's reader thread hands out mission progress and poses in the order they came, the worker's
        # events may lag both: this queue tells when the survey has ended before the worker's event says at what
        # time, so no chunk runs on into the way home meanwhile.
        progress = bridge.mission_progress()
        self._worker.start()
        clock = CaptureClock.for_flight(c.chunk_s, during_transit=c.capture_during_transit)
        total = None
        first_s = lambda: max(_first_time(truth), self._first_pose_time(estimate))  # noqa: E731  asked once
        try:
            while True:
                finished = self._done.is_set()  # read first: everything before it is in the streams
                if self.ins is not None:
                    self.ins.update()
                times = (_latest_time(truth), self._latest_pose_time(estimate))  # before the progress, as it came
                while (msg := progress.get(0.0)) is not None:
                    clock = clock.past(msg)
                while not self._events.empty():
                    item, total, survey_end = self._events.get()
                    clock = clock.reached(item.kind, item.seq, item.time_s, survey_end)
                    self._progress(clock.items_reached, total, estimate, clock.state)
                clock, windows = clock.windows(None if None in times else min(times), first_s)
                for t0, t1 in windows:
                    chunk = self._chunk(t0, t1, truth, estimate, to_local, rng)
                    if chunk is not None:
                        yield chunk
                        self._progress(clock.items_reached, total, estimate, clock.state)
                if finished:
                    break
                time.sleep(0.02)
            if self.error is not None:
                raise AgentError(f"the flight failed: {self.error}") from self.error
            if self.ins is not None:
                self.ins.finish()  # the flight is over: filter everything that came
            last = clock.last_window(self._latest_pose_time(estimate))
            if last is not None:
                chunk = self._chunk(*last, truth, estimate, to_local, rng)
                if chunk is not None:
                    yield chunk
            state = "aborted" if self.report is not None and self.report.aborted else "done"
            self._progress(clock.items_reached, total, estimate, state)
        finally:
            progress.close()
            if not self._done.is_set():  # left early: the bridge's fly_waypoints aborts (RTL or land) and returns
                self._cancel.set()
                self._worker.join(_CANCEL_JOIN_S)
                if self._worker.is_alive():  # stuck in a set-up step: command the abort from here
                    log.warning("the flight did not stop within %.0f s of its cancel; aborting", _CANCEL_JOIN_S)
                    try:
                        bridge.abort()
                    except Exception as exc:  # noqa: BLE001  the link may be gone; the vehicle's failsafe takes over
                        log.warning("abort after leaving the flight early failed: %s", exc)
            if self.ins is not None:
                self.ins.close()
            truth.close()
            estimate.close()

    def _progress(self, reached, total, estimate, state) -> None:
        if self.on_progress is not None:
            self.on_progress(
                FlightProgress(
                    reached,
                    total or len(self.leaf.params.path),
                    self.points,
                    self.chunks,
                    _latest_time(estimate),
                    state,
                )
            )

    def _chunk(self, t0, t1, truth, estimate, to_local, rng) -> CloudChunk | None:
        """Capture [t0, t1) along the truth; georeference with the estimate; None when nothing came back."""
        margin = 1.0  # s of poses either side, so every return's time is bracketed
        true_traj = local_window(truth.samples, t0 - margin, t1 + margin, to_local)
        if self.ins is not None:
            est_traj = self.ins.window(t0 - margin, t1 + margin)
        else:
            est_traj = local_window(estimate.samples, t0 - margin, t1 + margin, to_local)
        if true_traj is None or est_traj is None:
            return None
        world = self.agent.world
        captured = capture_chunk(
            world, self.sensor, true_traj, est_traj, t0, t1, rng, radar_filter=self.agent.config.radar_post_filter
        )
        if captured is None:
            return None
        cloud, returns = captured
        self.points += len(cloud)
        self.chunks += 1
        return CloudChunk(
            str(self.leaf.id),
            self.chunks - 1,
            returns.sensor,
            float(t0),
            float(t1),
            cloud,
            est_traj,
            np.array(world.origin_utm),
            world.crs,
            true_traj,
            self.agent.config.pose_source,
        )

    def close(self) -> None:
        """Leave the flight: stop iterating, abort it (RTL or land) if it is still going; idempotent."""
        gen = self._gen() if self._gen is not None else None
        if gen is not None:
            gen.close()  # runs the iteration's finally: cancel, join the worker, close the streams

    def cancel(self) -> None:
        """Abort the flight from another thread (an operator's abort): the bridge aborts (RTL or land) and returns,
        and the iteration ends with what was captured, its last window included. `close` is the iterating
        thread's way out; a generator cannot be closed from another thread while it runs."""
        self._cancel.set()

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the worker (the bridge's fly_waypoints) to return."""
        if self._worker is not None:
            self._worker.join(timeout_s)


# Wall seconds to wait for fly_waypoints to honour its cancel event (it polls it every ~0.1 s; a set-up step in
# flight, e.g. a mission upload with its retries, finishes its own timeout first).
_CANCEL_JOIN_S = 15.0


def _latest_time(stream) -> float | None:
    sample = stream.latest
    return None if sample is None else float(sample.time_s)


def _first_time(stream) -> float:
    samples = stream.samples
    return float(samples[0].time_s) if samples else np.inf
