"""Simple Temporal Network: the temporal constraints of a Task Specification Tree plan.

The STP of Dechter, Meiri & Pearl, "Temporal constraint networks", Artificial
Intelligence 49 (1991), Section 3. Each constraint ``lo <= t_b - t_a <= hi``
becomes two edges of the distance graph, ``a -> b`` weighted ``hi`` and
``b -> a`` weighted ``-lo``. Then:

- the network is consistent iff the distance graph has no negative cycle
  (Theorem 3.1);
- with ``d`` the shortest-path distance and ``X0`` the origin, point ``p`` can
  happen anywhere in ``[-d(p -> X0), d(X0 -> p)]`` (Corollary 3.2);
- the all-pairs distances are the minimal network: ``t_j - t_i <= d(i -> j)``.

`SimpleTemporalNetwork.check` runs Bellman–Ford, and when it finds a negative
cycle it returns the constraints on it as a `Conflict`, so that delegation can
say *which* durations, orderings and deadlines cannot all hold.
`SimpleTemporalNetwork.minimal_network` runs Floyd–Warshall for callers that
want every pairwise window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

inf = math.inf

Bound = Literal["lower", "upper"]


@dataclass(frozen=True)
class TemporalConstraint:
    """``lo <= t_b - t_a <= hi`` in seconds, with the reason it exists."""

    a: str
    b: str
    lo: float
    hi: float
    reason: str

    def __post_init__(self) -> None:
        for side, value in (("lo", self.lo), ("hi", self.hi)):
            if math.isnan(value):
                raise ValueError(f"{self._describe()}: {side} is NaN")
        if self.lo > self.hi:
            raise ValueError(f"{self._describe()}: lo > hi, so no time satisfies it")
        # lo = +inf or hi = -inf is no window at all, not a loose one.
        if self.lo == inf or self.hi == -inf:
            raise ValueError(f"{self._describe()}: an infinite bound on the wrong side is unsatisfiable")

    def bound_text(self, bound: Bound | None = None) -> str:
        """One side of the constraint in words, e.g. ``TE[x] - TS[x] at least 1834 s``; both sides if None."""
        if bound == "lower":
            return f"{self.b} - {self.a} at least {_seconds(self.lo)} s"
        if bound == "upper":
            return f"{self.b} - {self.a} at most {_seconds(self.hi)} s"
        return f"{self.b} - {self.a} between {_seconds(self.lo)} and {_seconds(self.hi)} s"

    def _describe(self) -> str:
        why = f" ({self.reason!r})" if self.reason else ""
        return f"constraint {self.lo} <= {self.b} - {self.a} <= {self.hi}{why}"


@dataclass(frozen=True)
class Conflict:
    """A negative cycle of the distance graph, told as the constraints that make it.

    ``constraints[i]`` contributes its ``bounds[i]`` side ("lower": at least,
    "upper": at most); following them in order returns to the starting point
    (the origin first, when it is on the cycle). ``slack`` is the cycle's total
    weight: negative, and ``-slack`` is how many seconds the plan is short.
    """

    constraints: list[TemporalConstraint]
    slack: float
    bounds: list[Bound] = field(default_factory=list)

    def explain(self) -> str:
        """The conflict in words, one clause per constraint on the cycle."""
        clauses = []
        bounds = self.bounds or [None] * len(self.constraints)
        for constraint, bound in zip(self.constraints, bounds, strict=True):
            side = constraint.bound_text(bound)
            clauses.append(f"{constraint.reason} ({side})" if constraint.reason else side)
        return (
            "these constraints cannot all hold: "
            + "; ".join(clauses)
            + f"; together they are short by {_seconds(-self.slack)} s"
        )


@dataclass(frozen=True)
class STNResult:
    """The answer of `SimpleTemporalNetwork.check`.

    When consistent, every point may happen anywhere in
    ``[earliest[p], latest[p]]`` seconds after the origin (``-inf``/``inf``
    where nothing bounds it). When not, both maps are empty and ``conflict``
    says why.
    """

    consistent: bool
    earliest: dict[str, float]
    latest: dict[str, float]
    conflict: Conflict | None


class SimpleTemporalNetwork:
    """Time points, binary difference constraints between them, and an origin ``X0``."""

    ORIGIN = "X0"

    def __init__(self) -> None:
        self._points: list[str] = []
        self._index: dict[str, int] = {}
        self._constraints: list[TemporalConstraint] = []
        self.add_point(self.ORIGIN)

    @property
    def points(self) -> tuple[str, ...]:
        """Point names in the order they were added, the origin first; rows of `minimal_network`."""
        return tuple(self._points)

    @property
    def constraints(self) -> tuple[TemporalConstraint, ...]:
        return tuple(self._constraints)

    def add_point(self, name: str) -> None:
        """Add a time point; adding it again does nothing."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a time point needs a non-empty name, got {name!r}")
        if name not in self._index:
            self._index[name] = len(self._points)
            self._points.append(name)

    def add(self, a: str, b: str, lo: float = -inf, hi: float = inf, reason: str = "") -> None:
        """Require ``lo <= t_b - t_a <= hi`` (seconds), adding the points if new."""
        constraint = TemporalConstraint(a, b, float(lo), float(hi), reason)
        self.add_point(a)
        self.add_point(b)
        self._constraints.append(constraint)

    def before(self, a: str, b: str, reason: str, gap: float = 0.0) -> None:
        """Require ``b`` to happen at least ``gap`` seconds after ``a``."""
        self.add(a, b, lo=gap, reason=reason)

    def check(self) -> STNResult:
        """Consistency and time windows by Bellman–Ford (Theorem 3.1, Corollary 3.2)."""
        n = len(self._points)
        graph = _DistanceGraph.of(self._constraints, self._index)

        # All-zero start acts as a virtual source joined to every point, so a
        # negative cycle is found even where it does not touch the origin.
        _, pred, unsettled = _bellman_ford(graph, np.zeros(n))
        if unsettled is not None:
            return STNResult(False, {}, {}, self._conflict(graph, pred, unsettled))

        from_origin = np.full(n, inf)
        from_origin[0] = 0.0
        latest, _, _ = _bellman_ford(graph, from_origin)  # d(X0 -> p)
        to_origin, _, _ = _bellman_ford(graph.reversed(), from_origin)  # d(p -> X0)
        return STNResult(
            consistent=True,
            earliest={p: float(-to_origin[i]) for i, p in enumerate(self._points)},
            latest={p: float(latest[i]) for i, p in enumerate(self._points)},
            conflict=None,
        )

    def minimal_network(self) -> np.ndarray:
        """All-pairs distances by Floyd–Warshall: ``t_j - t_i <= D[i, j]``, rows and columns in `points` order.

        Together ``-D[j, i] <= t_j - t_i <= D[i, j]`` is the tightest window of
        every pair (the minimal network, Section 3). A negative diagonal entry
        means the network is inconsistent; the pass stops at the first one,
        since further sweeps around a negative cycle only drive entries down
        without meaning.
        """
        n = len(self._points)
        graph = _DistanceGraph.of(self._constraints, self._index)
        dist = np.full((n, n), inf)
        np.fill_diagonal(dist, 0.0)
        np.minimum.at(dist, (graph.src, graph.dst), graph.weight)  # parallel edges: the tightest wins
        if np.any(np.diagonal(dist) < 0):
            return dist
        for k in range(n):
            via_k = dist[:, k].copy()[:, None] + dist[k, :].copy()[None, :]
            np.minimum(dist, via_k, out=dist)
            if np.any(np.diagonal(dist) < 0):
                break
        return dist

    def _conflict(self, graph: _DistanceGraph, pred: np.ndarray, unsettled: np.ndarray) -> Conflict:
        """Trace a negative cycle through the predecessor edges and name its constraints."""
        edges = _negative_cycle(graph, pred, unsettled)
        if 0 in graph.src[edges]:
            # Start where the origin is left, so the story begins at mission start.
            start = int(np.flatnonzero(graph.src[edges] == 0)[0])
            edges = np.roll(edges, -start)
        return Conflict(
            constraints=[self._constraints[int(graph.constraint[e])] for e in edges],
            slack=float(graph.weight[edges].sum()),
            bounds=["lower" if graph.is_lower[e] else "upper" for e in edges],
        )


