"""The export's codebook: one definition of every column, shipped in every export;
practice and attention snippets show the answers they got."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import zipfile

import pandas as pd

from server.export.codebook import CODEBOOK, CODEBOOK_COLUMNS, PAYMENTS
from server.export.service import PAYMENT_COLUMNS, TABLES
from tests.factories import ADMIN, ROOT, Participant, create, learning_config

# practice never names the target (the server refuses it: its shown answer would give the tasks away)
PRACTICE = [{"path": [[8, 4], [8, 3], [8, 2], [7, 2]], "goal": 1}, {"path": [[8, 4], [8, 3], [7, 3]], "goal": 1}]
ATTENTION = {"items": [{"path": [[8, 4], [7, 4], [7, 5], [6, 5], [6, 6], [5, 6]], "goal": 0}], "every": 1,
             "max_failures": 2}  # fmt: skip


def _study_with_known_answers(client) -> None:
    create(client, learning_config(practice=PRACTICE, attention_checks=ATTENTION, tasks_per_participant=3))
    for wrong in (False, True):
        p = Participant(client, "study")
        for _ in range(4):  # two practice items, a learning task, the attention check
            task = p.task()
            right = p.shown_index_of(task, [[2, 7], [2, 1]][task["task"].get("kind") == "practice"])
            assert p.answer(task, goal=(1 - right) if wrong else right).status_code == 200


def test_every_exported_column_is_in_the_codebook_in_order():
    assert {name: [c.name for c in columns] for name, columns in CODEBOOK.items()} == TABLES
    assert [c.name for c in PAYMENTS] == PAYMENT_COLUMNS
    for columns in (*CODEBOOK.values(), PAYMENTS):
        for c in columns:
            assert c.type in {"integer", "number", "boolean", "string", "date", "datetime", "json"} and c.description
    described = {(t, c.name): c.description for t, cols in CODEBOOK.items() for c in cols}
    assert "0-based" in described[("responses", "goal")] and "screen" in described[("responses", "shown_index")]
    assert "[row, col]" in described[("snippets", "cells")] and "row 0 at the top" in described[("snippets", "cells")]
    assert "known_answer" in described[("snippets", "status")]


def test_zip_and_json_exports_carry_the_codebook_and_known_answer_counts(app_client):
    _study_with_known_answers(app_client)
    data = app_client.get("/api/v1/admin/studies/study/export", headers=ADMIN)
    archive = zipfile.ZipFile(io.BytesIO(data.content))
    codebook = list(csv.DictReader(io.StringIO(archive.read("codebook.csv").decode())))
    assert tuple(codebook[0]) == CODEBOOK_COLUMNS
    for name in TABLES:  # the codebook lists each table's header, in order
        header = archive.read(f"{name}.csv").decode().splitlines()[0].split(",")
        assert header == [row["column"] for row in codebook if row["table"] == name]
    snippets = pd.read_csv(io.BytesIO(archive.read("snippets.csv")))
    responses = pd.read_csv(io.BytesIO(archive.read("responses.csv")))
    known = snippets[snippets["kind"].isin(["practice", "attention"])]
    assert len(known) == 3 and (known["status"] == "known_answer").all()
    for row in known.itertuples():
        answers = responses[responses["snippet"] == row.snippet]
        assert row.guesses == len(answers) == 2  # two participants answered every item
        assert row.target_guesses == int(answers["correct"].sum()) == 1  # one of them wrongly
    learning = snippets[snippets["kind"] == "learning"]
    assert set(learning["status"]) <= {"open", "resolved", "fallback"}
    exported = app_client.get("/api/v1/admin/studies/study/export?format=json", headers=ADMIN).json()
    assert [(r["table"], r["column"]) for r in exported["codebook"]] == [(r["table"], r["column"]) for r in codebook]


def test_cli_export_writes_the_codebook(tmp_path):
    from tests.servers import Server, free_port

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    server = Server(url, free_port())
    server.start()
    try:
        import httpx

        r = httpx.post(f"{server.base}/api/v1/admin/studies", json=learning_config(), headers=ADMIN, timeout=60)
        assert r.status_code == 201, r.text
    finally:
        server.stop()
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "cli.main", "export", "--db", url, "--study", "study", "--out",
                           str(out), "--payments"], cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert str(out / "codebook.csv") in json.loads(proc.stdout)["files"]
    codebook = pd.read_csv(out / "codebook.csv")
    assert set(codebook["table"]) == {*TABLES, "payments"}
    assert list(codebook.loc[codebook["table"] == "payments", "column"]) == PAYMENT_COLUMNS
