"""A non-editable install serves the page and runs the scenarios from any directory: the
page and the scenarios were found as the checkout's folders beside the package, so
`pip install .` could neither serve nor bench."""

import shutil
import subprocess
import sys
import sysconfig
import time
import urllib.request
from pathlib import Path

import pytest

from server.local import free_port

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow  # builds and installs the package


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv with the project installed from a copy of its files (not editable); its
    dependencies are taken from the test's own environment through a .pth line."""
    tmp = tmp_path_factory.mktemp("wheel")
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    src = tmp / "src"
    for name in files:
        if (ROOT / name).is_symlink() or not (ROOT / name).is_file():
            continue
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, src / name)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    site = next((venv / "lib").glob("python3*/site-packages"))
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", str(src)]
    subprocess.run(pip, check=True, capture_output=True)
    return venv


def test_the_install_is_the_copy_not_the_checkout(installed):
    where = subprocess.run(
        [str(installed / "bin" / "python"), "-c", "import sim, server; print(sim.__file__, server.__file__)"],
        capture_output=True,
        text=True,
        cwd="/",
        check=True,
    ).stdout
    assert str(installed) in where and str(ROOT) not in where


@pytest.mark.parametrize("name", ["scenarios/example1.toml", "example2"])
def test_run_a_bundled_scenario_from_another_directory(installed, tmp_path, name):
    done = subprocess.run(
        [str(installed / "bin" / "formation-sim"), "run", name, "--out", "out", "--duration", "3"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "out" / "log.npz").stat().st_size > 1000
    # The replay page's template and libraries are in the wheel too.
    export = [str(installed / "bin" / "formation-sim"), "export", "out", "--html", "run.html"]
    done = subprocess.run(export, cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "OrbitControls" in (tmp_path / "run.html").read_text()


def test_serve_the_page_from_another_directory(installed, tmp_path):
    port = free_port()
    cmd = [str(installed / "bin" / "formation-sim"), "serve", "--port", str(port), "--viser-port", str(free_port())]
    log = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    try:
        page = None
        for _ in range(150):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as response:
                    page = response.read().decode()
                    break
            except OSError:
                time.sleep(0.2)
        assert page is not None and "formation-sim" in page, (tmp_path / "serve.log").read_text()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/scenarios", timeout=5) as response:
            assert "example1" in response.read().decode()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        log.close()
