"""The small interface delegation talks through, and its in-process implementation.

Delegation holds no transport (DESIGN.md): it sends calls for proposals and
delegate requests through a `Broker`. `LocalBroker` hands them to delegation
modules in this process; issue 7's Zenoh broker does the same over the bus
(`agents/*/delegation/bid` and `.../delegate` queryables).
"""

from __future__ import annotations

from typing import Protocol

from delegation.messages import Bid, CallForProposals, DelegateReply, DelegateRequest
from delegation.module import DelegationModule


class Broker(Protocol):
    def agent_ids(self) -> list[str]:
        """Every agent currently reachable."""

    def call_for_proposals(self, cfp: CallForProposals) -> list[Bid]:
        """Collect one bid from every invited agent that answers."""

    def delegate(self, request: DelegateRequest) -> DelegateReply:
        """Ask request.delegatee to take on request.node."""


class LocalBroker:
    """In-process broker over a set of delegation modules, one per agent."""

    def __init__(self, modules: list[DelegationModule]):
        self._modules = {m.id: m for m in modules}

    def agent_ids(self) -> list[str]:
        return sorted(self._modules)

    def call_for_proposals(self, cfp: CallForProposals) -> list[Bid]:
        invited = self.agent_ids() if cfp.invited is None else [a for a in cfp.invited if a in self._modules]
        return [self._modules[a].bid(cfp) for a in invited]

    def delegate(self, request: DelegateRequest) -> DelegateReply:
        module = self._modules.get(request.delegatee)
        if module is None:
            return DelegateReply(
                agent=request.delegatee,
                accepted=False,
                failed_check="capability",
                reasons=[f"no agent {request.delegatee!r} is reachable"],
            )
        return module.accept(request)
