"""The factory survives a lost worker node and a killed coordinator."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

from gmd.services.coordinator import submit_job
from gmd.services.store import JobStore, sqlite_url
from gmd.workers.pipeline import JobParams
from gmd.workers.rendering import CameraParams
from gmd.workers.sampling import SamplingParams

PARAMS = JobParams(
    sampling=SamplingParams(grid_step=0.02, n_angles=6),
    camera=CameraParams(n_views=1, width=64, height=64),
    shard_size=1,
    evaluator="provisional",
)

NODE_LOSS = textwrap.dedent(
    """
    import json, sys, threading, time
    from pathlib import Path
    import ray
    from ray.cluster_utils import Cluster
    from gmd.schema.writer import read_manifest
    from gmd.services.coordinator import run_job
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.pipeline import JobParams

    out = Path(sys.argv[1])
    params = JobParams.from_dict(json.loads(sys.argv[2]))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    workers = [cluster.add_node(num_cpus=1) for _ in range(2)]
    ray.init(address=cluster.address, log_to_driver=False)
    result = {}
    job = threading.Thread(target=lambda: result.update(
        progress=run_job(demo_corpus()[:6], out, params)))
    job.start()
    while not (out / "manifest.json").exists() or not read_manifest(out)["shards"]:
        time.sleep(0.2)
    cluster.remove_node(workers[0], allow_graceful=False)  # a node dies mid-job
    cluster.add_node(num_cpus=1)
    job.join()
    progress = result["progress"]
    print("RESULT", json.dumps({"committed": progress.shards_committed,
                      "failed": progress.shards_failed,
                      "shards": sorted(read_manifest(out)["shards"]),
                      "temps": [p.name for p in (out / "shards").iterdir()
                                if p.name.startswith(".")]}), flush=True)
    ray.shutdown()
    cluster.shutdown()
    """
)


def test_a_job_completes_when_a_worker_node_is_removed(tmp_path):
    out = tmp_path / "dataset"
    run = subprocess.run(
        [sys.executable, "-c", NODE_LOSS, str(out), json.dumps(PARAMS.to_dict())],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "RAY_AUTH_MODE": "disabled"},
    )
    assert run.returncode == 0, run.stderr[-3000:]
    line = next(x for x in run.stdout.splitlines() if x.startswith("RESULT "))
    result = json.loads(line.removeprefix("RESULT "))
    assert result["failed"] == []
    assert result["shards"] == [f"shard-{i:05d}" for i in range(6)]
    assert result["committed"] == 6  # each shard exactly once
    assert result["temps"] == []


def _children(pid: int) -> list[int]:
    """Direct children of ``pid``, from /proc (Linux)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as handle:
                    fields = handle.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry))
    return found


def _kill_tree(pid: int) -> None:
    """SIGKILL a process and everything it started: freeze the tree first, so nothing it
    spawns meanwhile (Ray starts its agents late) escapes to live on as an orphan."""
    frozen: list[int] = []
    todo = [pid]
    for _ in range(10):
        while todo:
            current = todo.pop()
            if current in frozen:
                continue
            try:
                os.kill(current, signal.SIGSTOP)
            except ProcessLookupError:
                continue
            frozen.append(current)
            todo.extend(_children(current))
        # A child forked just before its parent stopped: look once more.
        todo = [c for p in frozen for c in _children(p) if c not in frozen]
        if not todo:
            break
    for process in frozen:
        try:
            os.kill(process, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_killed_coordinator_resumes_its_job_without_losing_or_repeating_shards(tmp_path):
    url = sqlite_url(tmp_path / "jobs.db")
    store = JobStore(url)
    store.migrate()
    job_id = submit_job(store, "demo", str(tmp_path / "dataset"), PARAMS, limit=6)
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    command = [
        sys.executable,
        "-m",
        "gmd.services.cli",
        "coordinator",
        "--db",
        url,
        "--workers",
        "1",
        "--poll",
        "0.2",
    ]
    first = subprocess.Popen(
        command,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if any(s.state == "committed" for s in store.shards(job_id)):
            break
        time.sleep(0.2)
    _kill_tree(first.pid)  # the coordinator and its local Ray, no goodbye
    first.wait()
    committed_before = {s.shard_id for s in store.shards(job_id) if s.state == "committed"}
    assert committed_before and store.job(job_id).state == "running"
    second = subprocess.run(
        [*command, "--once"], env=env, capture_output=True, text=True, timeout=600
    )
    assert second.returncode == 0, second.stderr[-3000:]
    job = store.job(job_id)
    assert job.state == "succeeded"
    shards = store.shards(job_id)
    assert [s.state for s in shards] == ["committed"] * 6
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert sorted(manifest["shards"]) == [s.shard_id for s in shards]
    # Counted once each: the job's totals are the manifest's.
    assert job.grasps == sum(entry["grasps"] for entry in manifest["shards"].values())
    assert job.objects_done == 6
