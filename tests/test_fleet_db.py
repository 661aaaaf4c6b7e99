"""The fleet database on SQLite (embedded) and the real PostgreSQL (127.0.0.1:5432/test)."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest

from gyrogate.fleet.db import FleetDB, VehicleExists, hash_token, is_permanent_error, vehicles

sys.path.insert(0, str(Path(__file__).parent))
from _fleet_records import pg_schema, pg_unavailable, valid_rows, wire

PG_WHY_NOT = pg_unavailable()
NOW = float(int(time.time()))  # whole seconds: the wire keeps milliseconds


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request, tmp_path):
    if request.param == "sqlite":
        fleet = FleetDB.open(str(tmp_path / "fleet.db"))
        yield fleet
        fleet.close()
        return
    if PG_WHY_NOT:
        pytest.skip(PG_WHY_NOT)
    from _fleet_records import PG_URL

    with pg_schema() as schema:
        fleet = FleetDB.open(PG_URL, pg_schema=schema)
        yield fleet
        fleet.close()


rows = valid_rows


def test_duplicates_are_ignored_and_counted(db):
    first = db.insert_rows(rows([wire(seq=i, t_s=NOW - 100 + i) for i in range(50)]))
    assert (first.inserted, first.duplicates) == (50, 0)
    again = db.insert_rows(rows([wire(seq=i, t_s=NOW - 100 + i) for i in range(40, 60)]))
    assert (again.inserted, again.duplicates) == (10, 10)
    assert db.count() == 60
    assert sorted(s for _, s, _ in db.stored_keys()) == list(range(60))


def test_a_large_batch_spans_several_statements(db):
    result = db.insert_rows(rows([wire(seq=i, t_s=NOW - 2000 + i) for i in range(1234)]))
    assert result.inserted == 1234 and db.count() == 1234


def test_latest_only_moves_forward(db):
    db.insert_rows(rows([wire(seq=10, t_s=NOW - 10, heading_deg=10.0)]))
    # An older record arriving late (another worker, a resend) does not replace it.
    db.insert_rows(rows([wire(seq=5, t_s=NOW - 50, heading_deg=5.0)]))
    state = db.latest("car-001")
    assert state["seq"] == 10 and state["heading_deg"] == 10.0
    db.insert_rows(rows([wire(seq=11, t_s=NOW - 9, heading_deg=11.0), wire(seq=9, t_s=NOW - 11)]))
    assert db.latest("car-001")["seq"] == 11
    assert db.latest("car-404") is None


def test_track_is_the_time_range_in_order(db):
    db.insert_rows(rows([wire(seq=i, t_s=NOW - 100 + i) for i in reversed(range(100))]))
    track = db.track("car-001", NOW - 50, NOW - 40)
    assert [r["seq"] for r in track] == list(range(50, 60))
    assert track[0] == wire(seq=50, t_s=NOW - 50)
    assert len(db.track("car-001", None, None)) == 100
    assert db.track("car-002", None, None) == []


def test_vehicles_lists_registered_and_heard(db):
    db.insert_rows(rows([wire(vehicle="car-b", seq=1, t_s=NOW)], "car-b"))
    db.add_vehicle("car-a")
    listed = {v["vehicle"]: v for v in db.vehicles()}
    assert set(listed) == {"car-a", "car-b"}
    assert listed["car-a"]["registered"] and listed["car-a"]["latest"] is None
    assert not listed["car-b"]["registered"] and listed["car-b"]["latest"]["seq"] == 1


def test_tokens_are_stored_hashed_and_checked(db):
    token = db.add_vehicle("car-001")
    vehicle, secret = token.rsplit(".", 1)
    assert vehicle == "car-001" and len(secret) >= 40
    assert db.verify_token(token) == "car-001"
    assert db.verify_token(token[:-1] + ("A" if token[-1] != "A" else "B")) is None
    assert db.verify_token("car-002." + secret) is None
    assert db.verify_token("nonsense") is None
    with db.engine.connect() as conn:
        row = conn.execute(vehicles.select()).one()
    assert secret not in (row.token_hash, row.token_salt)
    assert row.token_hash == hash_token(secret, row.token_salt)
    # Registering again is refused and keeps the token; a rotation replaces it.
    with pytest.raises(VehicleExists):
        db.add_vehicle("car-001")
    assert db.verify_token(token) == "car-001"
    new = db.add_vehicle("car-001", rotate=True)
    assert db.verify_token(new) == "car-001" and db.verify_token(token) is None
    with pytest.raises(ValueError):
        db.add_vehicle("bad/id")


def test_reject_counts_accumulate(db):
    db.add_reject_counts({("out_of_range", "car-001"): 3, ("bad_json", "?"): 1})
    db.add_reject_counts({("out_of_range", "car-001"): 2})
    assert db.reject_totals() == {"out_of_range": 5, "bad_json": 1}


def test_retention_deletes_by_age_and_keeps_latest(db):
    # Noon, and a cutoff at 06:00: PostgreSQL drops whole days, so the records lie a day
    # apart at noon and the cutoff falls in the morning of the first day kept.
    noon = NOW // 86400 * 86400 + 43200
    db.insert_rows(rows([wire(seq=i, t_s=noon - 86400 * (10 - i)) for i in range(10)]))
    assert db.retention(5.25 * 86400, now_s=noon) == 5
    assert sorted(s for _, s, _ in db.stored_keys()) == [5, 6, 7, 8, 9]
    assert db.latest("car-001")["seq"] == 9


def test_concurrent_writers_store_each_record_once(db):
    """Two writers (two workers) given overlapping records: every key once."""

    def write(offset):
        for start in range(0, 200, 20):
            db.insert_rows(
                rows(
                    [
                        wire(seq=i, t_s=NOW - 500 + i)
                        for i in range(start + offset, start + offset + 30)
                    ]
                )
            )

    threads = [threading.Thread(target=write, args=(k,)) for k in (0, 10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    keys = [s for _, s, _ in db.stored_keys()]
    assert sorted(keys) == list(range(0, 220))


def test_status_only_moves_forward_and_shows_in_vehicles(db):
    db.upsert_statuses([("car-001", True, NOW - 10)])
    db.upsert_statuses([("car-001", False, NOW - 20)])  # older: ignored
    assert [s["online"] for s in db.statuses_since(None)] == [True]
    db.upsert_statuses([("car-001", False, NOW - 5), ("car-001", True, NOW - 7)])
    (st,) = db.statuses_since(None)
    assert st["online"] is False and st["t"] == wire(t_s=NOW - 5)["t"]
    assert db.vehicles() == [
        {"vehicle": "car-001", "registered": False, "online": False, "latest": None}
    ]


def refuse_seq(db, seq: int) -> None:
    """A real constraint of the database that refuses one record for good."""
    with db.engine.begin() as conn:
        if db.dialect == "postgresql":
            conn.exec_driver_sql(
                f"ALTER TABLE headings ADD CONSTRAINT no_{seq} CHECK (seq <> {seq})"
            )
        else:
            conn.exec_driver_sql(
                f"CREATE TRIGGER no_{seq} BEFORE INSERT ON headings WHEN NEW.seq = {seq} "
                "BEGIN SELECT RAISE(ABORT, 'seq refused'); END"
            )


def test_store_isolates_what_the_database_refuses_for_good(db):
    refuse_seq(db, 13)
    good = rows([wire(seq=i, t_s=NOW - 100 + i) for i in range(40)])
    with pytest.raises(Exception) as raised:
        db.insert_rows(good)
    assert is_permanent_error(raised.value)
    assert db.count() == 0
    result = db.store(good, [("car-001", True, NOW)])
    assert (result.inserted, result.duplicates) == (39, 0)
    assert [(row["seq"], "Violation" in why or "Integrity" in why)
            for row, why in result.unstorable_rows] == [(13, True)]  # fmt: skip
    assert db.count() == 39 and db.statuses_since(None)[0]["online"] is True
    assert db.store(good).duplicates == 39


def test_transient_errors_are_not_permanent():
    from sqlalchemy import exc as sa_exc

    assert not is_permanent_error(OSError("connection refused"))
    assert not is_permanent_error(sa_exc.OperationalError("SELECT 1", {}, Exception("down")))
    assert is_permanent_error(sa_exc.DataError("INSERT", {}, Exception("too long")))
    assert is_permanent_error(OverflowError("Python int too large to convert to SQLite INTEGER"))
    # A bug in the code is no reason to drop what was sent as unstorable.
    assert not is_permanent_error(TypeError("unsupported operand"))


def test_registered_vehicles_without_token_cannot_post(db):
    db.register_vehicles(["car-a", "car-b"])
    db.register_vehicles(["car-a"])  # again: kept
    assert db.registered(["car-a", "car-b", "ghost-999"]) == {"car-a", "car-b"}
    assert db.verify_token("car-a.") is None and db.verify_token("car-a.anything") is None
    db.add_vehicle("car-c")
    assert db.registered(["car-c"]) == {"car-c"}
    with pytest.raises(ValueError):
        db.register_vehicles(["x" * 70])


def test_a_refused_token_is_remembered_and_not_hashed_again(db, monkeypatch):
    token = db.add_vehicle("car-001")
    wrong = token[:-3] + "xyz"
    calls = []
    import gyrogate.fleet.db as fleet_db

    real = fleet_db.hash_token
    monkeypatch.setattr(fleet_db, "hash_token", lambda s, salt: calls.append(1) or real(s, salt))
    for _ in range(5):
        assert db.verify_token(wrong) is None
    assert len(calls) == 1 and db.cached_token(wrong) is False
    assert db.verify_token(token) == "car-001" and len(calls) == 2
    assert db.cached_token(token) == "car-001"
    # An unknown vehicle costs no hash at all.
    assert db.verify_token("car-404." + "a" * 40) is None and len(calls) == 2


def test_claimed_sessions_report_the_ones_a_new_start_no_longer_uses(db):
    assert db.claim_sessions("g", "host-a", ["sd-0", "sd-1"]) == []
    assert db.claim_sessions("other", "host-a", ["x-0"]) == []
    assert db.claim_sessions("g", "host-a", ["sd-0", "sd-1"]) == []  # the same set again
    # Fewer workers, and a new host name (a new container): the old ids are still found.
    assert db.claim_sessions("g", "host-b", ["sd-0"]) == ["sd-1"]
    assert db.claim_sessions("g", "host-b", ["new-0"]) == ["sd-0", "sd-1"]
    db.forget_session("sd-1")
    db.forget_session("sd-0")
    assert db.claim_sessions("g", "host-b", ["new-0"]) == []
    assert db.claim_sessions("other", "host-a", []) == ["x-0"]


def test_ingested_at_is_the_stamp_given_and_joins_by_stamp_us(db):
    from gyrogate.fleet.db import stamp_us

    stamp_s = NOW + 0.123456
    db.store(rows([wire(seq=i, t_s=NOW - 10 + i) for i in range(3)]), now_s=stamp_s)
    stamps = {stamp_us(at) for _, _, at in db.stored_keys()}
    assert stamps == {stamp_us(stamp_s)}


def test_registered_ids_are_all_of_them_or_none_past_the_bound(db):
    from gyrogate.fleet.mqtt_ingest import VehicleRegistry

    db.register_vehicles(["car-a", "car-b", "car-c"])
    assert db.registered_ids(10) == {"car-a", "car-b", "car-c"}
    assert db.registered_ids(2) is None
    registry = VehicleRegistry(db)
    registry.preload()
    db.registered = None  # a lookup now would fail: preloaded ids need none
    assert registry.unknown({"car-a", "car-c"}) == set()


def test_nulls_edge_values_and_a_method_named_null_are_stored_exactly(db):
    recs = [
        wire(seq=1, t_s=NOW - 5, lat=None, lon=None, heading_deg=None, method="null",
             gyro_bias_dps=[None, 1e-7, -499.99999999], mag_ok=False),
        wire(seq=2, t_s=NOW - 4.25, speed_mps=0, cog_deg=359.99999999999994, pitch_deg=-90,
             roll_deg=180.0),
    ]  # fmt: skip
    db.insert_rows(rows(recs))
    stored = db.track("car-001", None, None)
    for got, sent in zip(stored, recs, strict=True):
        for key in ("lat", "lon", "heading_deg", "method", "gyro_bias_dps", "mag_ok", "t"):
            assert got[key] == sent[key], key
        assert got["cog_deg"] == sent["cog_deg"] and got["speed_mps"] == float(sent["speed_mps"])
