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
import json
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


# --- the drives on the air: billed bytes of the policy + CBOR against 1 Hz JSON ----------

# (name, records, encoding, pump.max_batch_age_s, pump.batch_max_bytes): today's 1 Hz JSON
# first, the baseline; live tracking is every 1 Hz candidate in CBOR, each sent at once. A
# batch age at or above the pump's live_s (10 s) needs live_s raised with it (PumpSettings'
# rule). The pump budgets a batch in JSON bytes: 2048 is 6 records, whatever the encoding.
DRIVE_CONFIGS = (
    ("1hz_json", "every", "json", 0.0, 2048),
    ("policy_cbor", "policy", "cbor", 0.0, 2048),
    ("policy_cbor_age2s", "policy", "cbor", 2.0, 2048),
    ("policy_cbor_age3s", "policy", "cbor", 3.0, 2048),
    ("policy_cbor_age8s", "policy", "cbor", 8.0, 2048),
    ("policy_cbor_age30s", "policy", "cbor", 30.0, 2048),
    ("policy_cbor_age30s_16k", "policy", "cbor", 30.0, 16384),
    ("policy_cbor_age60s_16k", "policy", "cbor", 60.0, 16384),
    ("live_tracking_cbor", "every", "cbor", 0.0, 2048),
)
CONFIG_FIELDS = ("records", "encoding", "max_batch_age_s", "batch_max_bytes")
DRIVE_SPEED = 10.0
T0_UNIX_S = 1_700_000_000.0  # the simulated drive's t = 0 on the air (the scenarios' GPS epoch)


def run_drive_bench(
    drives: tuple[str, ...] = ("paper10", "city30"),
    seeds: tuple[int | None, ...] = (None,),
    configs: tuple[str, ...] = tuple(c[0] for c in DRIVE_CONFIGS),
    speed: float = DRIVE_SPEED,
    outage_s: float = 120.0,
    tls: bool = True,
    progress=None,
) -> dict[str, Any]:
    """Each drive (bench.onair.prepare_drive: the daemon's Pipeline on the simulated drive)
    sent over the emulated GPRS link to mosquitto (TLS with `tls`) under each configuration
    of DRIVE_CONFIGS: its records stored and offered at their sensor times on a clock `speed`
    times real time, an outage of `outage_s` (registration lost) in the middle of the drive.
    Billed bytes are everything the emulator counts both ways (payload, MQTT, TLS, TCP/IP
    headers, an ACK per segment, connection set-up and close, reconnections) over the hours
    driven; the heading and track are rebuilt from what the subscriber decoded."""
    from gyrogate.bench.onair import apply_policy, driven_hours, prepare_drive, rebuild_scores
    from gyrogate.bench.pki import make_pki
    from gyrogate.bench.uplink_rig import rig_settings
    from gyrogate.daemon.record_policy import RecordPolicySettings

    by_name = {c[0]: c for c in DRIVE_CONFIGS}
    runs = []
    with tempfile.TemporaryDirectory(prefix="gyrogate-bench-") as tmp:
        pki = make_pki(Path(tmp) / "pki") if tls else None
        cert_key = (str(pki.cert_file), str(pki.key_file)) if pki else None
        with run_broker(tls_cert_key=cert_key) as broker:
            for name in drives:
                for seed in seeds:
                    if progress:
                        progress(f"{name} seed {'(its own)' if seed is None else seed}: pipeline")
                    prepared = prepare_drive(name, seed)
                    kept = [
                        prepared.records[i]
                        for i in apply_policy(prepared.records, RecordPolicySettings())
                    ]
                    hours = driven_hours(prepared)
                    for cname in configs:
                        _, which, encoding, age_s, batch_bytes = by_name[cname]
                        chosen = prepared.records if which == "every" else kept
                        if progress:
                            progress(f"{name}: {cname} ({len(chosen)} records, x{speed:g})")
                        mqtt = MqttSettings(
                            host="localhost",
                            port=broker.port,
                            tls=tls,
                            ca_file=str(pki.ca_file) if pki else "",
                        )
                        settings = rig_settings(
                            "",
                            0,
                            mqtt,
                            encoding=encoding,
                            max_batch_age_s=age_s,
                            live_s=max(10.0, 2.0 * age_s),
                            batch_max_bytes=batch_bytes,
                            # The pump polls on the real clock and holds on the drive's:
                            # 0.2 s of the drive between polls, not 0.2 s x speed.
                            idle_s=max(0.01, 0.2 / speed),
                        )
                        row = {"drive": name, "seed": prepared.seed, "config": cname}
                        row.update(
                            _drive_on_air(
                                Path(tmp) / f"{name}-{seed}-{cname}.db",
                                broker,
                                settings,
                                chosen,
                                speed,
                                outage_s,
                            )
                        )
                        row["records_per_driven_hour"] = round(row["records"] / hours, 1)
                        row["billed_bytes_per_driven_hour"] = round(row["billed_bytes"] / hours)
                        decoded = [row_ for _, row_ in sorted(row.pop("decoded").items())]
                        if decoded:
                            row.update(rebuild_scores(prepared, decoded, T0_UNIX_S))
                        row["driven_h"] = round(hours, 3)
                        runs.append(row)
                        if progress:  # each row as it comes: a long run cut short keeps them
                            progress("result " + json.dumps(row, separators=(",", ":")))
    return {
        "bench": "uplink_drives",
        "broker": broker.kind,
        "tls": tls,
        "clock_speed": speed,
        "outage_s": outage_s,
        "configs": {
            c[0]: dict(zip(CONFIG_FIELDS, c[1:], strict=True))
            for c in DRIVE_CONFIGS
            if c[0] in configs
        },
        "runs": runs,
    }


