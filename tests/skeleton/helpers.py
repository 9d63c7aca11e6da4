"""What several skeleton tests share: a simulated recording fused as the server fuses it."""

from __future__ import annotations

import numpy as np

import estimators


def fused(rec, rate_hz: float) -> dict[str, np.ndarray]:
    """Every segment of ``rec`` (name → simulated channel) through one ``FilterBank``, one
    instance per segment, in one call: segment → (T, 4) orientations, the numbers of one step
    per row."""
    names = list(rec)
    bank = estimators.FilterBank(rate_hz, len(names))
    est = bank.run(np.arange(len(names)), *(np.stack([getattr(rec[s], c) for s in names], axis=1)
                                           for c in ("gyr", "acc", "mag")))["q"]
    return {s: est[:, i] for i, s in enumerate(names)}
