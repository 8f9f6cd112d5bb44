// The study builder: draw the workspace (a grid, or a plane with polygon obstacles) and the
// paths people watch, see their legibility (and the grid's frontier) while drawing, fill the
// texts, check the config with the server (each refusal beside the field it names) and save a draft.
// The JSON config is the one state: the drawing and the form are views of it, and editing the
// JSON redraws them. It uses only the admin API (server/builder.py and the study routes).
import { ApiError, request } from "./api.js";
import { StudyState } from "./constants.js";
import { drawGrid, showPrefix } from "./grid.js";
import {
  DEFAULT_PLANE, applyOnPlane, clickedPoint, closeObstacle, drawPlaneView, isPoint, planeDrawable, pointText, renderObstacles,
  snap, snapStep,
} from "./builder-plane.js";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
/** legibility.colours.GOAL_COLOURS: the participant page's goal colours. */
const GOAL_COLOURS = ["#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#999999"];
const MAX_GOALS = 8;
/** A study being prepared: it takes no participants until launched (StudyState.DRAFT once the enum has it). */
const DRAFT = StudyState.DRAFT ?? "draft";
const LISTS = { trajectories: "Trajectory", practice: "Practice round", attention: "Attention check" };

let token = sessionStorage.getItem("legibility:admin");
let config = null;
let selected = null; // {list, index}
let cursor = [0, 0];
let saved = null; // {slug, status}
let presetGrid = null; // {name, grid}: a preset environment as an object, from the frontier route
let frontierAnswer = null;
let frontierKey = "";
const scores = new Map(); // JSON of {environment, path} -> the score route's answer (or {error})
let refreshTimer = null;
let refreshSeq = 0;
let problems = []; // the server's last refusal: {field, message} each, shown beside its field
let planeDrawing = null; // plane.js's drawing of the plane on screen: clicks are read through it
let planeCursor = null; // the keyboard's place on the plane [x, y]
const draft = []; // the corners of the obstacle being drawn (it joins the plane once closed)

const api = (method, path, body) => request(method, `/api/v1/admin${path}`, { token, body });
const same = (a, b) => a[0] === b[0] && a[1] === b[1];
const cellText = (c) => `[${c[0]}, ${c[1]}]`;
const fmt = (v, digits = 4) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));

// ------------------------------------------------------------------ templates
/** Every text a template wrote, per field: a field still holding one was not edited by hand. */
const writtenByTemplate = {};

function texts(kind, word, mode = "prefix", practice = false, plane = false) {
  const fresh = templateTexts(kind, word, mode, practice, plane);
  for (const [name, value] of Object.entries(fresh)) (writtenByTemplate[name] ||= new Set()).add(value);
  return fresh;
}

/** The texts the template fills in, without keeping anything. */
function templateTexts(kind, word, mode, practice, plane) {
  const on = plane ? "in a field" : "on a grid";
  const [a, A] = /^[aeiou]/.test(word) ? ["an", "An"] : ["a", "A"]; // "a robot", "an agent"
  const instructions = mode === "stop"
    ? `${A} ${word} moves ${on} towards one of the coloured, numbered goals. It keeps moving until you press `
      + `Stop (or the space bar): press it as soon as you know where the ${word} is going, then click that goal `
      + "(or press its number key)."
    : `${A} ${word} moves ${on} towards one of the coloured, numbered goals. In each task you see the ${word} `
      + `start to move, and the clip stops before it arrives. Click the goal you think the ${word} is heading to `
      + "(or press its number key). There are no trick questions: give your best guess.";
  return {
    title: `Where is the ${word} going?`,
    consent_text:
      `This study is run by [your name] at [your institution] ([contact e-mail]). You will watch short clips of ${a} ${word} `
      + `moving ${on} and guess which of the marked goals it is heading to. It takes about [N] minutes.\n\n`
      + "We store your answers, how long you took to give them and your platform ID (so that you can be paid); nothing "
      + "else about you. The answers are analysed and published only in anonymous form. Taking part is voluntary: you "
      + "can stop at any time by closing this page, and ask for your answers to be deleted at [contact e-mail].\n\n"
      + 'By clicking "I agree" you confirm that you are 18 or older, have read this and agree to take part.',
    instructions_text: instructions + (practice ? " The first rounds are practice: you are told the right answer." : "")
      + (kind === "learning" ? ` The ${word} is learning: it may take detours at first.` : ""),
    completion_url: "https://app.prolific.com/submissions/complete?cc={code}",
    no_consent_url: "https://app.prolific.com/submissions/complete?cc=NOCONSENT",
  };
}

const TEXT_NAMES = { title: "the title", consent_text: "the consent text", instructions_text: "the instructions",
  completion_url: "the completion URL", no_consent_url: "the no-consent URL" };

const DEFAULT_GRID = { name: "my-grid", rows: 7, cols: 7, start: [6, 3], goals: [[0, 5], [0, 1]], target: 0, walls: [[3, 2], [3, 3], [3, 4]] };

function template(kind, keep = {}) {
  const common = {
    kind, slug: keep.slug || `my-${kind}-study`, environment: keep.environment || structuredClone(DEFAULT_GRID),
    participant_quota: keep.participant_quota || 30, ...texts(kind, $("word").value, "prefix", false, isPlane(keep.environment)),
    animation_step_ms: 250, ask_confidence: false, practice: keep.practice || [],
    ...(keep.attention_checks ? { attention_checks: keep.attention_checks } : {}),
  };
  for (const name of ["title", "consent_text", "instructions_text", "completion_url", "completion_code", "no_consent_url"]) {
    if (keep[name]) common[name] = keep[name];
  }
  if (kind === "judgement") {
    return { ...common, trajectories: keep.trajectories || [], mode: "prefix", prefix_fractions: [0.25, 0.5, 0.75],
      tasks_per_participant: keep.tasks_per_participant || 10 };
  }
  return { ...common, episodes: 30, seed: 0, tasks_per_participant: keep.tasks_per_participant || 20,
    conditions: [{ observer: "human", runs: 3 }, { observer: "Q-OBS-P", runs: 10 }],
    human_feedback: { judged_episodes: [0, 1, 2, 10, 20, 29], every_steps: 2, guesses_per_snippet: 1,
      deadline_seconds: 600, fallback_observer: "Q-OBS-P" } };
}

