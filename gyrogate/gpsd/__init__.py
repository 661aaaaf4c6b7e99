"""The gpsd-compatible output: the JSON protocol (TPV, ATT), the TCP server, its settings."""
