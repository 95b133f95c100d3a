"""The delegation service (issue 12, `skyfuse serve delegation`): goals in on `missions/<mid>/goal`, outcomes out
on `missions/<mid>/plan`.

It holds no algorithm: it runs `skyfuse plan`'s sequence (the goal's
interval check, issue 2's `Delegator`, the plan's temporal network, the plan
with its windows) behind a `ZenohBroker`, so the auctions are queries to the
agents on the bus. It may run on its own machine; with the operator in one
process (`serve all`) it is the same service on the same session.

- It subscribes (latest) to every mission's goal, the operator's
  `GoalMessage`, and to every mission's status. A goal is delegated once,
  when the operator's latest status for it says `delegating`: so a goal the
  operator has planned, failed or aborted since is not delegated again, when
  this service restarts and the goal caches come back.
- It publishes the outcome on `missions/<mid>/plan` through a latest
  publisher: the `PlanMessage` (version 1), or a `PlanFailure` with the
  reason. The operator stores the plan and publishes the status; this
  service writes no store. A mission with an outcome on the plan key
  already (its cache, from this run or the operator's copy) is skipped.
- Delegation runs on the service's own worker thread, one mission after
  another, never in a Zenoh callback (the ZenohBroker's queries would wait on
  the callback's own thread).
- It holds the `services/delegation/alive` token, which the operator
  watches: with no delegation service, a mission fails after a while instead
  of waiting for ever.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from delegation.context import DelegationContext
from delegation.delegate import Delegator
from delegation.intervals import interval_conflicts
from delegation.plan import PlanConfig, default_mission_start
from delegation.schedule import plan_network, with_windows
from services.bus.codec import JSON_ENCODING, Encoded, PayloadError, encode_message
from services.bus.keys import KeyNameError, Keys, MissionKey
from services.bus.session import Bus
from services.delegation_host import MAX_DELEGATION_BYTES, ZenohBroker
from services.operator import (
    GOALS,
    PLAN_OUTCOMES,
    STATUSES,
    GoalMessage,
    PlanFailure,
    PlanMessage,
    Status,
    undeclare_all,
)
from services.store import MissionState
from tst.model import Node
from tst.serialization import to_data
from tst.validate import TSTValidationError, parse_tst

log = logging.getLogger(__name__)


class DelegationConfig(BaseModel):
    """The plan's settings, and how long delegation waits for bids and for an award."""

    model_config = ConfigDict(extra="forbid")
    plan: PlanConfig = PlanConfig()
    bid_timeout_s: float = Field(5.0, gt=0, description="how long an auction collects bids")
    delegate_timeout_s: float = Field(30.0, gt=0, description="how long an award waits for the agent's answer")


