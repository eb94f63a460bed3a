"""The viser adapter: the 3D scene, its GUI, the plots' panel and the live timeline, the
only module that imports viser (`tests/test_layers.py` holds it to that; viser's API moves
between releases).

`SceneView`: a thread redraws the scene from the loop's latest Snapshot `scene_rate` times a
second, interpolating each robot along the last period's integrator states so that motion
is smooth whatever the sampling period. Nodes are made once and their properties updated.
GUI callbacks and gizmo drags edit the Session (weights, obstacles: answered at once) or
submit commands to the loop; no solver runs here.

`PlotPanel`: torques against their limits, errors, SDP times, over seconds (viser's uPlot),
in a panel of its own beside the 3D view.

`Timeline` (issue 14): a slider over the run so far with a mark at each event, "Live" to
come back to now, and the events in a dropdown to jump to. While it shows a past time the
scene draws the run's recording at that time (the same `session.replay.recording` the
replay page is made of) and the plots end there; the simulation goes on, or stays paused,
meanwhile. Times are simulated seconds. While live, the marks are refreshed from a
recording built on a thread of the timeline's own, so that a long run's log (seconds of it
at the record cap) never stalls the scene.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot
from viser._messages import GuiSliderMark  # the type of a slider's marks (see refresh)

from server.camera import (
    ECHO_WINDOW,
    TOP_DOWN,
    SentView,
    at_viser_default,
    believed_offset,
    fitted_pose,
    initial_scale,
    translated_pose,
)
from server.guard import guarded_handshakes
from server.settings import Settings
from session.drawing import (
    BODY,
    COLOURS,
    LEGEND,
    css_colour,
    extrude,
    grip_point,
    heading_wxyz,
    polyline,
    ring,
    translated,
)
from session.loop import SimulationLoop, Snapshot
from session.replay import recording
from session.rules import SPEED_RANGE, RuleError, check_speed, scenario_file, scenario_names, typed_number
from session.status import plain, status_text
from sim.bands import Band
from sim.controllers import CONTROLLERS
from sim.formation import SHAPES, FormationError, check_spacing
from sim.log import log_arrays
from sim.obstacles import Obstacle
from sim.scenario import COORDINATE_LIMIT, ScenarioError
from sim.scenario_file import load_scenario
from sim.sdp import WEIGHT_MEANINGS, WEIGHT_RANGES, Weights
from sim.simulation import sample_index

# -- the plots' panel ------------------------------------------------------------
PANEL_WIDTH = 560
"""px of the plots' panel: plots of at least 480 x 240 px."""


def up_to(data: tuple, t: float) -> tuple:
    """The plot's data (x, *series) up to time t, the last point interpolated at t: the
    timeline's time is where the lines end. (A vertical line would need a series that is
    NaN elsewhere, and viser's plots draw nothing of a series that begins with NaN.)"""
    x, series = np.asarray(data[0], float), [np.asarray(s, float) for s in data[1:]]
    keep = int(np.searchsorted(x, t, side="right"))
    if keep == 0 or x[keep - 1] == t:
        return (x[: max(keep, 1)], *[s[: max(keep, 1)] for s in series])
    return (np.r_[x[:keep], t], *[np.r_[s[:keep], np.interp(t, x, s)] for s in series])


class PlotPanel:
    """Four plots in a docked panel. The series (colours, legend) are sent once per team,
    the data at every step; a new run's empty history clears the old lines."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.gui = gui
        self.panel = gui.add_panel()
        with self.panel.add_tab("Plots"):
            self.u1 = self._add("Torque u1", "u1 (N m)")
            self.u2 = self._add("Torque u2", "u2 (N m)")
            self.errors = self._add("Errors", "error (m)")
            self.sdp = self._add("SDP time (slowest robot)", "ms")
        self.panel.dock_left()
        self.panel.set_width(PANEL_WIDTH)
        # Collapsed to a strip at first: the 3D scene is what a page opens on (issue 23);
        # opened, the panel is docked, so it narrows the canvas rather than covering it.
        self.panel.minimize()
        self._robots = -1
        self._series: dict[str, tuple] = {}
        self._marker_at: float | None = None

    def forget_team(self) -> None:
        """A new team (reset, load): the series are sent again at the next update."""
        self._robots = -1

    def _add(self, title: str, unit: str) -> viser.GuiUplotHandle:
        """A plot with seconds on x (not a clock), its unit on y; series are set per team."""
        return self.gui.add_uplot(
            (np.zeros(2), np.zeros(2)),
            (uplot.Series(label="t (s)"), uplot.Series(label=unit, stroke="gray")),
            title=title,
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            axes=(uplot.Axis(label="t (s)"), uplot.Axis(label=unit)),
            aspect=2.0,
        )

    def update(self, snap: Snapshot, marker: float | None = None) -> None:
        """New data every step; the series (colours, legend) only when the team changes.
        marker: a time the timeline shows: the plots end there."""
        self._marker_at = marker
        h = snap.drawing.history
        n = len(snap.state)
        if n != self._robots:
            self._robots = n
            robots = [uplot.Series(label=f"robot {i + 1}", stroke=css_colour(i), width=2) for i in range(n)]
            limit = [
                uplot.Series(label="limit", stroke="black", dash=[4, 4]),
                uplot.Series(label="-limit", stroke="black", dash=[4, 4]),
            ]
            self._series = {
                "u": (uplot.Series(label="t (s)"), *robots, *limit),
                "err": (uplot.Series(label="t (s)"), *robots, uplot.Series(label="formation", stroke="black", width=2)),
                "sdp": (uplot.Series(label="t (s)"), uplot.Series(label="SDP ms", stroke="purple", width=2)),
            }
        t = h["t"] if len(h["t"]) >= 2 else np.zeros(2)
        empty = len(h["t"]) < 2  # a new run: the old one's lines go
        for j, handle in enumerate((self.u1, self.u2)):
            data = (
                t,
                *[np.zeros(2) if empty else h["u"][:, i, j] for i in range(n)],
                np.full(len(t), snap.u_max[j]),
                np.full(len(t), -snap.u_max[j]),
            )
            self._set_plot(handle, self._series["u"], data)
        errors = [np.zeros(2) if empty else h["track"][:, i] for i in range(n)]
        self._set_plot(self.errors, self._series["err"], (t, *errors, np.zeros(2) if empty else h["formation"]))
        self._set_plot(self.sdp, self._series["sdp"], (t, np.zeros(2) if empty else h["sdp_ms"]))

    def _set_plot(self, handle: viser.GuiUplotHandle, series: tuple, data: tuple) -> None:
        """Called inside the frame's atomic block: series and data reach the page together."""
        if self._marker_at is not None and all(len(d) == len(data[0]) for d in data):
            data = up_to(data, self._marker_at)
        if handle.series != series:
            handle.series = series
        handle.data = data


