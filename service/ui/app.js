// The lidarplace page: databases, the map of one, and a dropped scan's places and poses on it. Every number
// comes from the service's own API (/v1/...), with the API key of this browser session where one is given.
"use strict";

const KEY_STORE = "lidarplace-api-key";
const SESSION_COLOURS = ["#1f5fa8", "#b34a00", "#2a7d2a", "#8b2a8b", "#8a6d00", "#00707a", "#a8324a", "#4a4a4a"];
const state = { database: null, trajectory: null, view: null, answer: null };

const $ = (id) => document.getElementById(id);

function withKey(headers = {}) {
  // the API key of this browser session, where one is given
  const key = sessionStorage.getItem(KEY_STORE);
  return key ? { ...headers, "X-API-Key": key } : { ...headers };
}

function swatch(colour) {
  const element = document.createElement("span");
  element.className = "swatch";
  element.style.background = colour;
  return element;
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: withKey(options.headers) });
  const body = response.headers.get("content-type")?.includes("json") ? await response.json() : null;
  if (!response.ok) {
    const detail = body && body.detail !== undefined ? body.detail : response.statusText;
    throw new Error(`${response.status} ${typeof detail === "string" ? detail : JSON.stringify(detail)}`);
  }
  return body;
}

function say(element, text, isError = false) {
  element.textContent = text;
  element.classList.toggle("error", isError);
}

function dot(context, px, py, radius, colour) {
  context.fillStyle = colour;
  context.beginPath();
  context.arc(px, py, radius, 0, 2 * Math.PI);
  context.fill();
}

function sessionColours() {
  // session -> colour for the chosen database, in the order the trajectory first lists the sessions
  const sessions = [...new Set(state.trajectory.sessions)];
  return new Map(sessions.map((session, index) => [session, SESSION_COLOURS[index % SESSION_COLOURS.length]]));
}

function placeIndex() {
  // place id -> its row in the trajectory's columns
  return new Map(state.trajectory.ids.map((id, index) => [id, index]));
}

function megabytes(bytes) {
  return `${(bytes / 1e6).toFixed(1)} MB`;
}

async function loadDatabases() {
  const status = $("databases-status");
  let databases;
  try {
    databases = await api("/v1/databases");
  } catch (error) {
    say(status, `cannot list the databases: ${error.message}`, true);
    return;
  }
  const body = $("databases").querySelector("tbody");
  body.replaceChildren();
  for (const database of databases) {
    const row = body.insertRow();
    const button = document.createElement("button");
    button.textContent = database.name;
    button.addEventListener("click", () => chooseDatabase(database.name));
    row.insertCell().append(button);
    for (const text of [database.encoder.name, database.places, database.sessions.join(", "),
                        megabytes(database.size_bytes)]) {
      row.insertCell().textContent = text;
    }
    row.dataset.name = database.name;
  }
  say(status, databases.length ? `${databases.length} database(s); choose one to see its map`
                               : "no databases yet: build one with a job (POST /v1/jobs)");
  if (!state.database && databases.length) {
    await chooseDatabase(databases.some((d) => d.name === "demo") ? "demo" : databases[0].name);
  }
}

async function chooseDatabase(name) {
  state.database = name;
  state.answer = null;
  for (const row of $("databases").querySelectorAll("tbody tr")) {
    row.classList.toggle("chosen", row.dataset.name === name);
  }
  $("map-name").textContent = name;
  try {
    state.trajectory = await api(`/v1/databases/${encodeURIComponent(name)}/trajectory`);
  } catch (error) {
    state.trajectory = null;
    say($("legend"), `cannot read the places of ${name}: ${error.message}`, true);
    drawMap();
    return;
  }
  const legend = $("legend");
  legend.replaceChildren(`${state.trajectory.ids.length} places with a pose; sessions:`);
  for (const [session, colour] of sessionColours()) legend.append(swatch(colour), session);
  legend.classList.remove("error");
  clearQuery();
  drawMap();
}

function mapView(canvas) {
  // the places and the query's poses fitted into the canvas
  const xs = [...state.trajectory.x], ys = [...state.trajectory.y];
  for (const pose of queryPoses()) { xs.push(pose.x); ys.push(pose.y); }
  return fitView(canvas, xs, ys);
}

