"""What `skyfuse demo` flies: the goal, the fleet, and the settings folder each process reads (issue 13).

The demo is the README's hand-run deployment with one command: `skyfuse
serve all`, one `skyfuse sitl` and one `skyfuse agent --mavlink` per fleet
agent, and a robot's `skyfuse map follow`. Each process reads its own file
from `settings` (examples/motala/demo/), so the demo and a hand-run mission
fly the same numbers:

- `agent-<sensor>.yaml`: the agent's AgentConfig for its first sensor;
- `sitl-<agent>.yaml`: its vehicle's SitlConfig (the GNSS bias it flies with);
- `registration.yaml`, `maps.yaml`: the services' configs.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from services.common import ConfigError

# The fleet's platforms as `skyfuse sitl` airframes.
SITL_PLATFORMS = {"rotary-wing": "rmax", "fixed-wing": "techpod", "multicopter": "quad"}


class DemoConfig(BaseModel):
    """The demo's mission, its vehicles' pace and its limits; paths are relative to the working folder."""

    model_config = ConfigDict(extra="forbid")
    goal: Path = Field(Path("examples/motala/goal.json"), description="The goal TST the demo submits.")
    fleet: Path = Field(Path("examples/motala/fleet-radar.yaml"), description="The fleet: one vehicle per agent.")
    settings: Path = Field(
        Path("examples/motala/demo"),
        description="Folder of agent-<sensor>.yaml, sitl-<agent>.yaml, registration.yaml and maps.yaml.",
    )
    speedup: float = Field(25.0, gt=0, le=100, description="Vehicle seconds per wall second of every sitl.")
    home_alt_m: float = Field(100.0, description="One home altitude for every vehicle: the simulated ground is there.")
    start_timeout_s: float = Field(60.0, gt=0, description="Wall seconds for every process to come up.")
    mission_timeout_s: float = Field(300.0, gt=0, description="Wall seconds from submit to the final map.")
    mission_budget_s: float = Field(
        120.0, gt=0, description="The mission part's goal (start-up to final map); a check fails above it."
    )
    max_residual_m: float = Field(0.2, gt=0, description="Registration's goal: residual against the truth, m.")
    min_coverage: float = Field(
        0.99, gt=0, le=1, description="Coverage's goal: share of the free region's DEM cells holding a fused point."
    )

    def setting(self, name: str) -> Path:
        """A file of the settings folder; ConfigError naming it when it is missing."""
        path = self.settings / name
        if not path.is_file():
            raise ConfigError(f"{path}: no such settings file (the demo reads it from --config's `settings` folder)")
        return path

    def check_inputs(self) -> None:
        """ConfigError naming the first input that is missing, before any process starts."""
        for what, path in (("goal", self.goal), ("fleet", self.fleet), ("settings", self.settings)):
            if not path.exists():
                raise ConfigError(
                    f"{what} {path} does not exist: run the demo from the repository's root, or give -c FILE"
                )
