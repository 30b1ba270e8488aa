"""Deployment files load, validate against their schemas, name the Ray version the lock
pins, and keep the security rules of docs/services.md: non-root containers with limits, no
secret in a manifest, Ray's ports reachable only from the pods that need them."""

import copy
import re
import shlex
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
# The KubeRay CRD, vendored (deploy/schemas/README.md says where it comes from).
SCHEMAS = ROOT / "deploy" / "schemas"
GiB = 1024**3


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
    # KubeRay runs the autoscaler sidecar from the head's image unless told otherwise.
    assert "image" not in cluster["spec"].get("autoscalerOptions", {})


def test_compose_has_healthchecked_head_and_shared_volume():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"ray-head", "ray-worker", "coordinator", "api", "gmd-run"} <= set(services)
    # The head is healthy once a worker joined it: workers wait only for it to start (or
    # they would wait for themselves), the coordinator for it to be healthy.
    assert "gmd.services.ray_health" in services["ray-head"]["healthcheck"]["test"]
    depends = {
        name: services[name]["depends_on"]["ray-head"]["condition"]
        for name in ("ray-worker", "coordinator")
    }
    assert depends == {"ray-worker": "service_started", "coordinator": "service_healthy"}
    for service in services.values():
        assert "gmd-data:/data" in service["volumes"]
        assert service["shm_size"]
    assert "--num-cpus=0" in services["ray-head"]["command"]
    # The image installs exactly the runtime lock, so its Ray is the locked one.
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    assert re.search(r"pip install \$\{PIP_INDEX\} .*-r requirements-runtime\.lock", dockerfile)


def _documents(name):
    return list(yaml.safe_load_all((ROOT / "deploy" / name).read_text()))


def _all_documents():
    return [d for path in sorted((ROOT / "deploy").glob("*.yaml")) for d in _documents(path.name)]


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
    # Ray Client addresses: the coordinator's pod or container runs no raylet of its own.
    assert env["RAY_ADDRESS"]["value"] == f"ray://{cluster['metadata']['name']}-head-svc:10001"
    assert compose["services"]["coordinator"]["environment"]["RAY_ADDRESS"] == (
        "ray://ray-head:10001"
    )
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
    # The autoscaler sidecar KubeRay adds to the head pod connects to the GCS as well.
    containers.append({"name": "autoscaler", **cluster["spec"]["autoscalerOptions"]})
    services = list(yaml.safe_load_all((ROOT / "deploy" / "services.yaml").read_text()))
    coordinator = next(d for d in services if d["metadata"]["name"] == "gmd-coordinator")
    containers += coordinator["spec"]["template"]["spec"]["containers"]
    for container in containers:
        env = {e["name"]: e for e in container["env"]}
        assert env["RAY_AUTH_MODE"]["value"] == "token", container["name"]
        secret = env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]
        assert secret == {"name": "gmd-factory", "key": "ray-token"}, container["name"]
    # The operator creates the ray-token (services.yaml's opening comment says how).
    assert "ray-token" in _secret_literals()
    # No Service of ours exposes anything beyond the cluster but the API's own port.
    for document in services:
        if document["kind"] == "Service":
            assert document["spec"].get("type", "ClusterIP") == "ClusterIP"
            assert not {p["port"] for p in document["spec"]["ports"]} & RAY_PORTS


# --- Schemas ---------------------------------------------------------------------------------


def test_compose_file_is_valid_against_the_compose_spec():
    result = subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec"]
        + [str(ROOT / "docker-compose.yml")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_kubernetes_objects_are_valid_against_the_kubernetes_schemas():
    import kubernetes_validate

    version = kubernetes_validate.latest_version()  # the newest schemas the package ships
    documents = [d for d in _all_documents() if d["kind"] != "RayCluster"]
    assert {"Deployment", "Service", "PersistentVolumeClaim", "NetworkPolicy"} <= {
        d["kind"] for d in documents
    }
    for document in documents:
        # strict=True is the CLI's --strict: unknown fields are errors. An unknown kind
        # raises SchemaNotFoundError (the CLI only warns about one).
        kubernetes_validate.validate(document, version, strict=True)
    # The check itself rejects a misspelt field.
    deployment = copy.deepcopy(next(d for d in documents if d["kind"] == "Deployment"))
    deployment["spec"]["template"]["spec"]["containers"][0]["securityContext"]["runAsNonroot"] = 1
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, version, strict=True)


