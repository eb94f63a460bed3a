"""`formation-sim export RUN --mp4/--gif`: the top-down view of a recorded run as a video,
for slides and papers, without a browser.

Frame k shows the run at t0 + k * speed / fps exactly (the recorded states interpolated
linearly between their 0.1 s samples), in a window that moves with the team. matplotlib
draws the frames; MP4 goes through ffmpeg from imageio-ffmpeg (a wheel that carries its own
ffmpeg, so nothing else is installed), GIF through Pillow.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation
from matplotlib.patches import Circle, Polygon

WINDOW = (32.0, 18.0)
"""m shown around the team's centre (16:9)."""
MAX_FRAMES = 20_000


def frame_times(rec: Mapping[str, Any], fps: int, speed: float) -> np.ndarray:
    """The simulated time of every frame: frame-exact, the last one at the run's end."""
    t0, t1 = float(rec["dense_t"][0]), float(rec["dense_t"][-1])
    n = int(np.floor((t1 - t0) * fps / speed)) + 1
    if n > MAX_FRAMES:
        raise ValueError(f"{n} frames at {fps} fps and {speed:g}x: at most {MAX_FRAMES}; raise --speed")
    return t0 + np.arange(n) * speed / fps


def poses_at(rec: Mapping[str, Any], times: np.ndarray) -> np.ndarray:
    """(F, Na, 3) x, y, heading at each time, interpolated between the recorded states."""
    t = np.asarray(rec["dense_t"], float)
    pose = np.asarray(rec["pose"], float)
    heading = np.unwrap(pose[:, :, 2], axis=0)
    out = np.empty((len(times), pose.shape[1], 3))
    for i in range(pose.shape[1]):
        out[:, i, 0] = np.interp(times, t, pose[:, i, 0])
        out[:, i, 1] = np.interp(times, t, pose[:, i, 1])
        out[:, i, 2] = np.interp(times, t, heading[:, i])
    return out


def write_video(rec: Mapping[str, Any], path: Path, kind: str, fps: int = 20, speed: float = 4.0) -> int:
    """Write the video; returns the number of frames."""
    times = frame_times(rec, fps, speed)
    poses = poses_at(rec, times)
    n = int(rec["n"])
    colours = [tuple(int(c) / 255 for c in s[4:-1].split(",")) for s in rec["colours"]]
    fig, ax = plt.subplots(figsize=(9.6, 5.4), dpi=100)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.09, top=0.93)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if len(rec["original"]):
        original = np.asarray(rec["original"], float)
        ax.plot(original[:, 0], original[:, 1], color="0.7", lw=1, label="original reference")
    (plan_line,) = ax.plot([], [], color="darkorange", lw=2.5, label="regenerated reference")
    trails = [ax.plot([], [], color=colours[i], lw=1.2)[0] for i in range(n)]
    bodies = [ax.add_patch(Circle((0, 0), rec["radius"][i], color=colours[i], zorder=3)) for i in range(n)]
    noses = [ax.plot([], [], color="black", lw=1.5, zorder=4)[0] for i in range(n)]
    obstacle_patches: list[tuple[Polygon, np.ndarray, np.ndarray]] = []
    """Per obstacle of the set shown: its patch, its corners when the set began, its velocity."""
    shown_set = [-1]
    set_times = np.array([s["t"] for s in rec["obstacles"]]) if rec["obstacles"] else np.zeros(0)
    plan_times = np.array([p["t"] for p in rec["plans"]])
    dense_t = np.asarray(rec["dense_t"], float)
    pose = np.asarray(rec["pose"], float)
    ax.legend(loc="upper right", fontsize=8)

    def draw(k: int) -> list:
        t = times[k]
        centre = poses[k, :, :2].mean(axis=0)
        ax.set_xlim(centre[0] - WINDOW[0] / 2, centre[0] + WINDOW[0] / 2)
        ax.set_ylim(centre[1] - WINDOW[1] / 2, centre[1] + WINDOW[1] / 2)
        ax.set_title(f"{rec['name']}: t = {t:.1f} s")
        s = int(np.searchsorted(set_times, t, side="right")) - 1
        if s != shown_set[0]:
            for patch, _, _ in obstacle_patches:
                patch.remove()
            obstacle_patches.clear()
            for ob in rec["obstacles"][s]["items"] if s >= 0 else []:
                corners = np.asarray(ob["poly"], float)
                patch = ax.add_patch(Polygon(corners, closed=True, color="0.35", alpha=0.8, zorder=2))
                obstacle_patches.append((patch, corners, np.asarray(ob["v"], float)))
            shown_set[0] = s
        for patch, corners, velocity in obstacle_patches:
            patch.set_xy(corners + velocity * (t - set_times[s]))
        p = int(np.searchsorted(plan_times, t, side="right")) - 1
        plan = np.asarray(rec["plans"][p]["xy"], float) if p >= 0 else np.zeros((0, 2))
        plan_line.set_data(plan[:, 0], plan[:, 1])
        upto = int(np.searchsorted(dense_t, t, side="right"))
        for i in range(n):
            x, y, phi = poses[k, i]
            trails[i].set_data(np.r_[pose[:upto, i, 0], x], np.r_[pose[:upto, i, 1], y])
            bodies[i].center = (x, y)
            r = rec["radius"][i]
            noses[i].set_data([x, x + 1.3 * r * np.cos(phi)], [y, y + 1.3 * r * np.sin(phi)])
        return [plan_line, *trails, *bodies, *noses, *(patch for patch, _, _ in obstacle_patches)]

    if kind == "mp4":
        import imageio_ffmpeg

        plt.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        writer: animation.AbstractMovieWriter = animation.FFMpegWriter(fps=fps, codec="libx264", bitrate=2000)
    elif kind == "gif":
        writer = animation.PillowWriter(fps=fps)
    else:
        raise ValueError(f"video kind {kind!r}: mp4 or gif")
    # Written whole or not at all: to a hidden file beside it (ffmpeg reads the format from
    # the suffix), renamed at the end.
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        with writer.saving(fig, str(partial), dpi=100):
            for k in range(len(times)):
                draw(k)
                writer.grab_frame()
        os.replace(partial, path)
    finally:
        plt.close(fig)
        partial.unlink(missing_ok=True)
    return len(times)
