"""The live page's timeline (issue 14): a slider over the run so far with a mark at each
event, "Live" to come back to now, and the events in a dropdown to jump to.

While it shows a past time the scene draws the run's recording at that time (the same
`session.replay.recording` the replay page is made of) and the plots end there; the
simulation goes on, or stays paused, meanwhile. Times are simulated seconds. While live,
the marks are refreshed from a recording built on a thread of the timeline's own, so that
a long run's log (seconds of it at the record cap) never stalls the scene.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from viser._messages import GuiSliderMark  # the type of a slider's marks (see refresh)

from session.loop import SimulationLoop, Snapshot
from session.replay import recording
from sim.log import log_arrays
from sim.simulation import sample_index

REFRESH = 2.0
"""s between refreshes of the marks while live (the recording is rebuilt from the log)."""
NO_EVENT = "-"
STEP = 0.05
"""s: the slider's resolution (the substep of the examples)."""


def plan_at(rec: dict[str, Any], t: float) -> np.ndarray:
    """The regenerated reference in use at t (empty before the first), shape (P, 2)."""
    plans = [p for p in rec["plans"] if p["t"] <= t + 1e-9]
    return np.asarray(plans[-1]["xy"], float) if plans else np.zeros((0, 2))


def event_time(rec: dict[str, Any], event: dict[str, Any]) -> float:
    """Where a jump to an event goes: its time, or for a replan the time its plan came into
    use. Live, a replan is asked for ahead of time and adopted later: a jump to the asking
    time once showed no plan at all (issue 23)."""
    t = float(event["t"])
    if event["kind"] != "replan":
        return t
    starts = [p["t"] for p in rec["plans"] if p["t"] >= t - 1e-9]
    return float(starts[0]) if starts else t


def obstacles_at(rec: dict[str, Any], t: float) -> tuple[int, list[np.ndarray], list[np.ndarray]]:
    """The set of obstacles in force at t: its index (-1 before any), each obstacle's
    polygon (V, 2) when the set began, and how far each has moved since, (2,)."""
    if not rec["obstacles"]:
        return -1, [], []
    index = sample_index([s["t"] for s in rec["obstacles"]], t)
    current = rec["obstacles"][index]
    polygons = [np.asarray(ob["poly"], float) for ob in current["items"]]
    return index, polygons, [(t - current["t"]) * np.asarray(ob["v"], float) for ob in current["items"]]


@dataclass(frozen=True)
class Recorded:
    """A recording with the arrays the scene draws from, replaced whole (callbacks build it
    on viser's threads while the scene's thread draws)."""

    rec: dict[str, Any]
    dense_t: np.ndarray
    pose: np.ndarray
    """(D, Na, 3) x, y, heading at dense_t."""
    sample_t: np.ndarray
    place: np.ndarray
    """(K, Na, 2) the places at sample_t."""
    version: int
    """The run (the loop's scenario version) it is of."""

    @staticmethod
    def of(rec: dict[str, Any], version: int) -> Recorded:
        return Recorded(
            rec,
            np.asarray(rec["dense_t"]),
            np.asarray(rec["pose"], float),
            np.asarray(rec["t"]),
            np.asarray(rec["place"], float),
            version,
        )


