"""One mission's map built so far, and each agent registered to it on their overlap as its chunks arrive (issue 12).

The map holds a GNSS-free truth only where an absolute anchor put it: an
operator's reference cloud, the chunks of agents with RTK-grade positioning
(corrected by the identity), or, with neither, the first agent heard. Every
other agent's chunks are held until enough of its cloud so far lies over the
map (the overlap band the plan leaves between neighbouring parts,
`delegation.partition`); then that part of its cloud is registered to the map
nearby (`registration.api.register`, issue 4's methods), the correction is
checked against acceptance thresholds, and the held and later chunks go in
corrected. The correction is refined each time the agent's overlap has grown
by a factor, since a longer band constrains it better.

Overlap is found on an XY grid of `cell_m` cells in a local metric frame
(`mapping.frame.MetricFrame`: offsets from the mission's first cloud, float64),
so UTM magnitudes never reach the cell arithmetic: the source is the agent's
points in cells the map occupies with all their neighbours within
`search_margin_m` (the largest position error expected), the target the map's
points in those cells grown by that margin, so the counterpart of every source
point is in the target whatever the bias.

Each agent's points are counted per cell as its chunks come, and each
contributor's cells kept, so a chunk costs a look at a few thousand cells, not
at every point so far: the points themselves are gathered only when the
counts say a registration is due. A registration (the constraint check, then
GICP: seconds) is a `Registration` that reads nothing of the registrar, so a
caller may `solve` it outside its lock while chunks keep going in (`defer`,
then `take_due` and `conclude`); without `defer`, `add` solves it in place.

Bus-free and single-threaded: `services.registration_service` decodes chunks,
calls `add` and `conclude` under its lock, solves on a thread of its own, and
publishes what comes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mapping.cloud import PointCloud
from mapping.frame import MetricFrame
from registration.api import METHODS, RegistrationError, config_model, local_from_world, register, transform_cloud
from services.common import describe

AgentState = Literal["anchor", "pending", "registered", "unregistered"]

# GICP with a 5 m pairing distance on random subsets of the overlap (README, registration on the bus): it recovered
# a 2.2 m GNSS bias of a camera cloud against a LiDAR anchor to within 0.05 m; IPDA and ICP were further off or
# slower there, and a voxel grid (leaf_size) pulls the estimate towards whole voxels (0.1–0.3 m off at 1 m).
DEFAULT_METHOD_CONFIG: dict[str, Any] = {"max_correspondence_distance": 5.0, "max_iterations": 100, "history": False}

CONSTRAINT_VOXEL_M = 1.0
_RECHECK = 1.1  # the constraint is checked again once the overlap has grown by a tenth since it fell short
_ROW = np.int64(1) << 32  # a cell key is row·2³² + (column + 2³¹): one int64 per XY cell
_COLUMN_OFFSET = np.int64(1) << 31


class IncrementalConfig(BaseModel):
    """How agents are registered to the map so far, and when a registration is trusted."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Literal[METHODS] = Field("gicp", description="issue 4's registration method (registration.api)")
    method_config: dict[str, Any] = Field(
        default_factory=lambda: dict(DEFAULT_METHOD_CONFIG),
        description="the method's config fields (registration.api.config_model); distances in metres",
    )
    model: Literal["translation", "rigid"] = Field(
        "translation",
        description="translation: the registration's shift at the overlap's centre (a GNSS bias is a shift, and a "
        "thin band constrains roll poorly); rigid: its whole transform",
    )
    cell_m: float = Field(2.0, gt=0, description="edge of the XY cells overlap is measured on, m")
    search_margin_m: float = Field(
        5.0,
        ge=0,
        description="the target band reaches this far past the overlap: the largest position error expected, m",
    )
    max_source_points: int = Field(30_000, ge=100, description="a random subset of the agent's overlap, at most")
    max_target_points: int = Field(100_000, ge=100, description="a random subset of the map's band, at most")
    min_overlap_points: int = Field(5_000, ge=1, description="agent points over the map needed before registering")
    min_constraint: float = Field(
        120.0,
        ge=0,
        description="surface, in 1 m² facets, facing the overlap's least constrained direction, in the agent's "
        "points and the map's alike, before registering: flat ground leaves a horizontal shift unconstrained",
    )
    min_fitness: float = Field(0.5, ge=0, le=1, description="a registration with a lower fitness is rejected")
    max_inlier_rmse_m: float = Field(1.0, gt=0, description="a registration with a larger inlier RMSE is rejected, m")
    release_unregistered: bool = Field(
        True, description="an agent that sent all its chunks without registering has them go out uncorrected"
    )
    refine_factor: float = Field(
        1.5, gt=1, description="register again once the agent's overlap has grown by this factor since the last try"
    )

    @model_validator(mode="after")
    def _method_config_fits(self) -> IncrementalConfig:
        try:
            config_model(self.method).model_validate(self.method_config)
        except ValidationError as exc:
            raise ValueError(f"method_config for {self.method}: {describe(exc)}") from None
        return self


