"""Deployment files load, and every one of them names the Ray version the lock pins."""

import re
import shlex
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
    assert {"ray-head", "ray-worker", "coordinator", "api", "gmd-run"} <= set(services)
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


def _documents(name):
    return list(yaml.safe_load_all((ROOT / "deploy" / name).read_text()))


def _expand(command: str) -> list[str]:
    """A compose command with ${VAR:-default} and ${VAR:?message} given example values."""
    text = re.sub(r"\$\{(\w+):-([^}]*)\}", r"\2", command)
    text = re.sub(r"\$\{(\w+):\?[^}]*\}", "/data/example", text)
    return shlex.split(text)


def test_every_gmd_command_in_compose_and_kubernetes_exists_in_the_cli():
    from gmd.services.cli import build_parser

    parser = build_parser()
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    commands = [
        _expand(service["command"])
        for service in compose["services"].values()
        if service["command"].lstrip().startswith("gmd")
    ]
    for document in _documents("services.yaml"):
        if document["kind"] == "Deployment":
            for container in document["spec"]["template"]["spec"]["containers"]:
                if container.get("command", [""])[0] == "gmd":
                    commands.append(container["command"])
    assert {c[1] for c in commands} >= {"run", "coordinator", "serve"}
    for command in commands:
        parser.parse_args(command[1:])  # exits (fails the test) on an unknown option


def test_compose_and_kubernetes_agree_on_images_ports_and_the_ray_address():
    pyproject = (ROOT / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', pyproject, re.M).group(1)
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert compose["x-gmd-image"]["image"] == f"gmd-factory:${{GMD_VERSION:-{version}}}"
    deployments = {
        d["metadata"]["name"]: d for d in _documents("services.yaml") if d["kind"] == "Deployment"
    }
    for name in ("gmd-coordinator", "gmd-api"):
        (container,) = deployments[name]["spec"]["template"]["spec"]["containers"]
        assert container["image"] == f"gmd-factory:{version}"
    api = deployments["gmd-api"]["spec"]["template"]["spec"]["containers"][0]
    assert api["ports"][0]["containerPort"] == 8000
    assert "8000:8000" in compose["services"]["api"]["ports"]
    assert "--port" in api["command"] and "8000" in api["command"]
    cluster = next(d for d in _documents("raycluster.yaml") if d["kind"] == "RayCluster")
    env = {
        e["name"]: e
        for e in deployments["gmd-coordinator"]["spec"]["template"]["spec"]["containers"][0]["env"]
    }
    assert env["RAY_ADDRESS"]["value"] == f"{cluster['metadata']['name']}-head-svc:6379"
    assert compose["services"]["coordinator"]["environment"]["RAY_ADDRESS"] == "ray-head:6379"
    # Ray's unauthenticated dashboard is published on the host's loopback only.
    assert compose["services"]["ray-head"]["ports"] == ["127.0.0.1:8265:8265"]
    # The API needs its token from the environment; no default secret.
    assert ":?" in compose["services"]["api"]["environment"]["GMD_API__TOKEN"]


RAY_PORTS = {6379, 8265, 10001}


def test_ray_ports_are_never_published_and_every_ray_process_needs_the_token():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    published = {
        name: [str(p) for p in service.get("ports", [])]
        for name, service in compose["services"].items()
    }
    # Only the API to the network; the dashboard on loopback; GCS and client nowhere.
    assert published["api"] == ["8000:8000"]
    assert published["ray-head"] == ["127.0.0.1:8265:8265"]
    for name, ports in published.items():
        for port in ports:
            host_side = port.rsplit(":", 1)[0]
            if any(host_side.endswith(str(p)) for p in RAY_PORTS):
                assert port.startswith("127.0.0.1:"), f"{name} publishes Ray port {port}"
    for name in ("ray-head", "ray-worker", "coordinator", "gmd-run"):
        environment = compose["services"][name]["environment"]
        assert environment["RAY_AUTH_MODE"] == "token", name
        assert environment["RAY_AUTH_TOKEN"].startswith("${RAY_AUTH_TOKEN:?"), name  # required
    assert "RAY_AUTH_TOKEN" not in compose["services"]["api"]["environment"]

    cluster = next(
        d
        for d in yaml.safe_load_all((ROOT / "deploy" / "raycluster.yaml").read_text())
        if d["kind"] == "RayCluster"
    )
    head = cluster["spec"]["headGroupSpec"]
    assert head["serviceType"] == "ClusterIP"
    containers = head["template"]["spec"]["containers"] + [
        c for g in cluster["spec"]["workerGroupSpecs"] for c in g["template"]["spec"]["containers"]
    ]
    services = list(yaml.safe_load_all((ROOT / "deploy" / "services.yaml").read_text()))
    coordinator = next(d for d in services if d["metadata"]["name"] == "gmd-coordinator")
    containers += coordinator["spec"]["template"]["spec"]["containers"]
    for container in containers:
        env = {e["name"]: e for e in container["env"]}
        assert env["RAY_AUTH_MODE"]["value"] == "token", container["name"]
        secret = env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]
        assert secret == {"name": "gmd-factory", "key": "ray-token"}, container["name"]
    secret = next(d for d in services if d["kind"] == "Secret")
    assert "ray-token" in secret["stringData"]
    # No Service of ours exposes anything beyond the cluster but the API's own port.
    for document in services:
        if document["kind"] == "Service":
            assert document["spec"].get("type", "ClusterIP") == "ClusterIP"
            assert not {p["port"] for p in document["spec"]["ports"]} & RAY_PORTS
    policy = next(d for d in services if d["kind"] == "NetworkPolicy")
    assert policy["spec"]["podSelector"]["matchLabels"]["ray.io/node-type"] == "head"
    assert {p["port"] for p in policy["spec"]["ingress"][0]["ports"]} == RAY_PORTS
