"""Pydantic models of the HTTP API, for its OpenAPI description.

Incoming records are checked by fleet.schema (which counts every reject by reason); these
models only describe the shapes.
"""

from __future__ import annotations

from pydantic import BaseModel, Field


class Heading(BaseModel):
    """A heading record, version 1 (docs/design.md): degrees, m/s, UTC."""

    v: int = Field(1, description="record version")
    vehicle: str = Field(description="vehicle id: letters, digits, . _ - (1-64)")
    seq: int = Field(ge=0, description="per-vehicle sequence number, unique, survives restarts")
    t: str = Field(description="ISO-8601 UTC time, e.g. 2026-05-01T12:00:00.000Z")
    lat: float | None = Field(None, ge=-90, le=90, description="latitude, deg")
    lon: float | None = Field(None, ge=-180, le=180, description="longitude, deg")
    speed_mps: float | None = Field(None, ge=0, description="ground speed, m/s")
    cog_deg: float | None = Field(None, ge=0, lt=360, description="GPS course over ground")
    heading_deg: float | None = Field(
        None, ge=0, lt=360, description="heading clockwise from true north"
    )
    heading_sigma_deg: float | None = Field(None, ge=0, description="heading 1-sigma, deg")
    pitch_deg: float | None = None
    roll_deg: float | None = None
    gyro_bias_dps: list[float | None] = Field(description="estimated gyro bias x, y, z, deg/s")
    mag_ok: bool = Field(description="magnetometer trusted")
    gps_ok: bool = Field(description="GPS fix valid")
    method: str = Field(description="estimation method (raw, static, paper, fused)")


class State(Heading):
    ingested_at: str = Field(description="server time the record was stored (ISO-8601 UTC)")


class Vehicle(BaseModel):
    vehicle: str
    registered: bool = Field(description="has an HTTP token")
    latest: State | None


class RejectOut(BaseModel):
    index: int | None = Field(description="position in the batch; null: the whole payload")
    reason: str
    detail: str


class Command(BaseModel):
    """A command to one vehicle, as on its MQTT command topic (uplink/commands.py)."""

    v: int = Field(1, description="command version")
    id: str = Field(description="the command's id, 1-64 characters")
    vehicle: str
    kind: str = Field(description="live_tracking")
    until_unix_s: float = Field(description="end of live tracking, Unix s")


class IngestResult(BaseModel):
    accepted: int = Field(description="valid records in the batch (stored or already stored)")
    inserted: int = Field(description="records stored for the first time")
    duplicates: int = Field(description="valid records already stored (resent)")
    rejected: list[RejectOut]
    commands: list[Command] | None = Field(
        None,
        description="commands waiting for this vehicle (only when there are): the car "
        "validates, applies and acknowledges each (POST /api/v1/command-acks)",
    )
