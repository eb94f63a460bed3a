"""The scene's status text: a pure function of the loop's snapshot."""

from __future__ import annotations

import html
import re

import numpy as np

from session.loop import Snapshot
from sim.log import describe_collision

_MARKDOWN = re.compile(r"([\\`*_{}\[\]()#+\-.!|~\"'=:^$])")


def plain(text: object) -> str:
    """Any text as viser's markdown shows it literally: markdown's punctuation escaped, and
    HTML's (viser renders raw HTML: a scenario named `<iframe srcdoc=...>` once ran its
    script in the scene's page)."""
    return html.escape(_MARKDOWN.sub(r"\\\1", str(text)), quote=False).replace("\n", " ")


def status_text(snap: Snapshot, t_shown: float, rate: float | None, refused: str = "") -> str:
    """The status as markdown: what runs, its time and speeds, errors, clearances, replans,
    each robot's SDP, the latest replanning events; `refused`: a refusal to show on top."""
    notice = [f"**Refused:** {plain(refused)}  "] if refused else []
    lines = [*notice, f"**{plain(snap.scenario_name)}**  "]
    if snap.finished:
        lines.append("**scenario finished** (its duration); Play carries on  ")
    lines.append(f"t = {t_shown:.1f} s, {'running' if snap.running else 'paused'}  ")
    if snap.planning and not snap.running:
        wanted = f"; {snap.steps_wanted} step(s) taken when it is in" if snap.steps_wanted else ""
        lines.append(f"planning a way round the obstacles{wanted}  ")
    speed = f"speed asked {snap.speed:g}x"
    if np.isfinite(snap.achieved_speed):
        speed += f", achieved {snap.achieved_speed:.2g}x"
        if snap.achieved_speed < 0.8 * snap.speed:
            speed += " (**this machine cannot keep up**)"
    lines.append(speed + "  ")
    if np.isfinite(snap.real_time_factor):
        lines.append(
            f"real-time factor {snap.real_time_factor:.1f}x (simulated s per s of computing: "
            "the fastest this machine could run it)  "
        )
    else:
        lines.append("real-time factor: not stepped yet  ")
    lines.append(f"scene {rate or 0:.0f} updates/s  ")
    lines.append(
        f"controller: {plain(snap.controller)}"
        + (" (the paper's robust law)  " if snap.controller == "paper" else " (a baseline)  ")
    )
    shape, spacing = snap.formation
    lines.append(f"formation: {plain(shape)}" + ("" if shape == "scenario" else f", {spacing:g} m apart") + "  ")
    if snap.collisions:
        c = snap.collisions[-1]
        lines.append(f"**COLLISION** ({len(snap.collisions)}): {plain(describe_collision(c))}  ")
    h = snap.drawing.history
    if len(h["t"]):
        formation, track = h["formation"][-1], h["track"][-1].max()
        lines.append(f"errors now: formation {formation:.3f} m, tracking (worst robot) {track:.3f} m  ")
    clear = ", ".join(
        f"{i + 1}: {c:.2f}" if np.isfinite(c) else f"{i + 1}: -" for i, c in enumerate(snap.min_clearance)
    )
    lines.append(f"least clearance so far (m) {clear}  ")
    lines.append(
        f"replans {snap.replans}, failed attempts {snap.replan_failures}; "
        f"safety filter braked {snap.safety_interventions} robot-periods; "
        f"team layer held {snap.apart_interventions} robot-periods back from another robot  "
    )
    for i in range(len(snap.sdp_ms)):
        fell = i < len(snap.fallback) and snap.fallback[i]
        reason = snap.fallback_reasons[i] if i < len(snap.fallback_reasons) else ""
        paper = snap.controller == "paper"
        state = f"fallback law: {plain(reason)}" if fell else "SDP solved" if paper else f"{plain(snap.controller)} law"
        timing = f" ({snap.sdp_ms[i]:.0f} ms)" if paper else ""
        note = snap.team_notes[i] if i < len(snap.team_notes) else ""
        lines.append(f"robot {i + 1}: {state}{timing}{'; ' + plain(note) if note else ''}  ")
    for e in snap.events[-3:]:
        what = plain(f"{e.reason}: {e.status}, {e.action}")
        lines.append(f"t = {e.t:.1f} s: {what} ({1e3 * e.solve_time:.0f} ms)  ")
    if snap.error:
        lines.append(f"**Error:** {plain(snap.error)}")
    return "\n".join(lines)
