"""Merging the NMEA sentences of one navigation epoch into a `GpsFix`.

The u-blox 6 writes, per epoch, RMC VTG GGA GSA GSV.. GLL (the enabled ones, in that order).
An epoch is recognised by its time tag (RMC, GGA, GLL carry hhmmss.ss): a different tag starts
a new epoch, the same tag continues it. When a tag is missing (VTG, GSA) or empty (without a
fix the receiver may send no time at all: `$GPRMC,,V,...`), the u-blox order decides: a
sentence that does not come later in RMC VTG GGA GSA GLL than those already seen (a repeat, or
RMC after GLL) starts a new epoch. A fix is emitted
as soon as the `required` sentences of the epoch have arrived (RMC and GGA by default: lowest
latency), otherwise when the next epoch starts or on `flush()`; never twice for one epoch.
"""

from __future__ import annotations

import calendar
import datetime as dt
import math

from gyrogate.drivers.gps.nmea import Gga, Gll, Gsa, NmeaDelta, Rmc, Vtg
from gyrogate.records import GpsFix

DEFAULT_REQUIRED = frozenset({"RMC", "GGA"})
_ORDER = {"RMC": 0, "VTG": 1, "GGA": 2, "GSA": 3, "GLL": 5}  # GSV (4) is not merged
_DAY_S = 86400.0


class EpochAssembler:
    """Feed deltas in arrival order with `push`; get each epoch's GpsFix once.

    required: the sentence kinds whose arrival completes an epoch (default RMC and GGA). The
    receiver narrows it when sentences are disabled.

    `t_unix_s` of a fix is the receiver's UTC time: the RMC date with the time of day; epochs
    without an RMC take the last date seen (rolling over at midnight). It is NaN when the
    receiver gives no time or no date has been seen yet.
    """

    def __init__(self, required: frozenset[str] = DEFAULT_REQUIRED) -> None:
        self.required = frozenset(required)
        self._last_date: dt.date | None = None
        self._last_tod_s: float | None = None
        self._reset()

    def _reset(self) -> None:
        self._tag: str | None = None
        self._seen: set[str] = set()
        self._max_rank = -1
        self._rmc: Rmc | None = None
        self._gga: Gga | None = None
        self._vtg: Vtg | None = None
        self._gsa: Gsa | None = None
        self._gll: Gll | None = None
        self._emitted = False

    def push(self, delta: NmeaDelta) -> list[GpsFix]:
        """Add one sentence; returns the fixes it completes (zero, one, rarely two)."""
        kind = delta.kind
        rank = _ORDER.get(kind)
        if rank is None:
            return []
        out: list[GpsFix] = []
        tag = getattr(delta, "time_tag", None)
        if self._seen:
            new_epoch = tag != self._tag if tag and self._tag else rank <= self._max_rank
            if new_epoch:
                if not self._emitted:
                    out.append(self._build())
                self._reset()
        self._seen.add(kind)
        self._max_rank = max(self._max_rank, rank)
        if tag and not self._tag:
            self._tag = tag
        if isinstance(delta, Rmc):
            self._rmc = delta
        elif isinstance(delta, Gga):
            self._gga = delta
        elif isinstance(delta, Vtg):
            self._vtg = delta
        elif isinstance(delta, Gsa):
            self._gsa = delta
        elif isinstance(delta, Gll):
            self._gll = delta
        if not self._emitted and self.required and self.required <= self._seen:
            out.append(self._build())
            self._emitted = True
        return out

    def flush(self) -> GpsFix | None:
        """The epoch in progress, if not yet emitted (e.g. when the line goes quiet).

        The epoch stays open: late sentences of it are absorbed without a second fix.
        """
        if not self._seen or self._emitted:
            return None
        self._emitted = True
        return self._build()

    def _time(self) -> float:
        tod = next(
            (
                s.time_of_day_s
                for s in (self._rmc, self._gga, self._gll)
                if s is not None and s.time_of_day_s is not None
            ),
            None,
        )
        if tod is None:
            return math.nan
        if self._rmc is not None and self._rmc.date is not None:
            date = self._rmc.date
        elif self._last_date is not None:
            date = self._last_date
            if self._last_tod_s is not None and tod < self._last_tod_s - _DAY_S / 2:
                date = date + dt.timedelta(days=1)
        else:
            return math.nan
        self._last_date = date
        self._last_tod_s = tod
        return calendar.timegm(date.timetuple()) + tod

    def _build(self) -> GpsFix:
        rmc, gga, vtg, gsa, gll = self._rmc, self._gga, self._vtg, self._gsa, self._gll
        position = next(
            (s for s in (gga, rmc, gll) if s is not None and not math.isnan(s.lat_deg)), None
        )
        lat = position.lat_deg if position is not None else math.nan
        lon = position.lon_deg if position is not None else math.nan
        speed = rmc.speed_mps if rmc is not None else math.nan
        if math.isnan(speed) and vtg is not None:
            speed = vtg.speed_mps
        course = rmc.course_deg if rmc is not None else math.nan
        if math.isnan(course) and vtg is not None:
            course = vtg.course_deg
        if rmc is None and gga is None:
            valid = gll is not None and gll.valid
        else:
            valid = (rmc is None or rmc.valid) and (gga is None or gga.quality > 0)
        valid = valid and not math.isnan(lat)
        hdop = gga.hdop if gga is not None else math.nan
        if math.isnan(hdop) and gsa is not None:
            hdop = gsa.hdop
        num_sats = 0
        if gga is not None:
            num_sats = gga.num_sats
        elif gsa is not None:
            num_sats = len(gsa.prns)
        return GpsFix(
            t_unix_s=self._time(),
            lat_deg=lat,
            lon_deg=lon,
            alt_m=gga.alt_m if gga is not None else math.nan,
            speed_mps=speed,
            course_deg=course,
            valid=valid,
            hdop=hdop,
            num_sats=num_sats,
        )
