"""Nothing is lost and nothing repeated when Ray workers and nodes die, or when the
coordinator or the API is killed."""

import dataclasses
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

CHAOS = textwrap.dedent(
    """
    import json, random, sys, threading, time
    from collections import Counter
    from pathlib import Path
    import psutil, ray
    from ray.cluster_utils import Cluster
    from gmd.schema.writer import read_manifest
    from gmd.services.coordinator import run_job
    from gmd.services.store import JobStore
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.pipeline import JobParams

    root, params = Path(sys.argv[1]), JobParams.from_dict(json.loads(sys.argv[2]))
    kills, removals, seed = int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    rng = random.Random(seed)
    entries = demo_corpus()[:8]
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
    ray.init(address=cluster.address, log_to_driver=False)
    store = JobStore(f"sqlite:///{root / 'jobs.db'}")
    store.migrate()

    def job(out):
        job_id = store.create_job("demo", str(out), {}, len(entries)).id
        progress = run_job(entries, out, params, store=store, job_id=job_id)
        return job_id, progress

    _, _ = job(root / "calm")  # the same job with nothing going wrong
    result, done = {}, threading.Event()
    runner = threading.Thread(target=lambda: (result.update(zip(("job_id", "progress"),
                              job(root / "chaos"))), done.set()))
    runner.start()
    blows = ["kill"] * kills + ["remove"] * removals
    rng.shuffle(blows)
    landed = []
    for blow in blows:
        deadline = time.monotonic() + rng.uniform(0.3, 2.0)
        while time.monotonic() < deadline and not done.is_set():
            time.sleep(0.05)
        if blow == "kill":  # a worker process in the middle of a shard task, SIGKILL
            while not done.is_set():
                busy = [p for p in psutil.process_iter(["cmdline"])
                        if (p.info["cmdline"] or [""])[0].startswith("ray::process_shard")]
                if busy:
                    rng.choice(busy).kill()
                    landed.append("kill")
                    break
                time.sleep(0.05)
        elif not done.is_set():  # a whole node, ungracefully, and a fresh one instead
            victim = nodes.pop(rng.randrange(len(nodes)))
            cluster.remove_node(victim, allow_graceful=False)
            nodes.append(cluster.add_node(num_cpus=1))
            landed.append("remove")
    runner.join()
    progress = result["progress"]
    commits = Counter(e.data["shard_id"] for e in store.events(result["job_id"], limit=10000)
                      if e.kind == "shard")
    print("RESULT", json.dumps({
        "landed": landed,
        "committed": progress.shards_committed,
        "failed": progress.shards_failed,
        "commits": commits,
        "calm": {k: {c: v[c] for c in ("grasps", "positives", "objects")}
                 for k, v in read_manifest(root / "calm")["shards"].items()},
        "chaos": {k: {c: v[c] for c in ("grasps", "positives", "objects")}
                  for k, v in read_manifest(root / "chaos")["shards"].items()},
        "temps": [p.name for p in (root / "chaos" / "shards").iterdir()
                  if p.name.startswith(".")]}), flush=True)
    ray.shutdown()
    cluster.shutdown()
    """
)
CHAOS_PARAMS = dataclasses.replace(PARAMS, sampling=SamplingParams(grid_step=0.012, n_angles=8))


def test_worker_kills_and_node_removals_lose_and_repeat_nothing(tmp_path):
    kills, removals = 3, 2
    run = subprocess.run(
        [
            sys.executable,
            "-c",
            CHAOS,
            str(tmp_path),
            json.dumps(CHAOS_PARAMS.to_dict()),
            str(kills),
            str(removals),
            "7",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "RAY_AUTH_MODE": "disabled"},
    )
    assert run.returncode == 0, run.stderr[-3000:]
    line = next(x for x in run.stdout.splitlines() if x.startswith("RESULT "))
    result = json.loads(line.removeprefix("RESULT "))
    # Every blow landed while the job ran.
    assert sorted(result["landed"]) == ["kill"] * kills + ["remove"] * removals
    shards = [f"shard-{i:05d}" for i in range(8)]
    assert result["failed"] == [] and result["committed"] == 8
    assert result["commits"] == {shard: 1 for shard in shards}  # each exactly once
    assert result["chaos"] == result["calm"]  # nothing lost: the same grasps as a calm run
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
