// The experimenter's dashboard. It uses only the public admin API.
import { ApiError, request } from "./api.js";
import { drawPath } from "./grid.js";

const $ = (id) => document.getElementById(id);
const COLOURS = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#999999"];
let token = sessionStorage.getItem("legibility:admin");
let current = null;
let refresh = null;

const TEMPLATES = {
  learning: {
    kind: "learning", slug: "my-learning-study", environment: "env1", episodes: 30, seed: 0,
    conditions: [{ observer: "human", runs: 3 }, { observer: "Q-OBS-P", runs: 10 }, { observer: "Q-L", runs: 10 }],
    human_feedback: { judged_episodes: [0, 1, 2, 10, 20, 29], every_steps: 2, guesses_per_snippet: 1, deadline_seconds: 600, fallback_observer: "Q-OBS-P" },
    tasks_per_participant: 20, ask_confidence: true,
    completion_url: "https://app.prolific.com/submissions/complete?cc={code}",
  },
  judgement: {
    kind: "judgement", slug: "my-judgement-study", environment: "env1", mode: "prefix", prefix_fractions: [0.25, 0.5, 0.75],
    trajectories: [{ label: "right early", path: [[8, 4], [8, 5], [8, 6], [8, 7], [7, 7], [6, 7], [5, 7], [4, 7], [3, 7], [2, 7]] }],
    tasks_per_participant: 5,
  },
};

const api = (method, path, body) => request(method, `/api/v1/admin${path}`, { token, body });

function show(...ids) {
  for (const section of document.querySelectorAll("main > section")) section.hidden = !ids.includes(section.id);
}

function cell(text) { const td = document.createElement("td"); td.textContent = text; return td; }
function button(text, onclick, cls = "secondary") {
  const b = document.createElement("button");
  b.type = "button"; b.className = cls; b.textContent = text; b.onclick = onclick;
  return b;
}

async function signedIn(fn) {
  try { return await fn(); } catch (error) {
    if (error instanceof ApiError && error.status === 401) { signOut(); $("login-error").textContent = "That token is not right."; return null; }
    $("status").textContent = error.message;
    return null;
  }
}

function signOut() {
  sessionStorage.removeItem("legibility:admin");
  token = null;
  clearInterval(refresh);
  show("login");
}

$("login-form").onsubmit = async (event) => {
  event.preventDefault();
  token = $("token").value.trim();
  try {
    await api("GET", "/studies");
    sessionStorage.setItem("legibility:admin", token);
    $("login-error").textContent = "";
    listStudies();
  } catch { $("login-error").textContent = "That token is not right."; token = null; }
};
$("sign-out").onclick = signOut;

async function listStudies() {
  clearInterval(refresh);
  current = null;
  const studies = await signedIn(() => api("GET", "/studies"));
  if (!studies) return;
  show("studies", "create");
  const body = $("studies-body");
  body.replaceChildren();
  for (const s of studies) {
    const tr = document.createElement("tr");
    const name = document.createElement("td");
    const link = document.createElement("a");
    link.href = `#${s.slug}`; link.textContent = s.title ? `${s.title} (${s.slug})` : s.slug;
    link.onclick = (e) => { e.preventDefault(); openStudy(s.slug); };
    name.appendChild(link);
    tr.append(name, cell(s.kind), cell(s.pilot ? `${s.status} (pilot)` : s.status), cell(String(s.participants)));
    const actions = document.createElement("td");
    actions.append(
      button(s.status === "paused" ? "Resume" : "Pause", async () => {
        await signedIn(() => api("POST", `/studies/${s.slug}/${s.status === "paused" ? "resume" : "pause"}`));
        listStudies();
      }),
    );
    tr.appendChild(actions);
    body.appendChild(tr);
  }
  if (!$("config").value) $("config").value = JSON.stringify(TEMPLATES.learning, null, 2);
}

$("template-learning").onclick = () => { $("config").value = JSON.stringify(TEMPLATES.learning, null, 2); };
$("template-judgement").onclick = () => { $("config").value = JSON.stringify(TEMPLATES.judgement, null, 2); };
$("create-button").onclick = async () => {
  const errors = $("config-errors");
  errors.replaceChildren();
  $("config-ok").textContent = "";
  let config;
  try { config = JSON.parse($("config").value); } catch (error) {
    const li = document.createElement("li"); li.textContent = `JSON: ${error.message}`; errors.appendChild(li); return;
  }
  try {
    const created = await api("POST", "/studies", config);
    $("config-ok").textContent = `Created ${created.slug}. Participant link: ${location.origin}/s/${created.slug}`;
    listStudies();
  } catch (error) {
    const items = (error.body && error.body.errors) || [{ field: "", message: error.message }];
    for (const item of items) {
      const li = document.createElement("li");
      li.textContent = item.field && item.field !== "body" ? `${item.field}: ${item.message}` : item.message;
      errors.appendChild(li);
    }
  }
};

// ---------------------------------------------------------------- one study
async function openStudy(slug) {
  current = slug;
  show("study");
  $("study-heading").textContent = slug;
  await renderProgress();
  clearInterval(refresh);
  refresh = setInterval(renderProgress, 3000);
}

