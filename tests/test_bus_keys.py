"""The key space: every key DESIGN.md lists, built and parsed back, and ids that would break it refused."""

import pytest

from services.bus.keys import (
    AgentKey,
    CloudKey,
    KeyNameError,
    Keys,
    MapKey,
    MissionKey,
    RegisteredKey,
    ServiceKey,
    SubmitKey,
    check_id,
)


def test_every_key_of_the_design_under_the_default_prefix():
    keys = Keys()
    assert keys.alive("uav1") == "skyfuse/agents/uav1/alive"
    assert keys.profile("uav1") == "skyfuse/agents/uav1/profile"
    assert keys.state("uav1") == "skyfuse/agents/uav1/state"
    assert keys.bid("uav1") == "skyfuse/agents/uav1/delegation/bid"
    assert keys.delegate("uav1") == "skyfuse/agents/uav1/delegation/delegate"
    assert keys.abort_delegation("uav1") == "skyfuse/agents/uav1/delegation/abort"
    assert keys.service_alive("registration") == "skyfuse/services/registration/alive"
    assert keys.submit() == "skyfuse/missions/submit"
    assert keys.goal("m1") == "skyfuse/missions/m1/goal"
    assert keys.plan("m1") == "skyfuse/missions/m1/plan"
    assert keys.status("m1") == "skyfuse/missions/m1/status"
    assert keys.abort("m1") == "skyfuse/missions/m1/abort"
    assert keys.cloud("m1", "uav1", 7) == "skyfuse/clouds/m1/uav1/7"
    assert [keys.map("m1", layer) for layer in ("cloud", "dem", "mesh")] == [
        "skyfuse/maps/m1/cloud",
        "skyfuse/maps/m1/dem",
        "skyfuse/maps/m1/mesh",
    ]


def test_wildcards_services_listen_on():
    keys = Keys()
    assert keys.every_agent("delegation/bid") == "skyfuse/agents/*/delegation/bid"
    assert keys.every_agent("alive") == "skyfuse/agents/*/alive"
    assert keys.clouds() == "skyfuse/clouds/**"
    assert keys.clouds("m1") == "skyfuse/clouds/m1/**"
    assert keys.clouds("m1", "uav1") == "skyfuse/clouds/m1/uav1/*"
    assert keys.maps("m1") == "skyfuse/maps/m1/*"
    assert keys.every_mission("abort") == "skyfuse/missions/*/abort"
    assert keys.every_service_alive() == "skyfuse/services/*/alive"
    with pytest.raises(KeyNameError, match="give the mission"):
        keys.clouds(agent="uav1")


def test_a_configured_prefix_moves_every_key():
    keys = Keys("site-3/skyfuse")
    assert keys.state("a") == "site-3/skyfuse/agents/a/state"
    assert keys.parse("site-3/skyfuse/clouds/m/a/0") == CloudKey("m", "a", 0)
    with pytest.raises(KeyNameError, match="not under the prefix"):
        keys.parse("skyfuse/clouds/m/a/0")


def test_parse_gives_back_what_built_each_key():
    keys = Keys()
    assert keys.parse(keys.cloud("m-2", "uav_1", 12)) == CloudKey("m-2", "uav_1", 12)
    assert keys.parse_cloud(keys.cloud("m", "a", 0)).seq == 0
    assert keys.parse(keys.bid("uav1")) == AgentKey("uav1", "delegation/bid")
    assert keys.parse(keys.alive("uav1")) == AgentKey("uav1", "alive")
    assert keys.parse(keys.submit()) == SubmitKey()
    assert keys.parse(keys.service_alive("maps")) == ServiceKey("maps")
    assert keys.parse(keys.status("m1")) == MissionKey("m1", "status")
    assert keys.parse(keys.map("m1", "dem")) == MapKey("m1", "dem")


