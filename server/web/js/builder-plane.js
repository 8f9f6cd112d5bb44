// The builder's plane: drawn by plane.js (the participant page's own drawing), clicks turned into
// the plane's points, and the edits a click makes: the start, the goals, the polygon obstacles
// (corner by corner) and the paths' waypoints. builder.js owns the config; this edits what it is given.
import { GOAL_RADIUS_SHARE } from "./constants.js";
import { el } from "./grid.js";
import { drawPlanePath } from "./plane.js";

export const DEFAULT_PLANE = {
  kind: "plane", name: "my-plane", width: 10, height: 10, start: [5, 0.5], goals: [[2, 9], [8, 9]], target: 0,
  obstacles: [[[4, 4], [6, 4], [6, 6], [4, 6]]],
};
const MAX_GOALS = 8;

export const isPoint = (p) => Array.isArray(p) && (p.length === 2 || p.length === 3)
  && p.every((v) => typeof v === "number" && Number.isFinite(v));
export const pointText = (p) => `[${p.map((v) => Number(v.toFixed(4))).join(", ")}]`;
const positive = (v) => typeof v === "number" && Number.isFinite(v) && v > 0;
export const planeDrawable = (env) => !!env && env.kind === "plane" && positive(env.width) && positive(env.height)
  && isPoint(env.start);
/** The radius of a goal's disc, as the participant page draws it (legibility.plane.Plane.goal_radius). */
export const goalRadius = (env) => GOAL_RADIUS_SHARE * Math.min(env.width, env.height);
const near = (env, a, b) => Math.hypot(a[0] - b[0], a[1] - b[1]) <= goalRadius(env);
export const nearestGoal = (env, p) => (Array.isArray(env.goals) ? env.goals : []).findIndex((g) => isPoint(g) && near(env, g, p));

/** The step a click lands on: a round number, about a fiftieth of the shorter side (0.1 on a 10 x 10 plane). */
export const snapStep = (env) => 10 ** Math.floor(Math.log10(Math.min(env.width, env.height) / 50));

/** A point on the plane's steps, inside the rectangle. */
export function snap(env, [x, y]) {
  const step = snapStep(env);
  const digits = Math.max(0, -Math.round(Math.log10(step)));
  const round = (v, max) => Number((Math.round(Math.min(Math.max(v, 0), max) / step) * step).toFixed(digits));
  return [round(x, env.width), round(y, env.height)];
}

/** Where on the plane a click fell (the SVG's own transform, then plane.js's drawing's inverse). */
export function clickedPoint(svg, drawing, event) {
  const matrix = svg.getScreenCTM();
  if (!matrix || !drawing) return null;
  const at = new DOMPoint(event.clientX, event.clientY).matrixTransform(matrix.inverse());
  return drawing.point([at.x, at.y]);
}

/**
 * Draw the plane with its goals (`goals`: {index, cell, colour}), the target ringed, the other
 * paths in grey, the selected path `current` as the participant page shows it (its waypoints
 * marked, each with P(target) when `probabilities` has it) and the obstacle being drawn (`draft`).
 */
export function drawPlaneView(svg, env, { goals, paths, current, draft, probabilities = null }) {
  const obstacles = (Array.isArray(env.obstacles) ? env.obstacles : []).filter((o) => Array.isArray(o) && o.every(isPoint));
  const points = current ? current.filter(isPoint) : [];
  const plane = { width: env.width, height: env.height, start: env.start, obstacles, goal_radius: goalRadius(env) };
  const drawing = drawPlanePath(svg, plane, goals, points);
  svg.setAttribute("aria-label", "The study's plane: the obstacles, the start, the goals and the selected path");
  const page = (p) => drawing.centre(p).join(",");
  const unit = drawing.centre([1, 0])[0] - drawing.centre([0, 0])[0];
  svg.querySelectorAll("polygon.wall").forEach((node, i) => { node.dataset.obstacle = String(i); });
  const target = goals.find((g) => g.index === (env.target ?? 0));
  if (target) {
    const [cx, cy] = drawing.centre(target.cell);
    el("circle", { cx, cy, r: goalRadius(env) * unit + 0.08, class: "target-ring" }, svg);
  }
  for (const path of paths) {
    const line = el("polyline", { points: path.filter(isPoint).map(page).join(" "), class: "other-path" });
    svg.insertBefore(line, drawing.trail);
  }
  points.forEach((p, i) => {
    const [cx, cy] = drawing.centre(p);
    const dot = el("circle", { cx, cy, r: 0.09, class: "waypoint", fill: "#333" }, svg);
    const title = el("title", {}, dot);
    const chance = probabilities && probabilities[i];
    const known = chance !== null && chance !== undefined;
    title.textContent = `point ${i} ${pointText(p)}` + (known ? `: P(target) = ${chance.toFixed(2)}` : "");
    if (known) { // the model's belief in the target once the agent is here, beside the point
      const label = el("text", { x: cx + 0.14, y: cy - 0.14, class: "waypoint-p", "font-size": 0.34, fill: "#111",
        stroke: "#fff", "stroke-width": 0.08, "paint-order": "stroke" }, svg);
      label.textContent = chance.toFixed(2);
    }
  });
  if (draft.length) {
    const style = { fill: "none", stroke: "#b00020", "stroke-width": 0.08, "stroke-dasharray": "0.25 0.12" };
    el("polyline", { points: draft.map(page).join(" "), class: "draft-obstacle", ...style }, svg);
    for (const corner of draft) {
      const [cx, cy] = drawing.centre(corner);
      el("circle", { cx, cy, r: 0.12, class: "draft-corner", fill: "#b00020" }, svg);
    }
  }
  return drawing;
}

