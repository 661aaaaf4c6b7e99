"""What the publishers put on the wire, and the interface the pump drives them through.

A batch is a JSON array of heading records (gyrogate.record_rules, version 1), compact
separators, UTF-8: `[{"v":1,"vehicle":...,"seq":N,...},...]`. The fleet side takes either an
array or a single object and deduplicates on (vehicle, seq).
"""

from __future__ import annotations

import json
from typing import Protocol

from gyrogate.errors import GyrogateError
from gyrogate.records import HeadingRecord


class UplinkError(GyrogateError):
    """Base of the errors a publisher raises about a batch."""


class PublishError(UplinkError):
    """The batch may not have arrived: keep it and try again later."""


class PublishRejected(UplinkError):
    """The server refused the batch for good (4xx, not authorised): park it.

    reasons: the server's reason per record (index in the batch -> text) where it gave one;
    the other records are parked with the message."""

    def __init__(self, message: str, reasons: dict[int, str] | None = None) -> None:
        super().__init__(message)
        self.reasons = dict(reasons or {})


class Publisher(Protocol):
    max_records: int  # records per batch the publisher can take (1: one request each)

    def ready(self) -> bool:
        """True when a send can start now (connected)."""
        ...

    async def send(self, records: list[HeadingRecord], payload: bytes) -> dict[int, str] | None:
        """Deliver one batch; returns when the server acknowledged it, with the records it
        refused inside the accepted batch (index in the batch -> reason; None or empty:
        it took all). The refused ones are parked, the others deleted from the outbox."""
        ...

    def status(self) -> dict: ...


def encode_wire(obj: dict) -> bytes:
    """One record's wire object (HeadingRecord.to_wire) as compact JSON."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_record(record: HeadingRecord) -> bytes:
    return encode_wire(record.to_wire())


def encode_batch(encoded: list[bytes]) -> bytes:
    return b"[" + b",".join(encoded) + b"]"


def decode_batch(payload: bytes) -> list[dict]:
    obj = json.loads(payload)
    return obj if isinstance(obj, list) else [obj]
