// The experimenter's dashboard. It uses only the public admin API.
import { ApiError, request } from "./api.js";
import { Strategy, StudyKind, StudyState } from "./constants.js";
import { drawPath } from "./grid.js";
import { drawPlanePath } from "./plane.js";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const runFigure = $("run-figure");
let selectedRun = null;
let token = sessionStorage.getItem("legibility:admin");
let current = null;
let refresh = null;
let previewUrl = null; // the draft's preview link, once asked for

const TEMPLATES = {
  learning: {
    kind: "learning", slug: "my-learning-study", environment: "env1", episodes: 30, seed: 0,
    conditions: [{ observer: "human", runs: 3 }, { observer: "Q-OBS-P", runs: 10 }, { observer: "Q-L", runs: 10 }],
    human_feedback: { judged_episodes: [0, 1, 2, 10, 20, 29], every_steps: 2, guesses_per_snippet: 1, deadline_seconds: 600, fallback_observer: "Q-OBS-P" },
    tasks_per_participant: 20, ask_confidence: true,
    completion_url: "https://app.prolific.com/submissions/complete?cc={code}",
    no_consent_url: "https://app.prolific.com/submissions/complete?cc=NOCONSENT",
    animation_step_ms: 250,
  },
  judgement: {
    kind: "judgement", slug: "my-judgement-study", environment: "env1", mode: "prefix", prefix_fractions: [0.25, 0.5, 0.75],
    trajectories: [{ label: "right early", path: [[8, 4], [8, 5], [8, 6], [8, 7], [7, 7], [6, 7], [5, 7], [4, 7], [3, 7], [2, 7]] }],
    tasks_per_participant: 5,
  },
  // continuous motion: a plane with an obstacle; trajectories can be imported from files below
  plane: {
    kind: "judgement", slug: "my-plane-study", mode: "stop", ask_confidence: true, animation_speed: 2,
    environment: { kind: "plane", name: "square", width: 10, height: 10, start: [5, 0.5], goals: [[3, 8], [7, 8]],
      obstacles: [[[4, 3], [6, 3], [6, 5], [4, 5]]] },
    trajectories: [{ label: "left", path: [[5, 0.5], [3.5, 3], [3, 8]] }],
    tasks_per_participant: 5,
  },
};

const api = (method, path, body) => request(method, `/api/v1/admin${path}`, { token, body });
/** A study being prepared: it takes no participants until launched (StudyState.DRAFT once the enum has it). */
const DRAFT = StudyState.DRAFT ?? "draft";

function show(...ids) {
  for (const section of document.querySelectorAll("main > section")) section.hidden = !ids.includes(section.id);
}

function cell(text) { const td = document.createElement("td"); td.textContent = text; return td; }

/** Give each cell its column's name (shown beside the value when a phone stacks the table). */
function labelCells(tbody) {
  const names = [...tbody.closest("table").querySelectorAll("thead th")].map((th) => th.textContent);
  for (const tr of tbody.querySelectorAll("tr:not(.run-detail)")) {
    [...tr.children].forEach((td, i) => td.setAttribute("data-label", names[i] || ""));
  }
}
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
    // pilots (previews, bots) are counted apart: the screened out are those payments.csv screens out
    const joined = s.pilots && !s.pilot ? `${s.participants} (${s.pilots} pilot${s.pilots === 1 ? "" : "s"})` : String(s.participants);
    tr.append(name, cell(s.kind), cell(s.pilot ? `${s.status} (pilot)` : s.status), cell(joined),
      cell(String(s.screened_out ?? 0)), cell(String(s.declined ?? 0)));
    const actions = document.createElement("td");
    if (s.status === DRAFT) {
      const edit = document.createElement("a");
      edit.href = `/admin/builder?study=${encodeURIComponent(s.slug)}`; edit.textContent = "Edit in the builder";
      actions.append(edit);
    } else if (s.status === StudyState.ACTIVE || s.status === StudyState.PAUSED) {
      const paused = s.status === StudyState.PAUSED;
      actions.append(button(paused ? "Resume" : "Pause", async () => {
        await signedIn(() => api("POST", `/studies/${s.slug}/${paused ? "resume" : "pause"}`));
        listStudies();
      }));
    }
    tr.appendChild(actions);
    body.appendChild(tr);
  }
  labelCells(body);
  if (!$("config").value) $("config").value = JSON.stringify(TEMPLATES.learning, null, 2);
}

