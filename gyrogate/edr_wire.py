"""The event data recorder's upload on the wire: a window's summary, then its raw blocks.

A car sends a frozen window (storage.edr) to the fleet as CBOR maps ([RFC 8949]) on
`<prefix>/<vehicle>/edr` (QoS 1), the summary first, then the raw blocks in chunks of a few
blocks each (docs/wire.md "EDR upload"):

    {"v": 1, "type": "edr_summary", "vehicle": str, "edr_id": int, "chunks": int,
     "blocks": int, "summary": {the gyrogate-edr-summary v1 object}}
    {"v": 1, "type": "edr_chunk", "vehicle": str, "edr_id": int, "chunk": int,
     "chunks": int, "gyro_range_dps": int, "mounting": [str, str, str],
     "blocks": [[n, phase, n_frames, crc32, words, t_s] or [n, reason], ...]}

`words` and `t_s` are the block's bytes exactly as the car stored them (storage.blockcodec:
N x 12 little-endian uint16, N little-endian float64), `crc32` the stored CRC-32 over both,
so the fleet reassembles the window bit for bit and checks every block. A block the car
found corrupt in its file (a bad card sector: storage.edr_upload checks each before it
builds a chunk) goes as a gap, `[n, reason]` with one of GAP_REASONS and no words, so the
chunk stays valid and the window can complete; a chunk holding a gap is version 2
(GAP_VERSION), one without stays version 1, so a fleet that predates gaps still takes every
clean window. `parse_message` is
the one place a message is validated (the fleet's ingest): it returns the message or raises
EdrWireError with one of EDR_REASONS, never anything else.

[RFC 8949]: https://www.rfc-editor.org/rfc/rfc8949
"""

from __future__ import annotations

import zlib
from typing import Any

import cbor2

from gyrogate.errors import GyrogateError

EDR_WIRE_VERSION = 1
GAP_VERSION = 2  # a chunk with a gap in it; summaries and clean chunks stay version 1
ACCEPTED_VERSIONS = (EDR_WIRE_VERSION, GAP_VERSION)
# bad_crc: the bytes do not match their stored CRC-32; bad_size: words or times are not
# n_frames frames long (the CRC may still match a truncated row)
GAP_REASONS = ("bad_crc", "bad_size")
MAX_MESSAGE_BYTES = 262_144
MAX_CHUNKS = 4096
MAX_BLOCKS_PER_CHUNK = 64
MAX_FRAMES_PER_BLOCK = 8192  # storage.blockcodec.MAX_FRAMES
WORD_BYTES_PER_FRAME = 24  # 12 uint16
TIME_BYTES_PER_FRAME = 8
ID_MAX = 2**63 - 1
SUMMARY_FORMAT = "gyrogate-edr-summary"
EDR_REASONS = (
    "oversize",
    "bad_cbor",
    "bad_message",
    "bad_version",
    "wrong_vehicle",
    "out_of_range",
    "bad_block",
)


RawBlock = tuple[int, str, int, int, bytes, bytes]  # (n, phase, n_frames, crc32, words, t_s)
Gap = tuple[int, str]  # (n, reason): a block the car could not send, one of GAP_REASONS


