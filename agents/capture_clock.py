"""When to capture, as a pure function of the flight: mission items reached + latest pose times → windows.

The survey is the leaf's path: capture starts at the first survey waypoint
reached (or, with `during_transit`, at the first pose) and ends at the last
survey waypoint; the way home's bends after it are flown, not captured.
Windows are `chunk_s` of vehicle time, cut only where both the truth and the
estimate have arrived (`latest_s`, the earlier of the two latest times), so a
chunk never waits on a pose that has not come yet; the last, shorter window
is cut once the flight is over (`last_window`).

Progress can overtake the worker that reports the items' times: once the
vehicle is seen past the survey's last item (`past`) but that item's time is
not known yet, no window is cut, so none runs on into the way home.

Every method returns a new clock; nothing here reads a stream or a wall clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from agents.mavlink.mission import NO_MISSION_ITEM
from agents.mavlink.samples import MissionProgress


@dataclass(frozen=True)
class CaptureClock:
    """Where a leaf's capture stands: its span (vehicle s, once known) and the start of the next window."""

    chunk_s: float
    start_s: float | None = None  # the first survey waypoint's time; −inf: capture from the first pose
    end_s: float | None = None  # the last survey waypoint's time, once reached
    survey_end: int | None = None  # the mission seq of the last survey waypoint, once the worker has said it
    survey_over: bool = False  # the vehicle is past the survey's last waypoint (end_s may not be known yet)
    next_s: float | None = None  # where the next window starts, once capture has begun
    items_reached: int = 0

    @classmethod
    def for_flight(cls, chunk_s: float, *, during_transit: bool = False) -> CaptureClock:
        return cls(chunk_s, start_s=float("-inf") if during_transit else None)

    @property
    def state(self) -> str:
        """What the flight is doing, for its progress: before the survey, in it, or on the way home after it."""
        if self.start_s is None:
            return "flying"
        return "capturing" if self.end_s is None else "homing"

    def reached(self, kind: str, seq: int, time_s: float | None, survey_end: int) -> CaptureClock:
        """Mission item `seq` (of `kind`: "waypoint", "homing", …) reached at vehicle time `time_s`."""
        start, end = self.start_s, self.end_s
        if start is None and kind == "waypoint" and time_s is not None:
            start = time_s  # the survey starts at the first waypoint
        if seq == survey_end:
            end = time_s
        return replace(self, start_s=start, end_s=end, survey_end=survey_end, items_reached=self.items_reached + 1)

    def past(self, progress: MissionProgress) -> CaptureClock:
        """Mission progress as the link gave it: does it say the vehicle is done with the survey's last item?"""
        if self.survey_over or self.survey_end is None:
            return self
        if progress.event == "reached":
            over = progress.seq >= self.survey_end
        else:  # the item now flown to
            over = self.survey_end < progress.seq < NO_MISSION_ITEM
        return replace(self, survey_over=over) if over else self

    def windows(
        self, latest_s: float | None, first_s: Callable[[], float]
    ) -> tuple[CaptureClock, list[tuple[float, float]]]:
        """The whole `chunk_s` windows that poses up to `latest_s` cover now, and the clock after them.

        `first_s()` is the earliest time both pose streams cover; it is asked
        once, when the first window is placed.
        """
        if self.survey_over and self.end_s is None:
            return self, []  # hold until the survey's end time is known
        if self.start_s is None or latest_s is None:
            return self, []
        t0 = self.next_s if self.next_s is not None else max(self.start_s, first_s())
        end = latest_s if self.end_s is None else min(latest_s, self.end_s)
        out = []
        while t0 + self.chunk_s <= end:
            out.append((t0, t0 + self.chunk_s))
            t0 += self.chunk_s
        return replace(self, next_s=t0), out

    def last_window(self, latest_s: float | None) -> tuple[float, float] | None:
        """Once the flight is over: the rest of the survey, from the next window's start to its end (or `latest_s`)."""
        end = self.end_s if self.end_s is not None else latest_s
        if self.next_s is None or end is None or end - self.next_s <= 1e-6:
            return None
        return self.next_s, end
