"""Settings of the gpsd-compatible output ([gpsd] in the configuration file)."""

from __future__ import annotations

from dataclasses import dataclass

from gyrogate.settings import setting


@dataclass(frozen=True)
class GpsdSettings:
    enabled: bool = setting(False, doc="serve TPV and ATT to local gpsd clients")
    host: str = setting(
        "127.0.0.1", doc="listen address of the gpsd JSON server (0.0.0.0: every interface)"
    )
    port: int = setting(
        2947, doc="listen port (2947 is gpsd's; use another if gpsd runs)", min=0, max=65535
    )
    hdt_udp: str = setting(
        "",
        doc="HOST:PORT to send each heading to as an NMEA $HCHDT datagram (for a real gpsd "
        "started with udp://HOST:PORT); empty: not sent",
    )

    def __post_init__(self) -> None:
        if self.hdt_udp:
            parse_target(self.hdt_udp)


def parse_target(text: str) -> tuple[str, int]:
    """ "host:port" (or "[v6]:port") as (host, port); ValueError says what is wrong."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)
