"""Reference trajectories xi_d(t) = [x_d, y_d, phi_d, v_d, omega_d] and their rates.

A reference gives the state, the rates [v_d', omega_d'] and their derivatives
[v_d'', omega_d''] at any times; the nominal feedforward torque is
u_d = [v_d' / beta1, omega_d' / beta2] (docs/method.md 2). The team follows one reference (the
leader's); each robot's own desired state is its formation place, `place_states`, computed
from the reference's state and derivatives at the same instant (never by differences
across time, which straddle the junctions of a regenerated reference). Any object with
these three methods can be swapped in at run time: the trajectory planner does so with
its regenerated references.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from scipy.interpolate import CubicSpline


class Reference(Protocol):
    def state(self, t: np.ndarray) -> np.ndarray:
        """xi_d at times t (...,) -> (..., 5)."""
        ...

    def rates(self, t: np.ndarray) -> np.ndarray:
        """[v_d', omega_d'] at times t (...,) -> (..., 2)."""
        ...

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        """[v_d'', omega_d''] at times t (...,) -> (..., 2)."""
        ...


def flat_state(
    p1: np.ndarray, p2: np.ndarray, p3: np.ndarray, heading: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """State [phi, v, omega] and rates [v', omega'] of a unicycle from its path derivatives.

    p1, p2, p3: velocity, acceleration and jerk of the position, (..., 2). The model (1)
    is differentially flat in (x, y): phi = atan2(y', x'), v = |p'|,
    omega = (p' x p'') / v^2, v' = (p' . p'') / v, and omega' from differentiating omega.
    With `heading` (...,) given, a point moving backwards relative to it (p' . e(heading)
    < 0) gets the opposite heading and a negative speed, so that a formation place on the
    inside of a tight turn reverses instead of spinning round; at rest it takes `heading`.
    """
    v2 = np.sum(p1**2, axis=-1)
    safe_v2 = np.maximum(v2, 1e-12)
    speed = np.sqrt(v2)
    phi = np.arctan2(p1[..., 1], p1[..., 0])
    sign = np.ones_like(speed)
    if heading is not None:
        heading = np.broadcast_to(heading, speed.shape)
        sign = np.where(p1[..., 0] * np.cos(heading) + p1[..., 1] * np.sin(heading) < 0.0, -1.0, 1.0)
        phi = np.where(speed < 1e-6, heading, np.where(sign < 0, phi + np.pi, phi))
        phi = heading + (phi - heading + np.pi) % (2 * np.pi) - np.pi
    cross12 = p1[..., 0] * p2[..., 1] - p1[..., 1] * p2[..., 0]
    cross13 = p1[..., 0] * p3[..., 1] - p1[..., 1] * p3[..., 0]
    dot12 = np.sum(p1 * p2, axis=-1)
    omega = cross12 / safe_v2
    v_dot = sign * dot12 / np.sqrt(safe_v2)
    omega_dot = cross13 / safe_v2 - 2.0 * cross12 * dot12 / safe_v2**2
    return np.stack([phi, sign * speed, omega], axis=-1), np.stack([v_dot, omega_dot], axis=-1)


@dataclass(frozen=True)
class StraightLine:
    """xi_d(t) = (x0 + s t cos h, y0 + s t sin h, h, s, 0): the paper's examples."""

    start: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0
    speed: float = 1.0

    def state(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        c, s = np.cos(self.heading), np.sin(self.heading)
        one = np.ones_like(t)
        return np.stack(
            [
                self.start[0] + self.speed * t * c,
                self.start[1] + self.speed * t * s,
                self.heading * one,
                self.speed * one,
                0.0 * one,
            ],
            axis=-1,
        )

    def rates(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((*np.shape(t), 2))

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((*np.shape(t), 2))


@dataclass(frozen=True)
class Circle:
    """Constant speed on a circle, counter-clockwise when ccw, from start_angle at t = 0."""

    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 10.0
    speed: float = 1.0
    start_angle: float = -np.pi / 2
    ccw: bool = True

    def state(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        sign = 1.0 if self.ccw else -1.0
        rate = sign * self.speed / self.radius
        ang = self.start_angle + rate * t
        one = np.ones_like(t)
        return np.stack(
            [
                self.center[0] + self.radius * np.cos(ang),
                self.center[1] + self.radius * np.sin(ang),
                ang + sign * np.pi / 2,
                self.speed * one,
                rate * one,
            ],
            axis=-1,
        )

    def rates(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((*np.shape(t), 2))

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((*np.shape(t), 2))


@dataclass(frozen=True)
class WaypointPath:
    """A C2 cubic spline through waypoints, passed at times set by chord length / speed.

    The speed is the mean speed; it varies smoothly along the path. Before the first
    waypoint time the path starts (clamped: from rest is not assumed), after the last it
    continues on the spline's end tangent at the end speed.
    """

    points: tuple[tuple[float, float], ...]
    speed: float = 1.0

    def _spline(self) -> CubicSpline:
        # Imported here: scipy.interpolate is a tenth of a second of every process's start,
        # and only this kind of reference needs it.
        from scipy.interpolate import CubicSpline

        pts = np.asarray(self.points, float)
        chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        times = np.concatenate([[0.0], np.cumsum(chord)]) / self.speed
        return CubicSpline(times, pts, bc_type="natural", axis=0, extrapolate=True)

    def _derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        spline = self._spline()
        t_end = spline.x[-1]
        tc = np.clip(t, 0.0, t_end)
        p0, p1 = spline(tc), spline(tc, 1)
        p2, p3 = spline(tc, 2), spline(tc, 3)
        # Beyond the ends: straight on at the end velocity (natural ends have p'' = 0).
        outside = (t != tc)[..., None]
        p0 = p0 + (t - tc)[..., None] * p1
        p2 = np.where(outside, 0.0, p2)
        p3 = np.where(outside, 0.0, p3)
        return p0, p1, p2, p3

    def state(self, t: np.ndarray) -> np.ndarray:
        p0, p1, p2, p3 = self._derivatives(np.asarray(t, float))
        pose, _ = flat_state(p1, p2, p3)
        return np.concatenate([p0, pose], axis=-1)

    def rates(self, t: np.ndarray) -> np.ndarray:
        _, p1, p2, p3 = self._derivatives(np.asarray(t, float))
        return flat_state(p1, p2, p3)[1]

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        """[v'', omega''] by differentiating flat_state's v' and omega' once more, with the
        fourth derivative of the cubic pieces zero (exact inside each piece)."""
        _, p1, p2, p3 = self._derivatives(np.asarray(t, float))
        v2 = np.maximum(np.sum(p1**2, axis=-1), 1e-12)
        v = np.sqrt(v2)
        dot12, dot22_13 = np.sum(p1 * p2, -1), np.sum(p2 * p2, -1) + np.sum(p1 * p3, -1)
        c12 = p1[..., 0] * p2[..., 1] - p1[..., 1] * p2[..., 0]
        c13 = p1[..., 0] * p3[..., 1] - p1[..., 1] * p3[..., 0]
        c23 = p2[..., 0] * p3[..., 1] - p2[..., 1] * p3[..., 0]
        v_dd = dot22_13 / v - dot12**2 / v**3
        w_dd = c23 / v2 - 4.0 * c13 * dot12 / v2**2 - 2.0 * c12 * dot22_13 / v2**2 + 8.0 * c12 * dot12**2 / v2**3
        return np.stack([v_dd, w_dd], axis=-1)


@dataclass(frozen=True)
class Delayed:
    """A reference run `delay` seconds late: state(t) = base.state(t - delay)."""

    base: Reference
    delay: float

    def state(self, t: np.ndarray) -> np.ndarray:
        return self.base.state(np.asarray(t, float) - self.delay)

    def rates(self, t: np.ndarray) -> np.ndarray:
        return self.base.rates(np.asarray(t, float) - self.delay)

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        return self.base.rate_derivatives(np.asarray(t, float) - self.delay)


def rotation(phi: np.ndarray) -> np.ndarray:
    """R(phi), shape (..., 2, 2)."""
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def place_states(
    reference: Reference, places: np.ndarray, t: np.ndarray, rotate: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's desired state (its formation place) and rates at times t.

    places: c_i relative to the leader, (Na, 2); t: (...,). Returns (..., Na, 5) and
    (..., Na, 2). World-frame offsets (the paper's case) translate the reference:
    e_ic = [c_i, 0, 0, 0], u_cei = 0 (docs/method.md 4).

    [gap] Offsets turning with the heading give places q_i = p + R(phi) c_i. Their path
    derivatives follow from the reference at the same instant, with a = R(phi) c_i,
    b = J a, e = (cos phi, sin phi), n = J e (J the quarter turn):
        q'    = v e + w b
        q''   = v' e + v w n + w' b - w^2 a
        q^(3) = (v'' - v w^2) e + (2 v' w + v w') n + (w'' - w^3) b - 3 w w' a
    and the place's heading, speed and rates by flatness (`flat_state`), a place that
    moves backwards against the reference's heading reversing.
    """
    t = np.asarray(t, float)
    xi = reference.state(t)
    if not rotate:
        xi = xi[..., None, :] + np.concatenate([places, np.zeros((len(places), 3))], axis=1)
        rates = np.broadcast_to(reference.rates(t)[..., None, :], (*t.shape, len(places), 2))
        assert xi.shape == (*t.shape, len(places), 5), xi.shape  # the shape contract, both branches
        return xi, rates.copy()
    out, place_rates = turning_places(xi, reference.rates(t), reference.rate_derivatives(t), places)
    assert out.shape == (*t.shape, len(places), 5) and place_rates.shape == (*t.shape, len(places), 2)
    return out, place_rates


def turning_places(
    xi: np.ndarray, rates: np.ndarray, rate_dots: np.ndarray, places: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The places p + R(phi) c_i of a leader in state xi (..., 5) with rates and rate
    derivatives (..., 2): states (..., Na, 5) and rates (..., Na, 2), as in `place_states`."""
    phi, v, w = (xi[..., k, None, None] for k in (2, 3, 4))  # (..., 1, 1): over robots and x, y
    v1, w1 = rates[..., 0, None, None], rates[..., 1, None, None]
    v2, w2 = rate_dots[..., 0, None, None], rate_dots[..., 1, None, None]
    a = np.einsum("...ij,nj->...ni", rotation(xi[..., 2]), places)  # (..., Na, 2)
    b = np.stack([-a[..., 1], a[..., 0]], axis=-1)
    e = np.concatenate([np.cos(phi), np.sin(phi)], axis=-1)
    n = np.concatenate([-np.sin(phi), np.cos(phi)], axis=-1)
    p1 = v * e + w * b
    p2 = v1 * e + v * w * n + w1 * b - w**2 * a
    p3 = (v2 - v * w**2) * e + (2 * v1 * w + v * w1) * n + (w2 - w**3) * b - 3 * w * w1 * a
    pose, place_rates = flat_state(p1, p2, p3, heading=xi[..., None, 2])
    return np.concatenate([xi[..., None, :2] + a, pose], axis=-1), place_rates
