"""The fused estimator's outputs on a short seeded town drive, pinned to recorded values.

The values in tests/data/fused_pinned.json are recorded by `python
tests/test_estimator_fused_pinned.py`; any restructuring must reproduce them (to 1e-9 deg),
and a state saved in the format of the time before the filters were split into modules (no
mounting fields, no held zero-rate updates) must still load and go on to the same values.
They were first recorded from the estimator before that split, and recorded again only when
a change of the filter meant to move them (the commit says which and why): the last, a
course held `cog_burst_margin_s` and dropped with a rejected course near it, and a rejection
streak broken by a stop or a GPS gap (`cog_reject_gap_s`).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gyrogate.bench.mounting import run_blocks
from gyrogate.estimator.api import EstimatorContext, run_method
from gyrogate.estimator.fused import FusedEstimator
from gyrogate.records import GpsSeries, ImuSeries

DATA = Path(__file__).parent / "data" / "fused_pinned.json"
EVERY = 50  # pinned samples: one in 50 (0.5 s at 100 Hz)
SPLIT = 7513  # where the saved state is taken: mid-block, between two filter updates
FIELDS = ("heading_deg", "heading_sigma_deg", "pitch_deg", "roll_deg")
# Fields of the saved state added after the split: left out of the recorded state, which
# stays in the format of that time.
# cog_held stays: a state of the old format holds no courses, and those held at the split
# belong to the run it continues.
NEWER_FIELDS = ("mount_r", "mounting", "zupt_held", "t_reject0", "t_cog_seen", "t_cog_rejected")


def _drive() -> tuple[ImuSeries, GpsSeries, dict[str, EstimatorContext]]:
    from gyrogate.sim.drive import generate_drive
    from gyrogate.sim.scenario import load_scenario
    from gyrogate.sim.world import World

    # city30's town receiver (multipath, stalled fixes, no-fix spells), two and a half minutes.
    sc = dataclasses.replace(load_scenario("city30", seed=5), duration_s=150.0)
    world = World(sc)
    drive = generate_drive(world, 100.0)
    contexts = {
        "known": EstimatorContext(world.declination_deg, world.field_norm_gauss, world.dip_deg),
        "unknown": EstimatorContext(declination_deg=None),
    }
    return drive.imu, drive.gps, contexts


def _pins(out: Any) -> dict[str, list[float]]:
    pins = {name: getattr(out, name)[::EVERY].tolist() for name in FIELDS}
    pins["bias_z_dps"] = out.bias_dps[::EVERY, 2].tolist()
    return pins


def _record() -> dict[str, Any]:
    imu, gps, contexts = _drive()
    doc: dict[str, Any] = {"every": EVERY, "split": SPLIT, "runs": {}}
    for name, plain in contexts.items():
        ctx = _given_mounting(plain)
        out = run_method(FusedEstimator(ctx), imu, gps, ctx)
        first = FusedEstimator(ctx)
        run_method(first, imu.slice(0, SPLIT), gps.between(-np.inf, imu.t_s[SPLIT]), ctx)
        state = first.get_state()
        for key in NEWER_FIELDS:
            del state[key]
        doc["runs"][name] = {"pins": _pins(out), "state": state}
    return doc


@pytest.fixture(scope="module")
def recorded() -> dict[str, Any]:
    return json.loads(DATA.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def drive() -> tuple[ImuSeries, GpsSeries, dict[str, EstimatorContext]]:
    return _drive()


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a - b + 180.0) % 360.0 - 180.0


def _assert_pins(out: dict[str, list[float]], ref: dict[str, list[float]]) -> None:
    for name, values in ref.items():
        got, want = np.array(out[name]), np.array(values)
        assert got.shape == want.shape, name
        diff = _angle_diff(got, want) if name == "heading_deg" else got - want
        assert np.abs(diff).max() <= 1e-9, f"{name}: off by {np.abs(diff).max():.3g}"


@pytest.mark.parametrize("context", ["known", "unknown"])
def test_outputs_match_the_recorded_values(recorded, drive, context: str) -> None:
    imu, gps, contexts = drive
    ctx = _given_mounting(contexts[context])
    out = run_method(FusedEstimator(ctx), imu, gps, ctx)
    _assert_pins(_pins(out), recorded["runs"][context]["pins"])


@pytest.mark.parametrize("context", ["known", "unknown"])
def test_a_state_saved_in_the_old_format_loads_and_goes_on_the_same(
    recorded, drive, context: str
) -> None:
    imu, gps, contexts = drive
    ctx = _given_mounting(contexts[context])
    est = FusedEstimator(ctx)
    est.set_state(recorded["runs"][context]["state"])
    heading = run_blocks(est, imu.slice(SPLIT, len(imu)), gps, resume=True)[0].heading_deg
    # The pins after the split: samples SPLIT.. of the whole run, one in EVERY.
    first = -(-SPLIT // EVERY) * EVERY
    want = np.array(recorded["runs"][context]["pins"]["heading_deg"][first // EVERY :])
    got = heading[first - SPLIT :: EVERY]
    assert np.abs(_angle_diff(got, want)).max() <= 1e-6


def _given_mounting(ctx: EstimatorContext) -> EstimatorContext:
    """The context with the mounting given as the car's own axes (the drive's samples are),
    so that nothing is learned in its place: the estimator as it was recorded."""
    return dataclasses.replace(ctx, mounting_rpy_deg=(0.0, 0.0, 0.0))


if __name__ == "__main__":
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(_record(), allow_nan=False) + "\n", encoding="utf-8")
    print(f"wrote {DATA}", file=sys.stderr)
