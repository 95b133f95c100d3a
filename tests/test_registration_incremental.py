"""registration.incremental: agents registered to the map so far on their overlap, chunk by chunk, bus-free.

The fixture (tests/registration_flights.py): one simulated world, an RTK
anchor's LiDAR chunks over its west lanes and a camera agent's chunks over
its east lanes, georeferenced with a known 2.2 m GNSS bias.
"""

from __future__ import annotations

import random

import numpy as np
import pytest
from pydantic import ValidationError

from mapping.cloud import PointCloud
from registration.api import RegistrationError
from registration.incremental import IncrementalConfig, IncrementalRegistrar
from tests.registration_flights import AGENT_BIAS, agent_chunks, anchor_chunks

TOLERANCE_M = 0.2


def feed(registrar, chunks):
    """Add (agent, seq, cloud, anchor) in the order given; every chunk placed, by (agent, seq)."""
    placed = {}
    for agent, seq, cloud, anchor in chunks:
        for p in registrar.add(agent, seq, cloud, anchor=anchor, tag=(agent, seq)):
            placed[p.agent, p.seq] = p
    return placed


def both(anchor_flag=True):
    return [("rtk", i, c, anchor_flag) for i, c in enumerate(anchor_chunks())] + [
        ("gnss", i, c, False) for i, c in enumerate(agent_chunks())
    ]


def test_the_biased_agent_is_registered_to_the_anchor_and_its_correction_undoes_the_bias():
    registrar = IncrementalRegistrar()
    placed = feed(registrar, both())

    rtk, gnss = registrar.corrections["rtk"], registrar.corrections["gnss"]
    assert rtk.state == "anchor" and np.array_equal(rtk.matrix, np.eye(4))
    assert gnss.state == "registered", gnss.reason
    assert np.abs(gnss.translation_m + AGENT_BIAS).max() < TOLERANCE_M, gnss.translation_m
    assert gnss.fitness > 0.9 and gnss.inlier_rmse_m < 1.0
    assert gnss.points == sum(len(c) for c in agent_chunks())
    # Every chunk went out once; the anchor's as they were, the agent's moved by its correction.
    assert set(placed) == {(a, s) for a, s, _, _ in both()}
    for seq, cloud in enumerate(anchor_chunks()):
        assert placed["rtk", seq].cloud is cloud and placed["rtk", seq].tag == ("rtk", seq)
    for seq, cloud in enumerate(agent_chunks()):
        moved = placed["gnss", seq].cloud.world_xyz - cloud.world_xyz
        assert len(placed["gnss", seq].cloud) == len(cloud)
        assert np.abs(moved + AGENT_BIAS).max() < TOLERANCE_M


def test_the_rigid_model_applies_the_whole_transform_and_reports_its_shift_at_the_overlap():
    registrar = IncrementalRegistrar(IncrementalConfig(model="rigid"))
    placed = feed(registrar, both())

    gnss = registrar.corrections["gnss"]
    assert gnss.state == "registered" and gnss.rotation_deg < 0.5
    assert np.abs(gnss.translation_m + AGENT_BIAS).max() < TOLERANCE_M
    assert not np.allclose(gnss.matrix[:3, :3], np.eye(3), atol=1e-12)  # a rotation, however small, is kept
    for seq, cloud in enumerate(agent_chunks()):
        assert np.abs(placed["gnss", seq].cloud.world_xyz - cloud.world_xyz + AGENT_BIAS).max() < 0.3