$("template-learning").onclick = () => { $("config").value = JSON.stringify(TEMPLATES.learning, null, 2); };
$("template-judgement").onclick = () => { $("config").value = JSON.stringify(TEMPLATES.judgement, null, 2); };
$("template-plane").onclick = () => { $("config").value = JSON.stringify(TEMPLATES.plane, null, 2); };
function showConfigErrors(error) {
  const items = (error.body && error.body.errors) || [{ field: "", message: error.message }];
  for (const item of items) {
    const li = document.createElement("li");
    li.textContent = item.field && item.field !== "body" ? `${item.field}: ${item.message}` : item.message;
    $("config-errors").appendChild(li);
  }
}

// Researchers' own motion: the files go to the server, which reads them as `legibility
// trajectories` does and checks the config with them; the checked config replaces the text.
$("trajectory-files").onchange = async (event) => {
  const errors = $("config-errors");
  errors.replaceChildren();
  $("config-ok").textContent = "";
  const chosen = [...event.target.files];
  if (!chosen.length) return;
  let config;
  try { config = JSON.parse($("config").value); } catch (error) {
    const li = document.createElement("li"); li.textContent = `JSON: ${error.message}`; errors.appendChild(li); return;
  }
  const files = await Promise.all(chosen.map(async (file) => ({ name: file.name, text: await file.text() })));
  try {
    const imported = await api("POST", "/builder/trajectories", { config, files });
    $("config").value = JSON.stringify(imported.config, null, 2);
    $("config-ok").textContent = `Imported: the configuration has ${imported.trajectories} trajectories, all valid.`;
  } catch (error) { showConfigErrors(error); }
  event.target.value = "";
};

$("create-button").onclick = () => createStudy({ draft: false });
$("create-draft").onclick = () => createStudy({ draft: true });

/** Create the pasted config: a draft opens its study page (Preview, Launch); the warnings stay in view. */
async function createStudy({ draft }) {
  const errors = $("config-errors");
  errors.replaceChildren();
  $("config-warnings").replaceChildren();
  $("config-ok").textContent = "";
  let config;
  try { config = JSON.parse($("config").value); } catch (error) {
    const li = document.createElement("li"); li.textContent = `JSON: ${error.message}`; errors.appendChild(li); return;
  }
  try {
    const created = await api("POST", draft ? "/studies?draft=true" : "/studies", config);
    $("config-ok").textContent = draft ? `Created ${created.slug} as a draft: open it to preview and launch it.`
      : `Created ${created.slug}; it is active. Participant link: ${location.origin}/s/${created.slug}`;
    for (const warning of created.warnings || []) {
      const li = document.createElement("li"); li.textContent = `Warning: ${warning}`; $("config-warnings").appendChild(li);
    }
    listStudies();
  } catch (error) { showConfigErrors(error); }
}

// ---------------------------------------------------------------- one study
async function openStudy(slug) {
  current = slug;
  previewUrl = null;
  selectedRun = null;
  runFigure.hidden = true;
  show("study");
  $("study-heading").textContent = slug;
  await renderProgress();
  clearInterval(refresh);
  refresh = setInterval(renderProgress, 3000);
}

