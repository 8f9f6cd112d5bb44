// Drawing the grid, the goals and a trajectory in SVG, and animating a snippet.
const SVG = "http://www.w3.org/2000/svg";

export function el(name, attrs = {}, parent = null) {
  const node = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
  if (parent) parent.appendChild(node);
  return node;
}

/** Black or white, whichever reads better on `hex` (WCAG relative luminance). */
export function inkOn(hex) {
  const channel = (i) => {
    const v = parseInt(hex.slice(1 + 2 * i, 3 + 2 * i), 16) / 255;
    return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4;
  };
  const lum = 0.2126 * channel(0) + 0.7152 * channel(1) + 0.0722 * channel(2);
  return (lum + 0.05) / 0.05 >= 1.05 / (lum + 0.05) ? "#000" : "#fff";
}

/**
 * The goals as numbered discs of radius `radius` at `centre(goal.cell)`, every goal alike (nothing
 * tells which is the target); each a button calling `onGoal(index)` when given. Their nodes.
 */
export function drawGoals(svg, goals, { centre, radius, onGoal = null }) {
  return goals.map((goal, i) => {
    const [x, y] = centre(goal.cell);
    const group = el("g", { class: "goal", tabindex: onGoal ? 0 : -1, role: onGoal ? "button" : "img",
      "aria-label": `Goal ${i + 1}`, "data-goal": goal.index }, svg);
    el("circle", { cx: x, cy: y, r: radius, fill: goal.colour, class: "goal-disc" }, group);
    const number = el("text", { x, y: y + 0.15, class: "goal-number", "text-anchor": "middle", fill: inkOn(goal.colour) }, group);
    number.textContent = String(i + 1);
    if (onGoal) {
      group.addEventListener("click", () => onGoal(goal.index));
      group.addEventListener("keydown", (event) => {
        if (event.key === "Enter" || event.key === " ") { event.preventDefault(); onGoal(goal.index); }
      });
    }
    return group;
  });
}

/**
 * Draw a grid into `svg`. `goals` are {index, cell, colour}; every goal is drawn
 * alike (a disc), so nothing tells which one is the target.
 * Returns {goalNodes, trail, agent, cellCentre}.
 */
export function drawGrid(svg, { rows, cols, walls = [], start }, goals, { onGoal = null } = {}) {
  svg.replaceChildren();
  svg.setAttribute("viewBox", `-0.03 -0.03 ${cols + 0.06} ${rows + 0.06}`);  // room for the outer lines
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  el("rect", { x: 0, y: 0, width: cols, height: rows, class: "grid-bg" }, svg);
  for (let r = 0; r <= rows; r++) el("line", { x1: 0, y1: r, x2: cols, y2: r, class: "grid-line" }, svg);
  for (let c = 0; c <= cols; c++) el("line", { x1: c, y1: 0, x2: c, y2: rows, class: "grid-line" }, svg);
  for (const [r, c] of walls) el("rect", { x: c, y: r, width: 1, height: 1, class: "wall" }, svg);
  const centre = ([r, c]) => [c + 0.5, r + 0.5];
  if (start) el("rect", { x: start[1], y: start[0], width: 1, height: 1, class: "start-cell" }, svg);
  const goalNodes = drawGoals(svg, goals, { centre, radius: 0.38, onGoal });
  // The agent is a black diamond with a dark grey trail: goals are coloured discs, and
  // none of their colours is black or dark grey, so the agent never looks like a goal.
  const trail = el("polyline", { class: "trail", points: "" }, svg);
  const agent = el("polygon", { class: "agent", points: "0,-0.3 0.3,0 0,0.3 -0.3,0", transform: "translate(-5 -5)" }, svg);
  if (start) {
    // The S label sits in the start cell's corner, above the trail and the agent.
    const label = el("text", { x: start[1] + 0.06, y: start[0] + 0.3, class: "start-label" }, svg);
    label.textContent = "S";
  }
  return { goalNodes, trail, agent, centre };
}

/** Show the first `k + 1` points of `cells` (the trail and the agent at the last one). */
export function showPrefix(drawing, cells, k) {
  const points = cells.slice(0, k + 1).map(drawing.centre);
  drawing.trail.setAttribute("points", points.map(([x, y]) => `${x},${y}`).join(" "));
  const [x, y] = points[points.length - 1];
  drawing.agent.setAttribute("transform", `translate(${x} ${y})`);
}

/**
 * Animate `cells` step by step; resolves with the last shown index when it ends
 * or when `stop()` is called on the returned controller.
 */
export function animate(drawing, cells, stepMs) {
  let k = 0;
  let timer = null;
  let finish;
  const done = new Promise((resolve) => { finish = resolve; });
  showPrefix(drawing, cells, 0);
  const tick = () => {
    if (k >= cells.length - 1) { finish(k); return; }
    k += 1;
    showPrefix(drawing, cells, k);
    timer = setTimeout(tick, stepMs);
  };
  timer = setTimeout(tick, stepMs);
  return { done, stop() { clearTimeout(timer); finish(k); }, get step() { return k; } };
}

/** A static trajectory (dashboard). */
export function drawPath(svg, grid, goals, cells) {
  const drawing = drawGrid(svg, grid, goals);
  if (cells && cells.length) showPrefix(drawing, cells, cells.length - 1);
  return drawing;
}