$("back").onclick = listStudies;
$("pause").onclick = async () => { await signedIn(() => api("POST", `/studies/${current}/pause`)); renderProgress(); };
$("resume").onclick = async () => { await signedIn(() => api("POST", `/studies/${current}/resume`)); renderProgress(); };
$("download").onclick = () => download(`/studies/${current}/export`, `${current}-export.zip`);
$("download-payments").onclick = () => download(`/studies/${current}/payments`, `${current}-payments.csv`);

async function download(path, filename) {
  const response = await fetch(`/api/v1/admin${path}`, { headers: { Authorization: `Bearer ${token}` } });
  if (!response.ok) { $("status").textContent = `Download failed (${response.status})`; return; }
  const url = URL.createObjectURL(await response.blob());
  const a = document.createElement("a");
  a.href = url; a.download = filename;
  document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

async function renderProgress() {
  if (!current) return;
  const p = await signedIn(() => api("GET", `/studies/${current}`));
  if (!p) return;
  $("study-heading").textContent = `${p.slug} (${p.kind}, ${p.status}${p.pilot ? ", pilot" : ""})`;
  const dl = $("participants");
  dl.replaceChildren();
  const statuses = { ...p.participants, declined: p.refusals };
  for (const [status, n] of Object.entries(statuses)) {
    const dt = document.createElement("dt"); dt.textContent = status;
    const dd = document.createElement("dd"); dd.textContent = String(n);
    dl.append(dt, dd);
  }
  $("rate").textContent = p.answers_per_minute.toFixed(1);
  $("responses").textContent = String(p.responses);
  $("snippets").textContent = Object.entries(p.snippets).map(([k, v]) => `${v} ${k}`).join(", ") || "none";
  renderRuns(p.runs || []);
  renderCurves(p.runs || []);
  const cb = $("conditions-body");
  cb.replaceChildren();
  for (const c of p.conditions || []) {
    const tr = document.createElement("tr");
    tr.append(cell(`${c.condition} (${c.observer})`), cell(String(c.runs)), cell(c.fallback_share === null ? "–" : `${(100 * c.fallback_share).toFixed(0)} %`));
    cb.appendChild(tr);
  }
  const rb = $("recent-body");
  rb.replaceChildren();
  for (const r of p.recent_answers) {
    const tr = document.createElement("tr");
    tr.append(cell(new Date(r.at.endsWith("Z") || r.at.includes("+") ? r.at : `${r.at}Z`).toLocaleTimeString()), cell(r.participant), cell(r.kind), cell(r.prefix_steps ?? "–"), cell(r.correct ? "yes" : "no"));
    rb.appendChild(tr);
  }
}

function renderRuns(runs) {
  const body = $("runs-body");
  body.replaceChildren();
  for (const r of runs) {
    const tr = document.createElement("tr");
    tr.append(cell(String(r.run)), cell(`${r.condition} #${r.index}`), cell(r.status), cell(String(r.episode)), cell(String(r.step)),
      cell(`${r.human_feedback} / ${r.model_feedback}`), cell(String(r.withdrawn_updates)));
    const td = document.createElement("td");
    td.appendChild(button("Show", () => showRun(r.run)));
    tr.appendChild(td);
    body.appendChild(tr);
  }
}

function renderCurves(runs) {
  const svg = $("curves");
  svg.replaceChildren();
  const byCondition = new Map();
  for (const r of runs) {
    if (!byCondition.has(r.condition)) byCondition.set(r.condition, []);
    byCondition.get(r.condition).push(r.learning_curve);
  }
  const longest = Math.max(1, ...runs.map((r) => r.learning_curve.length));
  const legend = $("curve-legend");
  legend.replaceChildren();
  let i = 0;
  for (const [condition, curves] of byCondition) {
    const colour = COLOURS[i++ % COLOURS.length];
    const points = [];
    for (let e = 0; e < longest; e++) {
      const values = curves.map((c) => c[e]).filter((v) => v !== null && v !== undefined);
      if (values.length) points.push([e / Math.max(1, longest - 1), 1 - values.reduce((a, b) => a + b, 0) / values.length]);
    }
    const line = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
    line.setAttribute("points", points.map(([x, y]) => `${x},${y}`).join(" "));
    line.setAttribute("class", "curve-line");
    line.setAttribute("stroke", colour);
    svg.appendChild(line);
    const span = document.createElement("span");
    span.style.color = colour;
    span.textContent = points.length ? `■ ${condition}` : `■ ${condition} (no greedy rollout reaches the target yet)`;
    legend.appendChild(span);
  }
}

async function showRun(runId) {
  const run = await signedIn(() => api("GET", `/studies/${current}/runs/${runId}`));
  if (!run) return;
  const env = run.environment;
  const goals = env.goals.map((cell, i) => ({ index: i, cell, colour: i === env.target ? "#1f77b4" : "#ff7f0e" }));
  drawPath($("run-grid"), { rows: env.rows, cols: env.cols, walls: env.walls, start: env.start }, goals, run.greedy_trajectory);
  const leg = run.greedy_legibility === null ? "does not reach the target" : `legibility ${run.greedy_legibility.toFixed(3)}`;
  $("run-caption").textContent = `Run ${run.run} (${run.condition} #${run.index}), episode ${run.episode}: greedy trajectory, ${leg}. The target is blue.`;
}

if (token) listStudies(); else show("login");