@dataclass
class AgentCorrection:
    """Where an agent stands: its state, the correction applied to its chunks, and how good the registration was."""

    state: AgentState
    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))  # world-from-agent, in the map's CRS
    translation_m: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the shift at the overlap's centre, m
    rotation_deg: float = 0.0
    fitness: float | None = None
    inlier_rmse_m: float | None = None
    points: int = 0  # the agent's points so far
    overlap_points: int = 0  # of them, over the map at the last look
    reason: str = ""


@dataclass(frozen=True)
class Placed:
    """A chunk that went into the map: its agent, seq, the corrected cloud, and the caller's tag (its header)."""

    agent: str
    seq: int
    cloud: PointCloud
    tag: Any = None


@dataclass(frozen=True)
class Solution:
    """What a registration found: the overlap's constraint, then (if it sufficed) the method's result or error."""

    constraint: float
    result: Any = None  # registration.api's RegistrationResult
    error: str = ""
    centre: np.ndarray | None = None  # the source subset's centre, metric
    shift: np.ndarray | None = None  # where the registration moves that centre, m
    used: int = 0  # source points the method saw


@dataclass(frozen=True)
class Registration:
    """One attempt to register an agent: its points over the map and the map's band around them, metric.

    `solve` reads nothing else, so it may run outside the registrar's lock,
    on another thread, while chunks keep going in.
    """

    agent: str
    source: np.ndarray
    target: np.ndarray
    overlap_points: int
    config: IncrementalConfig
    frame: MetricFrame
    refinement: bool = False  # of an agent registered already: no chunk waits for it, so it may wait for others

    def solve(self) -> Solution:
        """Check the overlap constrains a shift in every direction, then register it with the method."""
        cfg, frame = self.config, self.frame
        constraint = min(weakest_constraint(self.source), weakest_constraint(self.target))
        if constraint < cfg.min_constraint:
            return Solution(constraint)
        # Random subsets rather than a voxel grid: the same grid over both clouds would pull them into step with it.
        rng = np.random.default_rng(0)
        source = _subset(self.source, cfg.max_source_points, rng)
        target = _subset(self.target, cfg.max_target_points, rng)
        try:
            result = register(
                PointCloud(frame.to_world(source), frame.crs),
                PointCloud(frame.to_world(target), frame.crs),
                cfg.method,
                cfg.method_config,
            )
        except RegistrationError as exc:
            return Solution(constraint, error=f"{cfg.method} failed: {exc}")
        local = local_from_world(result.transformation, frame.origin, frame.units.horizontal_m)
        centre = source.mean(axis=0)
        shift = local[:3, :3] @ centre + local[:3, 3] - centre  # where the overlap's centre moves, m
        return Solution(constraint, result, centre=centre, shift=shift, used=len(source))


@dataclass
class _Agent:
    correction: AgentCorrection
    held: dict[int, tuple[PointCloud, Any]] = field(default_factory=dict)  # seq → raw chunk, not yet in the map
    raw: list[np.ndarray] = field(default_factory=list)  # every chunk as received, metric, for (re)registration
    keys: list[np.ndarray] = field(default_factory=list)  # the cell key of each point of `raw`, chunk by chunk
    cells: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))  # the cells it covers, sorted
    counts: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))  # its points in each of them
    seqs: set[int] = field(default_factory=set)
    tried_at: int = 0  # overlap points at the last registration attempt
    checked_at: int = 0  # overlap points when the constraint last fell short
    solving: bool = False  # a registration of it is out (deferred), so none other is started
    last_seq: int | None = None  # the seq of its last chunk, once heard
    stand_in: dict[int, tuple[PointCloud, Any]] | None = None  # an anchor by default: its chunks, to take back

    @property
    def placing(self) -> bool:
        return self.correction.state in ("anchor", "registered")


