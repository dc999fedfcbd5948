"""The gymnasium env: API conformance, determinism, vectorisation, reward and episode ends."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from simdrive.scenarios import split_scenes

import simdrive  # noqa: F401  (registers simdrive/SimDrive-v0)
from simdrive.env import COLLISION_PENALTY, OFFROAD_PENALTY, PROGRESS_SCALE, SimDriveEnv
from simdrive.observe import ObservationConfig, observation_space
from simdrive.types import Snapshot


def _straight(speed: float) -> np.ndarray:
    """Keep the lane (x forward) at a constant speed."""
    t = 0.5 * np.arange(1, 9)
    return np.stack([speed * t, np.zeros(8), np.zeros(8)], axis=1).astype(np.float32)


STILL = np.zeros((8, 3), np.float32)


@pytest.mark.parametrize("bev", [False, True])
def test_check_env_passes_without_warnings(bev):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gymnasium.make("simdrive/SimDrive-v0", scene="intersection-001000",
                             observation=ObservationConfig(bev=bev))
        check_env(env.unwrapped)
        env.close()


def test_make_path_emits_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gymnasium.make("simdrive/SimDrive-v0", scene="highway_sparse-001000", render_mode="rgb_array")
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(_straight(20.0))
        assert env.observation_space.contains(obs) and isinstance(reward, float)
        assert env.render().shape == (400, 400, 3)
        assert isinstance(env.unwrapped.snapshot(), Snapshot)
        env.close()


def test_spaces_and_default_config():
    env = SimDriveEnv(scene="highway_sparse-001000")
    assert env.action_space.shape == (8, 3) and env.action_space.dtype == np.float32
    assert np.all(np.isfinite(env.action_space.low)) and np.all(env.action_space.high >= 250.0)
    assert env.observation_space == observation_space(ObservationConfig())
    defaults = SimDriveEnv.default_config()
    assert defaults["split"] == "navtest-mini" and defaults["replan_steps"] == 5 and defaults["scene"] is None
    assert SimDriveEnv(observation={"bev": True}).observation_space["bev"].shape == (3, 128, 128)


_ROLLOUT = """
import hashlib, numpy as np
from simdrive.env import SimDriveEnv
env = SimDriveEnv()
obs, info = env.reset(seed=3)
digest = hashlib.sha256(info["token"].encode())
plan = np.stack([5.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], axis=1).astype(np.float32)
for _ in range(4):
    for key in sorted(obs):
        digest.update(np.ascontiguousarray(obs[key]).tobytes())
    obs, reward, terminated, truncated, info = env.step(plan)
    digest.update(repr((reward, terminated, truncated, info["step"])).encode())
