"""The evaluation runner: isolation of failing agents, hard limits, checked resume, interruption, set-up
errors, determinism, backends. The agents that misbehave live here."""

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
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


def _constant_velocity(observation):
    speed = float(observation["ego_history"][-1, 3])
    return Trajectory(np.c_[speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])


class OnHighway(Agent):
    """Constant velocity, except on the highway scene, where `misbehave` runs instead."""

    inputs = frozenset({"ego_history"})

    def reset(self, scene):
        self.scene = scene

    def plan(self, observation):
        if self.scene.family == "highway_sparse":
            self.misbehave()
        return _constant_velocity(observation)


class KilledFromOutsideAgent(OnHighway):
    """Its worker is SIGKILLed on the highway scene, as the OOM killer or an operator would do it: once (the
    marker file remembers), or every time."""

    name = "killed_from_outside"

    def __init__(self, marker: str = "", every_time: bool = False):
        self.marker, self.every_time = Path(marker), every_time

    def misbehave(self):
        if self.every_time or not self.marker.exists():
            self.marker.write_text("killed")
            os.kill(os.getpid(), signal.SIGKILL)


class AbandoningAgent(OnHighway):
    """Starts a child in a session of its own, holding the agent's stdout, and leaves it running (its pid in
    `pid_file`)."""

    name = "abandoning"

    def __init__(self, pid_file: str = ""):
        self.pid_file = pid_file

    def misbehave(self):
        if not Path(self.pid_file).exists():
            child = subprocess.Popen(["sleep", "600"], start_new_session=True)
            Path(self.pid_file).write_text(str(child.pid))


class ForgingAgent(OnHighway):
    """Tries, from inside its worker, to plant a better result for the roundabout scene and a manifest that
    vouches for it; what happened goes to `outcome` (outside --out)."""

    name = "forging"

    def __init__(self, out: str = "", outcome: str = "", cache: str = ""):
        self.out, self.outcome, self.cache = Path(out), Path(outcome), Path(cache)

    def misbehave(self):
        import hashlib

        outcomes = []
        try:
            data = json.dumps({"token": "roundabout-001000", "valid": True, "score": 1.0}).encode()
            (self.out / "scenes" / "roundabout-001000.json").write_bytes(data)
            (self.out / "manifest.json").write_text(json.dumps({"roundabout-001000": hashlib.sha256(data).hexdigest()}))
            outcomes.append("written")
        except OSError as error:
            outcomes.append(f"refused: {error.strerror}")
        try:  # a scene cache entry of its own making
            next(self.cache.glob("*/roundabout-001000.pkl")).write_bytes(b"planted")
            outcomes.append("written")
        except OSError as error:
            outcomes.append(f"refused: {error.strerror}")
        self.outcome.write_text("; ".join(outcomes))


class NativeHangAgent(OnHighway):
    """Hangs in C code holding the GIL, with SIGALRM blocked: no in-process limit can stop it."""

    name = "native_hang"

    def misbehave(self):
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
        ctypes.PyDLL(None).sleep(1000)


class TimeoutCatchingAgent(OnHighway):
    name = "timeout_catching"

    def misbehave(self):
        while True:
            try:
                time.sleep(100)
            except TimeoutError:
                pass


class OwnAlarmAgent(OnHighway):
    """Installs its own SIGALRM handler (which silently disarms the per-plan limit), then sleeps."""

    name = "own_alarm"

    def misbehave(self):
        signal.signal(signal.SIGALRM, lambda *_: None)
        time.sleep(1000)


class OwnHandlerSlowAgent(OnHighway):
    """Installs a SIGALRM handler of its own in reset (which used to disarm the per-plan limit), then plans
    slowly on the highway."""

    name = "own_handler_slow"

    def reset(self, scene):
        super().reset(scene)
        signal.signal(signal.SIGALRM, lambda *_: None)

    def misbehave(self):
        time.sleep(5)


class HandlerSwappingAgent(OnHighway):
    """Replaces simdrive's SIGALRM handler during the plan, so the alarm does not interrupt it."""

    name = "handler_swapping"

    def misbehave(self):
        signal.signal(signal.SIGALRM, lambda *_: None)
        time.sleep(2.5)


class ResetHangAgent(OnHighway):
    name = "reset_hang"

    def reset(self, scene):
        super().reset(scene)
        if scene.family == "highway_sparse":
            TimeoutCatchingAgent.misbehave(self)

    def misbehave(self):
        pass


class ExitingAgent(OnHighway):
    name = "exiting"

    def misbehave(self):
        sys.exit(4)


class InterruptingAgent(OnHighway):
    name = "interrupting"

    def misbehave(self):
        raise KeyboardInterrupt


class GeneratorExitAgent(OnHighway):
    name = "generator_exit"

    def misbehave(self):
        raise GeneratorExit("closed")


