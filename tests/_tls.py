"""A throwaway certificate authority and a server certificate it signed, for the TLS tests
(gyrogate.bench.pki: the benches use the same)."""

from gyrogate.bench.pki import Pki, make_pki

__all__ = ["Pki", "make_pki"]
