"""A corrupt block in the car's EDR file (a bad card sector: its CRC-32 no longer matches)
goes as a marked gap: the chunk stays valid, the window completes on the fleet with the
block listed as missing and is acknowledged, the good blocks arrive bit for bit; the car
counts it, logs it once and shows it. And the fleet's retention of the EDR tables."""

from __future__ import annotations

import asyncio
import sqlite3

import cbor2
import pytest
import structlog
from fastapi.testclient import TestClient

from gyrogate.bench.uplink_rig import Subscriber
from gyrogate.cli import main
from gyrogate.edr_wire import EdrWireError, chunk_message, parse_message
from gyrogate.fleet.app import create_app
from gyrogate.fleet.edr import EdrFleetStore
from gyrogate.fleet.service import retention_pass
from gyrogate.storage import BlockStore
from gyrogate.storage.edr import EdrStore
from gyrogate.storage.edr_upload import SUMMARY_PART, EdrUploadQueue
from gyrogate.uplink.service import UplinkService
from tests._broker import mqtt_broker  # noqa: F401
from tests._fleet_server import operator_headers
from tests.test_edr_upload import (
    AXES,
    _car_settings,
    _chunks,
    _fleet,
    _single_thread,
    _stop,
    _window,
)
from tests.test_fleet_db import db  # noqa: F401
from tests.test_uplink_mqtt import until

CORRUPT_N = 3  # a block in the middle of the second chunk (2 blocks a chunk)


def _corrupt(store, edr_id: int, n: int) -> None:
    """Flip bytes of one block's words in the file, as a bad sector would."""
    conn = sqlite3.connect(store.path)
    (words,) = conn.execute(
        "SELECT words FROM edr_block WHERE window_id=? AND n=?", (edr_id, n)
    ).fetchone()
    flipped = bytes([words[0] ^ 0xFF, words[1] ^ 0x55]) + bytes(words[2:])
    conn.execute("UPDATE edr_block SET words=? WHERE window_id=? AND n=?", (flipped, edr_id, n))
    conn.commit()
    conn.close()


def test_a_gap_is_a_version_2_chunk_and_only_there(tmp_path):
    store, edr_id = _window(tmp_path)
    raw = store.raw_blocks(edr_id, 0, 2)
    msg = chunk_message("car-001", edr_id, 0, 3, 300, AXES, [raw[0], (raw[1][0], "bad_crc")])
    assert cbor2.loads(msg)["v"] == 2
    got = parse_message(msg, "car-001")
    assert got["blocks"] == [raw[0]] and got["gaps"] == [(raw[1][0], "bad_crc")]
    clean = chunk_message("car-001", edr_id, 0, 3, 300, AXES, raw)
    assert cbor2.loads(clean)["v"] == 1 and parse_message(clean, "car-001")["gaps"] == []
    for obj, reason in (
        ({**cbor2.loads(msg), "v": 1}, "bad_block"),  # a gap needs version 2
        ({**cbor2.loads(msg), "blocks": [[0, "words lost"]]}, "bad_block"),
        ({**cbor2.loads(msg), "blocks": [list(raw[0]), [raw[0][0], "bad_crc"]]}, "bad_block"),
    ):
        with pytest.raises(EdrWireError) as err:
            parse_message(cbor2.dumps(obj), "car-001")
        assert err.value.reason == reason
    store.close()


