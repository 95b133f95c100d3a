"""The delegation Broker over Zenoh: auctions as one query on every agent's bid queryable (issue 12, delegation).

`delegation.Delegator` talks through a `delegation.broker.Broker`; this is
the one for agents in other processes, on other machines. It holds no
algorithm: it encodes the Delegator's messages, asks, and decodes.

- `agent_ids` are the agents whose liveliness token `agents/<id>/alive` is
  up now.
- `call_for_proposals` is one `get` on `agents/*/delegation/bid` that
  collects the bids within the timeout. An agent that does not answer in
  time is absent from the result, and so is a reply that is malformed, an
  error, or from an agent not invited (each logged).
- `delegate` is a query to `agents/<delegatee>/delegation/delegate`. No
  answer, or an error, is a refused DelegateReply naming the reason, as
  LocalBroker answers for an agent it does not know.

Its calls block until their timeout at most. Make them from the service's
own thread, never from a Zenoh callback, which would wait on itself.
"""

from __future__ import annotations

import logging
import time

from delegation.messages import Bid, CallForProposals, DelegateReply, DelegateRequest
from services.bus.codec import MAX_CONTROL_BYTES, Messages, encode_message
from services.bus.keys import AgentKey, KeyNameError, Keys
from services.bus.session import Answer, Bus

log = logging.getLogger(__name__)

# A delegate reply carries the planned coverage path: ~30 kB for Motala's, far more for a big region.
MAX_DELEGATION_BYTES = 16 * MAX_CONTROL_BYTES

CALLS = Messages(CallForProposals)
BIDS = Messages(Bid)
REQUESTS = Messages(DelegateRequest, max_bytes=MAX_DELEGATION_BYTES)
REPLIES = Messages(DelegateReply, max_bytes=MAX_DELEGATION_BYTES)


class ZenohBroker:
    """delegation.broker.Broker over the bus: `timeout_s` bounds a call for proposals and the liveliness query,
    `delegate_timeout_s` (default: the same) an award, where the agent plans its path for real."""

    def __init__(
        self, bus: Bus, keys: Keys | None = None, timeout_s: float = 5.0, delegate_timeout_s: float | None = None
    ) -> None:
        if timeout_s <= 0 or (delegate_timeout_s is not None and delegate_timeout_s <= 0):
            raise ValueError(f"timeouts must be positive, got {timeout_s} and {delegate_timeout_s}")
        self.bus = bus
        self.keys = keys or bus.keys
        self.timeout_s = timeout_s
        self.delegate_timeout_s = delegate_timeout_s or timeout_s

    def agent_ids(self) -> list[str]:
        """Every agent whose liveliness token is up, sorted: a query, so it is right at once, with no warm-up."""
        replies = self.bus.session.liveliness().get(self.keys.every_agent("alive"), timeout=self.timeout_s)
        agents = set()
        for reply in replies:
            if reply.ok is None:
                continue
            agent = self._agent_of(str(reply.ok.key_expr))
            if agent is not None:
                agents.add(agent)
        return sorted(agents)

    def call_for_proposals(self, cfp: CallForProposals) -> list[Bid]:
        """One bid from each invited agent that answers in time: in invitation order, else by agent id."""
        started = time.monotonic()
        answers = self.bus.ask(
            self.keys.every_agent("delegation/bid"), encode_message(cfp), BIDS.decode, self.timeout_s
        )
        elapsed = time.monotonic() - started
        bids: dict[str, Bid] = {}
        for answer in answers:
            if _timed_out(answer, elapsed, self.timeout_s):
                log.info(
                    "auction %s closed at its %g s timeout; the silent agents are left out",
                    cfp.auction_id,
                    self.timeout_s,
                )
                continue
            bid = self._bid_of(answer, cfp)
            if bid is None:
                continue
            if bid.agent in bids:
                log.warning("dropped a second bid from %s in auction %s", bid.agent, cfp.auction_id)
                continue
            bids[bid.agent] = bid
        order = sorted(bids) if cfp.invited is None else [a for a in dict.fromkeys(cfp.invited) if a in bids]
        return [bids[a] for a in order]

    def delegate(self, request: DelegateRequest) -> DelegateReply:
        """The delegatee's acceptance or refusal; a refusal naming the reason when it cannot be asked or is silent."""
        agent = request.delegatee
        try:
            key = self.keys.delegate(agent)
        except KeyNameError as exc:
            return _refused(agent, f"no agent {agent!r} can be asked: {exc}")
        encoded = encode_message(request, MAX_DELEGATION_BYTES)
        started = time.monotonic()
        answers = self.bus.ask(key, encoded, REPLIES.decode, self.delegate_timeout_s)
        elapsed = time.monotonic() - started
        if any(_timed_out(answer, elapsed, self.delegate_timeout_s) for answer in answers):
            return _refused(agent, f"agent {agent!r} did not answer within {self.delegate_timeout_s:g} s")
        if not answers:  # the router answers at once when no queryable matches the key
            return _refused(agent, f"no agent {agent!r} is reachable")
        if len(answers) > 1:
            log.warning("%d answers to one delegation on %s; taking the first that holds", len(answers), key)
        problems = []
        for answer in answers:
            reply = answer.value
            if reply is None:
                problems.append(answer.error or "an empty answer")
            elif reply.agent != agent:
                problems.append(f"the reply names agent {reply.agent!r}")
            else:
                return reply
        log.warning("delegation to %s failed: %s", agent, "; ".join(problems))
        return _refused(agent, f"agent {agent!r} could not be delegated to: {'; '.join(problems)}")

    def _bid_of(self, answer: Answer[Bid], cfp: CallForProposals) -> Bid | None:
        """The bid in `answer` if it is one for this auction from the agent whose key it came on; else None, logged."""
        if answer.value is None:
            if answer.key is None:  # an error reply carries no key: the agent refused the call
                log.warning("an agent refused the call for proposals of auction %s: %s", cfp.auction_id, answer.error)
            # else a reply that did not decode, which Bus.ask has logged with its key
            return None
        bid = answer.value
        agent = self._agent_of(answer.key or "")
        if agent is None or bid.agent != agent:
            log.warning("dropped a bid on %s naming agent %r", answer.key, bid.agent)
        elif bid.auction_id != cfp.auction_id:
            log.warning("dropped a bid from %s for auction %s, not %s", agent, bid.auction_id, cfp.auction_id)
        elif cfp.invited is not None and agent not in cfp.invited:
            log.info("dropped a bid from %s, who was not invited", agent)
        else:
            return bid
        return None

    def _agent_of(self, key: str) -> str | None:
        try:
            parsed = self.keys.parse(key)
        except KeyNameError as exc:
            log.warning("ignored a key outside the agents' space: %s", exc)
            return None
        return parsed.agent if isinstance(parsed, AgentKey) else None


def _timed_out(answer: Answer, elapsed_s: float, timeout_s: float) -> bool:
    """Whether `answer` is Zenoh's own word that the query's time ran out (an error reply, with no key)."""
    return answer.key is None and elapsed_s >= timeout_s and (answer.error or "").startswith("Timeout")


def _refused(agent: str, reason: str) -> DelegateReply:
    return DelegateReply(agent=agent, accepted=False, failed_check="capability", reasons=[reason])
