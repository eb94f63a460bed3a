"""The live loop: a thread that drives a `session.session.Session`, applies commands and steps.

Everything else (HTTP handlers, viser callbacks, the scene updater) talks to it through
`submit` / `call`, which queue a function to run on the loop's thread, and reads the
immutable `Snapshot` it publishes after every change. The run itself (the simulation, the
edits and their rules, the totals) is the Session's, the same class `formation-sim run`
drives headless; the loop adds the threads, the pacing and what the views draw. The weights
and the obstacles are edited on the Session from any thread (under its lock, taken into the
simulation between steps), and Play, pause and the speed are the loop's flags, set from any
thread under the flags' lock: none of them waits for a step. No other thread touches the
simulation. Problem 3 is solved on one planner thread from a pure request
(`sim.avoidance.Need`), so that a replan never stops the stepping (`_plan_ahead`) and,
paused, never keeps a command waiting (`_plan_paused`): the loop's thread only steps and
applies commands, so it answers within a step's time whatever was loaded.
"""

from __future__ import annotations

import ctypes
import itertools
import queue
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import numpy as np

from session.rules import check_speed
from session.session import Session
from sim.avoidance import Need, ReplanEvent, solve_need
from sim.bands import Band
from sim.log import collisions, formation_error, replan_counts
from sim.obstacles import Obstacle
from sim.scenario import Scenario
from sim.sdp import WEIGHT_RANGES, Weights
from sim.separation import team_note
from sim.simulation import Simulation

T = TypeVar("T")
COMMAND_TIMEOUT = 10.0
"""s a caller waits for the loop to take a command before it gets LoopBusyError (HTTP 503)."""
MAX_LEAD = 4
"""Periods ahead at most that a live plan is posed from (beyond, the clock waits for it)."""
PLAN_POLL = 0.02
"""s between looks at a plan that is due and not in yet."""
IDLE_WAIT = 0.1
"""s the loop waits at most for a command before it looks at the clock again."""


class LoopBusyError(RuntimeError):
    """The loop could not take a command in time; the command was withdrawn."""


HISTORY_BYTES = 256 * 2**20
"""What the records of the downloadable log may take at most, whatever the team's size."""


def record_bytes(scenario: Scenario) -> int:
    """About what one step's record takes (measured: 6.6 kB for 3 robots at 10 substeps,
    23 kB for 12): the dense states and, per robot, the SDP's data and result."""
    return 1000 + scenario.n_robots * (1800 + 40 * scenario.substeps)


PACE_STEPS = 20
"""Steps over which the achieved speed is measured."""
HISTORY = 240
"""Samples kept for the live plots (120 s at T = 0.5 s)."""


@dataclass(frozen=True)
class Drawing:
    """The presentation part of a snapshot: paths to draw, the last period for smooth motion,
    the plots' history."""

    step_t: np.ndarray
    """Times of the last period's states `step_state` (S + 1,), for smooth display."""
    step_state: np.ndarray
    published: float
    """time.monotonic() when this step was published."""
    reference_path: np.ndarray
    """The leader's reference being followed, from 10 s back to 30 s ahead, (K, 2)."""
    original_path: np.ndarray
    plan_path: np.ndarray
    """The active regenerated reference (leader), (P, 2), empty when none."""
    history: dict[str, np.ndarray]


