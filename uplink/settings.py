"""Settings of the uplink: modem, transport, publishers and the store-and-forward pump."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gyrogate.settings import section, setting

# AT+IPR rates of the LEON-G100's UART (bit/s).
MODEM_BAUDS = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)


@dataclass(frozen=True)
class ModemSettings:
    port: str = setting("/dev/ttyUSB0", doc="serial device of the LEON-G100")
    baud: int = setting(115200, unit="baud", doc="UART speed of the modem", choices=MODEM_BAUDS)
    apn: str = setting("internet", doc="GPRS access point name (validated, never spliced raw)")
    user: str = setting("", doc="PDP user name; empty: none")
    password: str = setting(
        "",
        doc="PDP password as a secret spec (file:/path or credential:NAME); empty: none",
        secret=True,
    )
    command_timeout_s: float = setting(
        5.0, unit="s", doc="timeout of an ordinary AT command", min=0.05, max=600
    )
    attach_timeout_s: float = setting(
        180.0, unit="s", doc="timeout of AT+CGATT=1 (GPRS attach)", min=0.05, max=600
    )
    activate_timeout_s: float = setting(
        150.0, unit="s", doc="timeout of AT+UPSDA=0,3 (PDP activation)", min=0.05, max=600
    )
    connect_timeout_s: float = setting(
        30.0, unit="s", doc="timeout of AT+USOCO (TCP connect)", min=0.05, max=600
    )
    dns_timeout_s: float = setting(
        70.0, unit="s", doc="timeout of AT+UDNSRN (name lookup)", min=0.05, max=600
    )
    registration_timeout_s: float = setting(
        120.0, unit="s", doc="how long to wait for network registration", min=0.1, max=3600
    )
    poll_s: float = setting(
        15.0, unit="s", doc="supervision period (CSQ, registration, PDP state)", min=0.05
    )
    backoff_initial_s: float = setting(
        2.0, unit="s", doc="first retry delay after a failed bring-up", min=0.0
    )
    backoff_max_s: float = setting(120.0, unit="s", doc="cap of the retry delay", min=0.0)
    reset_after_failures: int = setting(
        4, doc="consecutive failed bring-ups before AT+CFUN=16 resets the modem", min=1
    )
    reset_boot_s: float = setting(
        10.0, unit="s", doc="time the modem needs after AT+CFUN=16", min=0.0, max=120
    )
    keepalive_s: float = setting(
        60.0, unit="s", doc="TCP keep-alive idle time set with AT+USOSO (0: leave it)", min=0.0
    )


@dataclass(frozen=True)
class MqttSettings:
    host: str = setting("localhost", doc="broker host name (resolved through the modem)")
    port: int = setting(1883, doc="broker port (8883 with TLS)", min=1, max=65535)
    username: str = setting("", doc="per-vehicle user name; empty: none")
    password: str = setting(
        "",
        doc="per-vehicle password as a secret spec (file:/path or credential:NAME)",
        secret=True,
    )
    tls: bool = setting(False, doc="TLS to the broker (the modem has no TLS of its own)")
    ca_file: str = setting("", doc="CA certificates file for TLS; empty: the system's")
    protocol: Literal["auto", "5", "3.1.1"] = setting(
        "auto", doc="MQTT version; auto tries 5 and falls back to 3.1.1"
    )
    keepalive_s: int = setting(
        300,
        unit="s",
        doc="MQTT keep-alive: a PINGREQ when nothing else went out for this long. Each costs "
        "~220 billed bytes (two packets, their TLS records, TCP/IP headers and ACKs); while "
        "driving the records keep the link busy, so this only bills the parked hours (12 an "
        "hour) and bounds how late the broker notices a dead link (1.5 x) and says offline",
        min=5,
        max=65535,
    )
    topic_prefix: str = setting("gyrogate/v1", doc="topics: <prefix>/<vehicle>/heading|status")


@dataclass(frozen=True)
class HttpSettings:
    url: str = setting("", doc="fleet endpoint for JSON batches (POST); empty: not used")
    traccar_url: str = setting(
        "", doc="Traccar OsmAnd endpoint, e.g. http://host:5055/; empty: not used"
    )
    token: str = setting(
        "",
        doc="fleet ingest token (`gyrogate fleet add-vehicle ID` prints it) as a secret spec "
        "(file:/path or credential:NAME), sent as Authorization: Bearer; empty: none",
        secret=True,
    )
    ca_file: str = setting("", doc="CA certificates file for https; empty: the system's")
    timeout_s: float = setting(60.0, unit="s", doc="timeout of one HTTP request", min=0.1)


@dataclass(frozen=True)
class PumpSettings:
    batch_max_bytes: int = setting(
        2048, unit="bytes", doc="payload budget of one publish (records batched)", min=256
    )
    window_bytes: int = setting(
        4096,
        unit="bytes",
        doc="payload bytes in flight (sent, not acknowledged); bounds what a live record "
        "queues behind on a slow link",
        min=256,
    )
    live_s: float = setting(
        10.0, unit="s", doc="records younger than this are live and jump the backlog", min=0.0
    )
    max_batch_age_s: float = setting(
        3.0,
        unit="s",
        doc="a live record may wait this long for others to share its message (every "
        "message costs ~250 billed bytes of MQTT, TLS and TCP/IP framing and ACKs); the "
        "live latency grows by up to this much. 0: each live record goes at once; 3 s "
        "merges the record policy's turns, 2.4 times fewer messages for a live p95 under 5 s "
        "(uplink/README.md, On the air)",
        min=0.0,
        max=300.0,
    )
    ack_timeout_s: float = setting(
        60.0, unit="s", doc="no acknowledgement within this: the publish failed", min=0.1
    )
    idle_s: float = setting(
        1.0, unit="s", doc="outbox poll period when nothing was offered", min=0.01
    )
    retry_initial_s: float = setting(1.0, unit="s", doc="first retry delay", min=0.0)
    retry_max_s: float = setting(60.0, unit="s", doc="cap of the retry delay", min=0.0)
    edr_share: float = setting(
        0.5,
        doc="fraction of the payload bytes the event data recorder's raw chunks may take "
        "while heading records wait (an idle link they may fill; the summary goes first "
        "regardless)",
        min=0.05,
        max=0.95,
    )
    edr_poll_s: float = setting(
        5.0, unit="s", doc="how often the recorder's file is asked for a window to send "
        "when it had none", min=0.01, max=600.0
    )  # fmt: skip

    def __post_init__(self) -> None:
        if self.max_batch_age_s > 0 and self.max_batch_age_s >= self.live_s:
            # Older than live_s a record leaves the live queue for the backlog, which goes
            # at once: the age bound would never be reached.
            raise ValueError(
                f"max_batch_age_s={self.max_batch_age_s} must be below live_s={self.live_s}"
            )


@dataclass(frozen=True)
class UplinkSettings:
    enabled: bool = setting(True, doc="send records to the fleet")
    transport: Literal["modem", "direct"] = setting(
        "modem", doc="modem: the LEON-G100's sockets; direct: the OS network"
    )
    protocol: Literal["mqtt", "http", "traccar"] = setting("mqtt", doc="publisher")
    encoding: Literal["cbor", "json"] = setting(
        "cbor",
        doc="record batches over MQTT and HTTP: cbor, the compact batch of docs/wire.md "
        "(~33 bytes a record), or json, the array of records (~340 bytes each); the fleet "
        "takes both (traccar has its own)",
    )
    socks_port: int = setting(
        0, doc="port of the local SOCKS5 bridge on 127.0.0.1 (0: any free)", min=0, max=65535
    )
    modem: ModemSettings = section(ModemSettings)
    mqtt: MqttSettings = section(MqttSettings)
    http: HttpSettings = section(HttpSettings)
    pump: PumpSettings = section(PumpSettings)