class IncrementalRegistrar:
    """One mission's map so far; `add` each chunk as it comes, in any order, and publish what it returns."""

    def __init__(
        self, config: IncrementalConfig | None = None, reference: PointCloud | None = None, defer: bool = False
    ) -> None:
        self.config = config or IncrementalConfig()
        self.defer = defer  # registrations wait in `take_due()` for the caller to solve and `conclude`
        self._due: list[Registration] = []
        self._frame: MetricFrame | None = None
        self._agents: dict[str, _Agent] = {}
        self._map: dict[str | None, list[np.ndarray]] = {}  # contributor (None: the reference) → metric points
        self._map_keys: dict[str | None, list[np.ndarray]] = {}  # the cell key of each of those points
        self._cells: dict[str | None, np.ndarray] = {}  # contributor → sorted unique cell keys
        self._version = 0  # counts contributions, so the map's interior is found again only when it grew
        self._interiors: dict[str, tuple[int, np.ndarray]] = {}  # agent → (version, the map's interior without it)
        self.notes: list[str] = []  # what a log should say: an agent taken as the anchor, a rejected registration
        if reference is not None:
            _check_cloud(reference, "the reference cloud")
            self._frame = MetricFrame.for_cloud(reference)
            self._contribute(None, self._frame.to_metric(reference.world_xyz))

    @property
    def corrections(self) -> dict[str, AgentCorrection]:
        """Every agent heard, by id."""
        return {agent: a.correction for agent, a in self._agents.items()}

    @property
    def holding(self) -> frozenset[str]:
        """The agents some of whose chunks are held here, not yet in the map (a rejected registration holds them too)."""
        return frozenset(agent for agent, a in self._agents.items() if a.held)

    def add(
        self, agent: str, seq: int, cloud: PointCloud, anchor: bool = False, tag: Any = None, last: bool = False
    ) -> list[Placed]:
        """Take one chunk of `agent`; returns the chunks that went into the map because of it, corrected.

        That is this chunk when its agent is placed already (an anchor, or
        registered), else nothing until the agent registers, then every held
        chunk at once; another agent's held chunks may come with it when this
        chunk grew the map under them. An agent that has sent all its chunks
        (0 to its `last`) without registering has them go out uncorrected
        with `release_unregistered` (state unregistered; they do not join the
        map others register to): a map with its ground beats one without. A
        chunk seen before (the same agent and seq) is ignored. With `defer`,
        held chunks go out from `conclude` instead, and an agent's chunks are
        released uncorrected only once no registration of it is out.
        RegistrationError for a cloud that cannot go in: empty, not finite,
        or in another CRS than the mission's.
        """
        _check_cloud(cloud, f"chunk {seq} of {agent}")
        if self._frame is None:
            self._frame = MetricFrame.for_cloud(cloud)
        elif not _same_crs(cloud.crs, self._frame.crs):
            raise RegistrationError(f"chunk {seq} of {agent} is not in the mission's CRS")
        state = self._agents.get(agent)
        if state is None:
            if anchor:
                self._demote_stand_ins(agent)
            state = self._agents[agent] = _Agent(AgentCorrection(self._first_state(agent, anchor)))
            if state.correction.state == "anchor" and not anchor:
                state.stand_in = {}
        if seq in state.seqs:
            return []
        state.seqs.add(seq)
        self._receive(state, self._frame.to_metric(cloud.world_xyz))
        state.correction.points += len(cloud)
        placed: list[Placed] = []
        if state.placing:
            placed.append(self._place(agent, state, seq, cloud, tag))
            if state.stand_in is not None:
                state.stand_in[seq] = (cloud, tag)
            if state.correction.state == "registered":
                self._try_register(agent, state, placed)
        else:
            state.held[seq] = (cloud, tag)
            self._try_register(agent, state, placed)
        if last:
            state.last_seq = seq
        self._release_if_done(agent, state, placed)
        if placed:
            self._retry_pending(placed)
        return placed

    def take_due(self) -> list[Registration]:
        """With `defer`: the registrations due since the last call, for the caller to `solve` (outside any lock it
        holds around this registrar: that is the long part) and hand back to `conclude`, in any order."""
        due, self._due = self._due, []
        return due

    def conclude(self, registration: Registration, solution: Solution) -> list[Placed]:
        """A deferred registration's outcome: the chunks that went into the map because of it, as `add` returns."""
        state = self._agents[registration.agent]
        placed: list[Placed] = []
        self._settle(registration, solution, placed)
        self._try_register(registration.agent, state, placed)  # on the chunks that came while it was solved
        self._release_if_done(registration.agent, state, placed)
        if placed:
            self._retry_pending(placed)
        return placed

    # --- the steps -------------------------------------------------------------------------------------------

    def _first_state(self, agent: str, anchor: bool) -> AgentState:
        if anchor:
            return "anchor"
        if not self._map and not any(a.correction.state == "anchor" for a in self._agents.values()):
            self.notes.append(f"{agent} is the map's anchor: no anchor agent and no reference cloud before it")
            return "anchor"
        return "pending"

    @staticmethod
    def _all_heard(state: _Agent) -> bool:
        return state.last_seq is not None and len(state.seqs) == state.last_seq + 1

    def _release_if_done(self, agent: str, state: _Agent, placed: list[Placed]) -> None:
        done = state.held and self._all_heard(state) and not state.solving
        if done and not state.placing and self.config.release_unregistered:
            self._release_uncorrected(agent, state, placed)

    def _release_uncorrected(self, agent: str, state: _Agent, placed: list[Placed]) -> None:
        reason = state.correction.reason
        self.notes.append(f"{agent}: all its chunks came without a registration ({reason}); they go out uncorrected")
        state.correction.state = "unregistered"
        state.correction.reason = f"{reason}; its chunks went out uncorrected after its last one"
        for seq in sorted(state.held):
            cloud, tag = state.held.pop(seq)
            placed.append(Placed(agent, seq, cloud, tag))

    def _demote_stand_ins(self, anchor: str) -> None:
        """A real anchor came: an agent that stood in for one is registered like any other, its chunks again.

        Its chunks went out uncorrected; they are held again and go out a
        second time, corrected, once it registers: a re-sent seq replaces the
        one before.
        """
        for agent, state in self._agents.items():
            if state.stand_in is None:
                continue
            self.notes.append(f"{agent} is no longer the map's anchor: {anchor} is one; it is registered instead")
            self._map.pop(agent, None)
            self._map_keys.pop(agent, None)
            self._cells.pop(agent, None)
            self._version += 1
            state.held, state.stand_in, state.tried_at, state.checked_at = state.stand_in, None, 0, 0
            state.correction.state = "pending"
            state.correction.reason = f"stood in as the anchor until {anchor} came"

    def _try_register(self, agent: str, state: _Agent, placed: list[Placed]) -> None:
        """Register `agent` to the map without it, if its overlap is enough and has grown since the last try."""
        cfg = self.config
        if state.solving:
            return  # its outcome is awaited; the overlap grown meanwhile is seen on the next chunk after it
        overlap, count = self._overlap(agent, state)
        state.correction.overlap_points = count
        if count < cfg.min_overlap_points:
            if state.correction.state == "pending":
                state.correction.reason = (
                    f"{count} of its points lie over the map so far; {cfg.min_overlap_points} are needed"
                )
            return
        if state.tried_at and count < cfg.refine_factor * state.tried_at:
            return
        if count < _RECHECK * state.checked_at:
            return  # too little new overlap since it last fell short to change the verdict; the check is costly
        # Only now the points themselves: gathering them costs what the counts above spare on every chunk.
        source = np.concatenate([raw[_within(keys, overlap)] for raw, keys in zip(state.raw, state.keys)])
        refinement = state.correction.state == "registered"
        registration = Registration(agent, source, self._target(agent, overlap), count, cfg, self._frame, refinement)
        if self.defer:
            state.solving = True
            self._due.append(registration)
        else:
            self._settle(registration, registration.solve(), placed)

    def _settle(self, registration: Registration, solution: Solution, placed: list[Placed]) -> None:
        """Take a registration's outcome: the constraint fell short, or it was rejected, or it corrects the agent
        and its held chunks go in."""
        cfg, agent = self.config, registration.agent
        state = self._agents[agent]
        state.solving = False
        count = registration.overlap_points
        if solution.constraint < cfg.min_constraint:
            state.checked_at = count
            if state.correction.state == "pending":
                state.correction.reason = (
                    f"its {count} points over the map constrain a shift by {solution.constraint:.0f} m² of surface "
                    f"in their weakest direction; {cfg.min_constraint:.0f} are needed"
                )
            return
        state.tried_at = count
        if self._accept(agent, state.correction, registration, solution) and state.held:
            for seq in sorted(state.held):
                cloud, tag = state.held.pop(seq)
                placed.append(self._place(agent, state, seq, cloud, tag))

    def _accept(self, agent: str, correction: AgentCorrection, registration: Registration, solution: Solution) -> bool:
        """The agent's correction updated from a registration that passes the thresholds; rejected otherwise."""
        cfg, frame = self.config, self._frame
        if solution.error:
            return self._reject(agent, correction, solution.error)
        result, shift, centre = solution.result, solution.shift, solution.centre
        if result.fitness < cfg.min_fitness or result.inlier_rmse > cfg.max_inlier_rmse_m:
            return self._reject(
                agent,
                correction,
                f"{cfg.method} gave fitness {result.fitness:.3f} (at least {cfg.min_fitness} needed) and inlier "
                f"RMSE {result.inlier_rmse:.3f} m (at most {cfg.max_inlier_rmse_m} m); shift "
                f"{_vector(shift)} m not applied",
            )
        if cfg.model == "translation":
            matrix = np.eye(4)
            matrix[:3, 3] = shift / frame.scale
        else:
            matrix = result.transformation
        correction.state = "registered"
        correction.matrix = matrix
        correction.translation_m = shift if cfg.model == "translation" else _shift_at(matrix, centre, frame)
        correction.rotation_deg = _rotation_deg(matrix)
        correction.fitness = float(result.fitness)
        correction.inlier_rmse_m = float(result.inlier_rmse)
        correction.reason = (
            f"registered on {registration.overlap_points} overlap points ({solution.used} used) by {cfg.method}"
        )
        return True

    def _reject(self, agent: str, correction: AgentCorrection, reason: str) -> bool:
        self.notes.append(f"{agent}: registration rejected: {reason}")
        if correction.state != "registered":  # a placed agent keeps the correction it has
            correction.state = "unregistered"
            correction.reason = reason
        return False

    def _retry_pending(self, placed: list[Placed]) -> None:
        """The map grew: held agents may now lie over it, registered ones over more of it; until nothing more goes in."""
        start = 0
        while start < len(placed):
            grown = {p.agent for p in placed[start:]}
            start = len(placed)
            for agent, state in self._agents.items():
                if state.held and not state.placing:
                    self._try_register(agent, state, placed)
                elif state.correction.state == "registered" and grown - {agent}:
                    self._try_register(agent, state, placed)  # a refinement: nothing new goes out

    def _place(self, agent: str, state: _Agent, seq: int, cloud: PointCloud, tag: Any) -> Placed:
        corrected = cloud if state.correction.state == "anchor" else transform_cloud(cloud, state.correction.matrix)
        self._contribute(agent, self._frame.to_metric(corrected.world_xyz))
        return Placed(agent, seq, corrected, tag)

    # --- the map and its cells ----------------------------------------------------------------------------

    def _receive(self, state: _Agent, metric: np.ndarray) -> None:
        """Keep an agent's chunk with its points' cells, and count them into the cells it covers.

        The counts let every later chunk find the agent's overlap with the map
        from its few thousand cells instead of its millions of points.
        """
        keys = self._cell_keys(metric)
        state.raw.append(metric)
        state.keys.append(keys)
        cells, counts = np.unique(keys, return_counts=True)
        merged, inverse = np.unique(np.concatenate([state.cells, cells]), return_inverse=True)
        state.counts = np.bincount(inverse, np.concatenate([state.counts, counts]), len(merged)).astype(np.int64)
        state.cells = merged

    def _contribute(self, contributor: str | None, metric: np.ndarray) -> None:
        self._version += 1
        keys = self._cell_keys(metric)
        self._map.setdefault(contributor, []).append(metric)
        self._map_keys.setdefault(contributor, []).append(keys)
        cells = np.unique(keys)
        known = self._cells.get(contributor)
        self._cells[contributor] = cells if known is None else np.union1d(known, cells)

    def _overlap(self, agent: str, state: _Agent) -> tuple[np.ndarray, int]:
        """The map's cells (without the agent) that the agent covers, and how many of its raw points lie in them."""
        others = [cells for who, cells in self._cells.items() if who != agent]
        if not others or not state.raw:
            return np.empty(0, np.int64), 0
        cached = self._interiors.get(agent)
        if cached is None or cached[0] != self._version:
            cached = self._interiors[agent] = (self._version, self._interior(np.unique(np.concatenate(others))))
        over = _within(state.cells, cached[1])
        return state.cells[over], int(state.counts[over].sum())

    def _interior(self, cells: np.ndarray) -> np.ndarray:
        """The cells whose whole neighbourhood within the search margin is map too (a binary erosion).

        An agent point there has its counterpart in the map whatever its bias;
        at the edge of the map's coverage so far it may have none, and would
        pair with the edge instead, pulling the estimate outwards.
        """
        from scipy.ndimage import binary_erosion

        reach = math.ceil(self.config.search_margin_m / self.config.cell_m)
        rows, columns = cells // _ROW, cells % _ROW
        r0, c0 = rows.min() - reach, columns.min() - reach
        image = np.zeros((rows.max() - r0 + reach + 1, columns.max() - c0 + reach + 1), dtype=bool)
        image[rows - r0, columns - c0] = True
        inside = binary_erosion(image, np.ones((2 * reach + 1, 2 * reach + 1), dtype=bool))
        r, c = np.nonzero(inside)
        return np.sort((r + r0) * _ROW + (c + c0))

    def _reach(self) -> np.ndarray:
        """Key offsets of the cells within the search margin of a cell (itself included)."""
        reach = math.ceil(self.config.search_margin_m / self.config.cell_m)
        steps = np.arange(-reach, reach + 1, dtype=np.int64)
        return (steps[:, None] * _ROW + steps[None, :]).ravel()

    def _target(self, agent: str, overlap: np.ndarray) -> np.ndarray:
        """The map's points (the agent's own left out) in the overlap cells grown by the search margin."""
        band = np.unique((overlap[:, None] + self._reach()[None, :]).ravel())
        parts = [
            points[_within(keys, band)]
            for who in self._map
            if who != agent
            for points, keys in zip(self._map[who], self._map_keys[who])
        ]
        return np.concatenate(parts)

    def _cell_keys(self, metric: np.ndarray) -> np.ndarray:
        ij = np.floor(metric[:, :2] / self.config.cell_m).astype(np.int64)
        return ij[:, 0] * _ROW + (ij[:, 1] + _COLUMN_OFFSET)