def _closed(schema):
    """``schema`` with every object schema that lists properties closed to other fields, as
    the API server prunes unknown fields (unless x-kubernetes-preserve-unknown-fields)."""
    if not isinstance(schema, dict):
        return schema
    out = dict(schema)
    if isinstance(schema.get("properties"), dict):
        out["properties"] = {name: _closed(s) for name, s in schema["properties"].items()}
        if not schema.get("x-kubernetes-preserve-unknown-fields"):
            out.setdefault("additionalProperties", False)
    if isinstance(schema.get("additionalProperties"), dict):
        out["additionalProperties"] = _closed(schema["additionalProperties"])
    if isinstance(schema.get("items"), dict):
        out["items"] = _closed(schema["items"])
    for keyword in ("anyOf", "allOf", "oneOf"):
        if keyword in schema:
            out[keyword] = [_closed(s) for s in schema[keyword]]
    if "not" in schema:
        out["not"] = _closed(schema["not"])
    return out


def _raycluster_validator(cluster):
    path = SCHEMAS / "ray.io_rayclusters.yaml"
    # libyaml where PyYAML has it: the CRD is nearly 1 MB of YAML.
    crd = yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    group, _, version = cluster["apiVersion"].partition("/")
    assert (group, cluster["kind"]) == (crd["spec"]["group"], crd["spec"]["names"]["kind"])
    (served,) = [v for v in crd["spec"]["versions"] if v["name"] == version and v["served"]]
    return jsonschema.Draft7Validator(_closed(served["schema"]["openAPIV3Schema"]))


def test_raycluster_is_valid_against_the_kuberay_crd():
    cluster = next(d for d in _documents("raycluster.yaml") if d["kind"] == "RayCluster")
    validator = _raycluster_validator(cluster)
    errors = [f"{'.'.join(map(str, e.path))}: {e.message}" for e in validator.iter_errors(cluster)]
    assert not errors, "\n".join(errors)
    # The closed schema rejects a misspelt field deep in a pod template.
    broken = copy.deepcopy(cluster)
    broken["spec"]["workerGroupSpecs"][0]["template"]["spec"]["securityContext"]["runAsNonroot"] = 1
    assert list(validator.iter_errors(broken))


# --- Secrets ---------------------------------------------------------------------------------


def _secret_literals() -> dict[str, str]:
    """The keys and values of the `kubectl create secret` command in services.yaml's opening
    comment, as the shell passes them."""
    header = []
    for line in (ROOT / "deploy" / "services.yaml").read_text().splitlines():
        if not line.startswith("#"):
            break
        header.append(line.lstrip("#").strip())
    start = next(
        (i for i, line in enumerate(header) if "kubectl create secret generic" in line), None
    )
    assert start is not None, "services.yaml must open with the kubectl create secret command"
    command = [header[start]]
    while command[-1].endswith("\\"):
        command[-1] = command[-1][:-1]
        command.append(header[start + len(command)])
    words = shlex.split(" ".join(command))
    assert words[:5] == ["kubectl", "create", "secret", "generic", "gmd-factory"], words
    literals = [w.removeprefix("--from-literal=") for w in words[5:]]
    assert all(w.startswith("--from-literal=") for w in words[5:]), words
    return dict(literal.split("=", 1) for literal in literals)


def _secret_refs(node):
    if isinstance(node, dict):
        if "secretKeyRef" in node:
            yield node["secretKeyRef"]
        for value in node.values():
            yield from _secret_refs(value)
    elif isinstance(node, list):
        for value in node:
            yield from _secret_refs(value)


def test_no_secret_values_in_the_manifests_and_the_command_creates_every_key():
    documents = _all_documents()
    assert not [d for d in documents if d["kind"] == "Secret"], "a Secret object in deploy/"
    refs = list(_secret_refs(documents))
    assert {r["name"] for r in refs} == {"gmd-factory"}
    keys = {r["key"] for r in refs}
    assert keys == {"api-token", "ray-token", "database-url", "postgres-password"}
    literals = _secret_literals()
    assert set(literals) == keys
    # Tokens from a random source, 64 hex characters (the API refuses fewer than 32).
    for token in ("api-token", "ray-token"):
        assert literals[token] == "$(openssl rand -hex 32)", token
    assert "$PGPASS" in literals["database-url"] and "$PGPASS" in literals["postgres-password"]


# --- Pods: security contexts, writable mounts, resources ------------------------------------


