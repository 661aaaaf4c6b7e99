"""NMEA sentences as a u-blox 6 (LEA-6S, firmware 7.03) writes them, from a `GpsFix`.

Pure functions. Field formats follow the u-blox 6 output: time hhmmss.ss, latitude
ddmm.mmmmm, longitude dddmm.mmmmm, speed in knots and km/h with 3 decimals, course with 2,
altitude and geoid separation with 1, DOPs with 2, satellite count with 2 digits. Without a
fix the receiver empties the position fields (docs/devices.md: `$GPRMC,,V,,,,,,,,,,N*53`,
`$GPGGA,,,,,,0,00,99.99,,,,,,*48` when it knows no time either).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gyrogate.drivers.gps.nmea import format_sentence
from gyrogate.drivers.gps.nmea_encode import NO_FIX_DOP, fix_fields, gga_body, rmc_body
from gyrogate.records import GpsFix

SENTENCE_ORDER = ("RMC", "VTG", "GGA", "GSA", "GSV", "GLL")

BANNER = (
    "GPTXT,01,01,02,u-blox ag - www.u-blox.com",
    "GPTXT,01,01,02,HW  UBX-G60xx  00040007 FF7FFFFFp",
    "GPTXT,01,01,02,ROM CORE 7.03 (45969) Mar 17 2011 16:18:34",
    "GPTXT,01,01,02,ANTSUPERV=AC SD PDoS SR",
    "GPTXT,01,01,02,ANTSTATUS=DONTKNOW",
)

# EGM96 geoid height near Sofia (m): GGA gives altitude above mean sea level plus this.
DEFAULT_GEOID_SEP_M = 40.0


@dataclass(frozen=True, slots=True)
class SkySatellite:
    prn: int
    elevation_deg: int
    azimuth_deg: int
    snr_dbhz: int | None  # None: in view but not tracked
    used: bool


# A fixed constellation: PRN, elevation, azimuth at t = 0 (highest first).
_SKY = (
    (12, 71, 156),
    (25, 63, 287),
    (14, 52, 52),
    (31, 45, 210),
    (2, 38, 118),
    (29, 33, 329),
    (6, 27, 81),
    (24, 22, 178),
    (21, 17, 248),
    (18, 12, 15),
    (10, 8, 300),
    (32, 5, 140),
    (4, 3, 95),
    (16, 2, 20),
)


def sky(num_used: int, t_s: float) -> list[SkySatellite]:
    """Satellites in view: the `num_used` highest tracked and used, a few more low ones
    visible; azimuths drift slowly with time (deterministic)."""
    num_used = max(0, min(num_used, 12))
    in_view = min(len(_SKY), max(num_used + 3, 4))
    out = []
    for k, (prn, elev, az0) in enumerate(_SKY[:in_view]):
        az = int(az0 + t_s * 0.004) % 360
        used = k < num_used
        snr = 30 + elev // 4 if used else (None if k % 2 else 18)
        out.append(SkySatellite(prn, elev, az, snr, used))
    return out


@dataclass(frozen=True, slots=True)
class Dops:
    """Dilutions of precision of one epoch (dimensionless)."""

    gdop: float
    pdop: float
    tdop: float
    vdop: float
    hdop: float
    ndop: float
    edop: float


def dops(hdop: float) -> Dops:
    """The DOPs of the emulated constellation for a fix's HDOP (NaN: no fix, all 99.99).

    The geometry is fixed: PDOP 1.6 x HDOP, TDOP 0.8 x PDOP, HDOP split evenly north/east;
    the NMEA GSA and the UBX NAV-DOP carry the same figures.
    """
    if not math.isfinite(hdop):
        return Dops(*(NO_FIX_DOP,) * 7)
    pdop = max(hdop * 1.6, hdop)
    vdop = math.sqrt(max(pdop * pdop - hdop * hdop, 0.0))
    tdop = 0.8 * pdop
    return Dops(
        gdop=math.hypot(pdop, tdop),
        pdop=pdop,
        tdop=tdop,
        vdop=vdop,
        hdop=hdop,
        ndop=hdop / math.sqrt(2.0),
        edop=hdop / math.sqrt(2.0),
    )


def epoch_bodies(
    fix: GpsFix,
    sky_sats: list[SkySatellite],
    *,
    keep_time: bool = True,
    geoid_sep_m: float = DEFAULT_GEOID_SEP_M,
    enabled: frozenset[str] | set[str] = frozenset(SENTENCE_ORDER),
) -> list[str]:
    """The bodies (between '$' and '*') of one epoch's sentences, in u-blox order.

    keep_time: when the fix is invalid, still report the receiver's time and date (what a
    receiver does after it once had a fix); False gives the cold-start forms without time.
    """
    has_time = math.isfinite(fix.t_unix_s) and (fix.valid or keep_time)
    f = fix_fields(fix, has_time)
    tod, valid = f.tod, f.valid
    out: list[str] = []
    if valid:
        lat, ns, lon, ew, kn, cog = f.lat, f.ns, f.lon, f.ew, f.knots, f.course
        used = [s for s in sky_sats if s.used]
        d = dops(fix.hdop if math.isfinite(fix.hdop) else 1.0)
        hdop, pdop, vdop = d.hdop, d.pdop, d.vdop
        sentences = {
            "RMC": rmc_body(f),
            "VTG": f"GPVTG,{cog},T,,M,{kn},N,{f.kmh},K,A",
            "GGA": gga_body(f, fix.num_sats, hdop, geoid_sep_m),
            "GSA": "GPGSA,A,3,"
            + ",".join([f"{s.prn:02d}" for s in used[:12]] + [""] * (12 - len(used[:12])))
            + f",{pdop:.2f},{hdop:.2f},{vdop:.2f}",
            "GLL": f"GPGLL,{lat},{ns},{lon},{ew},{tod},A,A",
        }
    else:
        d = f"{NO_FIX_DOP:.2f}"
        sentences = {
            "RMC": rmc_body(f),
            "VTG": "GPVTG,,,,,,,,,N",
            "GGA": gga_body(f, 0, math.nan, geoid_sep_m),
            "GSA": "GPGSA,A,1,,,,,,,,,,,,," + f"{d},{d},{d}",
            "GLL": f"GPGLL,,,,,{tod},V,N",
        }
    for kind in SENTENCE_ORDER:
        if kind not in enabled:
            continue
        if kind == "GSV":
            out.extend(gsv_bodies(sky_sats if valid or has_time else []))
        else:
            out.append(sentences[kind])
    return out


def gsv_bodies(sats: list[SkySatellite]) -> list[str]:
    """GSV split over as many sentences as needed, four satellites each."""
    if not sats:
        return ["GPGSV,1,1,00"]
    n_msgs = (len(sats) + 3) // 4
    out = []
    for i in range(n_msgs):
        fields = [f"GPGSV,{n_msgs},{i + 1},{len(sats):02d}"]
        for s in sats[4 * i : 4 * i + 4]:
            snr = "" if s.snr_dbhz is None else f"{s.snr_dbhz:02d}"
            fields.append(f"{s.prn:02d},{s.elevation_deg:02d},{s.azimuth_deg:03d},{snr}")
        out.append(",".join(fields))
    return out


def sentence_bytes(body: str) -> bytes:
    """A complete line on the wire: '$', body, '*HH', CR LF."""
    return (format_sentence(body) + "\r\n").encode("ascii")
