"""Many independent worlds stepped as one: the batched world of a scene's frames.

`step(worlds)` advances every world by 0.1 s with the phases of `World.step` (`start_step`, the road's act and
step, `finish_step`), each phase once for the whole batch where its work is array work: the fast roads' vehicles
get their controls in one vectorised pass (`fast_traffic.batch_controls`), move in one bicycle step, find their
closest lanes in one distance pass per group of equal road networks and meet their collision candidates in one
broad phase; the objects of every world are exported in one pass. Decisions (lane choice, MOBIL, right of way),
the egos' trackers and the per-world bookkeeping stay per world, in each world's own order. Nothing a world
computes reads another world, and every array element gets the operations it gets when its world steps alone,
so each world's states are those of stepping it alone, bit for bit (tests/test_batch.py).

Worlds on the stock engine (or recording highway-env's history) are stepped alone, inside the same loop.
"""

from __future__ import annotations

from simdrive.types import Rollout, Trajectory
from simdrive.world.fast_traffic import (
    FastRoadMixin,
    _FrameIndex,
    _step_kinematics,
    batch_controls,
    prime_motion,
    prime_views,
)
from simdrive.world.world import SIM_DT, World, export_objects


def _batched(world: World) -> bool:
    road = world.road
    return isinstance(road, FastRoadMixin) and not road.record_history


def step(worlds: list[World]) -> None:
    """One step of every world (each exactly as `world.step()`), the objects it keeps for its 2 Hz past included."""
    _distinct(worlds)
    _step(worlds)
    keeping = [w for w in worlds if w.keeps_past()]
    for world, objects in zip(keeping, export_objects(keeping), strict=True):
        world.keep_past(objects)


def _distinct(worlds: list[World]) -> None:
    if len({id(w) for w in worlds}) != len(worlds):
        raise ValueError("a batch holds the same world twice")


def _step(worlds: list[World]) -> None:
    alone = [w for w in worlds if not _batched(w)]
    together = [w for w in worlds if _batched(w)]
    for world in alone:
        world.start_step()
        world.road.act()
        world.road.step(SIM_DT)
        world.finish_step()
    if not together:
        return
    roads = [w.road for w in together]
    for world in together:
        world.start_step()
    opened = [_FrameIndex(road) for road in roads]
    prime_views(opened)
    decided = [road.decide(frame) for road, frame in zip(roads, opened, strict=True)]
    prime_motion([frame for frame, _ in decided])
    batch_controls(decided)
    for road in roads:
        road.before_moves(SIM_DT)
    moving = [road.move(SIM_DT) for road in roads]
    everyone = [v for batch in moving for v in batch]
    if everyone:
        _step_kinematics(everyone, SIM_DT)
    FastRoadMixin.settle(roads, moving, SIM_DT)
    for world in together:
        world.finish_step()


def rollouts(worlds: list[World], plans: list[Trajectory], steps: int = 40) -> list[Rollout]:
    """`world.rollout(plan, steps)` of every world, all stepped as one batch (in place, as `rollout` steps its
    world)."""
    _distinct(worlds)
    firsts = [w.step_count for w in worlds]
    objects = [[o] for o in export_objects(worlds)]
    signals = [[w.signal_states()] for w in worlds]
    for world, plan in zip(worlds, plans, strict=True):
        world.set_plan(plan)
    for _ in range(steps):
        _step(worlds)
        for world, kept, states, now in zip(worlds, objects, signals, export_objects(worlds), strict=True):
            if world.keeps_past():
                world.keep_past(now)
            kept.append(now)
            states.append(world.signal_states())
    return [Rollout(ego=w.ego_record.states(first, w.step_count + 1), objects=tuple(kept),
                    signal_states=tuple(states) if w.signals is not None else ())
            for w, first, kept, states in zip(worlds, firsts, objects, signals, strict=True)]