def _dockerfile_instructions() -> list[tuple[str, str]]:
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#")]
    joined = re.sub(r"\\\n", " ", "\n".join(lines))
    return [
        (line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line else "")
        for line in (raw.strip() for raw in joined.splitlines())
        if line
    ]


def _image_user() -> tuple[int, int]:
    instruction, argument = _dockerfile_instructions()[-1]
    assert instruction == "USER", "the Dockerfile must end with USER"
    uid, _, gid = argument.partition(":")
    # Numeric, or Kubernetes' runAsNonRoot cannot verify it.
    assert uid.isdigit() and gid.isdigit(), argument
    return int(uid), int(gid)


def test_dockerfile_ends_as_a_non_root_user_that_owns_what_it_writes():
    uid, gid = _image_user()
    assert uid != 0 and gid != 0
    runs = " ".join(arg for instruction, arg in _dockerfile_instructions() if instruction == "RUN")
    assert f"groupadd --gid {gid} gmd" in runs
    assert re.search(rf"useradd --uid {uid} --gid {gid} .*gmd", runs)
    assert re.search(rf"chown -R {uid}:{gid} /data /home/gmd", runs)
    assert "-r requirements-runtime.lock" in runs


def _pods():
    """(name, pod spec, containers, uid, gid) of every pod the manifests make, with the
    containers KubeRay adds from the RayCluster's fields."""
    uid, gid = _image_user()
    pods = []
    for document in _all_documents():
        if document["kind"] == "Deployment":
            spec = document["spec"]["template"]["spec"]
            (image,) = {c["image"] for c in spec["containers"]}
            ids = (999, 999) if image.startswith("postgres:") else (uid, gid)
            pods.append((document["metadata"]["name"], spec, spec["containers"], *ids))
        elif document["kind"] == "RayCluster":
            head = document["spec"]["headGroupSpec"]["template"]["spec"]
            options = document["spec"]["autoscalerOptions"]
            autoscaler = {
                "name": "autoscaler",
                "securityContext": options["securityContext"],
                "resources": options["resources"],
                # KubeRay mounts the head's ray-logs volume on the sidecar's /tmp/ray.
                "volumeMounts": options["volumeMounts"]
                + [{"name": "ray-logs", "mountPath": "/tmp/ray"}],
            }
            assert document["spec"]["enableInTreeAutoscaling"]
            pods.append(("ray-head", head, head["containers"] + [autoscaler], uid, gid))
            for group in document["spec"]["workerGroupSpecs"]:
                spec = group["template"]["spec"]
                pods.append((group["groupName"], spec, spec["containers"], uid, gid))
    assert {name for name, *_ in pods} >= {
        "gmd-postgres",
        "gmd-coordinator",
        "gmd-api",
        "ray-head",
        "cpu-workers",
    }
    return pods


def test_every_pod_and_container_runs_non_root_without_privileges_on_a_read_only_root():
    for name, spec, containers, uid, gid in _pods():
        pod = spec.get("securityContext", {})
        assert pod.get("runAsNonRoot") is True, name
        assert (pod.get("runAsUser"), pod.get("runAsGroup")) == (uid, gid), name
        assert pod.get("seccompProfile") == {"type": "RuntimeDefault"}, name
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        if "gmd-data" in volumes:
            assert pod.get("fsGroup") == gid, name  # the shared volume's group
        assert not spec.get("hostNetwork") and not spec.get("hostPID"), name
        for container in containers + spec.get("initContainers", []):
            where = f"{name}/{container['name']}"
            context = container.get("securityContext")
            assert context, f"{where} has no securityContext"
            assert context.get("runAsNonRoot") is True, where
            assert (context.get("runAsUser"), context.get("runAsGroup")) == (uid, gid), where
            assert context.get("allowPrivilegeEscalation") is False, where
            assert context.get("capabilities", {}).get("drop") == ["ALL"], where
            assert not context.get("capabilities", {}).get("add"), where
            assert not context.get("privileged"), where
            assert context.get("seccompProfile") == {"type": "RuntimeDefault"}, where
            # Every container here can run read-only: a new exception needs a comment in the
            # manifest and a line here.
            assert context.get("readOnlyRootFilesystem") is True, where
            mounts = {m["mountPath"]: m["name"] for m in container.get("volumeMounts", [])}
            for volume in mounts.values():
                assert volume in volumes, f"{where} mounts {volume}, which {name} lacks"
                if "emptyDir" in volumes[volume]:
                    assert volumes[volume]["emptyDir"].get("sizeLimit"), f"{name}/{volume}"
            # Where each process writes on a read-only root.
            needed = {"/tmp"}
            if container.get("image", "gmd-factory").startswith("gmd-factory"):
                if container["name"] != "autoscaler":
                    needed |= {"/data", "/home/gmd/.cache"}
                if container["name"] != "api":  # every Ray process, the driver included
                    needed |= {"/tmp/ray"}
            else:
                needed |= {"/var/run/postgresql", "/var/lib/postgresql/data"}
            assert needed <= set(mounts), f"{where} lacks writable {needed - set(mounts)}"


