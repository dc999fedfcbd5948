"""Bootstrap intervals over scenes: seeded, so the same scores give the same interval."""

from __future__ import annotations

import numpy as np

RESAMPLES = 2000
SEED = 0


def bootstrap_interval(values, level: float = 0.95, resamples: int = RESAMPLES, seed: int = SEED
                       ) -> tuple[float, float]:
    """The percentile bootstrap interval of the mean of `values` (one per scene): resample the scenes with
    replacement `resamples` times. (nan, nan) for no values."""
    values = np.asarray(values, dtype=np.float64)
    if not len(values):
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(low), float(high)
