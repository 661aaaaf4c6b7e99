"""Gyro heading baselines: `raw` (no bias compensation) and `static` (the bias averaged over the
first samples, at rest, then frozen), and the per-sample pipeline the paper's method builds on.

Every method here runs the same chain per IMU sample, in time order:

1. dt from the timestamps (any rate, any jitter). A step longer than `max_dt_s` is a gap: it is
   not integrated, and the heading is re-aligned to the compass at the sample after it if the
   magnetometer is there (otherwise it is held).
2. Bias-corrected body rates w - b.
3. Tilt EKF (estimator.tilt) with the trapezoid mean of the step's two corrected rates.
4. Tilt-compensated compass heading (estimator.compass) plus declination, when the
   magnetometer sample is present. A context without a declination (None) counts as 0: the
   heading is then against magnetic north.
5. The heading rate, integrated with the trapezoidal rule: gyro Z alone, as the paper's
   eq. (1) integrates it (default), or with `euler_rates` the ZYX Euler yaw rate
   psi' = (q sin(phi) + r cos(phi)) / cos(theta) from the EKF tilt (see GyroHeadingSettings
   for why the default is the former in a car).
6. The method's bias update (none for raw, the calibration mean for static, the paper's loops).

Rows with a non-finite gyro, accelerometer or time value (or time going backwards) are
counted in `bad_samples` and skipped: their output repeats the previous row.

The heading starts at the first compass heading (it is 0-based and relative until a compass
sample arrives, and is then aligned to it). Output rows carry the bias in use after the sample.
All state is per-sample and carried across calls, so blocks of any size give the same output
as one sample at a time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import numpy as np

from gyrogate.estimator.angles import wrap180_scalar
from gyrogate.estimator.api import EstimatorContext
from gyrogate.estimator.integrate import DEFAULT_MAX_DT_S
from gyrogate.estimator.tilt import TiltEkf, TiltSettings
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

_S = TypeVar("_S", bound="GyroHeadingSettings")

_D2R = math.pi / 180.0
_R2D = 180.0 / math.pi


@dataclass(frozen=True)
class GyroHeadingSettings:
    """Parameters shared by the gyro heading methods.

    euler_rates: integrate the Euler yaw rate from all three body rates and the EKF tilt (True)
        or gyro Z alone (False, default: the paper's eq. (1) literally). On a road the two
        differ only to second order in the true tilt (cos 3 deg = 0.9986), while the Euler form
        inherits the EKF's tilt error, which the car's own accelerations make large in turns
        (several degrees: see estimator.tilt); gyro Z alone is the more accurate choice in a
        car. Use True for a sensor that really tilts (a hand-held or a steep-track platform).
    max_dt_s: longest time step integrated, seconds; longer steps are gaps. Default 1.0.
    tilt: the tilt EKF's noise parameters (estimator.tilt.TiltSettings; a mapping of its
        fields is accepted too).
    """

    euler_rates: bool = False
    max_dt_s: float = DEFAULT_MAX_DT_S
    tilt: TiltSettings = field(default_factory=TiltSettings)


def build_settings(cls: type[_S], params: Mapping[str, Any]) -> _S:
    """A settings dataclass from keyword parameters, `tilt` given as TiltSettings or a
    mapping; unknown names raise TypeError naming them."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(params) - known)
    if unknown:
        raise TypeError(f"{cls.__name__}: unknown parameter(s) {', '.join(unknown)}")
    values = dict(params)
    tilt = values.get("tilt")
    if isinstance(tilt, Mapping):
        values["tilt"] = TiltSettings(**tilt)
    return cls(**values)


