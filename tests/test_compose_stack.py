"""The compose file, run: the image built offline (deploy/build-offline.sh), the stack up with
two workers, REST jobs on the demo corpus and on an uploaded one, `gmd pull`, a worker
container killed and the head container restarted mid-job.

`make test-deploy` installs Docker, starts its daemon, builds the image and runs these; a
plain `pytest` leaves them out (pyproject.toml's addopts), `pytest -m deploy` runs them.
"""

from __future__ import annotations

import io
import json
import os
import re
import secrets
import subprocess
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh

pytestmark = pytest.mark.deploy

ROOT = Path(__file__).resolve().parents[1]
VERSION = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M)[1]
IMAGE = f"gmd-factory:{VERSION}"
PROJECT = "gmddeploytest"
API = "http://127.0.0.1:8000"
GMD = [str(ROOT / ".venv" / "bin" / "gmd")]
# Small images and a coarse grid: each object takes seconds, a job of 24 under a minute.
JOB = {"grid_step": 0.02, "angles": 4, "views": 1, "image_size": 64, "shard_size": 1}
JOB |= {"evaluator": "provisional"}


def _run(command: list[str], env: dict | None = None, timeout: float = 600) -> str:
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{command}: {done.stdout[-2000:]}{done.stderr[-3000:]}"
    return done.stdout


def _wait(condition, seconds: float, what: str, every: float = 0.5):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {seconds:g} s waiting for {what}")


class Stack:
    """The compose project's containers, and its API as a client sees it."""

    def __init__(self, env: dict[str, str]):
        self.env = env
        self.api = httpx.Client(
            base_url=API, headers={"Authorization": f"Bearer {env['GMD_API__TOKEN']}"}
        )

    def compose(self, *args: str, timeout: float = 600) -> str:
        return _run(["docker-compose", "-p", PROJECT, *args], self.env, timeout)

    def container(self, service: str, index: int = 1) -> str:
        return f"{PROJECT}_{service}_{index}"

    def inspect(self, container: str, field: str) -> str:
        return _run(["docker", "inspect", "--format", "{{" + field + "}}", container]).strip()

    def health(self, service: str = "ray-head") -> str:
        return self.inspect(self.container(service), ".State.Health.Status")

    def job(self, job_id: str) -> dict:
        return self.api.get(f"/v1/jobs/{job_id}").raise_for_status().json()

    def submit(self, corpus: str, **options) -> str:
        answer = self.api.post("/v1/jobs", json={"corpus": corpus, **JOB, **options})
        assert answer.status_code == 202, answer.text  # accepted: queued for the coordinator
        return answer.json()["id"]

    def upload(self, meshes: int, seed: int) -> str:
        answer = self.api.post("/v1/corpora", content=_mesh_zip(meshes, seed))
        assert answer.status_code == 201, answer.text
        return answer.json()["corpus"]

    def finished(self, job_id: str, seconds: float = 600) -> dict:
        return _wait(
            lambda: (job := self.job(job_id))["state"] in {"succeeded", "failed"} and job,
            seconds,
            f"job {job_id} to finish",
            every=2,
        )

    def logs(self, service: str) -> str:
        done = subprocess.run(
            ["docker", "logs", "--tail", "60", self.container(service)],
            capture_output=True,
            text=True,
        )
        return done.stdout + done.stderr


def _mesh_zip(count: int, seed: int) -> bytes:
    """A zip of ``count`` boxes, cylinders and capsules of 2-5 cm, new shapes per seed (so
    that no job finds them in the preparation cache)."""
    rng = np.random.default_rng(seed)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for i in range(count):
            a, b, c = rng.uniform(0.02, 0.05, 3)
            if i % 3 == 0:
                mesh = trimesh.creation.box(extents=(a, b, c))
            elif i % 3 == 1:
                mesh = trimesh.creation.cylinder(radius=a / 2, height=1.5 * b)
            else:
                mesh = trimesh.creation.capsule(radius=a / 2, height=b)
            archive.writestr(f"meshes/object_{i:02d}.stl", mesh.export(file_type="stl"))
    return buffer.getvalue()


def _pulled_objects(job_id: str, out: Path) -> list[str]:
    """`gmd pull` the job's shards, `gmd verify` them, and return the object ids of every
    shard's objects table (one entry per time an object was committed)."""
    _run([*GMD, "pull", API, job_id, "--out", str(out)])
    report = json.loads(_run([*GMD, "verify", str(out)]))
    assert not report["damaged"], report
    tables = sorted(out.glob("shards/**/objects.parquet"))
    return [i for table in tables for i in pq.read_table(table).column("object_id").to_pylist()]


