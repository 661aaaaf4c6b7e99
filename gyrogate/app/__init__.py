"""The top layer below the commands: what composes the subsystems (the full configuration of a
gateway, the report over every estimator)."""
