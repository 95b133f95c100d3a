"""The operator gateway (issue 12): goals in on `missions/submit`, plans and status out on `missions/<mid>/...`.

It holds no algorithm. A submit is decoded and its goal checked with the
`tst` package; an invalid goal is answered with the errors (each naming the
node's path and the field) and nothing is stored. A valid one is stored,
answered with its mission id at once, and queued for delegation, which runs
on the service's own worker thread (never in a Zenoh callback: the
ZenohBroker's queries would wait on the callback's own thread):

    submitted → delegating → planned, or failed with the reason

Delegation is issue 2's Delegator behind a ZenohBroker on the same bus, so
the `delegation` role lives inside this service for now. Each mission's
status and plan go out through a latest publisher, so a client that
subscribes after the reply still gets the latest at once.
`missions/<mid>/abort` marks a mission aborted.

It then follows the flight from the agents' states (`agents/*/state`) and
tokens (`agents/*/alive`), for the agents the plan gives a leaf:

    planned → flying (the first reports flying) → done (every one reports done),
    or failed (one reports failed, or a flying one's token goes)
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from delegation.context import DelegationContext
from delegation.delegate import Delegator
from delegation.intervals import interval_conflicts
from delegation.plan import PlanConfig, default_mission_start
from delegation.schedule import plan_network, with_windows
from services.agent_state import STATES, AgentState
from services.bus.codec import JSON_ENCODING, Encoded, Messages, PayloadError, encode_message
from services.bus.keys import AgentKey, KeyNameError, Keys, MissionKey
from services.bus.session import Bus
from services.delegation_host import MAX_DELEGATION_BYTES, ZenohBroker
from services.store import MissionState, MissionStore, StoreError
from tst.model import Node
from tst.serialization import to_data
from tst.validate import TSTValidationError, parse_tst

log = logging.getLogger(__name__)

S = MissionState


class Submit(BaseModel):
    """A goal for the operator: the goal TST as a JSON object, or as JSON text."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["submit"] = "submit"
    version: int = 1
    goal: dict[str, Any] | str


class Submitted(BaseModel):
    """The operator's answer to a valid goal: the id of the mission it stored."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["submitted"] = "submitted"
    version: int = 1
    mission: str


class Abort(BaseModel):
    """A request to abort a mission, with the operator's reason."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["abort"] = "abort"
    version: int = 1
    reason: str = Field("aborted by the operator", max_length=1000)


class Status(BaseModel):
    """Where a mission stands: published on `missions/<mid>/status`, and the answer to an abort."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["status"] = "status"
    version: int = 1
    mission: str
    state: MissionState
    message: str = ""


class PlanMessage(BaseModel):
    """A version of a mission's plan TST, as JSON data: published on `missions/<mid>/plan`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["plan"] = "plan"
    version: int = 1
    mission: str
    plan_version: int = Field(ge=1)
    tst: dict[str, Any]


SUBMITS = Messages(Submit)
SUBMITTED = Messages(Submitted)
ABORTS = Messages(Abort)
STATUSES = Messages(Status)
PLANS = Messages(PlanMessage, max_bytes=MAX_DELEGATION_BYTES)  # a plan carries every leaf's path


class OperatorConfig(BaseModel):
    """The operator's delegation: the plan's settings, and how long it waits for bids and for an award."""

    model_config = ConfigDict(extra="forbid")
    plan: PlanConfig = PlanConfig()
    bid_timeout_s: float = Field(5.0, gt=0, description="how long an auction collects bids")
    delegate_timeout_s: float = Field(30.0, gt=0, description="how long an award waits for the agent's answer")


@dataclass
class _Flight:
    """A planned or flying mission the operator follows: its leaf agents, and what those that are done flew."""

    agents: tuple[str, ...]
    state: MissionState = MissionState.PLANNED
    done: dict[str, tuple[int, int]] = field(default_factory=dict)  # agent → (chunks, points)


def leaf_agents(plan: Node) -> tuple[str, ...]:
    """The agents a plan gives a scan-map-single leaf, sorted."""
    return tuple(sorted({n.agent for _, n in plan.walk() if n.kind == "scan-map-single" and n.agent}))