function fitView(canvas, xs, ys, margin = 30) {
  // metres to pixels, the same scale on both axes, the points centred
  const [minX, maxX, minY, maxY] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const scale = Math.min((canvas.width - 2 * margin) / Math.max(maxX - minX, 1),
                         (canvas.height - 2 * margin) / Math.max(maxY - minY, 1));
  const offsetX = (canvas.width - scale * (maxX - minX)) / 2, offsetY = (canvas.height - scale * (maxY - minY)) / 2;
  return { scale, toPixel: (x, y) => [offsetX + (x - minX) * scale, canvas.height - offsetY - (y - minY) * scale] };
}

const POSE_NAMES = { verified: "verified (green)", apr: "map-free (orange)" };
const SOURCES = { verified: "registration against a retrieved place",
                  verified_near_apr: "registration against a place near the map-free pose", apr: "the map-free pose model" };

function poseOf(estimate, kind) {
  const pose = estimate.pose;
  return { kind, x: pose[0][3], y: pose[1][3], yaw: Math.atan2(pose[1][0], pose[0][0]),
           confidence: estimate.confidence, method: estimate.method };
}

function queryPoses() {
  // the answer's best pose first (best: true), then the other estimate, e.g. the map-free pose beside a verified one
  const estimates = state.answer?.pose_estimates || {};
  const poses = [];
  if (estimates.best) {
    const kind = estimates.best.source === "apr" ? "apr" : "verified";
    poses.push({ ...poseOf(estimates.best, kind), best: true, source: estimates.best.source,
                 calibrated: estimates.best.calibrated });
  }
  for (const kind of ["verified", "apr"]) {
    if (estimates[kind] && !poses.some((pose) => pose.kind === kind)) poses.push(poseOf(estimates[kind], kind));
  }
  return poses;
}

function drawMap() {
  const canvas = $("map");
  const context = canvas.getContext("2d");
  context.clearRect(0, 0, canvas.width, canvas.height);
  $("tooltip").hidden = true;
  const trajectory = state.trajectory;
  if (!trajectory || !trajectory.ids.length) {
    state.view = null;
    return;
  }
  const view = state.view = mapView(canvas);
  const colours = sessionColours();
  trajectory.ids.forEach((_, index) => {
    const [px, py] = view.toPixel(trajectory.x[index], trajectory.y[index]);
    dot(context, px, py, 3, colours.get(trajectory.sessions[index]));
  });
  if (!state.answer) return;
  const where = placeIndex();
  context.font = "bold 13px system-ui, sans-serif";
  for (const match of state.answer.matches) {
    const index = where.get(match.id);
    if (index === undefined) continue;
    const [px, py] = view.toPixel(trajectory.x[index], trajectory.y[index]);
    context.strokeStyle = "#1a1a1a";
    context.lineWidth = 2;
    context.beginPath();
    context.arc(px, py, 8, 0, 2 * Math.PI);
    context.stroke();
    context.fillStyle = "#1a1a1a";
    context.fillText(String(match.rank), px + 10, py - 8);
  }
  for (const pose of queryPoses().reverse()) { // the best pose last, on top
    drawArrow(context, view, pose, pose.kind === "verified" ? "#2a7d2a" : "#b34a00");
  }
}

function drawArrow(context, view, pose, colour) {
  // the best pose: a long arrow from a ringed dot; another estimate: a short thin one
  const [px, py] = view.toPixel(pose.x, pose.y);
  const length = pose.best ? 30 : 18, yaw = -pose.yaw; // canvas y points down
  const [tipX, tipY] = [px + length * Math.cos(yaw), py + length * Math.sin(yaw)];
  context.strokeStyle = context.fillStyle = colour;
  context.lineWidth = pose.best ? 4 : 2;
  if (pose.best) {
    context.beginPath();
    context.arc(px, py, 6, 0, 2 * Math.PI);
    context.stroke();
  }
  context.beginPath();
  context.moveTo(px, py);
  context.lineTo(tipX, tipY);
  context.stroke();
  context.beginPath();
  context.moveTo(tipX, tipY);
  for (const side of [-0.5, 0.5]) {
    context.lineTo(tipX - 9 * Math.cos(yaw + side), tipY - 9 * Math.sin(yaw + side));
  }
  context.closePath();
  context.fill();
}

