"""The dashboard and the labelling page in headless Chromium (Debian's package, driven by
Playwright), against a real API server, job store and coordinator."""

import json
import shutil
import socket
import threading
import time
import urllib.request

import pyarrow.parquet as pq
import pytest

from gmd.evaluator.expert_set import default_reference_path
from gmd.services.api.main import create_app
from gmd.services.store import JobStore

from .helpers import box_on_table, service_settings

pytestmark = pytest.mark.browser

TOKEN = "page-token-" + "p" * 32
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# Chromium's own background traffic is refused on a closed network; keep it quiet.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture
def settings(tmp_path):
    return service_settings(tmp_path, TOKEN)


@pytest.fixture
def server(settings):
    """The API served by uvicorn on a free local port, in a thread; yields its base URL."""
    import uvicorn

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert time.monotonic() < deadline, "the API server did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=30)


@pytest.fixture
def page():
    from playwright.sync_api import sync_playwright

    if not shutil.which(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: `make test` installs Debian's chromium package")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page()
        errors = []
        page.on("pageerror", lambda error: errors.append(str(error)))
        yield page
        browser.close()
        assert not errors, f"the page raised: {errors}"


def _call(base, path, body=None, token=None):
    request = urllib.request.Request(
        base + path,
        data=None if body is None else json.dumps(body).encode(),
        headers={"Content-Type": "application/json"}
        | ({"Authorization": f"Bearer {token}"} if token else {}),
        method="GET" if body is None else "POST",
    )
    with urllib.request.urlopen(request, timeout=60) as response:
        return json.loads(response.read())


def test_dashboard_follows_a_job_to_the_end(ray_session, server, settings, page):
    from gmd.services.coordinator import serve_jobs

    corpus = settings.data_root / "mixed"
    corpus.mkdir(parents=True)
    box_on_table().export(corpus / "box.stl")
    (corpus / "broken.stl").write_bytes(b"\x00not a mesh at all\xff" * 10)
    job = _call(
        server,
        "/v1/jobs",
        {
            "corpus": "mixed",
            "grid_step": 0.02,
            "angles": 4,
            "views": 1,
            "image_size": 96,
            "shard_size": 1,
            "evaluator": "provisional",
        },
        TOKEN,
    )
    page.goto(f"{server}/dashboard")
    bar = page.locator(f"#job-{job['id']} progress")
    bar.wait_for()
    assert bar.get_attribute("data-done") == "0"
    assert page.locator(f"#job-{job['id']} .state").text_content() == "queued"
    # Record every value the bar takes while the coordinator runs the job.
    page.evaluate(
        """(id) => {
            window.seen = [];
            const bar = document.querySelector(`#job-${id} progress`);
            new MutationObserver(() => window.seen.push(Number(bar.dataset.done)))
                .observe(bar, {attributes: true, attributeFilter: ["data-done"]});
        }""",
        job["id"],
    )
    coordinator = threading.Thread(
        target=serve_jobs,
        args=(JobStore(settings.database_url), "pages"),
        kwargs={"once": True, "data_root": settings.data_root},
    )
    coordinator.start()
    try:
        page.wait_for_function(
            "(id) => document.querySelector(`#job-${id} .state`).textContent === 'succeeded'",
            arg=job["id"],
            timeout=120_000,
        )
    finally:
        coordinator.join()
    seen = page.evaluate("window.seen")
    # From 0 to both objects, never backwards (the two shards may land in one refresh).
    assert seen and seen[-1] == 2 and seen == sorted(seen)
    assert float(bar.get_attribute("value")) == 2
    row = page.locator(f"#job-{job['id']}")
    assert row.locator(".count").text_content() == "2 / 2"
    assert row.locator(".failed").text_content() == "1"
    assert row.locator(".rate").text_content() != "–"  # throughput is shown
    # The failed object is listed with its reason, and the good one has a drawn sample.
    failure = page.locator("#failures li", has_text="broken.stl")
    failure.wait_for()
    assert len(failure.locator(".error").text_content()) > 5
    # Drawing samples is work for the server: they ask for the token first.
    page.locator("#samples p", has_text="enter the API token").wait_for()
    page.fill("#token-form #token", TOKEN)
    page.click("#token-form button[type=submit]")
    sample = page.locator("#samples img").first
    sample.wait_for()
    page.wait_for_function(
        "() => { const img = document.querySelector('#samples img');"
        " return img && img.complete && img.naturalWidth === 96; }"
    )
    assert "box.stl" in page.locator("#samples figcaption").first.text_content()


def test_labelling_page_stores_labels_from_the_keyboard(server, page):
    labels_url = "/v1/labelling/pools/reference-demo/labels?annotator=ada"
    page.goto(f"{server}/label?pool=reference-demo")
    page.fill("#annotator", "ada")
    page.fill("#token", TOKEN)
    page.click("button[type=submit]")
    # Both views of the least sure candidate load (the object is prepared on first use).
    for view in ("oblique", "top"):
        page.wait_for_function(
            f"() => {{ const img = document.getElementById('view-{view}');"
            " return img.complete && img.naturalWidth === 360; }",
            timeout=120_000,
        )
    shown = int(page.locator("body").get_attribute("data-candidate"))
    first = _call(server, "/v1/labelling/pools/reference-demo/next?annotator=ada")
    assert first["candidate"]["candidate"] == shown and first["order"] == "uncertainty"

    page.keyboard.press("a")
    page.wait_for_function("(c) => document.body.dataset.candidate !== String(c)", arg=shown)
    labels = _call(server, labels_url)["data"]
    assert [(lb["candidate"], lb["decision"], lb["annotator"]) for lb in labels] == [
        (shown, "accept", "ada")
    ]
    pool_size = pq.read_metadata(default_reference_path()).num_rows
    assert f"1 of {pool_size} labelled" in page.locator("#progress-text").text_content()

    # Undo brings the same candidate back and removes the label.
    page.keyboard.press("u")
    page.wait_for_function("(c) => document.body.dataset.candidate === String(c)", arg=shown)
    assert _call(server, labels_url)["count"] == 0

    # Reject with the key, skip with the button; typing in a field never labels.
    page.keyboard.press("r")
    page.wait_for_function("(c) => document.body.dataset.candidate !== String(c)", arg=shown)
    second = int(page.locator("body").get_attribute("data-candidate"))
    page.click("button[data-decision=skip]")
    page.wait_for_function("(c) => document.body.dataset.candidate !== String(c)", arg=second)
    page.fill("#annotator", "ada")
    page.focus("#annotator")
    page.keyboard.press("a")
    decisions = [(lb["candidate"], lb["decision"]) for lb in _call(server, labels_url)["data"]]
    assert decisions == [(shown, "reject"), (second, "skip")]
    progress = page.locator("#progress-text").text_content()
    pool_size = pq.read_metadata(default_reference_path()).num_rows
    assert progress == f"1 of {pool_size} labelled · 2 by you"


def test_labelling_page_without_the_token_says_so_and_stores_nothing(server, page):
    page.goto(f"{server}/label?pool=reference-demo&annotator=bob")
    page.click("button[type=submit]")
    page.locator("body[data-candidate]").wait_for(state="attached")
    page.keyboard.press("a")
    page.wait_for_function("() => document.getElementById('status').className === 'error'")
    assert "bearer token" in page.locator("#status").text_content()
    labels = _call(server, "/v1/labelling/pools/reference-demo/labels")
    assert labels["count"] == 0