// ------------------------------------------------------------------ the grid of the config
/** The environment as an object (a preset's comes from the server), or null. */
function grid() {
  const env = config && config.environment;
  if (env && typeof env === "object") return env;
  if (typeof env === "string" && presetGrid && presetGrid.name === env) return presetGrid.grid;
  return null;
}

/** The environment to change: a preset becomes an object of its own first. */
function editableGrid() {
  const env = grid();
  if (!env) return null;
  if (typeof config.environment === "string") config.environment = structuredClone(env);
  return config.environment;
}

const isCell = (c) => Array.isArray(c) && c.length === 2 && c.every(Number.isInteger);
const isPlane = (env) => !!env && typeof env === "object" && env.kind === "plane";
/** A place of the workspace: a cell on a grid, a point on a plane. */
const isPlace = (env, p) => (isPlane(env) ? isPoint(p) : isCell(p));
const placeText = (env, p) => (isPlane(env) ? pointText(p) : cellText(p));
const drawable = (env) => env && Number.isInteger(env.rows) && Number.isInteger(env.cols)
  && env.rows >= 1 && env.cols >= 1 && env.rows <= 100 && env.cols <= 100;

function items() {
  const out = [];
  if (!config) return out;
  (Array.isArray(config.trajectories) ? config.trajectories : []).forEach((item, index) => out.push({ list: "trajectories", index, item }));
  (Array.isArray(config.practice) ? config.practice : []).forEach((item, index) => out.push({ list: "practice", index, item }));
  const checks = config.attention_checks && Array.isArray(config.attention_checks.items) ? config.attention_checks.items : [];
  checks.forEach((item, index) => out.push({ list: "attention", index, item }));
  return out;
}

function listOf(name) {
  if (name === "attention") {
    if (!config.attention_checks) config.attention_checks = { items: [], every: 5, max_failures: 2 };
    return config.attention_checks.items;
  }
  if (!Array.isArray(config[name])) config[name] = [];
  return config[name];
}

function selectedItem() {
  if (!selected) return null;
  const found = items().find((x) => x.list === selected.list && x.index === selected.index);
  return found ? found.item : null;
}

// ------------------------------------------------------------------ drawing
function el(name, attrs, parent) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  parent.appendChild(node);
  return node;
}

function drawAll() {
  const svg = $("grid");
  const env = grid();
  planeDrawing = null;
  if (isPlane(env)) { drawPlaneAll(svg, env); return; }
  if (!drawable(env)) {
    svg.replaceChildren();
    $("cell-status").textContent = typeof config?.environment === "string"
      ? `The preset ${config.environment} is being read…` : "The environment cannot be drawn: give rows and cols from 1 to 100.";
    return;
  }
  const goals = (Array.isArray(env.goals) ? env.goals : []).filter(isCell)
    .map((cell, i) => ({ index: i, cell, colour: GOAL_COLOURS[i % GOAL_COLOURS.length] }));
  const walls = (Array.isArray(env.walls) ? env.walls : []).filter(isCell);
  const drawing = drawGrid(svg, { rows: env.rows, cols: env.cols, walls, start: isCell(env.start) ? env.start : null }, goals);
  const target = goals[env.target ?? 0];
  if (target) el("circle", { cx: target.cell[1] + 0.5, cy: target.cell[0] + 0.5, r: 0.46, class: "target-ring" }, svg);
  const centre = ([r, c]) => `${c + 0.5},${r + 0.5}`;
  const current = selectedItem();
  for (const { item } of items()) {
    if (item === current || !Array.isArray(item.path)) continue;
    el("polyline", { points: item.path.filter(isCell).map(centre).join(" "), class: "other-path" }, svg);
  }
  // the selected path as the participant page draws a snippet: the trail and the agent at its end
  svg.appendChild(drawing.trail);
  svg.appendChild(drawing.agent);
  const cells = current && Array.isArray(current.path) ? current.path.filter(isCell) : [];
  if (cells.length) showPrefix(drawing, cells, cells.length - 1);
  const hits = el("g", { class: "cell-hits" }, svg);
  for (let r = 0; r < env.rows; r++) {
    for (let c = 0; c < env.cols; c++) el("rect", { x: c, y: r, width: 1, height: 1, class: "cell-hit", "data-row": r, "data-col": c }, hits);
  }
  drawCursor();
}

function drawPlaneAll(svg, env) {
  if (!planeDrawable(env)) {
    svg.replaceChildren();
    $("cell-status").textContent = "The plane cannot be drawn: give it a positive width and height and a start [x, y].";
    return;
  }
  const goals = (Array.isArray(env.goals) ? env.goals : []).map((cell, i) => ({ index: i, cell, colour: GOAL_COLOURS[i % GOAL_COLOURS.length] }))
    .filter((g) => isPoint(g.cell));
  const current = selectedItem();
  const paths = items().filter(({ item }) => item !== current && Array.isArray(item.path)).map(({ item }) => item.path);
  const result = current && scoreOf(current);
  planeDrawing = drawPlaneView(svg, env, {
    goals, paths, current: current && Array.isArray(current.path) ? current.path : null, draft,
    probabilities: result && !result.error ? result.target_probability : null,
  });
  drawCursor();
}

/** The plane from the keyboard: arrows move the cursor a step (with Shift ten), Enter or Space clicks there. */
function planeKey(event, env) {
  if (!planeDrawable(env)) return;
  const moves = { ArrowUp: [0, 1], ArrowDown: [0, -1], ArrowLeft: [-1, 0], ArrowRight: [1, 0] };
  if (!planeCursor) planeCursor = [...env.start];
  if (moves[event.key]) {
    event.preventDefault();
    const step = snapStep(env) * (event.shiftKey ? 10 : 1);
    planeCursor = snap(env, [planeCursor[0] + moves[event.key][0] * step, planeCursor[1] + moves[event.key][1] * step]);
    $("cell-status").textContent = `Cursor at ${pointText(planeCursor)}.`;
    drawCursor();
  } else if (event.key === "Enter" || event.key === " ") { event.preventDefault(); applyPlane(planeCursor); }
}

/** The keyboard's cursor: only while the grid has the keyboard's focus (a click must not
 * redraw the cell it is landing on, or the browser drops the click). */
