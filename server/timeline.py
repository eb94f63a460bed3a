"""The live page's timeline (issue 14): a slider over the run so far with a mark at each
event, "Live" to come back to now, and the events in a dropdown to jump to.

While it shows a past time the scene draws the run's recording at that time (the same
`server.replay.recording` the replay page is made of) and the plots mark it; the
simulation goes on, or stays paused, meanwhile. Times are simulated seconds.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import viser

from server.loop import SimulationLoop, Snapshot
from server.replay import recording
from sim.log import log_arrays, summary

REFRESH = 2.0
"""s between refreshes of the marks while live (the recording is rebuilt from the log)."""
NO_EVENT = "-"
STEP = 0.05
"""s: the slider's resolution (the substep of the examples)."""


def sample_index(times: list[float] | np.ndarray, t: float) -> int:
    """The last sample at or before t (the first when t is before them all)."""
    return max(int(np.searchsorted(np.asarray(times), t + 1e-9, side="right")) - 1, 0)


def plan_at(rec: dict[str, Any], t: float) -> np.ndarray:
    """The regenerated reference in use at t (empty before the first), shape (P, 2)."""
    plans = [p for p in rec["plans"] if p["t"] <= t + 1e-9]
    return np.asarray(plans[-1]["xy"], float) if plans else np.zeros((0, 2))


def obstacles_at(rec: dict[str, Any], t: float) -> list[np.ndarray]:
    """The obstacles at t as polygons, each (V, 2): the set then in force, moved on."""
    if not rec["obstacles"]:
        return []
    current = rec["obstacles"][sample_index([s["t"] for s in rec["obstacles"]], t)]
    dt = t - current["t"]
    return [np.asarray(ob["poly"], float) + dt * np.asarray(ob["v"], float) for ob in current["items"]]


class Timeline:
    """The controls and what they show. `shown` is None while live, else the time shown."""

    def __init__(self, gui: viser.GuiApi, loop: SimulationLoop) -> None:
        self.gui, self.loop = gui, loop
        self.shown: float | None = None
        self.asked_at = 0.0
        """time.monotonic() of the last move of the timeline (the benchmark's scrub latency)."""
        self.recording: dict[str, Any] | None = None
        self._marks: tuple = ()
        self._refreshed = 0.0
        self._run_version = -1
        with gui.add_folder("Timeline") as self.folder:
            self.slider = self._add_slider(1e-3, (), order=None)
            self.live = gui.add_button("Live", disabled=True, hint="back to now (the run goes on meanwhile)")
            self.jump = gui.add_dropdown("Jump to", [NO_EVENT], initial_value=NO_EVENT)
        self.live.on_click(lambda _: self.go_live())
        self.jump.on_update(self._jumped)

    def _add_slider(self, end: float, marks: tuple, order: float | None) -> viser.GuiSliderHandle:
        value = min(self.shown if self.shown is not None else end, end)
        slider = self.gui.add_slider(
            "Time (s)", min=0.0, max=end, step=STEP, initial_value=value, marks=marks or None, order=order
        )
        slider.on_update(lambda event: self._slid(event, float(slider.value)))
        return slider

    # -- what the user does (viser calls back on assignments too, with no client) ----------
    def _slid(self, event: viser.GuiEvent, value: float) -> None:
        if event.client is not None:
            self.show(value)

    def _jumped(self, event: viser.GuiEvent) -> None:
        choice = self.jump.value
        if event.client is not None and choice != NO_EVENT:
            self.show(float(choice.split(" s:")[0]))

    def show(self, t: float) -> None:
        """Show the run at time t (clipped to what has been run)."""
        rec = self._rebuild()
        if rec is None:
            return
        self.shown = float(np.clip(t, rec["dense_t"][0], rec["dense_t"][-1]))
        self.asked_at = time.monotonic()
        self.live.disabled = False
        if abs(self.slider.value - self.shown) > 1e-9:
            self.slider.value = min(self.shown, self.slider.max)  # a jump moves the slider too

    def go_live(self) -> None:
        self.shown = None
        self.live.disabled = True
        self.jump.value = NO_EVENT

    # -- kept up to date from the scene's frames -----------------------------------------
    def _rebuild(self) -> dict[str, Any] | None:
        """The recording of the run so far (None before its first step)."""
        view, wall = self.loop.call(self.loop.log_view)
        if not view.records:
            return None
        self.recording = rec = recording(log_arrays(view), summary(view, wall), name=view.scenario.name)
        self.dense_t, self.pose = np.asarray(rec["dense_t"]), np.asarray(rec["pose"], float)
        self.sample_t, self.place = np.asarray(rec["t"]), np.asarray(rec["place"], float)
        return rec

    def refresh(self, snap: Snapshot) -> None:
        """Follow the run: the slider's end (and its value while live), the marks and the
        events to jump to; a new run (reset, load) goes back to live."""
        if snap.scenario_version != self._run_version or (self.shown is not None and snap.t == 0.0):
            self._run_version = snap.scenario_version
            self.go_live()
            self.recording, self._refreshed = None, 0.0
        end = max(snap.t, 1e-3)
        now = time.monotonic()
        if now - self._refreshed >= REFRESH and snap.t > 0.0:
            self._refreshed = now
            rec = self._rebuild() if self.shown is None else self.recording
            events = rec["events"] if rec is not None else []
            options = [NO_EVENT, *(f"{e['t']:.1f} s: {e['kind']}: {e['label']}" for e in events)]
            if tuple(self.jump.options) != tuple(options):
                self.jump.options = options
            marks = tuple((round(e["t"], 2), "") for e in events)
            if marks != self._marks:
                # viser takes a slider's marks when it is made: a new one in the old one's place.
                self._marks = marks
                old = self.slider
                with self.folder:
                    self.slider = self._add_slider(end, marks, order=old.order)
                old.remove()
        if abs(self.slider.max - end) > 1e-9:
            self.slider.max = end
        if self.shown is None and abs(self.slider.value - snap.t) > 1e-9:
            self.slider.value = min(snap.t, end)
