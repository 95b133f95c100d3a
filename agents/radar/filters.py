"""The radar terrain paper's post-filters for mapping from the air (section 3.4), as a preset over `mapping.filters`.

The paper drops, in the radar's own frame, every detection closer than
0.5 m (antenna leakage), farther than 1.5 × the altitude above ground, or
more than 25° from the principal axis (angle-of-arrival accuracy falls off
the axis), then removes "spontaneous noise" with DBSCAN. The gates are
`mapping.filters.sensor_gates` and the clustering `dbscan_noise_mask`; this
module only chooses them, in the paper's order, for `RadarDetections`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents.radar.detections import RadarDetections
from mapping.filters import DBSCANConfig, SensorGateConfig, dbscan_noise_mask, sensor_gates


class RadarPostFilterConfig(BaseModel):
    """Which of the paper's post-filters run, and their parameters (section 3.4; its values by default).

    The gates' principal axis is the boresight, +y in TI's sensor frame (x
    right, y out of the antenna face, z up): the paper's radar looks down, so
    its "axis that extends out of the radar downwards to the ground" is the
    boresight. The paper gives no DBSCAN parameters; `DBSCANConfig`'s
    defaults (scikit-learn's) apply.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    gates: SensorGateConfig = Field(
        default_factory=SensorGateConfig, description="minimum range, maximum range from the altitude, cone half-angle"
    )
    dbscan: DBSCANConfig = Field(default_factory=DBSCANConfig, description="noise removal by clustering")
    apply_gates: bool = Field(True, description="run the range and cone gates")
    apply_dbscan: bool = Field(True, description="drop the points DBSCAN leaves out of every cluster")
    dbscan_scope: Literal["all", "frame"] = Field(
        "all",
        description="cluster all the detections given together, or each radar frame on its own "
        "(sensor-frame points of different frames of a moving radar are not in one frame)",
    )


def post_filter_mask(
    detections: RadarDetections,
    altitude_agl_m: float | np.ndarray | None,
    config: RadarPostFilterConfig | None = None,
) -> np.ndarray:
    """Keep mask of the paper's post-filters (section 3.4): the sensor gates, then DBSCAN on the survivors.

    `altitude_agl_m` is the radar's height above ground: a scalar, one value
    per detection, or None when unknown (the maximum-range gate is then
    skipped, as in `sensor_gates`). DBSCAN sees only the points the gates
    kept, so gated-out clutter cannot hold a noise point inside a cluster.
    """
    config = config or RadarPostFilterConfig()
    keep = np.ones(len(detections), dtype=bool)
    if config.apply_gates:
        keep &= sensor_gates(detections.xyz, altitude_agl_m, config.gates)
    if config.apply_dbscan and keep.any():
        survivors = np.flatnonzero(keep)
        keep[survivors] = _dbscan_keep(detections.xyz[survivors], detections.frame[survivors], config)
    return keep


def post_filter(
    detections: RadarDetections,
    altitude_agl_m: float | np.ndarray | None,
    config: RadarPostFilterConfig | None = None,
) -> RadarDetections:
    """The detections that pass the paper's post-filters (section 3.4), every per-point attribute kept aligned.

    See `post_filter_mask` for the order and for `altitude_agl_m`.
    """
    return _select(detections, post_filter_mask(detections, altitude_agl_m, config))


def _dbscan_keep(xyz: np.ndarray, frame: np.ndarray, config: RadarPostFilterConfig) -> np.ndarray:
    eps, min_points = config.dbscan.eps_m, config.dbscan.min_points
    if config.dbscan_scope == "all":
        return dbscan_noise_mask(xyz, eps, min_points)
    keep = np.zeros(len(xyz), dtype=bool)
    order = np.argsort(frame, kind="stable")
    starts = np.flatnonzero(np.r_[True, frame[order][1:] != frame[order][:-1]])
    for members in np.split(order, starts[1:]):  # one DBSCAN call per frame, not per point
        keep[members] = dbscan_noise_mask(xyz[members], eps, min_points)
    return keep


def _select(detections: RadarDetections, keep: np.ndarray) -> RadarDetections:
    """The detections where `keep` is true: every per-point array field, whatever fields the type grows."""
    n = len(detections)
    chosen = {
        field.name: value[keep]
        for field in dataclasses.fields(detections)
        if isinstance(value := getattr(detections, field.name), np.ndarray) and value.shape[:1] == (n,)
    }
    return dataclasses.replace(detections, **chosen)