function drawCursor() {
  const svg = $("grid");
  for (const node of svg.querySelectorAll(".cell-cursor")) node.remove();
  const focused = document.activeElement === svg && svg.matches(":focus-visible");
  if (focused && planeDrawing && planeCursor) {
    const [cx, cy] = planeDrawing.centre(planeCursor);
    el("circle", { cx, cy, r: 0.3, class: "cell-cursor" }, svg);
  } else if (focused && drawable(grid())) {
    el("rect", { x: cursor[1] + 0.06, y: cursor[0] + 0.06, width: 0.88, height: 0.88, class: "cell-cursor" }, svg);
  }
}

/** Whether a field inside `node` is being edited: it is not rebuilt under the typing hand. */
const editing = (node) => node.contains(document.activeElement) && document.activeElement.matches("input:not([type=radio]), select, textarea");

function renderGoals() {
  const body = $("goals-body");
  if (editing(body)) return;
  body.replaceChildren();
  const env = grid();
  if (!env || !Array.isArray(env.goals)) return;
  env.goals.forEach((cell, i) => {
    const tr = document.createElement("tr");
    tr.dataset.field = `environment.goals[${i}]`;
    const name = document.createElement("td");
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.setProperty("--goal-colour", GOAL_COLOURS[i % GOAL_COLOURS.length]);
    name.append(swatch, ` ${i + 1}`);
    const where = document.createElement("td");
    where.textContent = isPlace(env, cell) ? placeText(env, cell) : JSON.stringify(cell);
    const targetTd = document.createElement("td");
    const radio = document.createElement("input");
    radio.type = "radio"; radio.name = "target"; radio.checked = (env.target ?? 0) === i;
    radio.setAttribute("aria-label", `Goal ${i + 1} is the target`);
    radio.onchange = () => { editableGrid().target = i; changed(); };
    targetTd.appendChild(radio);
    const priorTd = document.createElement("td");
    const prior = document.createElement("input");
    prior.type = "number"; prior.min = "0"; prior.step = "any"; prior.className = "prior";
    prior.setAttribute("aria-label", `Prior weight of goal ${i + 1}`);
    prior.value = Array.isArray(env.prior) && env.prior[i] !== undefined ? String(env.prior[i]) : "";
    prior.oninput = () => {
      const e = editableGrid();
      // a grid's weights are relative (1 each by default); a plane's prior is P(g) itself (uniform by default)
      const plain = isPlane(e) ? 1 / env.goals.length : 1;
      const weights = env.goals.map((_, j) => (Array.isArray(e.prior) && e.prior[j] !== undefined ? e.prior[j] : plain));
      weights[i] = prior.value === "" ? plain : Number(prior.value);
      if (weights.every((w) => w === plain) && prior.value === "") delete e.prior; else e.prior = weights;
      changed({ items: false });
    };
    priorTd.appendChild(prior);
    tr.append(name, where, targetTd, priorTd);
    body.appendChild(tr);
  });
}

function scoreOf(item) {
  const env = config.environment;
  if (!Array.isArray(item.path) || !item.path.length) return null;
  return scores.get(JSON.stringify({ environment: env, path: item.path })) || null;
}

function frontierAt(length) {
  const point = frontierAnswer && frontierAnswer.frontier.find((p) => p.length === length);
  return point ? point.legibility : null;
}

function renderItems() {
  const box = $("items");
  if (editing(box)) return;
  box.replaceChildren();
  const env = grid();
  for (const { list, index, item } of items()) {
    const row = document.createElement("div");
    row.className = "path-item";
    row.dataset.list = list; row.dataset.index = index;
    row.dataset.field = list === "attention" ? `attention_checks.items[${index}]` : `${list}[${index}]`;
    const id = `item-${list}-${index}`;
    const radio = document.createElement("input");
    radio.type = "radio"; radio.name = "item"; radio.id = id;
    radio.checked = !!selected && selected.list === list && selected.index === index;
    radio.onchange = () => { selected = { list, index }; $("tool-path").checked = true; renderAll({ json: false }); };
    const label = document.createElement("label");
    label.htmlFor = id;
    const steps = Array.isArray(item.path) ? item.path.length - 1 : 0;
    label.textContent = `${LISTS[list]} ${index + 1}: ` + (isPlane(env) ? `${steps + 1} points` : `${steps} steps`);
    row.append(radio, label);
    if (list === "trajectories") {
      const name = document.createElement("input");
      name.type = "text"; name.value = item.label || ""; name.className = "item-label";
      name.setAttribute("aria-label", `Label of trajectory ${index + 1}`);
      name.oninput = () => { if (name.value) item.label = name.value; else delete item.label; changed({ items: false }); };
      row.appendChild(name);
    } else {
      const answer = document.createElement("select");
      answer.setAttribute("aria-label", `The right answer of ${LISTS[list].toLowerCase()} ${index + 1}`);
      const goals = env && Array.isArray(env.goals) ? env.goals : [];
      goals.forEach((_, g) => {
        const option = document.createElement("option");
        option.value = String(g);
        option.textContent = `answer: goal ${g + 1}${g === (env.target ?? 0) ? " (the target)" : ""}`;
        answer.appendChild(option);
      });
      answer.value = String(item.goal);
      answer.onchange = () => { item.goal = Number(answer.value); changed(); };
      row.appendChild(answer);
    }
    const result = scoreOf(item);
    const number = document.createElement("span");
    number.className = "legibility";
    number.dataset.testid = "legibility";
    if (result && result.error) number.textContent = result.error;
    else if (list !== "trajectories") number.textContent = knownAnswerNote(env, item);
    else if (result) {
      const goal = env && Array.isArray(env.goals) ? env.goals[env.target ?? 0] : null;
      const reaches = isPlace(env, goal) && same(result.path[result.path.length - 1], goal);
      const more = isPlane(env) ? `; length ${fmt(result.length, 2)}` : `; frontier at ${result.length} steps: ${fmt(frontierAt(result.length))}`;
      number.textContent = `λ = ${fmt(result.legibility)}` + (reaches ? more : "; does not end at the target");
    }
    row.appendChild(number);
    const remove = document.createElement("button");
    remove.type = "button"; remove.className = "link"; remove.textContent = "Remove";
    remove.setAttribute("aria-label", `Remove ${LISTS[list].toLowerCase()} ${index + 1}`);
    remove.onclick = () => {
      listOf(list).splice(index, 1);
      if (list === "attention" && !config.attention_checks.items.length) delete config.attention_checks;
      selected = null;
      changed();
    };
    row.appendChild(remove);
    box.appendChild(row);
  }
  if (!box.children.length) {
    const hint = document.createElement("p");
    hint.className = "muted";
    hint.textContent = isPlane(env) ? "No path yet: add a trajectory, then click its points from S, the last on the target."
      : "No path yet: add a trajectory, then click the cells from S, one neighbour at a time.";
    box.appendChild(hint);
  }
  const current = selectedItem();
  const result = current && scoreOf(current);
  $("probabilities").textContent = result && !result.error
    ? `P(target | prefix) along the selected path: ${result.target_probability.map((p) => fmt(p, 2)).join(", ")}` : "";
  $("add-trajectory").hidden = config.kind !== "judgement";
}

