"""Specification of delegation.stn: the Simple Temporal Network of a plan."""

import math

import numpy as np
import pytest

from delegation.stn import SimpleTemporalNetwork, TemporalConstraint

X0 = SimpleTemporalNetwork.ORIGIN


def three_task_sequence() -> SimpleTemporalNetwork:
    """scan (100..150 s) -> fly (exactly 200 s) -> map (at least 50 s), done by 1000 s; a report after."""
    stn = SimpleTemporalNetwork()
    stn.before(X0, "TS[scan]", "scan starts after mission start")
    stn.add("TS[scan]", "TE[scan]", lo=100, hi=150, reason="scan takes 100-150 s")
    stn.add("TS[fly]", "TE[fly]", lo=200, hi=200, reason="fly takes 200 s")
    stn.add("TS[map]", "TE[map]", lo=50, reason="map needs at least 50 s")
    stn.before("TE[scan]", "TS[fly]", "in sequence 'S1', child 1 ends before child 2 starts")
    stn.before("TE[fly]", "TS[map]", "in sequence 'S1', child 2 ends before child 3 starts")
    stn.add(X0, "TE[map]", hi=1000, reason="goal must end by 1000 s after mission start")
    stn.before("TE[map]", "TE[report]", "report after mapping", gap=10)
    return stn


def test_sequence_with_deadline_has_the_hand_computed_windows():
    result = three_task_sequence().check()

    assert result.consistent and result.conflict is None
    # Earliest: durations pushed forward from 0; latest: pulled back from the 1000 s deadline.
    assert result.earliest == {
        X0: 0,
        "TS[scan]": 0,
        "TE[scan]": 100,
        "TS[fly]": 100,
        "TE[fly]": 300,
        "TS[map]": 300,
        "TE[map]": 350,
        "TE[report]": 360,
    }
    assert result.latest == {
        X0: 0,
        "TS[scan]": 650,
        "TE[scan]": 750,
        "TS[fly]": 750,
        "TE[fly]": 950,
        "TS[map]": 950,
        "TE[map]": 1000,
        "TE[report]": math.inf,
    }


def test_a_point_nothing_bounds_is_unbounded_both_ways():
    stn = SimpleTemporalNetwork()
    stn.add_point("TS[idle]")
    stn.add_point("TS[idle]")  # idempotent

    result = stn.check()

    assert stn.points == (X0, "TS[idle]")
    assert result.earliest["TS[idle]"] == -math.inf and result.latest["TS[idle]"] == math.inf


def durations_beyond_deadline() -> SimpleTemporalNetwork:
    """Two 1000 s tasks in sequence cannot finish by 1800 s; a parallel 10 s task is innocent."""
    stn = SimpleTemporalNetwork()
    stn.before(X0, "TS[A]", "A starts after mission start")
    stn.add("TS[A]", "TE[A]", lo=1000, reason="A for rmax0 needs at least 1000 s (estimated duration)")
    stn.before("TE[A]", "TS[B]", "in sequence 'S1', child 1 ends before child 2 starts")
    stn.add("TS[B]", "TE[B]", lo=1000, reason="B for rmax0 needs at least 1000 s (estimated duration)")
    stn.add(X0, "TE[B]", hi=1800, reason="goal 'map-region' must end by 1800 s after mission start")
    stn.before(X0, "TS[C]", "C starts after mission start")
    stn.add("TS[C]", "TE[C]", lo=10, hi=20, reason="C takes 10-20 s")
    return stn


def test_durations_beyond_a_deadline_report_exactly_the_cycle():
    stn = durations_beyond_deadline()
    by_reason = {c.reason: c for c in stn.constraints}

    result = stn.check()

    assert not result.consistent and result.earliest == {} and result.latest == {}
    conflict = result.conflict
    # The cycle leaves X0 by the deadline and walks back through B, the ordering and A.
    assert [c.reason for c in conflict.constraints] == [
        "goal 'map-region' must end by 1800 s after mission start",
        "B for rmax0 needs at least 1000 s (estimated duration)",
        "in sequence 'S1', child 1 ends before child 2 starts",
        "A for rmax0 needs at least 1000 s (estimated duration)",
        "A starts after mission start",
    ]
    assert conflict.bounds == ["upper", "lower", "lower", "lower", "lower"]
    assert conflict.slack == 1800 - 1000 - 0 - 1000 - 0 == -200
    assert by_reason["C takes 10-20 s"] not in conflict.constraints


def test_a_conflict_explains_each_reason_with_its_bound_and_the_shortfall():
    text = durations_beyond_deadline().check().conflict.explain()

    assert text.startswith("these constraints cannot all hold: ")
    assert "goal 'map-region' must end by 1800 s after mission start (TE[B] - X0 at most 1800 s)" in text
    assert "A for rmax0 needs at least 1000 s (estimated duration) (TE[A] - TS[A] at least 1000 s)" in text
    assert "B for rmax0 needs at least 1000 s (estimated duration)" in text
    assert "in sequence 'S1', child 1 ends before child 2 starts (TS[B] - TE[A] at least 0 s)" in text
    assert "A starts after mission start" in text
    assert "C takes" not in text
    assert text.endswith("together they are short by 200 s")


def test_a_cycle_away_from_the_origin_is_still_found():
    stn = SimpleTemporalNetwork()
    stn.before("TS[x]", "TE[x]", "x needs at least 10 s", gap=10)
    stn.add("TS[x]", "TE[x]", hi=5, reason="x must fit a 5 s slot")

    conflict = stn.check().conflict

    assert sorted(c.reason for c in conflict.constraints) == ["x must fit a 5 s slot", "x needs at least 10 s"]
    assert conflict.slack == -5


