"""Long commands show progress bars on a terminal and nothing when stderr is piped
(nor in --json output)."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.analysis.terminal import run_on_terminal
from tests.factories import ROOT

SIMULATE = [sys.executable, "-m", "cli.main", "simulate", "--env", "env1", "--algorithm", "Q-L", "--sessions", "2",
            "--episodes", "3"]  # fmt: skip


def test_simulate_figures_show_a_bar_on_a_terminal(tmp_path):
    code, stdout, terminal = run_on_terminal([*SIMULATE, "--figures", str(tmp_path / "figures")], cwd=ROOT)
    assert code == 0, terminal
    assert "figures: 100%" in terminal and "3/3" in terminal  # trajectories, bars, frontier of env1
    assert "frontier_env1" in terminal  # the bar names the figure it draws
    assert "figures" not in stdout and "%|" not in stdout
    assert (tmp_path / "figures" / "frontier_env1.png").exists()


def test_simulate_piped_or_json_prints_no_bar(tmp_path):
    proc = subprocess.run([*SIMULATE, "--figures", str(tmp_path / "piped")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    code, stdout, terminal = run_on_terminal([*SIMULATE, "--figures", str(tmp_path / "json"), "--json"], cwd=ROOT)
    assert code == 0, terminal
    assert "%|" not in terminal and "figure" not in terminal
    assert json.loads(stdout)["results"]