/** Where a practice round or attention check ends, against its answer (its λ towards the target means little). */
function knownAnswerNote(env, item) {
  const path = Array.isArray(item.path) ? item.path.filter((p) => isPlace(env, p)) : [];
  if (path.length < 2) return isPlane(env) ? "click its points from S to draw it" : "click the cells from S to draw it";
  const goals = env && Array.isArray(env.goals) ? env.goals : [];
  const end = goals.findIndex((g) => isPlace(env, g) && same(g, path[path.length - 1]));
  if (end < 0) return `ends at ${placeText(env, path[path.length - 1])}, not at a goal`;
  return end === item.goal ? `ends at goal ${end + 1}, its answer` : `ends at goal ${end + 1}, but its answer is goal ${item.goal + 1}`;
}

function renderFrontier() {
  const body = $("frontier-body");
  body.replaceChildren();
  if (!frontierAnswer) return;
  for (const point of frontierAnswer.frontier) {
    const tr = document.createElement("tr");
    const cells = [String(point.length), fmt(point.legibility), ""];
    for (const text of cells) { const td = document.createElement("td"); td.textContent = text; tr.appendChild(td); }
    if (point.path && config.kind === "judgement") {
      const use = document.createElement("button");
      use.type = "button"; use.className = "secondary small"; use.textContent = "Add as a trajectory";
      use.setAttribute("aria-label", `Add the most legible path of ${point.length} steps as a trajectory`);
      use.onclick = () => {
        listOf("trajectories").push({ label: `frontier ${point.length}`, path: point.path });
        selected = { list: "trajectories", index: config.trajectories.length - 1 };
        changed();
      };
      tr.lastChild.appendChild(use);
    } else if (!point.path) tr.lastChild.textContent = "no such path";
    body.appendChild(tr);
  }
}

function renderForm() {
  const env = grid();
  const set = (id, value) => { const node = $(id); if (document.activeElement !== node) node.value = value ?? ""; };
  const plane = isPlane(env);
  set("workspace-kind", plane ? "plane" : "grid");
  set("rows", env && !plane ? env.rows : ""); set("cols", env && !plane ? env.cols : "");
  set("width", plane ? env.width : ""); set("height", plane ? env.height : ""); set("rationality", plane ? env.rationality : "");
  set("speed", config.animation_speed);
  set("kind", config.kind); set("slug", config.slug); set("title", config.title);
  set("quota", config.participant_quota); set("tasks", config.tasks_per_participant);
  set("mode", config.mode || "prefix");
  set("fractions", Array.isArray(config.prefix_fractions) ? config.prefix_fractions.join(", ") : "");
  set("consent", config.consent_text); set("instructions", config.instructions_text);
  set("completion-url", config.completion_url); set("completion-code", config.completion_code);
  set("no-consent-url", config.no_consent_url);
  renderChecks(set);
  for (const node of document.querySelectorAll(".judgement-only, .plane-only, .grid-only, .prefix-only")) {
    node.hidden = (node.classList.contains("judgement-only") && config.kind !== "judgement")
      || (node.classList.contains("prefix-only") && config.mode === "stop")
      || (node.classList.contains("plane-only") && !plane) || (node.classList.contains("grid-only") && plane);
  }
  const tool = document.querySelector("input[name=tool]:checked");
  if (tool && tool.closest("[hidden]")) $(plane ? "tool-obstacle" : "tool-wall").checked = true;
  $("clear-grid").textContent = plane ? "Clear the plane" : "Clear the grid";
  $("prior-note").textContent = plane ? "On a plane the prior is P(g) itself: the weights sum to 1; empty: uniform."
    : "Prior weights are relative (P(g) is each weight over their sum); empty: uniform.";
}

/** The attention checks' settings (only once there is a check) and the screen-out code and URL. */
function renderChecks(set) {
  const checks = config.attention_checks && typeof config.attention_checks === "object" ? config.attention_checks : null;
  const count = checks && Array.isArray(checks.items) ? checks.items.length : 0;
  for (const id of ["check-every", "check-max", "check-end"]) $(id).disabled = !checks;
  set("check-every", checks ? checks.every ?? 5 : ""); set("check-max", checks ? checks.max_failures ?? 2 : "");
  $("check-end").checked = !!(checks && checks.end_on_exclusion);
  $("checks-note").textContent = checks
    ? `${count} attention check${count === 1 ? "" : "s"}; each participant sees each one once.`
    : "No attention check yet: add one under Paths to screen participants out.";
  set("screen-out-code", config.screen_out_code); set("screen-out-url", config.screen_out_url);
}

function renderAll({ json = true } = {}) {
  drawAll();
  renderGoals();
  renderItems();
  renderFrontier();
  renderForm();
  const env = grid();
  if (isPlane(env)) {
    renderObstacles($("obstacles"), env, draft, {
      onDelete: (i) => { editableGrid().obstacles.splice(i, 1); $("cell-status").textContent = `Obstacle ${i + 1} deleted.`; changed(); },
    });
  }
  showFieldErrors();
  if (json) $("config-json").value = JSON.stringify(config, null, 2);
}

/** The config changed here (not in the JSON): redraw, rewrite the JSON, check it again. */
function changed({ items: redrawItems = true } = {}) {
  if (redrawItems) renderAll(); else $("config-json").value = JSON.stringify(config, null, 2);
  scheduleRefresh();
}

