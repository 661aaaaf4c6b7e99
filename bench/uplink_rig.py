"""The uplink rig shared by the tests and `gyrogate bench uplink`: a LEON-G100 emulator on a
pty, a BlockStore outbox, the UplinkService over the modem, and an MQTT subscriber that
records what reaches the broker (payload bytes, arrival time)."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Iterable

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

from gyrogate.records import HeadingRecord
from gyrogate.uplink.settings import (
    ModemSettings,
    MqttSettings,
    PumpSettings,
    UplinkSettings,
)
from gyrogate.uplink.wire import decode_batch


def make_record(i: int, vehicle: str = "car-001", t_unix_s: float | None = None) -> HeadingRecord:
    """A plausible 1 Hz heading record number i (NaN-free, fields of realistic width)."""
    t = time.time() if t_unix_s is None else t_unix_s
    return HeadingRecord(
        vehicle=vehicle,
        t_unix_s=t,
        lat_deg=42.6977 + 1e-5 * i,
        lon_deg=23.3219 + 7e-6 * i,
        speed_mps=13.9 + 0.01 * (i % 50),
        cog_deg=(87.25 + 0.5 * i) % 360.0,
        heading_deg=(88.125 + 0.5 * i) % 360.0,
        heading_sigma_deg=0.85,
        pitch_deg=-1.25,
        roll_deg=0.5 + 0.001 * i,
        gyro_bias_dps=(0.0123, -0.0045, 0.0331),
        mag_ok=True,
        gps_ok=i % 17 != 0,
        method="fused",
    )


def rig_settings(
    broker_host: str,
    broker_port: int,
    mqtt_settings: MqttSettings | None = None,
    encoding: str = "json",
    **pump: float,
) -> UplinkSettings:
    """Uplink settings for the emulator: short timeouts and supervision period; `encoding`
    of the batches (JSON by default here: the figures' 1 Hz baseline)."""
    return UplinkSettings(
        transport="modem",
        protocol="mqtt",
        encoding=encoding,
        modem=ModemSettings(
            command_timeout_s=2.0,
            connect_timeout_s=10.0,
            dns_timeout_s=5.0,
            registration_timeout_s=5.0,
            poll_s=1.0,
            backoff_initial_s=0.2,
            backoff_max_s=2.0,
            reset_after_failures=3,
            reset_boot_s=1.0,
            keepalive_s=60.0,
        ),
        mqtt=mqtt_settings or MqttSettings(host="localhost", port=broker_port, keepalive_s=30),
        pump=dataclasses.replace(
            # each live record at once unless a configuration says otherwise: the 1 Hz
            # baseline of the figures
            PumpSettings(
                ack_timeout_s=8.0,
                idle_s=0.2,
                retry_initial_s=0.2,
                retry_max_s=2.0,
                max_batch_age_s=0.0,
            ),
            **pump,
        ),
    )


class Subscriber:
    """Subscribes directly to the broker; keeps every message with its arrival time."""

    def __init__(
        self,
        host: str,
        port: int,
        topic: str = "gyrogate/v1/+/heading",
        now=time.time,
        ca_file: str | None = None,
    ) -> None:
        self.now = now
        self.messages: list[tuple[float, str, bytes]] = []
        self.status: dict[str, bytes] = {}
        self.status_history: list[tuple[str, bytes, bool]] = []  # topic, payload, retained
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=f"sub-{id(self)}")
        self.client.on_connect = lambda c, u, f, rc, p: (
            c.subscribe([(topic, 1), ("gyrogate/v1/+/status", 1)]),
            self._ready.set(),
        )
        self.client.on_message = self._on_message
        if ca_file:  # a TLS broker
            self.client.tls_set(ca_certs=ca_file)
        self.client.connect(host, port)
        self.client.loop_start()
        if not self._ready.wait(10):
            raise RuntimeError("subscriber could not connect")
        time.sleep(0.2)

    def _on_message(self, client, userdata, msg) -> None:
        with self._lock:
            if msg.topic.endswith("/status"):
                self.status[msg.topic] = msg.payload
                self.status_history.append((msg.topic, bytes(msg.payload), bool(msg.retain)))
            else:
                self.messages.append((self.now(), msg.topic, bytes(msg.payload)))

    def records(self) -> list[tuple[float, dict]]:
        """(arrival time, wire record) for every record of every message, in arrival order."""
        with self._lock:
            msgs = list(self.messages)
        out = []
        for t, _, payload in msgs:
            for rec in decode_batch(payload):  # CBOR or JSON
                out.append((t, rec))
        return out

    def seqs(self) -> list[int]:
        return [r["seq"] for _, r in self.records()]

    def wait_for(self, n_unique: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if len(set(self.seqs())) >= n_unique:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def latency_percentiles(latencies_s: Iterable[float]) -> tuple[float, float]:
    xs = sorted(latencies_s)
    if not xs:
        return math.nan, math.nan

    def pct(p: float) -> float:
        k = min(len(xs) - 1, max(0, math.ceil(p * len(xs)) - 1))
        return xs[k]

    return pct(0.50), pct(0.95)


@dataclasses.dataclass
class DriveResult:
    produced: list[int]  # seqs stored in the outbox, in order
    created_s: dict[int, float]  # seq -> creation time (clock s)
    received: list[int]  # seqs as they arrived at the subscriber (duplicates kept)
    arrival_s: dict[int, float]  # seq -> first arrival (clock s)
    outbox_left: int
    service_alive: bool
    status: dict
    emulator: object  # LeonStats
    decoded: dict[int, dict] = dataclasses.field(default_factory=dict)  # seq -> first arrival

    @property
    def lost(self) -> list[int]:
        return sorted(set(self.produced) - set(self.received))

    @property
    def duplicates(self) -> int:
        return len(self.received) - len(set(self.received))


async def drive(
    store,
    broker_host: str,
    broker_port: int,
    *,
    drive_s: float,
    emulator_kwargs: dict,
    clock,
    settings: UplinkSettings | None = None,
    vehicle: str = "car-001",
    rate_hz: float = 1.0,
    drain_timeout_s: float = 60.0,
    during=None,
    schedule: list[tuple[float, HeadingRecord]] | None = None,
    edr=None,
) -> DriveResult:
    """A drive of `drive_s` clock seconds: records at rate_hz into `store` (and offered live)
    while the uplink runs over a LeonEmulator; then waits (real s) for the outbox to empty.

    during: optional coroutine function(emulator, service, t_s) called after each record.
    schedule: instead of records at rate_hz, these records (as they are), each stored and
        offered at its offset (clock s from the start), in order.
    edr: the event data recorder's upload queue (storage.edr_upload), sent beside the records.
    """
    import asyncio

    import serial

    from gyrogate.sim.leon_g100 import LeonEmulator
    from gyrogate.uplink.service import UplinkService

    settings = settings or rig_settings(broker_host, broker_port)
    tls_ca = settings.mqtt.ca_file if settings.mqtt.tls else None
    sub = Subscriber(broker_host, broker_port, now=clock.now_s, ca_file=tls_ca)
    wall_offset = time.time() - clock.now_s()
    produced: list[int] = []
    created: dict[int, float] = {}
    try:
        with LeonEmulator(clock, **emulator_kwargs) as emu:
            port = serial.Serial(emu.port, 115200, timeout=0)
            try:
                async with UplinkService(
                    store, settings, vehicle, serial_port=port, now_s=clock.now_s, edr=edr
                ) as up:
                    t0 = clock.now_s()
                    i = 0
                    while True:
                        if schedule is not None and i >= len(schedule):
                            break
                        t_next = t0 + (schedule[i][0] if schedule is not None else i / rate_hz)
                        if t_next > t0 + drive_s:
                            break
                        wait = t_next - clock.now_s()
                        while wait > 0:
                            await asyncio.sleep(min(wait / getattr(clock, "speed", 1.0), 0.05))
                            wait = t_next - clock.now_s()
                        rec = (
                            schedule[i][1]
                            if schedule is not None
                            else make_record(i, vehicle, t_unix_s=clock.now_s() + wall_offset)
                        )
                        stored = await asyncio.to_thread(store.add_heading_record, rec)
                        created[stored.seq] = clock.now_s()
                        produced.append(stored.seq)
                        up.offer(stored)
                        if during is not None:
                            await during(emu, up, clock.now_s() - t0)
                        i += 1
                    deadline = time.monotonic() + drain_timeout_s
                    while time.monotonic() < deadline:
                        if store.outbox_count() == 0 and len(set(sub.seqs())) >= len(produced):
                            break
                        await asyncio.sleep(0.1)
                    await asyncio.sleep(0.3)  # late duplicates, if any
                    alive = all(not t.done() for t in up._tasks)
                    status = up.status()
            finally:
                port.close()
            emu_stats = emu.stats
    finally:
        sub.close()
    arrivals: dict[int, float] = {}
    with sub._lock:
        msgs = list(sub.messages)
    received: list[int] = []
    decoded: dict[int, dict] = {}
    for t_arrival, _, payload in msgs:
        for rec in decode_batch(payload):
            received.append(rec["seq"])
            arrivals.setdefault(rec["seq"], t_arrival)
            decoded.setdefault(rec["seq"], rec)
    return DriveResult(
        produced,
        created,
        received,
        arrivals,
        store.outbox_count(),
        alive,
        status,
        emu_stats,
        decoded,
    )
