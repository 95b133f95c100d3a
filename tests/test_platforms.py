"""Platform kinematics: rotorcraft reach a point and hover; a fixed-wing keeps flying, turns no tighter than its radius,
and loiters; batteries drain with time and power, and endurance follows from them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agents.platforms import (
    GRAVITY,
    PlatformError,
    PlatformModel,
    VehicleState,
    euler_from_quat_ned,
    quat_from_euler_ned,
    step,
)

DT = 0.02


def fly(model, state, target, seconds, dt=DT):
    """Step for `seconds`; return the final state and the list of states on the way."""
    states = []
    for _ in range(round(seconds / dt)):
        state = step(model, state, target, dt)
        states.append(state)
    return state, states


def circumradius(p: np.ndarray) -> np.ndarray:
    """Radius of the circle through each three consecutive horizontal points (inf on straight stretches)."""
    a, b, c = p[:-2, :2], p[1:-1, :2], p[2:, :2]
    ab, bc, ca = np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return np.where(cross > 1e-12, ab * bc * ca / (2.0 * cross), np.inf)


@pytest.mark.parametrize("preset", ["rmax", "quad"])
def test_rotorcraft_reach_a_waypoint_and_hover_there(preset):
    model = PlatformModel.preset(preset)
    target = np.array([120.0, -60.0, -25.0])
    state, states = fly(model, VehicleState(armed=True), target, 60.0)
    speeds = np.array([np.hypot(*s.velocity_ned_mps[:2]) for s in states])
    assert speeds.max() <= model.max_speed_mps + 1e-9
    assert abs(speeds.max() - model.cruise_speed_mps) < 0.2  # it cruised
    assert np.linalg.norm(state.position_ned_m - target) < 0.1
    # hovering: it stays on the point, at rest, level, and not landed
    state, states = fly(model, state, target, 20.0)
    positions = np.array([s.position_ned_m for s in states])
    assert np.abs(positions - target).max() < 0.05
    assert np.linalg.norm(state.velocity_ned_mps) < 0.01 and not state.landed
    roll, pitch, _ = euler_from_quat_ned(state.attitude_ned_frd)
    assert abs(roll) < 1e-3 and abs(pitch) < 1e-3


def test_rotorcraft_tilt_along_their_acceleration():
    model = PlatformModel.quad()
    state = replace(VehicleState(armed=True, landed=False), position_ned_m=np.array([0.0, 0.0, -10.0]))
    state, states = fly(model, state, np.array([200.0, 0.0, -10.0]), 2.0)  # speeding up northward
    roll, pitch, yaw = euler_from_quat_ned(states[-1].attitude_ned_frd)
    accel = (states[-1].velocity_ned_mps[0] - states[-2].velocity_ned_mps[0]) / DT
    assert accel > 0.5
    assert pitch == pytest.approx(-math.atan2(accel, GRAVITY), abs=0.02)  # nose down to accelerate forward
    assert abs(roll) < 1e-6 and abs(yaw) < 1e-6


def test_fixed_wing_never_flies_below_stall_nor_turns_tighter_than_its_radius():
    model = PlatformModel.techpod()
    assert not model.can_hover
    state = VehicleState(armed=True)
    # a course with a target straight behind and one inside the turn circle: both need the tightest turn
    targets = [np.array([300.0, 0.0, -40.0]), np.array([0.0, 0.0, -40.0]), np.array([10.0, 15.0, -40.0])]
    states = []
    for target in targets:
        state, leg = fly(model, state, target, 40.0)
        states += leg
    airborne = [s for s in states if not s.landed]
    speeds = np.array([s.speed_mps for s in airborne])
    assert speeds.min() >= model.min_speed_mps - 1e-9 and speeds.max() <= model.max_speed_mps + 1e-9
    rates = np.array([abs(s.turn_rate_rad_s) for s in airborne])
    assert rates.max() > 0.9 * model.cruise_speed_mps / model.min_turn_radius_m  # it did turn hard
    assert np.all(speeds / np.maximum(rates, 1e-12) >= model.min_turn_radius_m * (1 - 1e-9))
    positions = np.array([s.position_ned_m for s in airborne])
    assert circumradius(positions).min() >= model.min_turn_radius_m * 0.99  # and so did its flown path


def test_fixed_wing_loiters_when_it_has_no_target():
    model = PlatformModel.techpod()
    state = replace(VehicleState(armed=True, landed=False, speed_mps=12.0), position_ned_m=np.array([0.0, 0.0, -50.0]))
    state, _ = fly(model, state, None, 60.0)  # settle onto the orbit
    center = state.loiter_center_ned
    state, states = fly(model, state, None, 60.0)
    positions = np.array([s.position_ned_m for s in states])
    radii = np.linalg.norm(positions[:, :2] - center[:2], axis=1)
    assert np.abs(radii - model.loiter_radius_m).max() < 0.5
    assert np.abs(positions[:, 2] + 50.0).max() < 0.5
    assert min(s.speed_mps for s in states) >= model.min_speed_mps
    headings = np.unwrap([s.heading_rad for s in states])
    assert headings[-1] - headings[0] > 2 * math.pi  # more than a full circle, clockwise (heading increasing)
    roll, _, _ = euler_from_quat_ned(state.attitude_ned_frd)
    v = state.speed_mps
    assert roll == pytest.approx(math.atan(v * v / (GRAVITY * model.loiter_radius_m)), abs=0.01)  # coordinated turn


def test_fixed_wing_cannot_be_configured_to_hover():
    with pytest.raises(ValueError, match="stall"):
        PlatformModel(name="bad", kind="fixed_wing", min_speed_mps=0.0, cruise_speed_mps=12.0, max_speed_mps=18.0,
                      min_turn_radius_m=25.0, loiter_radius_m=40.0)  # fmt: skip
    with pytest.raises(ValueError, match="loiter_radius_m"):
        PlatformModel(**{**PlatformModel.techpod().model_dump(), "loiter_radius_m": 10.0})


def test_battery_drains_with_flight_time_at_the_power_curve():
    model = PlatformModel.rmax()
    state = replace(VehicleState(armed=True, landed=False), position_ned_m=np.array([0.0, 0.0, -20.0]))
    state, states = fly(model, state, np.array([5000.0, 0.0, -20.0]), 120.0)
    fractions = np.array([s.battery_fraction for s in states])
    assert np.all(np.diff(fractions) < 0)
    cruising = states[-1]
    expected = model.power_w(cruising.speed_mps) * DT / (model.battery_wh * 3600.0)
    assert fractions[-2] - fractions[-1] == pytest.approx(expected, rel=1e-6)


def test_endurance_is_the_usable_energy_over_the_power():
    for model in (PlatformModel.rmax(), PlatformModel.techpod(), PlatformModel.quad()):
        usable_j = (1.0 - model.reserve_fraction) * model.battery_wh * 3600.0
        assert model.endurance_s() == pytest.approx(usable_j / model.power_w(model.cruise_speed_mps))
    assert 40 * 60 < PlatformModel.rmax().endurance_s() < 90 * 60
    assert PlatformModel.techpod().endurance_s() > 2 * 3600
    quad = PlatformModel.quad()
    # hover the quad for its hover endurance: the battery ends at the reserve
    state = replace(VehicleState(armed=True, landed=False), position_ned_m=np.array([0.0, 0.0, -10.0]))
    state, _ = fly(quad, state, np.array([0.0, 0.0, -10.0]), quad.endurance_s(speed_mps=0.0), dt=1.0)
    assert state.battery_fraction == pytest.approx(quad.reserve_fraction, abs=1e-3)


def test_a_disarmed_vehicle_on_the_ground_stays_put_and_keeps_its_charge():
    model = PlatformModel.quad()
    state, _ = fly(model, VehicleState(armed=False), np.array([50.0, 0.0, -10.0]), 10.0)
    assert state.landed and np.all(state.position_ned_m == 0.0) and state.battery_fraction == 1.0
    assert state.time_s == pytest.approx(10.0)


def test_rotorcraft_land_on_a_ground_target():
    model = PlatformModel.rmax()
    state = replace(VehicleState(armed=True, landed=False), position_ned_m=np.array([0.0, 0.0, -15.0]))
    state, _ = fly(model, state, np.array([0.0, 0.0, 0.0]), 20.0)
    assert state.landed and state.position_ned_m[2] == 0.0 and np.all(state.velocity_ned_mps == 0.0)


def test_bad_steps_are_refused():
    with pytest.raises(PlatformError, match="time step"):
        step(PlatformModel.rmax(), VehicleState(), None, 0.0)
    with pytest.raises(PlatformError, match="not finite"):
        step(PlatformModel.rmax(), VehicleState(armed=True), np.array([np.nan, 0.0, 0.0]), DT)
    with pytest.raises(PlatformError, match="unknown platform"):
        PlatformModel.preset("blimp")


def test_euler_and_quaternion_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    roll, pitch, yaw = 0.1, -0.2, 2.5
    q = quat_from_euler_ned(roll, pitch, yaw)
    expected = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()  # scalar-last
    assert np.allclose(q, np.roll(expected, 1)) or np.allclose(q, -np.roll(expected, 1))
    assert np.allclose(euler_from_quat_ned(q), (roll, pitch, yaw))