@pytest.mark.slow  # the in-order test above is the quick variant
@pytest.mark.parametrize("order", ["agent first", "shuffled"])
def test_chunks_in_any_order_give_a_correction_within_0_2_m(order):
    chunks = both()
    if order == "agent first":
        chunks = chunks[len(anchor_chunks()) :] + chunks[: len(anchor_chunks())]
    else:
        random.Random(7).shuffle(chunks)
    registrar = IncrementalRegistrar()
    placed = feed(registrar, chunks)

    gnss = registrar.corrections["gnss"]
    assert registrar.corrections["rtk"].state == "anchor"
    assert gnss.state == "registered", gnss.reason
    assert np.abs(gnss.translation_m + AGENT_BIAS).max() < TOLERANCE_M, gnss.translation_m
    assert set(placed) == {(a, s) for a, s, _, _ in both()}  # the last time each went out, it was corrected
    for seq, cloud in enumerate(agent_chunks()):
        assert np.abs(placed["gnss", seq].cloud.world_xyz - cloud.world_xyz + AGENT_BIAS).max() < TOLERANCE_M
    if order == "agent first":  # it stood in as the anchor until the RTK agent came
        assert any("no longer the map's anchor" in note for note in registrar.notes)


def test_an_agent_with_no_overlap_stays_pending_with_the_reason_and_its_chunks_are_held():
    far = [c.with_xyz(c.world_xyz + [2000.0, 0.0, 0.0]) for c in agent_chunks()[:6]]
    registrar = IncrementalRegistrar()
    placed = feed(registrar, both()[: len(anchor_chunks())] + [("gnss", i, c, False) for i, c in enumerate(far)])

    gnss = registrar.corrections["gnss"]
    assert gnss.state == "pending"
    assert "0 of its points lie over the map so far; 5000 are needed" in gnss.reason
    assert not any(agent == "gnss" for agent, _ in placed)


@pytest.mark.parametrize("release", [True, False])
def test_an_agent_that_sent_all_its_chunks_unregistered_has_them_go_out_uncorrected_unless_told_not_to(release):
    far = [c.with_xyz(c.world_xyz + [2000.0, 0.0, 0.0]) for c in agent_chunks()[:4]]
    registrar = IncrementalRegistrar(IncrementalConfig(release_unregistered=release))
    feed(registrar, both()[:3])
    placed = {}
    for seq in (3, 0, 2, 1):  # the last one (seq 3) first: the release waits until every seq came
        for p in registrar.add("gnss", seq, far[seq], last=seq == 3):
            placed[p.seq] = p
        assert (len(placed) == 4) == (release and seq == 1)

    gnss = registrar.corrections["gnss"]
    assert gnss.state == ("unregistered" if release else "pending")
    if release:
        assert "went out uncorrected after its last one" in gnss.reason
        assert all(placed[s].cloud is far[s] for s in range(4))


def test_a_registration_below_the_thresholds_is_rejected_and_the_agent_stays_unregistered():
    registrar = IncrementalRegistrar(IncrementalConfig(max_inlier_rmse_m=0.05))
    placed = feed(registrar, both())

    gnss = registrar.corrections["gnss"]
    assert gnss.state == "unregistered"
    assert "inlier RMSE" in gnss.reason and "at most 0.05 m" in gnss.reason
    assert not any(agent == "gnss" for agent, _ in placed)
    assert any("registration rejected" in note for note in registrar.notes)
    # its chunks are still held: on the wire it is pending, so the maps service's final version waits for them
    from services.registration_service import corrections_message

    assert registrar.holding == {"gnss"}
    wire = corrections_message("m", registrar.corrections, registrar.holding)
    assert wire.agents["gnss"].state == "pending" and "inlier RMSE" in wire.agents["gnss"].reason


def test_a_reference_cloud_seeds_the_map_so_no_agent_becomes_the_anchor():
    reference = PointCloud.concatenate(list(anchor_chunks()))
    registrar = IncrementalRegistrar(reference=reference)
    placed = feed(registrar, [("gnss", i, c, False) for i, c in enumerate(agent_chunks())])

    gnss = registrar.corrections["gnss"]
    assert gnss.state == "registered" and np.abs(gnss.translation_m + AGENT_BIAS).max() < TOLERANCE_M
    assert len(placed) == len(agent_chunks()) and not registrar.notes


def test_with_no_anchor_and_no_reference_the_first_agent_heard_is_the_anchor():
    registrar = IncrementalRegistrar()
    placed = feed(registrar, both(anchor_flag=False)[:3])

    assert registrar.corrections["rtk"].state == "anchor"
    assert registrar.notes == ["rtk is the map's anchor: no anchor agent and no reference cloud before it"]
    assert len(placed) == 3


