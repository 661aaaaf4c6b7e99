"""Versioned schema: an older card's database opens in a newer gyrogate, data intact."""

import sqlite3

import numpy as np
import pytest
from sqlalchemy import text

from gyrogate.storage import BlockStore, SchemaTooNewError, encode_block, make_engine, migrate
from gyrogate.storage.migrations import HEAD, STEPS, Step, current_version, schema_differences


def _v1_card(path) -> tuple[np.ndarray, np.ndarray]:
    """A database as a version-1 gyrogate left it: two blocks, a record waiting in the outbox."""
    engine = make_engine(path)
    assert migrate(engine, target=1) == (0, 1)
    engine.dispose()
    words = np.arange(480, dtype=np.uint16).reshape(40, 12)
    t = 1.765e9 + np.arange(40) / 240.0
    enc = encode_block(words, t)
    con = sqlite3.connect(path)
    for seq in (1, 2):
        con.execute(
            "INSERT INTO blocks (seq, t_first_s, t_last_s, n_frames, words, t_s, crc32)"
            " VALUES (?, ?, ?, ?, ?, ?, ?)",
            (seq, enc.t_first_s, enc.t_last_s, 40, enc.words, enc.t_s, enc.crc32),
        )
    con.execute(
        "INSERT INTO headings (vehicle, seq, v, t_s, heading_deg, mag_ok, gps_ok, method)"
        " VALUES ('car-001', 7, 1, 1765000000.0, 123.5, 1, 0, 'paper')"
    )
    con.execute(
        "INSERT INTO outbox (vehicle, seq, enqueued_s, attempts, parked)"
        " VALUES ('car-001', 7, 1765000000.0, 2, 0)"
    )
    con.commit()
    con.close()
    return words, t


def test_fresh_database_matches_schema_py(tmp_path):
    engine = make_engine(tmp_path / "new.db")
    assert migrate(engine) == (0, HEAD)
    with engine.connect() as conn:
        assert schema_differences(conn) == []
        versions = conn.execute(text("SELECT version FROM schema_version ORDER BY 1")).all()
    assert [v for (v,) in versions] == [s.version for s in STEPS]
    assert migrate(engine) == (HEAD, HEAD)  # idempotent
    engine.dispose()


def test_version_1_card_is_upgraded_with_its_data(tmp_path):
    db = tmp_path / "old.db"
    words, t = _v1_card(db)
    engine = make_engine(db)
    with engine.connect() as conn:
        assert current_version(conn) == 1
        assert schema_differences(conn) != []  # v1 lacks what v2 added
    engine.dispose()

    with BlockStore.open(db) as store:
        engine = store.engine
        with engine.connect() as conn:
            assert current_version(conn) == HEAD
            assert schema_differences(conn) == []
        blocks = list(store.iter_blocks())
        assert [b.seq for b in blocks] == [1, 2]
        assert np.array_equal(blocks[1].words, words) and blocks[1].t_s.tobytes() == t.tobytes()
        assert store.next_block_seq == 3
        (entry,) = store.outbox_peek()
        assert entry.key == ("car-001", 7) and entry.attempts == 2
        assert entry.record.heading_deg == 123.5 and entry.record.method == "paper"
        assert entry.last_error is None  # a v2 column, NULL for old rows
        assert store.outbox_attempted([entry], error="timeout") == 1
        assert store.outbox_peek()[0].last_error == "timeout"
        assert store.next_heading_seq("car-001") == 8
        assert store.integrity_check() == "ok"


def test_newer_database_is_refused_untouched(tmp_path):
    db = tmp_path / "future.db"
    with BlockStore.open(db) as store:
        store.append_block(np.zeros((40, 12), np.uint16), np.arange(40.0))
    con = sqlite3.connect(db)
    con.execute("INSERT INTO schema_version VALUES (99, 'from the future', 0)")
    con.commit()
    con.close()
    with pytest.raises(SchemaTooNewError, match="99"):
        BlockStore.open(db)
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM blocks").fetchone() == (1,)
    con.close()


def test_failed_step_leaves_the_previous_version(tmp_path):
    def broken(conn):
        conn.execute(text("CREATE TABLE half_done (x INTEGER)"))
        conn.execute(text("ALTER TABLE blocks ADD COLUMN flags INTEGER"))
        raise RuntimeError("power cut in the middle of a step")

    steps = (*STEPS, Step(HEAD + 1, "broken", broken))
    engine = make_engine(tmp_path / "g.db")
    migrate(engine)
    with pytest.raises(RuntimeError):
        migrate(engine, steps=steps)
    with engine.connect() as conn:
        assert current_version(conn) == HEAD
        assert schema_differences(conn) == []  # the DDL of the step was rolled back too
        tables = conn.execute(text("SELECT name FROM sqlite_master WHERE type='table'")).all()
    assert ("half_done",) not in tables
    engine.dispose()