@dataclass(frozen=True)
class _DistanceGraph:
    """Edges of the distance graph, sorted by target so one pass is a segmented minimum.

    Each edge remembers the constraint and the side of it that produced it.
    """

    n: int
    src: np.ndarray
    dst: np.ndarray
    weight: np.ndarray
    constraint: np.ndarray
    is_lower: np.ndarray

    @classmethod
    def of(cls, constraints: list[TemporalConstraint], index: dict[str, int]) -> _DistanceGraph:
        src, dst, weight, which, is_lower = [], [], [], [], []
        for k, c in enumerate(constraints):
            if c.hi < inf:  # t_b - t_a <= hi
                src.append(index[c.a])
                dst.append(index[c.b])
                weight.append(c.hi)
                which.append(k)
                is_lower.append(False)
            if c.lo > -inf:  # t_a - t_b <= -lo
                src.append(index[c.b])
                dst.append(index[c.a])
                weight.append(-c.lo)
                which.append(k)
                is_lower.append(True)
        return cls._sorted(
            len(index),
            np.array(src, dtype=np.intp),
            np.array(dst, dtype=np.intp),
            np.array(weight, dtype=float),
            np.array(which, dtype=np.intp),
            np.array(is_lower, dtype=bool),
        )

    @classmethod
    def _sorted(cls, n, src, dst, weight, constraint, is_lower) -> _DistanceGraph:
        order = np.argsort(dst, kind="stable")
        return cls(n, src[order], dst[order], weight[order], constraint[order], is_lower[order])

    def reversed(self) -> _DistanceGraph:
        """The same edges pointing the other way: distances *to* a point become distances *from* it."""
        return _DistanceGraph._sorted(self.n, self.dst, self.src, self.weight, self.constraint, self.is_lower)

    @property
    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start of each run of equal targets, the target of each run, and each run's length."""
        if len(self.dst) == 0:
            empty = np.zeros(0, dtype=np.intp)
            return empty, empty, empty
        starts = np.flatnonzero(np.r_[True, self.dst[1:] != self.dst[:-1]])
        counts = np.diff(np.r_[starts, len(self.dst)])
        return starts, self.dst[starts], counts