function showTooltip(event) {
  const tooltip = $("tooltip"), trajectory = state.trajectory, view = state.view;
  if (!view) { tooltip.hidden = true; return; }
  const canvas = $("map"), box = canvas.getBoundingClientRect();
  const mx = (event.clientX - box.left) * canvas.width / box.width, my = (event.clientY - box.top) * canvas.height / box.height;
  let nearest = -1, best = 36; // within 6 pixels
  trajectory.ids.forEach((_, index) => {
    const [px, py] = view.toPixel(trajectory.x[index], trajectory.y[index]);
    const d = (px - mx) ** 2 + (py - my) ** 2;
    if (d < best) { best = d; nearest = index; }
  });
  if (nearest < 0) { tooltip.hidden = true; return; }
  const time = trajectory.timestamps[nearest];
  tooltip.textContent = `place ${trajectory.ids[nearest]}: session ${trajectory.sessions[nearest]}, ` +
    `frame ${trajectory.frames[nearest]}${time === null ? "" : `, t ${time.toFixed(2)} s`}`;
  tooltip.style.left = `${mx + 12}px`;
  tooltip.style.top = `${my + 12}px`;
  tooltip.hidden = false;
}

function clearQuery() {
  $("matches").querySelector("tbody").replaceChildren();
  for (const id of ["query-status", "poses", "timings"]) say($(id), "");
  const view = $("scan-view");
  view.getContext("2d").clearRect(0, 0, view.width, view.height);
}

async function runQuery(file) {
  if (!state.database) { say($("query-status"), "choose a database first", true); return; }
  clearQuery();
  say($("query-status"), `querying ${state.database} with ${file.name} ...`);
  const bytes = await file.arrayBuffer();
  const top = Math.max(1, Math.min(100, Number($("top-n").value) || 5));
  try {
    state.answer = await api(`/v1/databases/${encodeURIComponent(state.database)}/query?top_n=${top}&preview=8000`, {
      method: "POST", body: bytes, headers: { "content-type": "application/octet-stream" } });
  } catch (error) {
    state.answer = null;
    say($("query-status"), `the query failed: ${error.message}`, true);
    drawMap();
    return;
  }
  showAnswer(file.name);
  drawScan(state.answer.preview);
  drawMap();
}

function showAnswer(name) {
  const answer = state.answer;
  const best = queryPoses()[0];
  const body = $("matches").querySelector("tbody");
  const where = placeIndex();
  for (const match of answer.matches) {
    const row = body.insertRow();
    const index = where.get(match.id);
    const metres = best && index !== undefined
      ? Math.hypot(state.trajectory.x[index] - best.x, state.trajectory.y[index] - best.y).toFixed(1) : "-";
    const verified = match.verification ? (match.verification.verified ? "yes" : "no") : "-";
    for (const text of [match.rank, match.id, match.session, match.frame, match.distance.toFixed(3), metres, verified]) {
      row.insertCell().textContent = text;
    }
  }
  say($("query-status"), `${name}: ${answer.points} points, ${answer.matches.length} places`);
  const poses = queryPoses().map((pose) => {
    const where = `${POSE_NAMES[pose.kind]} x ${pose.x.toFixed(2)} m, y ${pose.y.toFixed(2)} m, ` +
      `yaw ${(pose.yaw * 180 / Math.PI).toFixed(1)} deg, `;
    if (!pose.best) return `also ${where}confidence ${pose.confidence.toFixed(2)} (${pose.method})`;
    const confidence = pose.calibrated
      ? `${(100 * pose.confidence).toFixed(0)}% likely within 2 m and 5 deg`
      : `confidence ${pose.confidence.toFixed(2)}, not calibrated`;
    return `best pose, from ${SOURCES[pose.source]}: ${where}${confidence} (${pose.method})`;
  });
  say($("poses"), poses.length ? poses.join("; ") : "no pose: nothing verified and no pose model");
  say($("timings"), "timings: " + Object.entries(answer.timings_ms).map(([k, v]) => `${k} ${v.toFixed(1)} ms`).join(", "));
}

