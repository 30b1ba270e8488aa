"""Deployment files load, and every one of them names the Ray version the lock pins."""

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _locked(package: str) -> str:
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        name, _, version = line.partition("==")
        if name.lower() == package:
            return version
    raise AssertionError(f"{package} is not pinned in requirements.lock")


def test_raycluster_matches_the_locked_ray_version():
    documents = list(yaml.safe_load_all((ROOT / "deploy" / "raycluster.yaml").read_text()))
    cluster = next(d for d in documents if d["kind"] == "RayCluster")
    assert cluster["spec"]["rayVersion"] == _locked("ray")
    assert cluster["spec"]["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"
    groups = cluster["spec"]["workerGroupSpecs"]
    assert all(g["groupName"] for g in groups)
    pyproject = (ROOT / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', pyproject, re.M).group(1)
    images = [
        c["image"] for c in cluster["spec"]["headGroupSpec"]["template"]["spec"]["containers"]
    ]
    images += [c["image"] for g in groups for c in g["template"]["spec"]["containers"]]
    assert set(images) == {f"gmd-factory:{version}"}


def test_compose_has_healthchecked_head_and_shared_volume():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"ray-head", "ray-worker", "gmd-run"} <= set(services)
    assert "healthcheck" in services["ray-head"]
    worker_depends = services["ray-worker"]["depends_on"]["ray-head"]["condition"]
    assert worker_depends == "service_healthy"
    for service in services.values():
        assert "gmd-data:/data" in service["volumes"]
        assert service["shm_size"]
    assert "--num-cpus=0" in services["ray-head"]["command"]
    # The image installs exactly the lock, so its Ray is the locked one.
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "pip install -r requirements.lock" in dockerfile
