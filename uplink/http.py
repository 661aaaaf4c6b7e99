"""HTTP publishers: record batches (CBOR or JSON) to the fleet endpoint, and Traccar's OsmAnd
protocol.

Both go through the local SOCKS5 bridge (host names resolved on the far side, so https keeps
the real name for SNI and certificate checks) on one kept-alive connection, from a worker
thread (http.client is blocking). A 2xx acknowledges the batch; a 4xx other than 408/429 is
a refusal for good (the pump parks the records and logs it); anything else, a timeout or a
broken connection is retried by the pump with backoff. The fleet's answer lists the records
it refused (`"rejected": [{"index", "reason", "detail"}]`, in a 200 when others were taken,
in a 422 when none was): those are parked with the fleet's reason, one by one, and only the
others count as delivered.

Beside the records' endpoint (`url`, e.g. .../api/v1/records) the fleet has three more,
found by replacing its last path segment: `events` (the driving events, sent by the pump
before the records: `send_events`), `edr` (the event data recorder's windows, one CBOR
message a request, exactly the MQTT edr topic's: `send_edr`; a part counts as accepted only
on a 2xx whose answer says `"stored": true`, a 4xx is a refusal, anything else is retried)
and `command-acks`. An event leaves the event outbox only after a 2xx
whose answer counts it as stored (`accepted` + the refused ones = the events sent); a 2xx
that does not say so (a proxy's page) is retried like a failure, and the fleet stores a
resent event once. A 2xx answer to records or events may carry the commands waiting for this
vehicle (`"commands": [...]`, each the object of the MQTT command topic): each goes through
uplink.commands (`CommandDesk.handle_message`, the MQTT path's checks), is applied, and its
acknowledgement is POSTed to `command-acks`; one that could not be delivered is sent again
before the next request.

Traccar (OsmAnd, port 5055): one request per record,
`?id=<vehicle>&lat=&lon=&timestamp=<unix s>&speed=<knots>&bearing=<heading deg>` plus the
attributes Traccar keeps as they are: pitch, roll, bias_x/y/z (deg/s), heading_sigma, cog,
mag_ok, gps_ok, seq. An unknown device answers 400 (parked).
"""

from __future__ import annotations

import asyncio
import http.client
import json
import math
import socket
import ssl
import threading
import urllib.parse
from typing import Any

import socks

from gyrogate.log import get_logger
from gyrogate.records import HeadingRecord
from gyrogate.uplink.commands import CommandDesk
from gyrogate.uplink.settings import HttpSettings
from gyrogate.uplink.wire import (
    CONTENT_TYPES,
    PublishError,
    PublishRejected,
    UplinkError,
    encode_payload,
)

log = get_logger(__name__)

KNOTS_PER_MPS = 3600.0 / 1852.0
RETRYABLE_4XX = (408, 425, 429)
MAX_COMMANDS_PER_ANSWER = 16  # the fleet sends at most 4; more is not taken from one answer
ANSWERED_IDS_KEPT = 64  # ids of commands whose acknowledgement the fleet has


class _Connection:
    """One kept-alive http.client connection through SOCKS5 (or direct)."""

    def __init__(
        self, url: str, socks_port: int | None, timeout_s: float, ca_file: str = ""
    ) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"not an http(s) URL: {url!r}")
        self.https = parts.scheme == "https"
        self.host = parts.hostname
        self.port = parts.port or (443 if self.https else 80)
        self.path = parts.path or "/"
        self.query = parts.query
        self.socks_port = socks_port
        self.timeout_s = timeout_s
        self.ca_file = ca_file
        self._conn: http.client.HTTPConnection | None = None
        self._lock = threading.Lock()

    def _open(self) -> http.client.HTTPConnection:
        if self.https:
            conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                self.host,
                self.port,
                timeout=self.timeout_s,
                context=ssl.create_default_context(cafile=self.ca_file or None),
            )
        else:
            conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
        if self.socks_port is not None:
            raw = socks.socksocket(socket.AF_INET, socket.SOCK_STREAM)
            raw.set_proxy(socks.SOCKS5, "127.0.0.1", self.socks_port, rdns=True)
            raw.settimeout(self.timeout_s)
            raw.connect((self.host, self.port))
            if self.https:
                ctx = conn._context  # type: ignore[attr-defined]
                raw = ctx.wrap_socket(raw, server_hostname=self.host)
            conn.sock = raw
        return conn

    def request(
        self, method: str, path: str, body: bytes | None, headers: dict[str, str]
    ) -> tuple[int, bytes]:
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._conn is None:
                        self._conn = self._open()
                    self._conn.request(method, path, body=body, headers=headers)
                    resp = self._conn.getresponse()
                    data = resp.read()
                    if resp.getheader("connection", "").lower() == "close":
                        self.close()
                    return resp.status, data
                except (OSError, http.client.HTTPException, socks.ProxyError) as exc:
                    self.close()
                    # A kept-alive connection the server closed meanwhile: one fresh try.
                    if attempt == 1 or not isinstance(
                        exc, http.client.RemoteDisconnected | BrokenPipeError
                    ):
                        raise PublishError(f"{method} {self.host}: {exc}") from exc
        raise PublishError("unreachable")

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None


