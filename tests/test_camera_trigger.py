"""The camera's trigger holds off while the aircraft banks (CameraConfig.max_tilt_deg, as ArduPilot's CAM_MAX_ROLL)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agents.sim.camera import CameraConfig, PhotogrammetryCamera
from agents.sim.world import World
from mapping.pose import Trajectory

CONFIG = dict(image_width_px=800, image_height_px=600, focal_px=600.0, pixels_per_point=8, image_interval_s=1.0)


def _banking_flight(bank_deg: float) -> Trajectory:
    """12 m/s east at 60 m for 12 s, banked by `bank_deg` between 4 and 8 s (FLU body, ENU world)."""
    t = np.arange(0.0, 12.0 + 1e-9, 0.05)
    roll = np.where((t > 4.0) & (t < 8.0), np.radians(bank_deg), 0.0)
    q = Rotation.from_euler("x", roll[:, None]).as_quat(scalar_first=True)
    p = np.column_stack([20.0 + 12.0 * t, np.full(len(t), 80.0), np.full(len(t), 60.0)])
    return Trajectory(t, q, p)


@pytest.fixture(scope="module")
def flat():
    return World.generate(seed=3, size_m=(240.0, 160.0), hills=0, lampposts=0)


def test_banked_exposures_are_skipped_and_level_ones_kept(flat):
    flight = _banking_flight(30.0)
    level = PhotogrammetryCamera(CameraConfig(**CONFIG, max_tilt_deg=10.0)).capture(flat, flight, 0.0, 12.0, rng=1)
    every = PhotogrammetryCamera(CameraConfig(**CONFIG)).capture(flat, flight, 0.0, 12.0, rng=1)
    assert set(np.unique(every.times)) >= {5.0, 6.0, 7.0}  # without the gate the banked images are there
    assert not set(np.unique(level.times)) & {5.0, 6.0, 7.0}
    assert set(np.unique(level.times)) >= {0.0, 1.0, 2.0, 3.0, 4.0, 8.0, 9.0}
    assert len(level) > 0.5 * len(every)  # the ground of the skipped images goes to their level neighbours


def test_a_gentle_bank_under_the_limit_still_triggers(flat):
    flight = _banking_flight(5.0)
    gated = PhotogrammetryCamera(CameraConfig(**CONFIG, max_tilt_deg=10.0)).capture(flat, flight, 0.0, 12.0, rng=1)
    assert {5.0, 6.0, 7.0} <= set(np.unique(gated.times))


def test_a_capture_banked_throughout_is_empty(flat):
    flight = _banking_flight(30.0)
    returns = PhotogrammetryCamera(CameraConfig(**CONFIG, max_tilt_deg=10.0)).capture(flat, flight, 4.5, 7.5, rng=1)
    assert len(returns) == 0