_UNITS = {
    "": 1,
    "m": 1e-3,
    "k": 1e3,
    "M": 1e6,
    "G": 1e9,
    "T": 1e12,
    "Ki": 1024,
    "Mi": 1024**2,
    "Gi": 1024**3,
    "Ti": 1024**4,
}


def _quantity(value) -> float:
    """A Kubernetes quantity ("500m", "4", "22Gi") as a number (cores or bytes)."""
    number, unit = re.fullmatch(r"([0-9.]+)([A-Za-z]*)", str(value)).groups()
    return float(number) * _UNITS[unit]


def test_every_container_has_cpu_and_memory_requests_and_limits():
    for name, _, containers, *_ in _pods():
        for container in containers:
            where = f"{name}/{container['name']}"
            resources = container.get("resources", {})
            for resource in ("cpu", "memory"):
                request = resources.get("requests", {}).get(resource)
                limit = resources.get("limits", {}).get(resource)
                assert request and limit, f"{where} needs a {resource} request and limit"
                assert _quantity(request) <= _quantity(limit), f"{where} {resource}"


def test_a_ray_worker_pod_holds_num_cpus_mesh_sandboxes_at_once():
    from gmd.workers.meshes import LoadLimits

    # What one task may hold: its mesh sandbox and its worker process (~1 GiB).
    per_task = LoadLimits().sandbox_memory_bytes + 1 * GiB
    cluster = next(d for d in _documents("raycluster.yaml") if d["kind"] == "RayCluster")
    for group in cluster["spec"]["workerGroupSpecs"]:
        params = group["rayStartParams"]
        # Set explicitly: Ray would otherwise count the node's CPUs.
        num_cpus = int(params["num-cpus"])
        spec = group["template"]["spec"]
        container = spec["containers"][0]
        resources = container["resources"]
        assert _quantity(resources["limits"]["cpu"]) == num_cpus, group["groupName"]
        assert _quantity(resources["requests"]["cpu"]) == num_cpus, group["groupName"]
        # Memory-backed emptyDirs (/dev/shm, the object store) count against the limit.
        volumes = {v["name"]: v for v in spec["volumes"]}
        in_memory = {
            m["mountPath"]: _quantity(volumes[m["name"]]["emptyDir"]["sizeLimit"])
            for m in container["volumeMounts"]
            if volumes[m["name"]].get("emptyDir", {}).get("medium") == "Memory"
        }
        needed = num_cpus * per_task + sum(in_memory.values())
        for kind in ("requests", "limits"):
            memory = _quantity(resources[kind]["memory"])
            assert memory >= needed, f"{group['groupName']} {kind}: {memory / GiB} GiB"
        # The object store fits its /dev/shm (Ray falls back to disk beyond 95% of it).
        assert int(params["object-store-memory"]) <= 0.95 * in_memory["/dev/shm"]

    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    worker = compose["services"]["ray-worker"]
    flags = dict(arg[2:].split("=", 1) for arg in shlex.split(worker["command"]) if "=" in arg)
    num_cpus = int(flags["num-cpus"])
    limits = worker["deploy"]["resources"]["limits"]
    assert float(limits["cpus"]) == num_cpus
    # /dev/shm and tmpfs mounts live in the container's memory too.
    shm = _compose_bytes(worker["shm_size"])
    tmpfs = sum(_compose_bytes(_tmpfs_options(t)["size"]) for t in worker["tmpfs"])
    assert _compose_bytes(limits["memory"]) >= num_cpus * per_task + shm + tmpfs
    assert int(flags["object-store-memory"]) <= 0.95 * shm


# --- Compose ---------------------------------------------------------------------------------


