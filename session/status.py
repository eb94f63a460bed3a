"""The status in words, one renderer for every view of a run (issue 24, item 2): a pure
function of a `Moment` (`moment_lines`), one moment of a run whether live (a loop's
snapshot, `moment_of`) or recorded (a log's samples, `recorded_moments`). The scene's panel
shows its lines as markdown (`status_text`), the page at / as text (`/api/state`'s
`status`), and the replay page as the recording's lines (`session.replay`)."""

from __future__ import annotations

import html
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from session.loop import Snapshot
from sim.avoidance import ReplanEvent
from sim.log import collisions, describe_collision, replan_counts, replan_events
from sim.sdp import WEIGHT_RANGES, Weights
from sim.separation import team_note
from sim.simulation import robot_separation

_MARKDOWN = re.compile(r"([\\`*_{}\[\]()#+\-.!|~\"'=:^$])")


def plain(text: object) -> str:
    """Any text as viser's markdown shows it literally: markdown's punctuation escaped, and
    HTML's (viser renders raw HTML: a scenario named `<iframe srcdoc=...>` once ran its
    script in the scene's page)."""
    return html.escape(_MARKDOWN.sub(r"\\\1", str(text)), quote=False).replace("\n", " ")


@dataclass(frozen=True)
class StatusLine:
    text: str
    lead: str = ""
    """Said first and in bold: a refusal, a collision, an error, the scenario's name."""

    def words(self) -> str:
        return f"{self.lead} {self.text}".strip()


@dataclass(frozen=True)
class Moment:
    """What the status says of one moment of a run, live or recorded."""

    name: str
    t: float
    weights: Weights | None
    """None: a log from before weights were logged."""
    controller: str
    """Who decides from now on (`[controller] kind`)."""
    decided_by: str
    """Who decided the last step (what the robots' lines are of)."""
    formation: tuple[str, float]
    collisions: tuple[dict, ...]
    """Every contact so far (`sim.log.collisions`)."""
    errors: tuple[float, float, float] | None
    """The last step's start time (s), and its formation error and worst robot's tracking
    error then (m): the errors its input was decided on. None before a step."""
    min_clearance: np.ndarray
    """Per robot, the least clearance so far (m; inf with no obstacle)."""
    replans: int
    replan_failures: int
    safety_interventions: int
    apart_interventions: int
    fallback: np.ndarray
    fallback_reasons: tuple[str, ...]
    sdp_ms: np.ndarray | None
    """Per robot, its SDP's time at the last step (ms); None where not shown (a recording)."""
    team_notes: tuple[str, ...]
    events: tuple[ReplanEvent, ...]
    """The latest replanning events."""


@dataclass(frozen=True)
class Live:
    """What only a run going on has: its flags, pace and errors."""

    running: bool
    finished: bool
    planning: bool
    steps_wanted: int
    speed: float
    achieved_speed: float
    real_time_factor: float
    rate: float | None
    """The scene's updates a second (None: no scene)."""
    error: str | None


def moment_lines(m: Moment, live: Live | None = None, refused: str = "") -> list[StatusLine]:
    """What runs, its time (and, live, its speeds), the weights and controller, contacts,
    errors, clearances, replans, each robot's input, the latest replanning events, errors;
    `refused`: a refusal to show on top."""
    lines = [StatusLine(refused, "Refused:")] if refused else []
    finished = live is not None and live.finished
    lines.append(StatusLine("(scenario finished: its duration; Play carries on)" if finished else "", m.name))
    if live is None:
        lines.append(StatusLine(f"t = {m.t:.1f} s"))
    else:
        lines.extend(_live_lines(m.t, live))
    if m.weights is not None:
        w = m.weights
        lines.append(StatusLine(f"weights q1 {w.q1:g}, q2 {w.q2:g}, q3 {w.q3:g}, r {w.r:g}, gamma {w.gamma:g}"))
    kind = "the paper's robust law" if m.controller == "paper" else "a baseline"
    lines.append(StatusLine(f"controller: {m.controller} ({kind})"))
    shape, spacing = m.formation
    lines.append(StatusLine(f"formation: {shape}" + ("" if shape == "scenario" else f", {spacing:g} m apart")))
    if m.collisions:
        lines.append(StatusLine(f"({len(m.collisions)}): {describe_collision(m.collisions[-1])}", "COLLISION"))
    if m.errors is not None:
        lines.append(
            StatusLine(
                f"errors at t = {m.errors[0]:.1f} s: formation {m.errors[1]:.3f} m, "
                f"tracking (worst robot) {m.errors[2]:.3f} m"
            )
        )
    clear = ", ".join(f"{i + 1}: {c:.2f}" if np.isfinite(c) else f"{i + 1}: -" for i, c in enumerate(m.min_clearance))
    lines.append(StatusLine(f"least clearance so far (m) {clear}"))
    lines.append(
        StatusLine(
            f"replans {m.replans}, failed attempts {m.replan_failures}; "
            f"safety filter braked {m.safety_interventions} robot-periods; "
            f"team layer held {m.apart_interventions} robot-periods back from another robot"
        )
    )
    paper = m.decided_by == "paper"  # the last step's, which these lines are of
    for i in range(len(m.fallback)):
        reason = m.fallback_reasons[i] if i < len(m.fallback_reasons) else ""
        state = f"fallback law: {reason}" if m.fallback[i] else "SDP solved" if paper else f"{m.decided_by} law"
        timing = f" ({m.sdp_ms[i]:.0f} ms)" if paper and m.sdp_ms is not None and i < len(m.sdp_ms) else ""
        note = m.team_notes[i] if i < len(m.team_notes) else ""
        lines.append(StatusLine(f"robot {i + 1}: {state}{timing}{'; ' + note if note else ''}"))
    for e in m.events[-3:]:
        lines.append(StatusLine(f"t = {e.t:.1f} s: {e.reason}: {e.status}, {e.action} ({1e3 * e.solve_time:.0f} ms)"))
    if live is not None and live.error:
        lines.append(StatusLine(live.error, "Error:"))
    return lines


