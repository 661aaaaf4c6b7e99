"""Between the value types and the table rows: NaN inside, NULL in the database.

Every float column that may hold "no value" is NULL in the row and NaN in the record or fix,
so that SQL aggregates and indexes never see a NaN, and arrays built from the values stay
float.
"""

from __future__ import annotations

import time
from typing import Any, TypeAlias

from sqlalchemy import Row

from gyrogate.floats import nan_if_none, none_if_nan
from gyrogate.records import GpsFix, HeadingRecord
from gyrogate.storage.models import ImuConfig

# A result row of any shape (SQLAlchemy types rows by their column types).
AnyRow: TypeAlias = "Row[*tuple[Any, ...]]"


def config_row(config: ImuConfig, digest: str) -> dict[str, Any]:
    return {
        "digest": digest,
        "created_s": time.time(),
        "rate_hz": config.rate_hz,
        "sample_rate_hz": config.sample_rate_hz,
        "gyro_range_dps": config.gyro_range_dps,
        "filter_taps": config.filter_taps,
        "mounting": ",".join(config.mounting),
    }


def config_from_row(r: AnyRow) -> ImuConfig:
    x, y, z = r.mounting.split(",")
    return ImuConfig(r.rate_hz, r.sample_rate_hz, r.gyro_range_dps, r.filter_taps, (x, y, z))


def fix_row(f: GpsFix) -> dict[str, Any]:
    return {
        "t_s": float(f.t_unix_s),
        "lat_deg": none_if_nan(f.lat_deg),
        "lon_deg": none_if_nan(f.lon_deg),
        "alt_m": none_if_nan(f.alt_m),
        "speed_mps": none_if_nan(f.speed_mps),
        "course_deg": none_if_nan(f.course_deg),
        "valid": bool(f.valid),
        "hdop": none_if_nan(f.hdop),
        "sats": int(f.num_sats),
    }


def fix_from_row(r: AnyRow) -> GpsFix:
    return GpsFix(
        r.t_s,
        nan_if_none(r.lat_deg),
        nan_if_none(r.lon_deg),
        nan_if_none(r.alt_m),
        nan_if_none(r.speed_mps),
        nan_if_none(r.course_deg),
        bool(r.valid),
        nan_if_none(r.hdop),
        int(r.sats),
    )


def heading_row(record: HeadingRecord, seq: int) -> dict[str, Any]:
    bx, by, bz = record.gyro_bias_dps
    return {
        "vehicle": record.vehicle,
        "seq": seq,
        "v": record.v,
        "t_s": float(record.t_unix_s),
        "lat_deg": none_if_nan(record.lat_deg),
        "lon_deg": none_if_nan(record.lon_deg),
        "speed_mps": none_if_nan(record.speed_mps),
        "cog_deg": none_if_nan(record.cog_deg),
        "heading_deg": none_if_nan(record.heading_deg),
        "heading_sigma_deg": none_if_nan(record.heading_sigma_deg),
        "pitch_deg": none_if_nan(record.pitch_deg),
        "roll_deg": none_if_nan(record.roll_deg),
        "bias_x_dps": none_if_nan(bx),
        "bias_y_dps": none_if_nan(by),
        "bias_z_dps": none_if_nan(bz),
        "mag_ok": bool(record.mag_ok),
        "gps_ok": bool(record.gps_ok),
        "method": record.method,
    }


def record_from_row(r: AnyRow) -> HeadingRecord:
    return HeadingRecord(
        vehicle=r.vehicle,
        seq=int(r.seq),
        v=int(r.v),
        t_unix_s=float(r.t_s),
        lat_deg=nan_if_none(r.lat_deg),
        lon_deg=nan_if_none(r.lon_deg),
        speed_mps=nan_if_none(r.speed_mps),
        cog_deg=nan_if_none(r.cog_deg),
        heading_deg=nan_if_none(r.heading_deg),
        heading_sigma_deg=nan_if_none(r.heading_sigma_deg),
        pitch_deg=nan_if_none(r.pitch_deg),
        roll_deg=nan_if_none(r.roll_deg),
        gyro_bias_dps=(
            nan_if_none(r.bias_x_dps),
            nan_if_none(r.bias_y_dps),
            nan_if_none(r.bias_z_dps),
        ),
        mag_ok=bool(r.mag_ok),
        gps_ok=bool(r.gps_ok),
        method=r.method,
    )
