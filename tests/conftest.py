import pytest

from sim.log import log_arrays, metrics
from sim.scenario import Scenario
from sim.scenario_file import BUNDLED_SCENARIOS, load_scenario
from sim.simulation import Simulation

SCENARIOS = BUNDLED_SCENARIOS


@pytest.fixture(scope="session")
def example1() -> Scenario:
    return load_scenario(str(SCENARIOS / "example1.toml"))


@pytest.fixture(scope="session")
def example2() -> Scenario:
    return load_scenario(str(SCENARIOS / "example2.toml"))


def run(scenario: Scenario, duration: float | None = None):
    """A closed loop run to the end: the simulation, its metrics and its log arrays."""
    with Simulation(scenario) as sim:
        sim.run(duration)
        return sim, metrics(sim, 1.0), log_arrays(sim)
