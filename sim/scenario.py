"""Scenario files: a drive and its sensors, as typed settings loaded from TOML.

A scenario is a name of a file in `gyrogate.sim.scenarios` (`paper10`) or a path to a TOML
file. Every random choice made from a scenario comes from its `seed` (overridable), so the
same scenario and seed always give the same drive, bit for bit.

Frames and units: NED for the world, FRD for the car, degrees and deg/s, g, gauss, seconds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.errors import UsageError
from gyrogate.settings import load_settings_file, section, setting
from gyrogate.sim.source import SOFIA_FIELD_NED_GAUSS


@dataclass(frozen=True)
class PlaceSettings:
    lat_deg: float = setting(42.6977, unit="deg", doc="latitude of the start", min=-89, max=89)
    lon_deg: float = setting(23.3219, unit="deg", doc="longitude of the start", min=-180, max=180)
    alt_m: float = setting(550.0, unit="m", doc="altitude of the start above the ellipsoid")
    start_heading_deg: float = setting(
        0.0, unit="deg", doc="true heading of the car at the start", min=0.0, max=360.0
    )
    field_ned_gauss: list[float] = setting(
        list(SOFIA_FIELD_NED_GAUSS),
        unit="gauss",
        doc="Earth's magnetic field (north, east, down); its declination is atan2(east, north)",
    )

    def __post_init__(self) -> None:
        if len(self.field_ned_gauss) != 3:
            raise ValueError(f"field_ned_gauss needs 3 components, got {self.field_ned_gauss}")


@dataclass(frozen=True)
class SegmentSettings:
    """One piece of an explicit route; which fields apply depends on `kind`."""

    kind: Literal["straight", "turn", "roundabout", "stop", "lane_change"] = setting(
        "straight", doc="what the car does on this piece"
    )
    length_m: float = setting(
        200.0, unit="m", doc="straight: length; lane_change: length of the manoeuvre", min=1.0
    )
    speed_kmh: float = setting(
        50.0, unit="km/h", doc="speed limit on this piece (curves may force it lower)", min=1.0
    )
    angle_deg: float = setting(
        90.0, unit="deg", doc="turn: heading change, positive right", min=-180.0, max=180.0
    )
    radius_m: float = setting(
        20.0, unit="m", doc="turn / roundabout: radius of the arc", min=3.0, max=2000.0
    )
    exit: int = setting(
        2, doc="roundabout: exit number (1 right, 2 straight on, 3 left, 4 back)", min=1, max=4
    )
    wait_s: float = setting(
        20.0, unit="s", doc="stop: standstill time at the line (traffic light)", min=0.0
    )
    side: Literal["left", "right"] = setting("left", doc="lane_change: direction")
    width_m: float = setting(3.5, unit="m", doc="lane_change: lateral offset", min=0.5, max=10.0)


@dataclass(frozen=True)
class RandomRouteSettings:
    """City driving generated from the seed, used when `route.segments` is empty."""

    block_m: list[float] = setting(
        [80.0, 400.0], unit="m", doc="range of straight lengths between junctions"
    )
    speed_kmh: list[float] = setting(
        [30.0, 60.0], unit="km/h", doc="range of speed limits on straights"
    )
    p_turn: float = setting(0.35, doc="probability that a junction is a turn", min=0, max=1)
    p_roundabout: float = setting(0.1, doc="probability of a roundabout", min=0, max=1)
    p_light: float = setting(0.3, doc="probability of stopping at a light", min=0, max=1)
    p_lane_change: float = setting(0.2, doc="probability of a lane change", min=0, max=1)
    wait_s: list[float] = setting([5.0, 45.0], unit="s", doc="range of waiting times at lights")
    turn_radius_m: list[float] = setting([10.0, 30.0], unit="m", doc="range of junction turn radii")


@dataclass(frozen=True)
class RouteSettings:
    segments: list[SegmentSettings] = setting(
        [], doc="explicit route (driven `laps` times); empty: a random city route"
    )
    laps: int = setting(1, doc="how many times the explicit route is driven", min=1)
    random: RandomRouteSettings = section(RandomRouteSettings)


@dataclass(frozen=True)
class RoadSettings:
    grade_pct: float = setting(
        3.0, unit="%", doc="largest road grade (climb positive)", min=0.0, max=20.0
    )
    grade_wavelength_m: float = setting(
        600.0, unit="m", doc="typical length of a climb plus a descent", min=20.0
    )
    camber_deg: float = setting(
        1.0, unit="deg", doc="road crown: roll to the right (towards the kerb)", min=-10, max=10
    )
    bank_deg_per_g: float = setting(
        2.0, unit="deg/g", doc="banking of curves per g of lateral acceleration", min=0, max=30
    )


@dataclass(frozen=True)
class DriverSettings:
    accel_mps2: float = setting(1.8, unit="m/s^2", doc="largest acceleration", min=0.1, max=8.0)
    brake_mps2: float = setting(2.2, unit="m/s^2", doc="comfortable braking", min=0.1, max=8.0)
    jerk_mps3: float = setting(1.5, unit="m/s^3", doc="largest jerk", min=0.1, max=20.0)
    lat_accel_mps2: float = setting(
        2.5, unit="m/s^2", doc="lateral acceleration the driver accepts in curves", min=0.5
    )


@dataclass(frozen=True)
class VehicleSettings:
    roll_deg_per_g: float = setting(
        5.0, unit="deg/g", doc="body roll (outwards) per g of lateral acceleration", min=0
    )
    pitch_deg_per_g: float = setting(
        2.5, unit="deg/g", doc="body pitch (nose down braking) per g of longitudinal acceleration"
    )
    suspension_hz: float = setting(
        1.5, unit="Hz", doc="natural frequency of the body on its springs", min=0.2, max=10.0
    )
    slip_rear_m: float = setting(
        1.3, unit="m", doc="sensor ahead of the rear axle: low-speed side slip = this / radius"
    )
    slip_us_s2pm: float = setting(
        0.0015,
        unit="s^2/m",
        doc="understeer term: side slip shrinks by this x v^2 / radius at speed",
        min=0,
    )
    idle_rpm: float = setting(800.0, unit="rpm", doc="engine speed at standstill", min=0)
    rpm_per_mps: float = setting(
        110.0, unit="rpm/(m/s)", doc="engine speed per m/s in the middle gear", min=0
    )


@dataclass(frozen=True)
class GyroSettings:
    range_dps: Literal[75, 150, 300] = setting(
        300, unit="deg/s", doc="range (sets the LSB: 0.0125/0.025/0.05 deg/s)"
    )
    bias_dps: float = setting(
        0.3,
        unit="deg/s",
        doc="initial bias scale; each axis gets a seeded sign and 50-100 % of it "
        "(datasheet worst case 3)",
        min=0,
        max=3,
    )
    temp_coeff_dps_per_c: float = setting(
        0.01, unit="deg/s/C", doc="bias temperature coefficient, per-axis seeded sign", min=0
    )
    bias_instability_dps: float = setting(
        0.007,
        unit="deg/s",
        doc="in-run bias stability: the bias random walk reaches this 1-sigma in 300 s",
        min=0,
    )
    noise_density_dps_rthz: float = setting(
        0.05, unit="deg/s/sqrt(Hz)", doc="white noise density (one-sided)", min=0
    )
    bandwidth_hz: float = setting(
        330.0, unit="Hz", doc="sensing element bandwidth (noise band at high sample rates)", min=1
    )
    vibration_dps: float = setting(
        0.05, unit="deg/s", doc="engine vibration amplitude at the firing frequency", min=0
    )


@dataclass(frozen=True)
class AccelSettings:
    bias_mg: float = setting(
        10.0, unit="mg", doc="initial bias scale per axis (seeded sign, 50-100 %)", min=0
    )
    bias_instability_mg: float = setting(
        0.2, unit="mg", doc="bias stability: the random walk reaches this 1-sigma in 300 s", min=0
    )
    noise_density_mg_rthz: float = setting(
        0.5, unit="mg/sqrt(Hz)", doc="white noise density (one-sided)", min=0
    )
    vibration_g: float = setting(
        0.03, unit="g", doc="engine vibration amplitude at idle (grows with rpm)", min=0
    )


@dataclass(frozen=True)
class TemperatureSettings:
    start_c: float = setting(15.0, unit="C", doc="sensor temperature at the start")
    end_c: float = setting(25.0, unit="C", doc="temperature the cabin warms towards")
    tau_s: float = setting(
        600.0, unit="s", doc="time constant of the warming (exponential approach)", min=1.0
    )


@dataclass(frozen=True)
class MagEventSettings:
    """A magnetic disturbance: a field added in the world frame with a smooth bump in time."""

    kind: Literal["tram", "bridge", "truck", "other"] = setting("other", doc="label")
    t_s: float = setting(0.0, unit="s", doc="start", min=0)
    duration_s: float = setting(10.0, unit="s", doc="how long it lasts", min=0.1)
    amplitude_gauss: float = setting(0.1, unit="gauss", doc="peak added field", min=0)


@dataclass(frozen=True)
class WindowSettings:
    t_s: float = setting(0.0, unit="s", doc="start", min=0)
    duration_s: float = setting(60.0, unit="s", doc="length", min=0)


@dataclass(frozen=True)
class MagSettings:
    hard_iron_gauss: float = setting(
        0.05, unit="gauss", doc="car's hard-iron offset scale per axis (seeded sign, 50-100 %)"
    )
    soft_iron: float = setting(
        0.05, doc="soft-iron matrix deviation from identity (seeded, up to this)", min=0, max=0.5
    )
    noise_density_mgauss_rthz: float = setting(
        0.066, unit="mgauss/sqrt(Hz)", doc="white noise density (one-sided)", min=0
    )
    events: list[MagEventSettings] = setting([], doc="disturbances at given times")
    events_per_hour: float = setting(
        0.0, unit="1/h", doc="extra disturbances at seeded random times", min=0
    )
    event_gauss: list[float] = setting(
        [0.05, 0.3], unit="gauss", doc="amplitude range of the random disturbances"
    )
    dropouts: list[WindowSettings] = setting([], doc="magnetometer lost (NaN / None)")


@dataclass(frozen=True)
class GpsSettings:
    rate_hz: float = setting(1.0, unit="Hz", doc="fix rate", min=1.0, max=5.0)
    latency_s: float = setting(
        0.2, unit="s", doc="age of the solution when it is reported", min=0, max=2.0
    )
    position_sigma_m: float = setting(
        2.0, unit="m", doc="slow position error (1-sigma, Gauss-Markov)", min=0
    )
    position_tau_s: float = setting(60.0, unit="s", doc="correlation time of it", min=1.0)
    position_white_m: float = setting(0.3, unit="m", doc="white position noise", min=0)
    velocity_sigma_mps: float = setting(
        0.08, unit="m/s", doc="velocity noise per axis: COG error ~ this / speed", min=0
    )
    outages: list[WindowSettings] = setting([], doc="no-fix periods (tunnels)")
    no_fix_per_hour: float = setting(
        0.0, unit="1/h", doc="extra short no-fix periods at seeded times (urban canyons)", min=0
    )
    no_fix_s: list[float] = setting(
        [2.0, 10.0], unit="s", doc="duration range of those short no-fix periods"
    )
    # Errors a real receiver has beyond the white velocity noise and the constant latency above
    # (all off by default; on in the town scenarios).
    multipath_per_hour: float = setting(
        0.0,
        unit="1/h",
        doc="multipath bursts in town: the velocity (so the course) turned for seconds",
        min=0,
    )
    multipath_s: list[float] = setting(
        [2.0, 8.0], unit="s", doc="duration range of a multipath burst"
    )
    multipath_course_deg: list[float] = setting(
        [10.0, 40.0], unit="deg", doc="range of the peak course error of a burst (seeded sign)"
    )
    latency_jitter_s: float = setting(
        0.0,
        unit="s",
        doc="latency varies by up to +- this from fix to fix (uniform, clipped at 0)",
        min=0,
        max=1.0,
    )
    low_speed_course_bias_deg: float = setting(
        0.0,
        unit="deg",
        doc="course bias at 2 m/s and below, falling as 1/speed^2 above (the receiver's "
        "velocity filter); seeded sign, one per drive",
        min=0,
    )
    stale_per_hour: float = setting(
        0.0,
        unit="1/h",
        doc="episodes of the last fix repeated as if new (a stalled solution)",
        min=0,
    )
    stale_s: list[float] = setting(
        [1.0, 4.0], unit="s", doc="duration range of a stale-fix episode"
    )
    t0_unix_s: float = setting(
        1_700_000_000.0, unit="s", doc="UTC time (Unix seconds) of simulated time 0"
    )
    hdop: float = setting(0.9, doc="reported HDOP with a fix", min=0.5)
    num_sats: int = setting(9, doc="satellites used with a fix", min=0)


@dataclass(frozen=True)
class ImuSettings:
    gyro: GyroSettings = section(GyroSettings)
    accel: AccelSettings = section(AccelSettings)
    temperature: TemperatureSettings = section(TemperatureSettings)
    mounting: list[str] = setting(
        ["+x", "+y", "+z"],
        doc="car FRD axes (forward, right, down) as signed sensor axes, e.g. ['-y','+x','+z']: "
        "the mounting the gateway is configured with, undone when the samples are decoded",
    )
    mount_rpy_deg: list[float] = setting(
        [0.0, 0.0, 0.0],
        unit="deg",
        doc="how the sensor really sits in the car beyond `mounting`, unknown to the gateway: "
        "roll, pitch, yaw (ZYX) of the sensor's axes in the car's, any angles (180 roll: "
        "upside down; 90 pitch: on its side); the recorded samples are in these axes",
    )

    remount_t_s: float = setting(
        0.0,
        unit="s",
        doc="when the sensor is knocked loose into `remount_rpy_deg` (0: never); in "
        "`gyrogate sim drive` and generate_drive only, not in the streaming emulators",
        min=0.0,
    )
    remount_rpy_deg: list[float] = setting(
        [0.0, 0.0, 0.0], unit="deg", doc="the mounting (as mount_rpy_deg) after remount_t_s"
    )

    def __post_init__(self) -> None:
        Mounting.parse(self.mounting)  # ValueError says what is wrong
        for name in ("mount_rpy_deg", "remount_rpy_deg"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} needs roll, pitch, yaw, got {getattr(self, name)}")


@dataclass(frozen=True)
class DrivingEventSettings:
    """A driving event put into the drive, with its truth in `Drive.events`.

    hard_stop: the driver brakes at `peak_g` (reached in `ramp_s`) to a standstill, waits
    `wait_s`, and pulls away at `restart_g` for up to `duration_s`; the planner resumes from
    where the car stands. swerve: an obstacle avoided, a lane change of one sine period of
    lateral acceleration (`peak_g`, `duration_s`, first towards `side`); the driver keeps the
    speed. kerb / collision: a pulse of specific force at the sensor (half a sine of
    `duration_s`), a kerb strike mostly vertical (`vertical_g`) and towards `side`, a
    collision mostly backwards (the car hit at the front); the pulse is in the IMU samples of
    `generate_drive` only, the car's speed and path do not change.
    """

    kind: Literal["hard_stop", "swerve", "kerb", "collision"] = setting(
        "hard_stop", doc="what happens"
    )
    t_s: float = setting(60.0, unit="s", doc="when it starts", min=0.0)
    peak_g: float = setting(
        0.6, unit="g", doc="peak horizontal acceleration (deceleration for a stop)", min=0.0
    )
    duration_s: float = setting(
        2.0,
        unit="s",
        doc="swerve: its period; kerb / collision: pulse length; hard_stop: longest pull away",
        min=0.001,
        max=30.0,
    )
    ramp_s: float = setting(
        0.3, unit="s", doc="hard_stop: time to reach the full braking", min=0.05, max=3.0
    )
    wait_s: float = setting(3.0, unit="s", doc="hard_stop: standstill before pulling away", min=0)
    restart_g: float = setting(
        0.15, unit="g", doc="hard_stop: acceleration pulling away", min=0.01, max=1.0
    )
    vertical_g: float = setting(
        0.0, unit="g", doc="kerb / collision: peak vertical specific force (up)", min=0.0
    )
    side: Literal["left", "right"] = setting(
        "right", doc="swerve: first direction; kerb: the side hit"
    )


@dataclass(frozen=True)
class Scenario:
    name: str = setting("custom", doc="scenario name")
    description: str = setting("", doc="what this drive is")
    seed: int = setting(1, doc="seed of every random choice", min=0)
    duration_s: float = setting(600.0, unit="s", doc="length of the drive", min=1.0)
    standstill_s: float = setting(
        5.0, unit="s", doc="car at rest with the engine idling before it moves", min=0
    )
    perfect_sensors: bool = setting(
        False, doc="no sensor errors at all, whatever the sections below say (Scenario.clean)"
    )
    place: PlaceSettings = section(PlaceSettings)
    route: RouteSettings = section(RouteSettings)
    road: RoadSettings = section(RoadSettings)
    driver: DriverSettings = section(DriverSettings)
    vehicle: VehicleSettings = section(VehicleSettings)
    imu: ImuSettings = section(ImuSettings)
    mag: MagSettings = section(MagSettings)
    gps: GpsSettings = section(GpsSettings)
    events: list[DrivingEventSettings] = setting(
        [], doc="driving events put into the drive (harsh stops, swerves, impacts)"
    )

    @property
    def declination_deg(self) -> float:
        n, e, _ = self.place.field_ned_gauss
        return math.degrees(math.atan2(e, n))

    def with_seed(self, seed: int | None) -> Scenario:
        return self if seed is None else dataclasses.replace(self, seed=seed)

    def clean(self) -> Scenario:
        """The same drive with perfect sensors: no bias, drift, noise, vibration, iron,
        disturbances, dropouts or outages (GPS latency and side slip stay: they are physics
        and timing, not error)."""
        imu = dataclasses.replace(
            self.imu,
            gyro=dataclasses.replace(
                self.imu.gyro,
                bias_dps=0.0,
                temp_coeff_dps_per_c=0.0,
                bias_instability_dps=0.0,
                noise_density_dps_rthz=0.0,
                vibration_dps=0.0,
            ),
            accel=dataclasses.replace(
                self.imu.accel,
                bias_mg=0.0,
                bias_instability_mg=0.0,
                noise_density_mg_rthz=0.0,
                vibration_g=0.0,
            ),
        )
        mag = dataclasses.replace(
            self.mag,
            hard_iron_gauss=0.0,
            soft_iron=0.0,
            noise_density_mgauss_rthz=0.0,
            events=[],
            events_per_hour=0.0,
            dropouts=[],
        )
        gps = dataclasses.replace(
            self.gps,
            position_sigma_m=0.0,
            position_white_m=0.0,
            velocity_sigma_mps=0.0,
            outages=[],
            no_fix_per_hour=0.0,
        )
        name = self.name if self.perfect_sensors else f"{self.name}-clean"
        return dataclasses.replace(self, name=name, perfect_sensors=True, imu=imu, mag=mag, gps=gps)


def scenario_names() -> list[str]:
    """Names of the scenarios shipped in gyrogate.sim.scenarios."""
    folder = resources.files("gyrogate.sim.scenarios")
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path, seed: int | None = None) -> Scenario:
    """A shipped scenario by name, or a TOML file by path; UsageError (ConfigError) with the
    reason (unknown name, missing file, unknown key with its path, bad value)."""
    text = str(name_or_path)
    path = Path(text)
    names = scenario_names()
    looks_like_path = isinstance(name_or_path, Path) or text.endswith(".toml") or "/" in text
    if not looks_like_path and (text in names or not path.is_file()):
        if text not in names:
            raise UsageError(
                f"unknown scenario {text!r} (shipped: {', '.join(names)}; "
                "or give a path to a .toml file)"
            )
        path = Path(str(resources.files("gyrogate.sim.scenarios").joinpath(f"{text}.toml")))
    if path.is_dir():
        raise UsageError(f"{path}: is a directory, expected a scenario .toml file")
    scenario = load_settings_file(Scenario, path)
    if scenario.perfect_sensors:
        scenario = scenario.clean()
    return scenario.with_seed(seed)
