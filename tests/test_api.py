"""The REST API through an HTTP client, against a real job store and a real coordinator."""

import json
import threading

import pytest
from fastapi.testclient import TestClient

from gmd.schema import open_dataset
from gmd.schema.metrics import METRIC_NAMES
from gmd.services.api.main import create_app
from gmd.services.settings import Settings, load_settings

from .helpers import QUICK_JOB, service_settings

TOKEN = "test-token-" + "t" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def settings(tmp_path):
    return service_settings(tmp_path, TOKEN)


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings)) as client:
        yield client


def test_mutating_calls_need_the_token_and_reads_do_not(client):
    assert client.post("/v1/jobs", json=QUICK_JOB).status_code == 401
    wrong = {"Authorization": "Bearer nope"}
    response = client.post("/v1/jobs", json=QUICK_JOB, headers=wrong)
    assert response.status_code == 401 and "bearer token" in response.json()["detail"]
    assert client.get("/v1/jobs").status_code == 200
    assert client.get("/healthz").json() == {"status": "ok"}


def test_bad_requests_get_a_4xx_with_a_message(client):
    cases = [
        ({**QUICK_JOB, "corpus": "../../etc"}, "outside the server's data root"),
        ({**QUICK_JOB, "corpus": "nowhere"}, "no corpus"),
        ({**QUICK_JOB, "evaluator": "nosuch"}, "no evaluator named 'nosuch'"),
    ]
    for body, message in cases:
        response = client.post("/v1/jobs", json=body, headers=AUTH)
        assert response.status_code == 400, body
        assert message in response.json()["detail"]
    response = client.post("/v1/jobs", json={**QUICK_JOB, "grid_step": -1}, headers=AUTH)
    assert response.status_code == 422 and response.json()["detail"]
    # The job spec's presets are the schema's: another gripper is refused naming them.
    response = client.post("/v1/jobs", json={**QUICK_JOB, "gripper": "hand-of-god"}, headers=AUTH)
    assert response.status_code == 422 and "franka" in str(response.json()["detail"])
    # An option the spec does not have is refused, not silently ignored.
    response = client.post("/v1/jobs", json={**QUICK_JOB, "grid-step": 0.03}, headers=AUTH)
    assert response.status_code == 422 and "grid-step" in str(response.json()["detail"])
    # A client names an evaluator; a path is not a name.
    response = client.post("/v1/jobs", json={**QUICK_JOB, "evaluator": "/srv/x"}, headers=AUTH)
    assert response.status_code == 422
    assert client.get("/v1/jobs/nope").status_code == 404
    assert client.get("/v1/jobs/nope/events").status_code == 404
    assert client.post("/v1/evaluate", json={"metrics": [[1.0]]}, headers=AUTH).status_code == 400


