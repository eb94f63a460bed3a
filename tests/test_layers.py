"""The layers: `sim/` (the pure engine) imports nothing above it, `session/` (the
application, no web code) only the engine, `server/` those two, `formation_sim/` (the edge)
anything; and no module imports itself round a cycle (there were two: cli -> server/bench ->
sim/bench -> sweep_runner -> cli, and avoidance -> planner -> scenario -> avoidance)."""

import ast
import subprocess
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sim", "session", "server", "formation_sim")
MAY_IMPORT = {
    "sim": {"sim"},
    "session": {"sim", "session"},
    "server": {"sim", "session", "server"},
    "formation_sim": set(PACKAGES),
}


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Each project module -> the project modules it imports, anywhere in it (functions too)."""
    modules = {module_name(p, root): p for pkg in PACKAGES for p in (root / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def test_the_import_graph_has_no_cycle_and_no_upward_arrow():
    graph = import_graph()
    assert len(graph) > 30
    try:
        order = list(TopologicalSorter(graph).static_order())
    except CycleError as exc:
        pytest.fail(f"import cycle: {' -> '.join(exc.args[1])}")
    assert set(order) == set(graph)
    upward = [
        f"{a} -> {b}" for a, deps in graph.items() for b in deps if b.split(".")[0] not in MAY_IMPORT[a.split(".")[0]]
    ]
    assert not upward, upward


def readers_of_scenario_files(graph: dict[str, set[str]]) -> list[str]:
    """Engine modules but the reader itself that import it (`sim.scenario_file`): the engine
    takes Scenario values; reading files is the edge's (issue 24: sim.sweep once did)."""
    return sorted(
        m
        for m, deps in graph.items()
        if m.startswith("sim.") and m != "sim.scenario_file" and any(d.startswith("sim.scenario_file") for d in deps)
    )


def test_no_engine_module_reads_scenario_files(tmp_path):
    assert readers_of_scenario_files(import_graph()) == []
    # and the check can fail: a tree where the sweep reads TOML again
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    (tmp_path / "sim" / "scenario_file.py").write_text("")
    (tmp_path / "sim" / "sweep.py").write_text("from sim.scenario_file import parse_scenario\n")
    assert readers_of_scenario_files(import_graph(tmp_path)) == ["sim.sweep"]


def test_the_cycle_check_can_fail(tmp_path):
    """The check above on a tree with the old cycle in it."""
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    (tmp_path / "sim" / "avoidance.py").write_text("from sim.planner import replan\n")
    (tmp_path / "sim" / "planner.py").write_text("def f():\n    from sim.scenario import Scenario\n")
    (tmp_path / "sim" / "scenario.py").write_text("import sim.avoidance\n")
    with pytest.raises(CycleError):
        list(TopologicalSorter(import_graph(tmp_path)).static_order())


WEB = ("fastapi", "starlette", "viser", "uvicorn", "pydantic", "pydantic_settings", "websockets")
BLOCKED = {
    "sim": (*WEB, "matplotlib", "dask", "distributed", "session", "server", "formation_sim"),
    "session": (*WEB, "matplotlib", "dask", "distributed", "server", "formation_sim"),
}
"""What each lower layer loads without: the engine nothing of the web, plots, cluster or the
layers above; the application layer (issue 24) no web framework, no viser, no pydantic."""


def import_all(package: str, first: str = "") -> str:
    return f"""
import importlib, pkgutil, sys
BLOCKED = {BLOCKED[package]!r}
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{package} imported {{name}}")
sys.meta_path.insert(0, Block())
{first}
import {package}
for info in pkgutil.walk_packages({package}.__path__, "{package}."):
    importlib.import_module(info.name)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not loaded, loaded
print(len([m for m in sys.modules if m.startswith("{package}.")]))
"""


@pytest.mark.parametrize("package", ["sim", "session"])
def test_each_layer_loads_without_those_above_it_and_the_web(package):
    done = subprocess.run([sys.executable, "-c", import_all(package)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    modules = [p for p in (ROOT / package).rglob("*.py") if p.name != "__init__.py" or p.parent != ROOT / package]
    assert int(done.stdout) == len(modules)  # every module (bar the package's own __init__)


def test_the_blocking_can_fail():
    """The same check fails for a module that does import the web."""
    for package, first, culprit in (("sim", "import server.app", "server"), ("session", "import viser", "viser")):
        code = import_all(package, first)
        done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
        assert done.returncode != 0 and f"{package} imported {culprit}" in done.stderr


def importers_of(library: str, root: Path = ROOT) -> set[str]:
    """The project modules that import `library` (or a part of it), anywhere in them."""
    found = set()
    for pkg in PACKAGES:
        for path in (root / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom) and node.level == 0
                    else []
                )
                if any(n.split(".")[0] == library for n in names):
                    found.add(module_name(path, root))
    return found


def test_only_the_viser_adapter_imports_viser(tmp_path):
    """viser's API moves between releases: one module (`server/viewer.py`) meets it."""
    assert importers_of("viser") == {"server.viewer"}
    (tmp_path / "server").mkdir()
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir(exist_ok=True)
    (tmp_path / "server" / "routes.py").write_text("def f():\n    from viser import uplot\n")
    assert importers_of("viser", tmp_path) == {"server.routes"}  # the check can fail
