"""Checked, read-only arrays for frozen specifications (the physics' and the winch leader's)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def frozen_array(a, shape: tuple, name: str) -> Array:
    """A float64 copy of ``a`` with the given ``shape``, finite and read-only; a ValueError naming ``name``
    otherwise."""
    out = np.array(a, dtype=np.float64, copy=True)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite")
    out.flags.writeable = False
    return out


def check_inertia(inertia: Array, name: str) -> None:
    """A ValueError naming ``name`` unless the (3, 3) inertia (kg m^2) is symmetric and positive definite."""
    if not np.allclose(inertia, inertia.T, rtol=1e-12, atol=1e-12 * np.abs(inertia).max()):
        raise ValueError(f"{name} must be symmetric")
    if np.linalg.eigvalsh(inertia).min() <= 0.0:
        raise ValueError(f"{name} must be positive definite")