$("back").onclick = listStudies;
$("pause").onclick = async () => { await signedIn(() => api("POST", `/studies/${current}/pause`)); renderProgress(); };
$("resume").onclick = async () => { await signedIn(() => api("POST", `/studies/${current}/resume`)); renderProgress(); };
$("launch").onclick = async () => { await signedIn(() => api("POST", `/studies/${current}/launch`)); renderProgress(); };
$("preview").onclick = async () => {
  const answer = await signedIn(() => api("POST", `/studies/${current}/preview`));
  if (answer) { previewUrl = answer.url; renderProgress(); }
};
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
  const rows = [["Joined (consented)", p.joined], ...Object.entries(p.participants).map(([status, n]) => [`  ${status}`, n]),
    ...(p.pilots ? [["  of whom pilots (left out of the export)", p.pilots]] : []), ["Declined consent", p.refusals]];
  for (const [label, n] of rows) {
    const dt = document.createElement("dt"); dt.textContent = label.trim();
    if (label.startsWith(" ")) dt.className = "sub";
    const dd = document.createElement("dd"); dd.textContent = String(n);
    dl.append(dt, dd);
  }
  $("rate").textContent = p.answers_per_minute.toFixed(1);
  $("responses").textContent = String(p.responses);
  $("snippets").textContent = Object.entries(p.snippets).map(([k, v]) => `${v} ${k}`).join(", ") || "none";
  // each kind of study its own panels; each state its own buttons
  const judgement = p.kind === StudyKind.JUDGEMENT;
  for (const node of document.querySelectorAll(".learning-panel")) node.hidden = judgement;
  for (const node of document.querySelectorAll(".judgement-panel")) node.hidden = !judgement;
  $("snippets-line").hidden = judgement;
  $("pause").hidden = p.status !== StudyState.ACTIVE;
  $("resume").hidden = p.status !== StudyState.PAUSED;
  for (const id of ["preview", "launch", "edit-draft"]) $(id).hidden = p.status !== DRAFT;
  $("edit-draft").href = `/admin/builder?study=${encodeURIComponent(p.slug)}`;
  renderLinks(p);
  renderRecent(p);
  if (judgement) {
    renderLearned([]);
    const j = await signedIn(() => api("GET", `/studies/${current}/judgement`));
    if (j && j.slug === current) renderJudgement(j);
    return;
  }
  renderRuns(p.runs || []);
  renderCurves((p.conditions || []).filter((c) => c.strategy !== Strategy.LEARNED));
  const cb = $("conditions-body");
  cb.replaceChildren();
  for (const c of p.conditions || []) {
    const tr = document.createElement("tr");
    // the integration form, and policy shaping's C: set, and estimated from people's guesses
    const set = c.consistency === null || c.consistency === undefined ? "–" : c.consistency.toFixed(2);
    const est = c.estimated_consistency === null || c.estimated_consistency === undefined ? "–" : `${c.estimated_consistency.toFixed(2)} (${c.consistency_guesses} guesses)`;
    tr.append(cell(`${c.condition} (${c.observer})`), cell(String(c.runs)), cell(c.fallback_share === null ? "–" : `${(100 * c.fallback_share).toFixed(0)} %`),
      cell(c.shaping || "–"), cell(c.observer === "human" ? `${set} / ${est}` : set));
    cb.appendChild(tr);
  }
  labelCells(cb);
  renderLearned((p.conditions || []).filter((c) => c.strategy === Strategy.LEARNED));
}

/** The participant link and the Prolific study URL: the server's (`links`) when it gives them. */
function renderLinks(p) {
  const links = p.links || {};
  const participant = links.participant || `${location.origin}/s/${p.slug}`;
  const prolific = links.prolific
    || `${participant}?PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}`;
  const ul = $("study-links");
  ul.replaceChildren();
  if (previewUrl && p.status === DRAFT) {
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = previewUrl; a.target = "_blank"; a.rel = "noopener"; a.textContent = "Open the preview (as a pilot: left out of the export)";
    li.appendChild(a);
    ul.appendChild(li);
  }
  for (const [label, url] of [["Participant link", participant], ["Prolific study URL", prolific]]) {
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = url; a.textContent = url;
    li.append(`${label}: `, a);
    ul.appendChild(li);
  }
}

