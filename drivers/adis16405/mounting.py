"""How the sensor sits in the car: sensor axes -> the car's FRD axes.

A mounting is three signed sensor axes, one per car axis in the order forward, right, down:
`["+x", "+y", "+z"]` is a sensor aligned with the car; `["-y", "+x", "+z"]` means the car's
forward is the sensor's -y, the car's right is the sensor's +x, and down is the sensor's z. Only
rotations are accepted: a mirror image is not a way a rigid part can be mounted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True, slots=True)
class Mounting:
    """car[i] = signs[i] * sensor[permutation[i]] for i in forward, right, down."""

    permutation: tuple[int, int, int]
    signs: tuple[int, int, int]

    @classmethod
    def parse(cls, axes: Sequence[str]) -> Mounting:
        """From signed axis names such as `["-y", "+x", "+z"]` (a bare `"x"` means `"+x"`)."""
        if isinstance(axes, str) or len(axes) != 3:
            raise ValueError(
                f"mounting needs three signed axes like ['+x','+y','+z'], got {axes!r}"
            )
        perm: list[int] = []
        signs: list[int] = []
        for item in axes:
            text = str(item).strip().lower()
            sign = -1 if text.startswith("-") else 1
            name = text.lstrip("+-")
            if name not in _AXES or len(text) - len(name) > 1:
                raise ValueError(f"mounting axis {item!r} is not one of +x -x +y -y +z -z")
            perm.append(_AXES[name])
            signs.append(sign)
        if sorted(perm) != [0, 1, 2]:
            raise ValueError(f"mounting {list(axes)!r} must use each of x, y, z exactly once")
        m = cls(tuple(perm), tuple(signs))  # type: ignore[arg-type]
        if round(float(np.linalg.det(m.matrix))) != 1:
            raise ValueError(f"mounting {list(axes)!r} is a mirror image, not a rotation")
        return m

    @property
    def matrix(self) -> np.ndarray:
        """3x3 rotation R with car = R @ sensor."""
        mat = np.zeros((3, 3))
        for i, (p, s) in enumerate(zip(self.permutation, self.signs, strict=True)):
            mat[i, p] = s
        return mat

    @property
    def identity(self) -> bool:
        return self.permutation == (0, 1, 2) and self.signs == (1, 1, 1)

    def apply(self, v: Sequence[float]) -> tuple[float, float, float]:
        p, s = self.permutation, self.signs
        return (s[0] * v[p[0]], s[1] * v[p[1]], s[2] * v[p[2]])

    def axes(self) -> list[str]:
        """The signed axis names this mounting was parsed from."""
        names = "xyz"
        return [
            ("+" if s > 0 else "-") + names[p]
            for p, s in zip(self.permutation, self.signs, strict=True)
        ]


IDENTITY = Mounting((0, 1, 2), (1, 1, 1))
