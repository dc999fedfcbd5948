"""Frame execution, the floor of the evaluation: calling the agent within its limits (its failures become
`AgentFailure`), and executing plans for 4 s from start worlds, one world at a time or all of a batch as one
(`simdrive.world.batch`). The scene cache (its references), the protocols and the long drive build on it; it
imports neither.
"""

from __future__ import annotations

import signal
import threading
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from simdrive import frames, metrics
from simdrive.agents.base import Agent, SceneInfo
from simdrive.eval.adapter import frame_inputs
from simdrive.rollout import agent_observation
from simdrive.types import PLAN_POSES, STEPS_PER_PLAN_POSE, Trajectory
from simdrive.world import World, batch
from simdrive.world.human import HumanLog

FRAME_STEPS = PLAN_POSES * STEPS_PER_PLAN_POSE  # 40 steps = 4 s
PREV_STEP = -STEPS_PER_PLAN_POSE  # NAVSIM's `prev` frame plans 0.5 s before `orig`


class AgentFailure(Exception):
    """The agent raised, returned a bad plan, or ran out of time: the scene is invalid. `trace` is the
    traceback of what the agent raised ("" for a bad plan)."""

    def __init__(self, message: str, trace: str = ""):
        super().__init__(message)
        self.trace = trace


@contextmanager
def _time_limit(seconds: float, frames: int = 1):
    """Interrupt a call planning `frames` frames that runs longer than `seconds` per frame (SIGALRM: main thread
    of a process only). simdrive's handler is installed for the call whatever handler the agent installed (and
    the agent's, with any timer of the caller's, is restored after); a call that still ran past the limit (the
    agent replaced the handler during the call, or blocked the signal) fails all the same when it returns."""
    if not seconds or seconds <= 0 or threading.current_thread() is not threading.main_thread():
        yield
        return
    budget = seconds * frames
    what = ("plan" if frames == 1 else f"{frames} plans") + f" took longer than {seconds:g} s" + (
        "" if frames == 1 else " each")

    def _expired(signum, frame):
        raise TimeoutError(what)

    previous = signal.getsignal(signal.SIGALRM)
    outer, interval = signal.getitimer(signal.ITIMER_REAL)
    started = time.monotonic()
    signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, budget)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL if previous is None else previous)
        if outer > 0:
            signal.setitimer(signal.ITIMER_REAL, max(1e-3, outer - (time.monotonic() - started)), interval)
    if time.monotonic() - started > budget:
        raise TimeoutError(what)


def _checked(plan) -> Trajectory:
    """A Trajectory (or array) of shape (8, 3), finite; otherwise an AgentFailure."""
    poses = plan.poses if isinstance(plan, Trajectory) else plan
    try:
        poses = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise AgentFailure(f"plan is not numeric: {type(plan).__name__}") from None
    if poses.shape != (PLAN_POSES, 3):
        raise AgentFailure(f"plan has shape {poses.shape}, expected ({PLAN_POSES}, 3)")
    if not np.all(np.isfinite(poses)):
        raise AgentFailure("plan contains NaN or inf")
    return Trajectory(poses)


def _agent_errors() -> tuple[type[BaseException], ...]:
    """What counts as the agent's own failure. `sys.exit()` never means "stop the benchmark", nor does a
    GeneratorExit the agent raises; KeyboardInterrupt only comes from the agent inside a supervised worker (its
    own process group, out of the terminal's reach)."""
    from simdrive.eval.workers import in_worker

    own = (Exception, SystemExit, GeneratorExit)
    return (*own, KeyboardInterrupt) if in_worker() else own


@contextmanager
def _agent_call(what: str, time_limit: float, frames: int = 1):
    """Runs the agent's code: its exceptions and timeouts become an AgentFailure naming `what` it was doing."""
    try:
        with _time_limit(time_limit, frames):
            yield
    except TimeoutError as error:
        raise AgentFailure(f"timeout: {error}", "".join(traceback.format_exception(error))) from None
    except AgentFailure:
        raise
    except _agent_errors() as error:
        raise AgentFailure(f"agent {what}raised {type(error).__name__}: {error}",
                           "".join(traceback.format_exception(error))) from None


def call_agent_batch(agent: Agent, observations: list[dict], time_limit: float) -> list[Trajectory]:
    """Plans for several independent frames in one `plan_batch` call (batched inference), each checked; the
    time limit is per frame."""
    with _agent_call("", time_limit, len(observations)):
        plans = list(agent.plan_batch(observations))
    if len(plans) != len(observations):
        raise AgentFailure(f"plan_batch returned {len(plans)} plans for {len(observations)} frames")
    return [_checked(plan) for plan in plans]


def call_agent(agent: Agent, observation: dict, time_limit: float) -> Trajectory:
    """One plan, checked: a Trajectory (or array) of shape (8, 3), finite, within the time limit."""
    with _agent_call("", time_limit):
        plan = agent.plan(observation)
    return _checked(plan)


def reset_agent(agent: Agent, scene: SceneInfo, time_limit: float) -> None:
    with _agent_call("reset ", time_limit):
        agent.reset(scene)


@dataclass(frozen=True)
class Frame:
    """An executed and measured frame: the metric inputs and the world at its end."""

    inputs: metrics.FrameInputs
    world_after: World
    plan: Trajectory


def run_frames(worlds: list[World], plans: list[Trajectory], comfort_feed: str = "navsim",
               batched: bool = True) -> list[Frame]:
    """Execute each plan from its world for 4 s; the worlds are stepped in place (pass copies to keep them) and
    become the frames' `world_after`. Batched, all worlds step as one (`simdrive.world.batch`): the same states,
    bit for bit, as one world at a time (`World.rollout`). The planned final pose goes with each frame (x_hat)."""
    starts = [(w.history(), w.map, w.route) for w in worlds]
    if batched:
        rollouts = batch.rollouts(worlds, plans, FRAME_STEPS)
    else:
        rollouts = [w.rollout(plan, FRAME_STEPS) for w, plan in zip(worlds, plans, strict=True)]
    result = []
    for world, plan, (history, map_, route), rollout in zip(worlds, plans, starts, rollouts, strict=True):
        final = frames.poses_to_world(plan.poses[-1], history.pose[-1])
        result.append(Frame(frame_inputs(rollout, history, map_, route, final, comfort_feed), world, plan))
    return result


def run_frame(world: World, plan: Trajectory, comfort_feed: str = "navsim") -> Frame:
    """Execute `plan` from a copy of `world` for 4 s (`run_frames`)."""
    return run_frames([world.copy()], [plan], comfort_feed, batched=False)[0]


def plan_starts(agent: Agent, worlds: list[World], human_log: HumanLog, plan_time_limit: float) -> list[Trajectory]:
    """The agent's plans from `worlds`, in one batch (`plan_batch`); privileged agents see the human's future from
    each start."""
    futures = [human_log.future(w.step_count, w.ego.state[:3]) if agent.privileged else None for w in worlds]
    observations = [agent_observation(w.snapshot(f), agent) for w, f in zip(worlds, futures, strict=True)]
    return call_agent_batch(agent, observations, plan_time_limit)


def plan_frames(agent: Agent, worlds: list[World], human_log: HumanLog, plan_time_limit: float,
                comfort_feed: str = "navsim", batched: bool = True) -> list[Frame]:
    """Plan the frames starting from `worlds` in one batch (`plan_starts`), then execute them (`run_frames`: the
    worlds are stepped in place)."""
    return run_frames(worlds, plan_starts(agent, worlds, human_log, plan_time_limit), comfort_feed, batched)
