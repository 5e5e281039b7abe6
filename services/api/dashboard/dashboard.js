// Kiln's dashboard: the jobs API drawn as tables and inline SVG, refreshed every few seconds.
// The API key comes from `?key=` once (then kept in localStorage and taken out of the
// address bar, so it is not left in the history or a shared link), from localStorage, or from
// the form. Everything from the API is inserted as text, never as HTML.
"use strict";

const KEY_ITEM = "kiln.apiKey";
const params = new URLSearchParams(location.search);
const REFRESH_MS = 1000 * Math.max(1, Number(params.get("refresh")) || 5);
const SVG = "http://www.w3.org/2000/svg";

// What the tests (and a curious user in the console) can read.
const dashboard = { refreshes: 0, jobs: [], timings: null, error: null, refreshMs: REFRESH_MS };
window.kilnDashboard = dashboard;

const $ = (id) => document.getElementById(id);

class AuthError extends Error {}

function takeKeyFromAddress() {
  const key = params.get("key");
  if (!key) return;
  localStorage.setItem(KEY_ITEM, key);
  params.delete("key");
  const rest = params.toString();
  history.replaceState(null, "", location.pathname + (rest ? "?" + rest : "") + location.hash);
}

async function api(path) {
  const key = localStorage.getItem(KEY_ITEM);
  if (!key) throw new AuthError("enter an API key");
  const response = await fetch(path, { headers: { Authorization: "Bearer " + key } });
  if (response.status === 404 && path.endsWith("/timings")) return null;
  const body = await response.json().catch(() => ({}));
  if (response.status === 401) throw new AuthError(body.detail || "the API key is not valid");
  if (!response.ok) throw new Error(`${path}: ${response.status} ${body.detail || ""}`);
  return body;
}

// Python's rounding to a whole number (half to even), which `format(x, ".0f")` uses and
// toFixed(0) does not (it rounds half up): KiB-granular memory often lands on exactly .5 MiB.
// With one decimal no binary value is an exact tie, so toFixed(1) agrees with Python.
function roundHalfEven(x) {
  const floor = Math.floor(x), rest = x - floor;
  if (rest !== 0.5) return Math.round(x);
  return floor % 2 === 0 ? floor : floor + 1;
}

// The same rules as workers/stage_timings.py's format_seconds and format_bytes.
function formatSeconds(s) {
  if (s === null || s === undefined) return "-";
  if (s < 100) return s.toFixed(1) + " s";
  if (s < 6000) return (s / 60).toFixed(1) + " m";
  return (s / 3600).toFixed(1) + " h";
}

function formatBytes(size) {
  if (size === null || size === undefined) return "-";
  if (size < 2 ** 30) return roundHalfEven(size / 2 ** 20) + " MiB";
  return (size / 2 ** 30).toFixed(1) + " GiB";
}

const formatShare = (share) => (share === null ? "-" : (100 * share).toFixed(1) + " %");
const formatHours = (hours) => (hours === null ? "-" : hours.toFixed(1));

function cell(row, text, field, numeric) {
  const td = row.insertCell();
  td.textContent = text;
  if (field) td.dataset.field = field;
  if (numeric) td.className = "number";
  return td;
}