/** A judgement study: the quota, and guesses per trajectory x prefix, people's P(g*) beside the model's. */
function renderJudgement(j) {
  $("quota-bar").max = j.participant_quota;
  $("quota-bar").value = Math.min(j.joined, j.participant_quota);
  $("quota-label").textContent = `Participants: ${j.joined} of ${j.participant_quota} joined, ${j.completed} completed`;
  $("guesses-target").textContent = String(j.guesses_target);
  $("pilots-line").hidden = !j.pilots;
  $("pilots").textContent = String(j.pilots ?? 0);
  $("excluded-guesses").textContent = String(j.excluded_guesses);
  const tb = $("trajectories-body");
  tb.replaceChildren();
  const name = (t) => t.label || `trajectory ${t.position + 1}`;
  for (const t of j.trajectories) {
    const tr = document.createElement("tr");
    const guesses = t.prefixes.reduce((sum, x) => sum + x.guesses, 0);
    tr.append(cell(name(t)), cell(span(t.length)), cell(String(guesses)), cell(fmt(t.model_legibility)),
      cell(fmt(t.human_legibility)), cell(fmt(t.model_legibility_same_points)));
    tb.appendChild(tr);
  }
  labelCells(tb);
  const pb = $("prefixes-body");
  pb.replaceChildren();
  for (const t of j.trajectories) {
    for (const x of t.prefixes) {
      const tr = document.createElement("tr");
      tr.dataset.trajectory = String(t.position);
      tr.dataset.prefix = String(x.prefix_length);
      const counted = document.createElement("td");
      const bar = document.createElement("span");
      bar.className = "count-bar";
      bar.setAttribute("aria-hidden", "true");
      const fill = document.createElement("span");
      fill.style.width = `${Math.min(100, j.guesses_target ? (100 * x.guesses) / j.guesses_target : 0)}%`;
      bar.appendChild(fill);
      const text = document.createElement("span");
      text.className = "count";
      text.textContent = `${x.guesses} of ${j.guesses_target}`;
      counted.append(text, bar);
      // a grid's stops are steps; a plane's (continuous motion) a share of the path
      const stopped = x.mean_stop_step != null ? `step ${fmt(x.mean_stop_step, 1)}`
        : x.mean_fraction_shown != null ? `${fmt(100 * x.mean_fraction_shown, 0)} % of it` : "–";
      const prefix = j.mode === "stop"
        ? `${span(x.prefix_length)} (whole; stopped at ${stopped} on average)` : `${span(x.prefix_length)} of ${span(t.length)}`;
      tr.append(cell(name(t)), cell(prefix), counted,
        cell(x.guesses ? `${fmt(x.human_p_target, 2)} (${x.target_guesses} of ${x.guesses})` : "–"), cell(fmt(x.model_p_target, 2)));
      pb.appendChild(tr);
    }
  }
  labelCells(pb);
}

function renderRecent(p) {
  const rb = $("recent-body");
  rb.replaceChildren();
  for (const r of p.recent_answers) {
    const tr = document.createElement("tr");
    tr.append(cell(new Date(r.at.endsWith("Z") || r.at.includes("+") ? r.at : `${r.at}Z`).toLocaleTimeString()), cell(r.pilot ? `${r.participant} (pilot)` : r.participant), cell(r.kind), cell(r.prefix_steps ?? "–"), cell(r.correct ? "yes" : "no"));
    rb.appendChild(tr);
  }
  labelCells(rb);
}