def _compose_bytes(value) -> int:
    """Docker's sizes ("2gb", "14g", "256m"): binary multiples, as Docker reads them."""
    number, unit = re.fullmatch(r"([0-9.]+)\s*([kmgt]?)i?b?", str(value).lower()).groups()
    return int(float(number) * 1024 ** " kmgt".index(unit or " "))


def _tmpfs_options(entry: str) -> dict:
    path, _, options = entry.partition(":")
    return {"path": path, **dict(o.split("=", 1) for o in options.split(",") if "=" in o)}


def test_every_compose_service_runs_non_root_without_privileges_within_limits():
    uid, gid = _image_user()
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    for name, service in compose["services"].items():
        assert service.get("user") == f"{uid}:{gid}", name
        assert service.get("read_only") is True, name
        tmpfs = {_tmpfs_options(t)["path"]: _tmpfs_options(t) for t in service.get("tmpfs", [])}
        assert "/tmp" in tmpfs and "/home/gmd/.cache" in tmpfs, name
        assert all("size" in options for options in tmpfs.values()), name  # bounded
        assert service.get("cap_drop") == ["ALL"], name
        assert not service.get("cap_add") and not service.get("privileged"), name
        assert "no-new-privileges:true" in service.get("security_opt", []), name
        resources = service.get("deploy", {}).get("resources", {})
        limits, reservations = resources.get("limits", {}), resources.get("reservations", {})
        for key in ("cpus", "memory"):
            assert key in limits and key in reservations, f"{name} needs {key} limits"
        assert float(reservations["cpus"]) <= float(limits["cpus"]), name
        assert _compose_bytes(reservations["memory"]) <= _compose_bytes(limits["memory"]), name


# --- NetworkPolicies -------------------------------------------------------------------------


def _selects(selector: dict, labels: dict) -> bool:
    if any(labels.get(k) != v for k, v in selector.get("matchLabels", {}).items()):
        return False
    for expression in selector.get("matchExpressions", []):
        key, operator, values = expression["key"], expression["operator"], expression.get("values")
        present = key in labels
        if not {
            "In": present and labels.get(key) in (values or []),
            "NotIn": not present or labels[key] not in (values or []),
            "Exists": present,
            "DoesNotExist": not present,
        }[operator]:
            return False
    return True


def _admits(rule: dict, source: dict, port: int) -> bool:
    """Whether an ingress rule lets a pod of this namespace with labels ``source`` in on a
    TCP ``port``. Peers by namespace or address count as admitting anyone."""
    peers = rule.get("from") or [{}]
    peer_ok = any(
        "ipBlock" in peer
        or "namespaceSelector" in peer
        or _selects(peer.get("podSelector", {}), source)
        for peer in peers
    )
    ports = rule.get("ports") or [{}]
    port_ok = any(
        p.get("protocol", "TCP") == "TCP"
        and (
            "port" not in p
            or isinstance(p["port"], str)  # a named port: count it as any
            or p["port"] <= port <= p.get("endPort", p["port"])
        )
        for p in ports
    )
    return peer_ok and port_ok


def _reachable(policies, target: dict, source: dict, port: int) -> bool:
    """NetworkPolicy semantics within one namespace: a pod no Ingress policy selects takes
    every connection; otherwise the union of the rules of the policies that select it."""
    selecting = [
        p
        for p in policies
        if _selects(p["spec"]["podSelector"], target)
        and "Ingress" in p["spec"].get("policyTypes", ["Ingress"])
    ]
    if not selecting:
        return True
    return any(
        _admits(rule, source, port) for p in selecting for rule in p["spec"].get("ingress", [])
    )


