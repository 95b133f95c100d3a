"""The operator gateway (issue 12): goals in on `missions/submit`, plans and status out on `missions/<mid>/...`.

It holds no algorithm. A submit is decoded and its goal checked with the
`tst` package; an invalid goal is answered with the errors (each naming the
node's path and the field) and nothing is stored. A valid one is stored,
answered with its mission id at once, and handed to delegation, which is a
service of its own (`services.delegation_service`, maybe on another
machine): the operator publishes the goal on `missions/<mid>/goal`, and the
delegation service answers on `missions/<mid>/plan` with the plan or the
reason it failed. Only the operator writes the store and publishes status:

    submitted → delegating → planned, or failed with the reason

A mission waits for its outcome as long as a delegation service is on the
bus (`services/delegation/alive`); with none for `delegation_wait_s`, it
fails saying so. Each mission's goal, status and plan go out through a
latest publisher, so a client (or a delegation service) that subscribes
later still gets the latest at once. `missions/<mid>/abort` marks a mission
aborted.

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
import time
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.agent_state import STATES, AgentState
from services.bus.codec import JSON_ENCODING, MAX_CONTROL_BYTES, Encoded, Messages, PayloadError, encode_message
from services.bus.keys import AgentKey, KeyNameError, Keys, MissionKey
from services.bus.session import Bus, asked_key
from services.delegation_host import MAX_DELEGATION_BYTES
from services.store import MissionState, MissionStore, StoreError
from tst.model import Node
from tst.serialization import to_data
from tst.validate import TSTValidationError, parse_tst

log = logging.getLogger(__name__)

S = MissionState
# A goal as JSON data: a submit holds up to 1 MiB of it, and its data with every default filled in is bigger.
MAX_GOAL_BYTES = 4 * MAX_CONTROL_BYTES
_TICK = ""  # the worker's job when none came: check the waits
_CHECK_S = 0.5  # how often a delegating mission's wait is checked, and the liveliness query's bound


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


class GoalMessage(BaseModel):
    """A mission's goal TST, as JSON data, for the delegation service: published on `missions/<mid>/goal`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["goal"] = "goal"
    version: int = 1
    mission: str
    tst: dict[str, Any]