print(info["token"], digest.hexdigest())
"""


def test_reset_seed_is_deterministic_across_processes():
    runs = []
    for hash_seed in ("0", "4242"):
        environment = {**os.environ, "PYTHONHASHSEED": hash_seed}
        runs.append(subprocess.Popen([sys.executable, "-c", _ROLLOUT], stdout=subprocess.PIPE, text=True,
                                     env=environment))
    outputs = [run.communicate(timeout=120)[0] for run in runs]
    assert all(run.returncode == 0 for run in runs)
    assert outputs[0] == outputs[1] and len(outputs[0].split()) == 2


def test_reset_picks_scenes_by_seed_and_options():
    tokens = {scene.token for scene in split_scenes("navtest-mini")}
    first, second = SimDriveEnv(), SimDriveEnv()
    _, info = first.reset(seed=11, options={"scene": "intersection-001002"})
    assert info["token"] == "intersection-001002" and info["step"] == 0
    assert set(info) >= {"token", "step", "command", "crashed", "offroad", "progress"}
    assert first.reset(seed=5)[1]["token"] == second.reset(seed=5)[1]["token"] in tokens
    _, info = first.reset(seed=1, options={"split": "navtest-mini"})
    assert info["token"] in tokens
    assert SimDriveEnv(scene="merge-001003").reset(seed=1)[1]["token"] == "merge-001003"
    with pytest.raises(ValueError, match="unknown reset options"):
        first.reset(options={"scenario": "x"})


def test_vector_env_matches_single_envs():
    def make():
        return SimDriveEnv(split="navtest-mini")

    seeds = [3, 8]
    vector = gymnasium.vector.SyncVectorEnv([make, make])
    singles = [make(), make()]
    batched, infos = vector.reset(seed=seeds)
    single_obs = [env.reset(seed=seed)[0] for env, seed in zip(singles, seeds, strict=True)]
    plan = _straight(6.0)
    for step in range(3):
        for index, obs in enumerate(single_obs):
            for key, value in obs.items():
                message = f"step {step} env {index} {key}"
                np.testing.assert_array_equal(batched[key][index], value, err_msg=message)
        batched, rewards, _, _, infos = vector.step(np.stack([plan, plan]))
        results = [env.step(plan) for env in singles]
        single_obs = [result[0] for result in results]
        np.testing.assert_array_equal(rewards, [result[1] for result in results])
        assert list(infos["token"]) == [result[4]["token"] for result in results]
    vector.close()


def test_standing_still_earns_no_progress_and_following_the_lane_earns_some():
    env = SimDriveEnv(scene="intersection-001000")
    obs, _ = env.reset(seed=0)
    speed = float(obs["ego_history"][-1, 3])
    for _ in range(3):
        _, reward, terminated, truncated, info = env.step(_straight(speed))
        assert not (terminated or truncated)
        assert reward > 0.2 and reward == pytest.approx(info["progress"] / PROGRESS_SCALE)
    rewards = []
    for _ in range(8):  # a plan that stays put: the ego brakes to a stop (it never reverses)
        obs, reward, terminated, truncated, info = env.step(STILL)
        assert not (terminated or truncated or info["crashed"])
        rewards.append(reward)
    assert min(rewards) > -1e-3 and rewards[-1] < min(0.02, rewards[0])
    assert obs["ego_history"][-1, 3] < 0.2


def test_driving_off_the_road_terminates_with_the_penalty():
    env = SimDriveEnv(scene="highway_sparse-001000")
    obs, _ = env.reset(seed=0)
    t = 0.5 * np.arange(1, 9)
    swerve = np.stack([20.0 * t, np.linspace(2.0, 24.0, 8), np.full(8, 0.5)], axis=1)  # hard left
    for _ in range(4):
        _, reward, terminated, truncated, info = env.step(swerve)
        if terminated:
            break
    assert terminated and not truncated and info["offroad"] and not info["crashed"]
    assert reward == pytest.approx(info["progress"] / PROGRESS_SCALE - OFFROAD_PENALTY)


def test_driving_into_a_vehicle_terminates_with_the_penalty():
    env = SimDriveEnv(split="navtest-mini")
    for seed in range(1000, 1050):  # dense-highway scenes with a vehicle right ahead in the ego's lane
        obs, _ = env.reset(options={"scene": f"highway_dense-{seed:06d}"})
        objects = obs["objects"][obs["objects_mask"] == 1]
        if not np.any((objects[:, 0] > 0) & (objects[:, 0] < 40) & (np.abs(objects[:, 1]) < 0.3)):
            continue
        for _ in range(10):  # 40 m/s straight along the lane, into the slower vehicle ahead (unless it moves away)
            _, reward, terminated, truncated, info = env.step(_straight(40.0))
            if terminated:
                break
        if terminated and info["crashed"]:
            assert not info["offroad"]
            assert reward == pytest.approx(info["progress"] / PROGRESS_SCALE - COLLISION_PENALTY)
            return
    pytest.fail("no dense-highway scene ended in a collision when driven at 40 m/s into the vehicle ahead")


def test_truncated_when_the_scene_runs_out():
    env = SimDriveEnv(scene="intersection-001000", replan_steps=40)  # 4 s a step; the scene lasts 12 s
    env.reset(seed=0)
    ends = [env.step(STILL)[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]
    assert env.snapshot().step == 120


def test_rgb_array_frame_is_not_black():
    assert os.environ.get("SDL_VIDEODRIVER") != "dummy"
    env = SimDriveEnv(scene="intersection-001000", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    assert frame.max() > 100 and frame.std() > 10 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 4
    assert SimDriveEnv(scene="intersection-001000").render() is None


def test_step_rejects_bad_plans():
    env = SimDriveEnv(scene="highway_sparse-001000")
    with pytest.raises(RuntimeError):
        env.step(STILL)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.zeros((7, 3), np.float32))
    with pytest.raises(ValueError):
        env.step(np.full((8, 3), np.nan, np.float32))