def test_network_policies_admit_only_the_pods_that_need_each_port():
    documents = _all_documents()
    policies = [d for d in documents if d["kind"] == "NetworkPolicy"]
    templates = {
        d["metadata"]["name"]: d["spec"]["template"]["metadata"]["labels"]
        for d in documents
        if d["kind"] == "Deployment"
    }
    coordinator, api, postgres = (
        templates[n] for n in ("gmd-coordinator", "gmd-api", "gmd-postgres")
    )
    cluster = next(d for d in documents if d["kind"] == "RayCluster")
    # The labels KubeRay puts on the cluster's pods.
    name = cluster["metadata"]["name"]
    head = {"ray.io/cluster": name, "ray.io/node-type": "head", "ray.io/group": "headgroup"}
    workers = [
        {"ray.io/cluster": name, "ray.io/node-type": "worker", "ray.io/group": g["groupName"]}
        for g in cluster["spec"]["workerGroupSpecs"]
    ]
    stranger = {"app": "something-else"}
    other_cluster = {"ray.io/cluster": "another", "ray.io/node-type": "worker"}
    picked = 43117  # a node-manager, object-manager or worker port Ray chose at start

    # PostgreSQL: the coordinator and the API, on 5432 only.
    for client in (coordinator, api):
        assert _reachable(policies, postgres, client, 5432)
        assert not _reachable(policies, postgres, client, 5433)
    for other in (head, *workers, stranger):
        assert not _reachable(policies, postgres, other, 5432), other

    # The Ray head: this cluster's pods and the coordinator, on all of Ray's ports.
    for port in (*RAY_PORTS, 8080, picked):
        for peer in (*workers, coordinator):
            assert _reachable(policies, head, peer, port), (peer, port)
        for other in (api, postgres, stranger, other_cluster):
            assert not _reachable(policies, head, other, port), (other, port)

    # The workers: the head, the other workers and the coordinator, on the ports Ray picks.
    for worker in workers:
        for peer in (head, *workers, coordinator):
            assert _reachable(policies, worker, peer, picked), peer
        for other in (api, postgres, stranger, other_cluster):
            assert not _reachable(policies, worker, other, picked), other

    # The API stays open to the ingress controller, on its port.
    assert _reachable(policies, api, stranger, 8000)


def test_the_image_and_the_makefile_install_the_same_system_libraries():
    """pyrender needs EGL and Mesa, and pyglet loads GLU when pyrender imports it: a
    library one of them lacks fails every object there ("Library GLU not found")."""
    makefile = (ROOT / "Makefile").read_text()
    make_packages = set(re.search(r"^EGL_PACKAGES := (.+)$", makefile, re.M).group(1).split())
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    installed = re.search(r"apt-get install -y --no-install-recommends \\\s+([^\\]+)\\", dockerfile)
    image_packages = set(installed.group(1).split())
    assert "libglu1-mesa" in make_packages
    assert make_packages <= image_packages
    # The build context holds what the Dockerfile copies, and no repository history.
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    ignored = [line.strip() for line in lines if line.strip() and not line.startswith("#")]
    assert ignored[0] == "*" and "!.git" not in ignored  # everything out, then what is used
    copied = re.findall(r"^COPY (?!--from=)(.+) \S+$", dockerfile, re.M)  # not stage to stage
    for sources in copied:
        for source in sources.split():
            assert f"!{source}" in ignored, f"{source} is copied but left out of the context"


def test_compose_keeps_the_api_off_rays_network():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    networks = {
        name: set(service.get("networks", ["default"])) for name, service in services.items()
    }
    assert networks["api"] == {"api"}
    assert networks["coordinator"] == {"ray", "api"}
    assert networks["ray-head"] == networks["ray-worker"] == networks["gmd-run"] == {"ray"}
    assert set(compose["networks"]) == {"ray", "api"}


def _leaves(policies, source: dict, target: dict, port: int, protocol: str = "TCP") -> bool:
    """NetworkPolicy egress semantics: a pod no Egress policy selects may connect anywhere;
    otherwise the union of the selecting policies' rules. ``target`` labels may name its
    namespace under ``namespace`` (labels of the namespace, for a namespaceSelector); a pod
    without it is in this namespace."""
    selecting = [
        p
        for p in policies
        if _selects(p["spec"]["podSelector"], source) and "Egress" in p["spec"]["policyTypes"]
    ]
    if not selecting:
        return True
    here = "namespace" not in target

    def peer_ok(peer: dict) -> bool:
        if "ipBlock" in peer:
            return True
        if "namespaceSelector" in peer:
            if here or not _selects(peer["namespaceSelector"], target["namespace"]):
                return False
        elif not here:
            return False
        return _selects(peer.get("podSelector", {}), target)

    def port_ok(rule: dict) -> bool:
        return any(
            p.get("protocol", "TCP") == protocol and p.get("port", port) == port
            for p in rule.get("ports") or [{}]
        )

    return any(
        any(peer_ok(peer) for peer in rule.get("to") or [{}]) and port_ok(rule)
        for p in selecting
        for rule in p["spec"].get("egress", [])
    )