# -- the live timeline -----------------------------------------------------------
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


# -- the scene -------------------------------------------------------------------
TRAIL = 600
NOTICE_SECONDS = 8.0
"""s a refusal stays at the top of the status."""
GIZMO_SCALE = 130.0
"""px: the drag handles keep this size on the screen at every zoom (fixed), big enough to grab."""
CONTROL_WIDTH = 340
"""px of the docked control panel."""
VIEW_ORDER = 35.0
"""The View folder's place in the panel, after Status (each tab's own: see _add_view)."""
INITIAL_OFFSET = np.array([-14.0, -12.0, 12.0])
"""The view a page opens with: from behind and to the right of the team, 22 m off."""


def from_log(log_value: object, what: str) -> float:
    """What one of the scene's log10 sliders stands for, to 3 digits. The slider keeps its
    range, but a websocket message can hold any number: 10**1e300 was an OverflowError and a
    traceback."""
    if not isinstance(log_value, int | float) or not math.isfinite(log_value) or abs(log_value) > 300:
        raise RuleError(f"{what}: the slider's log10 value must be a number from -300 to 300, got {log_value!r}")
    return float(f"{10.0**log_value:.3g}")


def log_of(value: float) -> float:
    """A weight's position on its log10 slider."""
    return round(math.log10(value), 2)