function drawScan(points) {
  // the service's preview of the scan: sensor-frame x, y of some of its points, whatever its format
  const canvas = $("scan-view"), context = canvas.getContext("2d"), half = 40, scale = canvas.width / (2 * half);
  context.fillStyle = "#1f5fa8";
  for (const [x, y] of points || []) {
    if (Math.abs(x) < half && Math.abs(y) < half) {
      context.fillRect(canvas.width / 2 + x * scale, canvas.height / 2 - y * scale, 1.5, 1.5);
    }
  }
}

const JOB_EXAMPLES = {
  evaluate: { protocol: "pnv", db_sequence: "demo/00", query_sequence: "demo/01" },
  build: { sequence: "demo/01", database: "demo-01" },
  calibrate: { database: "demo", sequence: "demo/01" },
  train: { encoder: "bspr", sequences: ["demo/00"], epochs: 1 },
  // the demo's 10 frames have no revisit: adapt refuses them and says what a drive needs
  adapt: { sequences: ["demo/00"], config: { epochs: 4, max_steps: 20, batch_size: 8 } },
};
const shownReports = new Set();
const OUTCOME_COLOURS = { TP: "#2a7d2a", FP: "#a40000", FN: "#b34a00", TN: "#4a4a4a", ignored: "#9a9a9a" };

async function submitJob(event) {
  event.preventDefault();
  let params;
  try {
    params = JSON.parse($("job-params").value);
  } catch (error) {
    say($("jobs-status"), `the parameters are not JSON: ${error.message}`, true);
    return;
  }
  try {
    const job = await api("/v1/jobs", { method: "POST", headers: { "content-type": "application/json" },
                                        body: JSON.stringify({ kind: $("job-kind").value, params }) });
    say($("jobs-status"), `job ${job.id} submitted`);
  } catch (error) {
    say($("jobs-status"), `the job was refused: ${error.message}`, true);
    return;
  }
  pollJobs();
}

let polling = null;

async function pollJobs() {
  clearTimeout(polling);
  let jobs;
  try {
    jobs = await api("/v1/jobs");
  } catch (error) {
    say($("jobs-status"), `cannot list the jobs: ${error.message}`, true);
    return;
  }
  const body = $("jobs").querySelector("tbody");
  body.replaceChildren();
  for (const job of jobs) {
    const row = body.insertRow();
    row.dataset.state = job.state;
    row.insertCell().textContent = job.id;
    row.insertCell().textContent = job.kind;
    row.insertCell().textContent = job.state;
    const bar = document.createElement("progress");
    bar.max = 1;
    bar.value = job.progress;
    bar.setAttribute("aria-label", `progress of job ${job.id}`);
    row.insertCell().append(bar, ` ${Math.round(100 * job.progress)}%`);
    row.insertCell().textContent = job.error || job.message || "";
    if (job.kind in REPORTS && job.state === "succeeded" && !shownReports.has(job.id)) {
      shownReports.add(job.id);
      REPORTS[job.kind](job);
    }
  }
  if (jobs.some((job) => job.state === "queued" || job.state === "running")) {
    polling = setTimeout(pollJobs, 1000);
    return true;
  }
  if (jobs.some((job) => job.kind === "build" && job.state === "succeeded")) loadDatabases();
  return false;
}

async function showReport(job) {
  $("report").hidden = false;
  $("report-title").textContent = `evaluation ${job.id}: ${job.result.protocol}`;
  const f1 = job.result.max_f1, recall = job.result.recall_at_1;
  $("report-summary").textContent = [
    f1 === null || f1 === undefined ? null : `max-F1 ${f1.toFixed(3)}`,
    recall === null || recall === undefined ? null : `recall@1 ${(100 * recall).toFixed(1)}%`,
    ...(job.result.warnings || []).map((warning) => `warning: ${warning.message}`),
  ].filter(Boolean).join("; ") || job.result.summary.join("; ");
  for (const [id, name] of [["report-pr", "pr_curve.png"], ["report-recall", "recall_at_n.png"]]) {
    const response = await artifact(job, name);
    if (response.ok) $(id).src = URL.createObjectURL(await response.blob());
  }
  const queries = await artifact(job, "queries.csv");
  if (queries.ok) drawOutcomes(await queries.text());
}