def refused_records(body: bytes) -> dict[int, str]:
    """The records a fleet answer lists as rejected: index in the batch -> "reason: detail".
    An answer without that list (another server, not JSON) refuses none of them."""
    try:
        doc = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return {}
    rejected = doc.get("rejected") if isinstance(doc, dict) else None
    out: dict[int, str] = {}
    for item in rejected if isinstance(rejected, list) else []:
        if not isinstance(item, dict):
            continue
        index = item.get("index")
        if isinstance(index, int) and not isinstance(index, bool):
            out[index] = f"{item.get('reason', 'rejected')}: {item.get('detail', '')}"[:200]
    return out


def _check_status(status: int, body: bytes, what: str) -> dict[int, str]:
    """The per-record refusals of an accepted batch, or PublishRejected / PublishError."""
    if 200 <= status < 300:
        return refused_records(body)
    text = body[:200].decode("utf-8", "replace")
    if 400 <= status < 500 and status not in RETRYABLE_4XX:
        raise PublishRejected(f"{what}: HTTP {status} {text}", refused_records(body))
    raise PublishError(f"{what}: HTTP {status} {text}")


def sibling_path(path: str, name: str) -> str:
    """`path` with its last segment replaced: /api/v1/records -> /api/v1/<name>."""
    return path.rpartition("/")[0] + "/" + name


def stored_count(body: bytes) -> int | None:
    """How many items a fleet answer says it took (`accepted`); None: it does not say."""
    try:
        doc = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    accepted = doc.get("accepted") if isinstance(doc, dict) else None
    return accepted if isinstance(accepted, int) and not isinstance(accepted, bool) else None


def edr_stored(body: bytes) -> bool:
    """The fleet's answer to an EDR part says it has it (`"stored": true`)."""
    try:
        doc = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return False
    return isinstance(doc, dict) and doc.get("stored") is True


def answer_commands(body: bytes) -> list[object]:
    """The `commands` of a fleet answer (each checked later by uplink.commands); a value
    that is not a list comes back as one item, to be refused and counted there."""
    try:
        doc = json.loads(body)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return []
    if not isinstance(doc, dict) or doc.get("commands") is None:
        return []
    commands = doc["commands"]
    return commands[:MAX_COMMANDS_PER_ANSWER] if isinstance(commands, list) else [commands]