class PlanFailure(BaseModel):
    """The delegation service's word that a mission's goal cannot be planned, and why: on `missions/<mid>/plan`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["plan-failed"] = "plan-failed"
    version: int = 1
    mission: str
    reason: str = Field(max_length=4000)


SUBMITS = Messages(Submit)
SUBMITTED = Messages(Submitted)
ABORTS = Messages(Abort)
STATUSES = Messages(Status)
# What comes on the plan key: a plan (it carries every leaf's path), or the delegation service's failure.
PLAN_OUTCOMES = Messages(PlanMessage, PlanFailure, max_bytes=MAX_DELEGATION_BYTES)


def plans_only(payload, encoding=None) -> PlanMessage | None:
    """The decoder for readers of a plan's tree (agents, maps, submit): a plan, or None for a delegation failure,
    which is not theirs to act on (the operator turns it into the mission's status) and not a bad payload."""
    outcome = PLAN_OUTCOMES.decode(payload, encoding)
    return outcome if isinstance(outcome, PlanMessage) else None


GOALS = Messages(GoalMessage, max_bytes=MAX_GOAL_BYTES)


class OperatorConfig(BaseModel):
    """How long a mission waits for a delegation service when none is on the bus."""

    model_config = ConfigDict(extra="forbid")
    delegation_wait_s: float = Field(
        10.0, gt=0, description="a delegating mission fails once no delegation service was on the bus this long"
    )


@dataclass
class _Flight:
    """A planned or flying mission the operator follows: its leaf agents, and what those that are done flew."""

    agents: tuple[str, ...]
    state: MissionState = MissionState.PLANNED
    done: dict[str, tuple[int, int]] = field(default_factory=dict)  # agent → (chunks, points)


def leaf_agents(plan: Node) -> tuple[str, ...]:
    """The agents a plan gives a scan-map-single leaf, sorted."""
    return tuple(sorted({n.agent for _, n in plan.walk() if n.kind == "scan-map-single" and n.agent}))


def undeclare_all(declared: list[Any]) -> None:
    """Undeclare a service's subscribers, queryables and token, newest first, before its session closes."""
    for entity in reversed(declared):
        try:
            entity.undeclare()
        except Exception as exc:  # gone with its session already
            log.debug("undeclaring %r: %s", entity, exc)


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
        self._publishing = threading.Lock()  # the worker and the callbacks all publish
        self._jobs: queue.Queue[str | PlanMessage | PlanFailure | None] = queue.Queue()
        self._worker: threading.Thread | None = None
        self._stopping = threading.Event()  # the missions still queued stay submitted, for the next run to take
        self._waiting: dict[str, float] = {}  # delegating missions (worker only) → when they began to wait, monotonic
        self._delegation_seen = 0.0  # when a delegation service was last on the bus, monotonic (worker only)
        self._flights: dict[str, _Flight] = {}  # the missions followed, planned or flying
        self._following = threading.Lock()  # the state and token callbacks, and the worker, update them

    def start(self) -> OperatorService:
        """Start the worker, answer submits and aborts, take delegation's outcomes, then show the service alive."""
        if self._worker is not None:
            raise RuntimeError("the operator is already started")
        self._worker = threading.Thread(target=self._work, name="operator-missions", daemon=True)
        self._worker.start()
        self._resume()
        declare = self._declared.append
        declare(self.bus.answer(self.keys.submit(), SUBMITS.decode, self._submit))
        declare(self.bus.answer(self.keys.every_mission("abort"), ABORTS.decode, self._abort))
        declare(self.bus.subscribe_latest(self.keys.every_mission("plan"), PLAN_OUTCOMES.decode, self._on_outcome))
        declare(self.bus.subscribe(self.keys.every_agent("state"), STATES.decode, self._on_agent_state))
        declare(self.bus.watch_alive(self.keys.every_agent("alive"), self._on_alive))
        declare(self.bus.token(self.keys.service_alive("operator")))
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop answering, then let the worker finish its current step and stop."""
        declared, self._declared = self._declared, []
        undeclare_all(declared)
        if self._worker is not None:
            self._stopping.set()
            self._jobs.put(None)
            self._worker.join(timeout_s)  # a daemon: a step blocked on the bus cannot hold the exit
            self._worker = None

    def __enter__(self) -> OperatorService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _resume(self) -> None:
        """Missions an earlier run left behind: a submitted one goes to delegation now; a delegating one is offered
        again (the delegation service runs on, maybe elsewhere: its outcome, or its redone delegation, comes back)."""
        for state in (S.DELEGATING, S.SUBMITTED):
            for mission in self.store.missions(state):
                log.info("mission %s was %s before the operator restarted; offering it to delegation", mission.id,
                         state.value)  # fmt: skip
                self._jobs.put(mission.id)
        for state in (S.PLANNED, S.FLYING):  # their agents' states say how the flight goes on
            for mission in self.store.missions(state):
                plan = self.store.plan(mission.id)
                if plan is not None:
                    self._follow(mission.id, leaf_agents(plan.tst), state)
                    # On the bus again from this run's publishers: an agent or a client that joins now needs them.
                    self._publish_plan(mission.id, plan.version, plan.tst)
                    self._publish_status(Status(mission=mission.id, state=state, message=mission.reason))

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
        parsed = asked_key(self.keys, key, MissionKey, "a mission's abort")
        try:
            mission = self.store.advance(parsed.mission, S.ABORTED, abort.reason)
        except StoreError as exc:
            raise PayloadError(str(exc)) from None
        self._publish_status(Status(mission=mission.id, state=mission.state, message=mission.reason))
        return encode_message(Status(mission=mission.id, state=mission.state, message=mission.reason))

    def _on_outcome(self, key: str, outcome: PlanMessage | PlanFailure) -> None:
        """The delegation service's plan or failure (or this operator's own plan, back): the worker takes it."""
        try:
            parsed = self.keys.parse(key)
        except KeyNameError as exc:
            log.warning("dropped an outcome: %s", exc)
            return
        if not isinstance(parsed, MissionKey) or parsed.mission != outcome.mission:
            log.warning("dropped an outcome on %s for mission %r", key, outcome.mission)
            return
        self._jobs.put(outcome)

    # the worker: goals out, outcomes in, and the wait for a delegation service, one step at a time

    def _work(self) -> None:
        while not self._stopping.is_set():
            try:
                job = self._jobs.get(timeout=_CHECK_S)
            except queue.Empty:
                job = _TICK
            if job is None or self._stopping.is_set():
                break
            mission_id = job if isinstance(job, str) else job.mission
            try:
                if isinstance(job, (PlanMessage, PlanFailure)):
                    self._take(job)
                elif job is not _TICK:
                    self._offer(job)
                self._check_waiting()
            except Exception:  # one mission's failure must not stop the next
                if self._stopping.is_set():
                    break  # the bus or the store closed under it: the next run offers it again
                log.exception("mission %s: the operator failed", mission_id or "?")
                if mission_id:
                    self._waiting.pop(mission_id, None)
                    self._end(mission_id, S.FAILED, "the operator failed while delegating (see its log)")

    def _offer(self, mission_id: str) -> None:
        """Publish the mission's goal for the delegation service, the mission delegating; then wait for its outcome."""
        mission = self.store.mission(mission_id)
        try:
            goal = encode_message(GoalMessage(mission=mission_id, tst=to_data(mission.goal)), MAX_GOAL_BYTES)
        except PayloadError as exc:
            self._end(mission_id, S.FAILED, f"the goal cannot go to delegation: {exc}")
            return
        if mission.state == S.SUBMITTED:
            if not self._move(mission_id, S.DELEGATING, "delegating"):
                return
        elif mission.state == S.DELEGATING:  # since an earlier run: this run's publisher says so again
            self._publish_status(Status(mission=mission_id, state=S.DELEGATING, message=mission.reason))
        else:
            return  # aborted while queued
        self._waiting[mission_id] = time.monotonic()
        self._put(self.keys.goal(mission_id), goal)

    def _take(self, outcome: PlanMessage | PlanFailure) -> None:
        """Store the plan and publish it and the status (planned), or fail the mission with the reason."""
        mission_id = outcome.mission
        self._waiting.pop(mission_id, None)
        try:
            state = self.store.mission(mission_id).state
        except StoreError:
            log.info("dropped an outcome for mission %s, which this operator does not know", mission_id)
            return
        if state != S.DELEGATING:  # planned already (this is its plan, back), or aborted meanwhile
            log.debug("mission %s is %s; its outcome is not wanted", mission_id, state.value)
            return
        if isinstance(outcome, PlanFailure):
            self._end(mission_id, S.FAILED, outcome.reason)
            return
        try:
            plan = parse_tst(outcome.tst)
        except TSTValidationError as exc:
            self._end(mission_id, S.FAILED, f"the delegation service sent an invalid plan: {exc}")
            return
        try:
            with self.store.transaction():
                if self.store.mission(mission_id).state != S.DELEGATING:
                    return  # aborted meanwhile: the plan is not wanted any more
                stored = self.store.add_plan(mission_id, plan)
                agents = leaf_agents(plan)
                message = f"planned over {', '.join(agents) or 'no agent'}"
                self.store.advance(mission_id, S.PLANNED, message)
        except StoreError as exc:
            log.error("cannot store the plan of mission %s: %s", mission_id, exc)
            self._end(mission_id, S.FAILED, f"cannot store the plan: {exc}")
            return
        self._follow(mission_id, agents, S.PLANNED)  # before the status goes out: the first states may come at once
        self._publish_plan(mission_id, stored.version, plan)  # from here too: it stays when delegation restarts
        self._publish_status(Status(mission=mission_id, state=S.PLANNED, message=message))

    def _check_waiting(self) -> None:
        """Fail the missions that waited `delegation_wait_s` with no delegation service on the bus."""
        if not self._waiting:
            return
        now = time.monotonic()
        if self._delegation_alive():
            self._delegation_seen = now
            return
        wait = self.config.delegation_wait_s
        for mission_id, since in list(self._waiting.items()):
            if now - max(since, self._delegation_seen) >= wait:
                del self._waiting[mission_id]
                self._end(
                    mission_id,
                    S.FAILED,
                    f"no delegation service on the bus for {wait:g} s ({self.keys.service_alive('delegation')}); "
                    "start one: skyfuse serve delegation",
                )

    def _delegation_alive(self) -> bool:
        """Whether a delegation service's token is up: a liveliness query, right at once (two services, one key)."""
        key = self.keys.service_alive("delegation")
        return any(reply.ok is not None for reply in self.bus.session.liveliness().get(key, timeout=_CHECK_S))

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

    def _publish_plan(self, mission_id: str, version: int, plan: Node) -> None:
        message = PlanMessage(mission=mission_id, plan_version=version, tst=to_data(plan))
        self._put(self.keys.plan(mission_id), encode_message(message, MAX_DELEGATION_BYTES))

    def _publish_status(self, status: Status) -> None:
        self._put(self.keys.status(status.mission), encode_message(status))

    def _put(self, key: str, encoded: Encoded) -> None:
        """Put `encoded` through the key's latest publisher, declared at its first use."""
        with self._publishing:
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self._publishers[key] = self.bus.latest_publisher(key, JSON_ENCODING)
            publisher.put(encoded.payload, encoding=encoded.encoding)
