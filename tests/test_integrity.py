"""A torn or corrupted shard is never served: the checksum check flags it, the API refuses
it, and once re-queued a coordinator writes it again."""

import io
import json
import threading
from contextlib import redirect_stdout

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from gmd.schema import open_dataset
from gmd.services.api.main import create_app
from gmd.services.cli import main
from gmd.services.coordinator import serve_jobs
from gmd.services.store import JobStore

from .helpers import QUICK_JOB, service_settings

TOKEN = "integrity-token-" + "i" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def settings(tmp_path):
    return service_settings(tmp_path, TOKEN)


def _run_queue(settings):
    worker = threading.Thread(
        target=serve_jobs, args=(JobStore(settings.database_url), "t"), kwargs={"once": True}
    )
    worker.start()
    worker.join()


def _verify(dataset, *flags):
    printed = io.StringIO()
    with redirect_stdout(printed):
        code = main(["verify", str(dataset), *flags])
    return code, json.loads(printed.getvalue())


def test_damaged_shards_are_flagged_refused_and_rewritten(ray_session, settings):
    with TestClient(create_app(settings)) as client:
        job = client.post("/v1/jobs", json=QUICK_JOB, headers=AUTH).json()
        _run_queue(settings)
        done = client.get(f"/v1/jobs/{job['id']}").json()
        assert done["state"] == "succeeded"
        dataset = settings.data_root.resolve() / "datasets"
        (dataset,) = list(dataset.iterdir())
        original = open_dataset(str(dataset)).grasps("shard-00000")
        code, report = _verify(dataset)
        assert code == 0 and report["damaged"] == {} and report["shards"] == 2

        # Tear one shard's Parquet file and flip a byte in the other's images.
        torn = dataset / "shards" / "shard-00000" / "grasps.parquet"
        torn.write_bytes(torn.read_bytes()[:-100])
        chunk = next(
            p
            for p in (dataset / "shards" / "shard-00001" / "images.zarr").rglob("*")
            if p.is_file() and p.name != "zarr.json"
        )
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0xFF
        chunk.write_bytes(bytes(data))
        damaged = chunk.relative_to(dataset / "shards" / "shard-00001").as_posix()
        code, report = _verify(dataset)
        assert code == 1
        assert report["damaged"] == {
            "shard-00000": ["grasps.parquet does not match its sha256 in the manifest"],
            "shard-00001": [f"{damaged} does not match its sha256 in the manifest"],
        }

        base = f"/v1/jobs/{job['id']}/shards"
        for path in (
            "shard-00000",
            "shard-00000/grasps.parquet",
            "shard-00000/objects.parquet",
            "shard-00001/images.zarr/zarr.json",
        ):
            response = client.get(f"{base}/{path}")
            assert response.status_code == 409, path
            assert "failed its checksum check" in response.json()["detail"]

        assert client.post(f"{base}/shard-00000/requeue").status_code == 401
        assert client.post(f"{base}/shard-00009/requeue", headers=AUTH).status_code == 404
        for shard in ("shard-00000", "shard-00001"):
            requeued = client.post(f"{base}/{shard}/requeue", headers=AUTH)
            assert requeued.status_code == 202
        assert requeued.json()["state"] == "queued"
        assert requeued.json()["objects_done"] == 0 and requeued.json()["grasps"] == 0
        assert client.get(f"{base}/shard-00000").status_code == 404  # withdrawn, not served

        _run_queue(settings)
        again = client.get(f"/v1/jobs/{job['id']}").json()
        assert again["state"] == "succeeded"
        assert (again["objects_done"], again["grasps"]) == (done["objects_done"], done["grasps"])
        assert _verify(dataset)[1]["damaged"] == {}
        assert open_dataset(str(dataset)).grasps("shard-00000").equals(original)
        listing = client.get(f"{base}/shard-00000").json()["files"]
        parquet = next(f for f in listing if f["path"] == "grasps.parquet")
        assert (
            client.get(f"{base}/shard-00000/grasps.parquet").headers["x-checksum-sha256"]
            == parquet["sha256"]
        )


def test_withdrawn_local_shards_are_written_again_by_the_same_run(ray_session, tmp_path):
    out = tmp_path / "local"
    args = [
        "run",
        "--demo",
        "--limit",
        "2",
        "--shard-size",
        "1",
        "--out",
        str(out),
        "--grid-step",
        "0.03",
        "--angles",
        "4",
        "--views",
        "1",
        "--image-size",
        "64",
        "--evaluator",
        "provisional",
        "--no-progress",
    ]
    with redirect_stdout(io.StringIO()):
        assert main(args) == 0
    before = open_dataset(str(out)).grasps()
    objects = out / "shards" / "shard-00001" / "objects.parquet"
    objects.write_bytes(b"PAR1" + objects.read_bytes()[4:40])  # torn: a header and no footer
    with pytest.raises(Exception):  # noqa: B017 - what a reader of a torn file gets varies
        pq.read_table(objects)
    code, report = _verify(out, "--withdraw")
    assert code == 1 and report["withdrawn"] == ["shard-00001"]
    assert open_dataset(str(out)).shard_ids == ["shard-00000"]
    assert not [p for p in (out / "shards").iterdir() if p.name.startswith(".")]
    with redirect_stdout(io.StringIO()):
        assert main(args) == 0
    assert _verify(out)[0] == 0
    assert open_dataset(str(out)).grasps().equals(before)
