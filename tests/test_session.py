"""The Session (issue 24, item 1): one run, driven headless by `formation-sim run` and live by
the loop, with the same totals."""

from __future__ import annotations

import numpy as np
import pytest

from formation_sim import cli
from session.loop import SimulationLoop
from session.rules import RuleError
from session.session import Session, UnknownObstacleError
from sim.log import collisions, log_arrays
from sim.obstacles import Obstacle
from sim.scenario import COORDINATE_LIMIT
from sim.scenario_file import find_scenario, load_scenario


def test_the_totals_are_those_of_the_records():
    """What a Session counts as it goes (a live run trims its records) against the records
    of a headless run that keeps them all."""
    scenario = load_scenario(find_scenario("example2"))
    with Session(scenario) as run:
        run.run(12.0)
        recs = run.sim.records
        assert len(recs) == 24
        assert run.safety_interventions == sum(int(r.safety_intervention.sum()) for r in recs)
        assert run.apart_interventions == sum(int(r.apart_intervention.sum()) for r in recs)
        assert run.apart_interventions > 0  # Example 2's team layer acts in its first seconds
        np.testing.assert_array_equal(run.min_clearance, np.min([r.clearance for r in recs], axis=0))
        assert collisions(run.collision_steps) == collisions(recs)
        assert 0.0 < run.wall_stepping


def test_formation_sim_run_drives_a_session(tmp_path, monkeypatch):
    """`formation-sim run` goes through the Session the live loop drives, and its log is the
    Session's."""
    runs: list[Session] = []
    real = Session.run

    def counted(self: Session, duration: float | None = None) -> None:
        runs.append(self)
        real(self, duration)

    monkeypatch.setattr(Session, "run", counted)
    assert cli.main(["run", "example1", "--duration", "3", "--out", str(tmp_path)]) == 0
    assert len(runs) == 1 and runs[0].sim.t == pytest.approx(3.0)
    with np.load(tmp_path / "log.npz") as written:
        np.testing.assert_array_equal(written["input"], log_arrays(runs[0].sim)["input"])


def test_the_live_loop_steps_the_same_session():
    """Driven inline (no thread), the loop's steps are a headless Session's, input for input."""
    scenario = load_scenario(find_scenario("circle"))
    loop = SimulationLoop(scenario, autoplay=False)
    try:
        assert isinstance(loop.session, Session) and loop.session.live
        for _ in range(6):
            loop.step_once()
        with Session(scenario) as run:
            run.run(3.0)
            np.testing.assert_array_equal(
                np.array([r.u for r in loop.sim.records]), np.array([r.u for r in run.sim.records])
            )
            assert loop.snapshot.apart_interventions == run.apart_interventions
    finally:
        loop.stop()


def test_the_registry_rules_are_the_sessions():
    scenario = load_scenario(find_scenario("example1"))
    with Session(scenario) as run:
        first = list(run.obstacles)
        box = Obstacle.from_vertices(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), np.zeros(2))
        oid = run.add_obstacle(box)
        assert oid not in first and run.obstacles_edited
        moved = run.move_obstacle(oid, 0.0, position=np.array([5.0, 5.0]))
        np.testing.assert_allclose(moved.centre(0.0), [5.0, 5.0])
        with pytest.raises(RuleError, match="within"):
            run.move_obstacle(oid, 0.0, position=np.array([2 * COORDINATE_LIMIT, 0.0]))
        run.take_obstacles()
        assert not run.obstacles_edited and len(run.sim.obstacles) == len(first) + 1
        run.remove_obstacle(oid)
        with pytest.raises(UnknownObstacleError):
            run.obstacle(oid)
        run.reset()  # the registry is kept, ids and all
        assert list(run.obstacles) == first and run.sim.t == 0.0
