"""Ready study templates (JSON files in ``templates/``), and how the env5 plane template is made.

The paper's fifth environment on a plane (docs/plane.md, "env5 on a plane"): the metric rates a
detour as more legible than the direct path, though people arguably would not. The template
asks people, in stop mode, about the direct path, the paper's detour to the right and the
metric's most legible path within ENV5_SLACK. ``python -m server.studies.templates`` writes the
two files again from the model (the workspace, and the judgement study over it); `serve --demo`
creates the study as ``demo-plane`` (server.studies.demo).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from legibility.environment import PRESETS
from legibility.plane import Plane, PlanePath
from legibility.plane_optimise import most_legible_path

#: Where the templates live (shipped with the package: pyproject's package-data).
TEMPLATES = Path(__file__).resolve().parent / "templates"
ENV5_PLANE = TEMPLATES / "env5_plane.json"
ENV5_PLANE_STUDY = TEMPLATES / "env5_plane_judgement.json"
#: The length budget of the metric's most legible path: 1.2 x the direct one, the slack of
#: docs/plane.md's worked example (a path people may still take as purposeful).
ENV5_SLACK = 0.2
#: The paper's remark: "going to the right after passing the level of the two alternative goals"
#: (to x = 6, 1.5 right of the direct line, and back), within the same budget (length 8.24 <= 8.4).
ENV5_DETOUR = ((4.5, 0.5), (4.5, 4.5), (6.0, 6.0), (4.5, 7.5))
#: The study's trajectory labels, in the order the template lists them.
ENV5_LABELS = ("direct", "detour right", "most legible (slack 0.2)")


def env5_plane() -> Plane:
    """The paper's env5 (9 x 9, start (8, 4), target (1, 4), alternatives (4, 1) and (4, 7)) as a
    plane, one unit a cell, at the grid's rationality 1 (``Plane.from_grid``)."""
    return Plane.from_grid(PRESETS["env5"], rationality=1.0)


def env5_plane_study() -> dict[str, Any]:
    """The stop-mode judgement study of the three env5 paths, built from the model."""
    plane = env5_plane()
    direct = plane.shortest_path()
    legible = most_legible_path(plane, slack=ENV5_SLACK).path
    paths = (direct, PlanePath(points=ENV5_DETOUR), legible)
    for label, path in zip(ENV5_LABELS, paths, strict=True):
        plane.read_path([list(p) for p in path.points])  # refused here if a path left the workspace
        if path.length > (1.0 + ENV5_SLACK) * direct.length:
            raise ValueError(f"{label}: longer than the budget")
    return {
        "kind": "judgement",
        "slug": "env5-plane",
        "title": "Where is the agent going?",
        # the default instructions speak of a grid: this one moves on a plane, and the person stops it
        "instructions_text": "An agent moves across a field towards one of the coloured goals. Press Stop (or the "
        "space bar) as soon as you know where it is going, then click that goal.",
        "environment": plane.to_dict(),
        "mode": "stop",
        "trajectories": [
            {"label": label, "path": [list(p) for p in path.points]}
            for label, path in zip(ENV5_LABELS, paths, strict=True)
        ],
        "tasks_per_participant": len(paths),
        "ask_confidence": True,
        "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
        "no_consent_url": "https://app.prolific.com/submissions/complete?cc=NOCONSENT",
    }


def template(path: Path) -> dict[str, Any]:
    """A stored template, as JSON."""
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def _dumps(data: Any) -> str:
    """Indented JSON with each point [x, y] on one line."""
    text = json.dumps(data, indent=2)
    return re.sub(r"\[\s+(-?[\d.e+-]+),\s+(-?[\d.e+-]+)\s+\]", r"[\1, \2]", text) + "\n"


def write_env5_templates(folder: Path = TEMPLATES) -> list[Path]:
    """Write the env5 workspace and its study from the model into ``folder`` (what
    ``python -m server.studies.templates [FOLDER]`` does; the shipped ones by default)."""
    study = env5_plane_study()
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / ENV5_PLANE.name, folder / ENV5_PLANE_STUDY.name]
    written[0].write_text(_dumps(study["environment"]))
    written[1].write_text(_dumps(study))
    return written


if __name__ == "__main__":
    for path in write_env5_templates(Path(sys.argv[1]) if len(sys.argv) > 1 else TEMPLATES):
        print(path)