def weakest_constraint(metric: np.ndarray, voxel_m: float = CONSTRAINT_VOXEL_M, neighbours: int = 12) -> float:
    """How well points pin down a shift: the smallest eigenvalue of Σ n·nᵀ over their planar 1 m facets.

    Point-to-plane alignment sees a shift t only through n·t, so Σ n·nᵀ is its
    information matrix for the translation, and a small eigenvalue a direction
    it cannot tell (Zhang, Kaess & Singh, "On degeneracy of optimization-based
    state estimation problems", ICRA 2016): flat ground constrains only the
    height, walls and roofs the rest. The points are voxel-thinned to
    `voxel_m`, so the figure is an area in m² whatever the sensor's density;
    a facet is a point whose `neighbours` are planar (the smallest covariance
    eigenvalue under a third of the middle one).
    """
    from scipy.spatial import cKDTree

    from registration.ipda import voxel_downsample

    points = voxel_downsample(np.asarray(metric, dtype=np.float64), voxel_m)
    if len(points) <= neighbours:
        return 0.0
    _, index = cKDTree(points).query(points, neighbours)
    around = points[index] - points[index].mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", around, around))
    normals = vectors[values[:, 1] > 3.0 * values[:, 0], :, 0]
    return float(np.linalg.eigvalsh(normals.T @ normals)[0])


