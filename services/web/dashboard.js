// The jobs dashboard: a row per job whose progress bar follows the job's SSE stream.
"use strict";

const FINISHED = new Set(["succeeded", "failed", "cancelled"]);
const streams = new Map(); // job id -> EventSource, for jobs still running
let selected = null;

function text(value) {
  return value === null || value === undefined ? "–" : String(value);
}

function duration(seconds) {
  if (seconds === null || seconds === undefined) return "–";
  if (seconds < 90) return `${Math.round(seconds)} s`;
  if (seconds < 5400) return `${Math.round(seconds / 60)} min`;
  return `${(seconds / 3600).toFixed(1)} h`;
}

function row(job) {
  let tr = document.getElementById(`job-${job.id}`);
  if (!tr) {
    tr = document.createElement("tr");
    tr.id = `job-${job.id}`;
    tr.className = "job";
    tr.innerHTML = `<td class="id"></td><td class="corpus"></td><td><span class="state"></span></td>
      <td><progress max="1" value="0"></progress> <span class="count"></span></td>
      <td class="rate"></td><td class="grasps"></td><td class="eta"></td><td class="failed"></td>`;
    tr.addEventListener("click", () => select(job.id));
    document.getElementById("jobs").appendChild(tr);
  }
  tr.querySelector(".id").textContent = job.id.slice(0, 8);
  tr.querySelector(".id").title = job.id;
  tr.querySelector(".corpus").textContent = job.corpus;
  const state = tr.querySelector(".state");
  state.textContent = job.state;
  state.className = `state ${job.state}`;
  const bar = tr.querySelector("progress");
  bar.max = Math.max(job.objects_total, 1);
  bar.value = job.objects_done;
  bar.dataset.done = job.objects_done;
  tr.querySelector(".count").textContent = `${job.objects_done} / ${job.objects_total}`;
  tr.querySelector(".rate").textContent =
    job.objects_per_minute === null ? "–" : job.objects_per_minute.toFixed(1);
  tr.querySelector(".grasps").textContent = `${job.grasps} (${job.positives})`;
  tr.querySelector(".eta").textContent = FINISHED.has(job.state) ? "done" : duration(job.eta_seconds);
  tr.querySelector(".failed").textContent = text(job.objects_failed);
  tr.classList.toggle("selected", job.id === selected);
  if (job.id === selected) detail(job);
}

async function refresh(jobId) {
  const response = await fetch(`/v1/jobs/${jobId}`);
  if (!response.ok) return;
  const job = await response.json();
  row(job);
  follow(job);
  if (jobId === selected) samples(jobId);
}

function follow(job) {
  if (FINISHED.has(job.state)) {
    const stream = streams.get(job.id);
    if (stream) {
      stream.close();
      streams.delete(job.id);
      // The job may end without a last event (the periodic list saw it first): its
      // samples are redrawn once more, so the box never stays at an earlier state.
      if (job.id === selected) samples(job.id);
    }
    return;
  }
  if (streams.has(job.id)) return;
  const stream = new EventSource(`/v1/jobs/${job.id}/events`);
  // Every event may move a count, so each one re-reads the job (a small JSON document).
  for (const kind of ["queued", "state", "shard", "shard_failed"]) {
    stream.addEventListener(kind, () => refresh(job.id));
  }
  streams.set(job.id, stream);
}

function detail(job) {
  document.getElementById("detail").hidden = false;
  document.getElementById("detail-title").textContent = `Job ${job.id} · ${job.corpus}`;
  const list = document.getElementById("failures");
  list.replaceChildren();
  if (!job.errors.length) {
    const item = document.createElement("li");
    item.className = "muted";
    item.textContent = job.error ? job.error : "none";
    list.appendChild(item);
  }
  for (const failure of job.errors) {
    const item = document.createElement("li");
    item.innerHTML = "<code></code>: <span class='error'></span>";
    item.querySelector("code").textContent = failure.object_id;
    item.querySelector("span").textContent = failure.error || "unknown reason";
    list.appendChild(item);
  }
}

// Drawing a sample image costs the server a render, so the images need the API token
// (typed below the samples, kept in this tab's session storage as on the labelling page).
const TOKEN_PROMPT = "<p class='muted'>enter the API token to see sample images</p>";
function token() {
  return sessionStorage.getItem("gmd-token");
}

// Refreshes come from several streams at once; the samples box is redrawn by one call at a
// time, in order, so that a late answer from before the first shard cannot replace a newer
// state (such as the prompt for the token) after the job's last refresh.
let drawing = Promise.resolve();
function samples(jobId) {
  drawing = drawing.then(() => drawSamples(jobId)).catch(() => {});
  return drawing;
}

async function drawSamples(jobId) {
  const response = await fetch(`/v1/jobs/${jobId}/previews?limit=8`);
  if (!response.ok) return;
  const previews = await response.json();
  const box = document.getElementById("samples");
  const shown = new Set([...box.querySelectorAll("img")].map((img) => img.dataset.url));
  if (previews.count === 0 && !shown.size) {
    box.innerHTML = "<p class='muted'>no committed shard yet</p>";
    return;
  }
  if (!token()) {
    box.innerHTML = TOKEN_PROMPT;
    return;
  }
  box.querySelector("p")?.remove();
  for (const preview of previews.data) {
    if (shown.has(preview.url)) continue;
    const figure = document.createElement("figure");
    figure.innerHTML = "<img alt='annotated depth image'><figcaption></figcaption>";
    const img = figure.querySelector("img");
    img.dataset.url = preview.url;
    figure.querySelector("figcaption").textContent = `${preview.object_id} · ${preview.shard_id}`;
    box.appendChild(figure);
    const picture = await fetch(preview.url, { headers: { Authorization: `Bearer ${token()}` } });
    if (picture.status === 401) {
      box.innerHTML = TOKEN_PROMPT; // a wrong or revoked token
      return;
    }
    if (!picture.ok) {
      figure.querySelector("figcaption").textContent += ` (${picture.status})`;
      continue;
    }
    img.src = URL.createObjectURL(await picture.blob());
  }
}

document.getElementById("token-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const field = document.getElementById("token");
  if (field.value) sessionStorage.setItem("gmd-token", field.value);
  field.value = "";
  if (selected) {
    document.getElementById("samples").replaceChildren();
    samples(selected);
  }
});

function select(jobId) {
  selected = jobId;
  document.getElementById("samples").replaceChildren();
  refresh(jobId);
  for (const tr of document.querySelectorAll("tr.job")) {
    tr.classList.toggle("selected", tr.id === `job-${jobId}`);
  }
}

async function load() {
  const response = await fetch("/v1/jobs?limit=50");
  const body = document.getElementById("jobs");
  if (!response.ok) {
    body.innerHTML = `<tr><td colspan="8" class="error">could not list jobs (${response.status})</td></tr>`;
    return;
  }
  const jobs = await response.json();
  body.querySelector("td.muted")?.parentElement.remove();
  if (!jobs.count && !body.children.length) {
    body.innerHTML = "<tr><td colspan='8' class='muted'>no jobs yet: submit one with <code>gmd submit</code> or POST /v1/jobs</td></tr>";
    return;
  }
  if (jobs.count) body.querySelector("td[colspan]")?.parentElement.remove();
  for (const job of jobs.data) {
    row(job);
    follow(job);
  }
  if (selected === null && jobs.count) select(jobs.data[0].id);
}

load();
// New jobs appear without a reload; running ones move through their streams.
setInterval(load, 5000);