// ------------------------------------------------------------------ clicking the grid
function apply(cell) {
  const tool = document.querySelector("input[name=tool]:checked").value;
  const env = tool === "path" ? grid() : editableGrid(); // drawing a path leaves a preset a preset
  if (!env) return;
  const say = (text) => { $("cell-status").textContent = text; };
  if (tool !== "path" && !Array.isArray(env.walls)) env.walls = [];
  if (tool !== "path" && !Array.isArray(env.goals)) env.goals = [];
  const goalIndex = (env.goals || []).findIndex((g) => isCell(g) && same(g, cell));
  if (tool === "wall") {
    const i = env.walls.findIndex((w) => same(w, cell));
    if (i >= 0) { env.walls.splice(i, 1); say(`Cell ${cellText(cell)} is free.`); } else { env.walls.push(cell); say(`Cell ${cellText(cell)} is a wall.`); }
  } else if (tool === "start") {
    const old = env.start;
    env.start = cell;
    for (const { item } of items()) if (Array.isArray(item.path) && item.path.length === 1 && isCell(old) && same(item.path[0], old)) item.path = [cell];
    say(`The start is ${cellText(cell)}.`);
  } else if (tool === "goal") {
    if (goalIndex >= 0) removeGoal(env, goalIndex);
    else if (env.goals.length >= MAX_GOALS) { say(`A study has at most ${MAX_GOALS} goals.`); return; } else {
      env.goals.push(cell);
      if (Array.isArray(env.prior)) env.prior.push(1);
      say(`Goal ${env.goals.length} is at ${cellText(cell)}.`);
    }
  } else if (tool === "target") {
    if (goalIndex < 0) { say("Click a goal to make it the target."); return; }
    env.target = goalIndex;
    say(`Goal ${goalIndex + 1} is the target.`);
  } else if (tool === "path") {
    if (!extendPath(env, cell, say)) return;
  }
  changed();
}

/** A click on the plane: what it does is builder-plane.js's; the drawing and the checks follow. */
function applyPlane(point) {
  const tool = document.querySelector("input[name=tool]:checked").value;
  const env = editableGrid();
  let item = null;
  const path = () => {
    item = selectedItem() || newItem(config.kind === "judgement" ? "trajectories" : "practice");
    if (!Array.isArray(item.path)) item.path = [];
    return item.path;
  };
  const paths = items().map((x) => x.item.path);
  const text = applyOnPlane(env, point, { tool, draft, path, paths, removeGoal: (i) => removeGoal(env, i) });
  if (text === null) return;
  $("cell-status").textContent = text + (item ? answerFromEnd(env, item) : "");
  if (tool === "obstacle" && draft.length) renderAll({ json: false }); // a corner of an open obstacle: the config is as it was
  else changed();
}

/** After a resize: walls off the grid go, a start off it moves to the bottom middle; the answer says so. */
function fitToGrid(env) {
  if (!drawable(env)) return "";
  const inside = (c) => isCell(c) && c[0] < env.rows && c[1] < env.cols;
  if (Array.isArray(env.walls)) env.walls = env.walls.filter(inside);
  const notes = [`The grid is ${env.rows} x ${env.cols}.`];
  if (isCell(env.start) && !inside(env.start)) {
    const old = env.start;
    env.start = [env.rows - 1, Math.floor(env.cols / 2)];
    if (Array.isArray(env.walls)) env.walls = env.walls.filter((w) => !same(w, env.start));
    for (const { item } of items()) if (Array.isArray(item.path) && item.path.length && same(item.path[0], old)) item.path = [env.start];
    notes.push(`The start was off the grid: it is ${cellText(env.start)} now.`);
  }
  const off = (Array.isArray(env.goals) ? env.goals : []).map((g, i) => (inside(g) ? null : i + 1)).filter(Boolean);
  if (off.length) notes.push(`Goal ${off.join(", ")} is off the grid: remove it or make the grid larger.`);
  return notes.join(" ");
}

function removeGoal(env, i) {
  env.goals.splice(i, 1);
  if (Array.isArray(env.prior)) env.prior.splice(i, 1);
  const target = env.target ?? 0;
  env.target = target === i ? 0 : target > i ? target - 1 : target;
  for (const { list, item } of items()) if (list !== "trajectories" && item.goal > i) item.goal -= 1;
  $("cell-status").textContent = `Goal ${i + 1} removed.`;
}

function extendPath(env, cell, say) {
  let item = selectedItem();
  if (!item) {
    const list = config.kind === "judgement" ? "trajectories" : "practice";
    item = newItem(list);
  }
  if (!Array.isArray(item.path) || !item.path.length) item.path = [env.start];
  const path = item.path;
  const at = path.findIndex((c) => same(c, cell));
  const last = path[path.length - 1];
  let text;
  if (at === path.length - 1 && path.length > 1) { path.pop(); text = `Back to ${cellText(path[path.length - 1])}: ${path.length - 1} steps.`; } else if (at >= 0) { path.splice(at + 1); text = `Cut at ${cellText(cell)}: ${path.length - 1} steps.`; } else {
    if (Math.abs(last[0] - cell[0]) + Math.abs(last[1] - cell[1]) !== 1) { say(`${cellText(cell)} is not next to ${cellText(last)}, the path's last cell.`); return false; }
    if ((env.walls || []).some((w) => same(w, cell))) { say(`${cellText(cell)} is a wall.`); return false; }
    path.push(cell);
    text = `${path.length - 1} steps, at ${cellText(cell)}.`;
  }
  say(text + answerFromEnd(env, item));
  return true;
}

/** A practice round's or attention check's answer follows the goal its path ends at. */
function answerFromEnd(env, item) {
  if (!selected || selected.list === "trajectories" || !Array.isArray(env.goals)) return "";
  const end = item.path[item.path.length - 1];
  const goal = env.goals.findIndex((g) => isPlace(env, g) && same(g, end));
  if (goal < 0 || goal === item.goal) return "";
  item.goal = goal;
  return ` Its answer is now goal ${goal + 1}, where it ends.`;
}

function newItem(list) {
  const env = grid();
  const start = env && isPlace(env, env.start) ? [...env.start] : [0, 0];
  const target = env ? env.target ?? 0 : 0;
  const other = env && Array.isArray(env.goals) ? env.goals.findIndex((_, i) => i !== target) : -1;
  const item = list === "trajectories" ? { label: `trajectory ${listOf(list).length + 1}`, path: [start] }
    : { path: [start], goal: other >= 0 ? other : 0 };
  listOf(list).push(item);
  selected = { list, index: listOf(list).length - 1 };
  $("tool-path").checked = true;
  return item;
}