function selectedId() {
  const match = location.hash.match(/^#job=([\w-]+)$/);
  if (match) return match[1];
  return dashboard.jobs.length ? dashboard.jobs[0].id : null;
}

function drawJobs(list) {
  $("job-count").textContent = `(${list.total})`;
  const body = $("jobs").tBodies[0];
  body.replaceChildren();
  const selected = selectedId();
  for (const job of list.jobs) {
    const row = body.insertRow();
    row.dataset.jobId = job.id;
    if (job.id === selected) row.className = "selected";
    const link = document.createElement("a");
    link.href = "#job=" + job.id;
    link.textContent = job.id.slice(0, 12);
    cell(row, "", "id").append(link);
    const state = cell(row, job.state, "state");
    state.className = "state " + job.state;
    cell(row, job.stage || "-", "stage");
    const progress = cell(row, "", "percent");
    const bar = document.createElement("span");
    bar.className = "bar";
    const fill = document.createElement("div");
    fill.style.width = job.percent + "%";
    bar.append(fill);
    const percent = document.createElement("span");
    percent.textContent = " " + roundHalfEven(job.percent) + " %";
    progress.append(bar, percent);
    cell(row, job.preset, "preset");
    cell(row, new Date(job.created_at).toLocaleString(), "created");
    cell(row, job.error ? `${job.error_stage || "job"}: ${job.error}` : "", "error");
  }
}

function drawStages(timings) {
  const body = $("stages").tBodies[0];
  body.replaceChildren();
  for (const stage of timings.stages) {
    const row = body.insertRow();
    row.dataset.stage = stage.stage;
    cell(row, stage.stage, "stage");
    cell(row, stage.status, "status");
    cell(row, formatSeconds(stage.wall_s), "wall", true);
    cell(row, formatSeconds(stage.cpu_s), "cpu", true);
    cell(row, formatBytes(stage.peak_rss_bytes), "peak", true);
    cell(row, formatShare(stage.share), "share", true);
    cell(row, formatHours(stage.reference_hours), "reference", true);
  }
  const foot = $("stages").tFoot;
  foot.replaceChildren();
  const total = foot.insertRow();
  total.dataset.stage = "total";
  const sum = timings.total;
  for (const [text, field] of [
    ["total", "stage"], [timings.status, "status"], [formatSeconds(sum.wall_s), "wall"],
    [formatSeconds(sum.cpu_s), "cpu"], [formatBytes(sum.peak_rss_bytes), "peak"],
    [formatShare(sum.share), "share"], [formatHours(sum.reference_hours), "reference"],
  ]) cell(total, text, field, !["stage", "status"].includes(field));
  $("reference-source").textContent = timings.reference_source;
  drawShares(timings);
}

function svgElement(name, attributes, text) {
  const element = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attributes)) element.setAttribute(key, value);
  if (text !== undefined) element.textContent = text;
  return element;
}

// Two bars per stage: its share of this job's wall time, and its BOG hours' share of theirs.
function drawShares(timings) {
  const svg = $("shares");
  const rows = timings.stages.filter((s) => s.share !== null || s.reference_hours !== null);
  const label = 80, width = 260, rowHeight = 26;
  svg.setAttribute("width", label + width + 60);
  svg.setAttribute("height", rows.length * rowHeight + 6);
  svg.replaceChildren();
  const paperTotal = timings.total.reference_hours;
  const pairs = rows.map((stage) => [
    stage.share || 0, stage.reference_hours ? stage.reference_hours / paperTotal : 0]);
  const scale = width / Math.max(...pairs.flat(), 0.01);  // the longest bar fills the width
  rows.forEach((stage, k) => {
    const y = 3 + k * rowHeight;
    svg.append(svgElement("text", { x: 0, y: y + 14 }, stage.stage));
    const [ours, theirs] = pairs[k];
    for (const [share, kind, dy] of [[ours, "job", 0], [theirs, "paper", 11]]) {
      svg.append(svgElement("rect", {
        x: label, y: y + dy, width: Math.max(share * scale, 0.5), height: 9, class: kind,
        "data-stage": stage.stage, "data-kind": kind, "data-share": share,
      }));
      svg.append(svgElement("text", { x: label + share * scale + 4, y: y + dy + 8 },
        (100 * share).toFixed(1) + " %"));
    }
  });
}

