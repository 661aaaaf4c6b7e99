"""Adapters running published orientation filters on our data, for side-by-side comparison.

Each peer gets the same IMU series (FRD body frame; deg/s, g, gauss) and the same declination,
converted once to the units its authors' API expects, and is configured as its authors
recommend. Each returns a HeadingSeries like our own methods: heading clockwise from true north.

- `vqf`: VQF (Laidig & Seel 2023), package `vqf`, its C++ online filter through `VQF.updateBatch`
  with the default parameters. Inputs rad/s, m/s^2, mag in any unit. Its quaternion rotates
  body to an ENU Earth frame (z up) whose y axis points to magnetic north.
- `fusion`: x-io Fusion, package `imufusion`: the AHRS with its gyroscope bias correction
  (`imufusion.Bias`, formerly `Offset`), with the README's recommended settings: gain 0.5,
  acceleration and magnetic rejection 10 deg, rejection timeout 5 s, the gyroscope's datasheet
  range. Inputs deg/s, g, mag in any unit; we use its NED convention, which matches FRD data
  with az = -1 at rest. imufusion 1.3.3's AhrsSettings ignores some constructor keyword
  arguments (convention, at least), so every setting is assigned after construction and read
  back.
- `madgwick`: Madgwick's MARG gradient-descent filter, package `ahrs` (`ahrs.filters.Madgwick`),
  default MARG gain 0.041. Inputs rad/s, m/s^2, mag in any unit. Its Earth frame has z along the
  measured specific force (up) and x along horizontal magnetic north: NWU.

- `pyins`: the GPS-aided peer, pyins' feedback EKF with GNSS position and velocity, the land
  vehicle's non-holonomic constraint and gyro and accelerometer bias states
  (gyrogate.bench.peer_ins). It needs the GPS it is fed and the IMU's specification, both told
  through PeerOptions; it has no magnetometer.

Magnetometer loss (NaN rows) is passed to each magnetometer peer as its authors'
no-magnetometer update.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

from .peer_ins import InsSensorSpec, run_ins

STANDARD_GRAVITY_MPS2 = 9.80665

# Earth-frame change of basis into NED, applied on the left of a body-to-Earth rotation matrix.
_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_NWU_TO_NED = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class PeerOptions:
    """What a peer is told about the drive.

    declination_deg: east positive (deg), added to each peer's magnetic heading; None as 0.
    gyro_range_dps: the gyroscope's datasheet range (deg/s), for Fusion's angular rate recovery
        (ADIS16405: 300, VN-100: 2000).

    gps: the GPS as fed under the protocol (GPS-aided peers only; None: no GPS).
    ins_spec: the IMU's noise and bias specification (the INS peer's sensor models).
    """

    declination_deg: float | None = 0.0
    gyro_range_dps: float = 2000.0
    gps: GpsSeries | None = None
    ins_spec: InsSensorSpec | None = None


@dataclass(frozen=True)
class Peer:
    name: str
    package: str
    run: Callable[[ImuSeries, PeerOptions], HeadingSeries]
    gps_aided: bool = False


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions w,x,y,z to (N, 3, 3) rotation matrices R (v' = R v)."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def attitude_from_ned_matrix(
    r_ned_body: np.ndarray, declination_deg: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading (clockwise from true north, [0, 360)), pitch and roll (deg) from (N, 3, 3)
    body(FRD)-to-NED rotations whose north is magnetic north."""
    r = r_ned_body
    heading = np.degrees(np.arctan2(r[:, 1, 0], r[:, 0, 0])) + (declination_deg or 0.0)
    pitch = np.degrees(-np.arcsin(np.clip(r[:, 2, 0], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(r[:, 2, 1], r[:, 2, 2]))
    return np.mod(heading, 360.0), pitch, roll


def _series(
    imu: ImuSeries, r_ned_body: np.ndarray, bias_dps: np.ndarray | None, opts: PeerOptions
) -> HeadingSeries:
    heading, pitch, roll = attitude_from_ned_matrix(r_ned_body, opts.declination_deg)
    n = len(imu)
    return HeadingSeries(
        t_s=imu.t_s.copy(),
        heading_deg=heading,
        pitch_deg=pitch,
        roll_deg=roll,
        bias_dps=bias_dps if bias_dps is not None else np.full((n, 3), np.nan),
        heading_sigma_deg=np.full(n, np.nan),
    )


def nominal_period_s(t_s: np.ndarray) -> float:
    """The median sample interval (s): fixed-rate filters get this, jitter and all."""
    return float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.01


def _mag_runs(mag_ok: np.ndarray) -> list[tuple[int, int, bool]]:
    """Consecutive runs (start, stop, has_mag) of magnetometer presence."""
    if len(mag_ok) == 0:
        return []
    edges = np.flatnonzero(np.diff(mag_ok.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    stops = np.concatenate([edges, [len(mag_ok)]])
    return [(int(a), int(b), bool(mag_ok[a])) for a, b in zip(starts, stops, strict=True)]


def run_vqf(imu: ImuSeries, opts: PeerOptions) -> HeadingSeries:
    import vqf

    ts = nominal_period_s(imu.t_s)
    gyr = np.ascontiguousarray(np.radians(imu.gyro_dps))
    acc = np.ascontiguousarray(imu.accel_g * STANDARD_GRAVITY_MPS2)
    mag = np.ascontiguousarray(imu.mag_gauss)
    f = vqf.VQF(ts)
    quats = np.empty((len(imu), 4))
    bias = np.empty((len(imu), 3))
    for start, stop, has_mag in _mag_runs(np.isfinite(mag).all(axis=1)):
        if has_mag:
            out = f.updateBatch(gyr[start:stop], acc[start:stop], mag[start:stop])
            quats[start:stop] = out["quat9D"]
        else:
            out = f.updateBatch(gyr[start:stop], acc[start:stop])
            # Without magnetometer VQF keeps its last 6D-to-9D heading offset delta.
            half = 0.5 * f.getDelta()
            q6 = out["quat6D"]
            dq = np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
            quats[start:stop] = _quat_mul(dq, q6)
        bias[start:stop] = np.degrees(out["bias"])
    r = np.einsum("ij,njk->nik", _ENU_TO_NED, quat_to_matrix(quats))
    return _series(imu, r, bias, opts)


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """p (4,) times each row of q (N, 4), w,x,y,z."""
    w1, x1, y1, z1 = p
    w2, x2, y2, z2 = q.T
    return np.column_stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def fusion_settings(rate_hz: float, gyro_range_dps: float):  # -> imufusion.AhrsSettings
    """The README's recommended AHRS settings, assigned attribute by attribute and verified."""
    import imufusion

    s = imufusion.AhrsSettings()
    wanted = {
        "sample_rate": rate_hz,
        "convention": imufusion.CONVENTION_NED,
        "gain": 0.5,
        "gyroscope_range": gyro_range_dps,
        "acceleration_rejection": 10.0,
        "magnetic_rejection": 10.0,
        "rejection_timeout": 5.0,  # seconds in 1.3.x (measured: 5 -> 500 samples at 100 Hz)
    }
    for name, value in wanted.items():
        setattr(s, name, value)
    for name, value in wanted.items():
        got = getattr(s, name)
        if abs(float(got) - float(value)) > 1e-3 * max(1.0, abs(float(value))):
            raise RuntimeError(f"imufusion ignored setting {name}={value} (reads {got})")
    return s


def run_fusion(imu: ImuSeries, opts: PeerOptions) -> HeadingSeries:
    import imufusion

    period = nominal_period_s(imu.t_s)
    rate_hz = 1.0 / period
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(fusion_settings(rate_hz, opts.gyro_range_dps))
    bias = imufusion.Bias()
    bias_settings = imufusion.BiasSettings()
    bias_settings.sample_rate = rate_hz
    bias.set_settings(bias_settings)

    gyro = np.ascontiguousarray(imu.gyro_dps, dtype=float)
    accel = np.ascontiguousarray(imu.accel_g, dtype=float)
    mag = np.ascontiguousarray(imu.mag_gauss, dtype=float)
    mag_ok = np.isfinite(mag).all(axis=1)
    dt = np.diff(imu.t_s, prepend=imu.t_s[0] - period)
    dt = np.where(dt > 0, dt, period)
    n = len(imu)
    quats = np.empty((n, 4))
    offsets = np.empty((n, 3))
    for i in range(n):
        g = bias.update(gyro[i])
        ahrs.set_sample_period(dt[i])
        if mag_ok[i]:
            ahrs.update(g, accel[i], mag[i])
        else:
            ahrs.update_no_magnetometer(g, accel[i])
        quats[i] = ahrs.get_quaternion()
        offsets[i] = bias.get_offset()
    # NED convention: the quaternion already rotates body FRD into NED.
    return _series(imu, quat_to_matrix(quats), offsets, opts)


def _nwu_initial_quaternion(acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
    """Body-to-NWU quaternion (w,x,y,z) from one accelerometer and magnetometer reading
    (TRIAD), so the filter starts where its own Earth frame says it is."""
    up = acc / np.linalg.norm(acc)
    if not np.isfinite(mag).all() or np.linalg.norm(mag) == 0:
        mag = np.array([1.0, 0.0, 0.0])
    west = np.cross(up, mag)
    west /= np.linalg.norm(west)
    north = np.cross(west, up)
    r = np.vstack([north, west, up])  # rows: Earth axes in body coordinates -> R_earth_body
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    if w < 1e-6:
        # Near 180 degrees: fall back on the largest diagonal term.
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2.0
        q = np.zeros(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
        return q / np.linalg.norm(q)
    k = 4.0 * w
    return np.array([w, (r[2, 1] - r[1, 2]) / k, (r[0, 2] - r[2, 0]) / k, (r[1, 0] - r[0, 1]) / k])


def run_madgwick(imu: ImuSeries, opts: PeerOptions) -> HeadingSeries:
    from ahrs.filters import Madgwick

    period = nominal_period_s(imu.t_s)
    gyr = np.radians(imu.gyro_dps)
    acc = imu.accel_g * STANDARD_GRAVITY_MPS2
    mag = np.nan_to_num(imu.mag_gauss, nan=0.0)  # all-zero: ahrs falls back to updateIMU
    dt = np.diff(imu.t_s, prepend=imu.t_s[0] - period)
    dt = np.where(dt > 0, dt, period)
    f = Madgwick(frequency=1.0 / period)
    n = len(imu)
    quats = np.empty((n, 4))
    q = _nwu_initial_quaternion(acc[0], imu.mag_gauss[0])
    for i in range(n):
        q = f.updateMARG(q, gyr=gyr[i], acc=acc[i], mag=mag[i], dt=dt[i])
        quats[i] = q
    r = np.einsum("ij,njk->nik", _NWU_TO_NED, quat_to_matrix(quats))
    return _series(imu, r, None, opts)


def run_pyins(imu: ImuSeries, opts: PeerOptions) -> HeadingSeries:
    gps = opts.gps if opts.gps is not None else GpsSeries.empty()
    return run_ins(imu, gps, opts.ins_spec or InsSensorSpec())


PEERS: dict[str, Peer] = {
    "vqf": Peer("vqf", "vqf", run_vqf),
    "fusion": Peer("fusion", "imufusion", run_fusion),
    "madgwick": Peer("madgwick", "ahrs", run_madgwick),
    "pyins": Peer("pyins", "pyins", run_pyins, gps_aided=True),
}


def peer_available(name: str) -> bool:
    """True when the peer's package is installed (they are the `bench` extra)."""
    return importlib.util.find_spec(PEERS[name].package) is not None


def run_peer(name: str, imu: ImuSeries, opts: PeerOptions) -> HeadingSeries:
    return PEERS[name].run(imu, opts)
