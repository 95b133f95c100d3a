"""Delegation messages: call for proposals, bids, delegate requests and replies.

They are the wire format between delegation modules (DESIGN.md, Wire): JSON
pydantic models, each with a `kind` and a `version`. In one process they are
passed as objects; issue 7 carries them over Zenoh queryables.
"""

from __future__ import annotations

from typing import Literal
from uuid import UUID, uuid4

from pydantic import BaseModel, ConfigDict, Field

from delegation.context import DelegationContext
from delegation.profiles import LonLat
from tst.model import Node

Check = Literal["capability", "constraints", "window", "endurance"]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    version: int = 1


class CallForProposals(_Message):
    """Asks invited agents (all when None) what it would cost them to do `node`."""

    kind: Literal["cfp"] = "cfp"
    auction_id: UUID = Field(default_factory=uuid4)
    node: Node
    context: DelegationContext
    invited: list[str] | None = None


class Bid(_Message):
    """An agent's answer: ok with a cost (its estimated completion time), or why not."""

    kind: Literal["bid"] = "bid"
    auction_id: UUID
    agent: str
    ok: bool
    cost_s: float | None = None  # estimated completion time after mission start
    duration_s: float | None = None
    failed_check: Check | None = None
    reasons: list[str] = []
    sweep_rate_m2ps: float | None = None  # for area shares; only for scan tasks
    position: LonLat | None = None  # where the agent would start from
    keep_out_m: float | None = None  # the margin from no-fly zones it would keep; only for scan tasks


class DelegateRequest(_Message):
    """Delegate(A1, A2, Task, Context): `delegator` asks `delegatee` to take on `node`."""

    kind: Literal["delegate"] = "delegate"
    delegator: str
    delegatee: str
    node: Node
    context: DelegationContext


class DelegateReply(_Message):
    """Acceptance carries the node as the delegatee will execute it (agent set, path planned)."""

    kind: Literal["delegate-reply"] = "delegate-reply"
    agent: str
    accepted: bool
    node: Node | None = None
    duration_s: float | None = None
    leaf_durations: dict[UUID, float] = {}  # each elementary node's duration, in flight order
    end_s: float | None = None
    end_position: LonLat | None = None
    airborne_s: float | None = None
    failed_check: Check | None = None
    reasons: list[str] = []
