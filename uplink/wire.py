"""What the publishers put on the wire, and the interface the pump drives them through.

A batch is, with `uplink.encoding = "json"`, a JSON array of heading records
(gyrogate.record_rules, version 1), compact separators, UTF-8:
`[{"v":1,"vehicle":...,"seq":N,...},...]`; with "cbor" (the default), the compact batch of
docs/wire.md (gyrogate.wire_cbor, ~33 bytes a record instead of ~340). The fleet tells them
apart by the first byte (fleet.wire_decode), takes either, and deduplicates on (vehicle,
seq). The pump budgets and validates in JSON; a publisher re-encodes each batch it is given
(`encode_payload`), so the records, their order and their indexes in the fleet's answer are
the same in both encodings.
"""

from __future__ import annotations

import json
from typing import Any, Protocol

from gyrogate import wire_cbor
from gyrogate.errors import GyrogateError
from gyrogate.records import HeadingRecord

ENCODINGS = ("cbor", "json")
CONTENT_TYPES = {"cbor": "application/cbor", "json": "application/json"}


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

    def status(self) -> dict[str, Any]: ...


def encode_wire(obj: dict[str, Any]) -> bytes:
    """One record's wire object (HeadingRecord.to_wire) as compact JSON."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_record(record: HeadingRecord) -> bytes:
    return encode_wire(record.to_wire())


def encode_batch(encoded: list[bytes]) -> bytes:
    return b"[" + b",".join(encoded) + b"]"


def decode_batch(payload: bytes) -> list[dict[str, Any]]:
    """The records of a batch in either encoding (the fleet's rule: CBOR starts with 0x86)."""
    if payload[:1] == b"\x86":
        return wire_cbor.decode_batch(payload)
    obj = json.loads(payload)
    return obj if isinstance(obj, list) else [obj]


def encode_payload(
    records: list[HeadingRecord], json_payload: bytes, encoding: str
) -> tuple[bytes, str]:
    """(payload, encoding used) of one batch. CBOR needs one vehicle and one method per batch
    and values inside its table (docs/wire.md); a batch that is not (a backlog across a
    change of estimator, say) goes as the JSON the pump made, which the fleet takes as well."""
    if encoding != "cbor" or not records:
        return json_payload, "json"
    if len({(r.vehicle, r.method) for r in records}) != 1:
        return json_payload, "json"
    try:
        return wire_cbor.encode_batch([r.to_wire() for r in records]), "cbor"
    except wire_cbor.WireError:
        return json_payload, "json"
