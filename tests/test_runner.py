"""The evaluation runner: isolation of failing agents, resume after SIGKILL, determinism, backends."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from simdrive.agents.base import Agent
from simdrive.scenarios import split_scenes

from simdrive.eval.runner import run_eval
from simdrive.eval.settings import EvalSettings
from simdrive.types import Trajectory

SPLIT = """name = "tiny"
description = "three scenes of three families"
[[scenes]]
family = "highway_sparse"
first_seed = 1000
count = 1
[[scenes]]
family = "intersection"
first_seed = 1000
count = 1
[[scenes]]
family = "roundabout"
first_seed = 1000
count = 1
"""
SETTINGS = EvalSettings(max_start_points=5, plan_time_limit=2.0)


class RaisingAgent(Agent):
    name = "raising"

    def plan(self, observation):
        raise RuntimeError("boom")


class NaNAgent(Agent):
    name = "nan"

    def plan(self, observation):
        return np.full((8, 3), np.nan)


class WrongShapeAgent(Agent):
    name = "wrong_shape"

    def plan(self, observation):
        return np.zeros((5, 2))


class SlowAgent(Agent):
    name = "slow"

    def plan(self, observation):
        time.sleep(30)


class HighwayCrashAgent(Agent):
    """Kills its process on the highway scene only: the other scenes must still be scored."""

    name = "crashing"

    def reset(self, scene):
        self.scene = scene

    def plan(self, observation):
        if self.scene.family == "highway_sparse":
            os._exit(3)
        speed = float(observation["ego_history"][-1, 3])
        return Trajectory(np.c_[speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])

    inputs = frozenset({"ego_history"})


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    path = tmp_path_factory.mktemp("splits") / "tiny.toml"
    path.write_text(SPLIT)
    return str(path)


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))


def _evaluate(agent, split, cache_root, out, **kwargs):
    return run_eval(agent, split, SETTINGS, out=out, cache_root=cache_root, **kwargs)


def _rows(out):
    import csv

    with (Path(out) / "report.csv").open() as stream:
        return {row["token"]: row for row in csv.DictReader(stream)}


@pytest.mark.parametrize("agent, reason", [
    ("tests.test_runner:RaisingAgent", "agent raised RuntimeError: boom"),
    ("tests.test_runner:NaNAgent", "plan contains NaN or inf"),
    ("tests.test_runner:WrongShapeAgent", "plan has shape (5, 2), expected (8, 3)"),
    ("tests.test_runner:SlowAgent", "timeout: 2 plans took longer than 2 s each"),  # orig and prev, batched
])
def test_failing_agents_make_their_scenes_invalid_and_the_run_goes_on(agent, reason, split, cache_root, tmp_path):
    summary = _evaluate(agent, split, cache_root, tmp_path / "run")
    rows = _rows(tmp_path / "run")
    assert summary.evaluated == 3 and summary.invalid == 3
    for scene in split_scenes(split):
        assert rows[scene.token]["valid"] == "False" and rows[scene.token]["error"] == reason
    assert float(rows["extended_pdm_score_combined"]["score"]) == 0.0


def test_a_crashed_worker_fails_only_its_scene(split, cache_root, tmp_path):
    _evaluate("tests.test_runner:HighwayCrashAgent", split, cache_root, tmp_path / "run", workers=2)
    rows = _rows(tmp_path / "run")
    assert rows["highway_sparse-001000"]["valid"] == "False"
    assert "worker process died" in rows["highway_sparse-001000"]["error"]
    assert rows["intersection-001000"]["valid"] == "True" and rows["roundabout-001000"]["valid"] == "True"


def test_reports_are_byte_identical_across_workers_and_repeats(split, cache_root, tmp_path):
    _evaluate("constant_velocity", split, cache_root, tmp_path / "one")
    _evaluate("constant_velocity", split, cache_root, tmp_path / "two", workers=2)
    _evaluate("constant_velocity", split, cache_root, tmp_path / "again")
    one = (tmp_path / "one" / "report.csv").read_bytes()
    assert one == (tmp_path / "two" / "report.csv").read_bytes() == (tmp_path / "again" / "report.csv").read_bytes()
    metadata = json.loads((tmp_path / "two" / "metadata.json").read_text())
    assert metadata["workers"] == 2 and metadata["scenes"] == 3 and "scene_timings" in metadata
    assert (tmp_path / "one" / "summary.md").is_file()


def test_resume_after_sigkill_redoes_nothing_finished(split, cache_root, tmp_path):
    out = tmp_path / "run"
    code = ("import sys; from simdrive.eval.runner import run_eval; from simdrive.eval.settings import EvalSettings; "
            f"run_eval('tests.test_runner:SlowButFine', {split!r}, EvalSettings(max_start_points=5), out={str(out)!r}, "
            f"cache_root={cache_root!r})")
    process = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                               env={**os.environ, "SIMDRIVE_NO_PROGRESS": "1"})
    scene_dir = out / "scenes"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(scene_dir.glob("*.json"))) < 1:
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    finished = {path.name: path.read_bytes() for path in scene_dir.glob("*.json")}
    assert 1 <= len(finished) < 3
    summary = run_eval("tests.test_runner:SlowButFine", split, EvalSettings(max_start_points=5), out=out,
                       cache_root=cache_root, resume=True)
    assert summary.evaluated == 3
    for name, content in finished.items():
        assert (scene_dir / name).read_bytes() == content  # not redone
    fresh = run_eval("tests.test_runner:SlowButFine", split, EvalSettings(max_start_points=5), out=tmp_path / "fresh",
                     cache_root=cache_root)
    assert (out / "report.csv").read_bytes() == (fresh.out / "report.csv").read_bytes()


class SlowButFine(Agent):
    """Constant velocity, slowly enough that a run can be killed half way."""

    name = "slow_but_fine"
    inputs = frozenset({"ego_history"})

    def plan(self, observation):
        time.sleep(0.05)
        speed = float(observation["ego_history"][-1, 3])
        return Trajectory(np.c_[speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])


def test_ray_backend_gives_the_same_report(split, cache_root, tmp_path):
    # the Ray backend on a local instance; `make setup` installs the `ray` extra, so this runs in CI
    _evaluate("constant_velocity", split, cache_root, tmp_path / "local")
    _evaluate("constant_velocity", split, cache_root, tmp_path / "ray", backend="ray", workers=2)
    assert (tmp_path / "local" / "report.csv").read_bytes() == (tmp_path / "ray" / "report.csv").read_bytes()


def test_closed_loop_protocol_scores_the_agents_own_stage_two(split, cache_root, tmp_path):
    settings = EvalSettings(max_start_points=5, protocol="closed-loop")
    summary = run_eval("human", split, settings, out=tmp_path / "closed", cache_root=cache_root)
    rows = _rows(tmp_path / "closed")
    assert summary.invalid == 0
    assert all(0.0 <= float(rows[s.token]["score"]) <= 1.0 for s in split_scenes(split))
    assert json.loads((tmp_path / "closed" / "metadata.json").read_text())["protocol"] == "closed-loop"


def test_the_cache_key_follows_the_code_and_the_settings(tmp_path, monkeypatch):
    from simdrive.eval import settings as settings_module
    from simdrive.eval.cache import cache_dir

    scenes = split_scenes("navtest-mini")
    base = cache_dir(tmp_path, "navtest-mini", scenes, SETTINGS)
    assert base == cache_dir(tmp_path, "navtest-mini", scenes, EvalSettings(max_start_points=5, plan_time_limit=9.0))
    assert base != cache_dir(tmp_path, "navtest-mini", scenes, EvalSettings(max_start_points=6))
    assert base != cache_dir(tmp_path, "navtest-mini", scenes, EvalSettings(max_start_points=5, traffic="stock"))
    monkeypatch.setattr(settings_module, "code_version", lambda: "other code")
    assert base != cache_dir(tmp_path, "navtest-mini", scenes, SETTINGS)


class BatchCountingAgent(Agent):
    """Records the size of every batch it is asked for; plans like constant velocity."""

    name = "batch_counting"
    inputs = frozenset({"ego_history"})
    batches: list[int] = []

    def plan(self, observation):
        raise AssertionError("the protocol plans in batches")

    def plan_batch(self, observations):
        type(self).batches.append(len(observations))
        speed = [float(o["ego_history"][-1, 3]) for o in observations]
        return [np.column_stack([v * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)]) for v in speed]


def test_the_protocol_plans_stage_one_and_stage_two_frames_in_batches(split, cache_root):
    from simdrive.eval.cache import build_scene_cache
    from simdrive.eval.protocol import evaluate_scene

    cache = build_scene_cache(split_scenes(split)[0], SETTINGS)
    BatchCountingAgent.batches = []
    result = evaluate_scene(BatchCountingAgent(), cache, SETTINGS)
    assert result.valid
    # orig and prev together, then every stage-two start point of both frames in one batch
    assert BatchCountingAgent.batches == [2, len(cache.starts_now) + len(cache.starts_prev)]


def test_stage_two_pairs_now_and_prev_starts_and_scores_their_comfort(split, cache_root):
    """NAVSIM pairs each now_i (4 s) with prev_i (3.5 s), the same offset around the human, and scores the pair's
    two-frame extended comfort; the EP reference is scored in the agent frame's world."""
    import math

    from simdrive.eval.cache import build_scene_cache
    from simdrive.eval.protocol import evaluate_scene, plan_frames

    cache = build_scene_cache(split_scenes(split)[0], SETTINGS)
    assert len(cache.starts_now) == len(cache.starts_prev) >= SETTINGS.min_start_points
    assert [s.offset for s in cache.starts_now] == [s.offset for s in cache.starts_prev]
    result = evaluate_scene(BatchCountingAgent(), cache, SETTINGS)
    assert not math.isnan(result.stage_two["two_frame_extended_comfort"])
    frame = plan_frames(BatchCountingAgent(), [cache.world(0)], cache, SETTINGS)[0]
    reference = cache.reference("orig", frame.inputs)
    assert reference.objects is frame.inputs.objects and reference.map is frame.inputs.map
    assert np.array_equal(reference.ego.x, cache.references["orig"].x)
