"""gyrogate: a vehicle telematics gateway with dynamic gyroscope bias compensation."""

__version__ = "0.1.0"