def test_a_repeated_chunk_is_ignored_and_a_cloud_it_cannot_use_is_refused():
    registrar = IncrementalRegistrar()
    cloud = anchor_chunks()[0]
    assert len(registrar.add("rtk", 0, cloud, anchor=True)) == 1
    assert registrar.add("rtk", 0, cloud, anchor=True) == []
    with pytest.raises(RegistrationError, match="not in the mission's CRS"):
        registrar.add("rtk", 1, PointCloud(cloud.world_xyz, "EPSG:32632"), anchor=True)
    with pytest.raises(RegistrationError, match="empty"):
        registrar.add("rtk", 2, PointCloud(np.empty((0, 3)), cloud.crs), anchor=True)
    with pytest.raises(RegistrationError, match="NaN"):
        registrar.add("rtk", 3, PointCloud(np.full((4, 3), np.nan), cloud.crs), anchor=True)
    assert registrar.corrections["rtk"].points == len(cloud)


def test_the_config_checks_the_methods_own_fields():
    with pytest.raises(ValidationError, match="method_config for gicp"):
        IncrementalConfig(method_config={"leaf_size": -1.0})
    assert IncrementalConfig(method="ipda", method_config={"r_kd": 3.0}).method == "ipda"


def test_flat_ground_pins_no_horizontal_shift_and_walls_pin_one_by_their_area():
    from registration.incremental import weakest_constraint

    g = np.arange(0.0, 30.0, 0.25)
    x, y = np.meshgrid(g, g)
    ground = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    h = np.arange(0.25, 5.0, 0.25)
    a, b = np.meshgrid(np.arange(5.0, 15.0, 0.25), h)
    facing_x = np.column_stack([np.full(a.size, 20.0), a.ravel(), b.ravel()])  # 10 m × 5 m, normal along x
    facing_y = np.column_stack([a.ravel(), np.full(a.size, 20.0), b.ravel()])  # normal along y

    assert weakest_constraint(ground) < 1.0
    assert weakest_constraint(np.vstack([ground, facing_x])) < 1.0  # y is still free
    assert weakest_constraint(np.vstack([ground, facing_x, facing_y])) == pytest.approx(50.0, rel=0.3)


def test_deferred_registrations_wait_for_the_caller_while_anchor_chunks_go_in_at_once():
    registrar = IncrementalRegistrar(defer=True)
    placed, due = {}, []
    for agent, seq, cloud, anchor in both():  # every chunk in before any registration is solved
        last = seq == (len(anchor_chunks()) if anchor else len(agent_chunks())) - 1
        out = registrar.add(agent, seq, cloud, anchor=anchor, tag=(agent, seq), last=last)
        assert [(p.agent, p.seq) for p in out] == ([(agent, seq)] if anchor else [])  # nothing registered in add
        placed.update({(p.agent, p.seq): p for p in out})
        due += registrar.take_due()
    assert [r.agent for r in due] == ["gnss"]  # one at a time per agent, however much its overlap grew meanwhile
    assert registrar.corrections["gnss"].state == "pending"  # its last chunk came, yet it waits for the outcome

    solved = 0
    while due:
        registration = due.pop(0)
        placed.update({(p.agent, p.seq): p for p in registrar.conclude(registration, registration.solve())})
        due += registrar.take_due()
        solved += 1

    gnss = registrar.corrections["gnss"]
    assert gnss.state == "registered", gnss.reason
    assert np.abs(gnss.translation_m + AGENT_BIAS).max() < TOLERANCE_M, gnss.translation_m
    assert set(placed) == {(a, s) for a, s, _, _ in both()}
    for seq, cloud in enumerate(agent_chunks()):
        assert np.abs(placed["gnss", seq].cloud.world_xyz - cloud.world_xyz + AGENT_BIAS).max() < TOLERANCE_M
    assert solved >= 1
