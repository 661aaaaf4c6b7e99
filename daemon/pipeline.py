"""Blocks to headings: decode, pair with the GPS fixes inside each block, estimate, and cut
one candidate heading record per `heading_interval_s` of sensor time; the record policy
(daemon.record_policy.RecordSelector) says which candidates are saved and sent. The full-rate
recording (raw blocks, fixes) is the daemon's and does not depend on it.

Runs on the event loop, once per 40-frame block (never per sample). Fixes are paired with
blocks by time, exactly as a replay of the recording pairs them (storage.recording
.block_fix_windows): block k gets the fixes with t in [t_first(k), t_first(k+1)). A block
therefore waits until a fix at or after t_first(k+1) has arrived (fixes come in time order,
so none inside the block can follow) or until the newest block is `gps_hold_s` of sensor time
past it (a silent GPS must not hold up the estimate). A fix that arrives after its block went
through is stored but not estimated (counted as late).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gyrogate.daemon.record_policy import RecordSelector
from gyrogate.drivers.adis16405.mounting import Mounting
from gyrogate.estimator.api import HeadingEstimator
from gyrogate.estimator.compass import apply_mag_calibration
from gyrogate.records import GpsFix, HeadingRecord, HeadingSeries, ImuSeries
from gyrogate.storage.recording import frames_to_imu, gps_series

if TYPE_CHECKING:
    from gyrogate.storage import BlockStore


@dataclass(slots=True)
class Estimate:
    """The newest estimator output (one sample), for status and records."""

    t_s: float = math.nan
    heading_deg: float = math.nan
    heading_sigma_deg: float = math.nan
    pitch_deg: float = math.nan
    roll_deg: float = math.nan
    bias_dps: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    mag_ok: bool = False


class Pipeline:
    """estimator: a HeadingEstimator. gyro_range_dps, mounting: to decode raw words.
    vehicle, method: for the records. heading_interval_s: sensor seconds between records.
    gps_hold_s: longest wait of a block for its fixes (sensor s). fix_valid_s: a fix older
    than this (sensor s) does not count as current for gps_ok. mag_cal: (hard_iron_gauss (3,),
    soft_iron (3, 3)) of `gyrogate calibrate mag`, applied as m_cal = S (m - h) to the
    decoded car-frame magnetometer before the estimator; None: the field as measured.
    selector: the record policy the candidates go through; None: every candidate is kept."""

    def __init__(
        self,
        estimator: HeadingEstimator,
        *,
        gyro_range_dps: int,
        mounting: Mounting,
        vehicle: str,
        method: str,
        heading_interval_s: float = 1.0,
        gps_hold_s: float = 2.0,
        fix_valid_s: float = 2.0,
        mag_cal: tuple[list[float], list[list[float]]] | None = None,
        selector: RecordSelector | None = None,
    ) -> None:
        self.estimator = estimator
        self.selector = selector
        self.mag_cal = mag_cal
        self.gyro_range_dps = gyro_range_dps
        self.mounting = mounting
        self.vehicle = vehicle
        self.method = method
        self.heading_interval_s = heading_interval_s
        self.gps_hold_s = gps_hold_s
        self.fix_valid_s = fix_valid_s
        self._blocks: deque[ImuSeries] = deque()
        self._fixes: deque[GpsFix] = deque()
        self._newest_fix_t = -math.inf
        self._processed_to = -math.inf  # fixes before this went to an estimated block
        self._first = True
        self._next_record_t = math.nan
        self._last_fix: GpsFix | None = None
        self.latest = Estimate()
        self.samples = 0
        self.dropped_frames = 0
        self.blocks_estimated = 0
        self.late_fixes = 0
        self.gaps_s: list[float] = []  # sensor-time gaps longer than 3 poll periods (recent)
        self._prev_t = math.nan

    # -- input -------------------------------------------------------------------------

    def add_fix(self, fix: GpsFix) -> None:
        if fix.t_unix_s < self._processed_to:
            self.late_fixes += 1
            return
        self._fixes.append(fix)
        self._newest_fix_t = max(self._newest_fix_t, fix.t_unix_s)

    def add_block(
        self,
        words: np.ndarray,
        t_unix_s: np.ndarray,
        decoded: tuple[ImuSeries, int] | None = None,
    ) -> list[HeadingRecord]:
        """Decode one raw block; returns the heading records that became due and that the
        record policy keeps. decoded: frames_to_imu's result for this block with the
        pipeline's gyro range and mounting, when the caller has it already (the daemon
        decodes each block once for the pipeline and the driving events); None: decoded
        here."""
        if decoded is None:
            decoded = frames_to_imu(words, t_unix_s, self.gyro_range_dps, self.mounting)
        imu, dropped = decoded
        self.dropped_frames += dropped
        return self.add_imu(imu)

    def add_imu(self, imu: ImuSeries) -> list[HeadingRecord]:
        """One decoded block (car frame, as measured): what add_block does after decoding.
        `imu` itself is left as it is (the driving events may hold the same samples)."""
        if self.mag_cal is not None:
            imu = ImuSeries(
                imu.t_s,
                imu.gyro_dps,
                imu.accel_g,
                apply_mag_calibration(imu.mag_gauss, *self.mag_cal),
            )
        if len(imu):
            self._blocks.append(imu)
        return self.advance()

    # -- processing --------------------------------------------------------------------

    def pending_blocks(self) -> int:
        return len(self._blocks)

    def advance(self, final: bool = False) -> list[HeadingRecord]:
        """Estimate every block whose fixes are all in (or that waited long enough); with
        final, the rest too (shutdown: the last block takes every fix left)."""
        records: list[HeadingRecord] = []
        while self._blocks:
            head = self._blocks[0]
            if len(self._blocks) >= 2:
                boundary = float(self._blocks[1].t_s[0])
                newest = float(self._blocks[-1].t_s[-1])
                ready = (
                    final or self._newest_fix_t >= boundary or newest - boundary >= self.gps_hold_s
                )
            elif final:
                boundary = math.inf
                ready = True
            else:
                break
            if not ready:
                break
            self._blocks.popleft()
            records.extend(self._estimate(head, boundary))
        return records if self.selector is None else self.selector.select(records)

    def _take_fixes(self, t_stop: float) -> list[GpsFix]:
        out = []
        while self._fixes and self._fixes[0].t_unix_s < t_stop:
            out.append(self._fixes.popleft())
        return out

    def _estimate(self, imu: ImuSeries, t_stop: float) -> list[HeadingRecord]:
        fixes = self._take_fixes(t_stop)
        self._first = False
        self._processed_to = t_stop
        gps = gps_series(fixes)
        out = self.estimator.update(imu, gps)
        self.blocks_estimated += 1
        self.samples += len(imu)
        t0 = float(imu.t_s[0])
        if self._prev_t == self._prev_t and t0 - self._prev_t > 0.5:
            self.gaps_s = [*self.gaps_s[-9:], round(t0 - self._prev_t, 3)]
        self._prev_t = float(imu.t_s[-1])
        records = self._records(out, imu, fixes)
        i = len(out) - 1
        self.latest = self._estimate_at(out, imu, i)
        return records

    def _estimate_at(self, out: HeadingSeries, imu: ImuSeries, i: int) -> Estimate:
        b = out.bias_dps[i]
        return Estimate(
            float(out.t_s[i]),
            float(out.heading_deg[i]),
            float(out.heading_sigma_deg[i]),
            float(out.pitch_deg[i]),
            float(out.roll_deg[i]),
            (float(b[0]), float(b[1]), float(b[2])),
            bool(np.isfinite(imu.mag_gauss[i]).all()),
        )

    def _records(
        self, out: HeadingSeries, imu: ImuSeries, fixes: list[GpsFix]
    ) -> list[HeadingRecord]:
        """A record at each multiple of heading_interval_s crossed in this block: the sample
        at or after the instant, with the newest fix at that time."""
        step = self.heading_interval_s
        t = out.t_s
        if self._next_record_t != self._next_record_t:
            self._next_record_t = math.ceil(float(t[0]) / step) * step
        records = []
        fi = 0
        while self._next_record_t <= t[-1]:
            i = int(np.searchsorted(t, self._next_record_t, side="left"))
            ti = float(t[i])
            while fi < len(fixes) and fixes[fi].t_unix_s <= ti:
                self._last_fix = fixes[fi]
                fi += 1
            records.append(self._record(self._estimate_at(out, imu, i), self._last_fix))
            # A gap skips the instants inside it rather than emitting a burst of copies.
            self._next_record_t = max(
                self._next_record_t + step, math.floor(ti / step) * step + step
            )
        for f in fixes[fi:]:
            self._last_fix = f
        return records

    def _record(self, e: Estimate, fix: GpsFix | None) -> HeadingRecord:
        nan = math.nan
        current = (
            fix
            if fix is not None and fix.valid and e.t_s - fix.t_unix_s <= self.fix_valid_s
            else None
        )
        return HeadingRecord(
            vehicle=self.vehicle,
            t_unix_s=e.t_s,
            lat_deg=current.lat_deg if current else nan,
            lon_deg=current.lon_deg if current else nan,
            speed_mps=current.speed_mps if current else nan,
            cog_deg=current.course_deg if current else nan,
            heading_deg=e.heading_deg,
            heading_sigma_deg=e.heading_sigma_deg,
            pitch_deg=e.pitch_deg,
            roll_deg=e.roll_deg,
            gyro_bias_dps=e.bias_dps,
            mag_ok=e.mag_ok,
            gps_ok=current is not None,
            method=self.method,
        )


def replay_recording(
    store: BlockStore,
    estimator: HeadingEstimator,
    mag_cal: tuple[list[float], list[list[float]]] | None = None,
) -> HeadingSeries:
    """Run a stored recording (a BlockStore) through `estimator` block by block, each block
    with the fixes the daemon gave it (storage.recording.block_fix_windows): a replay from
    raw that gives the live run's headings, sample for sample. mag_cal: as Pipeline's."""
    from gyrogate.storage.recording import block_fix_windows, iter_recording

    parts = [imu for _, imu in iter_recording(store)]
    if mag_cal is not None:
        for p in parts:
            p.mag_gauss = apply_mag_calibration(p.mag_gauss, *mag_cal)
    fixes = gps_series(store.fixes())
    windows = block_fix_windows([float(p.t_s[0]) for p in parts])
    out = [
        estimator.update(imu, fixes.between(lo, hi))
        for imu, (lo, hi) in zip(parts, windows, strict=True)
    ]
    return HeadingSeries.concatenate(out)