@dataclass(frozen=True)
class Snapshot:
    """What the loop last published; readers never see the simulation itself."""

    version: int
    scenario_version: int
    scenario_name: str
    t: float
    running: bool
    speed: float
    """Simulated seconds per wall second asked for; inf: as fast as it goes."""
    state: np.ndarray
    place: np.ndarray
    weights: Weights
    obstacles: dict[str, Obstacle]
    radii: np.ndarray
    margin: float
    u_max: np.ndarray
    plans_made: int
    fallback: np.ndarray
    statuses: tuple[str, ...]
    fallback_reasons: tuple[str, ...]
    """Per robot: why its SDP gave no input at the last step ('' when it did)."""
    sdp_ms: np.ndarray
    """Per robot, its SDP's solve time at the last step (ms; 0 for a baseline, which solves none)."""
    controller: str
    """Who decides the torques (`[controller] kind`)."""
    decided_by: str
    """Who decided the last step's (what `statuses` and `sdp_ms` are of; the controller may
    have been changed since)."""
    safety_interventions: int
    """Robot-periods the safety filter braked, since the start."""
    apart_interventions: int
    """Robot-periods the team layer held a robot back from another, since the start."""
    team_notes: tuple[str, ...]
    """Per robot: what the team layer did with it at the last step ('' for nothing)."""
    formation: tuple[str, float]
    """The formation's shape and spacing (m) in force (`sim.formation.SHAPES`)."""
    formation_places: np.ndarray
    """(Na, 2): the places relative to the leader in force."""
    finished: bool
    """The scenario's duration has been reached (the run paused there; Play goes on)."""
    collisions: tuple[dict, ...]
    """Every time a disc overlapped an obstacle since the start (`sim.log.collisions`)."""
    real_time_factor: float
    """Simulated s per wall s spent stepping: how fast this machine could run it."""
    achieved_speed: float
    """Simulated s per wall s over the last few seconds of running (nan when paused)."""
    min_clearance: np.ndarray
    """Per robot, the least disc-to-obstacle distance since the start (m; inf with none)."""
    replans: int
    replan_failures: int
    events: tuple[ReplanEvent, ...]
    drawing: Drawing = field(repr=False)
    """What the scene and the plots draw (not the simulation's state)."""
    error: str | None = None
    plan_adopted_at: float = 0.0
    """time.monotonic() when plans_made last changed (the scene's drawing latency)."""
    planning: bool = False
    """A plan is being made on the planner's thread."""
    steps_wanted: int = 0
    """Steps asked for while paused that wait for the plan due first."""


