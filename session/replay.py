"""A recorded run as one self-contained HTML page: the 3D scene, a timeline with markers,
the plots and the status at any sample, offline and with no solver (issue 14).

The same page serves `formation-sim replay DIR`, `formation-sim export DIR --html` and the
live page's "Download replay" (`GET /api/replay.html`). Everything is inside it: three.js
(r187, with its orbit controls) and uPlot from `session/replay_page/vendor/` (MIT; rebuilt by
scripts/vendor-js), and the recording as JSON, deflated and in base64, which the browser
inflates with its own DecompressionStream.
"""

from __future__ import annotations

import base64
import json
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from session.drawing import css_colour
from session.status import moment_lines, recorded_moments
from sim.avoidance import Action
from sim.log import formation_error
from sim.obstacles import Obstacle
from sim.sdp import WEIGHT_RANGES

PAGE = Path(__file__).parent / "replay_page"
TRAIL_STEP = 0.1
"""s between the drawn states: the log's substeps (0.05 s in the examples) thinned to what
the eye needs."""
DIGITS = 3
"""Decimals kept of positions (mm) and of every plotted value."""
MAX_EVENTS = 500
"""Markers kept on a timeline (the earliest): a run flickering in and out of the fallback
for hours would otherwise bury the page in them."""


class RecordingError(ValueError):
    """A log that cannot be replayed: the message says what is missing."""


MAX_LOG_BYTES = 2 << 30
"""What a log's arrays may hold in all (team50 for 2 h is about 0.3 GB)."""


def _check_sizes(log_file: Path) -> None:
    """Refuse, before reading, a log whose arrays say they hold more than their file does or
    than MAX_LOG_BYTES: a 3.9 MB file declaring a 4 GB array ended `export` in MemoryError."""
    total = 0
    with zipfile.ZipFile(log_file) as archive:
        for member in archive.infolist():
            with archive.open(member) as f:
                version = np.lib.format.read_magic(f)
                if version not in ((1, 0), (2, 0)):
                    raise ValueError(f"{member.filename}: .npy version {version} is not one numpy writes here")
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f)
            declared = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            total += declared
            if declared > member.file_size or total > MAX_LOG_BYTES:
                raise ValueError(f"{member.filename} declares {declared} bytes in {member.file_size}")


