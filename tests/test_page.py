"""Issue 23, without a browser: the numbers typed in the page's boxes, the camera poses
the scene's views use, and where a jump to an event goes."""

import math

import numpy as np
import pytest
import viser.transforms as tf

from server.camera import (
    TOP_DOWN,
    SentView,
    at_viser_default,
    believed_offset,
    fitted_pose,
    initial_scale,
    translated_pose,
)
from server.viewer import event_time, plan_at
from session.rules import RuleError, typed_number


@pytest.mark.parametrize(
    ("text", "value"),
    [("1e3", 1000.0), ("2.5e1", 25.0), ("0.001", 0.001), ("1e-3", 0.001), (" 7 ", 7.0), (".5", 0.5), ("-2", -2.0)],
)
def test_a_box_takes_any_number_a_person_types(text, value):
    """The page's number box read `1e3` as 13 and `2.5e1` as 2.51, and refused `1e-3` as -13."""
    assert typed_number(text, "gamma") == value


@pytest.mark.parametrize(
    ("text", "words"),
    [("0,5", "comma"), ("abc", "not a number"), ("", "not a number"), ("nan", "finite"), ("-inf", "finite")],
)
def test_a_box_refuses_what_is_not_a_number_in_words(text, words):
    """`0,5` once became 5 and `abc` left the box empty, silently."""
    with pytest.raises(RuleError, match=words):
        typed_number(text, "gamma")


def look(position: np.ndarray, look_at: np.ndarray, point: np.ndarray, fov: float, aspect: float) -> tuple:
    """Where a world point lands on an image (-1..1 across each way) of a camera at position
    looking at look_at with +z up, by an independent pinhole model."""
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # straight down
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = point - position
    depth = rel @ forward
    half_v = math.tan(fov / 2)
    return (rel @ right) / depth / (half_v * aspect), (rel @ up) / depth / half_v


@pytest.mark.parametrize("aspect", [0.5, 0.8, 1.6, 2.4])
@pytest.mark.parametrize("direction", [np.array([14.0, 12.0, -12.0]), TOP_DOWN, np.array([1.0, 0.0, -0.3])])
def test_a_fit_shows_every_point_whatever_the_canvas_shape(aspect, direction):
    """Fit team measured the vertical field of view only: on a canvas narrower than tall two
    robots of three were off the sides."""
    rng = np.random.default_rng(3)
    points = rng.uniform(-8.0, 8.0, (30, 2)) + np.array([-40.0, 5.0])
    fov = math.radians(75.0)
    position, look_at = fitted_pose(points, direction, fov, aspect)
    assert np.allclose(look_at[:2], 0.5 * (points.min(axis=0) + points.max(axis=0)))
    for p in points:
        x, y = look(position, look_at, np.r_[p, 0.0], fov, aspect)
        assert abs(x) < 1.0 and abs(y) < 1.0, (p, x, y)


def test_a_fit_of_the_vertical_field_alone_would_lose_points_on_a_narrow_canvas():
    """The check above can fail: the vertical field's distance loses points at aspect 0.3."""
    points = np.array([[-10.0, 0.0], [10.0, 0.0]])
    fov, aspect = math.radians(75.0), 0.3
    position, look_at = fitted_pose(points, np.array([0.0, 0.02, -1.0]), fov, 10.0)  # as if the canvas were wide
    xs = [look(position, look_at, np.r_[p, 0.0], fov, aspect)[0] for p in points]
    assert max(abs(x) for x in xs) > 1.0