def _bellman_ford(graph: _DistanceGraph, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Synchronous Bellman–Ford from the start distances ``dist``.

    Returns the distances, the predecessor edge of each point (-1 if never
    improved), and the points still improving in pass ``n`` (None if the
    passes settled, i.e. no negative cycle is reachable). Every pass relaxes
    all edges at once from the previous pass's distances, so after pass ``k``
    each distance is the shortest walk of at most ``k`` edges; one still
    improving at pass ``n`` uses a walk with a repeated point, and its
    predecessor chain then closes a cycle (see `_negative_cycle`).
    """
    n = graph.n
    dist = np.array(dist, dtype=float)  # the caller's start stays untouched
    pred = np.full(n, -1, dtype=np.intp)
    starts, targets, counts = graph.segments
    if len(starts) == 0:
        return dist, pred, None
    edge_ids = np.arange(len(graph.src))
    for _ in range(n):
        candidate = dist[graph.src] + graph.weight
        best = np.minimum.reduceat(candidate, starts)
        improved = best < dist[targets]
        if not improved.any():
            return dist, pred, None
        # Any edge attaining the new minimum is a valid predecessor.
        hit = np.repeat(improved, counts) & (candidate == np.repeat(best, counts))
        pred[graph.dst[hit]] = edge_ids[hit]
        dist[targets[improved]] = best[improved]
    return dist, pred, targets[improved]


def _negative_cycle(graph: _DistanceGraph, pred: np.ndarray, unsettled: np.ndarray) -> np.ndarray:
    """Edges of a negative cycle, in the direction of travel.

    Along any predecessor edge ``u -> v``, ``d[v] >= d[u] + w``. So if the
    chain of a point ``v`` were a simple path, ``d[v]`` would be at least that
    path's weight, which pass ``n - 1`` had already reached; a point still
    improving at pass ``n`` therefore has a chain that closes a cycle, and
    ``n`` steps back along it land on that cycle. A cycle of predecessor
    edges is negative: the last edge set on it strictly improved its target.
    Tracing the cycle back round gives its edges in reverse.
    """
    point = int(unsettled[0])
    for _ in range(graph.n):
        point = int(graph.src[pred[point]])
    edges = []
    at = point
    for _ in range(graph.n):
        edges.append(int(pred[at]))
        at = int(graph.src[edges[-1]])
        if at == point:
            return np.array(edges[::-1], dtype=np.intp)
    raise AssertionError("predecessor walk did not close a cycle")


def _seconds(value: float) -> str:
    """Seconds for people: whole numbers bare, otherwise to the millisecond."""
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    text = f"{value:.3f}".rstrip("0").rstrip(".")
    return "0" if text == "-0" else text
