"""agents.capture_clock: which windows of vehicle time a flight captures, from the items reached and the latest poses.

The mission in every test: seq 0 take-off, 1–3 the survey's waypoints, 4 a bend of the way home; chunks of 2 s.
"""

from __future__ import annotations

from agents.capture_clock import CaptureClock
from agents.mavlink.mission import NO_MISSION_ITEM
from agents.mavlink.samples import MissionProgress

SURVEY_END = 3


def first(t: float = 9.0):
    calls = []

    def first_s() -> float:
        calls.append(t)
        return t

    return first_s, calls


def surveying(start_s: float = 10.0) -> CaptureClock:
    clock = CaptureClock.for_flight(2.0).reached("takeoff", 0, 4.0, SURVEY_END)
    return clock.reached("waypoint", 1, start_s, SURVEY_END)


def test_nothing_is_captured_before_the_first_survey_waypoint():
    clock = CaptureClock.for_flight(2.0).reached("takeoff", 0, 4.0, SURVEY_END)
    first_s, calls = first()
    assert clock.windows(50.0, first_s) == (clock, [])
    assert clock.state == "flying" and clock.items_reached == 1 and not calls


def test_whole_chunks_from_the_first_waypoint_up_to_the_latest_pose():
    first_s, calls = first(9.0)
    clock, windows = surveying(10.0).windows(15.5, first_s)
    assert windows == [(10.0, 12.0), (12.0, 14.0)] and clock.next_s == 14.0
    assert clock.state == "capturing" and clock.items_reached == 2
    clock, windows = clock.windows(15.9, first_s)
    assert windows == []  # 14–16 is not covered yet
    clock, windows = clock.windows(None, first_s)  # a stream with no pose yet
    assert windows == [] and clock.next_s == 14.0
    assert len(calls) == 1  # the streams' first time is asked once


def test_capture_starts_no_earlier_than_both_pose_streams():
    clock, windows = surveying(10.0).windows(16.0, first(11.0)[0])
    assert windows == [(11.0, 13.0), (13.0, 15.0)]


def test_capture_ends_at_the_last_survey_waypoint_and_the_rest_is_one_shorter_window():
    first_s, _ = first()
    clock, _ = surveying(10.0).windows(14.0, first_s)
    clock = clock.reached("waypoint", 2, 13.0, SURVEY_END).reached("waypoint", 3, 17.0, SURVEY_END)
    assert clock.state == "homing" and clock.end_s == 17.0
    clock = clock.reached("homing", 4, 25.0, SURVEY_END)  # the way home is flown, not captured
    clock, windows = clock.windows(40.0, first_s)
    assert windows == [(14.0, 16.0)]
    assert clock.last_window(40.0) == (16.0, 17.0)


def test_when_the_survey_is_seen_over_before_its_end_time_is_known_capture_holds():
    first_s, _ = first()
    clock, windows = surveying(10.0).windows(12.0, first_s)
    assert windows == [(10.0, 12.0)]
    clock = clock.past(MissionProgress(20.0, 4, "current"))  # MISSION_CURRENT: flying to the way home's bend
    assert clock.survey_over
    assert clock.windows(30.0, first_s) == (clock, [])  # no chunk runs on into the way home
    clock, windows = clock.reached("waypoint", 3, 15.0, SURVEY_END).windows(30.0, first_s)
    assert windows == [(12.0, 14.0)] and clock.last_window(30.0) == (14.0, 15.0)


def test_progress_that_does_not_pass_the_survey_end_changes_nothing():
    clock = surveying()
    for progress in (
        MissionProgress(11.0, 2, "reached"),
        MissionProgress(11.0, SURVEY_END, "current"),
        MissionProgress(11.0, NO_MISSION_ITEM, "current"),
    ):
        assert not clock.past(progress).survey_over
    assert clock.past(MissionProgress(12.0, SURVEY_END, "reached")).survey_over
    assert not CaptureClock.for_flight(2.0).past(MissionProgress(1.0, 9, "reached")).survey_over  # end unknown


def test_capture_during_transit_starts_at_the_first_pose():
    clock = CaptureClock.for_flight(2.0, during_transit=True)
    assert clock.state == "capturing"
    clock, windows = clock.windows(7.5, first(3.0)[0])
    assert windows == [(3.0, 5.0), (5.0, 7.0)]


def test_the_last_window_after_a_flight_without_an_end_item_runs_to_the_latest_pose():
    first_s, _ = first()
    clock, _ = surveying(10.0).windows(13.0, first_s)
    assert clock.last_window(13.5) == (12.0, 13.5)
    assert clock.last_window(12.0) is None  # nothing left
    assert surveying().last_window(20.0) is None  # capture never began