/** Close the obstacle being drawn (at least 3 corners): it joins the plane's obstacles. The answer says what happened. */
export function closeObstacle(env, draft) {
  if (draft.length < 3) return `An obstacle needs at least 3 corners; this one has ${draft.length}.`;
  if (!Array.isArray(env.obstacles)) env.obstacles = [];
  env.obstacles.push(draft.splice(0));
  return `Obstacle ${env.obstacles.length} is closed: ${env.obstacles[env.obstacles.length - 1].length} corners.`;
}

/**
 * What a click at `point` with `tool` does to the plane `env` or to a path: `draft` is the
 * obstacle being drawn, `path()` the selected path (made when there is none), `removeGoal(i)`
 * removes a goal with all that refers to it, `paths` every path (a moved start moves their first
 * point). Returns the sentence to say, or null when nothing changed.
 */
export function applyOnPlane(env, point, { tool, draft, path, removeGoal, paths }) {
  const at = snap(env, point);
  const goal = nearestGoal(env, point);
  if (tool === "start") {
    env.start = at;
    for (const p of paths) if (Array.isArray(p) && isPoint(p[0])) p[0] = p[0].length === 3 ? [...at, p[0][2]] : [...at];
    return `The start is ${pointText(at)}.`;
  }
  if (tool === "goal") {
    if (!Array.isArray(env.goals)) env.goals = [];
    const uniform = Array.isArray(env.prior) ? " The prior is uniform again." : "";
    delete env.prior; // one weight per goal: a changed set of goals starts from the uniform prior
    if (goal >= 0) { removeGoal(goal); return `Goal ${goal + 1} removed.${uniform}`; }
    if (env.goals.length >= MAX_GOALS) return `A study has at most ${MAX_GOALS} goals.`;
    env.goals.push(at);
    return `Goal ${env.goals.length} is at ${pointText(at)}.${uniform}`;
  }
  if (tool === "target") {
    if (goal < 0) return "Click a goal to make it the target.";
    env.target = goal;
    return `Goal ${goal + 1} is the target.`;
  }
  if (tool === "obstacle") {
    if (draft.length >= 3 && near(env, draft[0], point)) return closeObstacle(env, draft);
    draft.push(at);
    return `Corner ${draft.length} of the new obstacle is at ${pointText(at)}.`
      + (draft.length >= 3 ? " Click its first corner (or Close the obstacle) to close it." : "");
  }
  if (tool === "path") return extendPlanePath(env, { point, at, goal, path: path() });
  return null;
}

function extendPlanePath(env, { point, at, goal, path }) {
  if (path.some((p) => Array.isArray(p) && p.length === 3)) return "A timed path (points [x, y, t]) is edited in the JSON.";
  if (!path.length) path.push([...env.start]);
  const last = path[path.length - 1];
  if (path.length > 1 && near(env, last, point)) {
    path.pop();
    return `Back to ${pointText(path[path.length - 1])}: ${path.length} points.`;
  }
  const next = goal >= 0 ? [...env.goals[goal]] : at; // a click on a goal ends on the goal itself
  path.push(next);
  return `${path.length} points, at ${pointText(next)}${goal >= 0 ? ` (goal ${goal + 1})` : ""}.`;
}

/** The obstacles as rows (each with Delete), and the one being drawn. */
export function renderObstacles(box, env, draft, { onDelete }) {
  box.replaceChildren();
  const obstacles = Array.isArray(env.obstacles) ? env.obstacles : [];
  obstacles.forEach((corners, i) => {
    const row = document.createElement("div");
    row.className = "path-item obstacle-item";
    row.dataset.field = `environment.obstacles[${i}]`;
    const text = document.createElement("span");
    const list = Array.isArray(corners) ? corners : [];
    text.textContent = `Obstacle ${i + 1}: ${list.length} corners, ${list.filter(isPoint).map(pointText).join(" ")}`;
    const remove = document.createElement("button");
    remove.type = "button"; remove.className = "link"; remove.textContent = "Delete";
    remove.setAttribute("aria-label", `Delete obstacle ${i + 1}`);
    remove.onclick = () => onDelete(i);
    row.append(text, " ", remove);
    box.appendChild(row);
  });
  const hint = document.createElement("p");
  hint.className = "muted";
  hint.textContent = draft.length
    ? `Being drawn: ${draft.length} corner${draft.length === 1 ? "" : "s"} (${draft.map(pointText).join(" ")}); `
      + "it joins the plane (and the config) once closed."
    : obstacles.length ? "" : "No obstacle: choose \"adds a corner\" above and click the corners in turn.";
  if (hint.textContent) box.appendChild(hint);
}