def _when_done(stack: Stack, job_id: str, objects: int) -> dict:
    job = _wait(
        lambda: (job := stack.job(job_id))["objects_done"] >= objects and job,
        300,
        f"{objects} objects of job {job_id}",
        every=0.2,
    )
    assert job["state"] == "running", job  # still mid-job: what follows interrupts it
    return job


@pytest.fixture(scope="module")
def stack():
    images = _run(["docker", "image", "ls", "--format", "{{.Repository}}:{{.Tag}}"])
    assert IMAGE in images.split(), f"build {IMAGE} first: deploy/build-offline.sh"
    env = {
        **os.environ,
        "GMD_VERSION": VERSION,
        "GMD_API__TOKEN": secrets.token_hex(32),
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
    }
    stack = Stack(env)
    stack.compose("down", "--volumes", "--remove-orphans")
    try:
        stack.compose("up", "--detach", "--no-build", "--scale", "ray-worker=2")
        _wait(lambda: stack.health("api") == "healthy", 180, "the API to be healthy")
        yield stack
    finally:
        stack.compose("down", "--volumes", "--remove-orphans", "--timeout", "5")


def test_the_demo_runs_in_the_minimal_image():
    """Every system library the code loads is in the image: EGL, Mesa and GLU (pyglet
    loads GLU when pyrender imports it; without it every object fails)."""
    out = _run(
        ["docker", "run", "--rm", "--shm-size=1g", IMAGE, "gmd", "run", "--demo",
         "--limit", "2", "--grid-step", "0.03", "--angles", "4", "--views", "1",
         "--image-size", "64", "--out", "/tmp/demo", "--no-progress"],
        timeout=300,
    )  # fmt: skip
    summary = json.loads(out[out.index("{") :])
    assert summary["state"] == "succeeded", summary
    assert summary["objects"] == 2 and summary["failed"] == 0 and summary["images"] == 2


def test_the_head_is_healthy_only_while_workers_have_joined(stack):
    assert stack.health() == "healthy"
    stack.compose("stop", "--timeout", "5", "ray-worker")
    try:
        _wait(lambda: stack.health() == "unhealthy", 120, "a head without workers to say so")
    finally:
        stack.compose("start", "ray-worker")
    _wait(lambda: stack.health() == "healthy", 180, "the workers to join again", every=2)


def test_a_rest_job_on_the_demo_corpus_succeeds_and_pulls(stack, tmp_path):
    job_id = stack.submit("demo", limit=6)
    job = stack.finished(job_id)
    assert job["state"] == "succeeded" and job["objects_done"] == 6, job
    objects = _pulled_objects(job_id, tmp_path / "demo")
    assert len(objects) == 6 == len(set(objects))


def test_a_killed_worker_loses_no_object_of_an_uploaded_corpus(stack, tmp_path):
    corpus = stack.upload(24, seed=1)
    job_id = stack.submit(corpus)
    _when_done(stack, job_id, 2)
    _run(["docker", "kill", stack.container("ray-worker", 1)])
    job = stack.finished(job_id)
    assert job["state"] == "succeeded" and job["objects_done"] == 24, job
    objects = _pulled_objects(job_id, tmp_path / "uploaded")
    assert len(objects) == 24 == len(set(objects))
    stack.compose("up", "--detach", "--no-build", "--scale", "ray-worker=2", "ray-worker")


def test_a_head_restart_mid_job_ends_succeeded_with_every_object_once(stack, tmp_path):
    """The head container restarts (its GCS is not fault tolerant: the cluster's state is
    gone). The workers' raylets exit and their containers restart and rejoin; the
    coordinator notices, gives the job's lease up and exits 3, and once restarted it
    resumes the job from its committed shards."""
    _wait(lambda: stack.health() == "healthy", 180, "both workers before the job", every=2)
    coordinator = stack.container("coordinator")
    restarts = int(stack.inspect(coordinator, ".RestartCount"))
    corpus = stack.upload(24, seed=2)
    job_id = stack.submit(corpus)
    _when_done(stack, job_id, 2)
    _run(["docker", "restart", "--time", "1", stack.container("ray-head")])
    job = stack.finished(job_id)
    assert job["state"] == "succeeded" and job["objects_done"] == 24, (
        job,
        stack.logs("coordinator"),
    )
    objects = _pulled_objects(job_id, tmp_path / "restarted")
    assert len(objects) == 24 == len(set(objects))
    assert int(stack.inspect(coordinator, ".RestartCount")) > restarts
    # The workers came back on their own: the head is healthy again, so it has them.
    _wait(lambda: stack.health() == "healthy", 180, "the workers to rejoin", every=2)