class GyroHeadingEstimator:
    """The shared pipeline; subclasses set `name` and override the bias hooks."""

    name: ClassVar[str] = "gyro"
    # A subclass sets its own (a subclass of GyroHeadingSettings) and declares `settings`
    # as that type.
    settings_class: ClassVar[type[GyroHeadingSettings]] = GyroHeadingSettings
    settings: GyroHeadingSettings

    def __init__(self, context: EstimatorContext | None = None, **params: Any) -> None:
        self.context = context or EstimatorContext()
        self.settings = build_settings(self.settings_class, params)
        self.declination_deg = float(self.context.declination_deg or 0.0)
        self.tilt = TiltEkf(self.settings.tilt)
        self.bias_dps = [0.0, 0.0, 0.0]
        self.heading_deg = 0.0  # unwrapped, continuous
        self.aligned = False
        self.samples = 0
        self.gaps = 0
        self.bad_samples = 0
        self._t_prev: float | None = None
        self._rate_prev = [0.0, 0.0, 0.0]  # corrected body rates of the previous sample
        self._yaw_rate_prev = 0.0

    # --- hooks -----------------------------------------------------------------------------

    def _before_sample(self, t: float, gx: float, gy: float, gz: float) -> None:
        """Called with the raw gyro sample before it is corrected (static calibration)."""

    def _after_sample(
        self, t: float, dt: float, gap: bool, compass_deg: float, rates: tuple[float, float, float]
    ) -> None:
        """Called after tilt and heading are updated for the sample (the paper's loops)."""

    def _on_realign(self, old_deg: float, new_deg: float) -> None:
        """The heading was just set from the compass."""

    # --- the pipeline ----------------------------------------------------------------------

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        n = len(imu)
        out_heading = np.empty(n)
        out_pitch = np.empty(n)
        out_roll = np.empty(n)
        out_bias = np.empty((n, 3))
        ts = imu.t_s.tolist()
        gyro = imu.gyro_dps.tolist()
        accel = imu.accel_g.tolist()
        mag = imu.mag_gauss.tolist()
        tilt = self.tilt
        max_dt = self.settings.max_dt_s
        euler = self.settings.euler_rates
        decl = self.declination_deg
        bias = self.bias_dps
        for i in range(n):
            t = ts[i]
            gx, gy, gz = gyro[i]
            ax, ay, az = accel[i]
            mx, my, mz = mag[i]
            if not (math.isfinite(gx + gy + gz + ax + ay + az) and math.isfinite(t)) or (
                self._t_prev is not None and t < self._t_prev
            ):
                # An unusable row (empty gyro/accel field, time going back): repeat the last
                # output and let the next good sample integrate across it.
                self.bad_samples += 1
                out_heading[i] = self.heading_deg
                out_pitch[i] = tilt.pitch_rad * _R2D
                out_roll[i] = tilt.roll_rad * _R2D
                out_bias[i] = bias
                continue
            self._before_sample(t, gx, gy, gz)
            cx, cy, cz = gx - bias[0], gy - bias[1], gz - bias[2]
            first = self._t_prev is None
            dt = 0.0 if first else t - self._t_prev
            gap = (not first) and dt > max_dt
            if not tilt.initialised:
                tilt.initialise(ax, ay, az)
            elif gap:
                # No rates known across the gap: let the covariance grow, then re-level.
                tilt.predict(0.0, 0.0, 0.0, dt)
                tilt.update(ax, ay, az, dt)
            elif dt > 0.0:
                rp = self._rate_prev
                tilt.predict(0.5 * (rp[0] + cx), 0.5 * (rp[1] + cy), 0.5 * (rp[2] + cz), dt)
                tilt.update(ax, ay, az, dt)
            phi, th = tilt.roll_rad, tilt.pitch_rad
            sp, cp = math.sin(phi), math.cos(phi)
            st, ct = math.sin(th), math.cos(th)
            yaw_rate = (cy * sp + cz * cp) / ct if euler and abs(ct) > 1e-3 else cz
            if mx == mx and my == my and mz == mz:  # not NaN
                xh = mx * ct + (my * sp + mz * cp) * st
                yh = my * cp - mz * sp
                compass = math.atan2(-yh, xh) * _R2D + decl
            else:
                compass = math.nan
            if gap:
                self.gaps += 1
            elif dt > 0.0:
                self.heading_deg += 0.5 * (self._yaw_rate_prev + yaw_rate) * dt
            if compass == compass and (not self.aligned or gap):
                old = self.heading_deg
                # Keep the heading continuous modulo 360 so loops comparing it stay unwrapped.
                new = old + wrap180_scalar(compass - old)
                self.heading_deg = new
                self.aligned = True
                self._on_realign(old, new)
            self._after_sample(t, dt, gap, compass, (cx, cy, cz))
            self._t_prev = t
            self._rate_prev = [cx, cy, cz]
            self._yaw_rate_prev = yaw_rate
            self.samples += 1
            out_heading[i] = self.heading_deg
            out_pitch[i] = th * _R2D
            out_roll[i] = phi * _R2D
            out_bias[i] = bias
        heading = np.mod(out_heading, 360.0)
        heading[heading >= 360.0] = 0.0
        return HeadingSeries(
            t_s=np.asarray(imu.t_s, dtype=float).copy(),
            heading_deg=heading,
            pitch_deg=out_pitch,
            roll_deg=out_roll,
            bias_dps=out_bias,
            heading_sigma_deg=np.full(n, np.nan),
        )

    # --- state -----------------------------------------------------------------------------

    def get_state(self) -> dict[str, Any]:
        return {
            "method": self.name,
            "settings": asdict(self.settings),
            "bias_dps": list(self.bias_dps),
            "heading_deg": self.heading_deg,
            "aligned": self.aligned,
            "samples": self.samples,
            "gaps": self.gaps,
            "bad_samples": self.bad_samples,
            "t_prev": self._t_prev,
            "rate_prev": list(self._rate_prev),
            "yaw_rate_prev": self._yaw_rate_prev,
            "tilt": self.tilt.get_state(),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.bias_dps[:] = [float(v) for v in state["bias_dps"]]
        self.heading_deg = float(state["heading_deg"])
        self.aligned = bool(state["aligned"])
        self.samples = int(state.get("samples", 0))
        self.gaps = int(state.get("gaps", 0))
        self.bad_samples = int(state.get("bad_samples", 0))
        t_prev = state.get("t_prev")
        self._t_prev = None if t_prev is None else float(t_prev)
        self._rate_prev = [float(v) for v in state.get("rate_prev", (0.0, 0.0, 0.0))]
        self._yaw_rate_prev = float(state.get("yaw_rate_prev", 0.0))
        self.tilt.set_state(state["tilt"])


class RawEstimator(GyroHeadingEstimator):
    """`raw`: the gyro integrated as it comes, no bias compensation (bias stays 0).

    Parameters: those of GyroHeadingSettings.
    """

    name: ClassVar[str] = "raw"


@dataclass(frozen=True)
class StaticSettings(GyroHeadingSettings):
    """GyroHeadingSettings plus

    static_samples: how many samples at the start are averaged into the bias, all three axes
        (the paper: 1200, i.e. 5 s at 240 Hz, with the car at rest). While they are being
        collected the bias in use is the running mean so far. 0 disables the calibration.
        Default 1200.
    static_max_s: the calibration also ends this many seconds after the first sample,
        whichever comes first, so that a slower recording (1200 samples are 30 s at 40 Hz)
        does not average the car's first turns. Default 5.0.
    """

    static_samples: int = 1200
    static_max_s: float = 5.0


class StaticEstimator(GyroHeadingEstimator):
    """`static`: bias = mean of the first `static_samples` gyro samples, then frozen."""

    name: ClassVar[str] = "static"
    settings_class: ClassVar[type[GyroHeadingSettings]] = StaticSettings
    settings: StaticSettings

    def __init__(self, context: EstimatorContext | None = None, **params: Any) -> None:
        super().__init__(context, **params)
        self._cal_sum = [0.0, 0.0, 0.0]
        self._cal_count = 0
        self._cal_t0: float | None = None
        self._cal_done = self.settings.static_samples <= 0

    @property
    def calibrating(self) -> bool:
        return not self._cal_done

    def _before_sample(self, t: float, gx: float, gy: float, gz: float) -> None:
        if self._cal_done:
            return
        if self._cal_t0 is None:
            self._cal_t0 = t
        if t - self._cal_t0 >= self.settings.static_max_s:
            self._cal_done = True
            return
        s = self._cal_sum
        s[0] += gx
        s[1] += gy
        s[2] += gz
        self._cal_count += 1
        k = 1.0 / self._cal_count
        self.bias_dps[:] = [s[0] * k, s[1] * k, s[2] * k]
        if self._cal_count >= self.settings.static_samples:
            self._cal_done = True

    def get_state(self) -> dict[str, Any]:
        state = super().get_state()
        state["calibration"] = {
            "sum_dps": list(self._cal_sum),
            "count": self._cal_count,
            "t0": self._cal_t0,
            "done": self._cal_done,
        }
        return state

    def set_state(self, state: Mapping[str, Any]) -> None:
        super().set_state(state)
        cal = state.get("calibration", {})
        self._cal_sum = [float(v) for v in cal.get("sum_dps", (0.0, 0.0, 0.0))]
        self._cal_count = int(cal.get("count", 0))
        t0 = cal.get("t0")
        self._cal_t0 = None if t0 is None else float(t0)
        self._cal_done = bool(cal.get("done", True))
