from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from server.db import make_engine
from server.migrate import downgrade, upgrade
from server.models import Base


def test_upgrade_to_head_matches_the_models_and_downgrades_to_empty(database_url):
    # the fixture has upgraded an empty database to head already
    engine = make_engine(database_url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    assert diff == [], f"the models and the migrations disagree: {diff}"
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    engine.dispose()
    downgrade(database_url, "base")
    engine = make_engine(database_url)
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    engine.dispose()
    upgrade(database_url)  # and up again
    engine = make_engine(database_url)
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_sqlite_connections_use_wal_and_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'x.sqlite'}")
    with engine.connect() as conn:
        pragmas = {name: conn.exec_driver_sql(f"PRAGMA {name}").scalar() for name in
                   ("journal_mode", "synchronous", "busy_timeout", "foreign_keys")}  # fmt: skip
    assert pragmas == {"journal_mode": "wal", "synchronous": 1, "busy_timeout": 30000, "foreign_keys": 1}
    engine.dispose()


def test_sqlite_checkpoint_runs_outside_a_transaction(tmp_path):
    from server.db import Database

    url = f"sqlite:///{tmp_path / 'c.sqlite'}"
    upgrade(url)
    db = Database(url)
    with db.transaction() as session:
        session.execute(text("CREATE TABLE t (x INTEGER)"))
        session.execute(text("INSERT INTO t VALUES (1)"))
    db.checkpoint()  # would raise "database table is locked" inside BEGIN IMMEDIATE
    with db.transaction() as session:  # and the data is all there
        assert session.execute(text("SELECT count(*) FROM t")).scalar() == 1
    db.dispose()


def _old_judgement_study(conn, fields: str) -> None:
    """Study 1 ("old"), an active judgement study whose config has ``fields`` (JSON members) beside
    its kind and slug, as a raw row: the models describe the schema at head, not at the revision a
    test has downgraded to."""
    conn.execute(text(
        "INSERT INTO studies (id, slug, kind, config, status, pilot, completion_code, created_at) "
        "VALUES (1, 'old', 'judgement', :config, 'active', false, 'C', CURRENT_TIMESTAMP)"),
        {"config": f'{{"kind": "judgement", "slug": "old", {fields}}}'})  # fmt: skip


def test_tokens_handed_out_before_0003_keep_working(database_url):
    """0003 moves each participant's token into participant_tokens (and back on downgrade)."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.participants.identity import hash_token
    from server.settings import Settings

    downgrade(database_url, "0002")
    engine = make_engine(database_url)
    with engine.begin() as conn:
        _old_judgement_study(conn, '"trajectories": [{"path": [[8, 4], [7, 4]]}]')
        conn.execute(text(
            "INSERT INTO participants (id, public_id, study_id, token_hash, status, pilot, goal_order, palette, "
            "receipt, consented_at, practice_done, tasks_done, attention_done, attention_failed, "
            "questionnaire_done) VALUES (1, 'p1', 1, :hash, 'active', false, '[0, 1]', '[\"#000\", \"#fff\"]', "
            "'R1', CURRENT_TIMESTAMP, 0, 0, 0, 0, false)"), {"hash": hash_token("old-token")})
        conn.execute(text(
            "INSERT INTO identities (participant_id, study_id, external_id, created_at) "
            "VALUES (1, 1, 'PID', CURRENT_TIMESTAMP)"))  # fmt: skip
    engine.dispose()
    upgrade(database_url)
    settings = Settings(database_url=database_url, admin_token="t" * 20, background_worker=False)
    with TestClient(create_app(settings)) as client:
        state = client.get("/api/v1/participant/task", headers={"Authorization": "Bearer old-token"})
        assert state.status_code == 200, state.text
    downgrade(database_url, "0002")
    engine = make_engine(database_url)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT token_hash FROM participants")).scalar_one() == hash_token("old-token")
        # rebuilding the participants table (SQLite) deleted nothing that refers to it
        assert conn.execute(text("SELECT external_id FROM identities")).scalar_one() == "PID"
    engine.dispose()


def test_participants_stored_before_0015_name_the_set_of_goals_they_were_shown(database_url):
    """0015 fills each participant's goal_set from their (shuffled) goal order: the set the
    choice of judgement snippets balances prefixes within."""
    downgrade(database_url, "0014")
    engine = make_engine(database_url)
    with engine.begin() as conn:
        _old_judgement_study(
            conn, '"environment": "env2", "shown_goals": [[0, 1], [0, 1, 2]], "trajectories": [{"path": [[8, 4], [7, 4]]}]'
        )
        for pid, order in ((1, "[1, 0]"), (2, "[2, 0, 1]")):
            conn.execute(text(
                "INSERT INTO participants (id, public_id, study_id, status, pilot, goal_order, palette, receipt, "
                "consented_at, practice_done, tasks_done, attention_done, attention_failed, questionnaire_done) "
                "VALUES (:id, :public, 1, 'active', false, :order, '[]', :receipt, CURRENT_TIMESTAMP, 0, 0, 0, 0, false)"),
                {"id": pid, "public": f"p{pid}", "order": order, "receipt": f"R{pid}"})  # fmt: skip
    engine.dispose()
    upgrade(database_url)
    engine = make_engine(database_url)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT goal_set FROM participants ORDER BY id")).scalars().all() == ["0,1", "0,1,2"]
    engine.dispose()
    downgrade(database_url, "0014")
    engine = make_engine(database_url)
    assert "goal_set" not in {c["name"] for c in inspect(engine).get_columns("participants")}
    engine.dispose()
