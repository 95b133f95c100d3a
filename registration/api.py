"""One entry point for every registration method: `register(source, target, method, config, init)`.

World coordinates are large (UTM eastings ~1e5–1e6 m, northings ~1e6–1e7 m)
and may be in feet. The methods work in a local metric frame instead: offsets
from the target's centroid, in float64, scaled to metres, so the paper's
parameters (d_c = 10 m, Δr = 1 m, r_kd = 5 m) mean what they say whatever
the CRS. The transform comes back as world-from-world:

    T_world = S·K⁻¹·T_local·K·S⁻¹,   S = translate(origin),  K = scale(metres per unit)

so R is unchanged and t_world = t_local / k + (I − R)·origin; forming
(I − R)·origin, rather than origin − R·origin, keeps the UTM magnitudes from
cancelling.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from pydantic import BaseModel, ValidationError

from mapping.cloud import PointCloud
from mapping.frame import MetricFrame
from registration.metrics import check_transform
from registration.result import IterationRecord, RegistrationResult
from services.common import describe

METHODS = ("icp", "icp-plane", "gicp", "ndt", "ipda")


class RegistrationError(ValueError):
    """Input a registration cannot use: an empty cloud, NaNs, mismatched CRSs, a bad init or config."""


def config_model(method: str) -> type[BaseModel]:
    """The pydantic config model of `method` (its fields are the method's parameters)."""
    _check_method(method)
    if method == "ipda":
        from registration.ipda import IPDAConfig

        return IPDAConfig
    from registration import open3d_methods as o3m

    return {"icp": o3m.ICPConfig, "icp-plane": o3m.PlaneICPConfig, "gicp": o3m.GICPConfig, "ndt": o3m.NDTConfig}[method]


def register(
    source: PointCloud,
    target: PointCloud,
    method: str,
    config: BaseModel | dict | None = None,
    init: np.ndarray | None = None,
) -> RegistrationResult:
    """The target-from-source transform in world coordinates that aligns `source` onto `target`.

    `config` is the method's config model, a dict of its fields, or None for
    its defaults; distances in it are metres. `init` is an initial world
    transform (the GNSS georeference's residual guess), identity if None. The
    result's transformation and every history entry are world transforms.

    Raises ValueError for an unknown method, and RegistrationError for input
    it cannot use: an empty cloud, NaN or infinite coordinates, CRSs that
    differ (or only one cloud with a CRS), an init that is not a rigid 4×4, a
    config that does not validate, or a method that fails on the data.
    """
    started = time.perf_counter()
    _check_method(method)
    method_config = _method_config(method, config)
    _check_cloud(source, "source")
    _check_cloud(target, "target")
    _check_same_crs(source, target)
    try:
        start = np.eye(4) if init is None else check_transform(init, "init")
    except ValueError as exc:
        raise RegistrationError(str(exc)) from None

    frame = _registration_frame(target)
    align = _aligner(method)
    try:
        local = align(
            frame.to_metric(source.world_xyz),
            frame.to_metric(target.world_xyz),
            method_config,
            local_from_world(start, frame.origin, frame.units.horizontal_m),
        )
    except ValueError as exc:
        raise RegistrationError(f"{method}: {exc}") from exc

    def world(matrix: np.ndarray) -> np.ndarray:
        return world_from_local(matrix, frame.origin, frame.units.horizontal_m)

    return dataclasses.replace(
        local,
        method=method,
        transformation=world(local.transformation),
        history=[IterationRecord(world(r.transformation), r.cost) for r in local.history],
        seconds=time.perf_counter() - started,
    )


def transform_cloud(cloud: PointCloud, transformation: np.ndarray) -> PointCloud:
    """`cloud` moved by a 4×4 world transform, in float64 world coordinates, attributes kept."""
    try:
        matrix = check_transform(transformation, "transformation")
    except ValueError as exc:
        raise RegistrationError(str(exc)) from None
    world = cloud.world_xyz
    if len(world) == 0:
        return cloud.with_xyz(world)
    # Rotate offsets from the cloud's own centre: R·p + t = R·(p − c) + (R·c + t), with R·c + t = c + (t − (I − R)·c).
    centre = world.mean(axis=0)
    rotation = matrix[:3, :3]
    moved_centre = centre + (matrix[:3, 3] - (np.eye(3) - rotation) @ centre)
    return cloud.with_xyz((world - centre) @ rotation.T + moved_centre)


def world_from_local(transformation: np.ndarray, origin: np.ndarray, metres_per_unit: float = 1.0) -> np.ndarray:
    """A transform between local-metre frames as one between world frames: S·K⁻¹·T·K·S⁻¹."""
    rotation = transformation[:3, :3]
    world = np.eye(4)
    world[:3, :3] = rotation
    world[:3, 3] = transformation[:3, 3] / metres_per_unit + (np.eye(3) - rotation) @ np.asarray(origin, np.float64)
    return world


def local_from_world(transformation: np.ndarray, origin: np.ndarray, metres_per_unit: float = 1.0) -> np.ndarray:
    """The inverse of `world_from_local`: K·S⁻¹·T·S·K⁻¹."""
    rotation = transformation[:3, :3]
    local = np.eye(4)
    local[:3, :3] = rotation
    local[:3, 3] = (transformation[:3, 3] - (np.eye(3) - rotation) @ np.asarray(origin, np.float64)) * metres_per_unit
    return local


# --------------------------------------------------------------------------- checks


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown registration method {method!r}; the methods are {', '.join(METHODS)}")


def _method_config(method: str, config: BaseModel | dict | None) -> BaseModel:
    model = config_model(method)
    if config is None:
        return model()
    if isinstance(config, dict):
        try:
            return model.model_validate(config)
        except ValidationError as exc:
            raise RegistrationError(f"{method} config: {describe(exc)}") from None
    if type(config) is not model:
        raise RegistrationError(
            f"{method} takes a {model.__name__} or a dict of its fields, got a {type(config).__name__}"
        )
    return config


def _check_cloud(cloud: PointCloud, role: str) -> None:
    if not isinstance(cloud, PointCloud):
        raise RegistrationError(f"{role} must be a PointCloud, got {type(cloud).__name__}")
    if len(cloud) == 0:
        raise RegistrationError(f"{role} cloud is empty")
    finite = np.isfinite(cloud.xyz).all(axis=1)
    if cloud.origin is not None:
        finite &= bool(np.isfinite(cloud.origin).all())
    if not finite.all():
        raise RegistrationError(
            f"{role} cloud has {int((~finite).sum())} of {len(cloud)} points with NaN or infinite coordinates; "
            "drop them first"
        )


def _check_same_crs(source: PointCloud, target: PointCloud) -> None:
    if source.crs is None and target.crs is None:
        return
    if source.crs is None or target.crs is None:
        missing, present = ("source", target) if source.crs is None else ("target", source)
        other = "target" if missing == "source" else "source"
        raise RegistrationError(
            f"{missing} cloud has no CRS but the {other} is in {_crs_name(present)}; give both the same CRS"
        )
    if not source.crs.equals(target.crs):
        raise RegistrationError(
            f"source CRS {_crs_name(source)} differs from target CRS {_crs_name(target)}; reproject one first"
        )


def _crs_name(cloud: PointCloud) -> str:
    authority = cloud.crs.to_authority()
    return ":".join(authority) if authority else repr(cloud.crs.name)


def _registration_frame(target: PointCloud) -> MetricFrame:
    """Local metres about the target's centroid; a rigid transform needs one unit on all three axes."""
    frame = MetricFrame.for_cloud(target, target.world_xyz.mean(axis=0))
    if not np.isclose(frame.units.horizontal_m, frame.units.vertical_m, rtol=1e-12):
        raise RegistrationError(
            f"the CRS measures horizontal and vertical axes in different units ({frame.units.horizontal_m:g} m "
            f"and {frame.units.vertical_m:g} m); a rigid transform needs one unit, so reproject the heights first"
        )
    return frame


def _aligner(method: str):
    """The method's (source_local, target_local, config, init) -> RegistrationResult function."""
    if method == "ipda":
        from registration.ipda import align_ipda

        return align_ipda
    from registration import open3d_methods as o3m

    return {"icp": o3m.align_icp, "icp-plane": o3m.align_icp_plane, "gicp": o3m.align_gicp, "ndt": o3m.align_ndt}[
        method
    ]
