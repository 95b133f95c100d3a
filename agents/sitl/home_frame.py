"""The SITL's local frame: NED metres about home ↔ WGS84, lon-first and by name at both edges.

A flat world: home's altitude is AMSL and also its ellipsoidal height, and the
ground is down = 0. The conversions are `mapping.geo`'s topocentric ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.geo import LonLatAlt, enu2geodetic, geodetic2enu


@dataclass(frozen=True)
class HomeFrame:
    """Local NED (m) about `home`."""

    home: LonLatAlt

    def to_geodetic(self, ned) -> LonLatAlt:
        """NED point(s) (..., 3) as WGS84 degrees and metres AMSL (arrays for arrays)."""
        ned = np.asarray(ned, dtype=np.float64)
        lon, lat, alt = enu2geodetic(ned[..., 1], ned[..., 0], -ned[..., 2], self.home)
        return LonLatAlt(lon=lon, lat=lat, alt_m=alt)

    def to_ned(self, *, lon: float, lat: float, alt_m: float) -> np.ndarray:
        """A WGS84 position (degrees, metres AMSL) as NED metres (3,)."""
        e, n, u = geodetic2enu(lon, lat, alt_m, self.home)
        return np.array([float(n), float(e), -float(u)])
