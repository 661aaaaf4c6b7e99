"""u-blox LEA-6S GPS driver: NMEA and UBX codecs (pure) and the receiver over pyserial."""

from gyrogate.drivers.gps.epoch import EpochAssembler
from gyrogate.drivers.gps.nmea import NmeaDecoder, NmeaFramer, NmeaStats, decode_sentence
from gyrogate.drivers.gps.receiver import GpsConfigError, GpsReceiver, GpsStats, GpsTimeoutError

__all__ = [
    "EpochAssembler",
    "GpsConfigError",
    "GpsReceiver",
    "GpsStats",
    "GpsTimeoutError",
    "NmeaDecoder",
    "NmeaFramer",
    "NmeaStats",
    "decode_sentence",
]