function drawCurve(id, steps, values) {
  const svg = $(id);
  const w = 300, h = 150, left = 44, bottom = 18;
  svg.setAttribute("width", w);
  svg.setAttribute("height", h);
  svg.replaceChildren();
  const lo = Math.min(...values), hi = Math.max(...values);
  const span = hi - lo || 1, first = steps[0], last = steps[steps.length - 1];
  const x = (s) => left + ((s - first) / (last - first || 1)) * (w - left - 6);
  const y = (v) => 6 + (1 - (v - lo) / span) * (h - bottom - 12);
  svg.append(svgElement("line", { x1: left, y1: 6, x2: left, y2: h - bottom, class: "axis" }));
  svg.append(svgElement("line", {
    x1: left, y1: h - bottom, x2: w - 6, y2: h - bottom, class: "axis" }));
  svg.append(svgElement("text", { x: 2, y: 14 }, hi.toPrecision(3)));
  svg.append(svgElement("text", { x: 2, y: h - bottom }, lo.toPrecision(3)));
  svg.append(svgElement("text", { x: left, y: h - 4 }, "step " + first));
  svg.append(svgElement("text", { x: w - 70, y: h - 4 }, "step " + last));
  const points = steps.map((s, i) => `${x(s).toFixed(1)},${y(values[i]).toFixed(1)}`);
  svg.append(svgElement("polyline", { points: points.join(" "), "data-points": steps.length }));
}

function drawDetail(job, timings) {
  $("detail").hidden = !job;
  if (!job) return;
  $("detail-id").textContent = job.id;
  $("detail-state").textContent = job.state;
  $("detail-state").className = "state " + job.state;
  showViewerLink(job);
  $("no-timings").hidden = timings !== null;
  $("timings-block").hidden = timings === null;
  const field = timings && timings.stages.find((s) => s.stage === "field");
  const curve = field && field.figures && field.figures.curve;
  $("curve-block").hidden = !(curve && curve.step.length > 1);
  if (timings) drawStages(timings);
  if (curve && curve.step.length > 1) {
    drawCurve("loss-curve", curve.step, curve.loss);
    drawCurve("psnr-curve", curve.step, curve.psnr);
  }
}

// A succeeded job's signed viewer link (GET /v1/jobs/{id}/viewer), asked for once per job.
function showViewerLink(job) {
  const link = $("detail-viewer");
  if (job.state !== "succeeded") {
    link.hidden = true;
    link.dataset.job = "";
    return;
  }
  if (link.dataset.job === job.id) return;
  link.dataset.job = job.id;
  link.hidden = true;
  api(`/v1/jobs/${job.id}/viewer`).then(
    (answer) => {
      if (link.dataset.job !== job.id) return;
      link.href = answer.url;
      link.hidden = false;
    },
    () => { link.dataset.job = ""; },
  );
}

function askForKey(message) {
  $("main").hidden = true;
  $("forget").hidden = true;
  $("key-form").hidden = false;
  $("key-message").textContent = message;
}

async function refresh() {
  try {
    const list = await api("/v1/jobs?limit=50");
    dashboard.jobs = list.jobs;
    const id = selectedId();
    const job = list.jobs.find((j) => j.id === id) || (id ? await api("/v1/jobs/" + id) : null);
    const timings = job ? await api(`/v1/jobs/${job.id}/timings`) : null;
    dashboard.timings = timings;
    $("key-form").hidden = true;
    $("main").hidden = false;
    $("forget").hidden = false;
    $("error").hidden = true;
    drawJobs(list);
    drawDetail(job, timings);
    dashboard.error = null;
    $("updated").textContent = "updated " + new Date().toLocaleTimeString();
  } catch (error) {
    dashboard.error = error.message;
    if (error instanceof AuthError) {
      askForKey(error.message);
    } else {
      $("error").hidden = false;
      $("error").textContent = "could not refresh: " + error.message;
    }
  }
  dashboard.refreshes += 1;
}

$("key-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const key = $("key-input").value.trim();
  if (key) localStorage.setItem(KEY_ITEM, key);
  $("key-input").value = "";
  refresh();
});
$("forget").addEventListener("click", () => {
  localStorage.removeItem(KEY_ITEM);
  askForKey("the key was forgotten; enter one to continue");
});
window.addEventListener("hashchange", refresh);

takeKeyFromAddress();
refresh();
setInterval(() => { if (!document.hidden) refresh(); }, REFRESH_MS);