class EdrWireError(GyrogateError, ValueError):
    """A message the fleet refuses: `reason` is one of EDR_REASONS."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def summary_message(
    vehicle: str, edr_id: int, chunks: int, blocks: int, summary: dict[str, Any]
) -> bytes:
    return cbor2.dumps(
        {
            "v": EDR_WIRE_VERSION,
            "type": "edr_summary",
            "vehicle": vehicle,
            "edr_id": edr_id,
            "chunks": chunks,
            "blocks": blocks,
            "summary": summary,
        }
    )


def chunk_message(
    vehicle: str,
    edr_id: int,
    chunk: int,
    chunks: int,
    gyro_range_dps: int,
    mounting: list[str],
    blocks: list[RawBlock | Gap],
) -> bytes:
    """blocks: (n, phase, n_frames, crc32, words, t_s) as stored, or (n, reason) for a gap."""
    has_gap = any(len(b) == 2 for b in blocks)
    return cbor2.dumps(
        {
            "v": GAP_VERSION if has_gap else EDR_WIRE_VERSION,
            "type": "edr_chunk",
            "vehicle": vehicle,
            "edr_id": edr_id,
            "chunk": chunk,
            "chunks": chunks,
            "gyro_range_dps": gyro_range_dps,
            "mounting": list(mounting),
            "blocks": [list(b) for b in blocks],
        }
    )


def _int(obj: dict[str, Any], key: str, lo: int, hi: int, reason: str = "bad_message") -> int:
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise EdrWireError("bad_message", f"{key} must be an integer, got {v!r}"[:200])
    if not lo <= v <= hi:
        raise EdrWireError(reason, f"{key}={v} not in {lo}..{hi}")
    return v


def parse_message(payload: bytes, expected_vehicle: str) -> dict[str, Any]:
    """One message published under `expected_vehicle`'s topic, checked: the decoded map
    (blocks as tuples; a chunk's gaps apart in `gaps`, (n, reason)), or EdrWireError."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise EdrWireError("oversize", f"{len(payload)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        obj = cbor2.loads(payload)
    except (cbor2.CBORDecodeError, ValueError, TypeError, RecursionError, OverflowError) as exc:
        raise EdrWireError("bad_cbor", f"not one CBOR item: {exc}"[:200]) from None
    if not isinstance(obj, dict):
        raise EdrWireError("bad_message", "not a CBOR map")
    version = obj.get("v")
    if isinstance(version, bool) or version not in ACCEPTED_VERSIONS:
        raise EdrWireError("bad_version", f"v={version!r}, expected one of {ACCEPTED_VERSIONS}")
    if obj.get("vehicle") != expected_vehicle:
        raise EdrWireError(
            "wrong_vehicle", f"for {obj.get('vehicle')!r} under {expected_vehicle!r}'s topic"[:200]
        )
    kind = obj.get("type")
    edr_id = _int(obj, "edr_id", 1, ID_MAX)
    chunks = _int(obj, "chunks", 1, MAX_CHUNKS, "out_of_range")
    out: dict[str, Any] = {
        "type": kind,
        "vehicle": expected_vehicle,
        "edr_id": edr_id,
        "chunks": chunks,
    }
    if kind == "edr_summary":
        if version != EDR_WIRE_VERSION:
            raise EdrWireError("bad_version", f"summary v={version!r}, expected 1")
        summary = obj.get("summary")
        if not isinstance(summary, dict) or summary.get("format") != SUMMARY_FORMAT:
            raise EdrWireError("bad_message", f"summary must be a {SUMMARY_FORMAT} object")
        if summary.get("v") != 1:
            raise EdrWireError("bad_version", f"summary v={summary.get('v')!r}, expected 1")
        out["blocks"] = _int(obj, "blocks", 1, MAX_CHUNKS * MAX_BLOCKS_PER_CHUNK, "out_of_range")
        out["summary"] = summary
        return out
    if kind != "edr_chunk":
        raise EdrWireError("bad_message", f"type {kind!r} is not edr_summary nor edr_chunk")
    out["chunk"] = _int(obj, "chunk", 0, chunks - 1, "out_of_range")
    out["gyro_range_dps"] = _int(obj, "gyro_range_dps", 1, 10_000)
    mounting = obj.get("mounting")
    if not (
        isinstance(mounting, list)
        and len(mounting) == 3
        and all(isinstance(m, str) and 1 <= len(m) <= 8 for m in mounting)
    ):
        raise EdrWireError("bad_message", "mounting must be three axis names")
    out["mounting"] = mounting
    blocks = obj.get("blocks")
    if not isinstance(blocks, list) or not 1 <= len(blocks) <= MAX_BLOCKS_PER_CHUNK:
        raise EdrWireError("bad_message", f"blocks must be an array of 1..{MAX_BLOCKS_PER_CHUNK}")
    good: list[RawBlock] = []
    gaps: list[Gap] = []
    for i, b in enumerate(blocks):
        if isinstance(b, list) and len(b) == 2:
            if version != GAP_VERSION:
                raise EdrWireError("bad_block", f"block {i}: a gap in a version {version} chunk")
            gaps.append(_gap(b, i))
        else:
            good.append(_block(b, i))
    ns = [g[0] for g in good] + [g[0] for g in gaps]
    if len(set(ns)) != len(ns):
        raise EdrWireError("bad_block", "a block index appears twice in the chunk")
    out["blocks"] = good
    out["gaps"] = gaps
    return out


def _gap(b: list[Any], i: int) -> Gap:
    n, reason = b
    if isinstance(n, bool) or not isinstance(n, int):
        raise EdrWireError("bad_block", f"gap {i}: n must be an integer")
    if not 0 <= n <= MAX_CHUNKS * MAX_BLOCKS_PER_CHUNK or reason not in GAP_REASONS:
        raise EdrWireError("bad_block", f"gap {i}: n={n} or reason={reason!r}"[:200])
    return (n, reason)


def _block(b: Any, i: int) -> RawBlock:
    if not isinstance(b, list) or len(b) != 6:
        raise EdrWireError("bad_block", f"block {i}: not an array of 6")
    n, phase, n_frames, crc, words, t_s = b
    ints = (n, n_frames, crc)
    if any(isinstance(x, bool) or not isinstance(x, int) for x in ints):
        raise EdrWireError("bad_block", f"block {i}: n, n_frames and crc32 must be integers")
    if not 0 <= n <= MAX_CHUNKS * MAX_BLOCKS_PER_CHUNK or phase not in ("pre", "post"):
        raise EdrWireError("bad_block", f"block {i}: n={n} or phase={phase!r} out of range")
    if not 1 <= n_frames <= MAX_FRAMES_PER_BLOCK or not 0 <= crc < 2**32:
        raise EdrWireError("bad_block", f"block {i}: n_frames={n_frames} or crc32 out of range")
    if not isinstance(words, bytes) or len(words) != n_frames * WORD_BYTES_PER_FRAME:
        raise EdrWireError("bad_block", f"block {i}: words are not {n_frames} frames")
    if not isinstance(t_s, bytes) or len(t_s) != n_frames * TIME_BYTES_PER_FRAME:
        raise EdrWireError("bad_block", f"block {i}: times are not {n_frames} frames")
    # the stored checksum (storage.blockcodec.block_crc32): words, then times
    if zlib.crc32(t_s, zlib.crc32(words)) & 0xFFFFFFFF != crc:
        raise EdrWireError("bad_block", f"block {i} (n={n}): checksum mismatch")
    return (n, phase, n_frames, crc, words, t_s)