function cellOf(t) {
  if (!t || !t.classList || !t.classList.contains("cell-hit")) return null;
  return [Number(t.dataset.row), Number(t.dataset.col)];
}

/** What the server refused, field by field (its 422's errors), or the error's one message. */
function refusalOf(error) {
  return (error.body && error.body.errors) || [{ field: "", message: error.message }];
}

// ------------------------------------------------------------------ the server's numbers
function scheduleRefresh() {
  clearTimeout(refreshTimer);
  refreshTimer = setTimeout(refresh, 250);
}

async function refresh() {
  const seq = ++refreshSeq;
  const snapshot = JSON.parse(JSON.stringify(config));
  await Promise.all([validate(snapshot, seq), numbers(snapshot, seq)]);
  if (seq === refreshSeq) { renderAll({ json: false }); document.body.dataset.checked = String(seq); }
}

function fieldMessage(item) {
  return item.field && item.field !== "body" ? `${item.field}: ${item.message}` : item.message;
}

async function validate(snapshot, seq) {
  let answer;
  let found = [];
  try { answer = await api("POST", "/builder/validate", snapshot); } catch (error) {
    if (error instanceof ApiError && error.status === 401) { signOut(); return; }
    found = refusalOf(error);
  }
  if (seq !== refreshSeq) return;
  showProblems(found);
  // the draft being edited is the study that takes the slug: saving replaces it
  const ours = (w) => w.field === "slug" && saved && saved.slug === snapshot.slug && saved.status === DRAFT;
  list($("config-warnings"), answer ? answer.warnings.filter((w) => !ours(w)).map((w) => `Warning: ${fieldMessage(w)}`) : []);
  $("config-ok").textContent = answer ? "The server accepts this configuration." : "";
}

/** The server's refusal: every message in the list under Validation, and each beside the field it names. */
function showProblems(found) {
  problems = found;
  list($("config-errors"), found.map(fieldMessage));
  showFieldErrors();
}

/** A refusal's field, made exact: a workspace's own check names its field in the message ("obstacles[0]: ..."). */
function exactField({ field = "", message = "" }) {
  const named = /^([A-Za-z_]+(?:\[\d+\])*(?:\.[A-Za-z_]+(?:\[\d+\])*)*): /.exec(message);
  if (field === "environment" && named) return { field: `environment.${named[1]}`, message: message.slice(named[0].length) };
  return { field, message };
}

/** The shown element that owns a field: the one whose data-field is the longest start of it. */
function ownerOf(field) {
  let best = null;
  for (const node of document.querySelectorAll("#grid-section [data-field], #texts-section [data-field]")) {
    const name = node.dataset.field;
    const owns = field === name || field.startsWith(`${name}.`) || field.startsWith(`${name}[`);
    if (owns && !node.closest("[hidden]") && (!best || name.length > best.dataset.field.length)) best = node;
  }
  return best;
}

function showFieldErrors() {
  for (const node of document.querySelectorAll(".field-error")) node.remove();
  for (const problem of problems) {
    const { field, message } = exactField(problem);
    const owner = field && ownerOf(field);
    if (!owner) continue;
    const rest = field.slice(owner.dataset.field.length).replace(/^\./, "");
    const note = document.createElement(owner.tagName === "UL" ? "li" : "p");
    note.className = "error field-error";
    note.textContent = rest ? `${rest}: ${message}` : message;
    if (owner.tagName === "UL") owner.appendChild(note);
    else if (owner.tagName === "TR") owner.lastElementChild.appendChild(note);
    else if (owner.matches("input, select, textarea")) owner.after(note);
    else owner.appendChild(note);
  }
}

function list(ul, lines) {
  ul.replaceChildren();
  for (const line of lines) { const li = document.createElement("li"); li.textContent = line; ul.appendChild(li); }
}

async function numbers(snapshot, seq) {
  const env = snapshot.environment;
  const plane = isPlane(env);
  const paths = items().map((x) => x.item.path).filter((p) => Array.isArray(p) && p.length > (plane ? 1 : 0));
  const longest = Math.max(0, ...paths.map((p) => p.length - 1));
  let extra = 6;
  if (frontierAnswer && JSON.stringify(frontierAnswer.request) === JSON.stringify(env)) {
    extra = Math.min(200, Math.max(6, longest - frontierAnswer.shortest));
  }
  const key = JSON.stringify({ environment: env, extra });
  if (plane) { frontierAnswer = null; frontierKey = ""; } // a plane has no frontier of lengths (`legibility legible` optimises one path)
  else if (key !== frontierKey) {
    try {
      const answer = await api("POST", "/builder/frontier", { environment: env, extra });
      frontierAnswer = { ...answer, request: env };
      if (typeof env === "string") presetGrid = { name: env, grid: answer.environment };
      if (longest - answer.shortest > extra && extra < 200) {
        extra = Math.min(200, longest - answer.shortest);
        frontierAnswer = { ...(await api("POST", "/builder/frontier", { environment: env, extra })), request: env };
      }
    } catch { frontierAnswer = null; }
    frontierKey = key;
  }
  await Promise.all(paths.map(async (path) => {
    const k = JSON.stringify({ environment: env, path });
    if (scores.has(k)) return;
    try { scores.set(k, await api("POST", "/builder/score", { environment: env, path })); } catch (error) {
      const first = error.body && error.body.errors && error.body.errors[0];
      scores.set(k, { error: first ? fieldMessage(first) : error.message });
    }
  }));
  if (scores.size > 500) scores.clear();
  if (seq !== refreshSeq) return;
}

// ------------------------------------------------------------------ saving, preview, launch
async function save() {
  $("saved").textContent = "";
  let answer;
  try {
    if (saved && saved.slug === config.slug && saved.status === DRAFT) {
      answer = await api("PUT", `/studies/${saved.slug}/config`, config);
      answer = { slug: saved.slug, status: (answer && answer.status) || DRAFT, warnings: answer && answer.warnings };
    } else {
      answer = await api("POST", "/studies?draft=true", config);
    }
  } catch (error) {
    if (error instanceof ApiError && error.status === 401) { signOut(); return; }
    showProblems(refusalOf(error));
    $("saved").textContent = `Not saved: ${error.message}`;
    return;
  }
  saved = { slug: answer.slug, status: answer.status };
  if (Array.isArray(answer.warnings)) list($("config-warnings"), answer.warnings.map((w) => `Warning: ${w}`));
  history.replaceState(null, "", `/admin/builder?study=${encodeURIComponent(answer.slug)}`);
  await showSaved(answer.status === DRAFT ? `Saved ${answer.slug} as a draft.`
    : `Saved ${answer.slug}; this server has no drafts yet, so it is ${answer.status} already.`);
}