def goal_of(submit: Submit) -> Node:
    """The goal TST of a submit, checked; TSTValidationError naming each node's path and field otherwise."""
    data = submit.goal
    if isinstance(data, str):
        try:
            data = json.loads(data)
        except json.JSONDecodeError as exc:
            raise PayloadError(f"goal: not JSON text ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    return parse_tst(data)


class OperatorService:
    """`missions/submit` and `missions/*/abort` on `bus`, missions in `store`; a context manager."""

    def __init__(self, bus: Bus, store: MissionStore, config: OperatorConfig | None = None) -> None:
        self.bus = bus
        self.keys: Keys = bus.keys
        self.store = store
        self.config = config or OperatorConfig()
        self._declared: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._publishing = threading.Lock()  # the worker and an abort's callback both publish
        self._jobs: queue.Queue[str | None] = queue.Queue()
        self._worker: threading.Thread | None = None
        self._stopping = threading.Event()  # the missions still queued stay submitted, for the next run to take
        self._flights: dict[str, _Flight] = {}  # the missions followed, planned or flying
        self._following = threading.Lock()  # the state and token callbacks, and the worker, update them

    def start(self) -> OperatorService:
        """Start the delegation worker, answer submits and aborts, then show the service alive."""
        if self._worker is not None:
            raise RuntimeError("the operator is already started")
        self._worker = threading.Thread(target=self._work, name="operator-delegation", daemon=True)
        self._worker.start()
        self._resume()
        declare = self._declared.append
        declare(self.bus.answer(self.keys.submit(), SUBMITS.decode, self._submit))
        declare(self.bus.answer(self.keys.every_mission("abort"), ABORTS.decode, self._abort))
        declare(self.bus.subscribe(self.keys.every_agent("state"), STATES.decode, self._on_agent_state))
        declare(self.bus.watch_alive(self.keys.every_agent("alive"), self._on_alive))
        declare(self.bus.token(self.keys.service_alive("operator")))
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop answering, then let the worker finish its current step (its queries have timeouts) and stop."""
        declared, self._declared = self._declared, []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as exc:  # gone with its session already
                log.debug("undeclaring %r: %s", entity, exc)
        if self._worker is not None:
            self._stopping.set()
            self._jobs.put(None)
            self._worker.join(timeout_s)  # a daemon: a delegation still waiting on a query cannot hold the exit
            self._worker = None

    def __enter__(self) -> OperatorService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _resume(self) -> None:
        """Missions an earlier run left behind: a submitted one is delegated now; one cut off while delegating fails,
        since its auctions' bids and awards went with that run."""
        for mission in self.store.missions(S.DELEGATING):
            self._end(mission.id, S.FAILED, "the operator stopped while delegating it; submit the goal again")
        for mission in self.store.missions(S.SUBMITTED):
            log.info("mission %s was submitted before the operator restarted; delegating it now", mission.id)
            self._jobs.put(mission.id)
        for state in (S.PLANNED, S.FLYING):  # their agents' states say how the flight goes on
            for mission in self.store.missions(state):
                plan = self.store.plan(mission.id)
                if plan is not None:
                    self._follow(mission.id, leaf_agents(plan.tst), state)

    # queryables

    def _submit(self, key: str, submit: Submit) -> Encoded:
        try:
            goal = goal_of(submit)
        except TSTValidationError as exc:
            raise PayloadError(str(exc)) from None
        try:
            mission = self.store.add_mission(goal)
        except StoreError as exc:
            log.error("cannot store a mission: %s", exc)
            raise PayloadError(f"the operator cannot store the mission: {exc}") from None
        log.info("mission %s submitted: %s", mission.id, goal.label)
        self._jobs.put(mission.id)
        return encode_message(Submitted(mission=mission.id))

    def _abort(self, key: str, abort: Abort) -> Encoded:
        try:
            parsed = self.keys.parse(key)
        except KeyNameError as exc:
            raise PayloadError(str(exc)) from None
        if not isinstance(parsed, MissionKey):
            raise PayloadError(f"{key} is not a mission's abort key")
        try:
            mission = self.store.advance(parsed.mission, S.ABORTED, abort.reason)
        except StoreError as exc:
            raise PayloadError(str(exc)) from None
        self._publish_status(Status(mission=mission.id, state=mission.state, message=mission.reason))
        return encode_message(Status(mission=mission.id, state=mission.state, message=mission.reason))

    # the worker

    def _work(self) -> None:
        while (mission_id := self._jobs.get()) is not None and not self._stopping.is_set():
            try:
                self._delegate(mission_id)
            except Exception:  # one mission's failure must not stop the next
                if self._stopping.is_set():
                    break  # the bus or the store closed under it: the next run fails it as cut off
                log.exception("delegating mission %s failed", mission_id)
                self._end(mission_id, S.FAILED, "the operator failed while delegating (see its log)")

    def _delegate(self, mission_id: str) -> None:
        """Delegate the mission's goal as `skyfuse plan` does, over the bus, and store and publish the plan."""
        goal = self.store.mission(mission_id).goal
        if not self._move(mission_id, S.DELEGATING, "delegating"):
            return
        if conflicts := interval_conflicts(goal):
            self._end(mission_id, S.FAILED, "; ".join(conflicts))
            return
        plan_config = self.config.plan
        broker = ZenohBroker(self.bus, self.keys, self.config.bid_timeout_s, self.config.delegate_timeout_s)
        start = default_mission_start(goal)
        delegator = Delegator(broker, plan_config.delegator, plan_config.partition)
        outcome = delegator.delegate(
            plan_config.operator, plan_config.delegator, goal, DelegationContext(mission_start=start)
        )
        if not outcome.ok:
            self._end(mission_id, S.FAILED, f"the goal cannot be satisfied: {outcome.reason}")
            return
        stn = plan_network(outcome.node, start, outcome.durations, outcome.sequences.items()).check()
        if not stn.consistent:
            self._end(mission_id, S.FAILED, f"the goal cannot be satisfied: {stn.conflict.explain()}")
            return
        plan = with_windows(outcome.node, stn, start)
        try:
            with self.store.transaction():
                if self.store.mission(mission_id).state != S.DELEGATING:
                    return  # aborted while delegating: the plan is not wanted any more
                stored = self.store.add_plan(mission_id, plan)
                agents = leaf_agents(plan)
                message = f"planned over {', '.join(agents) or 'no agent'}"
                self.store.advance(mission_id, S.PLANNED, message)
        except StoreError as exc:
            log.error("cannot store the plan of mission %s: %s", mission_id, exc)
            self._end(mission_id, S.FAILED, f"cannot store the plan: {exc}")
            return
        self._follow(mission_id, agents, S.PLANNED)  # before the plan goes out: the first states may come at once
        self._publish(
            self.keys.plan(mission_id), PlanMessage(mission=mission_id, plan_version=stored.version, tst=to_data(plan))
        )
        self._publish_status(Status(mission=mission_id, state=S.PLANNED, message=message))

    # following the flight

    def _follow(self, mission_id: str, agents: tuple[str, ...], state: MissionState) -> None:
        if agents:
            with self._following:
                self._flights[mission_id] = _Flight(agents, state)

    def _on_agent_state(self, key: str, state: AgentState) -> None:
        """planned → flying at the first leaf agent flying; → done when all are done; → failed at one failed."""
        if state.mission is None:
            return
        with self._following:
            flight = self._flights.get(state.mission)
            if flight is None or state.agent not in flight.agents:
                return
            moves: list[tuple[MissionState, str]] = []
            if state.leaf_state == "failed":
                moves.append((S.FAILED, f"agent {state.agent} failed: {state.message or 'no reason given'}"))
            elif state.leaf_state in ("flying", "done") and flight.state == S.PLANNED:
                moves.append((S.FLYING, f"{state.agent} started its leaf"))  # a done before any flying state still flew
            if state.leaf_state == "done":
                flight.done[state.agent] = (state.chunks, state.points)
                if set(flight.done) == set(flight.agents):
                    chunks = sum(c for c, _ in flight.done.values())
                    points = sum(p for _, p in flight.done.values())
                    moves.append((S.DONE, f"flown by {', '.join(flight.agents)}: {chunks} chunks, {points} points"))
            self._advance_flight(state.mission, flight, moves)

    def _on_alive(self, key: str, alive: bool) -> None:
        """A leaf agent of a flying mission, not done yet, whose token goes: the mission fails."""
        if alive:
            return
        try:
            parsed = self.keys.parse(key)
        except KeyNameError:
            return
        if not isinstance(parsed, AgentKey):
            return
        with self._following:
            for mission_id, flight in list(self._flights.items()):
                if flight.state == S.FLYING and parsed.agent in flight.agents and parsed.agent not in flight.done:
                    reason = f"agent {parsed.agent} left the bus while flying"
                    self._advance_flight(mission_id, flight, [(S.FAILED, reason)])

    def _advance_flight(self, mission_id: str, flight: _Flight, moves: list[tuple[MissionState, str]]) -> None:
        """Make the moves in order (under `_following`); a final state, or one refused (aborted), ends following."""
        for state, message in moves:
            if state == S.FAILED:
                log.warning("mission %s failed: %s", mission_id, message)
            if not self._move(mission_id, state, message) or state.is_terminal:
                self._flights.pop(mission_id, None)
                return
            flight.state = state

    def _move(self, mission_id: str, state: MissionState, message: str) -> bool:
        """Advance and publish; False when the mission cannot move there (aborted meanwhile)."""
        try:
            self.store.advance(mission_id, state, message)
        except StoreError as exc:
            log.info("mission %s: %s", mission_id, exc)
            return False
        self._publish_status(Status(mission=mission_id, state=state, message=message))
        return True

    def _end(self, mission_id: str, state: MissionState, reason: str) -> None:
        log.warning("mission %s %s: %s", mission_id, state.value, reason)
        self._move(mission_id, state, reason)

    def _publish_status(self, status: Status) -> None:
        self._publish(self.keys.status(status.mission), status)

    def _publish(self, key: str, message: BaseModel) -> None:
        encoded = encode_message(message, MAX_DELEGATION_BYTES)
        with self._publishing:
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self._publishers[key] = self.bus.latest_publisher(key, JSON_ENCODING)
            publisher.put(encoded.payload, encoding=encoded.encoding)
