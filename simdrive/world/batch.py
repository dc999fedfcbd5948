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

from simdrive.types import ObjectStates, Rollout, Trajectory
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
    _step(worlds)
    keeping = [w for w in worlds if w.keeps_past()]
    for world, objects in zip(keeping, export_objects(keeping), strict=True):
        world.keep_past(objects)


def step_and_export(worlds: list[World]) -> list[ObjectStates]:
    """`world.step_and_export()` of every world: one step of each, then each world's objects after it."""
    _step(worlds)
    exported = export_objects(worlds)
    for world, objects in zip(worlds, exported, strict=True):
        if world.keeps_past():
            world.keep_past(objects)
    return exported


def _step(worlds: list[World]) -> None:
    if len({id(w) for w in worlds}) != len(worlds):
        raise ValueError("a batch holds the same world twice")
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


class Recording:
    """A world executing a plan, recorded step by step as `World.rollout` records it: a rollout in the making, which
    can be stepped together with any other worlds (`step_and_export`, then `record`)."""

    def __init__(self, world: World, plan: Trajectory, objects: ObjectStates | None = None):
        self.world, self.first = world, world.step_count
        self.objects = [world.objects() if objects is None else objects]
        self.signals = [world.signal_states()]
        world.set_plan(plan)

    def record(self, objects: ObjectStates) -> None:
        """The world's objects after the step it just made."""
        self.objects.append(objects)
        self.signals.append(self.world.signal_states())

    @property
    def steps(self) -> int:
        return len(self.objects) - 1

    def rollout(self) -> Rollout:
        world = self.world
        return Rollout(ego=world.ego_record.states(self.first, world.step_count + 1), objects=tuple(self.objects),
                       signal_states=tuple(self.signals) if world.signals is not None else ())


def record_together(recordings: list[Recording], steps: int) -> None:
    """Step the recorded worlds `steps` times as one batch."""
    worlds = [r.world for r in recordings]
    for _ in range(steps):
        for recording, objects in zip(recordings, step_and_export(worlds), strict=True):
            recording.record(objects)


def rollouts(worlds: list[World], plans: list[Trajectory], steps: int = 40) -> list[Rollout]:
    """`world.rollout(plan, steps)` of every world, all stepped as one batch (in place, as `rollout` steps its
    world)."""
    recordings = [Recording(w, plan, objects) for w, plan, objects in zip(worlds, plans, export_objects(worlds),
                                                                           strict=True)]
    record_together(recordings, steps)
    return [r.rollout() for r in recordings]
