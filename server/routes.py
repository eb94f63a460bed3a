"""HTTP routes: each resource a router; handlers validate, then hand the loop a command."""

from __future__ import annotations

import io
import math
from concurrent.futures import CancelledError
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request, Response, status

from server.links import LinkError, described, make_link, scenario_of_link
from server.schemas import (
    ControllerPublic,
    ControllerUpdate,
    FormationPublic,
    FormationUpdate,
    LinkOpen,
    LinkPublic,
    ObstacleCreate,
    ObstacleMove,
    ObstaclePublic,
    ReplanEventModel,
    ScenarioLoad,
    SpeedModel,
    StatePublic,
    WeightsModel,
    WeightsUpdate,
)
from session.loop import SimulationLoop, Snapshot
from session.replay import page, recording
from session.rules import RuleError, scenario_file, scenario_names
from session.session import UnknownObstacleError
from session.status import status_lines
from sim.controllers import CONTROLLERS
from sim.log import log_arrays, summary, summary_json
from sim.obstacles import ObstacleError
from sim.scenario import ScenarioError
from sim.scenario_file import load_scenario, parse_scenario


async def get_loop(request: Request) -> SimulationLoop:
    return request.app.state.loop


LoopDep = Annotated[SimulationLoop, Depends(get_loop)]


def state_of(snap: Snapshot, request: Request | None = None) -> StatePublic:
    scene = getattr(request.app.state, "scene", None) if request is not None else None
    return StatePublic(
        scenario=snap.scenario_name,
        t=snap.t,
        running=snap.running,
        speed=snap.speed,
        n_robots=len(snap.state),
        state=snap.state.tolist(),
        places=snap.place.tolist(),
        weights=WeightsModel.of(snap.weights),
        controller=snap.controller,
        obstacles=list(snap.obstacles),
        fallback=snap.fallback.tolist(),
        sdp_status=list(snap.statuses),
        fallback_reasons=list(snap.fallback_reasons),
        safety_interventions=snap.safety_interventions,
        apart_interventions=snap.apart_interventions,
        team_notes=list(snap.team_notes),
        formation=formation_of(snap),
        finished=snap.finished,
        collisions=list(snap.collisions),
        real_time_factor=None if math.isnan(snap.real_time_factor) else snap.real_time_factor,
        achieved_speed=None if math.isnan(snap.achieved_speed) else snap.achieved_speed,
        min_clearance=[float(c) if np.isfinite(c) else None for c in snap.min_clearance],
        replans=snap.replans,
        replan_failures=snap.replan_failures,
        events=[ReplanEventModel(**e.as_dict()) for e in snap.events],
        error=snap.error,
        planning=snap.planning,
        steps_wanted=snap.steps_wanted,
        scene_updates_per_second=scene.updates_per_second if scene is not None else None,
        status=[line.words() for line in status_lines(snap, snap.t, scene.updates_per_second if scene else None)],
    )


state_router = APIRouter(prefix="/api", tags=["state"])
# Reads that only look at the published snapshot are async: they run on the event loop and
# need no worker thread, so they answer even while every thread waits on a busy loop.


@state_router.get("/state", response_model=StatePublic)
async def read_state(loop: LoopDep, request: Request) -> StatePublic:
    return state_of(loop.snapshot, request)


@state_router.get("/log.npz", response_class=Response)
def download_log(loop: LoopDep) -> Response:
    view, _ = loop.call(loop.log_view)
    arrays = log_arrays(view)  # here, on the request's thread: the loop steps on meanwhile
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return Response(
        buf.getvalue(),
        media_type="application/octet-stream",
        headers={"Content-Disposition": 'attachment; filename="log.npz"'},
    )


@state_router.get("/replay.html", response_class=Response)
def download_replay(loop: LoopDep) -> Response:
    """The run so far as one self-contained page (session.replay): it opens offline."""
    view, wall = loop.call(loop.log_view)
    if not view.records:
        raise HTTPException(409, "nothing to replay yet: the run has no steps")
    rec = recording(log_arrays(view), summary(view, wall), name=view.scenario.name)
    return Response(
        page(rec),
        media_type="text/html",
        headers={"Content-Disposition": 'attachment; filename="replay.html"'},
    )


