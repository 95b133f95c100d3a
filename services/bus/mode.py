"""A Zenoh session's mode, apart from the session code so the CLI's flags load without zenoh, numpy or pyproj."""

from __future__ import annotations

import enum


class Mode(str, enum.Enum):
    """A session's role in the Zenoh network."""

    peer = "peer"
    client = "client"
    router = "router"