def return_memory() -> None:
    """Give the memory a large solve freed back to the system (glibc keeps it otherwise: a
    server stayed at 3x its fresh size after one heavy plan). Elsewhere, nothing."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class SimulationLoop:
    """Owns a Simulation on its own thread; paces it at `speed` times real time."""

    def __init__(
        self, scenario: Scenario, *, speed: float = 1.0, autoplay: bool = True, max_records: int = 14400
    ) -> None:
        self._commands: queue.Queue[tuple[Callable[[], Any], Future]] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._versions = itertools.count()
        self._scenario_versions = itertools.count()
        self.max_records = max_records
        self.command_timeout = COMMAND_TIMEOUT
        self._flags = threading.RLock()
        """Held while the flags (running, speed, error) are written or published."""
        self._planner = ThreadPoolExecutor(1, thread_name_prefix="planner")
        self._side = ThreadPoolExecutor(1, thread_name_prefix="bands")
        self._planning: tuple[Need, Future, int, float] | None = None
        """The plan being made: its need, the answer to come, the obstacles' version and
        when it was asked (monotonic)."""
        self._obstacle_version = 0
        self._lead_periods = MAX_LEAD  # learnt from each answer's latency
        self.speed = check_speed(speed)
        self.running = autoplay
        self.error: str | None = None
        self._next_step = time.monotonic()
        self._paces: deque[tuple[float, float]] = deque(maxlen=PACE_STEPS)
        """(wall, simulated) time of the latest steps while running: the achieved speed."""
        self._load(scenario)

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="simulation-loop", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
            self._thread = None
        self._planner.shutdown(wait=False, cancel_futures=True)
        self._side.shutdown(wait=False, cancel_futures=True)
        self.sim.close()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # The run's own parts are the Session's (replaced whole when a scenario is loaded).
    @property
    def sim(self) -> Simulation:
        return self.session.sim

    @property
    def scenario(self) -> Scenario:
        return self.session.scenario

    @property
    def obstacles(self) -> dict[str, Obstacle]:
        return self.session.obstacles

    # -- talking to the loop ---------------------------------------------------------
    def submit(self, fn: Callable[[], T]) -> Future[T]:
        """Run fn on the loop's thread; the future holds its result or its exception."""
        fut: Future[T] = Future()
        self._commands.put((fn, fut))
        return fut

    def call(self, fn: Callable[[], T], timeout: float | None = None) -> T:
        """submit and wait; before the thread starts (or after it stops) fn runs here.

        Raises LoopBusyError when the loop could not take the command within `timeout`: the
        command is then withdrawn, never applied later."""
        if not self.alive:
            self._take_edits()
            return fn()
        timeout = self.command_timeout if timeout is None else timeout
        fut = self.submit(fn)
        try:
            return fut.result(timeout=timeout)
        except FutureTimeout:
            if fut.cancel():
                raise LoopBusyError(f"the simulation was busy for {timeout:g} s; the request was not applied") from None
            return fut.result()  # already being applied: it finishes soon

    @property
    def snapshot(self) -> Snapshot:
        return self._snapshot

    # -- commands (run on the loop thread, but for the Session's edits and the flags) ----
    # The weights and the obstacles are edited on the Session (`loop.session`) from any
    # thread and answered at once: a step of 64 robots takes about a second here, and an
    # edit once waited for it (a slider 1.4-3.7 s on the heaviest set-up admitted, an
    # obstacle added and removed up to 3.2 s). The loop takes them before its next step or
    # command.
    def _edited(self) -> None:
        """After an edit of the Session's: shown at once; taken at once on the loop's thread
        (or with none), or else the loop is woken to take it (paused, it would otherwise look
        only every IDLE_WAIT)."""
        with self._flags:
            self._snapshot = replace(self._flags_shown(), weights=self.session.weights, obstacles=dict(self.obstacles))
        if not self.alive or threading.current_thread() is self._thread:
            self._take_edits()
        else:
            self.submit(lambda: None)

    def _take_edits(self) -> None:
        """On the loop's thread, between steps: the weights and obstacles edited since."""
        try:
            if self.session.take_edits():
                self._obstacles_taken()
        except Exception as exc:  # the edit was answered already: say so, never lose it
            with self._flags:
                self.error = f"the edits could not be taken at t = {self.sim.t:.2f} s: {exc!r}"
            traceback.print_exc()

    def weight_bands(self) -> Future[tuple[float, dict[str, Band | None]]]:
        """For the present state (its time and, per weight, sim.bands' workable band): a few
        seconds of SDPs, so asked for by the user, never per step, and solved on a side
        thread from a view of the run (the loop steps and answers meanwhile)."""
        view = self.sim.view()
        return self._side.submit(lambda: (view.t, {name: view.weight_band(name) for name in WEIGHT_RANGES}))

    def set_formation(self, shape: str, spacing: float) -> Snapshot:
        """The team takes another shape from now on (`sim.formation.SHAPES`); Reset keeps it."""
        self.session.set_formation(shape, spacing)
        return self._publish()

    def set_controller(self, kind: str) -> Snapshot:
        """Another controller decides from the next step on (`sim.controllers.CONTROLLERS`);
        Reset keeps it, a load takes the scenario's own."""
        self.session.set_controller(kind)
        return self._publish()

    # Play, pause and the speed may be called from any thread and apply at once: they only
    # set the loop's flags, so they never wait for a step under way (a step of 50 robots
    # takes over a second here; that step finishes and is the last before a pause).
    def set_running(self, running: bool) -> Snapshot:
        with self._flags:
            if running and not self.running:
                self._next_step = time.monotonic()
            self._paces.clear()
            self.running = running
            if running:
                self.error = None
            return self._flags_shown()

    def set_speed(self, speed: float) -> Snapshot:
        checked = check_speed(speed)
        with self._flags:
            self.speed = checked
            self._paces.clear()
            self._next_step = time.monotonic()  # at once, whatever the old pace was
            return self._flags_shown()

    def _flags_shown(self) -> Snapshot:
        """The last snapshot with the loop's flags as they are now: what a command that may
        run beside a step publishes (it must not read the simulation meanwhile)."""
        self._snapshot = replace(
            self._snapshot,
            version=next(self._versions),
            running=self.running,
            speed=self.speed,
            achieved_speed=self._achieved_speed(),
            error=self.error,
        )
        return self._snapshot

    def step_once(self) -> Snapshot:
        """One period while paused; see `step_when_planned`."""
        self.step_when_planned()
        return self._snapshot

    def step_when_planned(self) -> Future[Snapshot]:
        """One period while paused: the future holds the snapshot once it is taken. A plan
        due first is made on the planner's thread and the step taken when it is in, so the
        loop never waits for a solve: a paused Step on a heavy set-up held every command
        for the plan's whole time limit. With no loop thread (a script driving the loop
        itself), the plan is made inline."""
        with self._flags:
            self.running = False
        taken: Future[Snapshot] = Future()
        if not self.alive:
            self._step(plan_inline=True)
        elif self._steps_wanted or not self._step():
            self._steps_wanted.append(taken)
            self._publish()
            return taken
        taken.set_result(self._snapshot)
        return taken

    def scenario_now(self) -> Scenario:
        """The scenario with the weights, obstacles and controller now in force (what Reset
        starts again from, and what a link carries)."""
        self._take_edits()
        return self.session.scenario_now()

    def reset(self) -> Snapshot:
        """Back to t = 0 with the scenario's robots, keeping the weights, obstacles and controller
        now in force."""
        self._take_edits()
        self.session.reset()
        self._fresh_run()
        self.scenario_version = next(self._scenario_versions)  # the scene starts afresh: no old trails
        return self._publish()

    def load_scenario(self, scenario: Scenario) -> Snapshot:
        """A new scenario starts paused at 1x, whatever the old one was doing (the status says so).
        If it cannot be built, the old one goes on as it was."""
        old, was = self.session, (self.running, self.speed)
        with self._flags:
            self.running, self.speed = False, 1.0
        try:
            self._load(scenario)
        except Exception:
            with self._flags:
                if (self.running, self.speed) == (False, 1.0):  # unless Play or a speed came meanwhile
                    self.running, self.speed = was
            raise
        old.close()
        return_memory()
        return self._snapshot

    def log_view(self) -> tuple[Simulation, float]:
        """What the downloads are built from, off this thread: a view of the run so far and
        the wall time spent stepping."""
        return self.sim.view(), self.session.wall_stepping

    # -- internals ---------------------------------------------------------------------
    def _load(self, scenario: Scenario) -> None:
        # The new Session first: if it cannot be built, the running one is left as it was
        # (a scenario that failed there once left the loop half-switched, every command a
        # 500 until another was loaded).
        keep = min(self.max_records, max(10, HISTORY_BYTES // record_bytes(scenario)))
        session = Session(scenario, live=True, max_records=keep)
        session.on_edit = self._edited
        with self._flags:  # an edit from another thread lands in the new Session, or is replaced
            self.session = session
        self._fresh_run()
        self.scenario_version = next(self._scenario_versions)
        self._apply_obstacles()

    def _fresh_run(self) -> None:
        """The loop's own part of a run started afresh (a load or Reset)."""
        self._planning = None  # an answer for the old simulation is never adopted
        self.finished = False
        """The run has reached the scenario's duration (and paused there once)."""
        self._step_t = np.array([0.0])
        self._step_state = self.sim.state[None].copy()
        self._history: dict[str, list] = {"t": [], "u": [], "track": [], "formation": [], "sdp_ms": []}
        self._paces.clear()
        self.error = None
        self._plans_seen, self._plan_adopted_at = 0, 0.0
        for waiting in getattr(self, "_steps_wanted", ()):
            waiting.cancel()  # a step asked of the old run is not taken in the new one
        self._steps_wanted: deque[Future[Snapshot]] = deque()
        """Steps asked for while paused that wait for the plan due first."""

    def _apply_obstacles(self) -> None:
        self.session.take_obstacles()
        self._obstacles_taken()

    def _obstacles_taken(self) -> None:
        """The simulation has new obstacles: a plan being made for the old ones is dropped,
        and, paused, the way is checked at once."""
        self._obstacle_version += 1  # a plan being made for the old obstacles is dropped
        if self.running:
            self._publish()  # the running loop asks for a plan at its next iteration, off this thread
            return
        # Paused: check the way at once, so that a plan shows as soon as it is made.
        if self.alive:
            self._plan_paused()
        else:  # no loop thread to keep free: a script driving the loop waits for the plan
            try:
                self.sim.regenerate_now()
            except Exception as exc:  # the next step tries again; say why meanwhile
                self.error = f"replanning failed at t = {self.sim.t:.2f} s: {exc!r}"
                traceback.print_exc()
            return_memory()
        self._publish()

    def _plan_paused(self) -> None:
        """Paused, a plan due now is asked of the planner's thread for this very sample
        (lead 0: the team is not moving meanwhile); `_adopt_when_in` takes it. Made inline
        here, a heavy set-up's plan held the loop, and every command, for up to its time limit."""
        need = self.sim.regeneration_due(0.0)
        if need is not None:
            self._planning = (need, self._planner.submit(solve_need, need), self._obstacle_version, time.monotonic())

    def _adopt_when_in(self) -> bool | None:
        """The plan being made, once it is in and its sample reached: adopted (True), or its
        failure said (the next sample asks again). False while it is due and not in; None
        when there is none, or it is for later, or for obstacles that have moved since."""
        if self._planning is None:
            return None
        need, fut, version, asked = self._planning
        if version != self._obstacle_version:
            self._planning = None  # asked about obstacles that have moved since
            return None
        if self.sim.t < need.requests[0].t0 - 1e-9:
            return None
        if not fut.done():
            return False
        self._planning = None
        try:
            plan = fut.result()
        except Exception as exc:  # the next sample asks again; say why meanwhile
            self.error = f"replanning failed at t = {self.sim.t:.2f} s: {exc!r}"
            return True
        if self.running:
            # Lead for the next time: the simulated time this answer took (wall latency at
            # this speed, queueing included), and a fifth more.
            latency = time.monotonic() - asked
            period = self.scenario.period
            self._lead_periods = int(np.clip(np.ceil(1.2 * latency * self.speed / period), 1, MAX_LEAD))
        self.sim.adopt(need, plan)
        return_memory()
        return True

    def _plan_ahead(self) -> bool:
        """Step 4 while running, without ever stopping the loop for a solve: Problem 3 is
        posed from where the team will be `lead` ahead on its reference, solved on the
        planner's thread while the team drives on, and the plan adopted at that sample (its
        start is then exactly the team's reference state). A conflict too near to wait for
        a plan makes the team brake at once; an answer for obstacles that have changed
        since is dropped. Returns False when the answer is due and not in yet: the
        simulated clock then waits for it (commands and the scene go on), so a plan is
        never adopted late; the lead, learnt from the latency, makes that rare at 1x."""
        sim = self.sim
        pending = self._planning is not None
        adopted = self._adopt_when_in()
        if adopted is not None:
            return adopted
        if pending and self._planning is not None:
            return True  # a plan for a later sample is being made
        # Paused (a Step), a plan is posed for this sample: nothing moves while it is made.
        lead = self._lead_periods * self.scenario.period if self.running else 0.0
        need = sim.regeneration_due(lead)
        if need is None:
            return True
        if sim.must_brake_before(need, lead):
            sim.brake()
            return True
        self._planning = (need, self._planner.submit(solve_need, need), self._obstacle_version, time.monotonic())
        return lead > 0.0  # paused, the step waits for the plan posed at its own sample

    def _step(self, plan_inline: bool = False) -> bool:
        """One period, unless the plan due now is not in yet (False)."""
        try:
            self._take_edits()  # before the look-ahead: a new obstacle is planned round from this step
            if plan_inline:
                self._planning = None
            elif not self._plan_ahead():
                return False  # the plan due now is not in yet: the simulated clock waits for it
            rec = self.session.step(plan=plan_inline)
        except Exception as exc:  # never let one bad step end the loop: pause and say why
            with self._flags:
                self.running = False
                self.error = f"step failed at t = {self.sim.t:.2f} s: {exc!r}"
            traceback.print_exc()
            self._publish()
            return True
        self._paces.append((time.monotonic(), self.sim.t))
        self._step_t = np.concatenate([[rec.t], rec.dense_t])
        self._step_state = np.concatenate([rec.state[None], rec.dense_state])
        h = self._history
        h["t"].append(rec.t)
        h["u"].append(rec.u)
        h["track"].append(np.linalg.norm(rec.state[:, :2] - rec.place[:, :2], axis=1))
        h["formation"].append(formation_error(rec.state[:, :2], rec.place[:, :2], self.scenario.formation.edges))
        h["sdp_ms"].append(1e3 * max((r.solve_time for r in rec.decision.results), default=0.0))
        for key in h:
            del h[key][:-HISTORY]
        self._publish()
        return True

    def _publish(self) -> Snapshot:
        with self._flags:  # a few ms: Play or a speed from another thread waits no longer
            return self._published()

    def _published(self) -> Snapshot:
        sim, run = self.sim, self.session
        t = sim.t
        look = np.arange(-10.0, 30.0, 0.25)
        ref = sim.reference.state(t + look)[:, :2]
        orig = sim.original_reference.state(t + look)[:, :2]
        plan = sim.active_plan
        plan_path = plan.dense_states[:, :2] if plan is not None and plan.t_end > t else np.zeros((0, 2))
        last = sim.records[-1] if sim.records else None
        all_events = sim.events
        replans, failures = replan_counts(all_events)
        events = all_events[-10:]
        h = self._history
        if sim.plans_made != self._plans_seen:
            self._plans_seen, self._plan_adopted_at = sim.plans_made, time.monotonic()
        self._snapshot = Snapshot(
            version=next(self._versions),
            scenario_version=self.scenario_version,
            scenario_name=self.scenario.name,
            t=t,
            running=self.running,
            speed=self.speed,
            state=sim.state.copy(),
            place=sim.places_ahead(t, 0)[0][0],
            weights=run.weights,
            obstacles=dict(self.obstacles),
            radii=self.scenario.radii,
            margin=self.scenario.planner.safety_margin,
            u_max=self.scenario.params.u_max_array,
            plans_made=sim.plans_made,
            fallback=last.decision.fallback.copy() if last else np.zeros(self.scenario.n_robots, bool),
            statuses=tuple(r.status for r in last.decision.results) if last else (),
            fallback_reasons=last.decision.reasons if last else (),
            sdp_ms=np.array([1e3 * r.solve_time for r in last.decision.results])
            if last and last.decision.results
            else np.zeros(len(last.u) if last else 0),
            controller=sim.scenario.controller.kind,
            decided_by=last.controller if last else sim.scenario.controller.kind,
            safety_interventions=run.safety_interventions,
            apart_interventions=run.apart_interventions,
            formation=sim.formation_history[-1][1:] if sim.formation_history else run.formation_choice,
            formation_places=sim.scenario.formation.places,
            team_notes=tuple(
                team_note(*args)
                for args in zip(
                    last.apart_intervention, last.apart_blocked_by, last.giving_way, last.rejoining, strict=True
                )
            )
            if last
            else (),
            finished=self.finished,
            collisions=tuple(collisions(run.collision_steps)),
            real_time_factor=t / run.wall_stepping if run.wall_stepping > 0 else float("nan"),
            achieved_speed=self._achieved_speed(),
            min_clearance=run.min_clearance.copy(),
            replans=replans,
            replan_failures=failures,
            events=events,
            drawing=Drawing(
                step_t=self._step_t,
                step_state=self._step_state,
                published=time.monotonic(),
                reference_path=ref,
                original_path=orig,
                plan_path=plan_path,
                history={
                    "t": np.array(h["t"]),
                    "u": np.array(h["u"]).reshape(-1, self.scenario.n_robots, 2),
                    "track": np.array(h["track"]).reshape(-1, self.scenario.n_robots),
                    "formation": np.array(h["formation"]),
                    "sdp_ms": np.array(h["sdp_ms"]),
                },
            ),
            error=self.error,
            plan_adopted_at=self._plan_adopted_at,
            planning=self._planning is not None,
            steps_wanted=len(self._steps_wanted),
        )
        return self._snapshot

    def _achieved_speed(self) -> float:
        paces = self._paces
        if not self.running or len(paces) < 3 or paces[-1][0] - paces[0][0] <= 0:
            return float("nan")
        return (paces[-1][1] - paces[0][1]) / (paces[-1][0] - paces[0][0])

    def _run(self) -> None:
        self._next_step = time.monotonic()
        while not self._stop.is_set():
            try:
                self._drain()
                if self.running and time.monotonic() >= self._next_step:
                    if not self._step():  # waiting for the plan due now: look again shortly
                        self._next_step = time.monotonic() + PLAN_POLL
                        continue
                    if not self.finished and self.sim.t >= self.scenario.duration - 1e-9:
                        # The scenario's end: pause there and say so; Play carries on past it.
                        with self._flags:
                            self.finished, self.running = True, False
                        self._publish()
                    period = self.scenario.period / self.speed
                    # Behind schedule (a slow replan): carry on from now, do not race to catch up.
                    self._next_step = max(self._next_step + period, time.monotonic() - period)
                elif not self.running:
                    self._paused_work()
            except Exception as exc:  # nothing ends the loop: say what happened and go on
                self.error = f"loop error at t = {self.sim.t:.2f} s: {exc!r}"
                traceback.print_exc()
                self._next_step = time.monotonic() + IDLE_WAIT

    def _paused_work(self) -> None:
        """Paused: a Step that waited for its plan is taken once the plan is in, and a plan
        asked for by an edit is adopted (and shown) as soon as it is in."""
        if self._steps_wanted:
            if self._step():
                self._steps_wanted.popleft().set_result(self._publish())
        elif self._adopt_when_in():
            self._publish()

    def _drain(self) -> None:
        """Run queued commands until the next step is due (or IDLE_WAIT has passed while
        paused), and no longer: a flood of commands never holds up stepping. The step time
        is read afresh after every command, so a change of speed or play applies at once."""
        idle_until = time.monotonic() + IDLE_WAIT
        while not self._stop.is_set():
            until = self._next_step if self.running else idle_until
            left = until - time.monotonic()
            try:
                fn, fut = self._commands.get(timeout=min(left, IDLE_WAIT)) if left > 0 else self._commands.get_nowait()
            except queue.Empty:
                if left <= 0:
                    return
                continue
            if fut.set_running_or_notify_cancel():
                try:
                    self._take_edits()  # a command sees the weights asked for before it
                    fut.set_result(fn())
                except Exception as exc:  # the caller gets it; the loop goes on
                    fut.set_exception(exc)
            if time.monotonic() >= (self._next_step if self.running else idle_until):
                return
