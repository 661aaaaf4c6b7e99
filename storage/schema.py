"""The database schema, current version (docs/design.md "Storage"), as SQLAlchemy Core tables.

One database holds one recording: raw IMU blocks, GPS fixes, heading records and the uplink
outbox. The same tables run on SQLite (the car) and PostgreSQL (the fleet side).
`migrations.py` builds these tables step by step from an empty or older database; a test
reflects a migrated database and compares it with this module, so the two cannot drift.

Times are UTC Unix seconds (float64). Angles in degrees, speeds in m/s. SQLite stores NaN as
NULL, so the nullable float columns read back NULL as NaN.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Double,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    PrimaryKeyConstraint,
    String,
    Table,
    Text,
)

# On SQLite an INTEGER PRIMARY KEY is the rowid itself: no second index per row. PostgreSQL
# gets a 64-bit key.
RowId = BigInteger().with_variant(Integer(), "sqlite")

metadata = MetaData()

schema_version = Table(
    "schema_version",
    metadata,
    Column("version", Integer, primary_key=True, autoincrement=False),
    Column("description", Text, nullable=False),
    Column("applied_s", Double, nullable=False),
)

# Named 64-bit values that must survive the rows they describe, e.g. the highest evicted
# block seq, so that seq keeps increasing after retention removed every block.
counters = Table(
    "counters",
    metadata,
    Column("name", String(100), primary_key=True),
    Column("value", BigInteger, nullable=False),
)

# The acquisition configuration a block was recorded with; one row per distinct config.
config_snapshots = Table(
    "config_snapshots",
    metadata,
    Column("id", RowId, primary_key=True, autoincrement=True),
    Column("digest", String(64), nullable=False, unique=True),
    Column("created_s", Double, nullable=False),
    Column("rate_hz", Double, nullable=False),
    Column("sample_rate_hz", Double, nullable=False),
    Column("gyro_range_dps", Integer, nullable=False),
    Column("filter_taps", Integer, nullable=False),
    Column("mounting", String(32), nullable=False),
)

# One row per 40-frame block: blockcodec.py defines the blobs and the checksum.
blocks = Table(
    "blocks",
    metadata,
    Column("seq", RowId, primary_key=True, autoincrement=False),
    Column("t_first_s", Double, nullable=False),
    Column("t_last_s", Double, nullable=False),
    Column("n_frames", Integer, nullable=False),
    Column("words", LargeBinary, nullable=False),
    Column("t_s", LargeBinary, nullable=False),
    Column("crc32", BigInteger, nullable=False),
    Column("config_id", RowId, ForeignKey("config_snapshots.id"), nullable=True),
)
Index("ix_blocks_t_first_s", blocks.c.t_first_s)

fixes = Table(
    "fixes",
    metadata,
    Column("id", RowId, primary_key=True, autoincrement=True),
    Column("t_s", Double, nullable=False),
    Column("lat_deg", Double),
    Column("lon_deg", Double),
    Column("alt_m", Double),
    Column("speed_mps", Double),
    Column("course_deg", Double),
    Column("valid", Boolean, nullable=False),
    Column("hdop", Double),
    Column("sats", Integer, nullable=False),
)
Index("ix_fixes_t_s", fixes.c.t_s)

# Heading records (gyrogate.records.HeadingRecord); (vehicle, seq) is unique.
headings = Table(
    "headings",
    metadata,
    Column("vehicle", String(64), nullable=False),
    Column("seq", BigInteger, nullable=False),
    Column("v", Integer, nullable=False),
    Column("t_s", Double, nullable=False),
    Column("lat_deg", Double),
    Column("lon_deg", Double),
    Column("speed_mps", Double),
    Column("cog_deg", Double),
    Column("heading_deg", Double),
    Column("heading_sigma_deg", Double),
    Column("pitch_deg", Double),
    Column("roll_deg", Double),
    Column("bias_x_dps", Double),
    Column("bias_y_dps", Double),
    Column("bias_z_dps", Double),
    Column("mag_ok", Boolean, nullable=False),
    Column("gps_ok", Boolean, nullable=False),
    Column("method", String(16), nullable=False),
    PrimaryKeyConstraint("vehicle", "seq", name="pk_headings"),
)
Index("ix_headings_t_s", headings.c.t_s)

# Records not yet acknowledged by the server. A row is deleted only on acknowledgement; a
# parked row (the server refused it for good) stays, unsent, and is never evicted.
outbox = Table(
    "outbox",
    metadata,
    Column("vehicle", String(64), nullable=False),
    Column("seq", BigInteger, nullable=False),
    Column("enqueued_s", Double, nullable=False),
    Column("attempts", Integer, nullable=False),
    Column("parked", Boolean, nullable=False),
    Column("last_attempt_s", Double),
    Column("last_error", Text),
    PrimaryKeyConstraint("vehicle", "seq", name="pk_outbox"),
    ForeignKeyConstraint(
        ["vehicle", "seq"], ["headings.vehicle", "headings.seq"], name="fk_outbox_headings"
    ),
)

TABLES = (schema_version, counters, config_snapshots, blocks, fixes, headings, outbox)
