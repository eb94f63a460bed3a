"""The SDPs' cone programs kept between processes (formation_sim.program_store): a kept
program solves as the one built, a damaged or foreign file is built again, a place that
cannot be written costs only the build, and a run whose programs are kept never imports
cvxpy (0.5-0.9 s of every process's start)."""

import subprocess
import sys

import numpy as np
import pytest
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

from formation_sim.program_store import ProgramFiles
from sim import sdp
from tests.test_sdp import B1, B2, Q_I, random_case


@pytest.fixture
def store(tmp_path):
    files = ProgramFiles(tmp_path / "programs")
    sdp.use_program_store(files)
    yield files
    sdp.use_program_store(None)


CASE = random_case(np.random.default_rng(5), curved=True)
N = CASE.vertices.shape[0]


def one_solve(robot_sdp: sdp.RobotSdp, solver: str) -> sdp.SdpResult:
    return robot_sdp.solve(CASE, sdp.Weights(), Q_I, solver)


def test_clarabels_statuses_are_named_as_cvxpy_names_them():
    assert sdp.CLARABEL_STATUSES == CLARABEL.STATUS_MAP


@pytest.mark.parametrize("solver", sdp.SOLVERS)
def test_a_kept_program_solves_as_the_one_built(store, monkeypatch, solver):
    built = sdp.compiled_sdp(B1, B2, N)
    assert store.path(sdp.program_key(B1, B2, N)).is_file()
    sdp.use_program_store(store)  # a new process's start: nothing compiled yet
    monkeypatch.setattr(sdp, "sdp_model", lambda *args: pytest.fail("built again, not read"))
    kept = sdp.compiled_sdp(B1, B2, N)
    assert kept is not built
    for name, array in built.program.arrays().items():
        np.testing.assert_array_equal(kept.program.arrays()[name], array, err_msg=name)
    a, b = one_solve(built, solver), one_solve(kept, solver)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.z, b.z)


def test_a_damaged_or_foreign_file_is_built_again_and_written_over(store):
    path = store.path(sdp.program_key(B1, B2, N))
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a program")
    sdp.compiled_sdp(B1, B2, N)
    assert store.load(sdp.program_key(B1, B2, N)) is not None
    # Three vertices' program under this vertex count's name: refused for what it is, not solved.
    three = sdp.compiled_sdp(B1, B2, 3)
    store.save(sdp.program_key(B1, B2, N), three.program.arrays())
    sdp.use_program_store(store)
    mine = sdp.compiled_sdp(B1, B2, N)
    assert mine.program.b_values.shape != three.program.b_values.shape
    assert one_solve(mine, "structured").ok


def test_a_place_that_cannot_be_written_costs_only_the_build(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("a file where the directory would be")
    sdp.use_program_store(ProgramFiles(blocked / "programs"))
    try:
        assert one_solve(sdp.compiled_sdp(B1, B2, N), "clarabel").ok
    finally:
        sdp.use_program_store(None)


def test_a_run_whose_programs_are_kept_does_not_import_cvxpy(tmp_path):
    """As `formation-sim run` starts: the first run of Example 1 builds its programs and
    keeps them, the second reads them (and, like most runs, needs no MILP)."""
    probe = (
        "import sys\n"
        "from formation_sim.cli import main\n"
        f"main(['run', 'example1', '--duration', '3', '--out', {str(tmp_path)!r}])\n"
        "print('cvxpy imported:', 'cvxpy' in sys.modules)\n"
    )
    runs = [subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True) for _ in "12"]
    assert "cvxpy imported: False" in runs[1].stdout, runs[1].stdout + runs[1].stderr


def test_a_program_kept_again_removes_its_files_of_older_models(store):
    stale = store.directory / f"sdp-program-{sdp.program_key(B1, B2, N)}-0123456789abcdef.npz"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"an older model's program")
    sdp.compiled_sdp(B1, B2, N)
    assert not stale.exists()
    assert store.path(sdp.program_key(B1, B2, N)).is_file()


def test_warm_keeps_every_bundled_scenarios_programs(store, monkeypatch):
    from formation_sim.cli import keep_bundled_programs

    assert keep_bundled_programs() >= 3  # 3, 6 and 12 vertices of each robot model
    sdp.use_program_store(store)
    monkeypatch.setattr(sdp, "sdp_model", lambda *args: pytest.fail("built again, not read"))
    from sim.scenario_file import BUNDLED_SCENARIOS, load_scenario
    from sim.simulation import Simulation

    with Simulation(load_scenario(str(BUNDLED_SCENARIOS / "circle.toml"))) as sim:  # curved: more than 3 vertices
        sim.run(3.0)
    assert {len(d.vertices) for r in sim.records for d in r.decision.inputs} - {3} != set()