def _live_lines(t: float, live: Live) -> list[StatusLine]:
    lines = [StatusLine(f"t = {t:.1f} s, {'running' if live.running else 'paused'}")]
    if live.planning and not live.running:
        wanted = f"; {live.steps_wanted} step(s) taken when it is in" if live.steps_wanted else ""
        lines.append(StatusLine(f"planning a way round the obstacles{wanted}"))
    speed = f"speed asked {live.speed:g}x"
    if np.isfinite(live.achieved_speed):
        speed += f", achieved {live.achieved_speed:.2g}x"
        if live.achieved_speed < 0.8 * live.speed:
            lines.append(StatusLine(speed, "this machine cannot keep up:"))
            speed = ""
    if speed:
        lines.append(StatusLine(speed))
    if np.isfinite(live.real_time_factor):
        lines.append(
            StatusLine(
                f"real-time factor {live.real_time_factor:.1f}x (simulated s per s of computing: "
                "the fastest this machine could run it)"
            )
        )
    else:
        lines.append(StatusLine("real-time factor: not stepped yet"))
    if live.rate is not None:
        lines.append(StatusLine(f"scene {live.rate:.0f} updates/s"))
    return lines


def moment_of(snap: Snapshot) -> Moment:
    """The loop's snapshot as a Moment."""
    h = snap.drawing.history
    n = len(snap.sdp_ms)
    return Moment(
        name=snap.scenario_name,
        t=snap.t,
        weights=snap.weights,
        controller=snap.controller,
        decided_by=snap.decided_by,
        formation=snap.formation,
        collisions=snap.collisions,
        errors=(float(h["t"][-1]), float(h["formation"][-1]), float(h["track"][-1].max())) if len(h["t"]) else None,
        min_clearance=snap.min_clearance,
        replans=snap.replans,
        replan_failures=snap.replan_failures,
        safety_interventions=snap.safety_interventions,
        apart_interventions=snap.apart_interventions,
        fallback=np.asarray(snap.fallback[:n], bool),
        fallback_reasons=snap.fallback_reasons,
        sdp_ms=snap.sdp_ms,
        team_notes=snap.team_notes,
        events=snap.events,
    )


def status_lines(snap: Snapshot, t_shown: float, rate: float | None, refused: str = "") -> list[StatusLine]:
    """A live view's status: `moment_lines` of the snapshot at the time shown (the timeline
    may show an earlier one), with the loop's flags and pace; `rate`: the scene's updates a
    second (None: no scene)."""
    live = Live(
        running=snap.running,
        finished=snap.finished,
        planning=snap.planning,
        steps_wanted=snap.steps_wanted,
        speed=snap.speed,
        achieved_speed=snap.achieved_speed,
        real_time_factor=snap.real_time_factor,
        rate=rate,
        error=snap.error,
    )
    return moment_lines(replace(moment_of(snap), t=t_shown), live, refused)


@dataclass(frozen=True)
class _LoggedStep:
    """A step of a log as `sim.log.collisions` reads a StepRecord."""

    t: float
    clearance: np.ndarray
    robot_overlaps: tuple[tuple[int, int, float], ...]
    dense_t: np.ndarray


