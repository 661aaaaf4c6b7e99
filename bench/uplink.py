"""`gyrogate bench uplink`: store-and-forward over the emulated GPRS link with an outage.

The rig: a real mosquitto (amqtt without it) on 127.0.0.1, a BlockStore outbox on a
temporary SQLite file, the UplinkService with its production defaults over the LEON-G100
emulator on a pty (27 kbit/s up, 53.6 kbit/s down, 500-1000 ms round trip, 40-byte TCP/IP
header per segment and an ACK per segment), and a subscriber on the broker.

Timeline (simulated seconds, records at 1 Hz throughout, each offered live as stored):
  warm-up `warm_s` (live only) | outage `outage_s` (registration lost: no network, the
  records pile up in the outbox) | recovery `recovery_s` (live and backlog together).

Acceleration: the warm-up and the recovery run in real time, because every figure is
measured there (latency, drain, bytes). During the outage nothing crosses the link, so the
emulator's clock runs `outage_speed` times faster; what that changes is only how many
futile reconnection attempts the driver makes (its timers are in real seconds), and the
modem supervisor, MQTT client and pump cut their backoffs short when coverage comes back
(+CREG URC, modem online), so the recovery starts as it would after a real-time outage.

Figures: live latency is creation to arrival at the subscriber, over the records created
while the uplink was connected (warm-up after the first connection and not caught by the
outage, and recovery after the reconnection); the backlog
drain time runs from coverage returning to the arrival of the last record of the outage
(reconnection included); bytes per record are the emulator's uplink wire bytes (MQTT
payload + MQTT framing + TCP/IP headers + ACKs) over records delivered; the live share is the
uplink wire rate of the steady warm-up over the 27 kbit/s link.
"""

from __future__ import annotations

import asyncio
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from gyrogate.bench.mqtt_broker import run_broker
from gyrogate.bench.uplink_rig import drive, latency_percentiles
from gyrogate.storage import BlockStore
from gyrogate.uplink.settings import MqttSettings, UplinkSettings

UP_BPS = 27_000.0


class PhasedClock:
    """Simulated time whose speed can change while it runs (continuous, never backwards)."""

    def __init__(self, speed: float = 1.0) -> None:
        self._lock = threading.Lock()
        self._base_sim = 0.0
        self._base_wall = time.monotonic()
        self.speed = speed

    def now_s(self) -> float:
        with self._lock:
            return self._base_sim + (time.monotonic() - self._base_wall) * self.speed

    def set_speed(self, speed: float) -> None:
        with self._lock:
            now = time.monotonic()
            self._base_sim += (now - self._base_wall) * self.speed
            self._base_wall = now
            self.speed = speed

    def sleep_until(self, t_s: float) -> None:
        while True:
            delay = t_s - self.now_s()
            if delay <= 0:
                return
            time.sleep(min(delay / self.speed, 0.05))