def load_run(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A `run` output directory (log.npz and summary.json), a sweep's run directory, or
    a log.npz on its own (as `/api/log.npz` downloads it)."""
    path = Path(path)
    log_file = path / "log.npz" if path.is_dir() else path
    if not log_file.is_file():
        raise RecordingError(f"{path}: no log.npz there (give a run's output directory or a log.npz)")
    try:
        _check_sizes(log_file)
        with np.load(log_file, allow_pickle=False) as data:
            log = {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"{log_file}: not a log this program wrote ({exc})") from exc
    summary_file = log_file.with_name("summary.json")
    summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    missing = [key for key in ("t", "state", "input", "reference", "dense_t", "dense_state") if key not in log]
    if missing:
        raise RecordingError(f"{log_file}: not a formation-sim log (missing {', '.join(missing)})")
    if len(log["t"]) == 0:
        raise RecordingError(f"{log_file}: the run has no steps yet")
    return log, summary


def _rounded(values: Any) -> list:
    """A float array as nested lists, rounded; NaN and infinities as None (JSON has neither)."""
    out = np.round(np.asarray(values, dtype=float), DIGITS)
    return out.tolist() if np.all(np.isfinite(out)) else np.where(np.isfinite(out), out, None).tolist()


def _events(log: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """The timeline's markers: replans and failed attempts, the first sample of each run of
    fallbacks, of safety interventions and of the team layer's, weight changes, obstacle moves
    and formation changes."""
    events = []
    for t, status, action, reason in zip(
        log.get("replan_t", []),
        log.get("replan_status", []),
        log.get("replan_action", []),
        log.get("replan_reason", []),
        strict=True,
    ):
        kind = "replan" if str(action) == Action.NEW_PLAN else "failed"
        events.append({"t": float(t), "kind": kind, "label": f"{reason}: {status} -> {action}"})
    t = log["t"]
    for key, kind, what in (
        ("fallback", "fallback", "fallback law"),
        ("safety_intervention", "safety", "safety brake"),
        ("apart_intervention", "safety", "held back from another robot"),
    ):
        if key not in log:
            continue
        any_now = np.asarray(log[key]).any(axis=1)
        starts = np.flatnonzero(any_now & ~np.r_[False, any_now[:-1]])
        for k in starts:
            robots = ", ".join(str(i + 1) for i in np.flatnonzero(log[key][k]))
            events.append({"t": float(t[k]), "kind": kind, "label": f"{what}: robot {robots}"})
    if "weights" in log and len(log["weights"]):
        w = np.asarray(log["weights"])
        for k in np.flatnonzero(np.any(w[1:] != w[:-1], axis=1)) + 1:
            changed = [
                f"{n} {w[k - 1, j]:g} -> {w[k, j]:g}" for j, n in enumerate(WEIGHT_RANGES) if w[k, j] != w[k - 1, j]
            ]
            events.append({"t": float(t[k]), "kind": "weights", "label": ", ".join(changed)})
    for ts in log.get("obstacle_t", [])[1:]:
        events.append({"t": float(ts), "kind": "obstacles", "label": "obstacles changed"})
    for ts, shape, spacing in zip(
        log.get("formation_t", []), log.get("formation_shape", []), log.get("formation_spacing", []), strict=True
    ):
        events.append({"t": float(ts), "kind": "weights", "label": f"formation: {shape}, {spacing:g} m"})
    return sorted(events, key=lambda e: e["t"])[:MAX_EVENTS]


def _obstacle_sets(log: Mapping[str, np.ndarray], summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Each set of obstacles with its start time, as polygons at that time plus a velocity."""
    if "obstacle_sets" in log:
        sets = [
            (float(t), json.loads(str(text))) for t, text in zip(log["obstacle_t"], log["obstacle_sets"], strict=True)
        ]
    else:  # an older log: the obstacles the summary has, throughout
        sets = [(0.0, summary.get("obstacles", []))]
    out = []
    for t0, items in sets:
        obstacles = [Obstacle.described(**item) for item in items]
        out.append(
            {
                "t": t0,
                "items": [
                    {"poly": _rounded(ob.finite_polygon(t0, 60.0)), "v": _rounded(ob.velocity)} for ob in obstacles
                ],
            }
        )
    return out


def recording(
    log: Mapping[str, np.ndarray], summary: Mapping[str, Any], name: str = "", status: bool = True
) -> dict[str, Any]:
    """What the page draws, JSON-able: states thinned to TRAIL_STEP, values rounded; with
    `status`, what its status says at every sample (the live timeline, whose scene says
    its own, goes without)."""
    t, state, place = log["t"], log["state"], log["reference"]
    n = state.shape[1]
    dense_t, dense = log["dense_t"], log["dense_state"]
    substep = float(np.median(np.diff(dense_t))) if len(dense_t) > 1 else TRAIL_STEP
    stride = max(1, round(TRAIL_STEP / max(substep, 1e-9)))
    keep = np.unique(np.r_[np.arange(0, len(dense_t), stride), len(dense_t) - 1])
    metrics = summary.get("metrics", {})
    radius = summary.get("robot_radius") or log.get("robot_radius", np.full(n, 0.3)).tolist()
    u_max = summary.get("u_max") or log.get("u_max", np.array([2.0, 1.0])).tolist()
    if "formation_edges" in log:
        edges = tuple((int(i), int(j)) for i, j in log["formation_edges"])
    else:  # an older log: summary.json's edges, which number robots from 1 as people do
        numbered = summary.get("formation", {}).get("edges") or [(1, j) for j in range(2, n + 1)]
        edges = tuple((i - 1, j - 1) for i, j in numbered)
    plans = []
    if len(log.get("plan_t", [])):
        for k in np.unique(log["plan_index"]):
            rows = log["plan_index"] == k
            plans.append({"t": float(log["plan_t"][rows][0]), "xy": _rounded(log["plan_state"][rows, :2])})
    sdp_ms = np.asarray(log.get("sdp_time", np.zeros((len(t), n)))) * 1e3
    return {
        "name": name or str(summary.get("scenario") or log.get("scenario_name", "")) or "a recorded run",
        "n": n,
        "period": float(summary.get("period", t[1] - t[0] if len(t) > 1 else 0.5)),
        "radius": [float(r) for r in radius],
        "colours": [css_colour(i) for i in range(n)],
        "u_max": [float(u) for u in u_max],
        "t": _rounded(t),
        "dense_t": _rounded(dense_t[keep]),
        "pose": _rounded(dense[keep][:, :, :3]),
        "place": _rounded(place[:, :, :2]),
        "original": _rounded(log["original_reference"][:, :2]) if "original_reference" in log else [],
        "plans": plans,
        "obstacles": _obstacle_sets(log, summary),
        "events": _events(log),
        "u": _rounded(log["input"]),
        "track": _rounded(np.linalg.norm(state[:, :, :2] - place[:, :, :2], axis=2)),
        "formation": _rounded(
            [formation_error(s[:, :2], p[:, :2], tuple(edges)) for s, p in zip(state, place, strict=True)]
        ),
        "sdp_ms": _rounded(sdp_ms),
        "status": recorded_status(log, summary) if status else {"lines": [], "at": [], "t": []},
        "whole_run": whole_run(metrics),
    }


def recorded_status(log: Mapping[str, np.ndarray], summary: Mapping[str, Any]) -> dict[str, list]:
    """The status before the first step and after every step, as the live views render it
    (`session.status`): each distinct line once ("lines"), each moment's lines as indices
    into them ("at") and the time it is shown from ("t": the start, then each step's end).
    Most lines stand for many steps, so a long run's status stays a fraction of its states."""
    table: dict[str, int] = {}
    moments = recorded_moments(log, summary)
    at = [[table.setdefault(line.words(), len(table)) for line in moment_lines(m)] for m in moments]
    return {"lines": list(table), "at": at, "t": [m.t for m in moments]}


def whole_run(metrics: Mapping[str, Any]) -> list[str]:
    """What the run came to, from its summary (none for a log on its own)."""
    lines = []
    if metrics.get("min_clearance") is not None:
        lines.append(
            f"whole run: least clearance {metrics['min_clearance']:.3f} m, max |u|/u_max "
            f"{metrics.get('max_input_ratio') or 0.0:.3f}, replans {metrics.get('replans') or 0}"
        )
    if metrics.get("min_separation") is not None:
        apart = metrics["min_separation"]
        contact = " (COLLISION between robots)" if apart < 0 else ""
        lines.append(f"whole run: least distance between two robots {apart:.3f} m{contact}")
    return lines


def page(rec: Mapping[str, Any]) -> str:
    """The page, with the libraries and the recording inside it."""
    packed = base64.b64encode(zlib.compress(json.dumps(rec, separators=(",", ":")).encode(), 9)).decode()
    vendor = PAGE / "vendor"
    html = (PAGE / "replay.html").read_text()
    # str.replace, not format: the page's CSS and JS are full of braces.
    for marker, text in (
        ("/*UPLOT_CSS*/", (vendor / "uPlot.min.css").read_text()),
        ("/*THREE_JS*/", _script_safe((vendor / "three-orbit.min.js").read_text())),
        ("/*UPLOT_JS*/", _script_safe((vendor / "uPlot.iife.min.js").read_text())),
    ):
        html = html.replace(marker, text, 1)
    # The data first: the title (from a scenario file) must not be able to stand in for its marker.
    html = html.replace("RECORDING_BASE64", packed, 1)
    return html.replace("RECORDING_TITLE", _html_text(str(rec["name"])))


def _script_safe(js: str) -> str:
    """A script inlined in HTML must not contain its own end tag."""
    return js.replace("</script", "<\\/script")


def _html_text(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
