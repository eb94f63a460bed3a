"""`create_app(settings)`: the FastAPI app. Nothing starts at import; the lifespan starts
the simulation loop and the viser scene, and stops both (ports freed) on shutdown."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, status
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from server.loop import SimulationLoop
from server.routes import ROUTERS
from server.settings import Settings
from sim.scenario import Scenario, load_scenario

MAX_BODY = 1_000_000
"""Bytes a request body may have (a scenario's TOML text is far smaller)."""


def initial_scenario(settings: Settings) -> Scenario:
    """The scenario to start with: a name in the scenarios folder, or a path."""
    path = settings.scenarios_dir / f"{settings.scenario}.toml"
    return load_scenario(str(path if path.exists() else Path(settings.scenario)))


def create_app(settings: Settings | None = None, scenario: Scenario | None = None) -> FastAPI:
    """The app; `scenario` overrides settings.scenario (benchmarks build their own)."""
    settings = settings or Settings()
    scenario = scenario or initial_scenario(settings)  # a bad scenario fails here, before anything starts

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loop = SimulationLoop(
            scenario, speed=settings.speed, autoplay=settings.autoplay, max_records=settings.max_records
        )
        app.state.loop = loop
        app.state.scene = None
        loop.start()
        try:
            if settings.viser:
                from server.scene import SceneView

                app.state.scene = SceneView(loop, settings)
            yield
        finally:
            if app.state.scene is not None:
                app.state.scene.stop()
            loop.stop()

    app = FastAPI(
        title="formation-sim",
        summary="Robust multi-robot formation control with obstacle avoidance (Yang et al. 2007), live.",
        lifespan=lifespan,
    )
    app.state.settings = settings

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
            return JSONResponse(
                {"detail": f"request body over {MAX_BODY} bytes"}, status_code=status.HTTP_413_CONTENT_TOO_LARGE
            )
        return await call_next(request)

    for router in ROUTERS:
        app.include_router(router)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(settings.static_dir / "index.html")

    @app.get("/api/scene-port", include_in_schema=False)
    def scene_port() -> dict[str, int]:
        return {"port": settings.viser_port}

    @app.get("/scene", include_in_schema=False)
    def scene(request: Request) -> RedirectResponse:
        host = request.url.hostname or settings.host
        return RedirectResponse(f"http://{host}:{settings.viser_port}/")

    app.mount("/static", StaticFiles(directory=settings.static_dir), name="static")
    return app
