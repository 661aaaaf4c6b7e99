"""The drive report: a PNG in the spirit of the seed paper's Figures 5-7.

Panels, over time: (1) heading — GPS course over ground (1 Hz steps), the compass heading
(tilt EKF + tilt-compensated compass, the paper's "EKF" line), each gyro method's heading, and
the true heading where known; (2) each heading's error against the truth, or against the GPS
course while faster than 4 m/s when there is no truth; (3) the Z gyro bias each method
estimates, against the true bias where known; (4) the same for X and Y.

Methods run through gyrogate.estimator.api (40-frame blocks, as in the daemon); a method whose
module is not there is left out and named in the figure. matplotlib with the Agg backend, so
no display is needed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gyrogate.estimator.angles import angle_diff_deg, unwrap_deg
from gyrogate.estimator.api import EstimatorContext, make_estimator, run_method
from gyrogate.progress import ProgressBar
from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries

MIN_COURSE_SPEED_MPS = 4.0  # course as a heading reference for the error panel
PLOT_COURSE_SPEED_MPS = 1.0  # below this a course from positions is noise: not drawn
METHOD_COLOURS = {
    "raw": "#b0b0b0",
    "static": "#e08a2c",
    "paper": "#2c7be0",
    "fused": "#1a9e3a",
}


@dataclass
class Truth:
    t_s: np.ndarray
    heading_deg: np.ndarray
    bias_dps: np.ndarray | None = None  # (N, 3) when the truth carries it


@dataclass
class ReportData:
    imu: ImuSeries
    gps: GpsSeries
    truth: Truth | None
    compass_deg: np.ndarray
    methods: dict[str, HeadingSeries]
    skipped: dict[str, str] = field(default_factory=dict)
    declination_deg: float | None = None


class _Counting:
    """Passes blocks to an estimator and tells a progress callback how many samples went by."""

    def __init__(self, inner: Any, tick: Callable[[int], None]) -> None:
        self._inner = inner
        self._tick = tick
        self.name = getattr(inner, "name", "")

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        out = self._inner.update(imu, gps)
        self._tick(len(imu))
        return out

    def get_state(self) -> dict[str, Any]:
        return self._inner.get_state()

    def set_state(self, state: Mapping[str, Any]) -> None:
        self._inner.set_state(state)


def compass_heading(imu: ImuSeries, declination_deg: float | None) -> np.ndarray:
    """The paper's EKF line: tilt from the tilt EKF, then the tilt-compensated compass."""
    from gyrogate.estimator.compass import compass_heading_deg
    from gyrogate.estimator.tilt import run_tilt_ekf

    roll, pitch = run_tilt_ekf(imu.t_s, imu.gyro_dps, imu.accel_g)
    return np.asarray(compass_heading_deg(imu.mag_gauss, pitch, roll, declination_deg or 0.0))


def compute_report(
    imu: ImuSeries,
    gps: GpsSeries,
    truth: Truth | None,
    methods: Sequence[str],
    declination_deg: float | None,
    progress: bool = True,
) -> ReportData:
    """Run the methods and the compass over the drive (with a progress bar for long drives)."""
    context = EstimatorContext(declination_deg=declination_deg)
    results: dict[str, HeadingSeries] = {}
    skipped: dict[str, str] = {}
    for name in methods:
        try:
            est = make_estimator(name, context)
        except (ImportError, AttributeError) as exc:
            skipped[name] = f"not available ({exc})"
            continue
        bar = ProgressBar(len(imu), label=f"report {name}")
        bar.enabled = bar.enabled and progress
        try:
            results[name] = run_method(_Counting(est, bar.advance), imu, gps)
        except Exception as exc:
            skipped[name] = f"failed: {type(exc).__name__}: {exc}"
        finally:
            bar.close()
    return ReportData(
        imu, gps, truth, compass_heading(imu, declination_deg), results, skipped, declination_deg
    )


def _broken_at_wraps(y: np.ndarray) -> np.ndarray:
    """A wrapped heading with NaN where it jumps across 0/360, so lines do not streak."""
    y = np.asarray(y, dtype=float).copy()
    if len(y) > 1:
        jumps = np.abs(np.diff(y)) > 180.0
        y[1:][jumps] = np.nan
    return y