class HttpPublisher:
    """POSTs each batch (CBOR or a JSON array: `encoding`, uplink.wire.encode_payload) to
    settings.url, with its Content-Type; 2xx acknowledges it. Driving events go to the
    `events` endpoint beside it (send_events), the recorder's windows to `edr` (send_edr);
    the commands in the answers go to `commands`
    (uplink.commands.CommandDesk, as over MQTT), their acknowledgements to `command-acks`."""

    max_records = 1000

    def __init__(
        self,
        vehicle: str,
        settings: HttpSettings,
        *,
        socks_port: int | None = None,
        encoding: str = "json",
    ) -> None:
        self.vehicle = vehicle  # the pump checks what it sends against it, as over MQTT
        self.encoding = encoding
        self.batches_by_encoding: dict[str, int] = {}
        if not settings.url:
            raise ValueError("uplink.http.url is empty")
        self._conn = _Connection(settings.url, socks_port, settings.timeout_s, settings.ca_file)
        query = f"?{self._conn.query}" if self._conn.query else ""
        self._records_path = self._conn.path + query
        self._events_path = sibling_path(self._conn.path, "events") + query
        self._acks_path = sibling_path(self._conn.path, "command-acks") + query
        self._edr_path = sibling_path(self._conn.path, "edr") + query
        # settings.token is the token itself here (UplinkService resolves the spec).
        self._headers = {"Content-Type": "application/json"}
        if settings.token:
            self._headers["Authorization"] = f"Bearer {settings.token}"
        self.commands = CommandDesk(vehicle)
        self._acks: dict[str, bytes] = {}  # command id -> its acknowledgement, not yet taken
        self._answered: dict[str, None] = {}  # ids the fleet has the acknowledgement of
        self._acks_lock = asyncio.Lock()  # deliveries run side by side: each ack posted once
        self.acks_sent = 0
        self.acks_refused = 0  # the fleet refused the acknowledgement for good (4xx)
        self.requests = 0
        self.failures = 0
        self.last_status: int | None = None

    def ready(self) -> bool:
        return True

    def status(self) -> dict[str, Any]:
        return {
            "requests": self.requests,
            "failures": self.failures,
            "last": self.last_status,
            "encoding": self.encoding,
            "batches_by_encoding": dict(self.batches_by_encoding),
            "commands": self.commands.status(),
            "acks_sent": self.acks_sent,
            "acks_pending": len(self._acks),
            "acks_refused": self.acks_refused,
        }

    def _request(self, path: str, payload: bytes, content_type: str) -> tuple[int, bytes]:
        headers = {**self._headers, "Content-Type": content_type}
        status, body = self._conn.request("POST", path, payload, headers)
        self.last_status = status
        return status, body

    async def _exchange(self, path: str, payload: bytes, content_type: str) -> tuple[int, bytes]:
        """One request (acknowledgements still owed go first); failures counted."""
        await self._send_acks()
        self.requests += 1
        try:
            return await asyncio.to_thread(self._request, path, payload, content_type)
        except Exception:
            self.failures += 1
            raise

    async def send(self, records: list[HeadingRecord], payload: bytes) -> dict[int, str]:
        payload, encoding = encode_payload(records, payload, self.encoding)
        self.batches_by_encoding[encoding] = self.batches_by_encoding.get(encoding, 0) + 1
        status, body = await self._exchange(self._records_path, payload, CONTENT_TYPES[encoding])
        try:
            refused = _check_status(status, body, "fleet endpoint")
        except UplinkError:
            self.failures += 1
            raise
        await self._take_commands(body)
        return refused

    async def send_events(self, payload: bytes) -> dict[int, str]:
        """A JSON array of event messages (storage.event_outbox) to the events endpoint;
        returns the refused ones (index -> the fleet's reason) once a 2xx said it stored the
        others."""
        sent = len(json.loads(payload))
        status, body = await self._exchange(self._events_path, payload, "application/json")
        try:
            refused = _check_status(status, body, "fleet events endpoint")
            stored = stored_count(body)
            if stored is None or stored + len(refused) != sent:
                raise PublishError(
                    f"fleet events endpoint: HTTP {status} without the count of {sent} "
                    f"events stored: {body[:120].decode('utf-8', 'replace')}"
                )
        except UplinkError:
            self.failures += 1
            raise
        await self._take_commands(body)
        return refused

    async def send_edr(self, payload: bytes) -> None:
        """One message of the recorder's upload (gyrogate.edr_wire, CBOR: the MQTT edr
        topic's bytes) to the edr endpoint; returns once a 2xx answer said it is stored
        (or was already). A 4xx refusal is PublishRejected; anything else PublishError."""
        status, body = await self._exchange(self._edr_path, payload, "application/cbor")
        try:
            _check_status(status, body, "fleet edr endpoint")
            if not edr_stored(body):
                raise PublishError(
                    f"fleet edr endpoint: HTTP {status} without saying the part is stored: "
                    f"{body[:120].decode('utf-8', 'replace')}"
                )
        except UplinkError:
            self.failures += 1
            raise
        await self._take_commands(body)

    async def _take_commands(self, body: bytes) -> None:
        """Validate and apply the commands of an accepted answer (on the event loop, where
        live tracking switches the record policy), then acknowledge them."""
        for item in answer_commands(body):
            cid = item.get("id") if isinstance(item, dict) else None
            if isinstance(cid, str) and (cid in self._acks or cid in self._answered):
                continue  # given again before the fleet had our answer: answered once
            ack = await self.commands.handle_message(item)
            if ack["id"] is not None:  # an answer with no id could name no command
                self._acks[ack["id"]] = json.dumps(ack, separators=(",", ":")).encode()
        await self._send_acks()

    async def _send_acks(self) -> None:
        """POST the acknowledgements owed; one that fails waits for the next request."""
        async with self._acks_lock:
            await self._post_acks()

    async def _post_acks(self) -> None:
        for cid, ack in list(self._acks.items()):
            try:
                status, _ = await asyncio.to_thread(
                    self._request, self._acks_path, ack, "application/json"
                )
            except PublishError as exc:
                log.warning("uplink.command_ack_failed", id=cid, error=str(exc)[:200])
                return
            if 400 <= status < 500 and status not in RETRYABLE_4XX:
                self.acks_refused += 1
                log.warning("uplink.command_ack_refused", id=cid, status=status)
            elif not 200 <= status < 300:
                log.warning("uplink.command_ack_failed", id=cid, status=status)
                return
            else:
                self.acks_sent += 1
            self._acks.pop(cid, None)
            self._answered[cid] = None
            while len(self._answered) > ANSWERED_IDS_KEPT:
                del self._answered[next(iter(self._answered))]


