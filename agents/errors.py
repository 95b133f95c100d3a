"""What an agent cannot do as asked: the errors its leaf loading, sensors and executor raise."""


class AgentError(ValueError):
    """Something the agent cannot do as asked: no world to capture in, a flight that failed, a bad sensor."""


class LeafError(AgentError):
    """A leaf the agent cannot fly: not a scan-map-single, no path, not a valid TST."""
