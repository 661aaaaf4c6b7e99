"""Fleet ingest benchmark: simulated vehicles -> MQTT broker -> N ingest workers -> database.

Each simulated vehicle makes one record a second and publishes them in batches of
`batch_records` (one publish every `batch_records` seconds, as the gateway batches: a JSON
array per publish), with the vehicles' phases spread evenly. A few publisher processes share
the vehicles, one MQTT connection each. The workers are real `gyrogate fleet worker`
processes on one shared subscription. Each run has topics of its own (prefix
bench-<run>/v1) so a finished run's lingering broker sessions never see the next run's load.

Measured:
- latency: from the publish of a record's batch to the moment the worker's commit of it had
  returned (the earliest a PUBACK can go out). A row's `ingested_at` is stamped before its
  transaction began, so it is not used as the commit time: each worker keeps a commit log
  (`fleet worker --commit-log`), one line per committed batch with the batch's `ingested_at`
  stamp (microseconds, the join key) and the time its commit returned. A stamp logged by two workers
  at once (the same microsecond) takes the later commit, so a collision can only overstate.
  Rows with no logged commit are counted (`latency_unmatched`), never guessed. Split at
  the stamp: `before_transaction_*` (broker, the worker's network thread and queue, the
  batch's wait) and `transaction_*` (the stamp to the commit returned).
- host lateness: how late a thread of the bench that only sleeps (5 ms) woke during the
  run (`host_lateness_p99_ms`, `host_stalls_over_{10,50,100}ms`): the machine's own stalls
  and run-queue waits, which every process of the run sees too.
- records/s: distinct records stored over the time from the first publish to the last commit.
- lost: published, acknowledged by the broker, never stored. Publishes the broker had not
  acknowledged 120 s after the last (an overloaded broker or publisher) are counted apart, as
  `broker_unacked` records, and are neither lost nor expected.
- duplicates_received: copies the workers received of records already stored and absorbed
  (ON CONFLICT DO NOTHING); at-least-once delivery allows them. Summed from each worker's
  final IngestStats (its "worker stopped" log line).
- rows_stored_twice: the rows the workers' inserts reported as inserted (or, if more, the rows
  in the table) minus the distinct (vehicle, seq) keys stored. Must be 0; it is not computed
  from the table's own key, so an insert path that stores a record twice (a key that includes
  another column, as a partitioned table's must) shows here.
- publisher lateness: how late the publishers ran against their schedule.
- cpu_ms_per_1k_records: CPU time used during the run by the workers, the broker (a private
  one), the workers' PostgreSQL backends and the publishers, per 1,000 records stored. On a
  shared machine this, not records/s, is the figure that carries over: records/s one core
  holds is 1e6 / (the sum of the server roles).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import pickle
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
MOSQUITTO = "/usr/sbin/mosquitto"


@dataclass(frozen=True)
class IngestBenchConfig:
    """vehicles: simulated vehicles, one record/s each. seconds: publishing time.
    workers: worker counts to run, one run each. batch_records: records per publish.
    publishers: publisher processes. db_url: PostgreSQL URL (a fresh schema per run) or a
    SQLite path. mqtt: HOST:PORT of a broker, None: a private mosquitto.
    drain_timeout_s: how long to wait after publishing for the last rows.
    worker_settings: (name, TOML value) pairs added to each worker's configuration."""

    vehicles: int = 5000
    seconds: float = 20.0
    workers: tuple[int, ...] = (1, 2)
    batch_records: int = 5
    publishers: int = 2
    db_url: str = DEFAULT_PG
    mqtt: str | None = None
    drain_timeout_s: float = 60.0
    # extra `fleet worker` settings (fleet.settings.FleetSettings), e.g. batch_max_records
    worker_settings: tuple[tuple[str, str], ...] = ()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_BROKER_PIDS: dict[str, int] = {}  # address -> pid of a private broker (its CPU is measured)


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) a process has used so far; 0 when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pg_backend_pids(db_url: str, application_name: str) -> list[int]:
    import psycopg

    dsn = db_url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(dsn, autocommit=True) as conn:
        q = "SELECT pid FROM pg_stat_activity WHERE application_name = %s"
        return [pid for (pid,) in conn.execute(q, (application_name,))]