def _num(x: float, digits: int) -> str | None:
    return None if x is None or math.isnan(x) else f"{x:.{digits}f}"


def osmand_query(vehicle: str, r: HeadingRecord) -> str:
    """The OsmAnd query string of one record (Traccar keeps unknown keys as attributes)."""
    fields: dict[str, str | None] = {
        "id": vehicle,
        "timestamp": f"{r.t_unix_s:.3f}",
        "lat": _num(r.lat_deg, 7),
        "lon": _num(r.lon_deg, 7),
        "speed": _num(r.speed_mps * KNOTS_PER_MPS, 2),
        "bearing": _num(r.heading_deg, 2),
        "pitch": _num(r.pitch_deg, 2),
        "roll": _num(r.roll_deg, 2),
        "bias_x": _num(r.gyro_bias_dps[0], 5),
        "bias_y": _num(r.gyro_bias_dps[1], 5),
        "bias_z": _num(r.gyro_bias_dps[2], 5),
        "heading_sigma": _num(r.heading_sigma_deg, 2),
        "cog": _num(r.cog_deg, 2),
        "mag_ok": str(r.mag_ok).lower(),
        "gps_ok": str(r.gps_ok).lower(),
        "seq": str(r.seq),
    }
    return urllib.parse.urlencode({k: v for k, v in fields.items() if v is not None})


class TraccarPublisher:
    """One OsmAnd request per record to settings.traccar_url (device id = vehicle)."""

    max_records = 1

    def __init__(
        self, vehicle: str, settings: HttpSettings, *, socks_port: int | None = None
    ) -> None:
        if not settings.traccar_url:
            raise ValueError("uplink.http.traccar_url is empty")
        self.vehicle = vehicle
        self._conn = _Connection(
            settings.traccar_url, socks_port, settings.timeout_s, settings.ca_file
        )
        self.requests = 0
        self.failures = 0

    def ready(self) -> bool:
        return True

    def status(self) -> dict[str, Any]:
        return {"requests": self.requests, "failures": self.failures}

    def _get(self, record: HeadingRecord) -> None:
        path = self._conn.path + "?" + osmand_query(self.vehicle, record)
        status, body = self._conn.request("POST", path, b"", {"Content-Length": "0"})
        _check_status(status, body, "traccar")

    async def send(self, records: list[HeadingRecord], payload: bytes) -> None:
        for record in records:
            self.requests += 1
            try:
                await asyncio.to_thread(self._get, record)
            except Exception:
                self.failures += 1
                raise
