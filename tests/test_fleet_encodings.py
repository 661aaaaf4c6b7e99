"""EncodingLog: noting a vehicle's encoding costs no statement (the MQTT worker notes it on
paho's thread for every message, and a worker's first minute hears every vehicle for the
first time); one flush writes every change noted since the last, in one statement."""

from __future__ import annotations

from sqlalchemy import event, select

from gyrogate.fleet.db import FleetDB
from gyrogate.fleet.wire_decode import EncodingLog, vehicle_encodings


def test_seen_notes_without_io_and_one_flush_writes_them_all(tmp_path):
    db = FleetDB.open(str(tmp_path / "fleet.db"))
    log = EncodingLog(db)
    statements: list[str] = []
    event.listen(db.engine, "before_cursor_execute", lambda *a: statements.append(a[2]))
    for i in range(2000):
        log.seen(f"car-{i:04d}", "cbor")
    log.seen("car-0007", "json")  # changed before the flush: the newest wins
    assert statements == []
    log.flush()
    writes = [s for s in statements if s.lstrip().upper().startswith("INSERT")]  # not DDL
    assert len(writes) == 1
    with db.engine.connect() as conn:
        q = select(vehicle_encodings.c.vehicle, vehicle_encodings.c.encoding)
        rows = {vehicle: encoding for vehicle, encoding in conn.execute(q)}
    assert len(rows) == 2000 and rows["car-0007"] == "json" and rows["car-0001"] == "cbor"
    statements.clear()
    log.seen("car-0001", "cbor")  # known: nothing to write
    log.flush()
    assert statements == []
    db.close()
