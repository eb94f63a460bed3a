from pathlib import Path

import pytest

from sim.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="session")
def example1() -> Scenario:
    return load_scenario(str(SCENARIOS / "example1.toml"))


@pytest.fixture(scope="session")
def example2() -> Scenario:
    return load_scenario(str(SCENARIOS / "example2.toml"))