class Timeline:
    """The controls and what they show. `shown` is None while live, else the time shown."""

    def __init__(self, gui: viser.GuiApi, loop: SimulationLoop) -> None:
        self.gui, self.loop = gui, loop
        self.shown: float | None = None
        self.asked_at = 0.0
        """time.monotonic() of the last move of the timeline (the benchmark's scrub latency)."""
        self.recorded: Recorded | None = None
        self._marks: tuple = ()
        self._jumps: dict[str, float] = {}
        """Each "Jump to" choice's time (see event_time)."""
        self._refreshed = 0.0
        self._builder = ThreadPoolExecutor(1, thread_name_prefix="timeline")
        self._building: Future | None = None
        self._building_for = -1
        """The run (scenario version) the recording being built is of."""
        self._run_version = -1
        with gui.add_folder("Timeline", order=20):
            self.slider = gui.add_slider("Time (s)", min=0.0, max=1e-3, step=STEP, initial_value=1e-3)
            self._pushed_stamp = self.slider.update_timestamp
            """The slider's stamp after this side's last move of it (`refresh`)."""
            self.live = gui.add_button("Live", disabled=True, hint="back to now (the run goes on meanwhile)")
            self.jump = gui.add_dropdown("Jump to", [NO_EVENT], initial_value=NO_EVENT)
        self.slider.on_update(lambda event: self._slid(event, float(self.slider.value)))
        self.live.on_click(lambda _: self.go_live())
        self.jump.on_update(self._jumped)

    # -- what the user does (viser calls back on assignments too, with no client) ----------
    def _slid(self, event: viser.GuiEvent, value: float) -> None:
        if event.client is not None:
            self.show(value)

    def _jumped(self, event: viser.GuiEvent) -> None:
        choice = self.jump.value
        if event.client is not None and choice in self._jumps:
            self.show(self._jumps[choice])

    def show(self, t: float) -> None:
        """Show the run at time t (clipped to what has been run). The recording is rebuilt
        only when t is past its end or it is of another run: a drag sends many moves."""
        if not np.isfinite(t):  # a websocket message, not the slider: it once showed t = nan s
            self.slider.value = self.shown if self.shown is not None else self.slider.max
            return
        held = self.recorded
        version = self.loop.snapshot.scenario_version
        if held is None or held.version != version or t > held.dense_t[-1] + 1e-9:
            rec = self._build()
            if rec is None:
                return
            held = self.recorded = Recorded.of(rec, version)
        self.shown = float(np.clip(t, held.dense_t[0], held.dense_t[-1]))
        self.asked_at = time.monotonic()
        self.live.disabled = False
        if abs(self.slider.value - self.shown) > 1e-9:
            self.slider.value = min(self.shown, self.slider.max)  # a jump moves the slider too

    def go_live(self) -> None:
        self.shown = None
        self.live.disabled = True
        self.jump.value = NO_EVENT
        self._pushed_stamp = self.slider.update_timestamp  # the slider follows the run again

    # -- kept up to date from the scene's frames -----------------------------------------
    def _build(self) -> dict[str, Any] | None:
        """The recording of the run so far (None before its first step)."""
        view, _ = self.loop.call(self.loop.log_view)
        if not view.records:
            return None
        # No summary and no status: the whole run's metrics (a collision check over every
        # substep) and the status at every sample are the replay page's; the scene says its own.
        return recording(log_arrays(view), {}, name=view.scenario.name, status=False)

    def close(self) -> None:
        self._builder.shutdown(wait=True, cancel_futures=True)

    def refresh(self, snap: Snapshot) -> None:
        """Follow the run: the slider's end (and its value while live), the marks and the
        events to jump to; a new run (reset, load) goes back to live."""
        if snap.scenario_version != self._run_version or (self.shown is not None and snap.t == 0.0):
            self._run_version = snap.scenario_version
            self.go_live()
            self.recorded, self._refreshed = None, 0.0
        end = max(snap.t, 1e-3)
        now = time.monotonic()
        if self._building is None and now - self._refreshed >= REFRESH and snap.t > 0.0 and self.shown is None:
            self._building = self._builder.submit(self._build)
            self._building_for = snap.scenario_version
        if self._building is not None and self._building.done():
            building, self._building = self._building, None
            self._refreshed = time.monotonic()
            fresh = building.exception() is None and self._building_for == snap.scenario_version
            rec = building.result() if fresh else None
            events = rec["events"] if rec is not None else []
            jumps = {f"{e['t']:.1f} s: {e['kind']}: {e['label']}": event_time(rec, e) for e in events}
            self._jumps = jumps
            options = [NO_EVENT, *jumps]
            if tuple(self.jump.options) != tuple(options):
                self.jump.options = options
            marks = tuple(GuiSliderMark(value=round(e["t"], 2), label=None) for e in events)
            if marks != self._marks:
                # viser 1.1 sets a slider's marks when it is made and has no public setter;
                # its props are synced on assignment like any other (a slider made anew in
                # the old one's place left the page updating a component it did not have).
                self._marks = marks
                self.slider._marks = marks or None
        if abs(self.slider.max - end) > 1e-9:
            self.slider.max = end
        # While live the slider follows the run, but never over a move of the user's that
        # its callback has not taken yet: viser sets the value, then calls back, and a
        # follow in between was what the callback read (a press of Home lost under load).
        # A client's move stamps the slider anew; this side pushes only over its own stamp.
        followed = self.slider.update_timestamp == self._pushed_stamp
        if self.shown is None and followed and abs(self.slider.value - snap.t) > 1e-9:
            self.slider.value = min(snap.t, end)
            self._pushed_stamp = self.slider.update_timestamp
