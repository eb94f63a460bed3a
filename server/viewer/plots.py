"""The plots' panel of the scene: torques against their limits, errors, SDP times, over
seconds (viser's uPlot), in a panel of its own beside the 3D view."""

from __future__ import annotations

import numpy as np
import viser
import viser.uplot as uplot

from session.drawing import css_colour
from session.loop import Snapshot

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
