"""Adapter from simdrive's world model: the human driver's own frame scores as a clean drive."""

from __future__ import annotations

import numpy as np
import pytest
from simdrive.metrics import FrameInputs, score_frame
from simdrive.metrics.adapter import (
    ego_from_states,
    map_from_world,
    objects_from_frames,
    red_from_signal_states,
)

world_mod = pytest.importorskip("simdrive.world")


@pytest.fixture(scope="module")
def human_frame():
    from simdrive.world.human import record_human

    world = world_mod.World.build("highway_sparse", 1000)
    snapshot = world.snapshot()
    log = record_human(world)
    start = log.index(0)
    ego = ego_from_states(log.ego[start : start + 41])
    history = ego_from_states(log.ego[start - 14 : start])
    first = 0 - log.first_step
    objects = objects_from_frames(log.objects[first : first + 41])
    geometry = map_from_world(snapshot.map, snapshot.route)
    red = red_from_signal_states(snapshot.map, [snapshot.map.signal_states] * 41)
    return FrameInputs(ego=ego, objects=objects, map=geometry, red=red, history=history)


def test_adapter_shapes(human_frame):
    assert len(human_frame.ego) == 41 and human_frame.objects.n_steps == 41
    assert len(human_frame.objects) > 0
    assert human_frame.map.lane_on_route.any()


def test_human_drive_is_compliant(human_frame):
    s = score_frame(human_frame)
    assert s.drivable_area_compliance == 1.0
    assert s.driving_direction_compliance == 1.0
    assert s.no_at_fault_collisions == 1.0
    assert s.progress_m > 5.0


def test_objects_union_and_validity():
    from types import SimpleNamespace

    def frame(ids, xs):
        n = len(ids)
        return SimpleNamespace(
            ids=np.array(ids),
            types=np.zeros(n, np.int8),
            center=np.c_[xs, np.zeros(n)],
            heading=np.zeros(n),
            length=np.full(n, 4.0),
            width=np.full(n, 2.0),
            velocity=np.zeros((n, 2)),
        )

    objects = objects_from_frames([frame([7], [1.0]), frame([7, 9], [2.0, 5.0]), frame([9], [6.0])])
    assert objects.ids == ("7", "9")
    assert objects.valid.tolist() == [[True, False], [True, True], [False, True]]
    assert objects.x[1].tolist() == [2.0, 5.0] and objects.types == ("vehicle", "vehicle")
