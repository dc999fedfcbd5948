"""The observation's `route` is enough to drive a route: a lane follower that tracks it stays on the road through
merges, roundabouts and intersections, where one that guesses its lane from the `on_route` map polylines does not
(examples/lane_follower.py; docs/env.md, "route")."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from simdrive import metrics
from simdrive.eval.execute import PREV_STEP, run_frame
from simdrive.rollout import agent_observation
from simdrive.world import World

ROOT = Path(__file__).resolve().parents[1]
# a navtest-mini scene of each family with a route through a junction; the on-route-lane follower leaves the
# drivable area in a stage-one frame of the first two
SCENES = ("merge_dense-001000", "roundabout_entry-001022", "intersection_unprotected-001006")


@pytest.fixture(scope="module")
def followers():
    sys.path.insert(0, str(ROOT))
    try:
        from examples.lane_follower import OnRouteLaneFollower, RouteFollower
    finally:
        sys.path.remove(str(ROOT))
    return RouteFollower(), OnRouteLaneFollower()


def _stage_one_dac(agent, token: str) -> list[float]:
    """DAC of NAVSIM's two stage-one frames (t = -0.5 s and 0) of the scene, driven as the evaluation drives them
    (the human-driven world, traffic within 100 m)."""
    family, seed = token.rsplit("-", 1)
    world = World.build(family, int(seed), until_step=PREV_STEP, radius=100.0)
    values = []
    for step in (PREV_STEP, 0):
        while world.step_count < step:
            world.step()
        frame = run_frame(world, agent.plan(agent_observation(world.snapshot(), agent)))
        values.append(metrics.FrameContext(frame.inputs).value("drivable_area_compliance"))
    return values


@pytest.mark.parametrize("token", SCENES)
def test_following_the_route_polyline_stays_on_the_road(followers, token):
    route_follower, _ = followers
    assert _stage_one_dac(route_follower, token) == [1.0, 1.0]


@pytest.mark.parametrize("token", SCENES[:2])
def test_guessing_the_lane_from_on_route_polylines_leaves_it(followers, token):
    _, guesser = followers
    assert min(_stage_one_dac(guesser, token)) == 0.0