def test_a_job_runs_to_completion_with_events_and_downloadable_shards(
    ray_session, client, settings, tmp_path
):
    from gmd.services.coordinator import serve_jobs
    from gmd.services.store import JobStore

    created = client.post("/v1/jobs", json=QUICK_JOB, headers=AUTH)
    assert created.status_code == 202
    job = created.json()
    assert job["state"] == "queued" and job["objects_total"] == 2
    worker = threading.Thread(
        target=serve_jobs, args=(JobStore(settings.database_url), "test"), kwargs={"once": True}
    )
    worker.start()
    # Follow the SSE stream to the end: it closes when the job has finished.
    with client.stream("GET", f"/v1/jobs/{job['id']}/events") as stream:
        text = "".join(stream.iter_text())
    worker.join()
    events = [block for block in text.split("\n\n") if block.strip()]
    kinds = [
        line.split(": ", 1)[1]
        for b in events
        for line in b.splitlines()
        if line.startswith("event:")
    ]
    ids = [
        int(line.split(": ", 1)[1])
        for b in events
        for line in b.splitlines()
        if line.startswith("id:")
    ]
    assert kinds[0] == "queued" and kinds.count("shard") == 2 and kinds[-1] == "state"
    assert ids == sorted(ids)
    # Resume after the second event: only the later ones come again.
    with client.stream(
        "GET", f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": str(ids[1])}
    ) as stream:
        resumed = "".join(stream.iter_text())
    assert resumed.count("id:") == len(ids) - 2

    done = client.get(f"/v1/jobs/{job['id']}").json()
    assert done["state"] == "succeeded" and done["objects_done"] == 2
    assert done["objects_per_minute"] > 0
    manifest = client.get(f"/v1/jobs/{job['id']}/manifest").json()
    assert sorted(manifest["shards"]) == ["shard-00000", "shard-00001"]
    listing = client.get(f"/v1/jobs/{job['id']}/shards/shard-00000").json()["files"]
    grasps = next(f for f in listing if f["path"] == "grasps.parquet")
    assert grasps["sha256"] == manifest["shards"]["shard-00000"]["sha256"]["grasps.parquet"]
    url = f"/v1/jobs/{job['id']}/shards/shard-00000/grasps.parquet"
    whole = client.get(url)
    assert whole.headers["x-checksum-sha256"] == grasps["sha256"]
    assert len(whole.content) == grasps["size"]
    # A resumed download asks for the rest.
    part = client.get(url, headers={"Range": "bytes=100-"})
    assert part.status_code == 206 and part.content == whole.content[100:]
    assert (
        client.get(f"/v1/jobs/{job['id']}/shards/shard-00000/../../manifest.json").status_code
        == 404
    )
    assert client.get(f"/v1/jobs/{job['id']}/shards/shard-00009").status_code == 404
    dataset = JobStore(settings.database_url).job(job["id"]).dataset
    assert open_dataset(dataset).grasps().num_rows == done["grasps"]
    metrics = client.get("/metrics").text
    assert 'gmd_jobs{state="succeeded"} 1.0' in metrics

    # gmd pull: a verified local copy that the reader opens; an interrupted pull resumes.
    from gmd.services.pull import pull

    local = tmp_path / "pulled"
    first = pull("http://testserver", job["id"], local, client=client)
    assert first["shards"] == 2 and first["bytes"] > 0
    assert open_dataset(str(local)).grasps().equals(open_dataset(dataset).grasps())
    shard = local / "shards" / "shard-00001"
    partial = local / "shards" / ".pull-shard-00001"
    shard.rename(partial)
    grasps_file = partial / "grasps.parquet"
    grasps_file.write_bytes(grasps_file.read_bytes()[:50])  # cut off mid-file
    again = pull("http://testserver", job["id"], local, client=client)
    assert again["shards"] == 2 and 0 < again["bytes"] < first["bytes"]
    assert open_dataset(str(local)).grasps().equals(open_dataset(dataset).grasps())


def test_the_served_evaluator_labels_metric_vectors(client):
    info = client.get("/v1/evaluator").json()
    assert info["metric_names"] == list(METRIC_NAMES) and info["content_hash"]
    rows = [[None] * len(METRIC_NAMES), [0.5] * len(METRIC_NAMES)]
    response = client.post("/v1/evaluate", json={"metrics": rows}, headers=AUTH)
    assert response.status_code == 200
    body = response.json()
    assert len(body["label"]) == 2 and set(body["stage"]) <= {"coarse", "fine"}
    for stage, p in zip(body["stage"], body["p_xgb"], strict=True):
        assert (p is None) == (stage == "coarse")


def test_cancel_a_queued_job(client):
    job = client.post("/v1/jobs", json=QUICK_JOB, headers=AUTH).json()
    assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 401
    cancelled = client.post(f"/v1/jobs/{job['id']}/cancel", headers=AUTH).json()
    assert cancelled["state"] == "cancelled"
    listed = client.get("/v1/jobs").json()
    assert listed["count"] == 1 and listed["data"][0]["state"] == "cancelled"


