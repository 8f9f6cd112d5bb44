// The kinds of workspace a task can show, behind one interface: `draw(svg, shown, goals, options)`
// gives a drawing (its goalNodes among it), `animate(drawing, cells, settings)` plays the path
// and resolves with {step, fraction} (the last point passed, the fraction of the path shown).
// A task names its kind (task.workspace.kind); nothing else in the pages asks which it is.
import { animate, drawGrid } from "./grid.js";
import { animatePlane, drawPlane } from "./plane.js";

const KINDS = {
  grid: {
    draw: drawGrid,
    // step by step, `stepMs` a step; `until` (a fraction of the path) ends it early
    animate(drawing, cells, { stepMs, until = 1 }) {
      const steps = cells.length - 1;
      const shown = until >= 1 ? cells : cells.slice(0, Math.round(until * steps) + 1);
      const controller = animate(drawing, shown, stepMs);
      return { done: controller.done.then((k) => ({ step: k, fraction: steps > 0 ? k / steps : 1 })), stop: () => controller.stop() };
    },
  },
  plane: {
    draw: drawPlane,
    // smoothly, at `speed` plane units per second (a timed path on its own times)
    animate: (drawing, cells, { speed, until = 1 }) => animatePlane(drawing, cells, { speed, until }),
  },
};

/** The workspace a task shows: what draws it and plays its path. */
export function workspaceOf(task) {
  const shown = task.workspace || { kind: "grid", ...task.grid };
  return { shown, ...KINDS[shown.kind] };
}