async function showSaved(message) {
  let progress = null;
  try { progress = await api("GET", `/studies/${saved.slug}`); } catch { /* the message says enough */ }
  if (progress) saved.status = progress.status;
  $("saved").textContent = message;
  const links = (progress && progress.links) || {};
  const participant = links.participant || `${location.origin}/s/${saved.slug}`;
  const prolific = links.prolific
    || `${participant}?PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}`;
  const ul = $("saved-links");
  ul.replaceChildren();
  for (const [text, url] of [["Participant link", participant], ["Prolific study URL", prolific], ["Dashboard", "/admin"]]) {
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = url; a.textContent = url;
    li.append(`${text}: `, a);
    ul.appendChild(li);
  }
  $("preview").hidden = saved.status !== DRAFT;
  $("launch").hidden = saved.status !== DRAFT;
  $("save").disabled = saved.status !== DRAFT;
  $("save").textContent = saved.status === DRAFT ? "Save the draft" : "Saved (a running study's config stays as it is)";
}

async function preview() {
  try {
    const answer = await api("POST", `/studies/${saved.slug}/preview`);
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = answer.url; a.target = "_blank"; a.rel = "noopener"; a.textContent = "Open the preview (as a pilot: left out of the export)";
    li.appendChild(a);
    $("saved-links").prepend(li);
  } catch (error) { $("saved").textContent = `No preview: ${error.message}`; }
}

async function launch() {
  try {
    const answer = await api("POST", `/studies/${saved.slug}/launch`);
    saved.status = answer.status;
    await showSaved(`${saved.slug} is ${answer.status}: participants can join.`);
  } catch (error) { $("saved").textContent = `Not launched: ${error.message}`; }
}

// ------------------------------------------------------------------ wiring
function signOut() {
  sessionStorage.removeItem("legibility:admin");
  token = null;
  show(false);
}

function show(signedIn) {
  $("login").hidden = signedIn;
  for (const id of ["grid-section", "texts-section", "json-section"]) $(id).hidden = !signedIn;
}

function bindField(id, apply, { number = false } = {}) {
  $(id).addEventListener("input", () => {
    const raw = $(id).value;
    apply(number ? (raw === "" ? undefined : Number(raw)) : raw);
    changed({ items: false });
    drawAll();
  });
}

function setOrDelete(name) {
  return (value) => { if (value === undefined || value === "") delete config[name]; else config[name] = value; };
}

function wire() {
  for (const input of document.querySelectorAll("input[name=tool]")) input.id = `tool-${input.value}`;
  $("login-form").onsubmit = async (event) => {
    event.preventDefault();
    token = $("token").value.trim();
    try { await api("GET", "/studies"); } catch { $("login-error").textContent = "That token is not right."; token = null; return; }
    sessionStorage.setItem("legibility:admin", token);
    $("login-error").textContent = "";
    start();
  };
  const svg = $("grid");
  // The drawing acts on the press and release on the SVG itself: the drawing under the pointer may
  // be redrawn in between (the server's answer, or a size typed just before, applied as its field
  // loses the focus to this very press), which would drop a click on the old element. A grid's
  // cell is the one pressed, as it was drawn then.
  let pressed = null;
  svg.addEventListener("pointerdown", (event) => {
    pressed = event.button === 0 ? { x: event.clientX, y: event.clientY, cell: cellOf(event.target) } : null;
  });
  svg.addEventListener("pointerup", (event) => {
    if (!pressed) return;
    const still = Math.hypot(event.clientX - pressed.x, event.clientY - pressed.y) <= 6; // a drag is not a click
    const { cell } = pressed;
    pressed = null;
    if (!still) return;
    const env = grid();
    if (isPlane(env)) {
      const point = clickedPoint(svg, planeDrawing, event);
      if (point) applyPlane(point);
    } else if (cell && drawable(env) && cell[0] < env.rows && cell[1] < env.cols) {
      cursor = cell;
      apply(cell);
    }
  });
  svg.addEventListener("keydown", (event) => {
    const env = grid();
    if (isPlane(env)) { planeKey(event, env); return; }
    if (!drawable(env)) return;
    const moves = { ArrowUp: [-1, 0], ArrowDown: [1, 0], ArrowLeft: [0, -1], ArrowRight: [0, 1] };
    if (moves[event.key]) {
      event.preventDefault();
      const [dr, dc] = moves[event.key];
      cursor = [Math.min(env.rows - 1, Math.max(0, cursor[0] + dr)), Math.min(env.cols - 1, Math.max(0, cursor[1] + dc))];
      $("cell-status").textContent = `Cursor at ${cellText(cursor)}.`;
      drawCursor();
    } else if (event.key === "Enter" || event.key === " ") { event.preventDefault(); apply(cursor); }
  });
  for (const id of ["goals-body", "items"]) $(id).addEventListener("focusout", () => setTimeout(() => renderAll({ json: false })));
  svg.addEventListener("focus", drawCursor);
  svg.addEventListener("blur", drawCursor);
  for (const [id, name] of [["rows", "rows"], ["cols", "cols"]]) {
    $(id).addEventListener("change", () => {
      const env = editableGrid();
      if (!env) return;
      env[name] = Number($(id).value);
      $("cell-status").textContent = fitToGrid(env);
      changed();
    });
  }
  $("clear-grid").onclick = () => {
    const env = editableGrid();
    if (!env) return;
    env.goals = []; env.target = 0; delete env.prior;
    if (isPlane(env)) {
      env.obstacles = []; draft.length = 0;
      env.start = planeDrawable(env) ? [env.width / 2, 0] : [0, 0];
    } else {
      env.walls = [];
      env.start = [env.rows - 1, Math.floor(env.cols / 2)];
    }
    if (config.trajectories) config.trajectories = [];
    config.practice = [];
    delete config.attention_checks;
    selected = null;
    $("cell-status").textContent = `Cleared: the start is ${placeText(env, env.start)}; add goals.`;
    $("tool-goal").checked = true;
    changed();
  };
  wirePlane();
  $("add-trajectory").onclick = () => { newItem("trajectories"); changed(); };
  $("add-practice").onclick = () => { newItem("practice"); changed(); };
  $("add-attention").onclick = () => { newItem("attention"); changed(); };
  $("kind").onchange = () => { config = template($("kind").value, config); selected = null; changed(); };
  bindField("slug", setOrDelete("slug"));
  bindField("title", setOrDelete("title"));
  bindField("quota", setOrDelete("participant_quota"), { number: true });
  bindField("tasks", setOrDelete("tasks_per_participant"), { number: true });
  bindField("consent", setOrDelete("consent_text"));
  bindField("instructions", setOrDelete("instructions_text"));
  bindField("completion-url", setOrDelete("completion_url"));
  bindField("completion-code", setOrDelete("completion_code"));
  bindField("no-consent-url", setOrDelete("no_consent_url"));
  bindField("fractions", (raw) => {
    const values = raw.split(",").map((s) => s.trim()).filter(Boolean).map(Number);
    config.prefix_fractions = values;
  });
  $("mode").onchange = () => { config.mode = $("mode").value; changed(); };
  const checkSetting = (name) => (value) => {
    if (!config.attention_checks) return;
    if (value === undefined) delete config.attention_checks[name]; else config.attention_checks[name] = value;
  };
  bindField("check-every", checkSetting("every"), { number: true });
  bindField("check-max", checkSetting("max_failures"), { number: true });
  $("check-end").onchange = () => { checkSetting("end_on_exclusion")($("check-end").checked); changed({ items: false }); };
  bindField("screen-out-code", setOrDelete("screen_out_code"));
  bindField("screen-out-url", setOrDelete("screen_out_url"));
  $("fill-texts").onclick = () => {
    // A text typed or edited by hand is kept: only an empty one or a template's own is replaced.
    const fresh = texts(config.kind, $("word").value, config.mode, items().some((x) => x.list === "practice"),
      isPlane(config.environment));
    const kept = [];
    for (const [name, value] of Object.entries(fresh)) {
      const current = config[name];
      if (!current || writtenByTemplate[name].has(current)) config[name] = value;
      else if (current !== value) kept.push(TEXT_NAMES[name]);
    }
    $("texts-status").textContent = kept.length
      ? `Filled from the template; kept what you wrote: ${kept.join(", ")} (empty a field to take the template's).`
      : "Filled from the template.";
    changed();
  };
  let typing = null;
  $("config-json").addEventListener("input", () => {
    clearTimeout(typing);
    typing = setTimeout(() => {
      let parsed;
      try { parsed = JSON.parse($("config-json").value); } catch (error) {
        list($("config-errors"), [`JSON: ${error.message}`]);
        $("config-ok").textContent = "";
        return;
      }
      if (!parsed || typeof parsed !== "object" || Array.isArray(parsed)) { list($("config-errors"), ["JSON: expected an object"]); return; }
      config = parsed;
      if (!selectedItem()) selected = null;
      renderAll({ json: false });
      scheduleRefresh();
    }, 300);
  });
  $("save").onclick = save;
  $("preview").onclick = preview;
  $("launch").onclick = launch;
}

