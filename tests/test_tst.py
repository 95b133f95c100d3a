"""The TST model: files round-trip, every kind of invalid document is named by path, no traceback ever."""

from __future__ import annotations

import copy
import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tst.executor import Executor, IllegalTransition, NodeState
from tst.render import render_tree
from tst.serialization import dumps, json_schema, loads
from tst.validate import TSTValidationError, parse_tst

SQUARE = {
    "type": "Polygon",
    "coordinates": [[[15.0, 58.53], [15.01, 58.53], [15.01, 58.54], [15.0, 58.54], [15.0, 58.53]]],
}


def mission() -> dict:
    """A small tree using every node kind."""
    wp = {"lon": 15.005, "lat": 58.535, "alt": 50}
    return {
        "kind": "seq",
        "name": "mission",
        "constraints": [
            {"type": "altitude", "min_m": 20, "max_m": 120},
            {
                "type": "time-window",
                "not_before": "2026-06-12T13:00:00+02:00",
                "not_after": "2026-06-12T14:00:00+02:00",
            },
        ],
        "children": [
            {"kind": "take-off", "name": "up", "params": {"altitude_m": 50}},
            {
                "kind": "conc",
                "children": [
                    {"kind": "scan-map", "name": "scan", "params": {"region": copy.deepcopy(SQUARE)}},
                    {"kind": "goal", "params": {"goal": "map-region", "region": copy.deepcopy(SQUARE)}},
                ],
            },
            {
                "kind": "test",
                "params": {"condition": {"variable": "battery_fraction", "op": ">", "value": 0.3}},
                "children": [
                    {"kind": "hover", "params": {"duration_s": 30}},
                    {"kind": "fly-to", "params": {"position": wp}},
                ],
            },
            {
                "kind": "loop",
                "params": {"mode": "repeat", "count": 2},
                "children": [{"kind": "fly-waypoints", "params": {"waypoints": [wp, wp]}}],
            },
            {"kind": "scan-map-single", "params": {"region": copy.deepcopy(SQUARE)}, "agent": "rmax0"},
            {
                "kind": "land",
                "name": "down",
                "constraints": [
                    {
                        "type": "temporal",
                        "from": {"node": "up", "point": "end"},
                        "to": {"node": "down", "point": "start"},
                        "min_s": 60,
                    }
                ],
            },
        ],
    }


def errors_of(doc) -> list[str]:
    with pytest.raises(TSTValidationError) as info:
        parse_tst(doc)
    return [str(e) for e in info.value.errors]


def test_round_trips_through_json_and_yaml():
    tree = parse_tst(mission())
    assert loads(dumps(tree, "json"), "json") == tree
    assert loads(dumps(tree, "yaml"), "yaml") == tree
    kinds = {node.kind for _, node in tree.walk()}
    assert kinds == {
        "seq",
        "conc",
        "goal",
        "test",
        "loop",
        "take-off",
        "land",
        "fly-to",
        "fly-waypoints",
        "hover",
        "scan-map",
        "scan-map-single",
    }


def test_every_node_gets_its_own_uuid():
    tree = parse_tst(mission())
    ids = [node.id for _, node in tree.walk()]
    assert len(set(ids)) == len(ids)


