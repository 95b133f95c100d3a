"""The simulated MAVLink vehicle (SITL): platform kinematics, navigation errors and the MAVLink autopilot side.

`SimulatedVehicle(SitlConfig(...))` runs one vehicle in a thread or in the
caller; `skyfuse sitl` runs it as a process. `vehicle` is the loop over the
parts: `autopilot` (the pure step), `mission_server`, `commands`,
`parameters`, `streams`, `truth` and `home_frame`; `config` holds `SitlConfig`.
`errors` owns the error model (truth vs estimate) that the estimation and the
agent consume. Mode numbers and names come from the bridge's one table,
`agents.mavlink.modes`; mission items are the bridge's `MissionItem`.
"""

from agents.sitl.autopilot import Mode
from agents.sitl.config import SitlConfig, SitlError
from agents.sitl.errors import (
    ErrorModel,
    ErrorState,
    estimated_pose,
    gnss_measurements,
    imu_measurements,
    sample_truth_ned,
)
from agents.sitl.vehicle import SimulatedVehicle

__all__ = [
    "ErrorModel", "ErrorState", "Mode", "SimulatedVehicle", "SitlConfig", "SitlError",
    "estimated_pose", "gnss_measurements", "imu_measurements", "sample_truth_ned",
]  # fmt: skip
