"""What an event data recorder window's upload does to the live records on the GPRS link.

Two drives of `drive_s` over the LEON-G100 emulator's shaped link (27 kbit/s up, 0.5-1 s
round trip; bench/uplink_rig.py), records at 1 Hz offered live, a real broker: the first
with the records only, the second with a default window (5 s at 240 Hz before the trigger,
5 s at the sensor's 819.2 Hz after it, as the daemon records it; frozen by the real
EdrRecorder over the ADIS16405 emulator's blocks) waiting to go at the start. For each:
the live records' latency (p50, p95, max: stored to arrival at a subscriber), lost and
duplicated records; for the second, when the summary and the last chunk were acknowledged
(s from the start), the window's bytes and the link's share they took.
"""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import Any

from gyrogate.bench.edr import RATE_HZ, resting_stretches
from gyrogate.bench.mqtt_broker import run_broker
from gyrogate.bench.uplink import UP_BPS, PhasedClock
from gyrogate.bench.uplink_rig import drive, latency_percentiles
from gyrogate.storage import BlockStore
from gyrogate.storage.edr import FULL_RATE_HZ, EdrRecorder, EdrSettings, EdrStore
from gyrogate.storage.edr_upload import EdrUploadQueue
from gyrogate.uplink.settings import MqttSettings, UplinkSettings


def frozen_window(path: Path, settings: EdrSettings | None = None) -> tuple[EdrStore, int]:
    """A recorder file at `path` with one complete window made by the real EdrRecorder over
    the emulator's blocks at rest (a trigger forced in the block after the ring is full),
    polled at 240 Hz up to the trigger's block and at FULL_RATE_HZ after it."""
    settings = settings or EdrSettings()
    store = EdrStore.open(path, settings)
    made: list[int] = []
    rec = EdrRecorder(
        store,
        settings,
        300,
        ["+x", "+y", "+z"],
        lambda fn, *a: fn(*a),
        on_pre_committed=made.append,
    )
    pre_blocks = int(settings.pre_s * RATE_HZ / 40) + 2
    post_blocks = int(settings.post_s * FULL_RATE_HZ / 40) + 3
    blocks = resting_stretches([(pre_blocks + 1, RATE_HZ), (post_blocks, FULL_RATE_HZ)])
    for n, b in enumerate(blocks):
        trigger = (float(b.t_unix_s[5]), 6.0) if n == pre_blocks else None
        rec.add_block(b.words, b.t_unix_s, trigger)
    return store, made[0]


def run_edr_uplink_bench(*, drive_s: float = 240.0, seed: int = 1, progress=None) -> dict:
    out: dict[str, Any] = {"bench": "edr_uplink", "drive_s": drive_s, "up_bps": UP_BPS}
    with run_broker() as broker, tempfile.TemporaryDirectory(prefix="gyrogate-bench-") as tmp:
        out["broker"] = broker.kind
        for case in ("records", "records_and_window"):
            if progress:
                progress(f"{case}: {drive_s:g} s over the shaped link ({broker.kind})")
            d = Path(tmp) / case
            d.mkdir()
            out[case] = _drive(broker, d, drive_s, seed, case == "records_and_window", out)
    return out


def _drive(broker: Any, d: Path, drive_s: float, seed: int, window: bool, out: dict) -> dict:
    settings = UplinkSettings(mqtt=MqttSettings(host="localhost", port=broker.port))
    edr_store = upload = None
    marks: dict[str, float] = {}
    chunks = 0
    if window:
        edr_store, edr_id = frozen_window(d / "gw.db.edr.sqlite")
        upload = EdrUploadQueue.open(edr_store)
        blocks = edr_store.block_count(edr_id)
        chunks = -(-blocks // upload.blocks_per_chunk)
        out["window"] = {
            "blocks": blocks,
            "chunks": chunks,
            "raw_bytes": edr_store.window(edr_id).bytes,
        }

    async def during(emu: Any, service: Any, t_s: float) -> None:
        st = service.pump.stats
        if st.edr_summaries_acked and "summary_acked_s" not in marks:
            marks["summary_acked_s"] = t_s
        if window and "window_acked_s" not in marks and st.edr_chunks_acked >= chunks:
            marks["window_acked_s"] = t_s
            marks["edr_bytes"] = st.edr_bytes_sent
            marks["record_bytes"] = st.payload_bytes_sent

    with BlockStore.open(d / "gw.db") as store:
        result = asyncio.run(
            drive(
                store,
                broker.host,
                broker.port,
                drive_s=drive_s,
                emulator_kwargs={"seed": seed, "up_bps": UP_BPS},
                clock=PhasedClock(1.0),
                settings=settings,
                during=during,
                edr=upload,
                drain_timeout_s=120.0,
            )
        )
    if upload is not None and edr_store is not None:
        upload.close()
        edr_store.close()
    first = min(result.arrival_s.values(), default=0.0)
    lat = [
        result.arrival_s[s] - result.created_s[s]
        for s in result.produced
        if s in result.arrival_s and result.created_s[s] >= first
    ]
    p50, p95 = latency_percentiles(lat)
    return {
        "records": len(result.produced),
        "lost": len(result.lost),
        "duplicates": result.duplicates,
        "latency_p50_s": round(p50, 3),
        "latency_p95_s": round(p95, 3),
        "latency_max_s": round(max(lat, default=float("nan")), 3),
        **{k: round(v, 1) for k, v in marks.items()},
    }


def format_report(r: dict) -> str:
    lines = [f"EDR upload over {r['up_bps'] / 1000:g} kbit/s, {r['drive_s']:g} s, 1 Hz records:"]
    for case in ("records", "records_and_window"):
        c = r[case]
        lines.append(
            f"  {case}: {c['records']} records, lost {c['lost']}, duplicates {c['duplicates']},"
            f" live latency p50 {c['latency_p50_s']} s, p95 {c['latency_p95_s']} s,"
            f" max {c['latency_max_s']} s"
        )
    c, w = r["records_and_window"], r.get("window", {})
    lines.append(
        f"  window: {w.get('blocks')} blocks, {w.get('chunks')} chunks; summary acknowledged at"
        f" {c.get('summary_acked_s')} s, the last chunk at {c.get('window_acked_s')} s"
    )
    return "\n".join(lines)
