"""Server settings: environment variables FORMATION_SIM_* or `formation-sim serve` flags."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from sim.scenario_file import BUNDLED_SCENARIOS

STATIC = Path(__file__).resolve().parent / "static"
"""The page, shipped with the package (`scenarios/` and `static/` at the top of a checkout
are links to these)."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FORMATION_SIM_")

    host: str = "127.0.0.1"
    """Both servers listen here; 127.0.0.1 unless told otherwise."""
    port: int = Field(8000, ge=0, le=65535)
    """The HTTP API and the page."""
    viser_port: int = Field(8080, ge=0, le=65535)
    """The 3D scene (viser)."""
    scenario: str = "example1"
    """A name in scenarios_dir or a path to a scenario file."""
    scenarios_dir: Path = BUNDLED_SCENARIOS
    static_dir: Path = STATIC
    speed: float = Field(1.0, gt=0, le=100)
    autoplay: bool = True
    max_records: int = Field(14400, ge=10)
    """Steps the downloadable log keeps (2 h at T = 0.5 s)."""
    scene_rate: float = Field(30.0, gt=0, le=120)
    """Scene updates per second."""
    viser: bool = True
    """Start the 3D scene (off in API-only tests)."""
    allowed_hosts: str = ""
    """More host names the servers answer to, comma-separated ("*": any), besides the
    loopback names and `host` (server.guard: a rebound DNS name is refused)."""
    token: str | None = None
    """When set, every request must carry it (server.guard); for `serve --host 0.0.0.0`."""