def _decimate(n: int, max_points: int = 20_000) -> slice:
    return slice(None, None, max(1, n // max_points))


def _heading_at(t_s: np.ndarray, heading_deg: np.ndarray, t_q: np.ndarray) -> np.ndarray:
    ok = np.isfinite(heading_deg)
    if ok.sum() < 2:
        return np.full(len(t_q), np.nan)
    return np.mod(np.interp(t_q, t_s[ok], unwrap_deg(heading_deg[ok])), 360.0)


def plot_report(data: ReportData, out_path: str | Path, title: str = "") -> None:
    """Write the report PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imu, gps, truth = data.imu, data.gps, data.truth
    t0 = float(imu.t_s[0])
    span_s = float(imu.t_s[-1] - t0)
    scale, unit = (60.0, "min") if span_s > 900 else (1.0, "s")
    tx = (imu.t_s - t0) / scale
    dec = _decimate(len(imu))
    has_bias = any(np.isfinite(h.bias_dps).any() for h in data.methods.values())
    n_panels = 4 if has_bias else 2
    fig, axes = plt.subplots(
        n_panels, 1, figsize=(13, 3.2 * n_panels + 0.6), sharex=True, squeeze=False
    )
    ax = axes[:, 0]

    # (1) Headings, as in the paper's Figures 5-7.
    moving = (
        gps.valid
        & np.isfinite(gps.cog_deg)
        & (np.nan_to_num(gps.speed_mps) > PLOT_COURSE_SPEED_MPS)
    )
    gx = (gps.t_s - t0) / scale
    if moving.any():
        ax[0].step(
            gx[moving],
            _broken_at_wraps(gps.cog_deg[moving]),
            where="post",
            color="#404040",
            lw=1.2,
            label="GPS course",
        )
    ax[0].plot(
        tx[dec],
        _broken_at_wraps(data.compass_deg[dec]),
        color="black",
        lw=0.6,
        label="compass (EKF tilt)",
    )
    for name, h in data.methods.items():
        ax[0].plot(
            tx[dec],
            _broken_at_wraps(h.heading_deg[dec]),
            lw=1.0,
            color=METHOD_COLOURS.get(name),
            label=f"gyro {name}",
        )
    if truth is not None:
        tt = (truth.t_s - t0) / scale
        d2 = _decimate(len(tt))
        ax[0].plot(
            tt[d2],
            _broken_at_wraps(truth.heading_deg[d2]),
            "--",
            color="#c02020",
            lw=0.8,
            label="true heading",
        )
    ax[0].set_ylim(0, 360)
    ax[0].set_yticks(range(0, 361, 90))
    ax[0].set_ylabel("heading (deg)")
    _legend(ax[0])

    # (2) Heading error.
    if truth is not None:
        ref_t, ref = truth.t_s, truth.heading_deg
        ref_name = "truth"
    else:
        keep = moving & (np.nan_to_num(gps.speed_mps) > MIN_COURSE_SPEED_MPS)
        ref_t, ref = gps.t_s[keep], gps.cog_deg[keep]
        ref_name = f"GPS course (> {MIN_COURSE_SPEED_MPS:g} m/s)"
    series = {"compass": data.compass_deg, **{n: h.heading_deg for n, h in data.methods.items()}}
    for name, heading in series.items():
        if len(ref_t) < 2:
            break
        if truth is not None:
            at = _heading_at(imu.t_s, heading, ref_t)
            x = (ref_t - t0) / scale
            d2 = _decimate(len(x))
            err = np.asarray(angle_diff_deg(at, ref))
            ax[1].plot(
                x[d2],
                _broken_at_wraps(err[d2]),
                lw=0.8,
                color=METHOD_COLOURS.get(name, "black"),
                label=name,
            )
        else:
            at = _heading_at(imu.t_s, heading, ref_t)
            err = np.asarray(angle_diff_deg(at, ref))
            ax[1].plot(
                (ref_t - t0) / scale,
                err,
                ".",
                ms=2,
                color=METHOD_COLOURS.get(name, "black"),
                label=name,
            )
    ax[1].axhline(0, color="black", lw=0.5)
    ax[1].set_ylabel(f"error vs {ref_name} (deg)")
    lim = 30.0
    ax[1].set_ylim(-lim, lim)
    _legend(ax[1])

    # (3, 4) Bias, estimated against true.
    if has_bias:
        for axis_i, axis_name in ((2, "z"),):
            _bias_panel(ax[2], tx, dec, data, truth, t0, scale, axis_i, axis_name)
        for axis_i, axis_name in ((0, "x"), (1, "y")):
            _bias_panel(ax[3], tx, dec, data, truth, t0, scale, axis_i, axis_name)
        ax[2].set_ylabel("Z gyro bias (deg/s)")
        ax[3].set_ylabel("X, Y gyro bias (deg/s)")
        _legend(ax[2])
        _legend(ax[3])

    ax[-1].set_xlabel(f"time ({unit})")
    head = title or "heading report"
    if data.skipped:
        head += "  —  not shown: " + ", ".join(f"{k} ({v})" for k, v in data.skipped.items())
    fig.suptitle(head[:180], fontsize=10)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)


def _legend(axis) -> None:
    axis.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False)


def _bias_panel(axis, tx, dec, data, truth, t0, scale, i, name) -> None:
    style = "-" if name == "z" else (":" if name == "y" else "-.")
    for method, h in data.methods.items():
        b = h.bias_dps[:, i]
        if np.isfinite(b).any():
            axis.plot(
                tx[dec],
                b[dec],
                style,
                lw=1.0,
                color=METHOD_COLOURS.get(method),
                label=f"{method} {name}",
            )
    if truth is not None and truth.bias_dps is not None:
        tt = (truth.t_s - t0) / scale
        d2 = _decimate(len(tt))
        axis.plot(
            tt[d2], truth.bias_dps[d2, i], style, color="#c02020", lw=1.2, label=f"true {name}"
        )
