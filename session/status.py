"""The status in words, one renderer for every live view: a pure function of the loop's
snapshot as lines (`status_lines`), which the scene's panel shows as markdown
(`status_text`) and the page at / as text (`/api/state`'s `status`)."""

from __future__ import annotations

import html
import re
from dataclasses import dataclass

import numpy as np

from session.loop import Snapshot
from sim.log import describe_collision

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


def status_lines(snap: Snapshot, t_shown: float, rate: float | None, refused: str = "") -> list[StatusLine]:
    """What runs, its time and speeds, the weights and controller, errors, clearances,
    replans, each robot's input, the latest replanning events; `refused`: a refusal to show
    on top; `rate`: the scene's updates a second (None: no scene)."""
    lines = [StatusLine(refused, "Refused:")] if refused else []
    lines.append(
        StatusLine("(scenario finished: its duration; Play carries on)" if snap.finished else "", snap.scenario_name)
    )
    lines.append(StatusLine(f"t = {t_shown:.1f} s, {'running' if snap.running else 'paused'}"))
    if snap.planning and not snap.running:
        wanted = f"; {snap.steps_wanted} step(s) taken when it is in" if snap.steps_wanted else ""
        lines.append(StatusLine(f"planning a way round the obstacles{wanted}"))
    speed = f"speed asked {snap.speed:g}x"
    if np.isfinite(snap.achieved_speed):
        speed += f", achieved {snap.achieved_speed:.2g}x"
        if snap.achieved_speed < 0.8 * snap.speed:
            lines.append(StatusLine(speed, "this machine cannot keep up:"))
            speed = ""
    if speed:
        lines.append(StatusLine(speed))
    if np.isfinite(snap.real_time_factor):
        lines.append(
            StatusLine(
                f"real-time factor {snap.real_time_factor:.1f}x (simulated s per s of computing: "
                "the fastest this machine could run it)"
            )
        )
    else:
        lines.append(StatusLine("real-time factor: not stepped yet"))
    if rate is not None:
        lines.append(StatusLine(f"scene {rate:.0f} updates/s"))
    w = snap.weights
    lines.append(StatusLine(f"weights q1 {w.q1:g}, q2 {w.q2:g}, q3 {w.q3:g}, r {w.r:g}, gamma {w.gamma:g}"))
    kind = "the paper's robust law" if snap.controller == "paper" else "a baseline"
    lines.append(StatusLine(f"controller: {snap.controller} ({kind})"))
    shape, spacing = snap.formation
    lines.append(StatusLine(f"formation: {shape}" + ("" if shape == "scenario" else f", {spacing:g} m apart")))
    if snap.collisions:
        c = snap.collisions[-1]
        lines.append(StatusLine(f"({len(snap.collisions)}): {describe_collision(c)}", "COLLISION"))
    h = snap.drawing.history
    if len(h["t"]):
        formation, track = h["formation"][-1], h["track"][-1].max()
        lines.append(StatusLine(f"errors now: formation {formation:.3f} m, tracking (worst robot) {track:.3f} m"))
    clear = ", ".join(
        f"{i + 1}: {c:.2f}" if np.isfinite(c) else f"{i + 1}: -" for i, c in enumerate(snap.min_clearance)
    )
    lines.append(StatusLine(f"least clearance so far (m) {clear}"))
    lines.append(
        StatusLine(
            f"replans {snap.replans}, failed attempts {snap.replan_failures}; "
            f"safety filter braked {snap.safety_interventions} robot-periods; "
            f"team layer held {snap.apart_interventions} robot-periods back from another robot"
        )
    )
    paper = snap.decided_by == "paper"  # the last step's, which these lines are of
    for i in range(len(snap.sdp_ms)):
        fell = i < len(snap.fallback) and snap.fallback[i]
        reason = snap.fallback_reasons[i] if i < len(snap.fallback_reasons) else ""
        state = f"fallback law: {reason}" if fell else "SDP solved" if paper else f"{snap.decided_by} law"
        timing = f" ({snap.sdp_ms[i]:.0f} ms)" if paper else ""
        note = snap.team_notes[i] if i < len(snap.team_notes) else ""
        lines.append(StatusLine(f"robot {i + 1}: {state}{timing}{'; ' + note if note else ''}"))
    for e in snap.events[-3:]:
        lines.append(StatusLine(f"t = {e.t:.1f} s: {e.reason}: {e.status}, {e.action} ({1e3 * e.solve_time:.0f} ms)"))
    if snap.error:
        lines.append(StatusLine(snap.error, "Error:"))
    return lines


def status_text(snap: Snapshot, t_shown: float, rate: float | None, refused: str = "") -> str:
    """`status_lines` as the scene's markdown: every text escaped (`plain`), the leads bold."""
    return "\n".join(
        (f"**{plain(line.lead)}** " if line.lead else "") + plain(line.text) + "  "
        for line in status_lines(snap, t_shown, rate or 0.0, refused)
    ).rstrip()