def test_the_follow_translates_absolutely_so_a_stale_report_does_not_lose_the_team():
    """The follow added the team's motion to each camera report; reports lag what was sent,
    so some motion was lost every time and the team drifted under the panel (issue 23).
    The pose is now computed from where the team is: a stale report gives the same pose."""
    position, look_at = np.array([-54.0, -12.0, 12.0]), np.array([-40.0, 0.0, 0.0])
    team = np.array([-30.0, 2.0])
    new_position, new_look_at = translated_pose(position, look_at, team)
    assert np.allclose(new_look_at, [-30.0, 2.0, 0.0])
    assert np.allclose(new_position - new_look_at, position - look_at)  # not turned, not zoomed
    again = translated_pose(position + np.array([1.0, 0.0, 0.0]), look_at + np.array([1.0, 0.0, 0.0]), team)
    assert np.allclose(again[0], new_position) and np.allclose(again[1], new_look_at)

    # The old rule, fed a report one step late, loses the team: the new one does not.
    old_sent, new_sent = [look_at.copy()], [look_at.copy()]
    previous_team = look_at[:2].copy()
    for k in range(1, 41):
        team = look_at[:2] + np.array([0.5 * k, 0.0])
        report = old_sent[-2] if len(old_sent) > 1 else old_sent[-1]  # the pose before the last one sent
        old_sent.append(report + np.r_[team - previous_team, 0.0])
        previous_team = team
        report = new_sent[-2] if len(new_sent) > 1 else new_sent[-1]
        new_sent.append(translated_pose(position - look_at + report, report, team)[1])
    assert np.linalg.norm(old_sent[-1][:2] - team) > 5.0
    assert np.allclose(new_sent[-1][:2], team)


class _Camera:
    """A page's camera as the scene sees it: the last report, and the poses sent to it."""

    def __init__(self, position):
        self.reported, self.sent = np.asarray(position, float), []

    @property
    def position(self):
        return self.reported

    @position.setter
    def position(self, value):
        self.sent.append(("position", np.asarray(value)))

    @property
    def look_at(self):
        return np.zeros(3)

    @look_at.setter
    def look_at(self, value):
        self.sent.append(("look_at", np.asarray(value)))


class _Client:
    client_id = 7

    def __init__(self, position):
        self.camera = _Camera(position)

    def atomic(self):
        import contextlib

        return contextlib.nullcontext()


def test_a_new_tab_is_put_on_the_team_again_while_it_shows_the_default(monkeypatch):
    """A pose sent to a page before it could take it was lost, and the tab was never put
    on the team again (its camera stayed at viser's default); a report of the default just
    after the put is a late echo, not a lost pose; a user's own view is never overwritten."""
    import server.viewer
    from server.camera import ECHO_WINDOW
    from server.viewer import SceneView

    now = [100.0]
    monkeypatch.setattr(server.viewer.time, "monotonic", lambda: now[0])
    view = SceneView.__new__(SceneView)  # _open needs only where the team is
    view._team_centre, view._initial_scale, view._sent = np.array([-40.0, 2.0]), 1.0, {}
    page = _Client([3.0, -3.0, 3.0])  # viser's default, through the +z up direction
    view._open([page])
    now[0] += 0.5
    view._open([page])  # the default reported again at once: an echo from before the put
    now[0] += ECHO_WINDOW
    view._open([page])  # still the default: the pose was lost, and is put again
    looks = [v for key, v in page.camera.sent if key == "look_at"]
    assert len(looks) == 2 and all(np.allclose(v, [-40.0, 2.0, 0.0]) for v in looks)
    view._sent = {}
    user = _Client([-50.0, -5.0, 7.0])  # a tab moved by its user (or put already)
    view._open([user])
    assert user.camera.sent == []
    assert at_viser_default([3.0, 3.0, 3.0]) and at_viser_default([-3.0, 3.0, 3.0])
    assert not at_viser_default([3.0, 3.0, 3.5]) and not at_viser_default(view._initial_pose()[0])


def test_a_late_report_of_the_old_view_does_not_turn_a_preset_back():
    """Reports lag what is sent: right after Top-down, the tab still reports the view it
    had, and the follow, translating that report, turned the view back (52.7 degrees).
    A user's own new view is taken as reported."""
    old, top = np.array([-14.0, -12.0, 12.0]), np.array([0.0, -0.5, 25.0])
    sent = SentView(offset=top, before=old, at=0.0)
    assert np.allclose(believed_offset(old, sent), top)  # the echo: the preset stands
    assert np.allclose(believed_offset(top, sent), top)
    orbited = np.array([5.0, -9.0, 14.0])
    assert np.allclose(believed_offset(orbited, sent), orbited)
    assert np.allclose(believed_offset(old, None), old)  # nothing put: the report is the view