def _drive_on_air(db_path: Path, broker, settings, records, speed: float, outage_s: float) -> dict:
    import dataclasses

    t_first = records[0].t_unix_s
    # The simulated drives run from t = 0; on the air a record's time is Unix time.
    schedule = [
        (r.t_unix_s - t_first, dataclasses.replace(r, seq=None, t_unix_s=r.t_unix_s + T0_UNIX_S))
        for r in records
    ]
    drive_s = schedule[-1][0]
    clock = PhasedClock(speed)
    outage_at = drive_s / 2
    marks: dict[str, float] = {}

    async def during(emu, service, t_s: float) -> None:
        if "outage" not in marks and t_s >= outage_at:
            marks["outage"] = clock.now_s()
            emu.inject("registration_lost", outage_s)

    with BlockStore.open(db_path) as store:
        result = asyncio.run(
            drive(
                store,
                broker.host,
                broker.port,
                drive_s=drive_s,
                emulator_kwargs={"seed": 1, "up_bps": UP_BPS},
                clock=clock,
                settings=settings,
                drain_timeout_s=120.0,
                during=during,
                schedule=schedule,
            )
        )
    t_out = marks.get("outage", float("inf"))
    arrivals = result.arrival_s
    back = [arrivals[s] for s in arrivals if arrivals[s] >= t_out + outage_s]
    reconnect_at = min(back) if back else float("inf")
    first_arrival = min(arrivals.values()) if arrivals else float("nan")

    def is_live(seq: int) -> bool:
        created = result.created_s[seq]
        if seq not in arrivals or created < first_arrival:
            return False
        return arrivals[seq] < t_out if created < t_out else created >= reconnect_at

    live = [s for s in result.produced if is_live(s)]
    p50, p95 = latency_percentiles(arrivals[s] - result.created_s[s] for s in live)
    emu = result.emulator
    return {
        "records": len(result.produced),
        "delivered": len(set(result.received) & set(result.produced)),
        "lost": len(result.lost),
        "duplicates_received": result.duplicates,
        "billed_bytes": emu.up_wire_bytes + emu.down_wire_bytes,
        "up_wire_bytes": emu.up_wire_bytes,
        "down_wire_bytes": emu.down_wire_bytes,
        "up_payload_bytes": emu.up_payload_bytes,
        "connections": emu.sockets_opened,
        "messages": result.status.get("publisher", {}).get("publishes"),
        "topic_alias": result.status.get("publisher", {}).get("topic_alias"),
        "live_records": len(live),
        "live_latency_p50_s": round(p50, 3),
        "live_latency_p95_s": round(p95, 3),
        "outbox_left": result.outbox_left,
        "decoded": result.decoded,
    }


def format_drive_report(report: dict[str, Any]) -> str:
    cols = (
        ("drive", "drive"),
        ("config", "config"),
        ("records_per_driven_hour", "rec/h"),
        ("billed_bytes_per_driven_hour", "billed B/h"),
        ("messages", "msgs"),
        ("connections", "conns"),
        ("live_latency_p95_s", "p95 s"),
        ("heading_rebuilt_within_5deg", "<=5deg"),
        ("heading_rebuilt_within_10deg", "<=10deg"),
        ("track_rebuilt_max_m", "track m"),
        ("lost", "lost"),
        ("duplicates_received", "dups"),
    )
    lines = ["  ".join(h for _, h in cols)]
    for r in report["runs"]:
        lines.append("  ".join(str(r.get(k)) for k, _ in cols))
    tls = "TLS" if report["tls"] else "no TLS"
    lines.append(f"({tls}, clock x{report['clock_speed']:g}, outage {report['outage_s']:g} s)")
    return "\n".join(lines)
