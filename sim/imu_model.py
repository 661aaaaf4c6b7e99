"""ADIS16405 gyroscope and accelerometer error models (the datasheet figures in docs/devices.md).

Gyro output (sensor axes, deg/s):
    truth + b0 + k_T (T(t) - T(0)) + w(t) + vibration + white noise
- b0: initial bias, per axis a seeded sign times 50-100 % of `bias_dps`.
- k_T: temperature coefficient, per axis a seeded sign times 80-120 % of the setting; T(t) an
  exponential warm-up of the cabin from `start_c` towards `end_c`.
- w: bias random walk, K = bias_instability / sqrt(300 s) (it reaches the in-run stability
  figure over five minutes).
- white noise: density ND (one-sided) over the noise bandwidth of the samples,
  sigma = ND sqrt(min(sensor bandwidth, 1 / (2 dt))): the sensing element's 330 Hz band when
  sampled at its own 819.2 Hz, the Nyquist band of a slower reader (240 Hz: ND sqrt(120),
  whose integral is the datasheet's 2 deg/sqrt(h) angle random walk).
- vibration: the engine's firing frequency (2 x rpm / 60 for a four-cylinder engine) and its
  second harmonic, amplitude growing with the square root of rpm.
Accelerometer (g): truth + bias + bias random walk (its stability figure) + vibration + white
noise, same rules.
Quantization to the LSB and 14-bit saturation happen at the output (`quantize`).
"""

from __future__ import annotations

import math

import numpy as np

from gyrogate.drivers.adis16405 import registers as reg
from gyrogate.sim.motion import euler_to_dcm
from gyrogate.sim.scenario import ImuSettings

RANDOM_WALK_HORIZON_S = 300.0
_ACCEL_VIB_AXES = np.array([0.35, 0.2, 1.0])
_ACCEL_VIB_AXES_2 = np.array([0.15, 0.25, 0.4])
_GYRO_VIB_AXES = np.array([0.6, 0.4, 1.0])


def mounting_matrix(mounting: list[str]) -> np.ndarray:
    """C with v_sensor = C @ v_car, from the car's FRD axes as signed sensor axes."""
    c = np.zeros((3, 3))
    for car_axis, spec in enumerate(mounting):
        c["xyz".index(spec[1]), car_axis] = 1.0 if spec[0] == "+" else -1.0
    return c


def quantize(values: np.ndarray, lsb: float, bits: int = reg.INERTIAL_BITS) -> np.ndarray:
    """Round to the LSB and saturate at the two's complement range of `bits` (NaN stays)."""
    top = 2 ** (bits - 1)
    return np.clip(np.round(np.asarray(values) / lsb), -top, top - 1) * lsb


def noise_bandwidth_hz(dt_s: float | np.ndarray, sensor_bandwidth_hz: float) -> np.ndarray:
    with np.errstate(divide="ignore"):
        nyquist = np.where(np.asarray(dt_s) > 0, 0.5 / np.asarray(dt_s), np.inf)
    return np.minimum(sensor_bandwidth_hz, nyquist)


