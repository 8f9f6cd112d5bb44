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