function renderRuns(runs) {
  const body = $("runs-body");
  body.replaceChildren();
  for (const r of runs) {
    const tr = document.createElement("tr");
    tr.dataset.run = r.run;
    tr.append(cell(String(r.run)), cell(`${r.condition} #${r.index}`), cell(r.status), cell(String(r.episode)), cell(String(r.step)),
      cell(`${r.human_feedback} / ${r.model_feedback}`), cell(String(r.withdrawn_updates)));
    const td = document.createElement("td");
    const show = button("Show", () => showRun(r.run));
    show.setAttribute("aria-label", `Show run ${r.run}`);
    td.appendChild(show);
    tr.appendChild(td);
    body.appendChild(tr);
  }
  labelCells(body);
  placeRunFigure();
}

/** The trajectory goes in a row right under its run's row: where the user clicked. */
function placeRunFigure() {
  const row = selectedRun === null ? null : $("runs-body").querySelector(`tr[data-run="${selectedRun}"]`);
  if (!row) return;
  const detail = document.createElement("tr");
  detail.className = "run-detail";
  const td = document.createElement("td");
  td.colSpan = row.children.length;
  td.appendChild(runFigure);
  detail.appendChild(td);
  row.after(detail);
}

const el = (name, attrs, parent, text) => {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text !== undefined) node.textContent = text;
  parent.appendChild(node);
  return node;
};

/**
 * Learning curves: mean greedy λ per episode (upper panel, 0 to 1) and n, the runs that
 * mean is over (lower panel), one colour per condition as the server gives it.
 */
function renderCurves(conditions) {
  const svg = $("curves");
  svg.replaceChildren();
  const legend = $("curve-legend");
  legend.replaceChildren();
  const W = 600, left = 56, right = 12, top = 10, mainH = 200, gap = 42, nH = 50;
  const episodes = Math.max(1, ...conditions.flatMap((c) => (c.learning_curve || []).map((pt) => pt.episode + 1)));
  const maxN = Math.max(1, ...conditions.map((c) => c.runs));
  const x = (e) => left + (episodes === 1 ? 0.5 : e / (episodes - 1)) * (W - left - right);
  const y = (v) => top + (1 - v) * mainH;
  const nTop = top + mainH + gap;
  const yn = (n) => nTop + (1 - n / maxN) * nH;
  const axes = el("g", { class: "axes" }, svg);
  for (const v of [0, 0.25, 0.5, 0.75, 1]) {
    el("line", { x1: left, x2: W - right, y1: y(v), y2: y(v), class: "gridline" }, axes);
    el("text", { x: left - 6, y: y(v) + 4, "text-anchor": "end" }, axes, v.toFixed(2));
  }
  for (const n of [0, maxN]) el("text", { x: left - 6, y: yn(n) + 4, "text-anchor": "end" }, axes, String(n));
  el("line", { x1: left, x2: W - right, y1: yn(0), y2: yn(0), class: "axis" }, axes);
  el("line", { x1: left, x2: W - right, y1: y(0), y2: y(0), class: "axis" }, axes);
  el("line", { x1: left, x2: left, y1: top, y2: y(0), class: "axis" }, axes);
  el("line", { x1: left, x2: left, y1: nTop, y2: yn(0), class: "axis" }, axes);
  const step = Math.max(1, Math.ceil(episodes / 8));
  for (let e = 0; e < episodes; e += step) el("text", { x: x(e), y: yn(0) + 16, "text-anchor": "middle" }, axes, String(e));
  el("text", { x: (left + W - right) / 2, y: yn(0) + 34, "text-anchor": "middle", class: "axis-label" }, axes, "episode");
  el("text", { x: 14, y: top + mainH / 2, transform: `rotate(-90 14 ${top + mainH / 2})`, "text-anchor": "middle", class: "axis-label" },
    axes, "mean greedy λ");
  el("text", { x: 14, y: nTop + nH / 2, transform: `rotate(-90 14 ${nTop + nH / 2})`, "text-anchor": "middle", class: "axis-label" },
    axes, "n");
  for (const c of conditions) {
    const pts = c.learning_curve || [];
    const g = el("g", { class: "series", "data-condition": c.condition }, svg);
    el("polyline", { points: pts.map((pt) => `${x(pt.episode)},${y(pt.mean)}`).join(" "), stroke: c.colour, class: "curve-line" }, g);
    el("polyline", { points: pts.map((pt) => `${x(pt.episode)},${yn(pt.n)}`).join(" "), stroke: c.colour, class: "curve-line n-line" }, g);
    for (const pt of pts) {
      const dot = el("circle", { cx: x(pt.episode), cy: y(pt.mean), r: 3, fill: c.colour, class: "curve-point" }, g);
      el("title", {}, dot, `${c.condition}, episode ${pt.episode}: mean λ ${pt.mean.toFixed(3)}, n = ${pt.n} of ${pt.runs} runs`);
    }
    const span = document.createElement("span");
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.setProperty("--goal-colour", c.colour);
    const last = pts[pts.length - 1];
    span.append(swatch, last ? `${c.condition}: λ ${last.mean.toFixed(2)} at episode ${last.episode}, n = ${last.n} of ${last.runs}`
      : `${c.condition}: no greedy rollout reaches the target yet`);
    legend.appendChild(span);
  }
}

