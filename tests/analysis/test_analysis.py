"""Analysis against data with known ground truth: bots that follow a known
observer model at a known rationality, over real HTTP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import nbformat
import numpy as np
import pandas as pd
import pytest
from nbclient import NotebookClient
from scipy import stats

from analysis.data import GUESS_COLUMNS, TRAJECTORY_COLUMNS, load_study
from analysis.judgement import spearman, trajectory_legibility
from analysis.models import COMPARISON_COLUMNS, FIT_REJECTED_BELOW, compare_models
from analysis.outcomes import OUTCOME_COLUMNS, learning_outcomes
from tests.analysis.terminal import run_on_terminal
from tests.analysis_data import make_database
from tests.factories import ROOT

RATIONALITY = 1.0  # Q-OBS-P bots: the observer model itself; higher values leave the upper bound loose
D_RATIONALITY = 3.0  # Q-OBS-D's utilities (-0.3 d) are flat at 1: sharper bots tell the models apart


@pytest.fixture(scope="module")
def p_database(tmp_path_factory):
    return make_database(tmp_path_factory.mktemp("p"), model="Q-OBS-P", rationality=RATIONALITY)


@pytest.fixture(scope="module")
def d_database(tmp_path_factory):
    return make_database(tmp_path_factory.mktemp("d"), model="Q-OBS-D", rationality=D_RATIONALITY, bots=30)


@pytest.fixture(scope="module")
def nearest_database(tmp_path_factory):
    """Bots that name the goal nearest as the crow flies: a population no model describes."""
    return make_database(tmp_path_factory.mktemp("n"), model="nearest", rationality=1.0, bots=60, learning=False)


def test_tidy_tables_have_the_documented_columns(p_database):
    data = load_study(p_database, "judge")
    assert list(data.guesses.columns[: len(GUESS_COLUMNS)]) == list(GUESS_COLUMNS)
    assert len(data.guesses) == 60 * 24
    assert data.guesses["prefix_length"].between(1, data.guesses["trajectory_length"].max()).all()
    p = data.guesses["p_target_Q-OBS-P"]
    assert ((p > 0) & (p < 1)).all()
    learning = load_study(p_database, "learn")
    assert list(learning.trajectories.columns) == list(TRAJECTORY_COLUMNS)
    human = learning.trajectories[learning.trajectories["observer"] == "human"]
    assert (human["human_share"] > 0).all()


# A 95 % interval misses the truth one time in twenty by design: the tests check
# the 99.9 % interval, so they fail only when the fit is really off. Likewise a test of fit
# rejects the true model at p < 0.01 one time in a hundred (the bots' tasks are drawn at random,
# so each run's data differ): the true model is held to p > 0.001 (the bootstrap's smallest
# p-value, none of its 999 data sets as far off).
LEVEL = 0.999
TRUE_FIT_P = 0.001


def test_q_obs_p_bots_recover_their_rationality_and_model(p_database):
    models = compare_models(load_study(p_database, "judge").guesses, level=LEVEL).set_index("model")
    p = models.loc["Q-OBS-P"]
    assert p["rank"] == 1
    assert p["rationality_low"] <= RATIONALITY <= p["rationality_high"]
    assert p["rationality_high"] - p["rationality_low"] < 1  # an informative interval
    assert (
        compare_models(load_study(p_database, "judge").guesses)
        .set_index("model")
        .loc["Q-OBS-P", "rationality_low"]
        > p["rationality_low"]
    )
    assert p["lapse"] < 0.1  # the bots lapse 2 % of the time
    # the absolute fit does not reject the true model
    assert p["gof_p"] > TRUE_FIT_P and p["gof_p_bootstrap"] > TRUE_FIT_P
    assert p["gof_df"] == p["gof_groups"] * (3 - 1) - 2 and p["identified"] and p["tied_with"] == ""
    # the note follows its level: at p < 0.05 it rejects the true model one time in twenty by design
    assert ("absolute fit rejected" in p["note"]) == (p["gof_p_bootstrap"] < FIT_REJECTED_BELOW)


def test_q_obs_d_bots_make_q_obs_d_rank_first(d_database):
    models = compare_models(load_study(d_database, "judge").guesses, level=LEVEL).set_index("model")
    assert models.loc["Q-OBS-D", "rank"] == 1
    assert (
        models.loc["Q-OBS-D", "rationality_low"] <= D_RATIONALITY <= models.loc["Q-OBS-D", "rationality_high"]
    )
    assert models.loc["Q-OBS-D", "gof_p"] > TRUE_FIT_P and models.loc["Q-OBS-D", "gof_p_bootstrap"] > TRUE_FIT_P
    assert models.loc["Q-OBS-L", "gof_p_bootstrap"] < 0.01


def test_a_population_that_follows_no_model_is_flagged_by_the_absolute_fit(nearest_database):
    models = compare_models(load_study(nearest_database, "judge").guesses).set_index("model")
    # some model still ranks first, but none describes these people
    assert models["rank"].min() == 1
    assert (models["gof_p"] < 1e-3).all() and (models["gof_p_bootstrap"] < 1e-2).all()
    assert (models["deviance"] > 1.3 * models["gof_df"]).all()
    assert models["note"].str.startswith("absolute fit rejected").all()


def test_participants_excluded_by_attention_checks_are_left_out(p_database, tmp_path):
    import shutil
    import sqlite3

    path = tmp_path / "excluded.sqlite"
    shutil.copy(p_database.removeprefix("sqlite:///"), path)
    url = f"sqlite:///{path}"
    with sqlite3.connect(path) as con:
        study = con.execute("select id from studies where slug = 'judge'").fetchone()[0]
        ids = [r[0] for r in con.execute("select id from participants where study_id = ? order by id limit 3", (study,))]
        con.execute(f"update participants set status = 'excluded' where id in ({','.join('?' * len(ids))})", ids)
    guesses = load_study(url, "judge").guesses
    assert guesses["excluded"].sum() == 3 * 24
    assert compare_models(guesses)["n"].eq(60 * 24 - 3 * 24).all()
    assert compare_models(guesses, include_excluded=True)["n"].eq(60 * 24).all()
    out = tmp_path / "report"
    for flag, n in (([], 60 * 24 - 3 * 24), (["--include-excluded"], 60 * 24)):
        proc = subprocess.run([sys.executable, "-m", "cli.main", "analyze", "--db", url, "--out", str(out),
                               "--study", "judge", *flag], cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        report = (out / "report.md").read_text()
        assert "72 answers about the goal from 3 participants excluded by the attention checks" in report
        assert int(_table(report, "### Human guesses against the model observers")[0]["n"]) == n
    with sqlite3.connect(path) as con:  # one excluded: the report says so in the singular
        con.execute(f"update participants set status = 'completed' where id in ({','.join('?' * 2)})", ids[1:])
    proc = subprocess.run([sys.executable, "-m", "cli.main", "analyze", "--db", url, "--out", str(out),
                           "--study", "judge"], cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "24 answers about the goal from 1 participant excluded by the attention checks are left out" in (
        out / "report.md").read_text()


def test_analyze_refuses_a_missing_database_and_creates_nothing(tmp_path):
    missing = tmp_path / "typo" / "legibility.sqlite"
    proc = subprocess.run([sys.executable, "-m", "cli.main", "analyze", "--db", f"sqlite:///{missing}",
                           "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "no database at" in proc.stderr and str(missing) in proc.stderr
    assert not missing.exists() and not missing.parent.exists() and not (tmp_path / "out").exists()
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    proc = subprocess.run([sys.executable, "-m", "cli.main", "analyze", "--db", f"sqlite:///{empty}",
                           "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "not a study database" in proc.stderr


@pytest.mark.parametrize("command", ["analyze", "export"])
def test_a_mistyped_database_is_one_line_and_creates_nothing(tmp_path, command):
    missing = tmp_path / "typo" / "legibility.sqlite"
    extra = ["--study", "s"] if command == "export" else []
    for url, message in [(f"sqlite:///{missing}", "no database at"), ("not a url", "is not a database URL")]:
        proc = subprocess.run([sys.executable, "-m", "cli.main", command, "--db", url, *extra,
                               "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True)  # fmt: skip
        assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and message in proc.stderr
    assert not missing.parent.exists() and not (tmp_path / "out").exists()
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    proc = subprocess.run([sys.executable, "-m", "cli.main", command, "--db", f"sqlite:///{empty}", *extra,
                           "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "not a study database" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_statistics_agree_with_scipy_on_the_same_arrays(p_database):
    learning = load_study(p_database, "learn")
    outcomes = learning_outcomes(learning.trajectories).set_index("condition")
    t = learning.trajectories
    base = t[(t["condition"] == "Q-L") & t["reached"]]["legibility"].to_numpy()
    for condition in ("human", "Q-OBS-P"):
        x = t[(t["condition"] == condition) & t["reached"]]["legibility"].to_numpy()
        if len(x) and len(base):
            ref = stats.mannwhitneyu(x, base, alternative="two-sided")
            assert outcomes.loc[condition, "u_statistic"] == ref.statistic
            assert outcomes.loc[condition, "p_value"] == pytest.approx(ref.pvalue, rel=1e-10)
    legib = trajectory_legibility(load_study(p_database, "judge"))
    rho = spearman(legib["human_legibility"].to_numpy(), legib["model_legibility"].to_numpy())
    ref = stats.spearmanr(legib["human_legibility"], legib["model_legibility"])
    assert rho.rho == pytest.approx(ref.statistic) and rho.p_value == pytest.approx(ref.pvalue)
    assert rho.ci[0] <= rho.rho <= rho.ci[1]
    assert rho.rho > 0.5  # bots read trajectories the way the model does


def _table(report: str, heading: str) -> list[dict[str, str]]:
    lines = report.split(heading, 1)[1].splitlines()
    rows = [line for line in lines if line.startswith("|")]
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    block = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        block.append([c.strip() for c in line.strip("|").split("|")])
    assert rows
    header, body = block[0], block[2:]
    return [dict(zip(header, row, strict=True)) for row in body]


def test_report_numbers_equal_the_functions(p_database, tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run(
        [sys.executable, "-m", "cli.main", "analyze", "--db", p_database, "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # stderr piped: no progress bar
    assert json.loads(proc.stdout)["studies"] == ["judge", "learn"]
    report = (out / "report.md").read_text()
    for figure in (
        "judge-calibration.png",
        "judge-residuals.png",
        "judge-human-vs-model.png",
        "learn-legibility.png",
        "learn-learning-curves.png",
    ):
        assert (out / figure).read_bytes()[:4] == b"\x89PNG"
        assert b"<svg" in (out / figure.replace(".png", ".svg")).read_bytes()[:2000]
        assert f"({figure})" in report
    models = compare_models(load_study(p_database, "judge").guesses)
    # report.md: a compact table at 3 significant digits; the CSV beside it: every column, every digit
    table = _table(report.split("## judge")[1], "### Human guesses against the model observers")
    assert len(table[0]) <= 8 and "(judge-models.csv)" in report
    full = pd.read_csv(out / "judge-models.csv", keep_default_na=False, na_values=[""])
    assert list(full.columns) == list(COMPARISON_COLUMNS)
    for row, csv_row, (_, expected) in zip(table, full.itertuples(index=False), models.iterrows(), strict=True):
        assert row["model"] == csv_row.model == expected["model"]
        assert float(row["gof_p_bootstrap"]) == pytest.approx(expected["gof_p_bootstrap"], rel=5e-3)
        assert row["rationality (95 % CI)"].startswith(f"{expected['rationality']:.3g} [")
        for column in (
            "rationality",
            "rationality_low",
            "rationality_high",
            "log_likelihood",
            "aic",
            "brier",
            "deviance",
            "gof_p",
            "gof_p_bootstrap",
        ):
            assert getattr(csv_row, column) == pytest.approx(expected[column], rel=1e-12)
    outcomes = learning_outcomes(load_study(p_database, "learn").trajectories)
    table = _table(report.split("## learn")[1], "### Learning outcomes")
    assert len(table[0]) <= 8
    full = pd.read_csv(out / "learn-outcomes.csv")
    assert list(full.columns) == list(OUTCOME_COLUMNS)
    for row, csv_row, (_, expected) in zip(table, full.itertuples(index=False), outcomes.iterrows(), strict=True):
        assert row["condition"] == expected["condition"] and int(row["successes"]) == expected["successes"]
        # the form each condition learnt with, as stored (a study naming none: its observer's best measured)
        form = {"human": "cost", "Q-OBS-P": "policy", "Q-L": "paper"}[expected["condition"]]
        assert row["shaping"] == expected["shaping"] == csv_row.shaping == form
        if np.isfinite(expected["mean_legibility"]):
            assert float(row["mean_legibility"]) == pytest.approx(expected["mean_legibility"], rel=5e-3)
            assert csv_row.mean_legibility == pytest.approx(expected["mean_legibility"], rel=1e-12)
    unknown = subprocess.run([sys.executable, "-m", "cli.main", "analyze", "--db", p_database, "--out", str(out),
                              "--study", "nope"], cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert unknown.returncode == 2 and "nope" in unknown.stderr


def test_analyze_on_a_terminal_shows_bars_over_the_studies_and_figures(p_database, tmp_path):
    code, stdout, terminal = run_on_terminal(
        [sys.executable, "-m", "cli.main", "analyze", "--db", p_database, "--out", str(tmp_path), "--study", "judge"],
        cwd=ROOT,
    )  # fmt: skip
    assert code == 0, terminal
    assert "studies: 100%" in terminal and "1/1" in terminal
    assert "judge-calibration" in terminal  # the figure bar names the figure it draws
    assert "%|" not in stdout and json.loads(stdout)["studies"] == ["judge"]


@pytest.mark.parametrize("name", ["paper_reproduction", "human_vs_model"])
def test_notebooks_run_top_to_bottom(p_database, name, monkeypatch):
    path = ROOT / "analysis" / "notebooks" / f"{name}.ipynb"
    notebook = nbformat.read(path, as_version=4)
    assert all(not cell.get("outputs") for cell in notebook.cells if cell.cell_type == "code"), (
        "commit without outputs"
    )
    monkeypatch.setenv("LEGIBILITY_ANALYSIS_DB", p_database)
    monkeypatch.setenv("LEGIBILITY_ANALYSIS_JUDGEMENT", "judge")
    monkeypatch.setenv("LEGIBILITY_ANALYSIS_LEARNING", "learn")
    monkeypatch.setenv("LEGIBILITY_NOTEBOOK_SESSIONS", "20")
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    started = time.monotonic()
    NotebookClient(
        notebook, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}
    ).execute()
    assert time.monotonic() - started < 60
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= (2 if name == "paper_reproduction" else 4)  # every figure is shown
    if name == "paper_reproduction":
        assert any("0.388" in str(o.get("data", {}).get("text/plain", "")) for o in outputs)
    else:
        assert any("Q-OBS-P" in str(o.get("data", {}).get("text/plain", "")) for o in outputs)


def test_the_notebook_without_a_database_says_so_and_creates_nothing(tmp_path, monkeypatch):
    from nbclient.exceptions import CellExecutionError

    notebook = nbformat.read(ROOT / "analysis" / "notebooks" / "human_vs_model.ipynb", as_version=4)
    missing = tmp_path / "data" / "legibility.sqlite"
    monkeypatch.setenv("LEGIBILITY_ANALYSIS_DB", f"sqlite:///{missing}")
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with pytest.raises(CellExecutionError) as error:
        NotebookClient(notebook, timeout=120, kernel_name="python3",
                       resources={"metadata": {"path": str(tmp_path)}}).execute()  # fmt: skip
    assert "MissingDatabase" in str(error.value) and "no database at" in str(error.value)
    assert not missing.parent.exists()


def test_analyze_reads_a_study_from_its_export_as_from_the_database(p_database, tmp_path):
    """A researcher downloads the dashboard's zips (or runs `legibility export`) and analyses them
    elsewhere: the report and its tables are the database's, number for number."""
    import shutil

    import httpx

    from tests.factories import ADMIN, run_cli
    from tests.servers import Server, free_port

    path = tmp_path / "copy.sqlite"
    shutil.copy(p_database.removeprefix("sqlite:///"), path)
    url = f"sqlite:///{path}"
    server = Server(url, free_port())
    server.start()
    try:
        for slug in ("judge", "learn"):  # the dashboard's download
            answer = httpx.get(f"{server.base}/api/v1/admin/studies/{slug}/export", headers=ADMIN, timeout=60)
            assert answer.status_code == 200 and answer.headers["content-type"] == "application/zip"
            (tmp_path / f"{slug}.zip").write_bytes(answer.content)
    finally:
        server.stop()
    run_cli("analyze", "--db", url, "--out", str(tmp_path / "from-db"))
    proc = run_cli("analyze", "--export", str(tmp_path / "judge.zip"), str(tmp_path / "learn.zip"),
                   "--out", str(tmp_path / "from-zips"))  # fmt: skip
    assert json.loads(proc.stdout)["studies"] == ["judge", "learn"]
    run_cli("export", "--db", url, "--study", "judge", "--out", str(tmp_path / "judge-folder"))
    run_cli("analyze", "--db", url, "--study", "judge", "--out", str(tmp_path / "judge-db"))
    run_cli("analyze", "--export", str(tmp_path / "judge-folder"), "--out", str(tmp_path / "judge-from-folder"))
    for db_out, export_out in (("from-db", "from-zips"), ("judge-db", "judge-from-folder")):
        expected = sorted(p.name for p in (tmp_path / db_out).iterdir() if p.suffix in (".md", ".csv"))
        got = sorted(p.name for p in (tmp_path / export_out).iterdir() if p.suffix in (".md", ".csv"))
        assert got == expected and "report.md" in got and len(got) >= 4
        for name in got:
            assert (tmp_path / export_out / name).read_text() == (tmp_path / db_out / name).read_text(), name
    report = (tmp_path / "from-zips" / "report.md").read_text()
    assert "## judge (judgement)" in report and "## learn (learning)" in report