def run_uplink_bench(
    *,
    warm_s: float = 90.0,
    outage_s: float = 600.0,
    recovery_s: float = 200.0,
    outage_speed: float = 20.0,
    seed: int = 1,
    progress=None,
) -> dict[str, Any]:
    clock = PhasedClock(1.0)
    marks: dict[str, float] = {}
    up_bytes_at: dict[str, int] = {}
    outage_end = warm_s + outage_s

    async def during(emu, service, t_s: float) -> None:
        if "warm_from" not in marks and t_s >= 10.0:
            marks["warm_from"] = clock.now_s()
            up_bytes_at["warm_from"] = emu.stats.up_wire_bytes
        if "outage" not in marks and t_s >= warm_s:
            marks["outage"] = clock.now_s()
            up_bytes_at["outage"] = emu.stats.up_wire_bytes
            emu.inject("registration_lost", outage_s)
            clock.set_speed(outage_speed)
            if progress:
                progress(f"outage of {outage_s:g} s (clock x{outage_speed:g})")
        if "back" not in marks and t_s >= outage_end:
            clock.set_speed(1.0)
            marks["back"] = clock.now_s()
            if progress:
                progress(f"coverage back; recovery for {recovery_s:g} s")

    with run_broker() as broker, tempfile.TemporaryDirectory(prefix="gyrogate-bench-") as tmp:
        settings = UplinkSettings(mqtt=MqttSettings(host="localhost", port=broker.port))
        with BlockStore.open(Path(tmp) / "gw.db") as store:
            if progress:
                progress(f"warm-up {warm_s:g} s over the shaped link ({broker.kind})")
            result = asyncio.run(
                drive(
                    store,
                    broker.host,
                    broker.port,
                    drive_s=warm_s + outage_s + recovery_s,
                    emulator_kwargs={"seed": seed, "up_bps": UP_BPS},
                    clock=clock,
                    settings=settings,
                    drain_timeout_s=300.0,
                    during=during,
                )
            )
    t_out, t_back = marks["outage"], marks["back"]
    arrivals = result.arrival_s
    outage_seqs = [s for s in result.produced if t_out <= result.created_s[s] < t_back]
    after = [arrivals[s] for s in arrivals if arrivals[s] >= t_back]
    reconnect_at = min(after) if after else float("nan")
    first_arrival = min(arrivals.values()) if arrivals else float("nan")

    def is_live(seq: int) -> bool:
        created = result.created_s[seq]
        if seq not in arrivals or created < first_arrival:
            return False  # before the first connection of the run (start-up)
        if created < t_out:
            return arrivals[seq] < t_out  # not caught by the outage
        return created >= reconnect_at

    live = [s for s in result.produced if is_live(s)]
    p50, p95 = latency_percentiles(arrivals[s] - result.created_s[s] for s in live)
    drained_at = max((arrivals.get(s, float("nan")) for s in outage_seqs), default=t_back)
    during_drain = [s for s in live if reconnect_at <= result.created_s[s] < drained_at]
    _, drain_p95 = latency_percentiles(arrivals[s] - result.created_s[s] for s in during_drain)
    warm_bytes = up_bytes_at["outage"] - up_bytes_at["warm_from"]
    warm_bps = warm_bytes * 8.0 / (t_out - marks["warm_from"])
    delivered = len(set(result.received) & set(result.produced))
    emu = result.emulator
    return {
        "bench": "uplink",
        "broker": broker.kind,
        "warm_s": warm_s,
        "outage_s": outage_s,
        "recovery_s": recovery_s,
        "outage_clock_speed": outage_speed,
        "records": len(result.produced),
        "delivered": delivered,
        "lost": len(result.lost),
        "duplicates": result.duplicates,
        "backlog_records": len(outage_seqs),
        "live_records": len(live),
        "live_latency_p50_s": round(p50, 3),
        "live_latency_p95_s": round(p95, 3),
        "live_latency_p95_during_drain_s": round(drain_p95, 3),
        "live_records_during_drain": len(during_drain),
        "reconnect_s": round(reconnect_at - t_back, 2),
        "backlog_drain_s": round(drained_at - t_back, 2),
        "bytes_per_record": round(emu.up_wire_bytes / max(1, delivered), 1),
        "down_bytes_per_record": round(emu.down_wire_bytes / max(1, delivered), 1),
        "payload_bytes_per_record": round(emu.up_payload_bytes / max(1, delivered), 1),
        "live_uplink_bps": round(warm_bps, 1),
        "live_uplink_share": round(warm_bps / UP_BPS, 4),
        "outbox_left": result.outbox_left,
        "service_alive": result.service_alive,
        "targets": {
            "lost_0": len(result.lost) == 0,
            "live_p95_le_5s": p95 <= 5.0,
            "drain_le_180s": drained_at - t_back <= 180.0,
            "live_share_le_25pct": warm_bps / UP_BPS <= 0.25,
        },
    }


def format_report(r: dict[str, Any]) -> str:
    rows = [
        ("records", r["records"]),
        ("delivered", r["delivered"]),
        ("lost", r["lost"]),
        ("duplicates", r["duplicates"]),
        ("backlog records (outage)", r["backlog_records"]),
        ("live latency p50 / p95 (s)", f"{r['live_latency_p50_s']} / {r['live_latency_p95_s']}"),
        ("  p95 while the backlog drains (s)", r["live_latency_p95_during_drain_s"]),
        ("reconnect after coverage (s)", r["reconnect_s"]),
        ("backlog drain (s)", r["backlog_drain_s"]),
        ("uplink wire bytes / record", r["bytes_per_record"]),
        ("  of which MQTT payload", r["payload_bytes_per_record"]),
        ("downlink wire bytes / record", r["down_bytes_per_record"]),
        ("live 1 Hz uplink (bit/s)", r["live_uplink_bps"]),
        ("  share of 27 kbit/s", f"{r['live_uplink_share']:.1%}"),
        ("targets met", ", ".join(f"{k}={v}" for k, v in r["targets"].items())),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