const fmt = (v, digits = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));
// how long a path is: a grid's steps as they are, a plane's length to two decimals
const span = (v) => (Number.isInteger(v) ? String(v) : fmt(v, 2));

/** A fitted parameter with its 95 % interval; an open end (the search bound) reads "unbounded". */
function withInterval(value, interval) {
  if (!interval) return fmt(value);
  const [lo, hi] = interval;
  return `${fmt(value)} [${lo === null ? "unbounded" : fmt(lo)}, ${hi === null ? "unbounded" : fmt(hi)}]`;
}

/** Per learned condition: guesses spent of the budget and every model version with its fit. */
function renderLearned(conditions) {
  $("learned").hidden = conditions.length === 0;
  const body = $("learned-body");
  body.replaceChildren();
  for (const c of conditions) {
    const p = document.createElement("p");
    p.className = "learned-summary";
    p.textContent = `${c.condition}: ${c.guesses_spent} of ${c.guess_budget} guesses spent or asked `
      + `(${c.guesses_received} received, ${c.guesses_awaited} awaited), `
      + `${c.open_queries} queries open, ${c.model_versions.length} model versions.`;
    const table = document.createElement("table");
    table.className = "responsive learned-versions";
    const head = document.createElement("thead");
    const hr = document.createElement("tr");
    for (const h of ["Version", "Guesses", "Model", "Parameters (95 % interval)", "Held-out log-lik. / guess",
      "Runs reaching target", "Mean λ (goal inference)", "Mean λ (people's model)"]) {
      const th = document.createElement("th"); th.scope = "col"; th.textContent = h; hr.appendChild(th);
    }
    head.appendChild(hr);
    const tb = document.createElement("tbody");
    for (const v of c.model_versions) {
      const tr = document.createElement("tr");
      const params = Object.entries(v.parameters).map(([k, x]) => `${k} ${withInterval(x, v.intervals[k])}`).join("; ");
      const held = Object.entries(v.held_out).map(([k, x]) => `${k} ${fmt(x)}`).join(", ");
      tr.append(cell(String(v.version)), cell(String(v.n_guesses)), cell(v.family), cell(params || "–"), cell(held || "–"),
        cell(v.success_rate === null ? "–" : `${(100 * v.success_rate).toFixed(0)} %`), cell(fmt(v.mean_legibility)),
        cell(fmt(v.mean_model_legibility)));
      tb.appendChild(tr);
    }
    table.append(head, tb);
    labelCells(tb);
    body.append(p, versionChart(c), table);
  }
}

