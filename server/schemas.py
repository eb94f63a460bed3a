"""Request and response models of the HTTP API; conversions to and from `sim` types."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, create_model, field_validator, model_validator

from session.rules import check_speed
from sim.controllers import CONTROLLERS
from sim.formation import SHAPES, FormationChange
from sim.obstacles import Obstacle
from sim.scenario import COORDINATE_LIMIT, MAX_CORNERS, TIME_LIMIT
from sim.sdp import WEIGHT_MEANINGS, WEIGHT_RANGES, Weights

Number = Annotated[float, Field(strict=True)]
"""A JSON number: true, false or "1.5" are refused, not converted."""


class _WeightsBase(BaseModel):
    @classmethod
    def of(cls, w: Weights) -> BaseModel:
        return cls(**w.as_dict())


WeightsModel = create_model(
    "WeightsModel",
    __base__=_WeightsBase,
    **{name: (float, Field(description=WEIGHT_MEANINGS[name])) for name in WEIGHT_RANGES},
)
"""The weights, fields derived from `sim.sdp.WEIGHT_RANGES` (names never retyped)."""


class _WeightsUpdateBase(BaseModel):
    """Any subset of the weights, each within its range (`sim.sdp.WEIGHT_RANGES`); the
    others keep their values."""

    model_config = ConfigDict(extra="forbid")

    @field_validator("*")
    @classmethod
    def _check(cls, v: float | None, info: ValidationInfo) -> float | None:
        lo, hi = WEIGHT_RANGES[info.field_name]
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"must be a number from {lo:g} to {hi:g}")
        return v

    def changes(self) -> dict[str, float]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


WeightsUpdate = create_model(
    "WeightsUpdate",
    __base__=_WeightsUpdateBase,
    **{name: (Number | None, Field(None, description=WEIGHT_MEANINGS[name])) for name in WEIGHT_RANGES},
)


Point = tuple[Number, Number]


class FormationUpdate(BaseModel):
    """A formation shape for the team from now on; spacing: metres between neighbours (not
    used by "scenario", the scenario's own formation)."""

    model_config = ConfigDict(extra="forbid")
    shape: Literal[SHAPES]  # type: ignore[valid-type]
    spacing: Number = FormationChange.spacing


class ControllerUpdate(BaseModel):
    """Who decides the torques from the next step on (`[controller] kind`)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal[tuple(CONTROLLERS)]  # type: ignore[valid-type]


class ControllerPublic(BaseModel):
    kind: str
    available: list[str] = Field(description="the controllers there are: the paper's and the baselines")


class FormationPublic(BaseModel):
    shape: str
    spacing: float
    places: list[list[float]] = Field(description="each robot's place relative to the leader, (x ahead, y left)")


class ObstacleCreate(BaseModel):
    """A convex polygon: `vertices` in order, or half-planes `normals` . p <= `offsets`; or
    a disc: `centre` and `radius`; optionally moving at `velocity`, as written at time
    `at_time` (default: now)."""

    model_config = ConfigDict(extra="forbid")
    vertices: list[Point] | None = Field(None, max_length=MAX_CORNERS)
    normals: list[Point] | None = Field(None, max_length=MAX_CORNERS)
    offsets: list[Number] | None = Field(None, max_length=MAX_CORNERS)
    centre: Point | None = None
    radius: Number | None = None
    """m, 0.001-1000 (checked in `_one_form`, so that NaN is told as not finite)."""
    velocity: Point = (0.0, 0.0)
    at_time: Number | None = Field(None, ge=-TIME_LIMIT, le=TIME_LIMIT)

    @model_validator(mode="after")
    def _one_form(self) -> ObstacleCreate:
        disc = self.centre is not None or self.radius is not None
        if [self.vertices is not None, self.normals is not None, disc].count(True) != 1:
            raise ValueError("give either vertices or normals with offsets, or a disc's centre and radius: not both")
        if disc and (self.centre is None or self.radius is None):
            raise ValueError("a disc needs its centre and its radius")
        if self.radius is not None and not (math.isfinite(self.radius) and 1e-3 <= self.radius <= 1e3):
            raise ValueError(f"a disc's radius must be a finite number from 0.001 to 1000 m, got {self.radius!r}")
        if self.normals is not None and (self.offsets is None or len(self.offsets) != len(self.normals)):
            raise ValueError("give one offset per normal")
        values = [*(self.vertices or []), *(self.normals or []), *([self.centre] if self.centre else [])]
        flat = [c for p in values for c in p] + list(self.offsets or [])
        if not all(math.isfinite(c) and abs(c) <= COORDINATE_LIMIT for c in flat):
            raise ValueError(f"coordinates must be finite and within {COORDINATE_LIMIT:g} m")
        if not all(math.isfinite(c) and abs(c) <= COORDINATE_LIMIT for c in self.velocity):
            raise ValueError(f"velocity must be finite and within {COORDINATE_LIMIT:g} m/s")
        return self

    def to_obstacle(self, now: float) -> Obstacle:
        """Raises sim.obstacles.ObstacleError for a polygon that is not convex or empty."""
        at = now if self.at_time is None else self.at_time
        return Obstacle.described(
            self.vertices, self.normals, self.offsets, self.velocity, at, self.centre, self.radius
        )


class ObstacleMove(BaseModel):
    """Move by `delta`, or put the obstacle's centre at `position` (now)."""

    model_config = ConfigDict(extra="forbid")
    position: Point | None = None
    delta: Point | None = None

    @model_validator(mode="after")
    def _one_form(self) -> ObstacleMove:
        if (self.position is None) == (self.delta is None):
            raise ValueError("give either position or delta")
        p = self.position or self.delta
        assert p is not None
        if not all(math.isfinite(c) and abs(c) <= COORDINATE_LIMIT for c in p):
            raise ValueError(f"coordinates must be finite and within {COORDINATE_LIMIT:g} m")
        return self


class ObstaclePublic(BaseModel):
    id: str
    normals: list[Point]
    """The half-planes at t = 0 (a disc's: the polygon round it that the planner sees)."""
    offsets: list[float]
    velocity: Point
    centre: Point | None = None
    """A disc's centre at t = 0 (None for a polygon)."""
    radius: float | None = None
    vertices_now: list[Point]
    centre_now: Point

    @staticmethod
    def of(oid: str, ob: Obstacle, now: float) -> ObstaclePublic:
        poly = ob.finite_polygon(now)
        return ObstaclePublic(
            id=oid,
            **{"normals": ob.normals.tolist(), "offsets": ob.offsets.tolist(), **ob.as_dict()},
            vertices_now=[tuple(p) for p in poly.tolist()],
            centre_now=tuple(ob.centre(now).tolist()),
        )


class ScenarioLoad(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(None, max_length=100, pattern=r"^[A-Za-z0-9_\-]+$")
    toml: str | None = Field(None, max_length=200_000)

    @model_validator(mode="after")
    def _one_form(self) -> ScenarioLoad:
        if (self.name is None) == (self.toml is None):
            raise ValueError("give either a scenario name or its TOML text")
        return self


class LinkPublic(BaseModel):
    setup: str
    """The set-up token (server.links)."""
    link: str
    """This server's page with the token: `/?setup=...`."""


class LinkOpen(BaseModel):
    model_config = ConfigDict(extra="forbid")
    setup: str = Field(..., max_length=400_000)


class SpeedModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    speed: Number = Field(..., description="simulated seconds per wall second, from 0.01 to 100")

    @field_validator("speed")
    @classmethod
    def _range(cls, v: float) -> float:
        return check_speed(v)


class ReplanEventModel(BaseModel):
    """`sim.avoidance.ReplanEvent.as_dict`."""

    t: float
    reason: str
    status: str
    action: str
    solve_time_ms: float
    iterations: int
    binaries: int
    steps: int
    min_clearance: float | None


class StatePublic(BaseModel):
    scenario: str
    t: float
    running: bool
    speed: float
    n_robots: int
    state: list[list[float]] = Field(description="[x, y, phi, v, omega] per robot")
    places: list[list[float]] = Field(description="each robot's desired state (its formation place)")
    weights: WeightsModel
    controller: str = Field(description="who decides the torques: 'paper' or a baseline (/api/controller)")
    obstacles: list[str]
    fallback: list[bool]
    sdp_status: list[str]
    fallback_reasons: list[str] = Field(description="per robot, why its SDP gave no input ('' when it did)")
    safety_interventions: int
    apart_interventions: int = Field(description="robot-periods the team layer held a robot back from another")
    team_notes: list[str] = Field(description="per robot, what the team layer did at the last step ('' nothing)")
    formation: FormationPublic
    finished: bool = Field(description="the scenario's duration has been reached (the run paused there once)")
    collisions: list[dict] = Field(
        description="{robot, other_robot (null: an obstacle), t_start, t_end, depth} for every overlap so far"
    )
    real_time_factor: float | None = Field(description="simulated s per wall s spent stepping (how fast it could go)")
    achieved_speed: float | None = Field(description="simulated s per wall s of the last steps, while running")
    min_clearance: list[float | None] = Field(description="per robot, the least clearance so far (m; null: none)")
    replans: int
    replan_failures: int
    events: list[ReplanEventModel]
    error: str | None
    scene_updates_per_second: float | None = None
    planning: bool = Field(False, description="a plan is being made on the planner's thread")
    steps_wanted: int = Field(0, description="steps asked for while paused that wait for that plan")
    status: list[str] = Field(
        default_factory=list, description="the status in words, a line each: what the scene's panel shows"
    )
