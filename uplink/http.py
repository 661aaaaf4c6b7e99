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
from gyrogate.uplink.settings import HttpSettings
from gyrogate.uplink.wire import CONTENT_TYPES, PublishError, PublishRejected, encode_payload

log = get_logger(__name__)

KNOTS_PER_MPS = 3600.0 / 1852.0
RETRYABLE_4XX = (408, 425, 429)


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


class HttpPublisher:
    """POSTs each batch (CBOR or a JSON array: `encoding`, uplink.wire.encode_payload) to
    settings.url, with its Content-Type; 2xx acknowledges it."""

    max_records = 1000

    def __init__(
        self, settings: HttpSettings, *, socks_port: int | None = None, encoding: str = "json"
    ) -> None:
        self.encoding = encoding
        self.batches_by_encoding: dict[str, int] = {}
        if not settings.url:
            raise ValueError("uplink.http.url is empty")
        self._conn = _Connection(settings.url, socks_port, settings.timeout_s, settings.ca_file)
        # settings.token is the token itself here (UplinkService resolves the spec).
        self._headers = {"Content-Type": "application/json"}
        if settings.token:
            self._headers["Authorization"] = f"Bearer {settings.token}"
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
        }

    def _post(self, payload: bytes, encoding: str) -> dict[int, str]:
        path = self._conn.path + (f"?{self._conn.query}" if self._conn.query else "")
        headers = {**self._headers, "Content-Type": CONTENT_TYPES[encoding]}
        status, body = self._conn.request("POST", path, payload, headers)
        self.last_status = status
        return _check_status(status, body, "fleet endpoint")

    async def send(self, records: list[HeadingRecord], payload: bytes) -> dict[int, str]:
        self.requests += 1
        payload, encoding = encode_payload(records, payload, self.encoding)
        self.batches_by_encoding[encoding] = self.batches_by_encoding.get(encoding, 0) + 1
        try:
            return await asyncio.to_thread(self._post, payload, encoding)
        except Exception:
            self.failures += 1
            raise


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