@state_router.get("/summary.json")
def download_summary(loop: LoopDep) -> Response:
    view, wall = loop.call(loop.log_view)
    info = summary(view, wall)
    return Response(
        summary_json(info),
        media_type="application/json",
        headers={"Content-Disposition": 'attachment; filename="summary.json"'},
    )


weights_router = APIRouter(prefix="/api/weights", tags=["weights"])


@weights_router.get("", response_model=WeightsModel)
async def read_weights(loop: LoopDep) -> WeightsModel:
    return WeightsModel.of(loop.snapshot.weights)


@weights_router.put("", response_model=WeightsModel)
def update_weights(body: WeightsUpdate, loop: LoopDep) -> WeightsModel:
    return WeightsModel.of(loop.session.update_weights(**body.changes()))  # at once, even beside a long step


formation_router = APIRouter(prefix="/api/formation", tags=["formation"])


def formation_of(snap: Snapshot) -> FormationPublic:
    shape, spacing = snap.formation
    return FormationPublic(shape=shape, spacing=spacing, places=snap.formation_places.tolist())


@formation_router.get("", response_model=FormationPublic)
async def read_formation(loop: LoopDep) -> FormationPublic:
    return formation_of(loop.snapshot)


@formation_router.put("", response_model=FormationPublic)
def update_formation(body: FormationUpdate, loop: LoopDep) -> FormationPublic:
    """The team takes this shape from where it is (the team layer keeps the robots apart)."""
    return formation_of(loop.call(lambda: loop.set_formation(body.shape, body.spacing)))


controller_router = APIRouter(prefix="/api/controller", tags=["controller"])


def controller_of(snap: Snapshot) -> ControllerPublic:
    return ControllerPublic(kind=snap.controller, available=list(CONTROLLERS))


@controller_router.get("", response_model=ControllerPublic)
async def read_controller(loop: LoopDep) -> ControllerPublic:
    return controller_of(loop.snapshot)


@controller_router.put("", response_model=ControllerPublic)
def update_controller(body: ControllerUpdate, loop: LoopDep) -> ControllerPublic:
    """The paper's controller or a baseline decides from the next step on (Reset keeps it)."""
    return controller_of(loop.call(lambda: loop.set_controller(body.kind)))


obstacles_router = APIRouter(prefix="/api/obstacles", tags=["obstacles"])


@obstacles_router.get("", response_model=list[ObstaclePublic])
async def list_obstacles(loop: LoopDep) -> list[ObstaclePublic]:
    snap = loop.snapshot
    return [ObstaclePublic.of(oid, ob, snap.t) for oid, ob in snap.obstacles.items()]


@obstacles_router.post("", response_model=ObstaclePublic, status_code=status.HTTP_201_CREATED)
def add_obstacle(body: ObstacleCreate, loop: LoopDep) -> ObstaclePublic:
    try:
        ob = body.to_obstacle(loop.snapshot.t)
    except ObstacleError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None

    oid = loop.session.add_obstacle(ob)  # at once, even beside a long step
    return ObstaclePublic.of(oid, ob, loop.snapshot.t)


@obstacles_router.get("/{oid}", response_model=ObstaclePublic)
async def read_obstacle(oid: str, loop: LoopDep) -> ObstaclePublic:
    snap = loop.snapshot
    if oid not in snap.obstacles:
        raise UnknownObstacleError(f"no obstacle {oid!r}")
    return ObstaclePublic.of(oid, snap.obstacles[oid], snap.t)


@obstacles_router.put("/{oid}", response_model=ObstaclePublic)
def move_obstacle(oid: str, body: ObstacleMove, loop: LoopDep) -> ObstaclePublic:
    moved = loop.session.move_obstacle(oid, loop.snapshot.t, body.delta, body.position)  # at once
    return ObstaclePublic.of(oid, moved, loop.snapshot.t)