class DelegationService:
    """Delegates each goal the operator publishes, over `bus`, and publishes its plan or failure; a context manager."""

    def __init__(self, bus: Bus, config: DelegationConfig | None = None) -> None:
        self.bus = bus
        self.keys: Keys = bus.keys
        self.config = config or DelegationConfig()
        self._declared: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._lock = threading.Lock()  # the callbacks and the worker share what follows
        self._goals: dict[str, Node] = {}  # mission → its goal, until it is taken
        self._delegating: set[str] = set()  # the missions whose latest status is delegating
        self._decided: set[str] = set()  # the missions with an outcome on the bus, or taken by this service
        self._jobs: queue.Queue[str | None] = queue.Queue()
        self._worker: threading.Thread | None = None
        self._stopping = threading.Event()

    def start(self) -> DelegationService:
        """Start the worker, hear outcomes, statuses and goals (each first from the caches), then show it alive."""
        if self._worker is not None:
            raise RuntimeError("the delegation service is already started")
        self._worker = threading.Thread(target=self._work, name="delegation", daemon=True)
        self._worker.start()
        declare = self._declared.append
        declare(self.bus.subscribe_latest(self.keys.every_mission("plan"), PLAN_OUTCOMES.decode, self._on_outcome))
        declare(self.bus.subscribe_latest(self.keys.every_mission("status"), STATUSES.decode, self._on_status))
        declare(self.bus.subscribe_latest(self.keys.every_mission("goal"), GOALS.decode, self._on_goal))
        declare(self.bus.token(self.keys.service_alive("delegation")))
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop hearing goals, then let the worker finish its current step (its queries have timeouts) and stop."""
        declared, self._declared = self._declared, []
        undeclare_all(declared)
        if self._worker is not None:
            self._stopping.set()
            self._jobs.put(None)
            self._worker.join(timeout_s)  # a daemon: a delegation still waiting on a query cannot hold the exit
            self._worker = None

    def __enter__(self) -> DelegationService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # what the bus says

    def _on_goal(self, key: str, message: GoalMessage) -> None:
        if self._mission_of(key, message.mission) is None:
            return
        try:
            goal = parse_tst(message.tst)
        except TSTValidationError as exc:
            log.warning("dropped the goal of mission %s: %s", message.mission, str(exc).splitlines()[0])
            return
        with self._lock:
            if message.mission not in self._decided:
                self._goals[message.mission] = goal
        self._offer(message.mission)

    def _on_status(self, key: str, status: Status) -> None:
        if self._mission_of(key, status.mission) is None:
            return
        with self._lock:
            if status.state == MissionState.DELEGATING:
                self._delegating.add(status.mission)
            else:
                self._delegating.discard(status.mission)
        self._offer(status.mission)

    def _on_outcome(self, key: str, outcome: PlanMessage | PlanFailure) -> None:
        if self._mission_of(key, outcome.mission) is None:
            return
        with self._lock:
            self._decided.add(outcome.mission)
            self._goals.pop(outcome.mission, None)

    def _offer(self, mission_id: str) -> None:
        """Queue the mission once its goal is here and its status says delegating, unless it has an outcome."""
        with self._lock:
            if mission_id in self._decided or mission_id not in self._goals or mission_id not in self._delegating:
                return
            self._decided.add(mission_id)
        self._jobs.put(mission_id)

    def _mission_of(self, key: str, named: str) -> str | None:
        """The mission of a mission key, when the message names the same one; else None, logged."""
        try:
            parsed = self.keys.parse(key)
        except KeyNameError as exc:
            log.warning("dropped a message: %s", exc)
            return None
        if not isinstance(parsed, MissionKey) or parsed.mission != named:
            log.warning("dropped a message on %s naming mission %r", key, named)
            return None
        return named

    # the worker

    def _work(self) -> None:
        while (mission_id := self._jobs.get()) is not None and not self._stopping.is_set():
            with self._lock:
                goal = self._goals.pop(mission_id, None)
                wanted = mission_id in self._delegating
            if goal is None or not wanted:
                continue  # planned, failed or aborted meanwhile
            log.info("delegating mission %s: %s", mission_id, goal.label)
            try:
                outcome = self._delegate(mission_id, goal)
            except Exception:  # one mission's failure must not stop the next
                if self._stopping.is_set():
                    break  # the bus closed under it: the operator offers it again to the next run
                log.exception("delegating mission %s failed", mission_id)
                outcome = PlanFailure(
                    mission=mission_id, reason="the delegation service failed while delegating (see its log)"
                )
            self._publish(mission_id, outcome)

    def _delegate(self, mission_id: str, goal: Node) -> PlanMessage | PlanFailure:
        """Delegate the goal as `skyfuse plan` does, over the bus: the plan with its windows, or why there is none."""
        if conflicts := interval_conflicts(goal):
            return PlanFailure(mission=mission_id, reason="; ".join(conflicts))
        plan_config = self.config.plan
        broker = ZenohBroker(self.bus, self.keys, self.config.bid_timeout_s, self.config.delegate_timeout_s)
        start = default_mission_start(goal)
        delegator = Delegator(broker, plan_config.delegator, plan_config.partition)
        outcome = delegator.delegate(
            plan_config.operator, plan_config.delegator, goal, DelegationContext(mission_start=start)
        )
        if not outcome.ok:
            return PlanFailure(mission=mission_id, reason=f"the goal cannot be satisfied: {outcome.reason}")
        stn = plan_network(outcome.node, start, outcome.durations, outcome.sequences.items()).check()
        if not stn.consistent:
            return PlanFailure(mission=mission_id, reason=f"the goal cannot be satisfied: {stn.conflict.explain()}")
        plan = with_windows(outcome.node, stn, start)
        return PlanMessage(mission=mission_id, plan_version=1, tst=to_data(plan))

    def _publish(self, mission_id: str, outcome: PlanMessage | PlanFailure) -> None:
        try:
            encoded = encode_message(outcome, MAX_DELEGATION_BYTES)
        except PayloadError as exc:  # a plan too big for the wire: the operator learns why
            encoded = encode_message(PlanFailure(mission=mission_id, reason=f"the plan cannot be sent: {exc}"))
        if isinstance(outcome, PlanFailure):
            log.warning("mission %s failed: %s", mission_id, outcome.reason)
        else:
            log.info("mission %s planned", mission_id)
        self._put(self.keys.plan(mission_id), encoded)

    def _put(self, key: str, encoded: Encoded) -> None:
        publisher = self._publishers.get(key)  # the worker's alone
        if publisher is None:
            publisher = self._publishers[key] = self.bus.latest_publisher(key, JSON_ENCODING)
        publisher.put(encoded.payload, encoding=encoded.encoding)