class ImuModel:
    """The seeded constants of one sensor and the deterministic parts of its output."""

    def __init__(self, settings: ImuSettings, rng: np.random.Generator) -> None:
        self.settings = settings
        g, a = settings.gyro, settings.accel
        # configured: undone by the gateway's decoder; mounting: the whole way the sensor sits
        # (v_sensor = mounting @ v_car), with the rotation the gateway is not told of.
        self.configured = mounting_matrix(settings.mounting)
        roll, pitch, yaw = np.radians(settings.mount_rpy_deg)
        self.rotation = euler_to_dcm(yaw, pitch, roll)  # v_car = rotation @ v_sensor
        self.mounting = self.configured @ self.rotation.T
        signs = rng.choice([-1.0, 1.0], size=3)
        self.gyro_bias0_dps = signs * rng.uniform(0.5, 1.0, 3) * g.bias_dps
        self.temp_coeff_dps_per_c = (
            rng.choice([-1.0, 1.0], size=3) * rng.uniform(0.8, 1.2, 3) * g.temp_coeff_dps_per_c
        )
        self.accel_bias_g = (
            rng.choice([-1.0, 1.0], size=3) * rng.uniform(0.5, 1.0, 3) * a.bias_mg * 1e-3
        )
        self.random_walk_dps_per_rts = g.bias_instability_dps / math.sqrt(RANDOM_WALK_HORIZON_S)
        self.accel_random_walk_g_per_rts = (
            a.bias_instability_mg * 1e-3 / math.sqrt(RANDOM_WALK_HORIZON_S)
        )
        self.gyro_lsb_dps = reg.GYRO_DPS_PER_LSB[g.range_dps]
        self.accel_lsb_g = reg.ACCEL_G_PER_LSB

    # --- deterministic parts (vectorized over time) ---

    def temperature_c(self, t_s: np.ndarray) -> np.ndarray:
        tp = self.settings.temperature
        return tp.end_c - (tp.end_c - tp.start_c) * np.exp(-np.asarray(t_s) / tp.tau_s)

    def gyro_bias_dps(self, t_s: np.ndarray) -> np.ndarray:
        """Initial plus temperature-driven bias (N, 3), sensor axes (no random walk)."""
        dtemp = self.temperature_c(t_s) - self.settings.temperature.start_c
        return self.gyro_bias0_dps + np.asarray(dtemp)[:, None] * self.temp_coeff_dps_per_c

    def gyro_deterministic_dps(self, t_s: np.ndarray, rate_car_dps: np.ndarray) -> np.ndarray:
        return rate_car_dps @ self.mounting.T + self.gyro_bias_dps(t_s)

    def accel_deterministic_g(self, accel_car_g: np.ndarray) -> np.ndarray:
        return accel_car_g @ self.mounting.T + self.accel_bias_g

    def vibration_weights(self) -> np.ndarray:
        """(3, 6): rows multiply sin(phase), sin(2 phase + 0.9), sin(phase + 0.7); columns are
        gyro x, y, z (deg/s) then accel x, y, z (g), per unit of sqrt(rpm / idle rpm)."""
        w = np.zeros((3, 6))
        w[0, 3:] = self.settings.accel.vibration_g * _ACCEL_VIB_AXES
        w[1, 3:] = self.settings.accel.vibration_g * _ACCEL_VIB_AXES_2
        w[2, :3] = self.settings.gyro.vibration_dps * _GYRO_VIB_AXES
        return w

    @staticmethod
    def vibration_terms(phase_rad: np.ndarray) -> np.ndarray:
        return np.column_stack(
            [np.sin(phase_rad), np.sin(2.0 * phase_rad + 0.9), np.sin(phase_rad + 0.7)]
        )

    def vibration(self, phase_rad: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Engine vibration (gyro deg/s, accel g), each (N, 3) in sensor axes; `scale` is
        sqrt(rpm / idle rpm)."""
        terms = self.vibration_terms(phase_rad) * np.asarray(scale)[:, None]
        v = terms @ self.vibration_weights()
        return v[:, :3], v[:, 3:]

    # --- random parts ---

    def noise_sigmas(self, dt_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """White-noise 1-sigma of one sample (gyro deg/s, accel g) for a sample spacing."""
        bw = np.sqrt(noise_bandwidth_hz(dt_s, self.settings.gyro.bandwidth_hz))
        return (
            self.settings.gyro.noise_density_dps_rthz * bw,
            self.settings.accel.noise_density_mg_rthz * 1e-3 * bw,
        )

    def random_walk(
        self, n: int, dt_s: float, rng: np.random.Generator, k_per_rts: float | None = None
    ) -> np.ndarray:
        """Bias random walk at n samples spaced dt_s, starting at zero (N, 3); K defaults to
        the gyro's (deg/s/sqrt(s))."""
        k = self.random_walk_dps_per_rts if k_per_rts is None else k_per_rts
        steps = rng.standard_normal((n, 3)) * (k * math.sqrt(dt_s))
        steps[0] = 0.0
        return np.cumsum(steps, axis=0)