@contextlib.contextmanager
def private_mosquitto() -> Iterator[str]:
    """mosquitto on a free port with no in-flight or queue limit (the defaults, 20 in flight
    and 1000 queued per client, would throttle or drop a batching worker's messages)."""
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="gg_bench_mqtt_") as tmp:
        conf = Path(tmp) / "mosquitto.conf"
        conf.write_text(
            f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
            "max_inflight_messages 0\nmax_queued_messages 0\nlog_dest stderr\nlog_type error\n"
        )
        proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stderr=subprocess.DEVNULL)
        _BROKER_PIDS[f"127.0.0.1:{port}"] = proc.pid
        try:
            deadline = time.monotonic() + 10
            while True:
                try:
                    socket.create_connection(("127.0.0.1", port), 0.2).close()
                    break
                except OSError:
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError("mosquitto did not start") from None
                    time.sleep(0.05)
            yield f"127.0.0.1:{port}"
        finally:
            proc.terminate()
            proc.wait(10)


class _IsoClock:
    """ISO-8601 UTC text of Unix seconds to the millisecond; strftime once per second (a
    publisher at thousands of records a second spent most of its time formatting times)."""

    def __init__(self) -> None:
        self._seconds: dict[int, str] = {}

    def __call__(self, t_s: float) -> str:
        second, ms = divmod(round(t_s * 1000), 1000)
        text = self._seconds.get(second)
        if text is None:
            text = datetime.fromtimestamp(second, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S")
            self._seconds[second] = text
        return f"{text}.{ms:03d}Z"


def _iso(t_s: float) -> str:
    return _IsoClock()(t_s)


# A vehicle's record: its name and latitude filled in once, then seq, t, lon, cog, heading.
_TEMPLATE = (
    '{{"v":1,"vehicle":"{v}","seq":%d,"t":"%s","lat":{lat:.6f},"lon":%.6f,'
    '"speed_mps":13.4,"cog_deg":%.1f,"heading_deg":%.2f,"heading_sigma_deg":0.9,'
    '"pitch_deg":1.2,"roll_deg":-0.4,"gyro_bias_dps":[0.012,-0.004,0.021],"mag_ok":true,'
    '"gps_ok":true,"method":"fused"}}'
)


def _varint(n: int) -> bytes:
    """MQTT's variable byte integer."""
    out = bytearray()
    while True:
        n, digit = divmod(n, 128)
        out.append(digit | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _mqtt_string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("!H", len(raw)) + raw


class RawMqttPublisher:
    """The load generator's MQTT v5 client: a plain socket, CONNECT, QoS 1 PUBLISH packets
    built before the run, a thread that reads the PUBACKs. The publishers stand for cars on
    other machines, yet share the 2 cores with what is measured: paho spent ~35 ms of CPU per
    1,000 records on them (a third of the machine at 20,000 records/s), this a few. Only what
    the bench needs: no retries, no keep-alive (the runs are shorter than any timeout)."""

    def __init__(self, host: str, port: int, client_id: str, rows: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=10)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # protocol name, level 5, clean start, keep-alive 0 (none), no properties
        body = _mqtt_string("MQTT") + b"\x05\x02\x00\x00\x00" + _mqtt_string(client_id)
        self.sock.sendall(b"\x10" + _varint(len(body)) + body)
        kind, connack = self._read_packet()
        if kind != 0x20 or len(connack) < 2 or connack[1] != 0:
            raise ConnectionError(f"CONNACK refused: {kind:#x} {connack[:2].hex()}")
        self.sock.settimeout(None)
        self.acked = np.zeros(rows, dtype=bool)
        self._reader = threading.Thread(target=self._read_acks, daemon=True)
        self._reader.start()

    @staticmethod
    def packet(topic: str, payload: bytes, row: int) -> bytes:
        """The QoS 1 PUBLISH of `row` (its packet id: row mod 65535, plus 1)."""
        body = _mqtt_string(topic) + struct.pack("!H", row % 65535 + 1) + b"\x00" + payload
        return b"\x32" + _varint(len(body)) + body

    def send(self, row: int, packet: bytes) -> None:
        # a packet id is used again only once its last use is acknowledged
        if row >= 65535:
            while not self.acked[row - 65535] and self._reader.is_alive():
                time.sleep(0.001)
        self.sock.sendall(packet)

    def wait_acked(self, rows: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.acked[:rows].all() and time.monotonic() < deadline:
            if not self._reader.is_alive():
                return
            time.sleep(0.01)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendall(b"\xe0\x00")  # DISCONNECT
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
        self._reader.join(5)

    def _recv_exact(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("broker closed the connection")
            buf += chunk
        return bytes(buf)

    def _read_packet(self) -> tuple[int, bytes]:
        kind = self._recv_exact(1)[0] & 0xF0
        length, shift = 0, 0
        while True:
            digit = self._recv_exact(1)[0]
            length |= (digit & 0x7F) << shift
            shift += 7
            if not digit & 0x80:
                break
        return kind, self._recv_exact(length)

    def _read_acks(self) -> None:
        # the PUBACKs come in order, often many to a segment: parse a buffer, not a packet
        # a read, and map each packet id back to its row (the ids wrap at 65535)
        buf = b""
        next_row = 0
        while True:
            try:
                chunk = self.sock.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            pos = 0
            while len(buf) - pos >= 4:
                kind = buf[pos] & 0xF0
                length = buf[pos + 1]
                if length & 0x80 or len(buf) - pos < 2 + length:
                    break  # PUBACKs are short; anything else is read whole next time
                if kind == 0x40:
                    (pid,) = struct.unpack_from("!H", buf, pos + 2)
                    row = next_row + (pid - 1 - next_row) % 65535
                    if row < len(self.acked):
                        self.acked[row] = True
                        next_row = row + 1
                pos += 2 + length
            buf = buf[pos:]


def _publisher(
    address: str,
    prefix: str,
    names: list[str],
    seconds: float,
    batch: int,
    start_at: float,
    out: str,
) -> None:
    host, port = address.rsplit(":", 1)
    n = len(names)
    schedule = []
    for i in range(n):
        phase = batch * i / n
        k = 0
        while phase + k * batch < seconds:
            schedule.append((phase + k * batch, i, k))
            k += 1
    schedule.sort()
    sent = np.zeros((len(schedule), 4))  # vehicle index, k, publish time, lateness
    iso = _IsoClock()
    templates = [_TEMPLATE.format(v=name, lat=48.1 + i * 1e-4) for i, name in enumerate(names)]
    # Every PUBLISH packet before the start (about 1.7 KB each), its records stamped with
    # the time it is due: the publishers share the machine with what is measured.
    packets = []
    for row, (offset, i, k) in enumerate(schedule):
        due = start_at + offset
        first = k * batch
        record = templates[i]
        parts = []
        for j in range(batch):
            h = (i * 7.0 + first + j) % 360.0
            parts.append(record % (first + j, iso(due - (batch - 1 - j)), 11.5 + j * 1e-5, h, h))
        payload = ("[" + ",".join(parts) + "]").encode()
        packets.append(RawMqttPublisher.packet(f"{prefix}/{names[i]}/heading", payload, row))
    client = RawMqttPublisher(host, int(port), f"bench-pub-{os.getpid()}", len(schedule))
    while time.time() < start_at:
        time.sleep(0.001)
    cpu_start_s = time.process_time()
    for row, (offset, i, k) in enumerate(schedule):
        due = start_at + offset
        delay = due - time.time()
        if delay > 0:
            time.sleep(delay)
        t_pub = time.time()
        client.send(row, packets[row])
        sent[row] = (i, k, t_pub, t_pub - due)
    # A publish the broker never acknowledged is not the ingest's to lose.
    client.wait_acked(len(schedule), 120.0)
    acked = client.acked.copy()
    client.close()
    cpu_s = time.process_time() - cpu_start_s
    with open(out, "wb") as f:
        pickle.dump({"names": names, "sent": sent, "acked": acked, "cpu_s": cpu_s}, f)


class StallProbe:
    """How late a thread that only sleeps wakes on this machine while the run goes on: the
    same host stalls and run-queue waits hold up the broker, the workers and PostgreSQL, so
    a latency tail is read beside this one (tens to hundreds of ms on a stalled VM)."""

    def __init__(
        self,
        period_s: float = 0.005,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.period_s = period_s
        self._clock, self._sleep = clock, sleep
        self.lateness_s: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall-probe", daemon=True)

    def __enter__(self) -> StallProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        deadline = self._clock() + self.period_s
        while not self._stop.is_set():
            self._sleep(max(0.0, deadline - self._clock()))
            now = self._clock()
            self.lateness_s.append(max(0.0, now - deadline))
            # the next deadline after a stall: one stall is one late wake-up, not many
            deadline = max(deadline + self.period_s, now)

    def result(self) -> dict[str, Any]:
        late = np.array(self.lateness_s)
        return {
            "host_lateness_p99_ms": _pct(late, 99),
            "host_lateness_max_ms": _pct(late, 100),
            **{f"host_stalls_over_{ms}ms": int(np.sum(late > ms / 1000)) for ms in (10, 50, 100)},
        }


def _pg_schema(db_url: str, action: str, name: str) -> None:
    import psycopg

    dsn = db_url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(dsn, autocommit=True) as conn:
        if action == "create":
            conn.execute(f"CREATE SCHEMA {name}")
        else:
            conn.execute(f"DROP SCHEMA IF EXISTS {name} CASCADE")


def _start_workers(
    n: int,
    address: str,
    db_url: str,
    schema: str | None,
    tmp: Path,
    run_id: str,
    settings: tuple[tuple[str, str], ...] = (),
) -> list[tuple[subprocess.Popen, Path]]:
    procs = []
    for i in range(n):
        log = tmp / f"worker-{i}.log"
        conf = tmp / f"fleet-{i}.toml"
        conf.write_text(
            f'db_url = "{_with_application_name(db_url, run_id)}"\n'
            f'pg_schema = "{schema or ""}"\n'
            f'mqtt = "{address}"\n'
            f'group = "bench-{run_id}"\n'
            f'topic_prefix = "bench-{run_id}/v1"\n'
            "session_expiry_s = 60\n" + "".join(f"{k} = {v}\n" for k, v in settings)
        )
        cmd = [sys.executable, "-m", "gyrogate", "fleet", "worker", "--config", str(conf),
               "--client-id", f"bench-{run_id}-{i}",
               "--commit-log", str(tmp / f"commits-{i}.log")]  # fmt: skip
        procs.append((subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log.open("wb")), log))
    deadline = time.monotonic() + 30
    while not all('"connected"' in log.read_text() for _, log in procs):
        if time.monotonic() > deadline:
            raise RuntimeError("workers did not connect: " + procs[0][1].read_text()[-500:])
        time.sleep(0.1)
    time.sleep(0.5)  # the SUBACK follows the CONNACK
    return procs


def _with_application_name(db_url: str, run_id: str) -> str:
    # The workers' PostgreSQL backends are found by it, to measure their CPU.
    if not db_url.startswith("postgresql"):
        return db_url
    return db_url + ("&" if "?" in db_url else "?") + f"application_name=gg-bench-{run_id}"


def run_once(config: IngestBenchConfig, workers: int, address: str) -> dict:
    from gyrogate.fleet.db import FleetDB

    run_id = uuid.uuid4().hex[:8]
    load_before = [round(x, 2) for x in os.getloadavg()]
    is_pg = config.db_url.startswith("postgresql")
    schema = f"gg_bench_{run_id}" if is_pg else None
    with tempfile.TemporaryDirectory(prefix="gg_bench_ingest_") as tmp_name:
        tmp = Path(tmp_name)
        db_url = config.db_url if is_pg else str(tmp / "fleet.db")
        if is_pg:
            _pg_schema(db_url, "create", schema)
        try:
            db = FleetDB.open(db_url, pg_schema=schema)
            # The workers take records of registered vehicles only.
            db.register_vehicles(_vehicle_names(config, run_id))
            procs = _start_workers(
                workers, address, db_url, schema, tmp, run_id, config.worker_settings
            )
            try:
                result = _publish_and_measure(
                    config, workers, address, db, tmp, run_id, [p.pid for p, _ in procs]
                )
            finally:
                for p, _ in procs:
                    p.send_signal(signal.SIGTERM)
                for p, _ in procs:
                    try:
                        p.wait(30)
                    except subprocess.TimeoutExpired:
                        p.kill()
                db.close()
            result.update(_tally_workers(procs, tmp, result.pop("_tally")))
            result["worker_settings"] = dict(config.worker_settings)
            # other work on the machine (1, 5, 15 min): the latency tail is read against it
            result["load_average_before"] = load_before
            result["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
            if result["lost"] or result["rows_stored_twice"] or result["latency_unmatched"]:
                # Keep the workers' logs of a bad run for a look.
                keep = Path(tempfile.mkdtemp(prefix="gg_bench_ingest_logs_"))
                for _, log in procs:
                    shutil.copy(log, keep / log.name)
                result["worker_logs"] = str(keep)
        finally:
            if is_pg:
                _pg_schema(db_url, "drop", schema)
    return result


def _vehicle_names(config: IngestBenchConfig, run_id: str) -> list[str]:
    return [f"b{run_id}-{i:05d}" for i in range(config.vehicles)]


def _publish_and_measure(
    config: IngestBenchConfig,
    workers: int,
    address: str,
    db,
    tmp: Path,
    run_id: str,
    worker_pids: list[int],
) -> dict:
    names = _vehicle_names(config, run_id)
    ctx = mp.get_context("spawn")
    # After the publishers started and formatted their payloads (~10 us a record).
    start_at = (
        time.time()
        + 2.0
        + 0.3 * config.publishers
        + 2e-5 * config.vehicles * config.seconds / config.publishers
    )
    outs, procs = [], []
    for p in range(config.publishers):
        out = str(tmp / f"pub-{p}.pickle")
        proc = ctx.Process(
            target=_publisher,
            args=(address, f"bench-{run_id}/v1", names[p :: config.publishers], config.seconds,
                  config.batch_records, start_at, out),
        )  # fmt: skip
        proc.start()
        outs.append(out)
        procs.append(proc)

    def servers_cpu_s() -> dict[str, dict[int, float]]:
        backends = []
        if config.db_url.startswith("postgresql"):
            backends = _pg_backend_pids(config.db_url, f"gg-bench-{run_id}")
        broker = [_BROKER_PIDS[address]] if address in _BROKER_PIDS else []
        return {
            role: {pid: _cpu_s(pid) for pid in pids}
            for role, pids in (("workers", worker_pids), ("broker", broker), ("db", backends))
        }

    while time.time() < start_at:
        time.sleep(0.005)
    cpu_before = servers_cpu_s()
    with StallProbe() as probe:
        for proc in procs:
            proc.join(config.seconds + 120)
    published_at: dict[tuple[str, int], float] = {}
    lateness = []
    broker_unacked = 0
    publishers_cpu_s = 0.0
    for out in outs:
        with open(out, "rb") as f:
            data = pickle.load(f)
        publishers_cpu_s += data["cpu_s"]
        for (i, k, t_pub, late), acked in zip(data["sent"], data["acked"], strict=True):
            lateness.append(late)
            if not acked:
                broker_unacked += config.batch_records
                continue
            name = data["names"][int(i)]
            for j in range(config.batch_records):
                published_at[(name, int(k) * config.batch_records + j)] = t_pub
    expected = len(published_at)
    deadline = time.monotonic() + config.drain_timeout_s
    while db.count() < expected and time.monotonic() < deadline:
        time.sleep(0.2)
    cpu_after = servers_cpu_s()
    # CPU seconds per 1,000 records stored, by role: what the figures above cost, whatever
    # else ran on the machine (a backend that appeared during the run counts from zero).
    cpu_s = {
        role: sum(t - cpu_before[role].get(pid, 0.0) for pid, t in after.items())
        for role, after in cpu_after.items()
    }
    cpu_s["publishers"] = publishers_cpu_s
    stored_n = db.count()
    cpu_ms_per_1k = {
        role: round(1e6 * t / max(stored_n, 1), 1) for role, t in sorted(cpu_s.items())
    }
    return {
        "vehicles": config.vehicles,
        "workers": workers,
        "batch_records": config.batch_records,
        "seconds": config.seconds,
        "records": expected,
        "offered_records_per_s": config.vehicles,
        "messages_per_s": round(config.vehicles / config.batch_records, 1),
        "publisher_lateness_p99_ms": _pct(np.array(lateness), 99),
        "broker_unacked": broker_unacked,
        "cpu_ms_per_1k_records": cpu_ms_per_1k,
        **probe.result(),
        "_tally": {"published_at": published_at, "stored": db.stored_keys()},
    }


def _tally_workers(procs: list[tuple[subprocess.Popen, Path]], tmp: Path, tally: dict) -> dict:
    """What the stopped workers logged (final stats, commit times), joined with the rows."""
    worker_stats = []
    for _, log in procs:
        for line in log.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                event = json.loads(line)
                if isinstance(event, dict) and event.get("event") == "worker stopped":
                    worker_stats.append(event)
    commits: dict[int, float] = {}
    for path in tmp.glob("commits-*.log"):
        for line in path.read_text().splitlines():
            stamp, sep, committed = line.partition(" ")
            if sep:
                key = int(stamp)
                commits[key] = max(commits.get(key, 0.0), float(committed))
    return measure(tally["published_at"], tally["stored"], commits, worker_stats)


def measure(
    published_at: dict[tuple[str, int], float],
    stored: list[tuple[str, int, datetime]],
    commits: dict[int, float],
    worker_stats: list[dict],
) -> dict:
    """The run's figures from what was published (key -> publish time), the rows stored
    (vehicle, seq, ingested_at), the workers' commit logs (stamp_us -> commit-returned Unix
    s) and their final stats ("worker stopped" events: records, duplicates)."""
    from gyrogate.fleet.db import stamp_us

    keys = {(v, s) for v, s, _ in stored}
    latencies, commit_times, unmatched = [], [], 0
    waits, transactions = [], []  # publish -> stamp, stamp -> commit returned
    for v, s, ingested_at in stored:
        stamp = stamp_us(ingested_at)
        committed_s = commits.get(stamp)
        if committed_s is None:
            unmatched += 1
            continue
        commit_times.append(committed_s)
        if (v, s) in published_at:
            latencies.append(committed_s - published_at[(v, s)])
            waits.append(stamp / 1e6 - published_at[(v, s)])
            transactions.append(committed_s - stamp / 1e6)
    first_pub = min(published_at.values()) if published_at else 0.0
    last_commit = max(commit_times) if commit_times else first_pub
    inserted_reported = sum(int(w.get("records", 0)) for w in worker_stats)
    lat = np.array(latencies)
    return {
        "stored": len(keys),
        "records_per_s": round(len(keys) / max(last_commit - first_pub, 1e-9), 1),
        "lost": len(set(published_at) - keys),
        "unexpected": len(keys - set(published_at)),
        "duplicates_received": sum(int(w.get("duplicates", 0)) for w in worker_stats),
        "inserted_reported": inserted_reported,
        "rows_stored_twice": max(inserted_reported, len(stored)) - len(keys),
        "workers_reported": len(worker_stats),
        "latency_unmatched": unmatched,
        "latency_p50_ms": _pct(lat, 50),
        "latency_p99_ms": _pct(lat, 99),
        "latency_max_ms": _pct(lat, 100),
        # where the latency goes: before the batch's transaction (broker, the worker's
        # network thread, its queue, the batch's wait) and in it (stamp to commit returned)
        "before_transaction_p50_ms": _pct(np.array(waits), 50),
        "before_transaction_p99_ms": _pct(np.array(waits), 99),
        "transaction_p50_ms": _pct(np.array(transactions), 50),
        "transaction_p99_ms": _pct(np.array(transactions), 99),
    }


def _pct(values: np.ndarray, q: float) -> float | None:
    return None if values.size == 0 else round(float(np.percentile(values, q)) * 1000.0, 1)


def run(config: IngestBenchConfig) -> dict:
    """One run per worker count; the top-level keys are those of the last (largest) run."""
    if not Path(MOSQUITTO).exists() and config.mqtt is None:
        raise RuntimeError(f"{MOSQUITTO} not found; pass --mqtt HOST:PORT")
    broker = contextlib.nullcontext(config.mqtt) if config.mqtt else private_mosquitto()
    runs = []
    with broker as address:
        for w in config.workers:
            print(f"  {w} worker(s), {config.vehicles} vehicles ...", file=sys.stderr, flush=True)
            runs.append(run_once(config, w, address))
    report = {"bench": "ingest", **runs[-1], "runs": runs, "cpus": os.cpu_count()}
    return report


def format_table(report: dict) -> str:
    head = (
        f"{'workers':>7} {'vehicles':>8} {'batch':>5} {'rec/s':>8} {'lost':>5} {'twice':>5} "
        f"{'dup rcvd':>8} "
        f"{'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'pub late p99':>12}"
    )
    lines = [head]
    for r in report["runs"]:
        lines.append(
            f"{r['workers']:>7} {r['vehicles']:>8} {r['batch_records']:>5} "
            f"{r['records_per_s']:>8.0f} {r['lost']:>5} {r['rows_stored_twice']:>5} "
            f"{r['duplicates_received']:>8} "
            f"{r['latency_p50_ms']!s:>7} {r['latency_p99_ms']!s:>7} {r['latency_max_ms']!s:>7} "
            f"{r['publisher_lateness_p99_ms']!s:>12}"
        )
    return "\n".join(lines)