@obstacles_router.delete("/{oid}", status_code=status.HTTP_204_NO_CONTENT)
def remove_obstacle(oid: str, loop: LoopDep) -> Response:
    loop.session.remove_obstacle(oid)  # at once, even beside a long step
    return Response(status_code=status.HTTP_204_NO_CONTENT)


control_router = APIRouter(prefix="/api", tags=["control"])


@control_router.get("/scenarios", response_model=list[str])
async def list_scenarios(request: Request) -> list[str]:
    return scenario_names(request.app.state.settings.scenarios_dir)


@control_router.post("/scenario", response_model=StatePublic)
def load(body: ScenarioLoad, loop: LoopDep, request: Request) -> StatePublic:
    directory: Path = request.app.state.settings.scenarios_dir
    try:
        if body.name is not None:
            try:
                path = scenario_file(body.name, directory)
            except RuleError as exc:
                raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
            scenario = load_scenario(str(path))
        else:
            assert body.toml is not None
            scenario = parse_scenario(body.toml)
    except ScenarioError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"scenario: {exc}") from None
    return state_of(loop.call(lambda: loop.load_scenario(scenario)), request)


@control_router.get("/link", response_model=LinkPublic)
def read_link(loop: LoopDep, request: Request) -> LinkPublic:
    """A link to this set-up (scenario, controller, weights, obstacles, seed): open it on any server."""
    directory: Path = request.app.state.settings.scenarios_dir
    token = make_link(loop.call(loop.scenario_now), directory)
    return LinkPublic(setup=token, link=f"{str(request.base_url).rstrip('/')}/?setup={token}")


@control_router.post("/link/preview")
def preview_link(body: LinkOpen, request: Request) -> dict:
    """What a link's set-up is, checked as loading it would check it, without loading it
    (the page shows this and loads only when the person confirms). 422 for a bad link."""
    try:
        return described(scenario_of_link(body.setup, request.app.state.settings.scenarios_dir))
    except LinkError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@control_router.post("/link", response_model=StatePublic)
def open_link(body: LinkOpen, loop: LoopDep, request: Request) -> StatePublic:
    """Load the set-up a link holds, from t = 0 (422 with the reason for a bad link)."""
    try:
        scenario = scenario_of_link(body.setup, request.app.state.settings.scenarios_dir)
    except LinkError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    return state_of(loop.call(lambda: loop.load_scenario(scenario)), request)


@control_router.post("/play", response_model=StatePublic)
def play(loop: LoopDep, request: Request) -> StatePublic:
    return state_of(loop.set_running(True), request)


@control_router.post("/pause", response_model=StatePublic)
def pause(loop: LoopDep, request: Request) -> StatePublic:
    return state_of(loop.set_running(False), request)


@control_router.post("/step", response_model=StatePublic)
def step(loop: LoopDep, request: Request) -> StatePublic:
    # The step may wait for a plan made off the loop's thread: this request waits for it
    # (other commands go on meanwhile), and answers with the step still to come if the
    # plan takes longer than a command may (`planning`, `steps_wanted`).
    taken = loop.call(loop.step_when_planned)
    try:
        return state_of(taken.result(timeout=loop.command_timeout), request)
    except (FutureTimeout, CancelledError):
        return state_of(loop.snapshot, request)


@control_router.post("/reset", response_model=StatePublic)
def reset(loop: LoopDep, request: Request) -> StatePublic:
    return state_of(loop.call(loop.reset), request)


@control_router.put("/speed", response_model=StatePublic)
def set_speed(body: SpeedModel, loop: LoopDep, request: Request) -> StatePublic:
    return state_of(loop.set_speed(body.speed), request)


@control_router.post("/view/{preset}", status_code=status.HTTP_204_NO_CONTENT)
def set_view(preset: Literal["top", "team", "scene"], request: Request) -> Response:
    """Camera presets for every open 3D view: top-down over the team, fit the team, fit the scene."""
    scene = getattr(request.app.state, "scene", None)
    if scene is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "no 3D scene is served (the server runs without viser)")
    scene.set_view(preset)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


ROUTERS = (state_router, weights_router, formation_router, controller_router, obstacles_router, control_router)
