"""NaN and None: the one conversion between "no value" inside (NaN, so arrays stay float) and
"no value" at a boundary (None: JSON null, SQL NULL)."""

from __future__ import annotations

import math


def none_if_nan(x: float | None) -> float | None:
    """None for None or NaN, the value as a float otherwise. Infinities are kept, so that the
    record rules still see (and refuse) them instead of a quiet null."""
    return None if x is None or math.isnan(x) else float(x)


def finite_or_none(x: float | None) -> float | None:
    """None for None, NaN or an infinity (a saved state's "not set"), the float otherwise."""
    return None if x is None or not math.isfinite(x) else float(x)


def nan_if_none(x: float | None) -> float:
    """NaN for None, the value as a float otherwise."""
    return math.nan if x is None else float(x)
