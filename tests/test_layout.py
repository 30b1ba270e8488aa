"""The house rules: the import directions of docs/architecture.md, and the API's published
schema."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gmd.services.api.main import create_app
from gmd.services.settings import ApiSettings, Settings

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
PACKAGES = ("benchmarks", "services", "workers", "evaluator", "schema")


def _lint_imports(cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = {"PATH": str(LINT_IMPORTS.parent)}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", "pyproject.toml", "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_every_layer_imports_only_the_layers_below_it():
    run = _lint_imports(ROOT)
    assert run.returncode == 0, run.stdout[-3000:]
    assert "0 broken" in run.stdout


@pytest.mark.parametrize(
    "module, planted, reported",
    [
        # upwards, across the layers
        ("schema/tables.py", "from gmd.services.settings import Settings", "gmd.services"),
        # the service reaching for a benchmark (the CLI finds them by entry point instead)
        ("services/cli.py", "from gmd.benchmarks import machine", "gmd.benchmarks"),
        # the judge reading the metrics, or running the PyBullet trials
        ("workers/judge.py", "from gmd.workers.metrics import MetricStore", "gmd.workers.metrics"),
        ("workers/judge.py", "import pybullet", "pybullet"),
        (
            "workers/judge_attempts.py",
            "from gmd.workers.trials import TrialParams",
            "gmd.workers.trials",
        ),
    ],
)
def test_a_forbidden_import_breaks_a_contract(tmp_path, module, planted, reported):
    # A copy of the five packages as a plain `gmd` package, which PYTHONPATH puts ahead of
    # the editable install, with one import the design forbids.
    for name in PACKAGES:
        shutil.copytree(
            ROOT / name, tmp_path / "gmd" / name, ignore=shutil.ignore_patterns("*.pyc")
        )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / "gmd" / module
    target.write_text(target.read_text() + f"\n{planted}\n")
    run = _lint_imports(tmp_path, pythonpath=tmp_path)
    assert run.returncode == 1, run.stdout[-3000:]
    assert "1 broken" in run.stdout
    importer = "gmd." + module.removesuffix(".py").replace("/", ".")
    assert f"{importer} -> {reported}" in run.stdout


def test_the_openapi_schema_is_the_published_one():
    """Paths, operation ids and models as published (tests/data/openapi-v1.json). A change
    to the API is deliberate: regenerate the file with

        python -c "import json; from gmd.services.api.main import create_app; \\
        from gmd.services.settings import Settings, ApiSettings; \\
        print(json.dumps(create_app(Settings(api=ApiSettings(dev_mode=True))).openapi(), \\
        indent=1, sort_keys=True))" > tests/data/openapi-v1.json
    """
    app = create_app(Settings(api=ApiSettings(dev_mode=True)))
    published = json.loads((ROOT / "tests" / "data" / "openapi-v1.json").read_text())
    assert app.openapi() == published