def test_the_car_sends_a_corrupt_block_as_a_gap_counted_and_logged_once(tmp_path, capsys):
    store, edr_id = _window(tmp_path)
    _corrupt(store, edr_id, CORRUPT_N)
    upload = EdrUploadQueue.open(store)
    upload.accepted(*upload.next_message("car-001")[:2])  # the summary
    upload.accepted(*upload.next_message("car-001")[:2])  # chunk 0: clean
    with structlog.testing.capture_logs() as logs:
        for _ in range(2):  # chunk 1 built twice (a failed send): found, logged, once
            _, part, payload = upload.next_message("car-001")
            assert part == 1
    got = parse_message(payload, "car-001")
    assert got["gaps"] == [(CORRUPT_N, "bad_crc")]
    assert [b[0] for b in got["blocks"]] == [CORRUPT_N - 1]
    (line,) = [e for e in logs if e["event"] == "edr.block_corrupt"]
    assert line["edr_id"] == edr_id and line["block"] == CORRUPT_N and line["chunk"] == 1
    assert line["stored_crc32"] != line["actual_crc32"]
    assert upload.progress()["blocks_corrupt"] == 1
    assert upload.window_progress()[edr_id]["blocks_corrupt"] == 1
    upload.close()
    store.close()
    assert main(["edr", "list", "--db", str(store.path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "corrupt" in out[1]
    row = out[2].split()
    assert row[0] == str(edr_id) and row[-2] == "1", out


def test_a_window_with_a_corrupt_block_completes_and_is_acknowledged(
    tmp_path,
    mqtt_broker,  # noqa: F811
):
    if mqtt_broker.kind != "mosquitto":
        pytest.skip("needs mosquitto (MQTT v5: the fleet's retained command)")
    vehicle = "car-103"
    store, edr_id = _window(tmp_path)
    _corrupt(store, edr_id, CORRUPT_N)
    upload = EdrUploadQueue.open(store)
    outbox = BlockStore.open(tmp_path / "gyrogate.db")
    fleet, fleet_settings, worker = _fleet(tmp_path, mqtt_broker, vehicle, "edr3")
    sub = Subscriber(mqtt_broker.host, mqtt_broker.port, topic=f"gyrogate/v1/{vehicle}/edr")
    pool, in_storage = _single_thread()

    async def main_():
        async with UplinkService(
            outbox, _car_settings(mqtt_broker), vehicle, edr=upload, in_storage=in_storage
        ) as up:
            acked = await until(lambda: up.publisher.commands.edr_acks == 1, 60.0)
            assert acked, (up.pump.status(), worker.stats)
            assert await until(lambda: up.pump.status()["edr"].get("blocks_corrupt") == 1, 30.0)
            return up.pump.status()

    try:
        pump = asyncio.run(main_())
    finally:
        _stop(sub, worker, pool)
    assert store.window(edr_id).acknowledged
    assert pump["edr"]["blocks_corrupt"] == 1
    chunks = _chunks(store, edr_id)
    assert pump["edr"]["chunks_acked"] == chunks and pump["edr"]["summaries_acked"] == 1
    # no part was refused: the window went up once
    versions = [cbor2.loads(p)["v"] for _, _, p in sub.messages]
    assert len(versions) == chunks + 1 and versions.count(2) == 1
    fleet_store = EdrFleetStore(fleet.engine)
    win = fleet_store.window(vehicle, edr_id)
    assert win["complete"] and win["chunks_stored"] == chunks
    assert win["blocks_missing"] == [CORRUPT_N] and win["ack_sent_unix_s"] is not None
    good = [b for b in store.raw_blocks(edr_id, 0, 10_000) if b[0] != CORRUPT_N]
    assert fleet_store.blocks(vehicle, edr_id) == good  # bit for bit
    with TestClient(create_app(fleet, fleet_settings), headers=operator_headers(fleet)) as c:
        (listed,) = c.get(f"/api/v1/vehicles/{vehicle}/edr").json()
        assert listed["blocks_missing"] == [CORRUPT_N] and listed["complete"]
    upload.close()
    store.close()
    outbox.close()
    fleet.close()


def test_fleet_retention_deletes_old_edr_windows_with_their_parts(
    tmp_path,
    db,  # noqa: F811
):
    """On SQLite and the real PostgreSQL: an old complete window, an old incomplete one, the
    chunks of one whose summary never came; a recent window stays."""
    store, edr_id = _window(tmp_path)
    _corrupt(store, edr_id, CORRUPT_N)
    upload = EdrUploadQueue.open(store)
    messages = []
    while (nxt := upload.next_message("car-001")) is not None:
        messages.append(parse_message(nxt[2], "car-001"))
        upload.accepted(edr_id, nxt[1])
    upload.close()
    t0 = store.window(edr_id).trigger_t_unix_s
    store.close()

    def as_window(vehicle, new_id, parts):
        return [{**m, "vehicle": vehicle, "edr_id": new_id} for m in parts]

    fleet = EdrFleetStore(db.engine)
    summary, chunks = messages[0], messages[1:]
    n_blocks = sum(len(c["blocks"]) for c in chunks)
    assert fleet.store(as_window("car-001", 1, messages)) == [("car-001", 1)]  # complete
    fleet.store(as_window("car-001", 2, [summary, chunks[0]]))  # incomplete
    fleet.store(as_window("car-002", 3, chunks[:2]))  # no summary
    fleet.store(as_window("car-002", 4, messages))  # the one to keep (recent, below)
    now = t0 + 10 * 86400.0
    with db.engine.begin() as conn:  # window 4 triggered a day before now
        from gyrogate.fleet.edr import fleet_edr_chunk, fleet_edr_window

        conn.execute(
            fleet_edr_window.update()
            .where(fleet_edr_window.c.edr_id == 4)
            .values(trigger_t_unix_s=now - 86400.0)
        )
        conn.execute(fleet_edr_chunk.update().values(received_unix_s=t0))
    got = fleet.retention(5 * 86400.0, now_s=now)
    two = len(chunks[0]["blocks"]) + sum(len(c["blocks"]) for c in chunks[:2])
    assert got == {
        "windows": 2,
        "chunks": len(chunks) + 1 + 2,
        "blocks": n_blocks + two,
        "gaps": 1 + 1,  # window 1's, and window 3's (its second chunk holds the gap)
    }
    assert fleet.window("car-001", 1) is None and fleet.window("car-001", 2) is None
    assert fleet.blocks("car-002", 3) == [] and fleet.blocks("car-001", 1) == []
    kept = fleet.window("car-002", 4)
    assert kept["complete"] and kept["blocks_missing"] == [CORRUPT_N]
    assert len(fleet.blocks("car-002", 4)) == n_blocks
    # the command's pass: records and EDR rows counted apart; nothing more is old
    assert retention_pass(db, 90.0, 5.0, now_s=now) == {
        "records": 0, "edr_windows": 0, "edr_chunks": 0, "edr_blocks": 0, "edr_gaps": 0
    }  # fmt: skip
    assert retention_pass(db, 0.0, 0.5, now_s=now)["edr_windows"] == 1


def test_an_interrupted_window_with_a_corrupt_block_still_has_a_summary_to_send(tmp_path):
    """A power loss cut the capture off (no summary kept) and a block then went bad: the
    summary is computed from the good blocks, names the bad one, and the upload goes on, so
    neither this window nor those behind it wait for ever."""
    store, edr_id = _window(tmp_path)
    frames = store.summary(edr_id)["window"]["frames"]
    n_frames = (
        sqlite3.connect(store.path)
        .execute("SELECT n_frames FROM edr_block WHERE window_id=? AND n=?", (edr_id, CORRUPT_N))
        .fetchone()[0]
    )
    path = store.path
    store.close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE edr_window SET state='capturing', summary=NULL WHERE id=?", (edr_id,))
    conn.commit()
    conn.close()
    store = EdrStore.open(path)
    assert store.window(edr_id).state == "interrupted"
    _corrupt(store, edr_id, CORRUPT_N)
    with pytest.raises(ValueError, match=f"block {CORRUPT_N}"):
        store.blocks(edr_id)  # the strict read (export) still says which block is bad
    summary = store.summary(edr_id)
    assert summary["blocks_missing"] == [CORRUPT_N]
    assert summary["window"]["frames"] == frames - n_frames
    upload = EdrUploadQueue.open(store)
    _, part, payload = upload.next_message("car-001")
    assert part == SUMMARY_PART
    assert parse_message(payload, "car-001")["summary"]["blocks_missing"] == [CORRUPT_N]
    upload.close()
    store.close()