def ground_point(origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """Where a click's ray meets the ground (z = 0), x and y; None if it never does."""
    if direction[2] > -1e-6:
        return None
    return (origin - origin[2] / direction[2] * direction)[:2]


def overlaps(polygon: np.ndarray, centre: np.ndarray, size: np.ndarray) -> bool:
    """Whether a box of `size` at `centre` would overlap the polygon's bounding box."""
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    return bool(np.all(centre + 0.5 * size > lo) and np.all(centre - 0.5 * size < hi))


def bands_text(t: float, bands: dict[str, Band | None], weights: Weights) -> str:
    """The workable bands as the Weights folder shows them."""
    lines = [f"At t = {t:.1f} s every robot's SDP solves with, the other weights as they are:"]
    for name, band in bands.items():
        now = getattr(weights, name)
        if band is None:
            lines.append(f"- {name}: nowhere from 0.001 to 1000 (now {now:g})")
        else:
            where = "" if band.holds_now else f" ({now:g} now is outside: the robots use the fallback law)"
            lines.append(f"- {name}: {band.lo:.3g} to {band.hi:.3g}{where}")
    return "  \n".join(lines)


def shown_number(value: float) -> str:
    """A value as its box shows it: the shortest text that reads back as the same float."""
    return repr(float(value)).removesuffix(".0")


def scenario_titles(directory: Path) -> dict[str, str]:
    """The scenarios on offer (`session.rules.scenario_names`), each with the name inside it:
    the dropdown shows the loaded one by it (unreadable files left out)."""
    titles = {}
    for stem in scenario_names(directory):
        try:
            titles[stem] = load_scenario(str(scenario_file(stem, directory))).name
        except ScenarioError:
            continue
    return titles


FROM_FILE = "file: "
"""The dropdown's prefix for a running scenario that is not a bundled one."""


class SceneView:
    def __init__(self, loop: SimulationLoop, settings: Settings) -> None:
        self.loop, self.settings = loop, settings
        with guarded_handshakes(settings):
            self.server = viser.ViserServer(
                host=settings.host, port=settings.viser_port, label="formation-sim", verbose=False
            )
        if self.server.get_port() != settings.viser_port:
            # viser moves on to the next free port when the one asked for is taken: say so,
            # and let the page embed the scene where it really is.
            print(f"formation-sim: port {settings.viser_port} is taken; the scene is on {self.server.get_port()}")
            settings.viser_port = self.server.get_port()
        self.server.scene.set_up_direction("+z")
        self._frames: deque[float] = deque(maxlen=120)
        self._stop = threading.Event()
        self._scenario_version = -1
        self._obstacle_nodes: dict[str, tuple[viser.TransformControlsHandle, Obstacle]] = {}
        self._dragging: dict[str, float] = {}
        self._notice, self._notice_until = "", 0.0
        self.refusals: deque[str] = deque(maxlen=50)
        """The latest refusals, oldest first (callbacks run on viser's pool, in any order)."""
        self._last_plot_version = -1
        self._last_status = 0.0
        self._last_follow = self._last_open = 0.0
        self._initial_scale = initial_scale(loop.snapshot.state[:, :2])
        self._team_centre = loop.snapshot.state[:, :2].mean(axis=0)
        self.labels: dict[str, viser.LabelHandle] = {}
        """Each live obstacle's id, drawn over it."""
        self._grips: dict[str, np.ndarray] = {}
        """Per obstacle, its gizmo's offset from the obstacle's centre."""
        self._follow_boxes: dict[int, viser.GuiCheckboxHandle] = {}
        """Per open tab (viser client id), its own "Camera follows the team"."""
        self._put_back = False
        """A control's refused value is to be put back by the next frame (_sync_controls)."""
        self._values_sent = ThreadPoolExecutor(1, thread_name_prefix="gui-values")
        """Where the values browsers send are handled, one at a time, in order (`_on_sent`)."""
        self._last_toggle: tuple[float, object, bool] | None = None
        """The last Play / pause: when, from which tab, what it set."""
        self._sent: dict[int, SentView] = {}
        """Per open tab, the view this side last put on its camera (believed_offset)."""
        self._team_key: tuple = ()
        """The scenario name and team size drawn (a Reset keeps them, a Load changes them)."""
        self._trails: list[deque] = []
        self._team_handles: list = []
        self._plans_shown = 0
        self.plan_latency = float("nan")
        """s from a plan's adoption in the loop to its drawing here (for the benchmark)."""
        self._recorded_obstacles: list[viser.MeshHandle] = []
        self._recorded_set = -1
        """Which of the recording's obstacle sets those meshes are."""
        self._drawn_time: float | None = None
        """The time the timeline last drew (None: live)."""
        self.timeline_drawn_at = 0.0
        """time.monotonic() when it did (the benchmark's scrub latency)."""
        self.server.scene.add_grid(
            "/grid", width=400, height=120, cell_size=1.0, section_size=5.0, position=(0.0, 0.0, -0.01)
        )
        self._build_gui()
        self._thread = threading.Thread(target=self._run, name="scene", daemon=True)
        self._thread.start()

    @property
    def updates_per_second(self) -> float | None:
        frames = [f for f in self._frames if f > time.monotonic() - 2.0]
        if len(frames) < 2:
            return None
        return (len(frames) - 1) / (frames[-1] - frames[0])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._values_sent.shutdown(wait=False, cancel_futures=True)
        self.timeline.close()
        self.server.stop()

    def _on_sent(self, handle: viser.GuiInputHandle, fn: Callable[[object], None]) -> None:
        """fn(value) for every value a browser sends to `handle`, with the value it sent.
        viser runs a coroutine callback at once on its event loop, while the handle still
        holds what arrived; a callback on viser's thread pool read the handle whenever it
        ran, and a frame that had put the controls back to the simulation's values in
        between (they follow every snapshot) made a typed value silently lost."""

        async def sent(event: viser.GuiEvent) -> None:
            if event.client is None:
                return  # this side's own assignment (the controls following the snapshot)
            value = handle.value
            self._values_sent.submit(fn, value).add_done_callback(self._said)

        handle.on_update(sent)

    def _said(self, fut: Future) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            self._refuse(f"that value could not be taken: {fut.exception()!r}")

    # -- GUI -----------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui, loop = self.server.gui, self.loop
        snap = loop.snapshot
        # Docked, not floating: a floating panel covered the canvas's right third, where the
        # camera centres the team (issue 23). Docked, the canvas is what is left beside it.
        gui.main_panel.dock_right()
        gui.main_panel.set_width(CONTROL_WIDTH)
        with gui.add_folder("Run", order=10):
            self.play = gui.add_button("Pause" if snap.running else "Play", hint="space")
            step = gui.add_button("Single step", hint="S")
            reset = gui.add_button("Reset", hint="R: back to t = 0, keeping the weights and obstacles")
            # The API's whole range, on a log10 slider with the value in force in a box:
            # both show the speed whatever set it (the API's 50x once left them at 20).
            lo, hi = SPEED_RANGE
            self.speed = gui.add_text("Speed (x real time)", shown_number(snap.speed), hint=f"{lo:g} to {hi:g}")
            self.speed_slider = gui.add_slider(
                "log10 speed", min=math.log10(lo), max=math.log10(hi), step=0.01, initial_value=log_of(snap.speed)
            )
            self._scenario_titles = scenario_titles(self.settings.scenarios_dir)
            names = list(self._scenario_titles) or ["-"]
            self.scenario = gui.add_dropdown("Scenario", names, initial_value=names[0])
            self._load_button = load = gui.add_button("Load scenario", hint="starts paused at 1x")
        self.timeline = Timeline(gui, loop)
        with gui.add_folder("Status", order=30):  # near the top: what is true now comes first
            self.status = gui.add_markdown("")
        with gui.add_folder("Weights", order=40):
            gui.add_markdown(
                "Each from 0.001 to 1000, as in the API and scenario files: type a value "
                "(`0.001`, `1e-3`, `2.5e1`), or slide its log10."
            )
            self.weight_boxes, self.weight_sliders = {}, {}
            for name, (lo, hi) in WEIGHT_RANGES.items():
                value = float(getattr(snap.weights, name))
                hint = WEIGHT_MEANINGS[name]
                # A text box, read by session.rules: the page's number box read `1e3` as 13
                # and `2.5e1` as 2.51, silently; a refusal here says why and shows the value in force.
                self.weight_boxes[name] = gui.add_text(name, shown_number(value), hint=hint)
                self.weight_sliders[name] = gui.add_slider(
                    f"log10 {name}", min=math.log10(lo), max=math.log10(hi), step=0.01, initial_value=log_of(value)
                )
            bands = gui.add_button("Where do the SDPs solve?", hint="each weight's band for the state now")
            self.bands = gui.add_markdown("")
            self.controller = gui.add_dropdown(
                "Controller",
                list(CONTROLLERS),
                initial_value=snap.controller,
                hint="the paper's robust law, or a baseline to compare it with (README, Controllers compared)",
            )
            self._controller_shown = snap.controller
        with gui.add_folder("Formation", order=50):
            shape, spacing = snap.formation
            self.shape = gui.add_dropdown("Shape", list(SHAPES), initial_value=shape)
            self.spacing = gui.add_number("Spacing (m)", spacing, step=0.1, hint="between neighbouring places")
            apply = gui.add_button("Apply formation", hint="the team reconfigures from where it is")
            self._formation_shown = snap.formation
        with gui.add_folder("Obstacles", order=60):
            gui.add_markdown("Shift-click the ground to put a box there, or add one ahead of the team.")
            self.box_size = gui.add_vector2("Box size (m)", (1.5, 1.5), min=(0.1, 0.1), max=(50.0, 50.0), step=0.1)
            self.box_velocity = gui.add_vector2(
                "Box velocity (m/s)", (0.0, 0.0), min=(-5.0, -5.0), max=(5.0, 5.0), step=0.1, hint="0, 0: static"
            )
            add = gui.add_button("Add a box ahead of the team")
            self.obstacle_choice = gui.add_dropdown("Obstacle", ["-"], initial_value="-")
            remove = gui.add_button("Remove it")
        # The View folder is each tab's own (made as it connects): its camera, its follow.
        self.server.on_client_connect(self._add_view)
        self.server.on_client_disconnect(self._closed)
        # The plots in a panel of their own, wide enough to read (its width is the user's to change).
        self.plots = PlotPanel(gui)

        # Every value from the browser goes through session.rules, as the HTTP API's do: a
        # refused one is put back (the controls follow the snapshot) and the reason shown.
        def play_pause(event: object) -> None:
            # Two tabs pressing Play at once left it paused (each toggled): a press from
            # another tab within a second of one does what that one did.
            now, tab = time.monotonic(), getattr(getattr(event, "client", None), "client_id", None)
            last = self._last_toggle
            running = last[2] if last and now - last[0] < 1.0 and last[1] != tab else not loop.running
            self._last_toggle = (now, tab, running)
            loop.set_running(running)  # at once, even beside a long step

        def single_step(_: object) -> None:
            self._submit(loop.step_once)

        def reset_run(_: object) -> None:
            self._submit(loop.reset)

        self.play.on_click(play_pause)
        step.on_click(single_step)
        reset.on_click(reset_run)
        # Keys (viser's command palette; the page at / has space, S and R while it has focus).
        for label, hotkey, fn in (
            ("Play / pause", "space", play_pause),
            ("Single step", "S", single_step),
            ("Reset", "R", reset_run),
            ("Top-down view", "T", lambda e: self.set_view("top", [e.client])),
            ("Fit the team", "F", lambda e: self.set_view("team", [e.client])),
            ("Fit the scene", "G", lambda e: self.set_view("scene", [e.client])),
        ):
            gui.add_command(label, hotkey=hotkey).on_trigger(fn)

        def set_speed(read: Callable[[], float]) -> None:
            try:
                value = check_speed(read())
            except RuleError as exc:
                self._refuse(str(exc))
                self._put_back = True  # by the next frame: a callback writing the box raced the next message
                return
            if value != loop.snapshot.speed:
                loop.set_speed(value)  # at once, even beside a long step

        self._on_sent(self.speed, lambda text: set_speed(lambda: typed_number(text, "speed")))

        def slid_speed(value: object) -> None:
            if isinstance(value, int | float) and abs(value - log_of(loop.snapshot.speed)) <= 0.005 + 1e-9:
                return  # where it is already (the slider follows the speed)
            set_speed(lambda: from_log(value, "speed"))

        self._on_sent(self.speed_slider, slid_speed)

        @load.on_click
        def _(_: object) -> None:
            name = self.scenario.value
            if name.startswith(FROM_FILE):
                self._refuse("that scenario came from a file, not the bundled list: Reset starts it again")
                return
            try:
                scenario = load_scenario(str(scenario_file(name, self.settings.scenarios_dir)))
            except (RuleError, ScenarioError) as exc:
                self._refuse(f"cannot load that scenario: {exc}")
                return
            self._submit(lambda: loop.load_scenario(scenario))

        for name in WEIGHT_RANGES:
            box, slider = self.weight_boxes[name], self.weight_sliders[name]
            self._on_sent(box, lambda value, name=name: self._typed_weight(name, value))
            self._on_sent(slider, lambda value, name=name: self._slid(name, value))

        @bands.on_click
        def _(_: object) -> None:
            self.bands.content = "finding each weight's band for the state now (a few seconds) ..."

            def shown(fut: Future) -> None:
                if fut.cancelled() or fut.exception() is not None:
                    self.bands.content = f"could not find the bands: {plain(fut.exception())}"
                    return
                t, found = fut.result()
                self.bands.content = bands_text(t, found, loop.snapshot.weights)

            def asked(fut: Future) -> None:
                if fut.cancelled() or fut.exception() is not None:
                    shown(fut)
                else:
                    fut.result().add_done_callback(shown)

            loop.submit(loop.weight_bands).add_done_callback(asked)

        # Only a value a browser sent: the box follows the snapshot by assignment, and taking
        # that for a choice submitted a stale one (a load, then the old controller again).
        self._on_sent(self.controller, lambda kind: self._submit(lambda: loop.set_controller(str(kind))))

        @apply.on_click
        def _(_: object) -> None:
            shape, spacing = self.shape.value, float(self.spacing.value)
            try:
                check_spacing(spacing, loop.snapshot.radii)
            except FormationError as exc:
                self._refuse(str(exc))
                return
            self._submit(lambda: loop.set_formation(shape, spacing))

        @add.on_click
        def _(_: object) -> None:
            snap = loop.snapshot
            lead = snap.state[0]
            heading = np.array([np.cos(lead[2]), np.sin(lead[2])])
            # 10 m ahead, or further on past the boxes already there: two adds once stacked.
            size = self._box_size()
            step = float(np.max(size)) + 1.0
            taken = [ob.finite_polygon(snap.t) for ob in snap.obstacles.values()]
            centre = lead[:2] + 10.0 * heading
            for _ in range(20):
                if not any(overlaps(poly, centre, size) for poly in taken):
                    break
                centre = centre + step * heading
            self._place_box(centre, size)

        @self.server.scene.on_click(modifier="shift")
        def _(event: viser.SceneClickEvent) -> None:
            point = ground_point(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
            if point is None:
                self._refuse("shift-click the ground (not the sky) to put a box there")
                return
            self._place_box(point, self._box_size())

        @remove.on_click
        def _(_: object) -> None:
            oid = self.obstacle_choice.value
            self._submit(lambda: loop.session.remove_obstacle(oid))

    def _add_view(self, client: viser.ClientHandle) -> None:
        """A new tab's View folder: its camera's follow and presets act on that tab only
        (one tab's choices once moved or unticked every other open view)."""
        with client.gui.add_folder("View", order=VIEW_ORDER):
            follow = client.gui.add_checkbox(
                "Camera follows the team", initial_value=True, hint="this tab's camera: moves, never turns"
            )
            for key, label, hint in (("top", "Top-down", "T"), ("team", "Fit team", "F"), ("scene", "Fit scene", "G")):
                button = client.gui.add_button(label, hint=hint)
                button.on_click(lambda e, key=key: self.set_view(key, [e.client]))
            client.gui.add_markdown(LEGEND)
        self._follow_boxes[client.client_id] = follow
        client.camera.on_update(lambda _: self._open([client]))

    def _closed(self, client: viser.ClientHandle) -> None:
        self._follow_boxes.pop(client.client_id, None)
        self._sent.pop(client.client_id, None)

    def follows(self, client: viser.ClientHandle) -> bool:
        box = self._follow_boxes.get(client.client_id)
        return box is not None and bool(box.value)

    def _box_size(self) -> np.ndarray:
        return np.clip(np.asarray(self.box_size.value, float), 0.1, 50.0)

    def _place_box(self, centre: np.ndarray, size: np.ndarray) -> None:
        """A box of the size and velocity the Obstacles folder says, centred there."""
        velocity = np.clip(np.asarray(self.box_velocity.value, float), -5.0, 5.0)
        if not (np.all(np.isfinite(size)) and np.all(np.isfinite(velocity))):
            self._refuse("a box's size and velocity must be numbers")
            return
        if not np.all(np.abs(centre) <= COORDINATE_LIMIT - 100.0):
            self._refuse(f"a box must be within {COORDINATE_LIMIT:g} m of the origin")
            return
        corners = 0.5 * size * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) + centre
        ob = Obstacle.from_vertices(corners, velocity if np.any(velocity) else None)
        self._submit(lambda: self.loop.session.add_obstacle(ob))

    def _slid(self, name: str, log_value: object) -> None:
        """A log10 slider moved: the weight it stands for, unless it sits at today's value."""
        current = getattr(self.loop.snapshot.weights, name)
        try:
            value = from_log(log_value, name)
        except RuleError as exc:
            self._refuse(str(exc))
            self._put_back = True
            return
        if abs(math.log10(value) - log_of(current)) > 0.005 + 1e-9:  # not where it is already
            self._set_weight(name, value)

    def _typed_weight(self, name: str, text: str) -> None:
        try:
            value = typed_number(text, name)
        except RuleError as exc:
            self._refuse(str(exc))
            self._put_back = True  # by the next frame: a callback writing the box raced the next message
            return
        self._set_weight(name, value)

    def _set_weight(self, name: str, value: float) -> None:
        """A weight typed or slid: checked by session.rules; a refused one is put back by the
        next frame, and the reason shown."""
        loop = self.loop
        current = getattr(loop.snapshot.weights, name)
        if value == current:
            self._put_back = True  # `2e0` for 2: the box shows the value as it is
            return
        try:
            loop.session.update_weights(**{name: value})  # at once, even beside a long step
        except RuleError as exc:
            self._refuse(str(exc))
            self._put_back = True  # by the next frame: a callback writing the box raced the next message

    def _show_weights(self, snap: Snapshot) -> None:
        for name in WEIGHT_RANGES:
            value = float(getattr(snap.weights, name))
            if self.weight_boxes[name].value != shown_number(value):
                self.weight_boxes[name].value = shown_number(value)
            if abs(self.weight_sliders[name].value - log_of(value)) > 0.005 + 1e-9:
                self.weight_sliders[name].value = log_of(value)

    def _show_speed(self, speed: float) -> None:
        if self.speed.value != shown_number(speed):
            self.speed.value = shown_number(speed)
        if abs(self.speed_slider.value - log_of(speed)) > 0.005 + 1e-9:
            self.speed_slider.value = log_of(speed)

    def _refuse(self, message: str) -> None:
        """Show why a control's value was refused, for a while, at the top of the status."""
        self._notice, self._notice_until = message, time.monotonic() + NOTICE_SECONDS
        self.refusals.append(message)
        self._last_status = 0.0  # at the next frame

    def _submit(self, fn: Callable[[], object]) -> None:
        """Queue fn on the loop; what it raises is shown, never lost."""

        def done(fut: Future) -> None:
            if not fut.cancelled() and fut.exception() is not None:
                self._refuse(str(fut.exception()))

        self.loop.submit(fn).add_done_callback(done)

    # -- scene ---------------------------------------------------------------------------
    def _rebuild_team(self, snap: Snapshot) -> None:
        scene = self.server.scene
        for handle in self._team_handles:
            handle.remove()
        n = len(snap.state)
        self._robots, self._places, self._trail_nodes = [], [], []
        self._trails = [deque(maxlen=TRAIL) for _ in range(n)]
        for i in range(n):
            colour = tuple(int(c) for c in COLOURS[i % len(COLOURS)])
            verts, faces = extrude(BODY * snap.radii[i] / 0.3, 0.25)
            robot = scene.add_mesh_simple(f"/robots/{i}", verts, faces, color=colour)
            scene.add_line_segments(
                f"/robots/{i}/collision_region", ring(snap.radii[i] + snap.margin), colour, thickness=0.03
            )
            scene.add_label(f"/robots/{i}/label", f"{i + 1}", position=(0.0, 0.0, 0.6))
            self._robots.append(robot)
            self._places.append(scene.add_icosphere(f"/places/{i}", radius=0.12, color=colour, opacity=0.5))
            self._trail_nodes.append(
                scene.add_line_segments(f"/trails/{i}", polyline(np.zeros((0, 2))), colour, thickness=0.04)
            )
        self._reference = scene.add_line_segments(
            "/reference/followed", polyline(snap.drawing.reference_path), (40, 40, 40), thickness=0.05
        )
        self._original = scene.add_line_segments(
            "/reference/original", polyline(snap.drawing.original_path), (170, 170, 170), thickness=0.03
        )
        self._plan = scene.add_line_segments(
            "/reference/plan", polyline(snap.drawing.plan_path, 0.05), (255, 140, 0), thickness=0.08
        )
        self._team_handles = [
            *self._robots,
            *self._places,
            *self._trail_nodes,
            self._reference,
            self._original,
            self._plan,
        ]
        for handle, _ in self._obstacle_nodes.values():
            handle.remove()
        self._obstacle_nodes.clear()
        self.labels.clear()
        self._scenario_version = snap.scenario_version
        self.plots.forget_team()
        self._last_plot_version = -1  # the old run's plot lines go at once
        # The dropdown says what runs; a scenario from a file (serve --scenario FILE) gets an
        # entry of its own rather than the dropdown showing a bundled one it is not.
        shown = next((stem for stem, name in self._scenario_titles.items() if name == snap.scenario_name), None)
        shown = shown or f"{FROM_FILE}{snap.scenario_name}"
        options = [*self._scenario_titles, *([shown] if shown not in self._scenario_titles else [])]
        if tuple(self.scenario.options) != tuple(options):
            self.scenario.options = options
        self.scenario.value = shown
        centre = snap.state[:, :2].mean(axis=0)
        # A page opened later sees the whole team: further off for a wide team (team50).
        self._initial_scale = initial_scale(snap.state[:, :2])
        self._team_centre = centre
        # Reset and Load scenario (from any tab, a link or the API): every view that follows
        # the team goes to the new one; Reset keeps its angle and zoom (it once threw a
        # zoomed view away), another team is fitted. A view that does not follow is left
        # where its user put it.
        same_team = (snap.scenario_name, len(snap.state)) == self._team_key
        self._team_key = (snap.scenario_name, len(snap.state))
        for client in list(self.server.get_clients().values()):
            if client.client_id in self._follow_boxes and not self.follows(client):
                continue
            try:
                if at_viser_default(client.camera.position):
                    continue  # not opened yet: _open puts it on the new team
                if same_team:
                    self._put_camera(client, *translated_pose(self._offset(client), np.zeros(3), centre))
                else:
                    self._put_camera(client, *self._fit(client, "team", snap.state[:, :2], snap))
            except (AssertionError, ValueError):  # this client has not reported its camera yet
                continue

    def _initial_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The opening view of the team where it is: INITIAL_OFFSET, further for a wide team."""
        look_at = np.r_[self._team_centre, 0.0]
        return look_at + self._initial_scale * INITIAL_OFFSET, look_at

    def _open(self, clients: list[viser.ClientHandle]) -> None:
        """Put on the team each tab whose camera report still shows viser's default camera:
        a page just opened, or one whose user pressed viser's Reset View. Done again at
        each call while the report stays there: a pose sent before the page could take it
        is lost (one lost that way once left a tab at the default for good).

        viser's own initial camera is left at its default on purpose: a page re-applies a
        set one whenever its messages come in (in a React effect, possibly after its first
        camera report, and again when the scene's up direction arrives), so it overwrote
        the pose put here, or a user's, at a time nobody chose, and a page left half-reset
        (the default position looking at the team) stayed so."""
        for client in clients:
            try:
                if not at_viser_default(client.camera.position):
                    continue
                sent = self._sent.get(client.client_id)
                if sent is None or time.monotonic() - sent.at > ECHO_WINDOW:  # else a late echo
                    self._put_camera(client, *self._initial_pose())
            except (AssertionError, ValueError):  # no report yet, or gone meanwhile
                continue

    def _follow(self, team: np.ndarray) -> None:
        """Keep the team (x, y of the robots shown) at the middle of each following tab's
        view: a translation only, the view's angle and zoom kept. Not while an obstacle is
        dragged: the handle would slide from under the cursor."""
        centre = team.mean(axis=0)
        self._team_centre = centre
        for client in list(self.server.get_clients().values()):
            if not self.follows(client) or self._dragging:
                continue
            try:
                if at_viser_default(client.camera.position):
                    continue  # not opened yet (see _open): following it zoomed onto one robot
                if np.linalg.norm(client.camera.look_at[:2] - centre) > 0.02:
                    self._put_camera(client, *translated_pose(self._offset(client), np.zeros(3), centre))
            except (AssertionError, ValueError):  # this client has not reported its camera yet
                continue

    def _offset(self, client: viser.ClientHandle) -> np.ndarray:
        """The tab's view offset, position - look_at, as the tab has it (believed_offset)."""
        reported = np.asarray(client.camera.position) - np.asarray(client.camera.look_at)
        return believed_offset(reported, self._sent.get(client.client_id))

    def _put_camera(self, client: viser.ClientHandle, position: np.ndarray, look_at: np.ndarray) -> None:
        offset = np.asarray(position, float) - np.asarray(look_at, float)
        last = self._sent.get(client.client_id)
        if last is None or not np.allclose(offset, last.offset, atol=1e-3):  # a new view, not a move
            try:
                before = self._offset(client)
            except AssertionError:  # no report yet
                before = offset
            self._sent[client.client_id] = SentView(offset, before, time.monotonic())
        with client.atomic():
            client.camera.position = tuple(position)  # moves look_at with it ...
            client.camera.look_at = tuple(look_at)  # ... which is then put where it belongs

    def _team_shown(self, snap: Snapshot) -> np.ndarray:
        """x, y of the robots as the scene shows them: at the timeline's time, or now."""
        recorded, shown = self.timeline.recorded, self.timeline.shown
        if shown is not None and recorded is not None:
            return recorded.pose[sample_index(recorded.dense_t, shown), :, :2]
        return snap.state[:, :2]

    def _fit(self, client: viser.ClientHandle, kind: str, team: np.ndarray, snap: Snapshot) -> tuple:
        """A preset's pose for one tab (see set_view)."""
        points, centre = team, team.mean(axis=0)
        if kind in ("scene", "top"):
            shapes = [ob.finite_polygon(snap.t, 20.0) for ob in snap.obstacles.values()]
            near = np.concatenate([snap.drawing.reference_path, *shapes])
            if kind == "scene":
                points = np.concatenate([points, near, snap.drawing.original_path])
            else:  # the team and what is within 15 m of it: an obstacle coming up is in view
                points = np.concatenate([points, near[np.linalg.norm(near - centre, axis=1) < 15.0]])
        direction = TOP_DOWN if kind == "top" else -self._offset(client)
        return fitted_pose(points, direction, client.camera.fov, client.camera.aspect)

    def set_view(self, kind: str, clients: list | None = None) -> None:
        """Camera presets, for the tabs given (a key or button: the tab it came from) or
        every open view (the API): 'top' (top-down over the team and what is near it),
        'team' or 'scene' (the team, or it with the obstacles and references, fitted in
        view from the direction the view has). They aim at the team shown: in the past
        while the timeline shows the past."""
        snap = self.loop.snapshot
        team = self._team_shown(snap)
        for client in clients if clients is not None else list(self.server.get_clients().values()):
            if client is None:
                continue
            try:
                self._put_camera(client, *self._fit(client, kind, team, snap))
            except (AssertionError, ValueError):  # this client has not reported its camera yet
                continue

    def _sync_obstacles(self, snap: Snapshot, t: float) -> None:
        scene = self.server.scene
        for oid in list(self._obstacle_nodes):
            if oid not in snap.obstacles:
                self._obstacle_nodes.pop(oid)[0].remove()  # its body and label with it
                self.labels.pop(oid, None)
        for oid, ob in snap.obstacles.items():
            node = self._obstacle_nodes.get(oid)
            if node is not None and node[1] is not ob and translated(node[1], ob):
                # Moved only (a drag let go, an API move): the gizmo stays, under the cursor.
                node = self._obstacle_nodes[oid] = (node[0], ob)
                if oid not in self._dragging:
                    node[0].position = self._grip(oid, ob, t)
            if node is None or node[1] is not ob:
                if node is not None:
                    node[0].remove()
                poly = ob.finite_polygon(t)
                grip = grip_point(poly, snap.state[:, :2].mean(axis=0))
                self._grips[oid] = grip - ob.centre(t)
                control = scene.add_transform_controls(
                    f"/obstacles/{oid}",
                    scale=GIZMO_SCALE,
                    fixed=True,
                    active_axes=(True, True, False),
                    disable_rotations=True,
                    position=(float(grip[0]), float(grip[1]), 0.0),
                    depth_test=False,
                )
                verts, faces = extrude(poly - grip, 0.6)
                scene.add_mesh_simple(f"/obstacles/{oid}/body", verts, faces, color=(90, 90, 100), opacity=0.8)
                # Its id as "Remove it" lists it.
                self.labels[oid] = scene.add_label(f"/obstacles/{oid}/label", oid, position=(0.0, 0.0, 1.2))
                if np.any(ob.velocity):
                    tip = np.r_[8.0 * ob.velocity, 0.8]  # where it will be in 8 s
                    scene.add_arrows(
                        f"/obstacles/{oid}/velocity",
                        points=np.array([[[0.0, 0.0, 0.8], tip]]),
                        colors=(255, 0, 0),
                        shaft_radius=0.05,
                        head_radius=0.15,
                        head_length=0.3,
                    )
                self._obstacle_nodes[oid] = (control, ob)
                self._attach_drag(oid, control)
            control, ob = self._obstacle_nodes[oid]
            if np.any(ob.velocity) and oid not in self._dragging:
                control.position = self._grip(oid, ob, t)
        ids = list(snap.obstacles) or ["-"]
        if tuple(self.obstacle_choice.options) != tuple(ids):
            self.obstacle_choice.options = ids

    def _grip(self, oid: str, ob: Obstacle, t: float) -> tuple[float, float, float]:
        """The gizmo's place: where it was put on the obstacle, moved as the obstacle moves."""
        x, y = ob.centre(t) + self._grips.get(oid, np.zeros(2))
        return (float(x), float(y), 0.0)

    def _attach_drag(self, oid: str, control: viser.TransformControlsHandle) -> None:
        @control.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            self._dragged(oid, event.phase, np.asarray(event.target.position[:2], float))

    def _dragged(self, oid: str, phase: str, position: np.ndarray) -> None:
        """A drag of an obstacle's gizmo. While it lasts, the obstacle's body (a child of the
        gizmo) shows where it goes and nothing is replanned; let go, the obstacle moves
        there once, and that one change is what the team replans for."""
        if phase == "end":
            self._dragging.pop(oid, None)
            loop = self.loop

            # The gizmo sits at the obstacle's centre plus its grip offset: the centre goes there.
            centre = position - self._grips.get(oid, np.zeros(2))

            try:  # at once, even beside a long step: the Session takes edits from any thread
                loop.session.move_obstacle(oid, loop.snapshot.t, position=centre)
            except RuleError as exc:  # the gizmo goes back to the obstacle, which did not move
                self._refuse(str(exc))
                node = self._obstacle_nodes.get(oid)
                if node is not None:
                    node[0].position = self._grip(oid, node[1], loop.snapshot.t)
        else:
            self._dragging[oid] = time.monotonic()

    def _display_state(self, snap: Snapshot) -> tuple[np.ndarray, float]:
        """The team at the display time: the last period replayed at the chosen speed."""
        if not snap.running or not np.isfinite(snap.speed) or len(snap.drawing.step_t) < 2:
            return snap.state, snap.t
        t = min(
            snap.drawing.step_t[0] + (time.monotonic() - snap.drawing.published) * snap.speed, snap.drawing.step_t[-1]
        )
        k = int(np.clip(np.searchsorted(snap.drawing.step_t, t) - 1, 0, len(snap.drawing.step_t) - 2))
        a = (t - snap.drawing.step_t[k]) / (snap.drawing.step_t[k + 1] - snap.drawing.step_t[k])
        return (1 - a) * snap.drawing.step_state[k] + a * snap.drawing.step_state[k + 1], t

    def _draw_recorded(self, tl: Recorded, t: float) -> None:
        """The run as it was at time t (the timeline), from its recording: robots, trails,
        places, the plan then in use, the obstacles then (the live ones' gizmos hidden)."""
        d, k = sample_index(tl.dense_t, t), sample_index(tl.sample_t, t)
        for i, robot in enumerate(self._robots[: tl.pose.shape[1]]):
            x, y, phi = tl.pose[d, i]
            robot.position = (float(x), float(y), 0.0)
            robot.wxyz = heading_wxyz(float(phi))
            self._trail_nodes[i].points = polyline(tl.pose[: d + 1, i, :2])
            self._places[i].position = (float(tl.place[k, i, 0]), float(tl.place[k, i, 1]), 0.12)
        self._plan.points = polyline(plan_at(tl.rec, t), 0.05)
        # The black line is the reference followed now, live: hidden while the past is shown
        # (the plan then in use is the orange one, the original the grey one).
        self._reference.points = polyline(np.zeros((0, 2)))
        self._follow(tl.pose[d, :, :2])  # the camera goes with the team shown
        for control, _ in self._obstacle_nodes.values():
            control.visible = False
        index, polygons, moved = obstacles_at(tl.rec, t)
        if index != self._recorded_set:  # a new set: its meshes; within a set they only move
            self._recorded_set = index
            for handle in self._recorded_obstacles:
                handle.remove()
            self._recorded_obstacles = []
            for n, poly in enumerate(polygons):
                verts, faces = extrude(poly, 0.6)
                self._recorded_obstacles.append(
                    self.server.scene.add_mesh_simple(
                        f"/timeline/obstacle-{n}", verts, faces, color=(90, 90, 100), opacity=0.8
                    )
                )
        for handle, shift in zip(self._recorded_obstacles, moved, strict=True):
            handle.position = (float(shift[0]), float(shift[1]), 0.0)

    def _end_recorded(self) -> None:
        """Back to live: the live obstacles again, the recorded ones gone."""
        for handle in self._recorded_obstacles:
            handle.remove()
        self._recorded_obstacles, self._recorded_set = [], -1
        for control, _ in self._obstacle_nodes.values():
            control.visible = True
        self._drawn_time = None
        self._last_plot_version = -1  # the live trails, plan and plots at once

    def _frame(self) -> None:
        snap = self.loop.snapshot
        with self.server.atomic():
            if snap.scenario_version != self._scenario_version:
                self._rebuild_team(snap)
            self.timeline.refresh(snap)
            if time.monotonic() - self._last_open > 0.2:
                self._last_open = time.monotonic()
                self._open(list(self.server.get_clients().values()))
            if self._put_back:  # a refused value: the controls say what the simulation has
                self._put_back = False
                self._sync_controls(snap)
            state, t_shown = self._display_state(snap)
            for i in range(len(self._robots)):
                trail = self._trails[i]
                if not trail or np.hypot(*(trail[-1] - state[i, :2])) > 0.05:
                    trail.append(state[i, :2].copy())
            shown, recorded = self.timeline.shown, self.timeline.recorded
            if shown is not None and recorded is not None:
                if shown != self._drawn_time:
                    self._draw_recorded(recorded, shown)
                    self._drawn_time = shown  # once all of it is drawn (a test read robot 3 before it moved)
                    self.timeline_drawn_at = time.monotonic()
                    self.plots.update(snap, marker=shown)
                    self._last_status = 0.0
                if snap.version != self._last_plot_version:
                    self._last_plot_version = snap.version
                    self._sync_controls(snap)
                self._finish_frame(snap, t_shown)
                return
            if self._drawn_time is not None:
                self._end_recorded()
            for i, robot in enumerate(self._robots):
                x, y, phi = state[i, :3]
                robot.position = (float(x), float(y), 0.0)
                robot.wxyz = heading_wxyz(float(phi))
                self._places[i].position = (float(snap.place[i, 0]), float(snap.place[i, 1]), 0.12)
            self._sync_obstacles(snap, t_shown)
            if time.monotonic() - self._last_follow > 0.2:
                self._last_follow = time.monotonic()
                self._follow(state[:, :2])
            if snap.version != self._last_plot_version:
                self._last_plot_version = snap.version
                for i, node in enumerate(self._trail_nodes):
                    node.points = polyline(np.array(self._trails[i]))
                self._reference.points = polyline(snap.drawing.reference_path)
                self._original.points = polyline(snap.drawing.original_path)
                if snap.plans_made != self._plans_shown:
                    self.plan_latency = time.monotonic() - snap.plan_adopted_at
                self._plans_shown = snap.plans_made
                self._plan.points = polyline(snap.drawing.plan_path, 0.05)
                self.plots.update(snap)
                self._sync_controls(snap)
            self._finish_frame(snap, t_shown)

    def _sync_controls(self, snap: Snapshot) -> None:
        """The controls say what the simulation has."""
        self._show_weights(snap)
        self.play.label = "Pause" if snap.running else "Play"
        self._show_speed(snap.speed)
        if snap.controller != self._controller_shown:  # set elsewhere (the API, another tab, a load)
            self._controller_shown = self.controller.value = snap.controller
        if snap.formation != self._formation_shown:  # set elsewhere (the API, Reset, a load)
            self._formation_shown = snap.formation
            self.shape.value, self.spacing.value = snap.formation

    def _finish_frame(self, snap: Snapshot, t_shown: float) -> None:
        """The status, twice a second (at once after a refusal or a jump on the timeline)."""
        if time.monotonic() - self._last_status > 0.5:
            self._last_status = time.monotonic()
            notice = self._notice if time.monotonic() < self._notice_until else ""
            text = status_text(snap, t_shown, self.updates_per_second, notice)
            views = len(self._follow_boxes)
            if views > 1:  # one simulation, shared: each tab has only its camera to itself
                text += f"  \n{views} views open on this simulation: the run is shared, each view's camera its own"
            shown = self.timeline.shown
            if shown is not None:
                text = f"**Showing t = {shown:.2f} s** of the run (Live returns to now)  \n" + text
            self.status.content = text

    def _run(self) -> None:
        period = 1.0 / self.settings.scene_rate
        next_frame = time.monotonic()
        while not self._stop.is_set():
            try:
                self._frame()
            except Exception as exc:  # a drawing problem must not end the scene
                self.status.content = f"**Scene error:** {plain(repr(exc))}"
            self._frames.append(time.monotonic())
            next_frame = max(next_frame + period, time.monotonic())
            self._stop.wait(max(0.0, next_frame - time.monotonic()))
