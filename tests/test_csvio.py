import numpy as np
import pytest

from gyrogate.csvio import read_gps_csv, read_imu_csv, write_gps_csv, write_imu_csv
from gyrogate.errors import UsageError
from gyrogate.records import GpsSeries, ImuSeries


def test_imu_round_trip_keeps_magnetometer_loss_as_empty_fields(tmp_path):
    n = 5
    mag = np.tile([0.2, 0.01, 0.4], (n, 1))
    mag[2] = np.nan
    imu = ImuSeries(np.arange(n) / 240.0, np.ones((n, 3)), np.tile([0, 0, -1.0], (n, 1)), mag)
    path = tmp_path / "imu.csv"
    write_imu_csv(path, imu)
    lines = path.read_text().splitlines()
    assert lines[0] == "t,gx,gy,gz,ax,ay,az,mx,my,mz"
    assert lines[3].endswith(",,,")  # sample 2: magnetometer lost
    back = read_imu_csv(path)
    assert np.allclose(back.t_s, imu.t_s, atol=1e-6)
    assert np.array_equal(np.isnan(back.mag_gauss), np.isnan(mag))
    assert np.allclose(back.accel_g, imu.accel_g)


def test_gps_round_trip(tmp_path):
    gps = GpsSeries(
        np.array([0.0, 1.0]),
        np.array([42.69770001, 42.6978]),
        np.array([23.3219, 23.32191]),
        np.array([0.0, 5.5]),
        np.array([0.0, 359.5]),
        np.array([False, True]),
    )
    path = tmp_path / "gps.csv"
    write_gps_csv(path, gps)
    back = read_gps_csv(path)
    assert back.valid.tolist() == [False, True]
    assert back.lat_deg[0] == pytest.approx(42.69770001, abs=1e-9)
    assert back.cog_deg[1] == 359.5


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t,gx\n0,1\n", "missing column"),
        ("t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,1,1,1,0,0,-1,x,0,0\n", "'x' is not a number"),
        ("t,gx,gy,gz,ax,ay,az,mx,my,mz\n1,1,1,1,0,0,-1,,,\n0,1,1,1,0,0,-1,,,\n", "backwards"),
        ("t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,1,1\n", "3 fields, header has 10"),
        ("", "empty file"),
    ],
)
def test_bad_files_name_the_line_and_reason(tmp_path, text, message):
    path = tmp_path / "imu.csv"
    path.write_text(text)
    with pytest.raises(UsageError, match=message):
        read_imu_csv(path)