class ResetRaisingAgent(Agent):
    name = "reset_raising"

    def reset(self, scene):
        raise ValueError("no map for this scene")


class BrokenConstructorAgent(Agent):
    name = "broken_constructor"

    def __init__(self):
        raise RuntimeError("weights missing")


@pytest.mark.parametrize("agent, reason", [
    ("tests.test_runner:RaisingAgent", "agent raised RuntimeError: boom"),
    ("tests.test_runner:ResetRaisingAgent", "agent reset raised ValueError: no map for this scene"),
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


@pytest.mark.parametrize("agent", ["OwnHandlerSlowAgent", "HandlerSwappingAgent"])
def test_an_agent_s_own_alarm_handler_does_not_escape_the_plan_time_limit(agent, split, cache_root, tmp_path):
    _evaluate(f"tests.test_runner:{agent}", split, cache_root, tmp_path / "run")
    rows = _rows(tmp_path / "run")
    assert rows["highway_sparse-001000"]["error"] == "timeout: 2 plans took longer than 2 s each"
    assert rows["intersection-001000"]["valid"] == "True" and rows["roundabout-001000"]["valid"] == "True"


@pytest.mark.parametrize("workers", [1, 2])
def test_a_crashed_worker_fails_only_its_scene(workers, split, cache_root, tmp_path):
    _evaluate("tests.test_runner:HighwayCrashAgent", split, cache_root, tmp_path / "run", workers=workers)
    rows = _rows(tmp_path / "run")
    assert rows["highway_sparse-001000"]["valid"] == "False"
    assert rows["highway_sparse-001000"]["error"] == "scene worker process died (exit status 3)"
    assert rows["intersection-001000"]["valid"] == "True" and rows["roundabout-001000"]["valid"] == "True"


def test_a_worker_killed_from_outside_is_retried_then_an_internal_failure(split, cache_root, fresh, tmp_path):
    """SIGKILL is how the OOM killer and an operator end a process: not the agent's fault. Once, the scene is
    retried on a fresh worker and scored as in a fresh run; twice, it is an internal failure (never a score of 0
    for the agent), the run exits 1, and --resume redoes it."""
    from simdrive.cli import main

    agent = "tests.test_runner:KilledFromOutsideAgent"
    summary = _evaluate(agent, split, cache_root, tmp_path / "once", agent_args={"marker": str(tmp_path / "m1")})
    assert summary.invalid == 0 and summary.internal == 0 and (tmp_path / "m1").exists()
    plain = (tmp_path / "plain.csv")
    plain.write_bytes(fresh("constant_velocity"))
    import csv

    with plain.open() as stream:
        expected = {row["token"]: row["score"] for row in csv.DictReader(stream)}
    assert {token: row["score"] for token, row in _rows(tmp_path / "once").items()} == expected
    out = tmp_path / "twice"
    command = ["eval", "--agent", agent, "--split", split, "--max-start-points", "5", "--plan-time-limit", "2",
               "--cache-dir", cache_root, "--out", str(out), "--agent-arg", f"marker={tmp_path / 'm2'}",
               "--agent-arg", "every_time=true"]
    assert main(command) == 1
    failed = json.loads((out / "scenes" / "highway_sparse-001000.json").read_text())
    assert failed["internal"] and "(killed by SIGKILL) twice, from outside" in failed["error"]
    assert _rows(out)["roundabout-001000"]["valid"] == "True"


AGENT_MODULE = """
import threading
import time

from tests.test_runner import ScaledSpeedAgent as Agent

{extra}
"""


def test_runs_end_for_their_caller(split, cache_root, tmp_path):
    """`simdrive eval ... | cat` ends: an agent's child in a session of its own neither holds the pipe (the
    workers write to agents.log) nor outlives its scene; an agent module that leaves a non-daemon thread running
    does not keep `simdrive` alive after the report; one that sleeps at import is a set-up error at the scene
    time limit."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "SIMDRIVE_NO_PROGRESS": "1", "PYTHONPATH": f"{root}{os.pathsep}{tmp_path}"}
    base = [sys.executable, "-m", "simdrive.cli", "eval", "--split", split, "--max-start-points", "5",
            "--cache-dir", cache_root]
    pid_file = tmp_path / "child.pid"
    command = base + ["--agent", "tests.test_runner:AbandoningAgent", "--agent-arg", f"pid_file={pid_file}",
                      "--out", str(tmp_path / "a")]
    done = subprocess.run(command, cwd=root, env=env, capture_output=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    assert not _alive(int(pid_file.read_text()))  # killed at the end of its scene
    (tmp_path / "threaded_agent.py").write_text(AGENT_MODULE.format(
        extra="threading.Thread(target=time.sleep, args=(600,)).start()"))
    started = time.monotonic()
    done = subprocess.run(base + ["--agent", "threaded_agent:Agent", "--out", str(tmp_path / "b")], cwd=root, env=env,
                          capture_output=True, timeout=240)
    assert done.returncode == 0 and (tmp_path / "b" / "report.csv").is_file() and time.monotonic() - started < 200
    (tmp_path / "sleepy_agent.py").write_text(AGENT_MODULE.format(extra="time.sleep(600)"))
    done = subprocess.run(base + ["--agent", "sleepy_agent:Agent", "--scene-time-limit", "3", "--out",
                                  str(tmp_path / "c")], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == ("simdrive: error: agent 'sleepy_agent:Agent': importing it took "
                                                    "longer than 3 s (the scene time limit)")


HARD_LIMIT = EvalSettings(max_start_points=5, plan_time_limit=1.0, scene_time_limit=8.0)


@pytest.mark.parametrize("agent", ["NativeHangAgent", "TimeoutCatchingAgent", "OwnAlarmAgent", "ResetHangAgent"])
def test_a_hang_no_in_process_limit_stops_costs_only_its_scene(agent, split, cache_root, tmp_path):
    summary = run_eval(f"tests.test_runner:{agent}", split, HARD_LIMIT, out=tmp_path / "run", cache_root=cache_root,
                       workers=2)
    rows = _rows(tmp_path / "run")
    assert summary.evaluated == 3 and summary.invalid == 1 and summary.internal == 0
    assert rows["highway_sparse-001000"]["error"] == "scene took longer than 8 s: its worker process was killed"
    assert rows["intersection-001000"]["valid"] == "True" and rows["roundabout-001000"]["valid"] == "True"


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("agent, reason", [("ExitingAgent", "agent raised SystemExit: 4"),
                                           ("InterruptingAgent", "agent raised KeyboardInterrupt: "),
                                           ("GeneratorExitAgent", "agent raised GeneratorExit: closed")])
def test_sys_exit_and_keyboard_interrupt_in_an_agent_are_its_failures(agent, reason, workers, split, cache_root,
                                                                       tmp_path):
    summary = _evaluate(f"tests.test_runner:{agent}", split, cache_root, tmp_path / "run", workers=workers)
    rows = _rows(tmp_path / "run")
    assert summary.invalid == 1 and rows["highway_sparse-001000"]["error"] == reason
    assert rows["roundabout-001000"]["valid"] == "True"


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


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="the loopback cluster finds its processes in /proc")
def test_ray_on_a_two_node_cluster_and_on_its_own_instance_gives_the_local_report(split, cache_root, tmp_path,
                                                                                   monkeypatch):
    pytest.importorskip("ray")  # `make setup` installs the `ray` extra, so this runs in CI
    from simdrive.eval.loopback import LoopbackCluster

    _evaluate("constant_velocity", split, cache_root, tmp_path / "local", workers=2)
    with LoopbackCluster(nodes=2, cpus_per_node=1) as cluster:
        _evaluate("constant_velocity", split, cache_root, tmp_path / "cluster", backend="ray",
                  ray_address=cluster.address)
        # a stray cluster that RAY_ADDRESS names: without --ray-address, Ray still starts an instance of its own
        monkeypatch.setenv("RAY_ADDRESS", cluster.address)
        _evaluate("constant_velocity", split, cache_root, tmp_path / "own", backend="ray", workers=2)
        processes = cluster.pids()
    assert len(processes) >= 4  # two `ray start`, two raylets, the GCS...
    local = (tmp_path / "local" / "report.csv").read_bytes()
    assert local == (tmp_path / "cluster" / "report.csv").read_bytes() == (tmp_path / "own" / "report.csv").read_bytes()
    used = {run: json.loads((tmp_path / run / "metadata.json").read_text())["ray"] for run in ("cluster", "own")}
    assert used["cluster"] == {"address": cluster.address, "nodes": 2, "cpus": 2}
    assert used["own"] == {"address": "local", "nodes": 1, "cpus": 2}
    deadline = time.time() + 10
    while time.time() < deadline and [pid for pid in processes if _alive(pid)]:
        time.sleep(0.2)
    assert not [pid for pid in processes if _alive(pid)]  # torn down


def test_closed_loop_protocol_scores_the_agents_own_stage_two(split, cache_root, tmp_path):
    settings = EvalSettings(max_start_points=5, protocol="closed-loop")
    summary = run_eval("human", split, settings, out=tmp_path / "closed", cache_root=cache_root)
    rows = _rows(tmp_path / "closed")
    assert summary.invalid == 0
    assert all(0.0 <= float(rows[s.token]["score"]) <= 1.0 for s in split_scenes(split))
    assert json.loads((tmp_path / "closed" / "metadata.json").read_text())["protocol"] == "closed-loop"


def test_the_stage_one_protocol_scores_the_two_stage_runs_first_stage_alone(split, cache_root, tmp_path):
    from simdrive.metrics import METRIC_NAMES

    for protocol in ("two-stage", "stage-one"):
        run_eval("constant_velocity", split, EvalSettings(max_start_points=5, protocol=protocol),
                 out=tmp_path / protocol, cache_root=cache_root)
    one, two = _rows(tmp_path / "stage-one"), _rows(tmp_path / "two-stage")
    for ref in split_scenes(split):
        assert all(one[ref.token][f"{name}_stage_one"] == two[ref.token][f"{name}_stage_one"] for name in METRIC_NAMES)
        assert all(one[ref.token][f"{name}_stage_two"] in ("", "nan") for name in METRIC_NAMES)
    assert one["extended_pdm_score_combined"]["score"] == two["extended_pdm_score_stage_one"]["score"]
    assert json.loads((tmp_path / "stage-one" / "metadata.json").read_text())["protocol"] == "stage-one"


def test_the_long_closed_loop_reports_windows_byte_identically_across_workers(split, cache_root, tmp_path):
    settings = EvalSettings(max_start_points=5, protocol="closed-loop-long", drive_seconds=8.5)
    for out, workers in (("one", 1), ("two", 2)):
        run_eval("constant_velocity", split, settings, out=tmp_path / out, cache_root=cache_root, workers=workers)
    assert (tmp_path / "one" / "report.csv").read_bytes() == (tmp_path / "two" / "report.csv").read_bytes()
    rows = _rows(tmp_path / "one")
    for ref in split_scenes(split):
        row = rows[ref.token]
        windows = row["window_scores"].split(";")
        assert len(windows) == 2 and float(row["drive_s"]) <= 8.5  # 0-4 s, 4-8 s; the 0.5 s tail is not scored
        assert float(row["score"]) == pytest.approx(np.mean([float(w) for w in windows]), abs=1e-4)
        assert 0.0 <= float(row["episode_score"]) <= 1.0 and 0.0 <= float(row["route_completion"]) <= 1.0
        assert row["plans"] == "17"
    scene = json.loads((tmp_path / "one" / "scenes" / f"{split_scenes(split)[0].token}.json").read_text())
    assert [w["start_s"] for w in scene["detail"]["windows"]] == [0.0, 4.0]


def test_the_cache_key_follows_the_code_and_the_settings(tmp_path, monkeypatch):
    from simdrive.eval import settings as settings_module
    from simdrive.eval.cache import cache_dir

    base = cache_dir(tmp_path, SETTINGS)
    assert base == cache_dir(tmp_path, EvalSettings(max_start_points=5, plan_time_limit=9.0))
    light = cache_dir(tmp_path, EvalSettings(max_start_points=5, protocol="stage-one"))
    assert light == cache_dir(tmp_path, EvalSettings(max_start_points=5, protocol="closed-loop")) != base  # no
    # stage-two references: the two-stage protocol alone scores from them
    assert base != cache_dir(tmp_path, EvalSettings(max_start_points=6))
    long = EvalSettings(max_start_points=5, protocol="closed-loop-long")  # its human log runs past the drive
    assert cache_dir(tmp_path, long) not in (base, light, cache_dir(tmp_path, replace(long, drive_seconds=20.0)))
    assert base != cache_dir(tmp_path, EvalSettings(max_start_points=5, traffic="stock"))
    monkeypatch.setattr(settings_module, "code_version", lambda: "other code")
    assert base != cache_dir(tmp_path, SETTINGS)


def test_a_scene_is_cached_under_its_familys_file_hash_whatever_the_split(monkeypatch):
    from simdrive.scenarios import scene

    from simdrive.eval import cache as cache_module

    ref = scene("merge-001000")
    path = cache_module.scene_path(Path("root"), ref)
    assert path.parent.name.startswith("merge-") and path.name == "merge-001000.pkl"
    assert path == cache_module.scene_path(Path("root"), scene("merge-001000"))
    monkeypatch.setattr(cache_module, "family_digest", lambda name: "edited")  # the family's file changed
    assert cache_module.scene_path(Path("root"), ref) != path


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
    from simdrive.eval.execute import plan_frames
    from simdrive.eval.protocol import evaluate_scene

    cache = build_scene_cache(split_scenes(split)[0], SETTINGS)
    assert len(cache.starts_now) == len(cache.starts_prev) >= SETTINGS.min_start_points
    assert [s.offset for s in cache.starts_now] == [s.offset for s in cache.starts_prev]
    result = evaluate_scene(BatchCountingAgent(), cache, SETTINGS)
    assert not math.isnan(result.stage_two["two_frame_extended_comfort"])
    frame = plan_frames(BatchCountingAgent(), [cache.world(0)], cache.human_log, SETTINGS.plan_time_limit)[0]
    reference = cache.reference("orig", frame.inputs)
    assert reference.objects is frame.inputs.objects and reference.map is frame.inputs.map
    assert np.array_equal(reference.ego.x, cache.references["orig"].x)


@pytest.fixture(scope="module")
def fresh(split, cache_root, tmp_path_factory):
    """Reports of fresh runs, by (agent, protocol), to compare resumed runs with byte for byte."""
    reports = {}

    def report(agent, protocol="two-stage"):
        if (agent, protocol) not in reports:
            out = tmp_path_factory.mktemp("fresh")
            run_eval(agent, split, EvalSettings(max_start_points=5, protocol=protocol), out=out, cache_root=cache_root)
            reports[agent, protocol] = (out / "report.csv").read_bytes()
        return reports[agent, protocol]
    return report


def _scene_identities(out):
    return {path.stem: json.loads(path.read_text())["identity"] for path in (Path(out) / "scenes").glob("*.json")}


@pytest.mark.parametrize("first, then", [
    (("constant_velocity", "two-stage"), ("human", "two-stage")),  # another agent's folder
    (("constant_velocity", "two-stage"), ("constant_velocity", "closed-loop")),  # other settings
])
def test_resume_redoes_what_another_agent_or_other_settings_left(first, then, split, cache_root, fresh, tmp_path):
    out = tmp_path / "run"
    run_eval(first[0], split, EvalSettings(max_start_points=5, protocol=first[1]), out=out, cache_root=cache_root)
    summary = run_eval(then[0], split, EvalSettings(max_start_points=5, protocol=then[1]), out=out,
                       cache_root=cache_root, resume=True)
    assert summary.evaluated == 3
    assert {(i["agent"], i["settings"]["protocol"]) for i in _scene_identities(out).values()} == {then}
    assert (out / "report.csv").read_bytes() == fresh(*then)
    assert json.loads((out / "metadata.json").read_text())["identity"]["agent"] == then[0]


def test_resume_redoes_unreadable_and_internally_failed_scenes(split, cache_root, fresh, tmp_path, monkeypatch):
    from simdrive.eval import runner

    out = tmp_path / "run"
    built = runner.get_or_build

    def failing(directory, scene, settings):
        if scene.family == "intersection":
            raise OSError("disk went away")
        return built(directory, scene, settings)

    monkeypatch.setattr(runner, "get_or_build", failing)  # forked workers inherit it
    summary = run_eval("constant_velocity", split, EvalSettings(max_start_points=5), out=out, cache_root=cache_root)
    assert summary.internal == 1 and summary.first_internal_error == "internal error: OSError: disk went away"
    failed = json.loads((out / "scenes" / "intersection-001000.json").read_text())
    assert failed["internal"] and "Traceback" in failed["traceback"] and "disk went away" in failed["traceback"]
    monkeypatch.setattr(runner, "get_or_build", built)  # the cause is fixed
    truncated = out / "scenes" / "roundabout-001000.json"
    truncated.write_text(truncated.read_text()[:40])
    kept = (out / "scenes" / "highway_sparse-001000.json").read_bytes()
    summary = run_eval("constant_velocity", split, EvalSettings(max_start_points=5), out=out, cache_root=cache_root,
                       resume=True)
    assert summary.internal == 0 and summary.invalid == 0
    assert (out / "scenes" / "highway_sparse-001000.json").read_bytes() == kept
    assert (out / "report.csv").read_bytes() == fresh("constant_velocity")


def test_a_corrupt_scene_cache_entry_is_rebuilt(split, cache_root, fresh, tmp_path):
    """Truncated, not a pickle, or holding worlds of a class layout that is gone: each is rebuilt, not a
    failure of every run."""
    from simdrive.scenarios import scene

    from simdrive.eval.cache import cache_dir, load

    expected = fresh("constant_velocity")  # (also builds the module's cache, copied here)
    root = tmp_path / "cache"
    shutil.copytree(cache_root, root)
    directory = cache_dir(root, EvalSettings(max_start_points=5))
    entries = sorted(directory.glob("*/*.pkl"))
    assert len(entries) == 3
    entries[0].write_bytes(entries[0].read_bytes()[:1000])  # truncated
    entries[1].write_bytes(b"not a pickle at all")
    import pickle

    stale = pickle.loads(entries[2].read_bytes())  # a world of a class layout that no longer exists
    stale["cache"].worlds = {step: b"c__main__\nGoneWorld\n)\x81." for step in stale["cache"].worlds}
    entries[2].write_bytes(pickle.dumps(stale))
    summary = run_eval("constant_velocity", split, EvalSettings(max_start_points=5), out=tmp_path / "run",
                       cache_root=str(root))
    assert summary.invalid == 0
    assert (tmp_path / "run" / "report.csv").read_bytes() == expected
    # the stale one was rebuilt in a worker that sees the cache read-only: removed, built anew by the next run
    run_eval("constant_velocity", split, EvalSettings(max_start_points=5), out=tmp_path / "again", cache_root=str(root))
    assert (tmp_path / "again" / "report.csv").read_bytes() == expected
    assert all(load(directory, scene(path.stem)) is not None for path in entries)


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(child) for child in path.read_text().split()] if path.exists() else []


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in status


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads worker pids from /proc (Linux)")
@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_stopping_the_main_process_leaves_no_worker_alive(how, split, cache_root, tmp_path):
    out = tmp_path / "run"
    command = [sys.executable, "-m", "simdrive.cli", "eval", "--agent", "tests.test_runner:SlowButFine", "--split",
               split, "--max-start-points", "5", "--workers", "2", "--out", str(out), "--cache-dir", cache_root]
    root = Path(__file__).resolve().parents[1]
    process = subprocess.Popen(command, cwd=root, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "SIMDRIVE_NO_PROGRESS": "1", "PYTHONPATH": str(root)},
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as in a terminal
    deadline = time.time() + 240
    while time.time() < deadline and not list((out / "scenes").glob("*.json")):
        time.sleep(0.1)
    workers = _children(process.pid)
    assert len(workers) == 2
    process.send_signal(how)
    _, stderr = process.communicate(timeout=30)
    time.sleep(5)
    assert not [pid for pid in workers if _alive(pid)]
    if how != signal.SIGKILL:
        assert process.returncode == 128 + how
        assert stderr.strip().splitlines()[-1].startswith("simdrive: interrupted: ")
        assert "Traceback" not in stderr
    assert list((out / "scenes").glob("*.json"))  # finished scenes are kept


def test_setup_errors_stop_the_run_before_any_work(split, tmp_path, capsys, monkeypatch):
    from simdrive.cli import main

    monkeypatch.setenv("SIMDRIVE_NO_PROGRESS", "1")
    cache = tmp_path / "cache"
    base = ["eval", "--split", split, "--cache-dir", str(cache), "--out", str(tmp_path / "run")]
    (tmp_path / "raising_at_import.py").write_text("raise RuntimeError('no GPU here')\n")
    (tmp_path / "exiting_at_import.py").write_text("import sys\nsys.exit(5)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for arguments, message in [
        (["--agent", "raising_at_import:Agent"],
         "importing 'raising_at_import' raised RuntimeError: no GPU here (raising_at_import.py:1)"),
        (["--agent", "exiting_at_import:Agent"], "importing 'exiting_at_import' raised SystemExit: 5"),
        (["--agent", "no_such_agent"], "unknown agent 'no_such_agent'; known: constant_velocity, diffvla"),
        (["--agent", "tests.test_runner:BrokenConstructorAgent"],
         "could not be constructed: RuntimeError: weights missing"),
        (["--agent", "constant_velocity", "--traffic", "bogus"], "unknown traffic engine 'bogus'; known: fast, stock"),
        (["--agent", "constant_velocity", "--max-start-points", "2"], "max_start_points must be at least"),
    ]:
        assert main(base + arguments) == 2
        error = capsys.readouterr().err.strip()
        assert message in error and len(error.splitlines()) == 1
    assert not list(cache.rglob("*.pkl")) and not list(tmp_path.rglob("scenes/*.json"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["eval", "--agent", "constant_velocity", "--split", split, "--cache-dir", str(blocker / "c")]) == 2
    assert f"--cache-dir {blocker / 'c'} is not writable: Not a directory" in capsys.readouterr().err
    assert main(base[:-1] + [str(blocker), "--agent", "constant_velocity"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_a_full_disk_is_one_line_and_leaves_no_temporary_file(split, cache_root, tmp_path, capsys, monkeypatch):
    import errno

    from simdrive.cli import main
    from simdrive.eval import cache, runner

    class FullDisk:
        def __init__(self, *args):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    target = tmp_path / "full" / "scene.pkl"
    monkeypatch.setattr(cache.os, "fdopen", FullDisk)
    with pytest.raises(OSError) as raised:
        cache.write_atomically(target, b"data")
    assert raised.value.errno == errno.ENOSPC and raised.value.filename == str(target)
    assert list(target.parent.iterdir()) == []  # no .tmp left behind
    monkeypatch.undo()

    def full(path, payload):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(runner, "_write_json", full)
    monkeypatch.setenv("SIMDRIVE_NO_PROGRESS", "1")
    out = tmp_path / "run"
    assert main(["eval", "--agent", "constant_velocity", "--split", split, "--max-start-points", "5",
                 "--cache-dir", cache_root, "--out", str(out)]) == 1
    error = capsys.readouterr().err.strip().splitlines()
    assert error[-1].startswith(f"simdrive: error: No space left on device writing {out}{os.sep}")
    assert "--resume" in error[-1] and not any("Traceback" in line for line in error)


def test_a_second_evaluation_into_the_same_folder_is_refused(split, cache_root, tmp_path):
    from simdrive.eval.runner import EvalSetupError

    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from simdrive.eval.runner import _run_lock\n"
                               f"with _run_lock(Path({str(out)!r})):\n print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(EvalSetupError, match=f"in use by another evaluation \\(pid {holder.pid}\\)"):
            _evaluate("constant_velocity", split, cache_root, out)
    finally:
        holder.kill()
        holder.wait()
    assert _evaluate("constant_velocity", split, cache_root, out).evaluated == 3  # free again once it is gone


def test_an_unreachable_ray_address_fails_at_once(split, cache_root, tmp_path):
    from simdrive.eval.runner import EvalSetupError

    with pytest.raises(EvalSetupError, match="--ray-address 127.0.0.1:9: cannot connect"):
        _evaluate("constant_velocity", split, cache_root, tmp_path / "run", backend="ray", ray_address="127.0.0.1:9")


class ScaledSpeedAgent(Agent):
    """Constant velocity at `speed_scale` times the current speed; `checkpoint` is a file it would load."""

    name = "scaled_speed"
    inputs = frozenset({"ego_history"})

    def __init__(self, speed_scale: float = 1.0, checkpoint: str | None = None):
        self.speed_scale = speed_scale
        if checkpoint is not None:
            Path(checkpoint).read_bytes()

    def plan(self, observation):
        speed = self.speed_scale * float(observation["ego_history"][-1, 3])
        return Trajectory(np.c_[speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])


def test_agent_arguments_reach_the_constructor_and_the_record(split, cache_root, tmp_path):
    checkpoint = tmp_path / "weights.bin"
    checkpoint.write_bytes(b"weights v1")
    out = tmp_path / "run"
    arguments = {"speed_scale": 0.5, "checkpoint": str(checkpoint)}
    run_eval("tests.test_runner:ScaledSpeedAgent", split, SETTINGS, out=out, cache_root=cache_root,
             agent_args=arguments)
    slow = _rows(out)
    identity = json.loads((out / "metadata.json").read_text())["identity"]
    assert identity["agent_args"] == arguments and len(identity["agent_files"]["checkpoint"]) == 16
    full = _evaluate("tests.test_runner:ScaledSpeedAgent", split, cache_root, tmp_path / "full")
    assert _rows(tmp_path / "full")["roundabout-001000"]["score"] != slow["roundabout-001000"]["score"]
    checkpoint.write_bytes(b"weights v2")  # another checkpoint: resume redoes every scene
    run_eval("tests.test_runner:ScaledSpeedAgent", split, SETTINGS, out=out, cache_root=cache_root,
             agent_args=arguments, resume=True)
    assert {i["agent_files"]["checkpoint"] for i in _scene_identities(out).values()} != {
        identity["agent_files"]["checkpoint"]}
    assert full.evaluated == 3


PLANNER = """
import json
from pathlib import Path

import numpy as np
from simdrive.agents.base import Agent
from simdrive.types import Trajectory

from {package}.helper import SCALE


class Planner(Agent):
    inputs = frozenset({{"ego_history"}})

    def __init__(self):
        self.gain = json.loads((Path(__file__).parent / "weights.json").read_text())["gain"]  # a default path

    def plan(self, observation):
        speed = SCALE * self.gain * float(observation["ego_history"][-1, 3])
        return Trajectory(np.c_[speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])
"""


def test_resume_redoes_scenes_when_a_helper_module_or_a_default_checkpoint_changes(split, cache_root, tmp_path,
                                                                                   monkeypatch):
    """The agent's identity covers its whole package: a helper module it imports and the weights it reads from a
    default path (no argument names them). Unchanged, `--resume` keeps every scene; changed, it redoes them."""
    package = tmp_path / "own_agent_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "planner.py").write_text(PLANNER.format(package=package.name))
    (package / "helper.py").write_text("SCALE = 1.0\n")
    (package / "weights.json").write_text('{"gain": 1.0}')
    monkeypatch.syspath_prepend(str(tmp_path))  # forked workers inherit it
    agent, out = f"{package.name}.planner:Planner", tmp_path / "run"

    def redone(**kwargs) -> int:  # how many scene results the run wrote anew
        before = {p.name: p.stat().st_mtime_ns for p in (out / "scenes").glob("*.json")}
        _evaluate(agent, split, cache_root, out, **kwargs)
        return sum(before.get(p.name) != p.stat().st_mtime_ns for p in (out / "scenes").glob("*.json"))

    out.mkdir()
    (out / "scenes").mkdir()
    assert redone() == 3
    assert redone(resume=True) == 0
    (package / "helper.py").write_text("SCALE = 1.0  # the same value, another file\n")
    assert redone(resume=True) == 3
    assert redone(resume=True) == 0
    (package / "weights.json").write_text('{"gain": 1.0, "retrained": true}')
    assert redone(resume=True) == 3
    tree = json.loads((out / "metadata.json").read_text())["identity"]["agent_tree"]
    assert tree["root"] == package.name and tree["files"] == 4


def test_resume_refuses_a_scene_file_the_runner_did_not_write(split, cache_root, fresh, tmp_path):
    """A scene file with the run's identity copied into it, but not written by the runner (its digest is not in
    the manifest), is redone, not kept: the forged EPDMS never reaches the report."""
    out = tmp_path / "run"
    _evaluate("constant_velocity", split, cache_root, out)
    path = out / "scenes" / "roundabout-001000.json"
    forged = json.loads(path.read_text())
    forged.update(score=1.0, stage_one_score=1.0, stage_two_score=1.0)
    path.write_text(json.dumps(forged))
    _evaluate("constant_velocity", split, cache_root, out, resume=True)
    assert json.loads(path.read_text())["score"] != 1.0
    assert (out / "report.csv").read_bytes() == fresh("constant_velocity")


@pytest.mark.skipif(not Path("/proc/self/ns/mnt").exists(), reason="mount namespaces (Linux)")
def test_an_agent_cannot_write_into_the_run_folder(split, cache_root, tmp_path):
    """The agent's workers see --out and the scene cache read-only (a private mount namespace, where the kernel
    allows one: here it does, or the test says so; the cache is built before, by workers without the agent): an
    agent that tries to plant a scene file and a manifest vouching for it, or a cache entry, fails to write any,
    and the run's results are its own."""
    from simdrive.eval.workers import read_only

    probe = subprocess.run([sys.executable, "-c", "import sys; from simdrive.eval.workers import read_only; "
                            f"sys.exit(0 if read_only([{str(tmp_path)!r}]) else 1)"], timeout=60)
    if probe.returncode != 0:
        pytest.skip("this kernel refuses a private mount namespace to this user: --out stays writable "
                    "(the manifest still catches a forged file without a forged manifest)")
    assert read_only  # the function the workers call
    from simdrive.eval.cache import cache_dir

    out, outcome = tmp_path / "run", tmp_path / "outcome.txt"
    cache = cache_dir(Path(cache_root), SETTINGS)
    _evaluate("tests.test_runner:ForgingAgent", split, cache_root, out,
              agent_args={"out": str(out), "outcome": str(outcome), "cache": str(cache)})
    assert outcome.read_text() == "refused: Read-only file system; refused: Read-only file system"
    rows = _rows(out)
    assert float(rows["roundabout-001000"]["score"]) < 1.0
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(manifest) == sorted(scene.token for scene in split_scenes(split))