def random_consistent_network(rng, n=40, m=120) -> tuple[SimpleTemporalNetwork, dict[str, float]]:
    """Constraints loosened around a hidden schedule, so the schedule satisfies all of them."""
    schedule = np.r_[0.0, rng.uniform(0, 3600, n - 1)]
    names = [X0] + [f"P{i}" for i in range(1, n)]
    stn = SimpleTemporalNetwork()
    for _ in range(m):
        i, j = rng.choice(n, size=2, replace=False)
        gap = schedule[j] - schedule[i]
        lo = gap - rng.uniform(0, 300) if rng.random() < 0.8 else -math.inf
        hi = gap + rng.uniform(0, 300) if rng.random() < 0.8 else math.inf
        stn.add(names[i], names[j], lo=lo, hi=hi, reason=f"random {i}->{j}")
    return stn, dict(zip(names, schedule))


def test_floyd_warshall_windows_agree_with_bellman_ford():
    stn, schedule = random_consistent_network(np.random.default_rng(7))

    result = stn.check()
    distance = stn.minimal_network()

    assert result.consistent and np.all(np.diagonal(distance) == 0)
    points = stn.points
    np.testing.assert_allclose(distance[0, :], [result.latest[p] for p in points])
    np.testing.assert_allclose(-distance[:, 0], [result.earliest[p] for p in points])
    for p in points:  # the hidden schedule lies in every window
        assert result.earliest[p] - 1e-9 <= schedule[p] <= result.latest[p] + 1e-9


def test_a_constraint_outside_the_minimal_window_makes_both_methods_report_inconsistency():
    stn, _ = random_consistent_network(np.random.default_rng(11))
    distance = stn.minimal_network()
    bounded = np.isfinite(distance) & ~np.eye(len(distance), dtype=bool)
    i, j = np.argwhere(bounded)[len(np.argwhere(bounded)) // 2]
    a, b = stn.points[i], stn.points[j]
    # t_b - t_a <= distance[i, j] is implied; asking for 5 s more closes a cycle of weight -5.
    stn.before(a, b, "asks for 5 s more than the network allows", gap=distance[i, j] + 5)

    result = stn.check()

    assert np.any(np.diagonal(stn.minimal_network()) < 0)
    assert not result.consistent
    assert stn.constraints[-1] in result.conflict.constraints
    assert -5 - 1e-6 <= result.conflict.slack < 0


@pytest.mark.parametrize(
    ("lo", "hi", "message"),
    [
        (10, 5, "lo > hi"),
        (math.nan, 5, "lo is NaN"),
        (0, math.nan, "hi is NaN"),
        (math.inf, math.inf, "unsatisfiable"),
        (-math.inf, -math.inf, "unsatisfiable"),
    ],
)
def test_an_impossible_or_undefined_bound_is_rejected(lo, hi, message):
    stn = SimpleTemporalNetwork()

    with pytest.raises(ValueError, match=message) as error:
        stn.add("TS[x]", "TE[x]", lo=lo, hi=hi, reason="x duration")

    assert "'x duration'" in str(error.value)
    assert stn.constraints == ()


def test_a_constraint_built_directly_is_validated_too():
    with pytest.raises(ValueError, match="lo > hi"):
        TemporalConstraint("a", "b", lo=1, hi=0, reason="")


def chain(n: int, duration: float) -> SimpleTemporalNetwork:
    stn = SimpleTemporalNetwork()
    previous = X0
    for k in range(n):
        stn.before(previous, f"T{k}", f"step {k} takes {duration} s", gap=duration)
        previous = f"T{k}"
    return stn


def test_a_thousand_point_chain_settles():
    result = chain(1000, 2.5).check()

    assert result.consistent
    assert result.earliest["T999"] == pytest.approx(2500)
    assert result.latest["T999"] == math.inf


def test_a_thousand_point_chain_past_its_deadline_names_every_link():
    stn = chain(1000, 2.0)
    stn.add(X0, "T999", hi=1990, reason="deadline")

    conflict = stn.check().conflict

    assert len(conflict.constraints) == 1001
    assert conflict.constraints[0].reason == "deadline"
    assert [c.reason for c in conflict.constraints[1:]] == [f"step {k} takes 2.0 s" for k in range(999, -1, -1)]
    assert conflict.slack == pytest.approx(-10)


def test_every_reported_conflict_is_a_closed_walk_of_negative_weight():
    checked = 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 10))
        stn = SimpleTemporalNetwork()
        for k in range(int(rng.integers(1, 25))):
            i, j = rng.integers(0, n, 2)
            lo = float(rng.integers(-50, 50))
            stn.add(f"P{i}", f"P{j}", lo=lo, hi=lo + float(rng.integers(0, 60)), reason=f"c{k}")
        result = stn.check()
        assert result.consistent == (not np.any(np.diagonal(stn.minimal_network()) < 0)), seed
        if result.consistent:
            continue
        conflict = result.conflict
        # Each constraint side is one distance-graph edge: "at most" runs a -> b, "at least" b -> a.
        edges = [
            (c.a, c.b, c.hi) if bound == "upper" else (c.b, c.a, -c.lo)
            for c, bound in zip(conflict.constraints, conflict.bounds, strict=True)
        ]
        assert all(edges[k][1] == edges[(k + 1) % len(edges)][0] for k in range(len(edges))), seed
        assert conflict.slack == sum(w for _, _, w in edges) < 0, seed
        checked += 1
    assert checked > 50  # the fixture really does produce conflicts
