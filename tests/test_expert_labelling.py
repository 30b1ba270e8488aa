"""Expert labelling behind the page: candidate order, pools, pictures, and the export that
`gmd train-evaluator` takes."""

import io
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from gmd.evaluator.directory import default_evaluator_path
from gmd.evaluator.expert_set import expert_metrics, read_expert_set
from gmd.evaluator.model import Evaluator
from gmd.services.api.main import create_app
from gmd.services.cli import main
from gmd.services.pools import (
    REFERENCE_POOL,
    labelling_order,
    load_pool,
    next_candidate,
)

from .helpers import service_settings

TOKEN = "label-token-" + "l" * 32
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def settings(tmp_path):
    # The export test labels 362 candidates at once, more than a person would.
    return service_settings(tmp_path, TOKEN, write_rate_limit="1000/minute")


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings)) as client:
        yield client


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    return load_pool(REFERENCE_POOL, tmp_path_factory.mktemp("root"))


def test_the_evaluator_orders_least_sure_first(pool):
    evaluator = Evaluator.load(default_evaluator_path())
    order, method, margin = labelling_order(pool, evaluator)
    assert method == "uncertainty"
    assert sorted(order) == list(range(len(pool)))
    assert np.all(np.diff(np.abs(margin[order])) >= 0)
    # The margin is the fine stage's decision: accepted exactly where it is >= 0.
    X = expert_metrics(pool.table)
    p_xgb, p_svm = evaluator.fine_.model_probabilities(X)
    assert np.array_equal(margin >= 0, evaluator.fine_.accept(p_xgb, p_svm))


def test_without_an_evaluator_the_order_is_stratified_over_objects(pool):
    order, method, margin = labelling_order(pool, None, seed=3)
    assert method == "stratified" and margin is None
    assert sorted(order) == list(range(len(pool)))
    objects = np.asarray(pool.table.column("object_id").to_pylist())
    strata = np.asarray(pool.table.column("stratum").to_pylist())
    groups = {(o, s) for o, s in zip(objects, strata, strict=True)}
    first = order[: len(groups)]
    # Round robin: the first len(groups) candidates hold one of every object and stratum.
    assert {(objects[i], strata[i]) for i in first} == groups
    assert np.array_equal(labelling_order(pool, None, seed=3)[0], order)
    assert not np.array_equal(labelling_order(pool, None, seed=4)[0], order)


def test_next_candidate_skips_decided_and_own_skips():
    order = np.array([5, 3, 9, 1])

    def label(candidate, decision, annotator):
        return SimpleNamespace(candidate=candidate, decision=decision, annotator=annotator)

    labels = [label(5, "accept", "ada"), label(3, "skip", "bob")]
    assert next_candidate(order, labels, "ada") == 3  # bob's skip does not hide it from ada
    assert next_candidate(order, labels, "bob") == 9
    labels += [label(3, "reject", "ada"), label(9, "reject", "cy"), label(1, "accept", "cy")]
    assert next_candidate(order, labels, "bob") is None


def _label_many(client, pool, candidates, annotator="ada"):
    labels = pool.table.column("label").to_numpy()
    for candidate in candidates:
        decision = "accept" if labels[candidate] == 1 else "reject"
        body = {"candidate": int(candidate), "decision": decision, "annotator": annotator}
        response = client.post(
            f"/v1/labelling/pools/{REFERENCE_POOL}/labels", json=body, headers=AUTH
        )
        assert response.status_code == 201, response.text


def test_exported_labels_are_an_expert_set_that_trains_an_evaluator(
    client, settings, pool, tmp_path
):
    url = f"/v1/labelling/pools/{REFERENCE_POOL}"
    assert client.get(f"{url}/expert-set").status_code == 404  # nothing labelled yet
    # An expert who agrees with the reference protocol, on 360 candidates spread over every
    # object (what the labelling page would collect), plus a skip and a changed mind.
    rng = np.random.default_rng(0)
    chosen = np.sort(rng.choice(len(pool), 360, replace=False))
    _label_many(client, pool, chosen)
    skip = {"candidate": int(chosen[0]) + 1, "decision": "skip", "annotator": "ada"}
    assert client.post(f"{url}/labels", json=skip, headers=AUTH).status_code == 201
    flipped = {"candidate": int(chosen[1]), "decision": "accept", "annotator": "bob"}
    assert client.post(f"{url}/labels", json=flipped, headers=AUTH).status_code == 201

    response = client.get(f"{url}/expert-set")
    assert response.status_code == 200
    path = tmp_path / "labels.parquet"
    path.write_bytes(response.content)
    table = read_expert_set(path)
    assert table.num_rows == 361  # ada's 360 and bob's one; the skip is not a label
    assert set(table.column("origin").to_pylist()) == {"labelling-page"}
    assert table.column("annotator").to_pylist().count("bob") == 1
    assert table.column("labelled").null_count == 0
    rows = table.column("object_id").to_pylist()[:360]
    assert rows == pool.table.take(chosen).column("object_id").to_pylist()
    assert np.allclose(
        expert_metrics(table)[:360], expert_metrics(pool.table.take(chosen)), equal_nan=True
    )
    reference = pool.table.column("label").to_numpy()[chosen]
    assert np.array_equal(table.column("label").to_numpy()[:360], reference)

    # The command line exports the same set from the API's store.
    by_cli = tmp_path / "cli.parquet"
    args = ["expert-set", "labels", REFERENCE_POOL, "--out", str(by_cli)]
    args += ["--database", settings.database_url, "--data-root", str(settings.data_root)]
    assert main(args) == 0
    assert read_expert_set(by_cli).equals(table)

    out = tmp_path / "evaluator"
    assert main(["train-evaluator", str(path), "--out", str(out)]) == 0
    trained = Evaluator.load(out)
    decided = trained.decide(expert_metrics(table))
    assert decided.label.shape == (361,)


