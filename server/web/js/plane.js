// Drawing a plane (its obstacles, the goals, the start) in SVG, and moving the agent along a
// polyline smoothly, at constant speed or on the path's own times, with requestAnimationFrame.
import { drawGoals, el } from "./grid.js";

// The plane is drawn at SCALE units per 1/9 of its shorter side, so the page's sizes (the
// strokes, the agent, the numbers: app.css) are those of a 9 x 9 grid whatever the plane's units.
const SIDE = 9;

/**
 * Draw a plane into `svg` ({width, height, start, obstacles, goal_radius}; x to the right, y up).
 * `goals` are {index, cell: [x, y], colour}, all drawn alike. Returns the drawing
 * {goalNodes, trail, agent, centre, point}; `centre` maps a point of the plane to the page's,
 * `point` a point of the page back to the plane's (the builder's clicks).
 */
export function drawPlane(svg, { width, height, start, obstacles = [], goal_radius: radius }, goals, { onGoal = null } = {}) {
  const scale = SIDE / Math.min(width, height);
  const centre = ([x, y]) => [x * scale, (height - y) * scale];
  const point = ([u, v]) => [u / scale, height - v / scale];
  svg.replaceChildren();
  svg.setAttribute("viewBox", `-0.05 -0.05 ${width * scale + 0.1} ${height * scale + 0.1}`);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  svg.setAttribute("aria-label", "The plane with the obstacles, the goals and the agent's path");
  el("rect", { x: 0, y: 0, width: width * scale, height: height * scale, class: "grid-bg plane-edge" }, svg);
  for (const polygon of obstacles) {
    el("polygon", { class: "wall", points: polygon.map((p) => centre(p).join(",")).join(" ") }, svg);
  }
  const [sx, sy] = centre(start);
  el("circle", { cx: sx, cy: sy, r: 0.4, class: "start-cell start-disc" }, svg);
  const r = radius * scale;  // the server's goal_radius: a stop-mode playback ends on its edge
  const goalNodes = drawGoals(svg, goals, { centre, radius: r, onGoal });
  const trail = el("polyline", { class: "trail", points: "" }, svg);
  const agent = el("polygon", { class: "agent", points: "0,-0.3 0.3,0 0,0.3 -0.3,0", transform: `translate(${sx} ${sy})` }, svg);
  const label = el("text", { x: sx - 0.12, y: sy + 0.12, class: "start-label" }, svg);
  label.textContent = "S";
  return { goalNodes, trail, agent, centre, point };
}

/** When the agent passes each point: a timed path's own times (s), else its length over `speed`. */
export function pointTimes(points, speed) {
  if (points.length && points[0].length === 3) return points.map((p) => p[2]);
  const times = [0];
  for (let i = 1; i < points.length; i++) {
    const [x0, y0] = points[i - 1];
    const [x1, y1] = points[i];
    times.push(times[i - 1] + Math.hypot(x1 - x0, y1 - y0) / speed);
  }
  return times;
}

/** The path up to time `t`: the points passed, then where the agent is (linear in between). */
function upTo(points, times, t) {
  let j = 0;
  while (j < points.length - 2 && times[j + 1] <= t) j += 1;
  const span = times[j + 1] - times[j];
  const u = span > 0 ? Math.min(Math.max((t - times[j]) / span, 0), 1) : 1;
  const [x0, y0] = points[j];
  const [x1, y1] = points[j + 1];
  return { step: u >= 1 ? j + 1 : j, shown: [...points.slice(0, j + 1), [x0 + u * (x1 - x0), y0 + u * (y1 - y0)]] };
}

function showPoints(drawing, shown) {
  const page = shown.map(drawing.centre);
  drawing.trail.setAttribute("points", page.map(([x, y]) => `${x},${y}`).join(" "));
  const [x, y] = page[page.length - 1];
  drawing.agent.setAttribute("transform", `translate(${x} ${y})`);
}

/**
 * Move the agent along `points` at `speed` (plane units per second; a timed path on its own
 * times), up to `until` (a fraction of the path's duration, default all of it). Resolves with
 * {step, fraction}: the last point passed and the fraction of the duration shown, when the
 * motion ends or `stop()` is called.
 */
export function animatePlane(drawing, points, { speed, until = 1 }) {
  const times = pointTimes(points, speed);
  const total = times[times.length - 1];
  const end = total * until;
  let finish;
  let frame = null;
  let now = 0;
  const done = new Promise((resolve) => { finish = resolve; });
  const show = (t) => {
    now = Math.min(t, end);
    const at = points.length > 1 ? upTo(points, times, now) : { step: 0, shown: points };
    showPoints(drawing, at.shown);
    return at.step;
  };
  const result = (step) => ({ step, fraction: total > 0 ? now / total : 1 });
  show(0);
  let started = null;
  const tick = (stamp) => {
    if (started === null) started = stamp;
    const step = show((stamp - started) / 1000);
    if (now >= end) { frame = null; finish(result(step)); return; }
    frame = requestAnimationFrame(tick);
  };
  frame = end > 0 ? requestAnimationFrame(tick) : null;
  if (frame === null) finish(result(0));
  return {
    done,
    stop() {
      if (frame !== null) cancelAnimationFrame(frame);
      frame = null;
      finish(result(points.length > 1 ? upTo(points, times, now).step : 0));
    },
  };
}

/** A static path on a plane (the dashboard). */
export function drawPlanePath(svg, plane, goals, points) {
  const drawing = drawPlane(svg, plane, goals);
  if (points && points.length) showPoints(drawing, points.map((p) => p.slice(0, 2)));
  return drawing;
}