function percent(value) {
  return value === null || value === undefined ? "none" : `${(100 * value).toFixed(1)}%`;
}

async function showAdapt(job) {
  const result = job.result;
  $("adapt-report").hidden = false;
  $("adapt-title").textContent = `adaptation ${job.id}: ` +
    (result.checkpoint ? "the adapted weights won" : "the bundled weights stay");
  const figures = (name, scores) => `${name} recall@1 ${percent(scores.recall_at_1)}, max-F1 ` +
    `${scores.max_f1 === null || scores.max_f1 === undefined ? "none" : scores.max_f1.toFixed(3)}`;
  $("adapt-figures").textContent = `on the ${result.check_revisits} revisit queries held out to check: ` +
    `${figures("bundled", result.bundled)}; ${figures("adapted", result.adapted)}; ranking ${result.ranking}`;
  $("adapt-reasons").replaceChildren(...result.reasons.map((reason) => {
    const item = document.createElement("li");
    item.textContent = reason;
    return item;
  }));
  const build = result.build_job || {};
  $("adapt-use").textContent = `a build job with encoder ${build.encoder || "bspr"}, options ` +
    `${JSON.stringify(build.options || {})} and rerank ${build.rerank} uses what it chose`;
  const curve = await artifact(job, "validation.png");
  if (curve.ok) $("adapt-curve").src = URL.createObjectURL(await curve.blob());
}

const REPORTS = { evaluate: showReport, adapt: showAdapt };

function artifact(job, name) {
  return fetch(`/v1/jobs/${job.id}/artifacts/${name}`, { headers: withKey() });
}

function drawOutcomes(text) {
  // queries.csv: one row a query with its outcome and world x, y
  const [header, ...lines] = text.trim().split("\n");
  const columns = header.split(",");
  const [outcome, x, y] = ["outcome", "x", "y"].map((name) => columns.indexOf(name));
  const rows = lines.map((line) => line.split(",")).map((cells) => ({
    outcome: cells[outcome], x: Number(cells[x]), y: Number(cells[y]) }));
  const canvas = $("outcomes"), context = canvas.getContext("2d");
  context.clearRect(0, 0, canvas.width, canvas.height);
  if (!rows.length) return;
  const view = fitView(canvas, rows.map((row) => row.x), rows.map((row) => row.y));
  const counts = {};
  for (const row of rows) {
    counts[row.outcome] = (counts[row.outcome] || 0) + 1;
    const [px, py] = view.toPixel(row.x, row.y);
    dot(context, px, py, 4, OUTCOME_COLOURS[row.outcome] || "#1a1a1a");
  }
  const legend = $("outcome-legend");
  legend.replaceChildren();
  for (const [name, count] of Object.entries(counts)) {
    legend.append(swatch(OUTCOME_COLOURS[name] || "#1a1a1a"), `${name} ${count}`);
  }
}

function setUp() {
  const keyField = $("api-key");
  keyField.value = sessionStorage.getItem(KEY_STORE) || "";
  keyField.addEventListener("change", () => {
    if (keyField.value) sessionStorage.setItem(KEY_STORE, keyField.value);
    else sessionStorage.removeItem(KEY_STORE);
    loadDatabases();
    pollJobs();
  });
  $("map").addEventListener("mousemove", showTooltip);
  $("map").addEventListener("mouseleave", () => { $("tooltip").hidden = true; });
  $("scan-file").addEventListener("change", (event) => {
    if (event.target.files.length) runQuery(event.target.files[0]);
  });
  const drop = $("drop");
  drop.addEventListener("dragover", (event) => { event.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (event) => {
    event.preventDefault();
    drop.classList.remove("over");
    if (event.dataTransfer.files.length) runQuery(event.dataTransfer.files[0]);
  });
  drop.addEventListener("keydown", (event) => {
    if (event.key === "Enter" || event.key === " ") { event.preventDefault(); $("scan-file").click(); }
  });
  const kind = $("job-kind");
  const example = () => { $("job-params").value = JSON.stringify(JOB_EXAMPLES[kind.value], null, 1); };
  kind.addEventListener("change", example);
  example();
  $("job-form").addEventListener("submit", submitJob);
  loadDatabases();
  pollJobs();
}

setUp();