def test_network_policies_deny_by_default_and_limit_what_leaves_each_pod():
    documents = _all_documents()
    policies = [d for d in documents if d["kind"] == "NetworkPolicy"]
    assert any(p["spec"]["podSelector"] == {} and not p["spec"].get("ingress") for p in policies)
    labels = {
        d["metadata"]["name"]: d["spec"]["template"]["metadata"]["labels"]
        for d in documents
        if d["kind"] == "Deployment"
    }
    coordinator, api, postgres = (labels[n] for n in ("gmd-coordinator", "gmd-api", "gmd-postgres"))
    head = {"ray.io/cluster": "gmd-factory", "ray.io/node-type": "head"}
    worker = {"ray.io/cluster": "gmd-factory", "ray.io/node-type": "worker"}
    dns = {"k8s-app": "kube-dns", "namespace": {"kubernetes.io/metadata.name": "kube-system"}}
    elsewhere = {"app": "anything", "namespace": {"kubernetes.io/metadata.name": "other"}}
    stranger = {"app": "something-else"}
    for pod in (coordinator, api, postgres, head, worker):
        assert _leaves(policies, pod, dns, 53, "UDP"), pod
        assert not _leaves(policies, pod, elsewhere, 443), pod
        assert not _leaves(policies, pod, stranger, 80), pod
    assert _leaves(policies, api, postgres, 5432) and not _leaves(policies, api, head, 10001)
    for port in (10001, 6379, 43117):
        assert _leaves(policies, coordinator, head, port)
        assert _leaves(policies, coordinator, worker, port)
        assert _leaves(policies, worker, head, port) and _leaves(policies, head, worker, port)
    assert _leaves(policies, coordinator, postgres, 5432)
    for pod in (head, worker, postgres):
        assert not _leaves(policies, pod, postgres if pod is not postgres else head, 5432)
    # Nothing reaches the coordinator; the API is reached on its port only.
    assert not _reachable(policies, coordinator, stranger, 8000)
    assert not _reachable(policies, coordinator, head, 43117)
    assert _reachable(policies, api, stranger, 8000) and not _reachable(policies, api, stranger, 22)


def test_the_image_installs_the_runtime_and_none_of_the_tools():
    def pins(name):
        lines = (ROOT / name).read_text().splitlines()
        return dict(line.split("==", 1) for line in lines if "==" in line and line[0] != "#")

    def norm(name):
        return re.sub(r"[-_.]+", "-", name).lower()

    full, runtime = pins("requirements.lock"), pins("requirements-runtime.lock")
    assert runtime.items() <= full.items()  # the same versions as the tested set
    runtime_names = {norm(n) for n in runtime}
    tools = {"pytest", "ruff", "playwright", "schemathesis", "datasets", "hypothesis", "torch"}
    assert not runtime_names & tools
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for requirement in project["dependencies"]:
        name = norm(re.match(r"[A-Za-z0-9_.\-]+", requirement).group(0))
        assert name in runtime_names, f"{name} is a dependency but not in the runtime lock"


def test_the_image_copies_every_folder_of_the_package():
    import tomllib

    folders = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-dir"
    ].values()
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    copied = {
        source
        for sources in re.findall(r"^COPY (.+) \S+$", dockerfile, re.M)
        for source in sources.split()
    }
    assert set(folders) <= copied, set(folders) - copied


# What `ray status` printed on the image's Ray (2.60) for a head and one worker, with a
# pending node added: the health check counts the nodes that are up, and only those.
RAY_STATUS = """======== Autoscaler status: 2026-12-24 08:11:06.675084 ========
Node status
---------------------------------------------------------------
Active:
 1 node_cc02e4fe54cea7923ba5219dd80ad300d0ade674b30039b3d0966751
 1 node_1e86bfefb8ed0d141abfdecd34ca5a0ac5e438e3a90bc05d22183a9b
Pending:
 1 node_9a0e4fe54cea7923ba5219dd80ad300d0ade674b30039b3d0966751
Recent failures:
 (no failures)

Resources
---------------------------------------------------------------
Total Usage:
 0.0/1.0 CPU
"""


def test_the_head_health_check_counts_the_nodes_that_are_up():
    from gmd.services.ray_health import nodes_up

    assert nodes_up(RAY_STATUS) == 2
    head_alone = RAY_STATUS.replace(
        " 1 node_1e86bfefb8ed0d141abfdecd34ca5a0ac5e438e3a90bc05d22183a9b\n", ""
    )
    assert nodes_up(head_alone) == 1
    assert nodes_up("") == 0