def test_analyze_refuses_what_is_not_an_export_and_writes_nothing(tmp_path):
    import zipfile

    from tests.factories import run_cli

    not_export = tmp_path / "photos.zip"
    with zipfile.ZipFile(not_export, "w") as archive:
        archive.writestr("a.txt", "hello")
    cases = [
        ([str(tmp_path / "missing.zip")], "missing.zip: no such file or folder"),
        ([str(not_export)], "photos.zip: no study.json (a study's export has study.json and a CSV per table)"),
        ([str(tmp_path / "notes.txt")], "notes.txt: neither a zip nor a folder of a study's export"),
    ]
    (tmp_path / "notes.txt").write_text("not a zip")
    for paths, message in cases:
        proc = run_cli("analyze", "--export", *paths, "--out", str(tmp_path / "out"), check=False)
        assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert not (tmp_path / "out").exists()
    proc = run_cli("analyze", "--export", str(not_export), "--db", "sqlite:///x.sqlite", "--out", str(tmp_path / "o"),
                   check=False)  # fmt: skip
    assert proc.returncode == 2 and "--export: reads its studies from the exports; leave out --db" in proc.stderr


def test_spearman_of_a_constant_side_is_undefined_and_says_why_without_a_warning():
    import warnings

    from analysis.report import spearman_line

    legib = pd.DataFrame({"human_legibility": [1.0, 1.0, 1.0, 1.0], "model_legibility": [0.2, 0.5, 0.4, 0.9]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scipy's ConstantInputWarning would fail here
        rho = spearman(legib["human_legibility"].to_numpy(), legib["model_legibility"].to_numpy())
    assert np.isnan(rho.rho) and np.isnan(rho.p_value) and rho.n == 4
    assert spearman_line(rho, legib) == (
        "Spearman rho (human vs model lambda): undefined, because people's lambda is the same for every trajectory.")
    two = spearman(np.array([0.1, 0.2]), np.array([0.3, 0.1]))
    assert spearman_line(two, legib.head(2)) == (
        "Spearman rho (human vs model lambda): undefined, because it needs at least 3 trajectories, and there are 2.")
    varied = legib.assign(human_legibility=[0.1, 0.4, 0.3, 0.8])
    rho = spearman(varied["human_legibility"].to_numpy(), varied["model_legibility"].to_numpy())
    assert rho.rho == pytest.approx(stats.spearmanr(varied["human_legibility"], varied["model_legibility"]).statistic)
    assert spearman_line(rho, varied).startswith("Spearman rho (human vs model lambda) = 1, p = ")