@pytest.mark.parametrize(
    "mutate, expected",
    [
        (lambda d: d["children"][0]["params"].update(altitude_m=-5), "/children/0 (take-off): params.altitude_m"),
        (lambda d: d["children"][0].update(kind="teleport"), "/children/0: unknown kind 'teleport'"),
        (lambda d: d["children"][0].pop("kind"), "/children/0: missing 'kind'"),
        (lambda d: d["children"][0].update(colour="red"), "/children/0 (take-off): colour: unknown field"),
        (
            lambda d: d["children"][1]["children"][0]["params"]["region"]["coordinates"][0].pop(),
            "/children/1/children/0 (scan-map): params.region.coordinates: exterior ring is not closed",
        ),
        (
            lambda d: d["children"][1]["children"][0]["params"]["region"]["coordinates"][0].__setitem__(
                slice(1, 4), []
            ),
            "/children/1/children/0 (scan-map): params.region.coordinates.0: List should have at least 4 items",
        ),
        (
            lambda d: d["children"][1]["children"][0]["params"]["region"]["coordinates"][0][1].__setitem__(1, 95),
            "latitude 95",
        ),
        (
            lambda d: d["children"][1]["children"][0]["params"]["region"]["coordinates"][0].__setitem__(
                slice(0, 5), [[15, 58.53], [15.01, 58.54], [15.01, 58.53], [15, 58.54], [15, 58.53]]
            ),
            "Self-intersection",
        ),
        (lambda d: d["children"][2]["params"]["condition"].update(op="~"), "/children/2 (test): params.condition.op"),
        (lambda d: d["children"][3]["params"].pop("count"), "/children/3 (loop): params: a repeat loop needs count"),
        (
            lambda d: d["children"][3]["children"].append(d["children"][0]),
            "/children/3 (loop): children: a loop node takes exactly 1 child, found 2",
        ),
        (
            lambda d: d["children"][0].update(children=[{"kind": "land"}]),
            "/children/0 (take-off): children: a take-off node takes no children",
        ),
        (
            lambda d: d["children"][1].update(children=[]),
            "/children/1 (conc): children: a conc node needs at least one child",
        ),
        (lambda d: d["constraints"][0].update(min_m=200), "/ (seq): constraints.0: min_m 200.0 is above max_m 120.0"),
        (
            lambda d: d["constraints"][1].update(not_after="2026-06-12T12:00:00+02:00"),
            "/ (seq): constraints.1: not_before",
        ),
        (lambda d: d["constraints"][1].update(not_after="2026-06-12T14:00:00"), "time must include a timezone"),
        (
            lambda d: d["children"][5]["constraints"][0]["to"].update(node="nowhere"),
            "/children/5 (land): constraints.0.to.node: no node has id or name 'nowhere'",
        ),
        (lambda d: d["children"][4]["params"].update(sensor="sonar"), "/children/4 (scan-map-single): params.sensor"),
        (
            lambda d: d["children"][0].update(constraints=[{"type": "altitude", "min_m": 60}]),
            "/children/0 (take-off): params.altitude_m: 50 m breaks constraints.0",
        ),
    ],
)
def test_each_kind_of_invalid_tst_is_rejected_with_its_path(mutate, expected):
    doc = mission()
    mutate(doc)
    errors = errors_of(doc)
    assert any(expected in e for e in errors), errors


def test_duplicate_ids_are_rejected():
    doc = mission()
    doc["children"][0]["id"] = doc["children"][5]["id"] = "2c4f9a3e-0000-4000-8000-000000000001"
    assert any("already used" in e for e in errors_of(doc))


def test_non_object_and_broken_text_are_clear_errors():
    assert "is an object with a 'kind' field" in errors_of([1, 2])[0]
    with pytest.raises(TSTValidationError, match="not valid JSON"):
        loads("{", "json")
    with pytest.raises(TSTValidationError, match="not valid YAML"):
        loads("kind: [seq", "yaml")


def test_schema_describes_every_kind():
    schema = json.dumps(json_schema())
    for kind in (
        "seq",
        "conc",
        "goal",
        "test",
        "loop",
        "take-off",
        "land",
        "fly-to",
        "fly-waypoints",
        "hover",
        "scan-map",
        "scan-map-single",
    ):
        assert f'"{kind}"' in schema


def test_show_marks_sequence_and_concurrency():
    text = render_tree(parse_tst(mission()))
    lines = text.splitlines()
    assert lines[0].startswith("(S) seq 'mission'")
    assert any("(C) conc" in line for line in lines)
    assert any("└── land 'down'" in line for line in lines)
    assert "/rmax0" in text


# --- fuzzing: malformed documents give TSTValidationError, never anything else ---

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)
field_names = st.sampled_from(
    [
        "kind",
        "params",
        "children",
        "constraints",
        "id",
        "agent",
        "name",
        "region",
        "type",
        "coordinates",
        "altitude_m",
        "min_m",
    ]
)