def recorded_moments(log: Mapping[str, np.ndarray], summary: Mapping[str, Any]) -> list[Moment]:
    """The Moments a live view showed of a log's run (`sim.log.log_arrays`): before its first
    step, then after each step, at the step's end (as the live status's time is) with the
    totals counted up to it. An older log's missing fields leave their lines out (or say
    nothing happened)."""
    t, state, place = log["t"], log["state"], log["reference"]
    k_steps, n = len(t), state.shape[1]

    def field(key: str, blank: Any, dtype: Any = None) -> np.ndarray:
        return np.asarray(log[key]) if key in log else np.full((k_steps, n), blank, dtype=dtype)

    name = str(summary.get("scenario") or log.get("scenario_name", "")) or "a recorded run"
    edges = tuple((int(i), int(j)) for i, j in log.get("formation_edges", [(0, j) for j in range(1, n)]))
    radii = np.asarray(log.get("robot_radius", np.full(n, 0.3)), float)
    clearance = field("clearance", np.inf, float)
    separation = field("separation", np.inf, float)
    safety, apart = field("safety_intervention", False, bool), field("apart_intervention", False, bool)
    fallback, reasons = field("fallback", False, bool), field("sdp_reason", "", str)
    blocked, giving, rejoining = (
        field("apart_blocked_by", -1, int),
        field("giving_way", -1, int),
        field("rejoining", False, bool),
    )
    controller = np.asarray(log.get("controller", np.full(k_steps, "paper")))
    weights = np.asarray(log["weights"]) if "weights" in log and len(log["weights"]) == k_steps else None
    events = replan_events(log)
    formation_changes = list(
        zip(log.get("formation_t", []), log.get("formation_shape", []), log.get("formation_spacing", []), strict=True)
    )
    substeps = max(1, (len(log["dense_t"]) - 1) // max(k_steps, 1))
    off = state[:, :, :2] - place[:, :, :2]  # `sim.log.formation_error`, every sample at once
    i, j = np.array(edges, dtype=int).reshape(-1, 2).T
    formation = np.linalg.norm(off[:, i] - off[:, j], axis=2).max(axis=1, initial=0.0)
    tracking = np.linalg.norm(off, axis=2).max(axis=1)
    safety_so_far, apart_so_far = np.cumsum(safety.sum(axis=1)), np.cumsum(apart.sum(axis=1))

    def weights_at(k: int) -> Weights | None:
        return None if weights is None else Weights(**dict(zip(WEIGHT_RANGES, map(float, weights[k]), strict=True)))

    def events_by(time: float) -> list[ReplanEvent]:
        return [e for e in events if e.t <= time + 1e-9]

    def shape_by(time: float) -> tuple[str, float]:
        shapes = [(str(s), float(d)) for ts, s, d in formation_changes if ts <= time + 1e-9]
        return shapes[-1] if shapes else ("scenario", 0.0)

    steps: list[_LoggedStep] = []
    least = np.full(n, np.inf)
    first = events_by(t[0])  # a plan made, paused, before the first step
    replans, failures = replan_counts(first)
    moments = [  # before the first step: what the live status says of a run not stepped yet
        Moment(
            name=name,
            t=float(t[0]),
            weights=weights_at(0),
            controller=str(controller[0]),
            decided_by=str(controller[0]),
            formation=shape_by(t[0]),
            collisions=(),
            errors=None,
            min_clearance=least.copy(),
            replans=replans,
            replan_failures=failures,
            safety_interventions=0,
            apart_interventions=0,
            fallback=np.zeros(0, bool),
            fallback_reasons=(),
            sdp_ms=None,
            team_notes=(),
            events=tuple(first[-3:]),
        )
    ]
    for k in range(k_steps):
        dense = slice(k * substeps + 1, (k + 1) * substeps + 1)
        overlaps: tuple[tuple[int, int, float], ...] = ()
        if np.any(separation[k] < 0.0):
            overlaps = robot_separation(log["dense_state"][k * substeps : (k + 1) * substeps + 1, :, :2], radii)[1]
        if overlaps or np.any(clearance[k] < 0.0):
            steps.append(_LoggedStep(float(t[k]), clearance[k], overlaps, np.asarray(log["dense_t"][dense])))
        least = np.minimum(least, clearance[k])
        seen = events_by(t[k])
        replans, failures = replan_counts(seen)
        moments.append(
            Moment(
                name=name,
                t=float(log["dense_t"][(k + 1) * substeps]),  # the step's end
                weights=weights_at(k),
                controller=str(controller[k]),
                decided_by=str(controller[k]),
                formation=shape_by(t[k]),
                collisions=tuple(collisions(steps)),
                errors=(float(t[k]), float(formation[k]), float(tracking[k])),
                min_clearance=least.copy(),
                replans=replans,
                replan_failures=failures,
                safety_interventions=int(safety_so_far[k]),
                apart_interventions=int(apart_so_far[k]),
                fallback=fallback[k],
                fallback_reasons=tuple(str(r) for r in reasons[k]),
                sdp_ms=None,
                team_notes=tuple(
                    team_note(*a) for a in zip(apart[k], blocked[k], giving[k], rejoining[k], strict=True)
                ),
                events=tuple(seen[-3:]),
            )
        )
    return moments


def status_text(snap: Snapshot, t_shown: float, rate: float | None, refused: str = "") -> str:
    """`status_lines` as the scene's markdown: every text escaped (`plain`), the leads bold."""
    return "\n".join(
        (f"**{plain(line.lead)}** " if line.lead else "") + plain(line.text) + "  "
        for line in status_lines(snap, t_shown, rate or 0.0, refused)
    ).rstrip()