def test_a_page_opens_far_enough_for_a_wide_team():
    assert initial_scale(np.array([[0.0, 0.0], [2.0, 1.0], [-1.0, -2.0]])) == 1.0
    assert initial_scale(np.array([[0.0, 0.0], [40.0, 10.0]])) > 3.0


def test_a_jump_to_a_replan_goes_where_its_plan_is_in_use():
    """Live, a replan is asked for ahead and adopted later: the jump to its event (the time
    it was asked for) showed no plan at all."""
    rec = {
        "plans": [{"t": 12.0, "xy": [[0.0, 0.0], [1.0, 0.0]]}, {"t": 37.0, "xy": [[5.0, 0.0], [20.0, 1.0]]}],
    }
    event = {"t": 36.5, "kind": "replan", "label": "obstacle ahead: optimal -> new plan"}
    assert np.allclose(plan_at(rec, event["t"]), rec["plans"][0]["xy"])  # the old plan, not this one
    t = event_time(rec, event)
    assert t == 37.0
    assert np.allclose(plan_at(rec, t), rec["plans"][1]["xy"])
    assert event_time(rec, {"t": 36.5, "kind": "weights", "label": "gamma"}) == 36.5
    assert event_time({"plans": []}, event) == 36.5


def test_projection_helper_agrees_with_viser_camera_convention():
    """The pinhole model above against viser's own: the camera frame is OpenCV's (+z ahead,
    +y down); a point ahead and to the right lands right of the middle in both."""
    position, look_at = np.array([0.0, -10.0, 5.0]), np.array([0.0, 0.0, 0.0])
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    wxyz = tf.SO3.from_matrix(np.stack([right, down, forward], axis=1)).wxyz
    point = np.array([2.0, 0.0, 0.0])
    pc = tf.SO3(wxyz).as_matrix().T @ (point - position)
    x, _ = look(position, look_at, point, math.radians(60), 1.0)
    assert pc[0] > 0 and x > 0


def test_the_workable_band_finds_where_a_known_set_holds():
    from sim.bands import workable_band

    calls = []

    def solves(v: float) -> bool:
        calls.append(v)
        return 0.3 <= v <= 40.0

    band = workable_band(solves, 1.2, 1e-3, 1e3)
    assert len(calls) <= 20  # 14 grid points and 3 bisections at each end
    assert band is not None and band.holds_now
    assert 0.3 <= band.lo <= 0.3 * 1.16 and 40.0 / 1.16 <= band.hi <= 40.0
    outside = workable_band(solves, 500.0, 1e-3, 1e3)
    assert outside is not None and not outside.holds_now and 40.0 / 1.16 <= outside.hi <= 40.0
    assert workable_band(lambda v: False, 1.0, 1e-3, 1e3) is None
    whole = workable_band(lambda v: True, 1.0, 1e-3, 1e3)
    assert whole is not None and (whole.lo, whole.hi) == (1e-3, 1e3)


@pytest.mark.slow
def test_the_band_of_gamma_is_where_the_sdps_really_solve(example1):
    """Issue 23: nothing showed where a weight tips every robot onto the fallback law. The
    band's ends are checked against the controller's own decision (its fallback flags):
    inside, no robot falls back; past either end by more than the refinement, one does."""
    from dataclasses import replace

    from sim.controller import shifted_error
    from sim.simulation import Simulation

    with Simulation(example1) as sim:
        sim.run(5.0)
        places, u_place = sim.places_ahead(sim.t, example1.controller.lookahead)
        e_tilde = shifted_error(sim.state, places[0])

        def falls_back(**w: float) -> bool:
            return bool(sim.controller.decide(e_tilde, places, u_place[0], replace(sim.weights, **w)).fallback.any())

        for name in ("gamma", "q1"):
            band = sim.weight_band(name)
            assert band is not None and band.holds_now
            assert not falls_back(**{name: band.lo}) and not falls_back(**{name: band.hi})
            if band.lo > 1e-3:
                assert falls_back(**{name: band.lo / 1.2})
            if band.hi < 1e3:
                assert falls_back(**{name: band.hi * 1.2})