def test_a_changed_pool_file_is_refused_at_export(client, settings, pool):
    pools = settings.data_root / "pools"
    pools.mkdir(parents=True)
    pq.write_table(pool.table.slice(0, 50), pools / "small.parquet")
    url = "/v1/labelling/pools/small"
    body = {"candidate": 7, "decision": "accept", "annotator": "ada"}
    assert client.post(f"{url}/labels", json=body, headers=AUTH).status_code == 201
    assert client.get(f"{url}/expert-set").status_code == 200
    # Rewritten in another order: row 7 is now another grasp.
    pq.write_table(pool.table.slice(0, 50).take(list(range(49, -1, -1))), pools / "small.parquet")
    response = client.get(f"{url}/expert-set")
    assert response.status_code == 409 and "pool file changed" in response.json()["detail"]
    names = [p["name"] for p in client.get("/v1/labelling/pools").json()["data"]]
    assert names == [REFERENCE_POOL, "small"]


def test_candidate_pictures_and_bad_requests(client, settings, pool):
    url = f"/v1/labelling/pools/{REFERENCE_POOL}"
    candidate = client.get(f"{url}/next", params={"annotator": "ada"}).json()["candidate"]
    pictures = {}
    for view, path in candidate["views"].items():
        # Drawing a picture is work: anonymous callers are refused before it starts.
        assert client.get(path).status_code == 401
        response = client.get(path, headers=AUTH)
        assert response.status_code == 200 and response.headers["content-type"] == "image/png"
        pictures[view] = np.asarray(Image.open(io.BytesIO(response.content)).convert("RGB"))
    assert pictures["top"].shape == (360, 360, 3)
    assert not np.array_equal(pictures["top"], pictures["oblique"])
    # The jaws are drawn in their blue in both views.
    for image in pictures.values():
        assert (np.abs(image.astype(int) - [40, 110, 230]).sum(axis=2) < 30).sum() > 50
    assert client.get(f"{url}/candidates/999999/top.png", headers=AUTH).status_code == 404
    assert client.get(f"{url}/candidates/0/side.png", headers=AUTH).status_code == 422
    assert client.get("/v1/labelling/pools/nope/next", params={"annotator": "a"}).status_code == 404
    bad = {"candidate": 0, "decision": "maybe", "annotator": "ada"}
    assert client.post(f"{url}/labels", json=bad, headers=AUTH).status_code == 422
    evil = {"candidate": 0, "decision": "accept", "annotator": "<script>"}
    assert client.post(f"{url}/labels", json=evil, headers=AUTH).status_code == 422
    body = {"candidate": 0, "decision": "accept", "annotator": "ada"}
    assert client.post(f"{url}/labels", json=body).status_code == 401
    assert client.post(f"{url}/undo", json={"annotator": "ada"}, headers=AUTH).status_code == 404
    # A pool whose meshes lie outside the data root and the demo corpus shows no pictures.
    pools = settings.data_root / "pools"
    pools.mkdir(parents=True)
    foreign = pool.table.slice(0, 3).to_pydict()
    foreign["object_id"] = ["elsewhere.obj"] * 3
    foreign["source"] = ["/etc/passwd"] * 3
    pq.write_table(
        pa.Table.from_pydict(foreign, schema=pool.table.schema), pools / "foreign.parquet"
    )
    response = client.get("/v1/labelling/pools/foreign/candidates/0/top.png", headers=AUTH)
    assert (
        response.status_code == 404
        and "not under the server's data root" in response.json()["detail"]
    )