@st.composite
def mutated_missions(draw):
    doc = mission()
    for _ in range(draw(st.integers(1, 4))):
        # walk to a random dict inside the document and replace, drop or add a field
        target = doc
        for _ in range(draw(st.integers(0, 6))):
            inner = [
                v
                for v in (target.values() if isinstance(target, dict) else target)
                if isinstance(v, (dict, list)) and v
            ]
            if not inner:
                break
            target = draw(st.sampled_from(inner))
        if isinstance(target, dict):
            key = draw(field_names | st.sampled_from(sorted(target) or ["kind"]))
            if draw(st.booleans()):
                target[key] = draw(json_values)
            else:
                target.pop(key, None)
        elif isinstance(target, list):
            target[draw(st.integers(0, len(target) - 1))] = draw(json_values)
    return doc


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_missions())
def test_fuzzed_documents_never_raise_anything_but_validation_errors(doc):
    try:
        parse_tst(doc)
    except TSTValidationError as exc:
        assert exc.errors and all(e.path.startswith("/") for e in exc.errors)


@settings(max_examples=200, deadline=None)
@given(json_values)
def test_arbitrary_json_is_rejected_cleanly(value):
    with pytest.raises(TSTValidationError):
        parse_tst(value if not isinstance(value, dict) else {**value, "kind": 7})


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_arbitrary_text_is_rejected_cleanly(text):
    for fmt in ("json", "yaml"):
        try:
            loads(text, fmt)
        except TSTValidationError:
            pass


# --- the executor state machine ---


def executor_for_scan():
    tree = parse_tst(
        {
            "kind": "conc",
            "children": [
                {"kind": "scan-map-single", "params": {"region": SQUARE}},
                {"kind": "land"},
            ],
        }
    )
    return tree, Executor(tree)


def test_executor_runs_pending_to_succeeded_and_rolls_up():
    tree, ex = executor_for_scan()
    scan, land = tree.children
    ex.apply(tree.id, "delegate")
    assert ex.state(scan.id) is NodeState.DELEGATED
    ex.apply(scan.id, "start")
    assert ex.state(tree.id) is NodeState.RUNNING
    ex.apply(scan.id, "pause")
    assert ex.state(scan.id) is NodeState.PAUSED
    ex.apply(scan.id, "continue")
    ex.apply(scan.id, "succeed")
    ex.apply(land.id, "start")
    changes = ex.apply(land.id, "succeed")
    assert ex.state(tree.id) is NodeState.SUCCEEDED
    assert changes[-1].node == tree.id


def test_enough_ends_running_work_as_success_and_drops_unstarted_work():
    tree, ex = executor_for_scan()
    scan, land = tree.children
    ex.apply(tree.id, "delegate")
    ex.apply(scan.id, "start")
    ex.apply(tree.id, "enough")
    assert ex.state(scan.id) is NodeState.SUCCEEDED
    assert ex.state(land.id) is NodeState.ABORTED
    assert ex.state(tree.id) is NodeState.SUCCEEDED


@pytest.mark.parametrize(
    "events, bad, message",
    [
        ([], ("scan", "start"), "cannot start scan-map-single:.*: it is pending"),
        ([("tree", "delegate"), ("land", "start")], ("land", "pause"), "can_be_paused is false for a land node"),
        ([("tree", "delegate"), ("land", "start")], ("land", "abort"), "can_be_aborted is false"),
        ([("tree", "delegate"), ("land", "start")], ("tree", "abort"), "cannot abort land"),
        ([("tree", "delegate"), ("scan", "start"), ("scan", "succeed")], ("scan", "continue"), "it is succeeded"),
        ([("tree", "delegate")], ("scan", "teleport"), "unknown event"),
    ],
)
def test_illegal_transitions_raise_clear_errors_and_change_nothing(events, bad, message):
    tree, ex = executor_for_scan()
    names = {"tree": tree.id, "scan": tree.children[0].id, "land": tree.children[1].id}
    for who, event in events:
        ex.apply(names[who], event)
    before = {k: ex.state(v) for k, v in names.items()}
    with pytest.raises(IllegalTransition, match=message):
        ex.apply(names[bad[0]], bad[1])
    assert {k: ex.state(v) for k, v in names.items()} == before