/** Mean λ of the condition's runs against the guesses each version was fitted to (0 to the budget). */
function versionChart(c) {
  const W = 600, H = 220, left = 56, right = 12, top = 10, bottom = 46;
  const svg = document.createElementNS(SVG, "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("class", "curve learned-chart");
  svg.setAttribute("role", "img");
  svg.setAttribute("aria-label", `${c.condition}: mean λ of its runs against guesses spent`);
  const x = (g) => left + (g / Math.max(1, c.guess_budget)) * (W - left - right);
  const y = (v) => top + (1 - v) * (H - top - bottom);
  const axes = el("g", { class: "axes" }, svg);
  for (const v of [0, 0.5, 1]) {
    el("line", { x1: left, x2: W - right, y1: y(v), y2: y(v), class: "gridline" }, axes);
    el("text", { x: left - 6, y: y(v) + 4, "text-anchor": "end" }, axes, v.toFixed(2));
  }
  el("line", { x1: left, x2: W - right, y1: y(0), y2: y(0), class: "axis" }, axes);
  el("line", { x1: left, x2: left, y1: top, y2: y(0), class: "axis" }, axes);
  for (const g of [0, Math.round(c.guess_budget / 2), c.guess_budget]) el("text", { x: x(g), y: y(0) + 16, "text-anchor": "middle" }, axes, String(g));
  el("text", { x: (left + W - right) / 2, y: H - 8, "text-anchor": "middle", class: "axis-label" }, axes, "guesses the model was fitted to");
  el("text", { x: 14, y: (top + y(0)) / 2, transform: `rotate(-90 14 ${(top + y(0)) / 2})`, "text-anchor": "middle", class: "axis-label" }, axes, "mean λ");
  for (const [key, cls, label] of [["mean_legibility", "", "the method's goal inference"], ["mean_model_legibility", "dashed", "people's model"]]) {
    const pts = c.model_versions.filter((v) => v[key] !== null);
    const g = el("g", { class: `series ${cls}`, "data-series": key }, svg);
    el("polyline", { points: pts.map((v) => `${x(v.n_guesses)},${y(v[key])}`).join(" "), stroke: c.colour, class: `curve-line ${cls}` }, g);
    for (const v of pts) {
      const dot = el("circle", { cx: x(v.n_guesses), cy: y(v[key]), r: 3, fill: c.colour }, g);
      el("title", {}, dot, `version ${v.version}, ${v.n_guesses} guesses: mean λ ${v[key].toFixed(3)} (${label})`);
    }
  }
  return svg;
}

async function showRun(runId) {
  const run = await signedIn(() => api("GET", `/studies/${current}/runs/${runId}`));
  if (!run) return;
  selectedRun = runId;
  const env = run.environment;
  const goals = env.goals.map((cell, i) => ({ index: i, cell, colour: i === env.target ? "#0072B2" : "#E69F00" }));
  // a plane's learners move on its lattice: the path is the cells' centres, drawn on the plane
  if (env.kind === "plane") drawPlanePath($("run-grid"), env, goals, run.greedy_trajectory);
  else drawPath($("run-grid"), { rows: env.rows, cols: env.cols, walls: env.walls, start: env.start }, goals, run.greedy_trajectory);
  const leg = run.greedy_legibility === null ? "does not reach the target" : `legibility ${run.greedy_legibility.toFixed(3)}`;
  const lattice = env.lattice ? ` (on the plane's lattice of resolution ${env.lattice.resolution})` : "";
  $("run-caption").textContent = `Run ${run.run} (${run.condition} #${run.index}), episode ${run.episode}: greedy trajectory${lattice}, ${leg}. `
    + `The target is goal ${env.target + 1} (blue), the others are orange.`;
  runFigure.hidden = false;
  document.querySelector(".run-detail")?.remove();
  placeRunFigure();
  runFigure.scrollIntoView({ block: "nearest" });
  $("run-caption").focus({ preventScroll: true });
}

if (token) listStudies(); else show("login");
