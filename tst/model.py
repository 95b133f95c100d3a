"""Task Specification Tree nodes (the collaborative reconstruction paper, §3.1 and Fig. 4).

A TST has control nodes (sequence `seq`, concurrency `conc`, `test`, `loop`),
declarative `goal` nodes, and elementary leaves that a platform executes.
`scan-map` is elementary in the operator's vocabulary but expandable by
delegation: it becomes a `conc` over `scan-map-single` leaves, one per agent.

Each node kind is its own pydantic model, joined in the discriminated union
`Node` on the field `kind`, so its `params` are typed per kind. Every node
carries a UUID, constraints, children, the agent it is allocated to (None
until delegated), its start and end time points (TS, TE) and the flags that
say which executor commands it accepts.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any, Literal, Union
from uuid import UUID, uuid4

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, model_validator

from tst.constraints import Constraint, SensorType
from tst.geojson import Area, GeoPolygon

CONTROL_KINDS = frozenset({"seq", "conc", "test", "loop"})
ELEMENTARY_KINDS = frozenset({"take-off", "land", "fly-to", "fly-waypoints", "hover", "scan-map", "scan-map-single"})
#: Kinds that delegation expands from templates rather than hands to one agent.
EXPANDABLE_KINDS = frozenset({"goal", "scan-map"})


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Waypoint(_Params):
    """WGS84 position; alt in metres above the take-off point (MAVLink's relative frame)."""

    lon: Annotated[float, Field(ge=-180, le=180)]
    lat: Annotated[float, Field(ge=-90, le=90)]
    alt: Annotated[float, Field(ge=0)]


class Condition(_Params):
    """A comparison on a named runtime variable, e.g. battery_fraction > 0.3."""

    variable: Annotated[str, Field(min_length=1)]
    op: Literal["<", "<=", "==", "!=", ">=", ">"]
    value: float | bool | str

    def describe(self) -> str:
        return f"{self.variable} {self.op} {self.value}"


class SeqParams(_Params):
    pass


class ConcParams(_Params):
    pass


class GoalParams(_Params):
    """A declarative goal. `map-region`: build a 3D map of `region`."""

    goal: Literal["map-region"] = "map-region"
    region: GeoPolygon
    no_fly: list[Area] = []
    overlap: Annotated[float, Field(ge=0, lt=1)] = 0.2
    keep_out_m: Annotated[float, Field(ge=0)] | None = None  # margin from no-fly zones; raises each agent's own


class TestParams(_Params):
    """If `condition` holds run the first child, else the second (if any)."""

    condition: Condition


class LoopParams(_Params):
    """Repeat the child `count` times, or while `condition` holds (at most max_iterations)."""

    mode: Literal["repeat", "while"]
    count: Annotated[int, Field(ge=1)] | None = None
    condition: Condition | None = None
    max_iterations: Annotated[int, Field(ge=1)] = 1000

    @model_validator(mode="after")
    def _mode_has_its_argument(self) -> LoopParams:
        if self.mode == "repeat" and self.count is None:
            raise ValueError("a repeat loop needs count")
        if self.mode == "while" and self.condition is None:
            raise ValueError("a while loop needs condition")
        return self


class TakeOffParams(_Params):
    altitude_m: Annotated[float, Field(gt=0)]


class LandParams(_Params):
    position: Waypoint | None = None  # None: land where the agent is


class FlyToParams(_Params):
    position: Waypoint
    speed_mps: Annotated[float, Field(gt=0)] | None = None


class FlyWaypointsParams(_Params):
    waypoints: Annotated[list[Waypoint], Field(min_length=1)]
    speed_mps: Annotated[float, Field(gt=0)] | None = None


class HoverParams(_Params):
    duration_s: Annotated[float, Field(ge=0)]
    position: Waypoint | None = None


class ScanMapParams(_Params):
    """Scan `region` for a 3D map; delegation partitions it among capable agents."""

    region: GeoPolygon
    no_fly: list[Area] = []
    overlap: Annotated[float, Field(ge=0, lt=1)] = 0.2
    keep_out_m: Annotated[float, Field(ge=0)] | None = None  # margin from no-fly zones; raises each agent's own


class ScanMapSingleParams(_Params):
    """One agent's share of a scan-map; the path is the winning bidder's coverage plan."""

    region: GeoPolygon
    no_fly: list[Area] = []
    overlap: Annotated[float, Field(ge=0, lt=1)] = 0.2
    keep_out_m: Annotated[float, Field(ge=0)] | None = None  # asked for; once planned, the margin kept
    kept_out_m2: Annotated[float, Field(ge=0)] | None = None  # ground beside this part lost to the margin
    sensor: SensorType | None = None
    altitude_m: Annotated[float, Field(gt=0)] | None = None
    speed_mps: Annotated[float, Field(gt=0)] | None = None
    swath_m: Annotated[float, Field(gt=0)] | None = None
    path: list[Waypoint] = []
    path_length_m: Annotated[float, Field(ge=0)] | None = None
    duration_s: Annotated[float, Field(ge=0)] | None = None  # estimated flight time, transit included
    # The way home's bends after the path, routed round the no-fly zones and their margin; the last one sees
    # home in a straight line that keeps the margin (empty: straight home from the path's end already does).
    homing: list[Waypoint] = []


class TimePoint(BaseModel):
    """A node's start (TS) or end (TE) variable and its feasible window, once scheduled."""

    model_config = ConfigDict(extra="forbid")
    earliest: AwareDatetime | None = None
    latest: AwareDatetime | None = None


class _NodeBase(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    id: UUID = Field(default_factory=uuid4)
    name: str | None = None
    constraints: list[Constraint] = []
    children: list[Node] = []
    agent: str | None = None
    ts: TimePoint = Field(default_factory=TimePoint)
    te: TimePoint = Field(default_factory=TimePoint)
    can_be_aborted: bool = True
    can_be_paused: bool = True
    can_be_enoughed: bool = False
    expanded_from: str | None = None  # "<kind> <uuid>" of the node this one was expanded from

    @property
    def label(self) -> str:
        """A short, stable human label: name if given, else kind and the first 8 hex of the id."""
        return self.name or f"{self.kind}:{self.id.hex[:8]}"

    @property
    def is_elementary(self) -> bool:
        return self.kind in ELEMENTARY_KINDS

    @property
    def is_expandable(self) -> bool:
        return self.kind in EXPANDABLE_KINDS

    def walk(self, path: str = "") -> Iterator[tuple[str, Node]]:
        """Depth-first (path, node) pairs; a path reads like `/children/1/children/0`."""
        yield path or "/", self
        for i, child in enumerate(self.children):
            yield from child.walk(f"{path}/children/{i}")


class SeqNode(_NodeBase):
    kind: Literal["seq"] = "seq"
    params: SeqParams = SeqParams()
    can_be_enoughed: bool = True


class ConcNode(_NodeBase):
    kind: Literal["conc"] = "conc"
    params: ConcParams = ConcParams()
    can_be_enoughed: bool = True


class GoalNode(_NodeBase):
    kind: Literal["goal"] = "goal"
    params: GoalParams


class TestNode(_NodeBase):
    __test__ = False  # not a pytest class
    kind: Literal["test"] = "test"
    params: TestParams


class LoopNode(_NodeBase):
    kind: Literal["loop"] = "loop"
    params: LoopParams
    can_be_enoughed: bool = True


class TakeOffNode(_NodeBase):
    kind: Literal["take-off"] = "take-off"
    params: TakeOffParams
    can_be_paused: bool = False


class LandNode(_NodeBase):
    kind: Literal["land"] = "land"
    params: LandParams = LandParams()
    can_be_paused: bool = False
    can_be_aborted: bool = False  # a landing in progress is finished, never dropped


class FlyToNode(_NodeBase):
    kind: Literal["fly-to"] = "fly-to"
    params: FlyToParams


class FlyWaypointsNode(_NodeBase):
    kind: Literal["fly-waypoints"] = "fly-waypoints"
    params: FlyWaypointsParams
    can_be_enoughed: bool = True


class HoverNode(_NodeBase):
    kind: Literal["hover"] = "hover"
    params: HoverParams
    can_be_enoughed: bool = True


class ScanMapNode(_NodeBase):
    kind: Literal["scan-map"] = "scan-map"
    params: ScanMapParams
    can_be_enoughed: bool = True


class ScanMapSingleNode(_NodeBase):
    kind: Literal["scan-map-single"] = "scan-map-single"
    params: ScanMapSingleParams
    can_be_enoughed: bool = True


_NODE_TYPES = (
    SeqNode,
    ConcNode,
    GoalNode,
    TestNode,
    LoopNode,
    TakeOffNode,
    LandNode,
    FlyToNode,
    FlyWaypointsNode,
    HoverNode,
    ScanMapNode,
    ScanMapSingleNode,
)
Node = Annotated[Union[_NODE_TYPES], Field(discriminator="kind")]  # type: ignore[valid-type]  # noqa: UP007 (a tuple of types: no | form)

NODE_CLASSES: dict[str, type[_NodeBase]] = {cls.model_fields["kind"].default: cls for cls in _NODE_TYPES}

for _cls in NODE_CLASSES.values():
    _cls.model_rebuild()


class TSTDocument(BaseModel):
    """Wrapper used for parsing: a TST file is one root node (the JSON Schema is the node union's own)."""

    model_config = ConfigDict(extra="forbid")
    root: Node


def node_from_dict(data: Any) -> Node:
    """Parse one node (and its subtree) from plain data; raises pydantic.ValidationError."""
    return TSTDocument.model_validate({"root": data}).root


def find(root: Node, ref: str) -> Node | None:
    """The node whose id (full or first 8 hex) or name is `ref`."""
    for _, node in root.walk():
        if ref in (str(node.id), node.id.hex[:8], node.name):
            return node
    return None