def test_settings_need_a_token_outside_dev_mode_and_read_yaml_under_the_environment(
    tmp_path, monkeypatch
):
    monkeypatch.delenv("GMD_API__TOKEN", raising=False)
    monkeypatch.delenv("GMD_API__DEV_MODE", raising=False)
    # Commands that serve nothing load settings without a token; serving refuses.
    monkeypatch.setenv("GMD_CACHE_DIR", str(tmp_path / "cache"))
    settings = Settings()
    assert settings.cache_dir == tmp_path / "cache"
    with pytest.raises(ValueError, match="GMD_API__TOKEN"):
        settings.check_api_token()
    with pytest.raises(ValueError, match="GMD_API__TOKEN"):
        create_app(settings)
    config = tmp_path / "gmd.yaml"
    config.write_text(
        json.dumps({"database_url": "sqlite:///from-yaml.db", "api": {"token": "y" * 32}})
    )
    monkeypatch.setenv("GMD_DATABASE_URL", "sqlite:///from-env.db")
    loaded = load_settings(config)
    assert loaded.database_url == "sqlite:///from-env.db" and loaded.api.token == "y" * 32
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    assert load_settings(config).ray_address == "head:6379"


def test_openapi_has_clean_operation_ids(client):
    schema = client.get("/openapi.json").json()
    ids = {op["operationId"] for path in schema["paths"].values() for op in path.values()}
    assert {"create_job", "list_jobs", "read_job", "cancel_job", "job_events", "evaluate"} <= ids


def test_serve_refuses_to_start_without_a_token(monkeypatch, capsys):
    from gmd.services.cli import main

    monkeypatch.delenv("GMD_API__TOKEN", raising=False)
    monkeypatch.delenv("GMD_API__DEV_MODE", raising=False)
    assert main(["serve"]) == 2
    assert "set GMD_API__TOKEN" in capsys.readouterr().err


def test_grasps_on_an_object_are_evaluated_lazily(client):
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.gripper import GripperSpec
    from gmd.workers.meshes import load_mesh
    from gmd.workers.preparation import prepare_object

    entry = demo_corpus()[9]
    prepared = prepare_object(load_mesh(entry.path), GripperSpec())
    centre = prepared.mesh.bounds.mean(axis=0)
    body = {
        "corpus": "demo",
        "object_id": entry.object_id,
        "grasps": [
            {"x": float(centre[0]), "y": float(centre[1]), "z": 0.02, "phi": phi}
            for phi in (0.0, 0.8, -0.8)
        ]
        + [{"x": float(centre[0]) + 0.3, "y": float(centre[1]), "z": 0.02, "phi": 0.0}],
    }
    response = client.post("/v1/evaluate/grasps", json=body, headers=AUTH)
    assert response.status_code == 200, response.text
    result = response.json()
    assert len(result["label"]) == 4 and result["label"][3] == 0  # 30 cm away: nothing there
    assert result["metrics"]["contact_found"][3] == 0.0
    # Lazy: the tree's first group for every grasp, the fill-in only for coarse positives.
    passed = sum(stage == "fine" for stage in result["stage"])
    assert result["computed"].get("robust_trials", 0) == passed
    missing = {**body, "object_id": "no/such.urdf"}
    assert client.post("/v1/evaluate/grasps", json=missing, headers=AUTH).status_code == 404
    assert client.post("/v1/evaluate/grasps", json=body).status_code == 401


def test_a_job_of_scenes_over_rest_counts_their_objects_and_ships_masks(
    ray_session, client, settings
):
    from gmd.services.coordinator import serve_jobs
    from gmd.services.store import JobStore

    body = {**QUICK_JOB, "limit": 3, "scene_objects": "2:3", "scenes": 2, "image_size": 96}
    created = client.post("/v1/jobs", json=body, headers=AUTH)
    assert created.status_code == 202, created.text
    total = created.json()["objects_total"]
    assert 4 <= total <= 6  # two scenes of two or three of the three objects
    serve_jobs(JobStore(settings.database_url), "test", once=True)
    job = client.get(f"/v1/jobs/{created.json()['id']}").json()
    assert job["state"] == "succeeded" and job["objects_done"] == total, job
    dataset = open_dataset(JobStore(settings.database_url).job(job["id"]).dataset)
    images = list(dataset.iter_images())
    assert len(images) == 2 and {i.scene_id for i in images} == {"scene-000000", "scene-000001"}
    assert all(i.instance is not None and i.instance.max() >= 1 for i in images)
    # A job whose scenes could hold more objects than the budget is refused before it runs.
    huge = {**body, "limit": None, "scenes": 1_000_000}
    response = client.post("/v1/jobs", json=huge, headers=AUTH)
    assert response.status_code == 400 and "scenes may hold" in response.json()["detail"]
