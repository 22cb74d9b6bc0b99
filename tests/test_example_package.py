"""The example plug-in package (issue 33, item 4), installed as a user would and benchmarked with one
command: ``examples/hydra_plugins_example`` is pip-installed into a fresh target folder (no deps, no
build isolation: nothing is downloaded), and a subprocess with only that folder added finds its entry
points (``tiny-pp``, ``mpda``) by name and plays a bench row with each."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "examples" / "hydra_plugins_example"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    target = tmp_path_factory.mktemp("site")
    source = tmp_path_factory.mktemp("src") / PACKAGE.name  # a copy: setuptools leaves build/ in what it builds
    shutil.copytree(PACKAGE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    done = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(target), str(source)],
                          capture_output=True, text=True, cwd=source.parent, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(target), *filter(None, [os.environ.get("PYTHONPATH")])]),
               OMP_NUM_THREADS="1")
    env["HYDRA_EXAMPLE_SOURCE"] = str(source)
    return env


def _run(env: dict[str, str], *args: str, timeout: int = 280) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)


def test_the_installed_package_registers_its_plugins(installed: dict[str, str]) -> None:
    code = ("from hydra_env.perception.plugin_models import plugins, load_plugin; from hydra_env.perception import zoo;"
            "print(plugins('detector')['tiny-pp'], plugins('fusion operator')['mpda']);"
            "d = load_plugin('detector', 'tiny-pp', device='cpu'); print(d.info.feature_channels, d.info.feature_grid.nx);"
            "f = load_plugin('fusion operator', 'mpda', ego=zoo.card('pp-d0-s0').info, device='cpu'); print(f.info.name)")
    done = _run(installed, "-c", code)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("\n")[:3] == ["hydra_plugins_example.detector:make_detector "
                                           "hydra_plugins_example.mpda:make_mpda", "32 96", "pp-d0-s0"]
    listed = _run(installed, "-m", "hydra_env.cli", "zoo")
    assert listed.returncode == 0, listed.stderr[-2000:]
    rows = [ln.split()[:3] for ln in listed.stdout.splitlines() if ln.startswith(("plugin:tiny-pp", "mpda "))]
    assert rows == [["plugin:tiny-pp", "hydra_env.detectors", "hydra_plugins_example.detector:make_detector"],
                    ["mpda", "hydra_env.fusion", "hydra_plugins_example.mpda:make_mpda"]]


def test_one_command_benchmarks_the_example_plugins(installed: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "bench"
    kinds = "pp-d0-s0,plugin:tiny-pp,pp-d1-s1"
    done = _run(installed, "-m", "hydra_env.cli", "bench", "--preset", "latent", "--policies", "intermediate", "hydra",
                "--noise", "0", "--frames", "2", "--worlds", "1", "--first-world", "7001", "--workers", "1",
                "--bootstrap", "20", "--quiet", "--collaborators", kinds, "--fusion", "default,mpda", "--out", str(out))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "plug-in fusion operator 'mpda': hydra_plugins_example.mpda:make_mpda" in done.stdout
    assert "plug-in detector 'tiny-pp': hydra_plugins_example.detector:make_detector" in done.stdout
    rows = json.loads((out / "results.json").read_text())["per_world"]
    ap = {(r["tag"], r["policy"]): r["ap@0.5"] for r in rows}
    tags = {f"kinds={kinds} fusion=default", f"kinds={kinds} fusion=mpda"}
    assert set(ap) == {(t, p) for t in tags for p in ("intermediate", "hydra")}
    assert all(0.0 <= v <= 1.0 for v in ap.values())
    assert ap[(f"kinds={kinds} fusion=default", "intermediate")] != ap[(f"kinds={kinds} fusion=mpda", "intermediate")]
    assert "fusion=mpda" in (out / "report.md").read_text()


def test_the_packages_own_tests_pass_where_it_is_installed(installed: dict[str, str]) -> None:
    tests = Path(installed["HYDRA_EXAMPLE_SOURCE"]) / "tests"
    done = _run(installed, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=", str(tests))
    assert done.returncode == 0, done.stdout[-3000:]
    assert " passed" in done.stdout and " skipped" not in done.stdout  # installed: nothing to skip
