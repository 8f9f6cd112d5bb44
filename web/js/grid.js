// Drawing the grid, the goals and a trajectory in SVG, and animating a snippet.
const SVG = "http://www.w3.org/2000/svg";

function el(name, attrs = {}, parent = null) {
  const node = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
  if (parent) parent.appendChild(node);
  return node;
}

/**
 * Draw a grid into `svg`. `goals` are {index, cell, colour}; every goal is drawn
 * alike (a disc), so nothing tells which one is the target.
 * Returns {goalNodes, trail, agent, cellCentre}.
 */
export function drawGrid(svg, { rows, cols, walls = [], start }, goals, { onGoal = null } = {}) {
  svg.replaceChildren();
  svg.setAttribute("viewBox", `0 0 ${cols} ${rows}`);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  el("rect", { x: 0, y: 0, width: cols, height: rows, class: "grid-bg" }, svg);
  for (let r = 0; r <= rows; r++) el("line", { x1: 0, y1: r, x2: cols, y2: r, class: "grid-line" }, svg);
  for (let c = 0; c <= cols; c++) el("line", { x1: c, y1: 0, x2: c, y2: rows, class: "grid-line" }, svg);
  for (const [r, c] of walls) el("rect", { x: c, y: r, width: 1, height: 1, class: "wall" }, svg);
  const centre = ([r, c]) => [c + 0.5, r + 0.5];
  if (start) {
    const [x, y] = centre(start);
    const label = el("text", { x, y: y + 0.18, class: "start-label", "text-anchor": "middle" }, svg);
    label.textContent = "S";
  }
  const goalNodes = goals.map((goal, i) => {
    const [x, y] = centre(goal.cell);
    const group = el("g", { class: "goal", tabindex: onGoal ? 0 : -1, role: onGoal ? "button" : "img",
      "aria-label": `Goal ${i + 1}`, "data-goal": goal.index }, svg);
    el("circle", { cx: x, cy: y, r: 0.38, fill: goal.colour, class: "goal-disc" }, group);
    const number = el("text", { x, y: y + 0.15, class: "goal-number", "text-anchor": "middle" }, group);
    number.textContent = String(i + 1);
    if (onGoal) {
      group.addEventListener("click", () => onGoal(goal.index));
      group.addEventListener("keydown", (event) => {
        if (event.key === "Enter" || event.key === " ") { event.preventDefault(); onGoal(goal.index); }
      });
    }
    return group;
  });
  const trail = el("polyline", { class: "trail", points: "" }, svg);
  const agent = el("circle", { r: 0.22, class: "agent", cx: -5, cy: -5 }, svg);
  return { goalNodes, trail, agent, centre };
}

/** Show the first `k + 1` points of `cells` (the trail and the agent at the last one). */
export function showPrefix(drawing, cells, k) {
  const points = cells.slice(0, k + 1).map(drawing.centre);
  drawing.trail.setAttribute("points", points.map(([x, y]) => `${x},${y}`).join(" "));
  const [x, y] = points[points.length - 1];
  drawing.agent.setAttribute("cx", x);
  drawing.agent.setAttribute("cy", y);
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