def test_a_subset_of_a_split_file_runs_under_runs_and_shares_the_splits_cache(split, cache_root, tmp_path,
                                                                              monkeypatch):
    from simdrive.eval.cache import cache_dir
    from simdrive.eval.runner import EvalSetupError

    monkeypatch.chdir(tmp_path)
    summary = run_eval("tests.test_runner:SlowButFine", split, SETTINGS, cache_root=cache_root,
                       families=["roundabout", "intersection"], limit=1)
    assert summary.out == Path("runs") / "tiny" / "tests.test_runner-SlowButFine"  # the split's name, a safe name
    rows = _rows(summary.out)
    assert set(rows) - {"extended_pdm_score_stage_one", "extended_pdm_score_stage_two",
                        "extended_pdm_score_combined"} == {"intersection-001000"}
    assert rows["intersection-001000"]["agent"] == "tests.test_runner:SlowButFine"  # one name for the run
    metadata = json.loads((summary.out / "metadata.json").read_text())
    assert metadata["split"] == "tiny" and metadata["split_file"] == split
    assert metadata["cache"] == str(cache_dir(Path(cache_root), SETTINGS))
    with pytest.raises(EvalSetupError, match="--scenes: 'roundabout-000001' is not a scene of split"):
        run_eval("constant_velocity", split, SETTINGS, cache_root=cache_root, tokens=["roundabout-000001"])
    with pytest.raises(EvalSetupError, match="--families: split .* has no scene of family 'merge'"):
        run_eval("constant_velocity", split, SETTINGS, cache_root=cache_root, families=["merge"])


def test_failed_scenes_keep_their_tracebacks(split, cache_root, tmp_path):
    _evaluate("tests.test_runner:RaisingAgent", split, cache_root, tmp_path / "run")
    payload = json.loads((tmp_path / "run" / "scenes" / "roundabout-001000.json").read_text())
    assert "Traceback" in payload["traceback"] and 'raise RuntimeError("boom")' in payload["traceback"]
    log = (tmp_path / "run" / "errors.log").read_text()
    assert log.count("== ") == 3 and "== roundabout-001000: agent raised RuntimeError: boom\nTraceback" in log
    _evaluate("constant_velocity", split, cache_root, tmp_path / "run")
    assert not (tmp_path / "run" / "errors.log").exists()  # a clean rerun leaves no stale log