def _within(keys: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Which `keys` are among the sorted unique `cells`: `np.isin` by binary search, without sorting `keys`."""
    if len(cells) == 0:
        return np.zeros(len(keys), dtype=bool)
    at = np.minimum(np.searchsorted(cells, keys), len(cells) - 1)
    return cells[at] == keys


def _subset(points: np.ndarray, most: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= most:
        return points
    return points[np.sort(rng.choice(len(points), most, replace=False))]


def _check_cloud(cloud: PointCloud, what: str) -> None:
    if not isinstance(cloud, PointCloud) or len(cloud) == 0:
        raise RegistrationError(f"{what} is empty")
    if cloud.crs is None:
        raise RegistrationError(f"{what} has no CRS")
    if not np.isfinite(cloud.world_xyz).all():
        raise RegistrationError(f"{what} has NaN or infinite coordinates")


def _same_crs(a, b) -> bool:
    return a is not None and b is not None and a.equals(b)


def _shift_at(matrix: np.ndarray, centre_metric: np.ndarray, frame: MetricFrame) -> np.ndarray:
    local = local_from_world(matrix, frame.origin, frame.units.horizontal_m)
    return local[:3, :3] @ centre_metric + local[:3, 3] - centre_metric


def _rotation_deg(matrix: np.ndarray) -> float:
    cosine = (np.trace(matrix[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _vector(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"