/** The plane's own controls: the workspace's kind, its size and rationality, the obstacles, the speed, imports. */
function wirePlane() {
  $("workspace-kind").onchange = () => {
    const plane = $("workspace-kind").value === "plane";
    if (plane === isPlane(grid())) return;
    // a grid's cells mean nothing on a plane (and the other way round): the paths start again
    config.environment = structuredClone(plane ? DEFAULT_PLANE : DEFAULT_GRID);
    if (config.trajectories) config.trajectories = [];
    config.practice = [];
    delete config.attention_checks;
    draft.length = 0; selected = null; planeCursor = null;
    $(plane ? "tool-obstacle" : "tool-wall").checked = true;
    $("cell-status").textContent = plane ? "A plane: click the corners of an obstacle, or choose another tool." : "A grid.";
    changed();
  };
  const planeNumber = (id, name) => $(id).addEventListener("input", () => {
    const env = editableGrid();
    if (!isPlane(env)) return;
    if ($(id).value === "") delete env[name]; else env[name] = Number($(id).value);
    changed();
  });
  planeNumber("width", "width"); planeNumber("height", "height"); planeNumber("rationality", "rationality");
  bindField("speed", setOrDelete("animation_speed"), { number: true });
  $("close-obstacle").onclick = () => { $("cell-status").textContent = closeObstacle(editableGrid(), draft); changed(); };
  $("undo-corner").onclick = () => {
    const corner = draft.pop();
    $("cell-status").textContent = corner ? `Corner ${pointText(corner)} taken back: ${draft.length} left.` : "No obstacle is being drawn.";
    renderAll({ json: false });
  };
  $("trajectory-files").onchange = importTrajectories;
}

/** Trajectories from JSON or CSV files, read and checked by the server as the dashboard's import does; they are added. */
async function importTrajectories(event) {
  const chosen = [...event.target.files];
  if (!chosen.length) return;
  const files = await Promise.all(chosen.map(async (file) => ({ name: file.name, text: await file.text() })));
  event.target.value = "";
  list($("import-errors"), []);
  try {
    const answer = await api("POST", "/builder/trajectories", { config, files, append: true });
    config = answer.config;
    selected = { list: "trajectories", index: config.trajectories.length - 1 };
    $("cell-status").textContent = `Imported: ${answer.trajectories} trajectories in all.`;
    changed();
  } catch (error) {
    if (error instanceof ApiError && error.status === 401) { signOut(); return; }
    // beside the import (the config, unchanged, is still checked as it is: the list under Validation is its)
    const found = refusalOf(error);
    list($("import-errors"), found.map((e) => `Not imported: ${fieldMessage(e)}`));
  }
}

async function start() {
  show(true);
  const slug = new URLSearchParams(location.search).get("study");
  config = null;
  if (slug) {
    try {
      config = await api("GET", `/studies/${encodeURIComponent(slug)}/config`);
      saved = { slug, status: "unknown" };
      await showSaved(`Editing ${slug}.`);
    } catch (error) { $("status").textContent = `Could not read ${slug}: ${error.message}`; }
  }
  if (!config) config = template("judgement");
  const first = items()[0];
  selected = first ? { list: first.list, index: first.index } : null;
  renderAll();
  scheduleRefresh();
}

wire();
if (token) start(); else show(false);
