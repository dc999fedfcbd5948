"""Golden scenes: each hand-built file under golden/ states the expected value of the metrics it tests."""

from __future__ import annotations

import json

import numpy as np
import pytest
from metric_helpers import golden_files, same
from simdrive.metrics import combined_score, stage_two_weights
from simdrive.metrics.scene_file import load_scene

SCENE_CASES = []
for path in golden_files("scene"):
    expected = json.loads(path.read_text())["expected"]
    for key, value in expected.items():
        if key in ("raw", "filtered"):
            for metric, v in value.items():
                SCENE_CASES.append(pytest.param(path, key, metric, v, id=f"{path.stem}-{key}-{metric}"))
        else:
            SCENE_CASES.append(pytest.param(path, "raw", key, value, id=f"{path.stem}-{key}"))

_cache: dict = {}


def _scores(path):
    if path not in _cache:
        _cache[path] = load_scene(path).score()
    return _cache[path]


@pytest.mark.parametrize(("path", "which", "metric", "value"), SCENE_CASES)
def test_golden_scene(path, which, metric, value):
    scores = _scores(path)
    if metric == "score":
        assert same(scores.score, value), scores
        return
    got = getattr(scores.filtered if which == "filtered" else scores.raw, metric)
    assert same(got, value), f"{metric}: got {got}, expected {value} ({path.name})"


@pytest.mark.parametrize(
    "path",
    [p for p in golden_files("scene") if "raw" not in json.loads(p.read_text())["expected"]],
    ids=lambda p: p.stem,
)
def test_golden_without_human_raw_equals_filtered(path):
    scores = _scores(path)
    assert scores.human is None
    assert np.array_equal(
        np.array(list(scores.raw.as_dict().values())),
        np.array(list(scores.filtered.as_dict().values())),
        equal_nan=True,
    )


def test_enough_golden_files():
    assert len(golden_files("scene")) + len(golden_files("aggregation")) >= 20


@pytest.mark.parametrize("path", golden_files("aggregation"), ids=lambda p: p.stem)
def test_golden_aggregation(path):
    data = json.loads(path.read_text())
    if "expected_weights" in data:
        w = stage_two_weights(data["x_hat"], data["starts"])
        assert np.allclose(w, data["expected_weights"], rtol=0, atol=1e-12)
        assert abs(w.sum() - 1.0) < 1e-12
    if "expected_score" in data:
        s = combined_score(
            data["s1_orig"],
            data["now_scores"],
            data["now_weights"],
            data["s1_prev"],
            data["prev_scores"],
            data["prev_weights"],
        )
        assert same(s, data["expected_score"])