@pytest.mark.parametrize(
    "key",
    [
        "skyfuse/agents/uav1/battery",  # unknown topic
        "skyfuse/agents/uav1",
        "skyfuse/clouds/m/a",  # no seq
        "skyfuse/clouds/m/a/-1",
        "skyfuse/clouds/m/a/07",  # not the key cloud() builds
        "skyfuse/clouds/m/a/x",
        "skyfuse/maps/m/tin",
        "skyfuse/services/maps/state",
        "skyfuse/missions/m/goal/extra",
        "skyfuse/missions/submit/goal",  # the reserved mission id
        "skyfuse/",
        "skyfuse",
        "other/agents/a/state",
    ],
)
def test_keys_outside_the_space_are_refused(key):
    with pytest.raises(KeyNameError, match="key"):
        Keys().parse(key)


def test_parse_cloud_refuses_another_kind_of_key():
    with pytest.raises(KeyNameError, match="not a cloud chunk"):
        Keys().parse_cloud("skyfuse/maps/m/dem")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a#b", "a?b", "@admin"])
def test_ids_that_would_shift_or_widen_a_key_are_refused(bad):
    with pytest.raises(KeyNameError):
        check_id(bad)
    with pytest.raises(KeyNameError):
        Keys().state(bad)
    with pytest.raises(KeyNameError):
        Keys().cloud("m", bad, 0)
    with pytest.raises(KeyNameError):
        Keys().cloud(bad, "a", 0)


def test_error_names_the_id_and_the_character():
    with pytest.raises(KeyNameError, match=r"agent id 'a\*' holds '\*'"):
        Keys().state("a*")


@pytest.mark.parametrize("seq", [-1, 1.0, True, "3"])
def test_cloud_seq_is_a_non_negative_integer(seq):
    with pytest.raises(KeyNameError, match="seq"):
        Keys().cloud("m", "a", seq)


def test_submit_is_no_mission_id_and_topics_are_checked():
    with pytest.raises(KeyNameError, match="reserved"):
        Keys().plan("submit")
    with pytest.raises(KeyNameError, match="unknown map layer"):
        Keys().map("m", "tin")
    with pytest.raises(KeyNameError, match="unknown agent topic"):
        Keys().agent("a", "battery")


@pytest.mark.parametrize("prefix", ["", "a//b", "sky*", "/skyfuse", "skyfuse/"])
def test_a_prefix_is_valid_chunks(prefix):
    with pytest.raises(KeyNameError):
        Keys(prefix)


def test_built_keys_are_keys_zenoh_accepts_and_wildcards_match_them():
    import zenoh

    keys = Keys()
    chunk = keys.cloud("m1", "uav1", 3)
    assert zenoh.KeyExpr(keys.clouds()).intersects(zenoh.KeyExpr(chunk))
    assert zenoh.KeyExpr(keys.clouds("m1", "uav1")).intersects(zenoh.KeyExpr(chunk))
    assert not zenoh.KeyExpr(keys.clouds("m2")).intersects(zenoh.KeyExpr(chunk))
    assert zenoh.KeyExpr(keys.every_agent("delegation/bid")).intersects(zenoh.KeyExpr(keys.bid("uav1")))
    assert not zenoh.KeyExpr(keys.every_agent("delegation/bid")).intersects(zenoh.KeyExpr(keys.delegate("uav1")))
    for key in (keys.submit(), keys.map("m1", "mesh"), keys.abort_delegation("a")):
        assert str(zenoh.KeyExpr(key)) == key


def test_registered_chunks_and_corrections_have_keys_of_their_own():
    keys = Keys()
    assert keys.registered("m1", "uav1", 3) == "skyfuse/registered/m1/uav1/3"
    assert keys.parse_registered(keys.registered("m1", "uav1", 3)) == RegisteredKey("m1", "uav1", 3)
    assert keys.every_registered() == "skyfuse/registered/**"
    assert keys.every_registered("m1") == "skyfuse/registered/m1/**"
    assert keys.corrections("m1") == "skyfuse/missions/m1/corrections"
    with pytest.raises(KeyNameError, match="registered chunk"):
        keys.parse_registered(keys.cloud("m1", "uav1", 3))
    with pytest.raises(KeyNameError, match="seq"):
        keys.registered("m1", "uav1", -1)
