"""One agent on the bus: its liveliness token, its profile, and its delegation module's queryables (issue 12).

The agent's `DelegationModule` bids and accepts; this host only decodes
what comes in on `agents/<id>/...`, calls it, and encodes the answer:

- `agents/<id>/alive`: the liveliness token, declared after the queryables,
  so whoever sees the agent alive can already ask it;
- `agents/<id>/profile`: the AgentProfile, in a `profile` message;
- `agents/<id>/delegation/bid`: a CallForProposals in, `module.bid(cfp)`
  out; an agent the call does not invite stays silent;
- `agents/<id>/delegation/delegate`: a DelegateRequest in,
  `module.accept(request)` out.

A payload that does not decode gets an error reply (`Bus.answer`), and the
host keeps answering. Flying the leaf through the MAVLink bridge is a later
part of `skyfuse agent`.
"""

from __future__ import annotations

from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict

from delegation.messages import CallForProposals, DelegateRequest
from delegation.module import DelegationModule
from delegation.profiles import AgentProfile
from services.bus.codec import Encoded, PayloadError, encode_message, no_payload
from services.bus.keys import Keys
from services.bus.session import Bus
from services.delegation_host import CALLS, MAX_DELEGATION_BYTES, REQUESTS


class ProfileMessage(BaseModel):
    """What `agents/<id>/profile` answers: the agent's profile, with the wire's kind and version around it."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["profile"] = "profile"
    version: int = 1
    profile: AgentProfile


class AgentHost:
    """The bus side of one agent, as a context manager: `start` declares it, `close` takes it off the bus.

    `keys` None: the bus's; `profile` None: the module's (given, it must be the same agent's).
    """

    def __init__(
        self, bus: Bus, keys: Keys | None, module: DelegationModule, profile: AgentProfile | None = None
    ) -> None:
        profile = profile or module.profile
        if profile.id != module.id:
            raise ValueError(f"the profile is agent {profile.id!r}'s, the delegation module agent {module.id!r}'s")
        self.bus = bus
        self.keys = keys or bus.keys
        self.module = module
        self.profile = profile
        self._declared: list[Any] = []

    @property
    def id(self) -> str:
        return self.profile.id

    def start(self) -> AgentHost:
        """Answer the agent's queries, then show it alive."""
        if self._declared:
            raise RuntimeError(f"agent {self.id} is already started")
        profile = encode_message(ProfileMessage(profile=self.profile))
        declare = self._declared.append  # one at a time, so a close after a failed start releases what was made
        declare(self.bus.answer(self.keys.profile(self.id), no_payload, lambda key, _: profile))
        declare(self.bus.answer(self.keys.bid(self.id), CALLS.decode, self._bid))
        declare(self.bus.answer(self.keys.delegate(self.id), REQUESTS.decode, self._accept))
        declare(self.bus.token(self.keys.alive(self.id)))
        return self

    def close(self) -> None:
        """Withdraw the token first, so no one asks in vain, then the queryables; again, nothing happens."""
        declared, self._declared = self._declared, []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except zenoh.ZError:  # gone with its session already: nothing left to release
                pass

    def __enter__(self) -> AgentHost:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _bid(self, key: str, cfp: CallForProposals) -> Encoded | None:
        if cfp.invited is not None and self.id not in cfp.invited:
            return None  # not asked: the auctioneer would drop the bid anyway, so spend nothing on it
        return encode_message(self.module.bid(cfp))

    def _accept(self, key: str, request: DelegateRequest) -> Encoded:
        if request.delegatee != self.id:
            raise PayloadError(f"the request is for agent {request.delegatee!r}; this is {self.id!r}")
        return encode_message(self.module.accept(request), MAX_DELEGATION_BYTES)
