"""The estimator interface every method implements, and the registry of methods by name.

An estimator is fed the daemon's unit of work, a block of IMU samples (40 frames in the
daemon; any length in replay) plus the GPS fixes whose time falls inside that block, and
returns one output row per IMU sample. Feeding a drive block by block must give the same
result as feeding it sample by sample (tests/test_estimator_blocks.py checks every method).
Pure numpy: no I/O, no clock; time comes only from the samples' own timestamps.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from gyrogate.records import GpsSeries, HeadingSeries, ImuSeries


@dataclass(frozen=True)
class EstimatorContext:
    """What every method is told up front.

    declination_deg: magnetic declination, east positive (true = magnetic + declination);
        None means not known yet (a method may then report magnetic heading or learn it).
    mag_field_gauss: expected local field magnitude, when known (disturbance detection).
    mag_dip_deg: expected inclination, positive down, when known.
    mounting_rpy_deg: how the IMU sits in the car, when given: ZYX roll, pitch, yaw of the
        sensor's axes in the car's FRD axes (the samples are in the sensor's). None: not
        given; a method may then learn it (`fused` does) or take the samples as the car's.
    """

    declination_deg: float | None = 0.0
    mag_field_gauss: float | None = None
    mag_dip_deg: float | None = None
    mounting_rpy_deg: tuple[float, float, float] | None = None


class HeadingEstimator(Protocol):
    name: str

    def update(self, imu: ImuSeries, gps: GpsSeries) -> HeadingSeries:
        """Process one block of IMU samples and the GPS fixes with t inside the block."""
        ...

    def get_state(self) -> dict[str, Any]:
        """Learned state (biases, heading, ...) as JSON-serialisable values."""
        ...

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restore what get_state returned, so a restarted daemon does not start over."""
        ...


# name -> "module:Class"; imported only when asked for.
METHODS: dict[str, str] = {
    "raw": "gyrogate.estimator.baselines:RawEstimator",
    "static": "gyrogate.estimator.baselines:StaticEstimator",
    "paper": "gyrogate.estimator.paper:PaperEstimator",
    "fused": "gyrogate.estimator.fused:FusedEstimator",
}


def make_estimator(method: str, context: EstimatorContext, **params: Any) -> HeadingEstimator:
    try:
        target = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})") from None
    module_name, class_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    est: HeadingEstimator = cls(context, **params)
    return est


def run_method(
    method: str | HeadingEstimator,
    imu: ImuSeries,
    gps: GpsSeries,
    context: EstimatorContext | None = None,
    block_frames: int = 40,
    **params: Any,
) -> HeadingSeries:
    """Run a whole recording through a method in blocks of `block_frames` samples."""
    est = (
        make_estimator(method, context or EstimatorContext(), **params)
        if isinstance(method, str)
        else method
    )
    parts = []
    for start in range(0, len(imu), block_frames):
        block = imu.slice(start, start + block_frames)
        t_stop = imu.t_s[start + block_frames] if start + block_frames < len(imu) else float("inf")
        t_start = block.t_s[0] if start > 0 else float("-inf")
        parts.append(est.update(block, gps.between(t_start, t_stop)))
    return HeadingSeries.concatenate(parts)


class InvalidStateError(ValueError):
    """A saved estimator state that must not be restored (wrong shape, not finite, out of
    range, missing fields): the estimator starts fresh instead."""
