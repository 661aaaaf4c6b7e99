"""What the publishers put on the wire, and the interface the pump drives them through.

A batch is a JSON array of heading records (DESIGN.md "Heading record", version 1), compact
separators, UTF-8: `[{"v":1,"vehicle":...,"seq":N,...},...]`. The fleet side takes either an
array or a single object and deduplicates on (vehicle, seq).
"""

from __future__ import annotations

import json
from typing import Protocol

from gyrogate.records import HeadingRecord


class PublishError(Exception):
    """The batch may not have arrived: keep it and try again later."""


class PublishRejected(Exception):
    """The server refused the batch for good (4xx, not authorised): park it."""


class Publisher(Protocol):
    max_records: int  # records per batch the publisher can take (1: one request each)

    def ready(self) -> bool:
        """True when a send can start now (connected)."""
        ...

    async def send(self, records: list[HeadingRecord], payload: bytes) -> None:
        """Deliver one batch; returns when the server acknowledged it."""
        ...

    def status(self) -> dict: ...


def encode_record(record: HeadingRecord) -> bytes:
    return json.dumps(record.to_wire(), separators=(",", ":"), allow_nan=False).encode()


def encode_batch(encoded: list[bytes]) -> bytes:
    return b"[" + b",".join(encoded) + b"]"


def decode_batch(payload: bytes) -> list[dict]:
    obj = json.loads(payload)
    return obj if isinstance(obj, list) else [obj]
