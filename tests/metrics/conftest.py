"""Fixtures for the metric tests."""

from __future__ import annotations

import pytest
from metric_helpers import T, const_ego, straight_map
from simdrive.metrics import FrameInputs, Objects


@pytest.fixture
def simple_frame() -> FrameInputs:
    return FrameInputs(ego=const_ego(), objects=Objects.empty(T), map=straight_map(), history=const_ego(t0=-1.4, n=14))
