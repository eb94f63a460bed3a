"""`create_app(settings)`: the FastAPI app. Nothing starts at import; the lifespan starts
the simulation loop and the viser scene, and stops both (ports freed) on shutdown."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.guard import Guard
from server.routes import ROUTERS
from server.settings import Settings
from session.loop import LoopBusyError, SimulationLoop
from session.rules import RuleError
from session.session import UnknownObstacleError
from sim.scenario import Scenario
from sim.scenario_file import find_scenario, load_scenario

MAX_BODY = 1_000_000
"""Bytes a request body may have (a scenario's TOML text is far smaller)."""


def json_safe(value: Any) -> Any:
    """value with every non-finite float replaced by its name ("nan", "inf"), and every
    string that UTF-8 cannot hold (a lone surrogate, which JSON's "\\ud800" can send) by its
    escape: the default handler's echo of it was a UnicodeEncodeError, a 500."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {json_safe(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


class BodyLimit:
    """Refuses (413) a request body over `limit` bytes, counted as it streams in, so that a
    chunked body without Content-Length is bounded too. Bodies are small (a scenario's
    TOML at most), so the body is read here and handed on whole."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.limit):
            await self._refuse(scope, receive, send)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.limit:
                await self._refuse(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
        body, sent = b"".join(chunks), False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = JSONResponse(
            {"detail": f"request body over {self.limit} bytes"}, status_code=status.HTTP_413_CONTENT_TOO_LARGE
        )
        await response(scope, receive, send)


def initial_scenario(settings: Settings) -> Scenario:
    """The scenario to start with: a name in the scenarios folder, or a path."""
    path = settings.scenarios_dir / f"{settings.scenario}.toml"
    return load_scenario(str(path) if path.exists() else find_scenario(settings.scenario))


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
                from server.viewer import SceneView

                app.state.scene = SceneView(loop, settings)
            yield
        finally:
            if app.state.scene is not None:
                app.state.scene.stop()
            loop.stop()

    app = FastAPIOffline(
        title="formation-sim",
        summary="Robust multi-robot formation control with obstacle avoidance (Yang et al. 2007), live.",
        lifespan=lifespan,
    )
    app.state.settings = settings

    app.add_middleware(BodyLimit, limit=MAX_BODY)
    app.add_middleware(Guard, settings=settings)  # outermost: refuses before anything is read

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # The default handler echoes the input, and NaN or Infinity in it cannot be JSON.
        detail = json_safe(jsonable_encoder(exc.errors()))
        return JSONResponse({"detail": detail}, status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(UnknownObstacleError)
    async def unknown(request: Request, exc: UnknownObstacleError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status.HTTP_404_NOT_FOUND)

    @app.exception_handler(RuleError)
    async def refused(request: Request, exc: RuleError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(LoopBusyError)
    async def busy(request: Request, exc: LoopBusyError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status.HTTP_503_SERVICE_UNAVAILABLE)

    for router in ROUTERS:
        app.include_router(router)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(settings.static_dir / "index.html")

    @app.get("/api/scene-port", include_in_schema=False)
    def scene_port() -> dict[str, int]:
        return {"port": settings.viser_port}  # the port the scene really has (SceneView sets it)

    @app.get("/scene", include_in_schema=False)
    def scene(request: Request) -> RedirectResponse:
        host = request.url.hostname or settings.host
        return RedirectResponse(f"http://{host}:{settings.viser_port}/")

    app.mount("/static", StaticFiles(directory=settings.static_dir), name="static")
    return app
