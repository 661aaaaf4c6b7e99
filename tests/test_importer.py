"""VN-100 importer: units, frames, derived GPS course, bad rows, the command line."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.bench.drives import default_data_dir
from gyrogate.cli import main
from gyrogate.csvio import read_gps_csv, read_imu_csv
from gyrogate.estimator.angles import angle_diff_deg, circular_median_deg
from gyrogate.importers import (
    EARTH_RADIUS_M,
    STANDARD_GRAVITY_MPS2,
    _gga_fix_quality,
    course_from_positions,
    read_vn100_gps,
    read_vn100_imu,
)

IMU_HEADER = (
    "seq,stamp,elapsed_time,yaw,pitch,roll,mag_x,mag_y,mag_z,"
    "accel_x,accel_y,accel_z,gyro_x,gyro_y,gyro_z\n"
)
GPS_HEADER = (
    "seq,stamp,frame_id,latitude,longitude,altitude,utm_easting,utm_northing,zone,letter,"
    "hdop,gpgga_read,fix_quality\n"
)


def _gga(quality: int) -> str:
    return f'"$GPGGA,180907.000,4220.2340,N,07105.3704,W,{quality},09,1.2,16.6,M,-33.8,M,,0000*55"'


def _track(heading_deg: float, speed_mps: float, n: int = 6, lat0: float = 42.3):
    t = 1_700_000_000.0 + np.arange(n, dtype=float)
    dist = speed_mps * (t - t[0])
    north = dist * math.cos(math.radians(heading_deg))
    east = dist * math.sin(math.radians(heading_deg))
    lat = lat0 + np.degrees(north / EARTH_RADIUS_M)
    lon = -71.0 + np.degrees(east / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return t, lat, lon


def test_imu_units_and_frame(tmp_path):
    f = tmp_path / "x_imu.csv"
    f.write_text(
        IMU_HEADER
        + "1,100.0,0,-10.0,0.5,-3.6,0.368,0.0938,-0.048,0.05,0.715,-9.80665,0.1,0.0,-0.5\n"
        + "2,100.025,0.025,350.0,0.5,-3.6,0.37,0.09,-0.05,0.0,0.0,-9.80665,0.0,0.0,0.0\n"
    )
    imu, peer, skipped = read_vn100_imu(f)
    assert skipped == 0
    assert imu.t_s.tolist() == [100.0, 100.025]
    # rad/s -> deg/s, m/s^2 -> g with az = -1 at rest (FRD), gauss unchanged.
    assert imu.gyro_dps[0] == pytest.approx([math.degrees(0.1), 0.0, math.degrees(-0.5)])
    assert imu.accel_g[0] == pytest.approx([0.05 / STANDARD_GRAVITY_MPS2, 0.715 / 9.80665, -1.0])
    assert imu.mag_gauss[0] == pytest.approx([0.368, 0.0938, -0.048])
    # The VN-100's own yaw, wrapped to [0, 360).
    assert peer.heading_deg.tolist() == pytest.approx([350.0, 350.0])


def test_bad_imu_rows_are_skipped_and_counted(tmp_path):
    good = "0.368,0.0938,-0.048,0.05,0.715,-9.8,0.0,0.0,0.0\n"
    f = tmp_path / "x_imu.csv"
    f.write_text(
        IMU_HEADER
        + f"1,100.0,0,1,0,0,{good}"
        + f"2,100.0,0,1,0,0,{good}"  # stamp does not increase
        + f"3,abc,0,1,0,0,{good}"  # not a number
        + "4,100.05,0,1,0,0,0.3,,0.1,0,0,-9.8,0,0,0\n"  # empty field
        + f"5,100.075,0,1,0,0,{good}"
    )
    imu, _, skipped = read_vn100_imu(f)
    assert skipped == 3
    assert imu.t_s.tolist() == [100.0, 100.075]


@given(
    heading=st.floats(0.0, 359.99),
    speed=st.floats(1.0, 40.0),
)
def test_course_and_speed_from_positions(heading, speed):
    t, lat, lon = _track(heading, speed)
    gps = course_from_positions(t, lat, lon, np.ones(len(t), dtype=bool))
    assert len(gps) == len(t) - 1
    # Stamped at the middle of each pair of fixes.
    assert gps.t_s == pytest.approx(t[:-1] + 0.5)
    assert gps.valid.all()
    assert gps.speed_mps == pytest.approx(np.full(len(gps), speed), rel=1e-3)
    assert np.abs(angle_diff_deg(gps.cog_deg, heading)).max() < 0.05


def test_course_held_when_standing_and_gaps_invalid():
    t, lat, lon = _track(90.0, 10.0, n=4)
    # Standing still at the end, then a 10 s gap, then an invalid fix.
    t = np.concatenate([t, [t[-1] + 1, t[-1] + 11, t[-1] + 12]])
    lat = np.concatenate([lat, [lat[-1]] * 3])
    lon = np.concatenate([lon, [lon[-1]] * 3])
    valid = np.array([True] * 6 + [False])
    gps = course_from_positions(t, lat, lon, valid)
    assert gps.valid.tolist() == [True, True, True, True, False, False]
    assert gps.speed_mps[3] == pytest.approx(0.0)
    assert gps.cog_deg[3] == pytest.approx(90.0, abs=0.05)  # held, not atan2(0, 0)
    assert np.isnan(gps.cog_deg[4:]).all()


@given(st.text(max_size=80))
def test_gga_fix_quality_never_raises(text):
    q = _gga_fix_quality(text)
    assert q is None or isinstance(q, int)


def test_fix_quality_from_column_or_sentence(tmp_path):
    t, lat, lon = _track(0.0, 10.0, n=4)
    rows = [f"{i},{t[i]},GPS1,{lat[i]},{lon[i]},16,0,0,19,T,1.2,{_gga(1)}," for i in range(3)] + [
        f"3,{t[3]},GPS1,{lat[3]},{lon[3]},16,0,0,19,T,1.2,{_gga(0)},"
    ]
    f = tmp_path / "x_gps.csv"
    f.write_text(GPS_HEADER + "\n".join(rows) + "\n")
    gps, skipped = read_vn100_gps(f)
    assert skipped == 0
    # Empty fix_quality column: read from the GGA sentence; the last fix has quality 0.
    assert gps.valid.tolist() == [True, True, False]
    assert gps.cog_deg[0] == pytest.approx(0.0, abs=0.05)


def test_command_writes_replay_files(tmp_path, capsys):
    imu = tmp_path / "d_imu.csv"
    imu.write_text(
        IMU_HEADER
        + "".join(
            f"{i},{100 + 0.025 * i},0,5,0,0,0.3,0.1,-0.4,0,0,-9.8,0,0,0.01\n" for i in range(80)
        )
    )
    _, lat, lon = _track(30.0, 8.0, n=3, lat0=42.3)
    gps = tmp_path / "d_gps.csv"
    gps.write_text(
        GPS_HEADER
        + "".join(
            f"{i},{100 + i},GPS1,{lat[i]},{lon[i]},16,0,0,19,T,1.2,{_gga(1)},1\n" for i in range(3)
        )
    )
    out = tmp_path / "out"
    assert main(["import", "vn100", "--imu", str(imu), "--gps", str(gps), "--out", str(out)]) == 0
    assert "80 IMU samples" in capsys.readouterr().out
    got = read_imu_csv(out / "imu.csv")
    assert len(got) == 80 and got.gyro_dps[0, 2] == pytest.approx(math.degrees(0.01), abs=1e-5)
    fixes = read_gps_csv(out / "gps.csv")
    assert len(fixes) == 2 and fixes.cog_deg == pytest.approx([30.0, 30.0], abs=0.05)
    assert (out / "vn100.csv").read_text().startswith("t,heading_deg,pitch_deg,roll_deg")


def test_missing_file_is_a_usage_error(tmp_path):
    args = ["import", "vn100", "--imu", str(tmp_path / "no.csv"), "--gps", "x", "--out", "o"]
    assert main(args) == 2


@pytest.mark.skipif(
    not (default_data_dir() / "town_imu.csv").exists(), reason="VN-100 drive not present"
)
def test_real_drive_course_agrees_with_the_vn100_yaw():
    """The derived course and the VN-100's own yaw, both clockwise from north, agree to a few
    degrees above 4 m/s once the constant mounting/declination offset is removed (a sign or
    grid-north error would make this tens of degrees)."""
    d = default_data_dir()
    _, peer, _ = read_vn100_imu(d / "town_imu.csv")
    gps, _ = read_vn100_gps(d / "town_gps.csv")
    moving = gps.valid & (gps.speed_mps > 4.0)
    yaw = np.interp(gps.t_s, peer.t_s, np.unwrap(np.radians(peer.heading_deg)))
    err = angle_diff_deg(np.degrees(yaw), gps.cog_deg)[moving]
    resid = angle_diff_deg(err, circular_median_deg(err))
    assert moving.sum() > 300
    assert np.sqrt(np.mean(resid**2)) < 5.0
